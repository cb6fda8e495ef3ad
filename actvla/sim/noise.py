"""Executed-action noise for scripted demonstrations (DART: Laskey et al., 2017).

The demonstrator's clean action is the label; a perturbed copy is what the simulator
executes. The perturbation is a Gaussian offset on the hand's translation (and optionally
rotation), redrawn every `hold_steps` steps; the gripper command is never perturbed.
Deterministic per episode seed, so a staged noisy rollout replays bitwise like any other.
"""
from __future__ import annotations

import numpy as np

from schemas.config import ActionNoise

_STREAM = 0xDA27  # keeps the noise stream apart from anything else seeded with the episode seed


class ExecutionNoise:
    """Perturbs one episode's actions: `perturb(step, label) -> executed`."""

    def __init__(self, spec: ActionNoise, seed: int):
        self.spec = spec
        self._rng = np.random.default_rng([seed, _STREAM])
        self._offset = np.zeros(7)

    def perturb(self, step: int, label: np.ndarray) -> np.ndarray:
        if step % self.spec.hold_steps == 0:
            self._offset = np.concatenate([
                self._rng.normal(0.0, self.spec.translation_std, 3),
                self._rng.normal(0.0, self.spec.rotation_std, 3) if self.spec.rotation_std else np.zeros(3),
                [0.0],
            ])
        return np.clip(label + self._offset, -1.0, 1.0)
