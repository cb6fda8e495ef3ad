"""Frame dicts (LeRobot feature names) -> the model's normalised input tensors.

One code path for training (whole datasets at once) and acting (one frame), so the
policy sees the same numbers in both. A frame batch is a mapping with
`task` (str or list of str), `observation.state` (B, 8), `observation.joint_pos` (B, 7),
`observation.objects` (B, 7·N) and `instances` (the N instance names of
`observation.objects`, in feature order); with `finger_motion`, also `previous.observation.state`
(B, 8): the state one control step earlier (the frame's own at an episode's first frame). Optional `observation.images.image` /
`observation.images.wrist_image` (B, 3, H, W) floats in [0, 1] for image models.
"""
from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
import torch

from actvla.policy.text import text_inputs_for
from schemas.policy import FeatureStats, ModelConfig, PolicyConfig

POSE_DIM = 7  # x, y, z, qx, qy, qz, qw
CAMERA_KEYS = ("observation.images.image", "observation.images.wrist_image")
PREVIOUS_STATE = "previous.observation.state"
FINGERS = slice(6, 8)  # observation.state: hand position 3, axis-angle 3, the two finger joints
_STD_FLOOR = 1e-3
BASE_OBJECT_FEATURES = 10  # normalised position 3 + quaternion 4 + position relative to the hand 3


def object_feature_count(model: ModelConfig) -> int:
    """Width of an object token's features: quaternion, position relative to the hand and sin/cos of it per
    band, plus the normalised table position and its sin/cos unless positions='hand'."""
    per_position = 3 + 6 * model.position_bands
    return 4 + per_position * (2 if model.positions == "absolute" else 1)


def proprio_feature_count(model: ModelConfig) -> int:
    """Width of the proprio token's features (see proprio_array)."""
    hand_pos = 3 if model.positions == "hand" else 0
    fingers = FINGERS.stop - FINGERS.start if model.finger_motion else 0
    return model.state_dim - hand_pos + (model.joint_dim if model.use_joint_pos else 0) + fingers


def band_frequencies(bands: int) -> np.ndarray:
    """The Fourier bands' frequencies: 2, 4, ... 2^bands cycles per metre."""
    return 2.0 ** np.arange(1, bands + 1, dtype=np.float32)


def fourier_features(positions: np.ndarray, bands: int) -> np.ndarray:
    """sin/cos of 2π·f·x for f in band_frequencies; (..., P) metres -> (..., 2·P·bands)."""
    if bands == 0:
        return positions[..., :0]
    angles = 2 * np.pi * positions[..., :, None] * band_frequencies(bands)
    return np.concatenate([np.sin(angles), np.cos(angles)], axis=-1).reshape(*positions.shape[:-1], -1)


def proprio_array(batch: Mapping, model: ModelConfig) -> np.ndarray:
    """observation.state (its first 3 values, the hand's position, dropped when positions='hand'), then
    observation.joint_pos when use_joint_pos, then the fingers' motion since the previous step when finger_motion."""
    state = np.atleast_2d(np.asarray(batch["observation.state"], dtype=np.float32))
    parts = [state[:, 3:] if model.positions == "hand" else state]
    if model.use_joint_pos:
        parts.append(np.atleast_2d(np.asarray(batch["observation.joint_pos"], dtype=np.float32)))
    if model.finger_motion:
        previous = np.atleast_2d(np.asarray(batch[PREVIOUS_STATE], dtype=np.float32))
        parts.append(state[:, FINGERS] - previous[:, FINGERS])
    return np.concatenate(parts, axis=-1)


def object_poses(batch: Mapping) -> np.ndarray:
    """(B, N, 7) poses; quaternions made sign-canonical (qw >= 0) since q and -q are one rotation."""
    flat = np.atleast_2d(np.asarray(batch["observation.objects"], dtype=np.float32))
    poses = flat.reshape(flat.shape[0], -1, POSE_DIM).copy()
    flip = poses[..., 6:7] < 0
    poses[..., 3:7] = np.where(flip, -poses[..., 3:7], poses[..., 3:7])
    return poses


def placed(poses: np.ndarray) -> np.ndarray:
    """(...) mask of the poses (..., 7) of instances in the scene: the recorder writes an absent one as
    zeros, quaternion (0, 0, 0, 0)."""
    return np.isfinite(poses).all(axis=-1) & (np.abs(poses[..., 3:7]).sum(-1) > 0.5)


