"""Scripted demonstrations of one task: the originals stage's source of episodes."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from actvla.demonstrator.controller import Motion, ScriptedDemonstrator
from actvla.demonstrator.grasps import Approach, approach_costs, scene_choice
from actvla.sim.env import LiberoEnv
from actvla.sim.goal import parse_goal
from actvla.sim.rollout import rollout
from actvla.sim.suites import load_init_states
from schemas.episode import Trajectory
from schemas.suite import TaskSpec

SCENE_SAMPLES = 50  # placements sampled (seeds 0..49) to choose the approach of a task without shipped states


def collect(
    task: TaskSpec, n: int, *, seed0: int = 0, env: LiberoEnv | None = None, motion: Motion = Motion()
) -> Iterator[Trajectory]:
    """Yield `n` blind scripted rollouts (accepted or not: the caller filters and records).

    Episode k uses seed `seed0 + k` and the task's shipped init state k (cycling when n
    exceeds them; `init_state_id` says which); tasks without shipped states sample placements at
    reset from the seed (`init_state_id` -1). Every episode takes the task's approach
    (`scene_approach`). Raises UnsupportedTaskError before any rollout when the
    goal is not a pick-and-place the demonstrator performs.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    inits = load_init_states(task)
    own_env = env is None
    env = env or LiberoEnv(task)
    try:
        parse_goal(env.inner, task.instruction)
        approach = scene_approach(env, inits)
        for k in range(n):
            init_id = -1 if inits is None else k % len(inits)
            init = None if inits is None else inits[init_id]
            yield rollout(
                env,
                ScriptedDemonstrator(motion, approach),
                seed=seed0 + k,
                init_state=init,
                init_state_id=init_id,
                step_budget=task.step_budget,
            )
    finally:
        if own_env:
            env.close()


def scene_approach(env: LiberoEnv, inits: np.ndarray | None) -> int | None:
    """The approach (index into grasps.approach_costs) the demonstrator takes in every scene of a
    task: the lowest worst case over its scenes (`scene_costs`). None for a centre grasp."""
    costs = [[c for _, c in row] for row in scene_costs(env, inits)]
    return scene_choice(costs) if costs[0] else None


def scene_costs(env: LiberoEnv, inits: np.ndarray | None) -> list[list[tuple[Approach, float]]]:
    """Every candidate approach with its cost, per scene of the task: its shipped init states, or
    SCENE_SAMPLES sampled placements without them. Resets `env` once per scene (~0.2 s each)."""
    rows = []
    for k, init in enumerate([None] * SCENE_SAMPLES if inits is None else inits):
        obs, _ = env.reset(k, init)
        demonstrator = ScriptedDemonstrator()
        demonstrator.reset(env, obs)
        rows.append(approach_costs(*demonstrator.approach_inputs()))
    return rows
