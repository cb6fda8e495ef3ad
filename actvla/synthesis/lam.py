"""λ per composition: the config's, else the declared one, else the best-yield probe (beyond the paper);
0 for unsteered rollouts (mode 'none'), which have no schedule to search.

Each candidate λ is probed with the first `probe_attempts` attempts of its own attempt
sequence (same seeds for every λ, so the yields are paired); the search keeps the highest
yield, ties going to the candidate listed first. Probe episodes are real attempts: the
accepted ones are recorded and count toward parity.
"""
from __future__ import annotations

from typing import Literal

from schemas.synthesis import CompositionPlan, LambdaProbe, SynthesisConfig

LamSource = Literal["declared", "config", "search", "unsteered"]


def fixed_lambda(plan: CompositionPlan, cfg: SynthesisConfig) -> tuple[int, LamSource] | None:
    """The λ that needs no search, or None."""
    if not cfg.steered:
        return 0, "unsteered"
    if cfg.lam is not None:
        return cfg.lam, "config"
    if plan.declared_lam is not None:
        return plan.declared_lam, "declared"
    return None


def best_lambda(probes: list[LambdaProbe]) -> int:
    if not probes:
        raise ValueError("no λ probes to choose from")
    return max(enumerate(probes), key=lambda ip: (ip[1].yield_rate, -ip[0]))[1].lam
