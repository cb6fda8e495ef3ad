"""Scripted demonstrations of one task: the originals stage's source of episodes."""
from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from actvla.demonstrator.controller import Motion, ScriptedDemonstrator
from actvla.demonstrator.grasps import RIM_INSETS, Approach, SceneGrasp, approach_costs, scene_choice
from actvla.sim.env import LiberoEnv
from actvla.sim.goal import parse_goal
from actvla.sim.rollout import rollout
from actvla.sim.suites import load_init_states
from schemas.episode import Trajectory
from schemas.suite import TaskSpec

SCENE_SAMPLES = 50  # placements sampled (seeds 0..49) to choose the approach of a task without shipped states
TRIAL_SCENES = 8  # scripted trials per rim inset (collect.scene_grasp): its first scenes, seeds 0..7


def collect(
    task: TaskSpec, n: int, *, seed0: int = 0, env: LiberoEnv | None = None, motion: Motion = Motion()
) -> Iterator[Trajectory]:
    """Yield `n` blind scripted rollouts (accepted or not: the caller filters and records).

    Episode k uses seed `seed0 + k` and the task's shipped init state k (cycling when n
    exceeds them; `init_state_id` says which); tasks without shipped states sample placements at
    reset from the seed (`init_state_id` -1). Every episode takes the task's approach
    (`scene_grasp`). Raises UnsupportedTaskError before any rollout when the
    goal is not a pick-and-place the demonstrator performs.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    inits = load_init_states(task)
    own_env = env is None
    env = env or LiberoEnv(task)
    try:
        parse_goal(env.inner, task.instruction)
        grasp = scene_grasp(env, inits, task.step_budget)  # = task_grasp: these are its scenes
        for k in range(n):
            init_id, init = scene_of(inits, k)
            yield rollout(
                env,
                ScriptedDemonstrator(motion, grasp),
                seed=seed0 + k,
                init_state=init,
                init_state_id=init_id,
                step_budget=task.step_budget,
            )
    finally:
        if own_env:
            env.close()


def scene_of(inits: np.ndarray | None, k: int) -> tuple[int, np.ndarray | None]:
    """(init_state_id, init state) of episode k: shipped state k, cycling; (-1, None) samples placements."""
    if inits is None:
        return -1, None
    return k % len(inits), inits[k % len(inits)]


def task_grasp(env: LiberoEnv, task: TaskSpec) -> SceneGrasp:
    """The grasp of every demonstration of `task`: judged on its shipped scenes when it has them,
    whatever placements a recording starts from, so that demos from sampled and shipped scenes
    take one grasp, not two (a bimodal clone, results §8); else on sampled placements."""
    return scene_grasp(env, load_init_states(task), task.step_budget)


def scene_grasp(env: LiberoEnv, inits: np.ndarray | None, step_budget: int) -> SceneGrasp:
    """The grasp every demonstration of a task takes: the approach by cost (`scene_approach`), then
    for a rim grasp the inset by trial. The scripted demonstrator runs on the task's first
    TRIAL_SCENES scenes with each of RIM_INSETS in turn; the first to succeed in all of them is
    kept, else the one that succeeded most (ties to the earlier). The simulator decides because
    the collision boxes cannot: whether a finger lands on a drawer's wall or a grate's bar
    depends on contact they do not model. Trials run without execution noise even when the
    recording adds it: they judge the grasp, not the draws (under DART noise an 8-scene count
    flips between insets that succeed alike without it)."""
    approach = scene_approach(env, inits)
    obs, _ = env.reset(0, scene_of(inits, 0)[1])
    probe = ScriptedDemonstrator(grasp=SceneGrasp(approach))
    probe.reset(env, obs)
    if not probe.spec.rim or probe.spec.grips:
        return SceneGrasp(approach)
    best, best_wins = SceneGrasp(approach), -1
    for inset in RIM_INSETS:
        grasp = SceneGrasp(approach, inset)
        wins = 0
        for k in range(TRIAL_SCENES):
            init_id, init = scene_of(inits, k)
            trial = rollout(env, ScriptedDemonstrator(grasp=grasp), seed=k, init_state=init, init_state_id=init_id,
                            step_budget=step_budget)
            wins += trial.success
        if wins == TRIAL_SCENES:
            return grasp
        if wins > best_wins:
            best, best_wins = grasp, wins
    return best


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
