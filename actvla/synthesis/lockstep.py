"""Lockstep rollouts: several envs of one task stepped together, one batched policy forward per query.

All envs reset together and execute one action per step, so they re-plan at the same step
and share the query index i of the steering schedule: one steered, batched forward serves
all of them. An env leaves the batch when it succeeds, its controller gives up, or it
raises; the others go on. Steps are `LiberoEnv.step`'s fast path, so a controller sees the
observation evaluation and the recorded demonstrations show (robosuite's, sampled one substep
before the step ends). Each env's result is the same Trajectory `actvla.sim.rollout.rollout`
would give, so recording replays it exactly.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

from actvla.demonstrator import ScriptedDemonstrator
from actvla.policy.controller import PolicyController, checked_n_execute
from actvla.policy.steering import TextSteering
from actvla.sim.env import LiberoEnv
from actvla.sim.rollout import ACTION_DIM
from schemas.episode import Trajectory, Verdict

Observe = Callable[[int], dict]


@dataclass(frozen=True)
class Start:
    """How one env's episode starts (the episode's identity with the actions)."""

    seed: int
    init_state: np.ndarray | None
    init_state_id: int


class BatchController(Protocol):
    """Drives n envs in lockstep. `act` gets the indices still running and each one's current observation by index."""

    def begin(self, n: int) -> None: ...

    def reset(self, i: int, env: LiberoEnv, obs: dict) -> None: ...

    def act(self, active: list[int], observe: Observe) -> np.ndarray: ...

    def gave_up(self, i: int) -> str: ...


class SteeredPolicyBatch:
    """A policy on n envs of one task: per query one (optionally steered) forward over the running envs."""

    def __init__(self, policy, instruction: str, steering: TextSteering | None, n_execute: int | None = None,
                 switch: tuple[int, str] | None = None):
        """`switch=(q, instruction)`: the prompt-switch baseline, `instruction` from query q on (PolicyController)."""
        self.policy = policy
        self.instruction = instruction
        self.steering = steering
        self.switch = switch
        self.n_execute = checked_n_execute(policy, n_execute, steering)
        self.queries = 0

    def begin(self, n: int) -> None:
        self._frames: list[PolicyController | None] = [None] * n  # builds each env's frame like evaluation does
        self._plans: list[list[np.ndarray]] = [[] for _ in range(n)]
        self.queries = 0

    def reset(self, i: int, env: LiberoEnv, obs: dict) -> None:
        frames = PolicyController(self.policy, self.instruction, n_execute=self.n_execute, switch=self.switch)
        frames.reset(env, obs)
        self._frames[i] = frames

    def act(self, active: list[int], observe: Observe) -> np.ndarray:
        replan = [i for i in active if not self._plans[i]]
        if replan:
            for i in replan:  # the frames' prompt follows the shared query count
                self._frames[i].queries = self.queries
            chunks = self._query([self._frames[i].frame_batch(observe(i)) for i in replan])
            for i, chunk in zip(replan, chunks):
                self._plans[i] = list(chunk[: self.n_execute])
            self.queries += 1
        actions = np.stack([np.clip(self._plans[i].pop(0), -1.0, 1.0) for i in active])
        remember_before_replans(self._frames, self._plans, active, observe)
        return actions

    def _query(self, frames: list[dict]) -> np.ndarray:
        batch = stack_frames(frames)
        if self.steering is None:
            return self.policy.predict_chunk(batch)
        with self.policy.steer(self.steering.deltas(self.queries), mode=self.steering.mode):
            return self.policy.predict_chunk(batch)

    def gave_up(self, i: int) -> str:
        return ""


class ScriptedBatch:
    """The scripted demonstrator on each env (it reads privileged poses every step)."""

    def begin(self, n: int) -> None:
        self._controllers = [ScriptedDemonstrator() for _ in range(n)]

    def reset(self, i: int, env: LiberoEnv, obs: dict) -> None:
        self._controllers[i].reset(env, obs)

    def act(self, active: list[int], observe: Observe) -> np.ndarray:
        return np.stack([self._controllers[i].act(observe(i)) for i in active])

    def gave_up(self, i: int) -> str:
        return self._controllers[i].gave_up


class OneEnv:
    """A BatchController on a single env, as the rollout Controller protocol (actvla.sim.rollout) has it."""

    def __init__(self, batch: BatchController):
        self.batch = batch

    @property
    def gave_up(self) -> str:
        return self.batch.gave_up(0)

    def reset(self, env: LiberoEnv, obs: dict) -> None:
        self.batch.begin(1)
        self.batch.reset(0, env, obs)

    def act(self, obs: dict) -> np.ndarray:
        return self.batch.act([0], lambda i: obs)[0]


