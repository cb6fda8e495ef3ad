"""λ per composition: the config's, else the declared one, else the best-yield probe (beyond the paper);
0 for unsteered and relabeled rollouts (modes 'none', 'relabel'), which have no schedule to search.

Each candidate is probed with the first `probe_attempts` attempts of its own attempt sequence
(same seeds for every candidate, so the yields are paired); the search keeps the highest yield,
ties going to the candidate listed first. With `probe_unsteered`, the plain policy (mode 'none')
is one more candidate, listed last, beside the λ values or beside a declared or configured λ:
where the composed words already name a trained target, steering costs yield (results §22), and
this keeps whichever of the two makes more demonstrations. With `probe_backdrop` (mode relabel),
relabeling without and with B's backdrop are two candidates, the configured one first: the backdrop
helps or not by checkpoint (results §28). With `probe_grasp`, relabeling with the grasp mapping is one
more (results §30: it wins where the composed object is not lifted otherwise, and loses elsewhere). Probe episodes are real attempts: the accepted ones are
recorded and count toward parity.
"""
from __future__ import annotations

from typing import Literal, NamedTuple

from schemas.synthesis import CompositionPlan, LambdaProbe, SynthesisConfig

LamSource = Literal["declared", "config", "search", "unsteered", "relabel"]


class Candidate(NamedTuple):
    """One way to roll a composition out: a steering (the run's config or its unsteered variant) and λ."""

    cfg: SynthesisConfig
    lam: int

    @property
    def steering(self) -> str:
        return self.cfg.steering_key()


def fixed_lambda(plan: CompositionPlan, cfg: SynthesisConfig) -> tuple[int, LamSource] | None:
    """The λ that needs no search, or None."""
    if not cfg.uses_latents:
        return 0, "relabel" if cfg.steered else "unsteered"
    if cfg.lam is not None:
        return cfg.lam, "config"
    if plan.declared_lam is not None:
        return plan.declared_lam, "declared"
    return None


def unsteered(cfg: SynthesisConfig) -> SynthesisConfig:
    """The config's plain-policy variant: same workers, filter and budget, no latent delta."""
    return cfg.model_copy(update={"mode": "none", "lam": None, "probe_unsteered": False, "relabel_backdrop": False,
                                  "probe_backdrop": False, "grasp_map": "off", "hide_a_object": False,
                                  "probe_grasp": False})


def variants(cfg: SynthesisConfig) -> tuple[SynthesisConfig, ...]:
    """The steered configs a run probes or rolls out: the config itself, then (with `probe_backdrop`)
    the same relabeling with the backdrop switched, then (with `probe_grasp`) relabeling with grasp_map 'ab'
    and the scene's own A object hidden, without the backdrop; each steering once."""
    out = [cfg]
    if cfg.probe_backdrop:
        out.append(cfg.model_copy(update={"relabel_backdrop": not cfg.relabel_backdrop}))
    if cfg.probe_grasp:
        out.append(cfg.model_copy(update={"grasp_map": "ab", "hide_a_object": True, "relabel_backdrop": False}))
    unique: dict[str, SynthesisConfig] = {}
    for v in out:
        unique.setdefault(v.steering_key(), v)
    return tuple(unique.values())


def relabel_variant(cfg: SynthesisConfig) -> str:
    """A short name of a relabel variant (shard names): 'relabel', 'relabel-backdrop', 'relabel-grasp-ab-hide', ..."""
    parts = ["relabel", "backdrop" if cfg.relabel_backdrop else "",
             f"grasp-{cfg.grasp_map}" if cfg.grasp_map != "off" else "", "hide" if cfg.hide_a_object else ""]
    return "-".join(p for p in parts if p)


def steerings(cfg: SynthesisConfig) -> tuple[str, ...]:
    """The steering keys a run's attempts carry (its budget and tallies count them all)."""
    keys = tuple(v.steering_key() for v in variants(cfg))
    return keys + (unsteered(cfg).steering_key(),) if cfg.probe_unsteered else keys


def probe_candidates(plan: CompositionPlan, cfg: SynthesisConfig) -> list[Candidate]:
    """What the search probes for a composition; [] when its λ is fixed and nothing else is probed."""
    fixed = fixed_lambda(plan, cfg)
    if fixed is not None and not cfg.probe_unsteered and len(variants(cfg)) == 1:
        return []
    lams = (fixed[0],) if fixed else cfg.lam_candidates
    out = [Candidate(v, lam) for v in variants(cfg) for lam in lams]
    if cfg.probe_unsteered:
        out.append(Candidate(unsteered(cfg), 0))
    return out


def searched_source(plan: CompositionPlan, cfg: SynthesisConfig, chosen: Candidate) -> LamSource:
    """Where a searched choice's λ comes from: a declared or configured λ (or relabeling's 0) that beat
    the plain policy keeps its own source; a λ the search picked, or the plain policy, is the search's."""
    fixed = fixed_lambda(plan, cfg)
    return fixed[1] if fixed is not None and chosen.cfg.steered else "search"


def best_probe(probes: list[LambdaProbe]) -> int:
    """Index of the probe with the best yield (the first listed on a tie)."""
    if not probes:
        raise ValueError("no λ probes to choose from")
    return max(range(len(probes)), key=lambda i: (probes[i].yield_rate, -i))
