"""Steering strategies: one registered class per name, shared by synthesis and evaluation.

A strategy's parameters are a pydantic model of `schemas.steering` (its identity: the steering
key manifest rows carry); its class here builds the controllers that apply it, on lockstep envs
(`batch`: synthesis, and evaluation's batches) or one env (`single`). `strategy_of(params)` is
the one lookup both stages use, so a strategy registered here is selectable everywhere by
`--strategy NAME`, `--probe` and the presets.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import torch

from schemas.steering import PARAMS, Strategy
from schemas.synthesis import RelabelNames


@dataclass(frozen=True)
class Steered:
    """One composed task as a strategy steers it: its instruction, base tasks A and B, λ, and what it reads."""

    instruction: str
    base_a: str
    base_b: str
    lam: int
    latents: tuple[torch.Tensor, torch.Tensor] | None = None  # T_A, T_B: strategies that read text latents
    relabel: RelabelNames | None = None  # relabel: the names it swaps (and B's scene, A's and B's grasps)


class SteeringStrategy:
    """A strategy with its parameters; subclasses register under their schemas.steering name."""

    name: ClassVar[str]
    changes: ClassVar[str]  # what it changes of the policy's inputs or hidden states (docs/strategies.md)
    privileged: ClassVar[bool]  # whether it reads or rewrites simulator state a camera-only VLA is not given
    reads: ClassVar[str]  # one line on what it reads, for results.json's `privileged`

    def __init__(self, params: Strategy):
        self.params = params

    def batch(self, policy, task: Steered, n_execute: int | None = None):
        """A BatchController (actvla.synthesis.lockstep) steering `policy` on lockstep envs of `task`."""
        raise NotImplementedError

    def single(self, policy, task: Steered, n_execute: int | None = None):
        """A rollout Controller (actvla.sim.rollout) steering `policy` on one env of `task`."""
        raise NotImplementedError


STRATEGIES: dict[str, type[SteeringStrategy]] = {}


def register(cls: type[SteeringStrategy]) -> type[SteeringStrategy]:
    if cls.name not in PARAMS:
        raise ValueError(f"strategy {cls.name!r} has no parameter model in schemas.steering ({', '.join(PARAMS)})")
    STRATEGIES[cls.name] = cls
    return cls


def strategy_of(params: Strategy) -> SteeringStrategy:
    """The registered strategy of `params`."""
    if params.name not in STRATEGIES:
        raise ValueError(f"no steering strategy {params.name!r} is registered; have {', '.join(STRATEGIES)}")
    return STRATEGIES[params.name](params)


# the strategies register on import; last, since they import actvla.synthesis, whose worker imports this module
from actvla.steering import strategies as _strategies  # noqa: E402,F401

_missing = sorted(set(PARAMS) - set(STRATEGIES))
if _missing:
    raise ImportError(f"schemas.steering names strategies no class implements: {_missing}")