def remember_before_replans(
    frames: Sequence[PolicyController], plans: Sequence[list], active: list[int], observe: Observe
) -> None:
    """Each env that re-plans at the next step keeps this step's state (PolicyController.remember); the
    observation is built only for a policy that reads it."""
    for i in active:
        if not plans[i] and frames[i].reads_previous:
            frames[i].remember(observe(i))


def stack_frames(frames: list[dict]) -> dict:
    """Batches of one (PolicyController.frame_batch) of the same task -> one batch."""
    first = frames[0]
    out = {k: np.concatenate([f[k] for f in frames]) for k, v in first.items() if isinstance(v, np.ndarray)}
    out["task"] = [f["task"] for f in frames]
    out["instances"] = first["instances"]
    return out


def lockstep_rollouts(
    envs: Sequence[LiberoEnv], controller: BatchController, starts: Sequence[Start], step_budget: int
) -> list[Trajectory]:
    """One episode per start (envs[i] runs starts[i]); never raises for episode errors."""
    if step_budget <= 0:
        raise ValueError(f"step_budget must be positive, got {step_budget}")
    if len(starts) > len(envs):
        raise ValueError(f"{len(starts)} episodes need as many envs, got {len(envs)}")
    n = len(starts)
    runs = [_Run(envs[i], starts[i], step_budget) for i in range(n)]
    controller.begin(n)
    for i, run in enumerate(runs):
        run.guard(lambda: run.reset(controller, i))
    for _ in range(step_budget):
        for i, run in enumerate(runs):
            reason = run.active and controller.gave_up(i)
            if reason:
                run.finish(Verdict.FAILED, reason)
        active = [i for i, run in enumerate(runs) if run.active]
        if not active:
            break
        try:
            actions = controller.act(active, lambda i: runs[i].observe())
        except Exception as exc:  # the shared forward failed: every running episode ends with it
            for i in active:
                runs[i].finish(Verdict.EXCEPTION, f"{type(exc).__name__}: {exc}")
            break
        for i, action in zip(active, actions):
            runs[i].guard(lambda: runs[i].step(action))
    return [run.trajectory() for run in runs]


class _Run:
    """One env's episode inside a lockstep batch."""

    def __init__(self, env: LiberoEnv, start: Start, step_budget: int):
        self.env, self.start, self.step_budget = env, start, step_budget
        self.start_state = np.asarray(start.init_state if start.init_state is not None else [], dtype=np.float64)
        self.actions: list[np.ndarray] = []
        self.obs: dict | None = None
        self.active = False
        self.success, self.verdict, self.reason = False, Verdict.OVER_BUDGET, ""
        self.final_state: np.ndarray | None = None

    def reset(self, controller: BatchController, i: int) -> None:
        self.obs, self.start_state = self.env.reset(self.start.seed, self.start.init_state)
        self.active = True
        controller.reset(i, self.env, self.obs)

    def observe(self) -> dict:
        return self.obs

    def step(self, action) -> None:
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (ACTION_DIM,) or not np.all(np.isfinite(a)):
            raise ValueError(f"controller returned {a!r}; expected {ACTION_DIM} finite values in [-1, 1]")
        a = np.clip(a, -1.0, 1.0)
        self.actions.append(a)
        result = self.env.step(a)
        self.obs = result.obs
        if result.success:
            self.finish(Verdict.ACCEPTED, "")
            self.success = True

    def guard(self, fn) -> None:
        try:
            fn()
        except Exception as exc:  # an episode that crashes is a recorded outcome
            self.finish(Verdict.EXCEPTION, f"{type(exc).__name__}: {exc}")

    def finish(self, verdict: Verdict, reason: str) -> None:
        self.active = False
        self.verdict, self.reason = verdict, reason
        try:
            self.final_state = self.env.sim_state()
        except Exception:
            self.final_state = np.zeros(0)

    def trajectory(self) -> Trajectory:
        if self.final_state is None:  # ran out of budget while active
            self.finish(Verdict.OVER_BUDGET, self.env.over_budget_reason(self.step_budget))
        return Trajectory(
            suite=self.env.task.suite, task=self.env.task.instruction, seed=self.start.seed,
            init_state_id=self.start.init_state_id, init_state=self.start_state,
            actions=np.asarray(self.actions, dtype=np.float64).reshape(-1, ACTION_DIM), final_state=self.final_state,
            success=self.success, step_budget=self.step_budget, verdict=self.verdict, reason=self.reason,
        )
