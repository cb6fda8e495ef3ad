"""Training inputs of the camera-only VLA: its config from the data, and all frames as tensors.

The decoded cameras of every training frame are held once in memory as uint8 (64² × two
cameras: 24.6 kB a frame, 1.2 GB for 50 000 frames) and turned into floats per batch,
with the random-shift augmentation applied there.
"""
from __future__ import annotations

import numpy as np
import torch

from actvla.policy.camera_vla.configuration_camera_vla import CAMERA_KEYS
from actvla.policy.camera_vla.modeling_camera_vla import random_shift
from actvla.policy.camera_vla.processing_camera_vla import CameraFeaturizer
from actvla.policy.data import CameraFrames, chunk_indices
from actvla.policy.featurize import compute_stats
from actvla.policy.text import text_inputs_for
from actvla.policy.tokenizer import WordTokenizer
from schemas.policy import PolicyConfig, TrainPreset


def camera_config(preset: TrainPreset, datasets: list[CameraFrames]) -> PolicyConfig:
    """Vocabulary and normalisation stats (state and actions only) from the training data."""
    m = preset.model
    tasks = sorted({t for d in datasets for t in d.tasks})
    vocab = WordTokenizer.build(tasks, [], m.max_text_len).vocab
    stats = compute_stats(np.concatenate([d.state for d in datasets]), None,
                          np.concatenate([d.action for d in datasets]))
    config = PolicyConfig(model=m, vocab=tuple(vocab), instances=(), stats=stats)
    text = text_inputs_for(config)
    for t in tasks:
        text.check(t)
    return config


class CameraTrainingTensors:
    """Every frame's images, state, instruction row and action-chunk indices; `batch(idx)` as `fit` wants it."""

    def __init__(self, featurizer: CameraFeaturizer, datasets: list[CameraFrames], chunk_len: int, seed: int):
        self.featurizer = featurizer
        self.shift_px = featurizer.config.model.random_shift_px
        self.generator = torch.Generator().manual_seed(seed + 1)
        self.images = torch.from_numpy(np.concatenate(
            [np.stack([np.asarray(d.images[k][d.rows]) for k in CAMERA_KEYS], 1) for d in datasets]))
        self.state = featurizer.state(np.concatenate([d.state for d in datasets]))
        tasks = sorted({t for d in datasets for t in d.tasks})
        row_of = {t: i for i, t in enumerate(tasks)}
        self.texts = featurizer.instructions(tasks)
        self.text_row = torch.tensor([row_of[t] for d in datasets for t in d.tasks], dtype=torch.long)
        self.actions = torch.from_numpy(
            np.concatenate([featurizer.normalize_actions(d.action) for d in datasets]).astype(np.float32))
        idx, pad, offset = [], [], 0
        for d in datasets:
            i, p = chunk_indices(d.episode_index, chunk_len)
            idx.append(i + offset)
            pad.append(p)
            offset += len(d)
        self.chunk_idx = torch.from_numpy(np.concatenate(idx))
        self.chunk_valid = torch.from_numpy(~np.concatenate(pad))

    def __len__(self) -> int:
        return len(self.actions)

    def batch(self, idx: torch.Tensor) -> tuple[dict[str, torch.Tensor], torch.Tensor, torch.Tensor]:
        images = self.images[idx].permute(0, 1, 4, 2, 3).float() / 255.0  # (B, C, 3, H, W)
        inputs = {"images": random_shift(images, self.shift_px, self.generator), "proprio": self.state[idx]}
        inputs.update({k: v[self.text_row[idx]] for k, v in self.texts.items()})
        return inputs, self.actions[self.chunk_idx[idx]], self.chunk_valid[idx]
