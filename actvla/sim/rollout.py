"""Blind rollouts and exact replays.

A rollout runs without cameras (fast) and keeps only what re-simulation needs: the seed,
the pre-settle start state and the actions. Recording then replays it with cameras on and
checks that the simulator ends in the bitwise-equal state with the same success, so a
dataset never holds frames of an episode that did not happen.

Replay is a generator rather than a list of frames: with cameras on, a 200-step episode is
hundreds of MB of images, and the recorder writes each frame as it comes. The verdict can
only be known once the last action ran, so the iterable `Replay` exposes it as `.check`
after it is exhausted; the recorder discards (or never finalises) the episode when the
check fails. `verify_replay` is the convenience for callers that want the frames in memory.
"""
from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from actvla.sim.env import LiberoEnv
from actvla.sim.noise import ExecutionNoise
from schemas.config import ActionNoise
from schemas.episode import Trajectory, Verdict

ACTION_DIM = 7


@runtime_checkable
class Controller(Protocol):
    """What a rollout drives: the scripted demonstrator now, a (steered) policy later.

    `reset` is called once per episode after the env settled (the env is passed so a
    privileged controller can read object poses; a policy ignores it); `act` returns one
    7-d OSC_POSE delta action. Optionally, a controller that knows it cannot finish sets an
    attribute `gave_up` to a non-empty reason; the rollout then ends with verdict `failed`.
    """

    def reset(self, env: LiberoEnv, obs: dict) -> None: ...

    def act(self, obs: dict) -> np.ndarray: ...


def rollout(
    env: LiberoEnv,
    controller: Controller,
    *,
    seed: int,
    init_state: np.ndarray | None,
    init_state_id: int,
    step_budget: int,
    noise: ActionNoise | None = None,
) -> Trajectory:
    """Run one episode blind until success, give-up or budget; never raises for episode errors.

    With `noise`, the simulator executes perturbed actions and the controller's own become the
    trajectory's `labels` (see actvla.sim.noise).
    """
    if step_budget <= 0:
        raise ValueError(f"step_budget must be positive, got {step_budget}")
    start_state = np.asarray(init_state if init_state is not None else [], dtype=np.float64)
    actions: list[np.ndarray] = []
    labels: list[np.ndarray] = []
    perturbation = ExecutionNoise(noise, seed) if noise is not None else None
    success, verdict, reason = False, Verdict.OVER_BUDGET, ""
    try:
        obs, start_state = env.reset(seed, init_state)
        controller.reset(env, obs)
        for _ in range(step_budget):
            gave_up = getattr(controller, "gave_up", "")
            if gave_up:
                verdict, reason = Verdict.FAILED, gave_up
                break
            label = _checked_action(controller.act(obs))
            action = label if perturbation is None else perturbation.perturb(len(actions), label)
            labels.append(label)
            actions.append(action)
            result = env.step(action)
            obs = result.obs
            if result.success:
                success, verdict, reason = True, Verdict.ACCEPTED, ""
                break
        else:
            reason = env.over_budget_reason(step_budget)
        final_state = env.sim_state()
    except Exception as exc:  # an episode that crashes is a recorded outcome, not a crash of the stage
        verdict, reason = Verdict.EXCEPTION, f"{type(exc).__name__}: {exc}"
        final_state = _state_or_empty(env)
    return Trajectory(
        suite=env.task.suite,
        task=env.task.instruction,
        seed=seed,
        init_state_id=init_state_id,
        init_state=start_state,
        actions=np.asarray(actions, dtype=np.float64).reshape(-1, ACTION_DIM),
        labels=None if noise is None else np.asarray(labels, dtype=np.float64).reshape(-1, ACTION_DIM),
        execution_noise="" if noise is None else noise.key,
        final_state=final_state,
        success=success,
        step_budget=step_budget,
        verdict=verdict,
        reason=reason,
    )


def _checked_action(action) -> np.ndarray:
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape != (ACTION_DIM,) or not np.all(np.isfinite(a)):
        raise ValueError(f"controller returned {a!r}; expected {ACTION_DIM} finite values in [-1, 1]")
    return np.clip(a, -1.0, 1.0)


def _state_or_empty(env: LiberoEnv) -> np.ndarray:
    try:
        return env.sim_state()
    except Exception:
        return np.zeros(0)


@dataclass(frozen=True)
class ReplayCheck:
    """Whether a replay reproduced its trajectory; `reason` says what differed."""

    ok: bool
    reason: str
    success: bool


class Replay:
    """Re-simulates a trajectory, yielding (obs before the action, action) one step at a time.

    Iterate it once; afterwards `check` tells whether the final simulator state is
    bitwise equal to the recorded one and the success predicate agrees.
    """

    def __init__(self, env: LiberoEnv, traj: Trajectory):
        if traj.init_state.size == 0:
            raise ValueError(
                f"trajectory of {traj.task!r} (seed {traj.seed}) has no start state "
                f"(verdict {traj.verdict}: {traj.reason}); only rollouts that reset can be replayed"
            )
        if env.task.instruction != traj.task:
            raise ValueError(f"replaying {traj.task!r} in an env of task {env.task.instruction!r}")
        self._env = env
        self._traj = traj
        self._check: ReplayCheck | None = None

    def __iter__(self) -> Iterator[tuple[dict, np.ndarray]]:
        if self._check is not None:
            raise RuntimeError("a Replay can be iterated only once; create a new one")
        traj = self._traj
        obs, start = self._env.reset(traj.seed, traj.init_state)
        if not np.array_equal(start, traj.init_state):
            self._check = ReplayCheck(False, "start state differs from the recorded one (different scene or assets?)", False)
            return
        for action in traj.actions:
            yield obs, action
            obs = self._env.step(action).obs
        self._check = self._compare()

    def _compare(self) -> ReplayCheck:
        traj = self._traj
        success = self._env.check_success()
        final = self._env.sim_state()
        if final.shape != traj.final_state.shape or not np.array_equal(final, traj.final_state):
            n = int(np.sum(final != traj.final_state)) if final.shape == traj.final_state.shape else -1
            return ReplayCheck(False, f"final simulator state differs ({n} of {final.size} values)", success)
        if success != traj.success:
            return ReplayCheck(False, f"success {success} on replay, {traj.success} in the rollout", success)
        return ReplayCheck(True, "", success)

    @property
    def check(self) -> ReplayCheck:
        if self._check is None:
            raise RuntimeError("replay not finished: iterate it to the end before reading .check")
        return self._check


def replay(env: LiberoEnv, traj: Trajectory) -> Replay:
    """Stream a trajectory's frames (env may render); read `.check` after the loop."""
    return Replay(env, traj)


def verify_replay(env: LiberoEnv, traj: Trajectory) -> tuple[list[tuple[dict, np.ndarray]], ReplayCheck]:
    """Replay holding every (obs, action) pair in memory; fine for short episodes and tests."""
    run = Replay(env, traj)
    frames = list(run)
    return frames, run.check
