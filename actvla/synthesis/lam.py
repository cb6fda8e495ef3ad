"""Candidates per composition: each of the config's strategies at its λ (the strategy's, else the
composition's declared one, else every λ candidate); 0 for strategies without a λ schedule
(relabel, none), which have nothing to search.

Each candidate is probed with the first `probe_attempts` attempts of its own attempt sequence
(same seeds for every candidate, so the yields are paired); the search keeps the highest yield,
ties going to the candidate listed first (strategies in the config's order, λ in lam_candidates'
order). This generalises the probes the strategies grew from: λ search (beyond the paper), the plain
policy beside steering (where the composed words already name a trained target, steering costs
yield, results §22), relabeling with and without B's backdrop (it helps or not by checkpoint, §28)
and with the grasp map (it wins where the composed object is not lifted otherwise, §30). Probe
episodes are real attempts: the accepted ones are recorded and count toward parity.
"""
from __future__ import annotations

from typing import Literal, NamedTuple

from schemas.steering import Strategy
from schemas.synthesis import CompositionPlan, LambdaProbe, SynthesisConfig

LamSource = Literal["declared", "config", "search", "unsteered", "relabel", "grasp-switch"]


class Candidate(NamedTuple):
    """One way to roll a composition out: a strategy under the run's config, and λ."""

    cfg: SynthesisConfig
    strategy: Strategy
    lam: int

    @property
    def steering(self) -> str:
        return self.cfg.steering_key(self.strategy)


def fixed_lambda(plan: CompositionPlan, strategy: Strategy) -> tuple[int, LamSource] | None:
    """The λ of `strategy` on `plan` that needs no search, or None."""
    if not strategy.schedule:
        return 0, "unsteered" if strategy.name == "none" else strategy.name  # a strategy that times itself
    if strategy.lam is not None:
        return strategy.lam, "config"
    if plan.declared_lam is not None:
        return plan.declared_lam, "declared"
    return None


def steerings(cfg: SynthesisConfig) -> tuple[str, ...]:
    """The steering keys a run's attempts carry (its budget and tallies count them all)."""
    return tuple(dict.fromkeys(cfg.steering_key(s) for s in cfg.strategies))


def probe_candidates(plan: CompositionPlan, cfg: SynthesisConfig) -> list[Candidate]:
    """What the search probes for a composition; [] when one strategy with a fixed λ is all there is."""
    if len(cfg.strategies) == 1 and fixed_lambda(plan, cfg.strategies[0]) is not None:
        return []
    out: dict[tuple[str, int], Candidate] = {}
    for s in cfg.strategies:
        fixed = fixed_lambda(plan, s)
        for lam in (fixed[0],) if fixed else cfg.lam_candidates:
            out.setdefault((cfg.steering_key(s), lam), Candidate(cfg, s, lam))
    return list(out.values())


def searched_source(plan: CompositionPlan, chosen: Candidate) -> LamSource:
    """Where a searched choice's λ comes from: a steering strategy's declared or configured λ (or relabel's 0)
    that won keeps its own source; a λ the search picked, or the plain policy, is the search's."""
    fixed = fixed_lambda(plan, chosen.strategy)
    return fixed[1] if fixed is not None and chosen.strategy.name != "none" else "search"


def best_probe(probes: list[LambdaProbe]) -> int:
    """Index of the probe with the best yield (the first listed on a tie)."""
    if not probes:
        raise ValueError("no λ probes to choose from")
    return max(range(len(probes)), key=lambda i: (probes[i].yield_rate, -i))
