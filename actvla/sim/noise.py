"""Executed-action noise for scripted demonstrations (DART: Laskey et al., 2017).

The demonstrator's clean action is the label; a perturbed copy is what the simulator
executes. The perturbation is a Gaussian offset on the hand's translation (and optionally
rotation), redrawn every `hold_steps` steps; the gripper command is never perturbed.
With `grasp_miss`, an episode drawn to miss executes the label's first closing with the hand
lifted (MISS_LIFT for MISS_STEPS steps): the fingers close above the object, and the
demonstrator's labels from there are its recovery. Deterministic per episode seed, so a
staged noisy rollout replays bitwise like any other.
"""
from __future__ import annotations

import numpy as np

from schemas.config import ActionNoise

_STREAM = 0xDA27  # keeps the noise stream apart from anything else seeded with the episode seed
MISS_LIFT = np.array([0.0, 0.0, 1.0])  # executed translation while a miss is drawn: straight up at full speed
MISS_STEPS = 3


class ExecutionNoise:
    """Perturbs one episode's actions: `perturb(step, label) -> executed`."""

    def __init__(self, spec: ActionNoise, seed: int):
        self.spec = spec
        self._rng = np.random.default_rng([seed, _STREAM])
        self._offset = np.zeros(7)
        # a stream of its own: the translation offsets stay those of the same noise without misses
        self.misses = bool(spec.grasp_miss) and np.random.default_rng([seed, _STREAM, 1]).random() < spec.grasp_miss
        self._lift_left = 0
        self._closed_before = False

    def perturb(self, step: int, label: np.ndarray) -> np.ndarray:
        if step % self.spec.hold_steps == 0:
            self._offset = np.concatenate([
                self._rng.normal(0.0, self.spec.translation_std, 3),
                self._rng.normal(0.0, self.spec.rotation_std, 3) if self.spec.rotation_std else np.zeros(3),
                [0.0],
            ])
        executed = label + self._offset
        if self.misses and not self._closed_before and label[6] > 0:  # the label's first closing
            self._lift_left = MISS_STEPS
        self._closed_before = self._closed_before or label[6] > 0
        if self._lift_left:
            self._lift_left -= 1
            executed[:3] = MISS_LIFT
        return np.clip(executed, -1.0, 1.0)