def compute_stats(proprio: np.ndarray, positions: np.ndarray | None, actions: np.ndarray) -> FeatureStats:
    """proprio (F, P), positions (M, 3) of present instances (None: a model without object tokens), actions (F, 7)."""
    pos = None if positions is None else positions[np.isfinite(positions).all(axis=1)]
    return FeatureStats(
        proprio_mean=tuple(proprio.mean(0).tolist()),
        proprio_std=tuple(np.maximum(proprio.std(0), _STD_FLOOR).tolist()),
        object_pos_mean=None if pos is None else tuple(pos.mean(0).tolist()),
        object_pos_std=None if pos is None else tuple(np.maximum(pos.std(0), _STD_FLOOR).tolist()),
        action_mean=tuple(actions.mean(0).tolist()),
        action_std=tuple(np.maximum(actions.std(0), _STD_FLOOR).tolist()),
    )


class Featurizer:
    """Turns frame batches into tensors for ActVlaModel, using a checkpoint's vocab and stats."""

    def __init__(self, config: PolicyConfig):
        self.config = config
        self.text = text_inputs_for(config)
        self._instance_ids = {name: i + 1 for i, name in enumerate(config.instances)}  # 0 = unseen
        s = config.stats
        self._proprio = (np.asarray(s.proprio_mean, np.float32), np.asarray(s.proprio_std, np.float32))
        self._pos = (np.asarray(s.object_pos_mean, np.float32), np.asarray(s.object_pos_std, np.float32))
        self._action = (np.asarray(s.action_mean, np.float32), np.asarray(s.action_std, np.float32))

    def shifted(self, inputs: Mapping[str, torch.Tensor], delta: torch.Tensor) -> dict[str, torch.Tensor]:
        """The observation tensors of the same scenes moved by `delta` (B, 3) metres, hand and objects
        together: what `observation` gives for the moved poses, computed from the features. Positions
        relative to the hand are unchanged, so the delta actions that label a frame still hold; with
        positions='hand' nothing else is seen, and the features are those of the unmoved scene."""
        bands = self.config.model.position_bands
        out = dict(inputs)
        if self.config.model.positions == "hand":
            return out
        eef_std = torch.from_numpy(self._proprio[1][:3])
        out["proprio"] = torch.cat([inputs["proprio"][:, :3] + delta / eef_std, inputs["proprio"][:, 3:]], dim=-1)
        objects = inputs["objects"].clone()
        objects[..., :3] += (delta / torch.from_numpy(self._pos[1]))[:, None, :]
        if bands:  # sin/cos of the three absolute coordinates, [sin f_1..f_B, cos f_1..f_B] per coordinate
            fourier = objects[..., BASE_OBJECT_FEATURES:BASE_OBJECT_FEATURES + 6 * bands].unflatten(-1, (3, 2, bands))
            freqs = torch.from_numpy(band_frequencies(bands))
            phase = 2 * torch.pi * delta[:, None, :, None] * freqs  # (B, 1, 3, bands)
            sin, cos = fourier[..., 0, :], fourier[..., 1, :]
            moved = torch.stack([sin * phase.cos() + cos * phase.sin(), cos * phase.cos() - sin * phase.sin()], dim=-2)
            objects[..., BASE_OBJECT_FEATURES:BASE_OBJECT_FEATURES + 6 * bands] = moved.flatten(-3)
        out["objects"] = objects * inputs["object_mask"][..., None]
        return out

    def instructions(self, tasks: Sequence[str]) -> dict[str, torch.Tensor]:
        """Text inputs per task: 'text' ids or 'text_emb' states, and 'text_mask' (which slots are filled)."""
        return self.text.instructions(tasks)

    def instance_tensors(self, instances: Sequence[str]) -> dict[str, torch.Tensor]:
        """Identity inputs of the instances: their category words ('object_words' or 'object_text_emb') and
        (N,) learned-identity ids ('object_names')."""
        names = torch.tensor([self._instance_ids.get(n, 0) for n in instances], dtype=torch.long)
        return {**self.text.instances(instances), "object_names": names}

    def observation(self, batch: Mapping) -> dict[str, torch.Tensor]:
        """Observation tensors (everything but text) for a batch sharing one instance list."""
        m = self.config.model
        missing = [k for k in ("observation.state", "observation.objects", "instances") if k not in batch]
        if m.use_joint_pos and "observation.joint_pos" not in batch:
            missing.append("observation.joint_pos")
        if m.finger_motion and PREVIOUS_STATE not in batch:
            missing.append(PREVIOUS_STATE)
        if missing:
            raise ValueError(f"frame batch lacks {missing}; build it like PolicyController.frame_batch")
        proprio = proprio_array(batch, m)
        if proprio.shape[-1] != len(self._proprio[0]):
            raise ValueError(
                f"proprio has {proprio.shape[-1]} values but the checkpoint expects {len(self._proprio[0])} "
                "(observation.state 8, less the hand's position 3 when positions='hand', + observation.joint_pos 7 "
                "when use_joint_pos, + the fingers' motion 2 when finger_motion)"
            )
        poses = object_poses(batch)
        instances = list(batch["instances"])
        if poses.shape[1] != len(instances):
            raise ValueError(f"observation.objects holds {poses.shape[1]} poses but {len(instances)} instance names")
        eef = np.asarray(batch["observation.state"], dtype=np.float32).reshape(poses.shape[0], -1)[:, :3]
        objects, present = self.object_tokens(poses, eef)
        b = poses.shape[0]
        out = {
            "proprio": torch.from_numpy((proprio - self._proprio[0]) / self._proprio[1]),
            "objects": torch.from_numpy(objects),
            "object_mask": torch.from_numpy(present),
            **{k: v.expand(b, *v.shape) for k, v in self.instance_tensors(instances).items()},
        }
        if m.observation == "image":
            missing = [k for k in CAMERA_KEYS if k not in batch]
            if missing:
                raise ValueError(f"image model needs {missing} in the batch; record datasets with cameras")
            out["images"] = torch.stack([torch.as_tensor(batch[k], dtype=torch.float32) for k in CAMERA_KEYS], 1)
        return out

    def object_tokens(self, poses: np.ndarray, eef: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(features (B, N, object_feature_count) float32, present (B, N)) of world poses (B, N, 7) seen
        from the hand at `eef` (B, 3) metres; an absent instance's features are zeros."""
        m = self.config.model
        present = placed(poses)
        eef = eef[:, None, :]
        rel = (poses[..., :3] - eef) / self._pos[1]
        if m.positions == "hand":
            objects = np.concatenate([poses[..., 3:7], rel, fourier_features(poses[..., :3] - eef, m.position_bands)], -1)
        else:
            pos_n = (poses[..., :3] - self._pos[0]) / self._pos[1]
            metres = np.concatenate([poses[..., :3], poses[..., :3] - eef], axis=-1)
            objects = np.concatenate([pos_n, poses[..., 3:7], rel, fourier_features(metres, m.position_bands)], -1)
        return np.where(present[..., None], np.nan_to_num(objects), 0.0).astype(np.float32), present

    def __call__(self, batch: Mapping) -> dict[str, torch.Tensor]:
        tasks = batch["task"]
        tasks = [tasks] if isinstance(tasks, str) else list(tasks)
        out = self.observation(batch)
        if len(tasks) == 1 and out["proprio"].shape[0] > 1:
            tasks = tasks * out["proprio"].shape[0]
        return {**out, **self.instructions(tasks)}

    def normalize_actions(self, actions: np.ndarray) -> np.ndarray:
        return normalize_actions(actions, self._action, self.config.model.gripper)

    def unnormalize_actions(self, outputs: np.ndarray) -> np.ndarray:
        return unnormalize_actions(outputs, self._action, self.config.model.gripper)


def normalize_actions(actions: np.ndarray, stats: tuple[np.ndarray, np.ndarray], gripper: str) -> np.ndarray:
    """Training targets; with gripper='classify' the gripper channel becomes 1 (close) / 0 (open)."""
    out = (actions - stats[0]) / stats[1]
    if gripper == "classify":
        out[..., -1] = (actions[..., -1] > 0).astype(out.dtype)
    return out


def unnormalize_actions(outputs: np.ndarray, stats: tuple[np.ndarray, np.ndarray], gripper: str) -> np.ndarray:
    """Model outputs -> env actions; a gripper logit becomes the command +1 (close) / -1 (open)."""
    actions = outputs * stats[1] + stats[0]
    if gripper == "classify":
        actions[..., -1] = np.where(outputs[..., -1] > 0, 1.0, -1.0)
    return actions

