"""The LIBERO evaluation protocol: which episodes a (task, seed) runs and how each starts.

Seed s, episode e runs with env seed `EVALUATION_SEED_START + s · EPISODE_SPAN + e` (distinct for
every pair, in the range no training stage may use, and also the torch seed of any policy noise) from the task's shipped init state
`(s · episodes + e) mod N`, or, for tasks without init states (OOD / BDDL directories), from
placements sampled at reset from that env seed. The 10 settle steps are done by
`LiberoEnv.reset`; the budget is the suite's (goal 300, spatial 220) unless a preset
overrides it; rollouts stop at success.

With LIBERO's 50 episodes per seed every seed runs all 50 states, as LIBERO does; a smaller
preset gives each seed its own states (default: 0–9 and 10–19), so 2 × 10 episodes sample 20
scenes rather than 10 twice (from a shipped state the env seed alone barely changes an
episode: a policy fails the same states whatever the seed, notebook/results.md §9).
"""
from __future__ import annotations

from dataclasses import dataclass

from actvla.sim.scene_id import EVALUATION_SEED_START
from actvla.sim.suites import load_init_states
from schemas.evaluation import EvalPreset
from schemas.suite import TaskSpec

EPISODE_SPAN = 10_000


def env_seed(seed: int, episode: int) -> int:
    """In the range kept for evaluation (actvla.sim.scene_id), which no training stage samples from."""
    if not 0 <= episode < EPISODE_SPAN:
        raise ValueError(f"episode {episode} outside 0..{EPISODE_SPAN - 1}")
    return EVALUATION_SEED_START + seed * EPISODE_SPAN + episode


@dataclass(frozen=True)
class EpisodeJob:
    """One episode to run: everything a worker needs (picklable)."""

    task: TaskSpec
    seed: int
    episode: int
    env_seed: int
    init_state_id: int
    step_budget: int


def step_budget(task: TaskSpec, preset: EvalPreset) -> int:
    return preset.step_budget or task.step_budget


def episode_jobs(task: TaskSpec, seed: int, preset: EvalPreset) -> list[EpisodeJob]:
    """The episodes of one (task, seed) in order."""
    init = load_init_states(task)
    budget = step_budget(task, preset)
    return [
        EpisodeJob(
            task=task, seed=seed, episode=e, env_seed=env_seed(seed, e),
            init_state_id=(seed * preset.episodes + e) % len(init) if init is not None else -1, step_budget=budget,
        )
        for e in range(preset.episodes)
    ]
