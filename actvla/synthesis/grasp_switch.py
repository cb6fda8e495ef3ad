"""Grasp-switch steering: relabel's hand-over to B, triggered by what the robot feels instead of what the simulator knows.

Relabel switches from A's instruction to B's once the composed object stands a few cm above its
lowest height: a simulator pose no camera-only policy has. This strategy switches on the hand
alone (observation.state, the proprioception every policy reads): once the fingers have stopped
apart on something (wider than an empty closed hand, narrower than an open one) and the hand stands
`lift_m` above where they began to close, A's skill has grasped and lifted whatever it grasped, and B's instruction
takes over to carry it. Nothing of the observation is rewritten: the policy sees what it always sees.
"""
from __future__ import annotations

import numpy as np

from actvla.demonstrator.controller import OPEN_GAP
from actvla.policy.controller import PolicyController, checked_n_execute
from actvla.policy.featurize import FINGERS
from actvla.sim.env import LiberoEnv
from actvla.synthesis.grasp_map import STOPPED_M
from actvla.synthesis.lockstep import Observe, remember_before_replans, stack_frames

EMPTY_GAP = 0.0025  # finger gap (m) below which a closed hand holds nothing (empty: 0.0015; a bowl's rim: ≥ 0.0037)


class HandLift:
    """Whether one hand has grasped something and lifted it `lift_m`, from its proprioceptive state alone."""

    def __init__(self, lift_m: float):
        self.lift_m = lift_m
        self._gap: float | None = None
        self._lowest: float | None = None  # the hand's lowest height since its fingers began to close

    def observe(self, state: np.ndarray) -> bool:
        """Called once per query with observation.state (hand position first, the finger joints at FINGERS).

        The rise counts from the lowest height since the fingers left the open hand's gap, not since they
        stopped: a policy often lifts while its fingers are still settling on the object."""
        state = np.asarray(state, dtype=np.float64).reshape(-1)
        gap = float(state[FINGERS.start] - state[FINGERS.start + 1])
        stopped = self._gap is not None and abs(gap - self._gap) < STOPPED_M
        self._gap = gap
        if not EMPTY_GAP < gap < OPEN_GAP:  # an open hand, or one closed on nothing: no grasp to lift
            self._lowest = None
            return False
        z = float(state[2])
        self._lowest = z if self._lowest is None else min(self._lowest, z)
        return stopped and z - self._lowest >= self.lift_m


class GraspSwitchBatch:
    """A policy on n lockstep envs of one composed task: A's instruction until that env's hand has lifted what it
    grasped, then B's. Envs in either phase share one batched forward (the prompt is per row)."""

    def __init__(self, policy, prompt_a: str, prompt_b: str, lift_m: float, n_execute: int | None = None):
        self.policy, self.prompts, self.lift_m = policy, (prompt_a, prompt_b), lift_m
        self.n_execute = checked_n_execute(policy, n_execute, None)

    def begin(self, n: int) -> None:
        self._frames: list[PolicyController | None] = [None] * n
        self._plans: list[list[np.ndarray]] = [[] for _ in range(n)]
        self._hands = [HandLift(self.lift_m) for _ in range(n)]
        self.in_b = [False] * n

    def reset(self, i: int, env: LiberoEnv, obs: dict) -> None:
        frames = PolicyController(self.policy, self.prompts[0], n_execute=self.n_execute)
        frames.reset(env, obs)
        self._frames[i] = frames

    def act(self, active: list[int], observe: Observe) -> np.ndarray:
        replan = [i for i in active if not self._plans[i]]
        if replan:
            batch = []
            for i in replan:
                frame = self._frames[i].frame_batch(observe(i))
                if not self.in_b[i] and self._hands[i].observe(frame["observation.state"][0]):
                    self.in_b[i] = True
                batch.append({**frame, "task": self.prompts[self.in_b[i]]})
            for i, chunk in zip(replan, self.policy.predict_chunk(stack_frames(batch))):
                self._plans[i] = list(chunk[: self.n_execute])
        actions = np.stack([np.clip(self._plans[i].pop(0), -1.0, 1.0) for i in active])
        remember_before_replans(self._frames, self._plans, active, observe)
        return actions

    def gave_up(self, i: int) -> str:
        return ""
