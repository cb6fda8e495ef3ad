"""Frame batches -> the camera-only model's input tensors, and its outputs -> env actions.

It takes exactly `OBSERVATION_KEYS` from a batch (two cameras, observation.state, the
instruction); anything else a frame carries (object poses, joint positions) is never read.
Images arrive as the controller builds them, (B, 3, H, W) floats in [0, 1], or as the
frame cache stores them, (B, H, W, 3) uint8.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import torch

from actvla.policy.camera_vla.configuration_camera_vla import CAMERA_KEYS, OBSERVATION_KEYS, STATE_KEY
from actvla.policy.featurize import normalize_actions, unnormalize_actions
from actvla.policy.text import text_inputs_for
from schemas.policy import PolicyConfig


class CameraFeaturizer:
    def __init__(self, config: PolicyConfig):
        self.config = config
        self.text = text_inputs_for(config)
        s = config.stats
        self._state = (np.asarray(s.proprio_mean, np.float32), np.asarray(s.proprio_std, np.float32))
        self._action = (np.asarray(s.action_mean, np.float32), np.asarray(s.action_std, np.float32))

    def instructions(self, tasks: Sequence[str]) -> dict[str, torch.Tensor]:
        return self.text.instructions(tasks)

    def images(self, frames: Sequence[np.ndarray | torch.Tensor]) -> torch.Tensor:
        """(B, n_cameras, 3, H, W) floats in [0, 1] from one array per camera."""
        size = self.config.model.image_size
        out = []
        for key, f in zip(CAMERA_KEYS, frames):
            t = torch.as_tensor(np.asarray(f))
            if t.dtype == torch.uint8:  # (B, H, W, 3) as stored
                t = t.permute(0, 3, 1, 2).float() / 255.0
            if tuple(t.shape[1:]) != (3, size, size):
                raise ValueError(f"{key} images have shape {tuple(t.shape[1:])}; the checkpoint reads (3, {size}, "
                                 f"{size}): record or render the cameras at {size}x{size}")
            out.append(t.float())
        return torch.stack(out, 1)

    def state(self, state: np.ndarray) -> torch.Tensor:
        state = np.atleast_2d(np.asarray(state, dtype=np.float32))
        if state.shape[-1] != len(self._state[0]):
            raise ValueError(f"{STATE_KEY} has {state.shape[-1]} values; the checkpoint reads {len(self._state[0])}")
        return torch.from_numpy((state - self._state[0]) / self._state[1])

    def __call__(self, batch: Mapping) -> dict[str, torch.Tensor]:
        missing = [k for k in OBSERVATION_KEYS if k not in batch]
        if missing:
            raise ValueError(f"frame batch lacks {missing}: the camera-only policy reads {list(OBSERVATION_KEYS)} "
                             "(build the env with render=True at the checkpoint's image size)")
        proprio = self.state(batch[STATE_KEY])
        tasks = [batch["task"]] if isinstance(batch["task"], str) else list(batch["task"])
        if len(tasks) == 1 and len(proprio) > 1:
            tasks = tasks * len(proprio)
        return {"images": self.images([batch[k] for k in CAMERA_KEYS]), "proprio": proprio,
                **self.instructions(tasks)}

    def normalize_actions(self, actions: np.ndarray) -> np.ndarray:
        return normalize_actions(actions, self._action, self.config.model.gripper)

    def unnormalize_actions(self, outputs: np.ndarray) -> np.ndarray:
        return unnormalize_actions(outputs, self._action, self.config.model.gripper)
