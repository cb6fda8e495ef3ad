"""Phantom objects for training: tokens of objects a frame's scene lacks, where other scenes placed them.

Why: every spatial scene's target is the plate, so a policy trained on the suites can tell the
target from which objects are present (a cookie box and a ramekin mean "the plate") instead of
from the words, and no steering of the words moves it to the stove (notebook/results.md §13). With
phantoms, objects of one scene also appear in the others' frames, and the object set stops
naming the scene. Only the observation changes: the demonstration never touches a phantom, so
the frame's action labels still hold. A phantom's category is never one the frame's dataset
has, so a demonstration's object stays the only one of its kind.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch

from actvla.policy.data import DatasetFrames
from actvla.policy.featurize import Featurizer, object_poses, placed
from actvla.policy.tokenizer import instance_words

POSES_PER_INSTANCE = 1024  # initial poses kept per instance to draw phantoms from


class DistractorBank:
    """Every training instance's initial poses and identity, and which instances may haunt which dataset."""

    def __init__(self, featurizer: Featurizer, datasets: Sequence[DatasetFrames], per_frame: int, seed: int = 0):
        if per_frame < 1:
            raise ValueError(f"per_frame is {per_frame}: a bank adds at least one phantom slot (use no bank for none)")
        rng = np.random.default_rng(seed)
        recorded: dict[str, list[np.ndarray]] = {}
        for d in datasets:  # each episode's first frame: objects at rest where the scene placed them
            first = np.flatnonzero(np.r_[True, np.diff(d.episode_index) != 0])
            poses = object_poses({"observation.objects": d.objects[first]})
            for j, name in enumerate(d.instances):
                there = poses[:, j][placed(poses[:, j])]
                if len(there):
                    recorded.setdefault(name, []).append(there)
        self.names = sorted(recorded)
        banks = []
        for name in self.names:
            poses = np.concatenate(recorded[name])
            banks.append(poses[rng.choice(len(poses), min(POSES_PER_INSTANCE, len(poses)), replace=False)])
        self.counts = torch.tensor([len(b) for b in banks])
        self.poses = np.zeros((len(banks), int(self.counts.max()), 7), dtype=np.float32)
        for i, b in enumerate(banks):
            self.poses[i, : len(b)] = b
        self.identity = featurizer.instance_tensors(self.names)
        self.allowed = torch.tensor(  # (datasets, instances): a category the dataset lacks
            [[_category(n) not in {_category(m) for m in d.instances} for n in self.names] for d in datasets],
            dtype=torch.bool,
        )
        self.per_frame = min(per_frame, len(self.names))
        self.featurizer = featurizer

    def add(
        self, inputs: Mapping[str, torch.Tensor], eef: torch.Tensor, dataset_row: torch.Tensor, gen: torch.Generator
    ) -> dict[str, torch.Tensor]:
        """`inputs` with `per_frame` more object slots: 0..per_frame of them (uniform) phantoms of distinct
        instances the row's dataset may be haunted by, each at one of its initial poses; `eef` (B, 3) metres."""
        b, k = len(dataset_row), self.per_frame
        allowed = self.allowed[dataset_row]
        scores = torch.rand(b, len(self.names), generator=gen).masked_fill(~allowed, -1.0)
        choice = scores.topk(k, dim=1).indices  # distinct instances per row
        wanted = torch.arange(k)[None, :] < torch.randint(0, k + 1, (b, 1), generator=gen)
        on = wanted & allowed.gather(1, choice)
        which = (torch.rand(b, k, generator=gen) * self.counts[choice]).long()
        poses = self.poses[choice.numpy(), which.numpy()]
        features, _ = self.featurizer.object_tokens(poses, eef.numpy())
        out = dict(inputs)
        out["objects"] = torch.cat([inputs["objects"], torch.from_numpy(features) * on[..., None]], 1)
        out["object_mask"] = torch.cat([inputs["object_mask"], on], 1)
        for key, value in self.identity.items():
            out[key] = torch.cat([inputs[key], value[choice]], 1)
        return out


def _category(name: str) -> tuple[str, ...]:
    return tuple(instance_words(name)) or (name,)
