"""The recording of a LeRobot checkpoint's synthetic episodes: the format of the dataset it was trained on.

Its accepted rollouts are retrained on with lerobot-train beside that dataset (training.py), so
they are recorded as that dataset is, derived from the checkpoint rather than set by hand:

- cameras: those the checkpoint reads (the env's `observation.images.image` is the agentview,
  `observation.images.image2` the wrist camera, after the spec's `rename`), each under the name its
  training data gave it: the checkpoint's input feature name, mapped back through the
  `rename_map` of its `train_config.json` (lerobot-train renamed the dataset's names to the
  policy's with it);
- image size: the checkpoint's declared input image shape (the public LeRobot LIBERO datasets: 256²);
- fps label: the training dataset's `meta/info.json` where that dataset is on this machine
  (train_config's `dataset.root`, else `$HF_LEROBOT_HOME/<repo_id>`), else LIBERO's control rate, 20;
- render profile: the policy's renderer (`policy.inputs`: stock, robosuite's own, as LIBERO's data was
  rendered); AV1 video.

`recording_for(policy, cfg)` is the one place synthesis takes it (actvla.synthesis.run.synthesize):
a config that left `recording` unset gets it; one that set another recording is refused, naming
what differs.
"""
from __future__ import annotations

import json
from pathlib import Path

from actvla.policy.lerobot_vla.observations import ENV_KEYS
from actvla.policy.lerobot_vla.training import read_train_config, training_dataset_root
from schemas.recording import CAMERA_NAMES, FPS, IMAGE_KEYS, RecordingConfig
from schemas.synthesis import SynthesisConfig


def lerobot_recording(policy) -> RecordingConfig:
    """The recording config of a LeRobotVlaPolicy's synthetic episodes (module docstring)."""
    inputs = policy.lerobot.config.input_features
    train = read_train_config(policy.directory) or {}
    dataset_name = {policy_key: data_key for data_key, policy_key in (train.get("rename_map") or {}).items()}
    cameras, keys = [], []
    for camera in CAMERA_NAMES:
        env_key = ENV_KEYS[IMAGE_KEYS[camera]]
        key = policy.rename_map.get(env_key, env_key)
        if key in inputs:
            cameras.append(camera)
            keys.append(dataset_name.get(key, key))
    default = [IMAGE_KEYS[c] for c in cameras]
    return RecordingConfig(image_size=policy.inputs.image_size, cameras=tuple(cameras),
                           camera_keys=() if keys == default else tuple(keys), fps=_training_fps(train),
                           storage="video", render_profile=policy.inputs.render_profile)


def _training_fps(train: dict) -> int:
    root = training_dataset_root(train) if train else None
    info = None if root is None else root / "meta" / "info.json"
    return int(json.loads(info.read_text())["fps"]) if info is not None and info.is_file() else FPS


def recording_for(policy, cfg: SynthesisConfig) -> SynthesisConfig:
    """`cfg` with the recording a LeRobot checkpoint's synthetic episodes need; other policies' configs unchanged.

    A config that set `recording` explicitly and differently is refused: those episodes could not be trained
    on beside the checkpoint's own data, and nothing downstream would say why."""
    from actvla.policy.lerobot_vla.policy import LeRobotVlaPolicy

    if not isinstance(policy, LeRobotVlaPolicy):
        return cfg
    want = lerobot_recording(policy)
    if "recording" not in cfg.model_fields_set:
        return cfg.model_copy(update={"recording": want})
    if cfg.recording != want:
        have, need = cfg.recording.model_dump(), want.model_dump()
        diff = ", ".join(f"{k}={have[k]!r} (needs {need[k]!r})" for k in need if have[k] != need[k])
        raise ValueError(
            f"the LeRobot checkpoint {Path(policy.directory)} records its synthetic episodes in the format of the "
            f"data it was trained on, and this synthesis config sets another recording: {diff}. Leave "
            "SynthesisConfig.recording unset (on the command line: drop --no-cameras) and it is derived from the "
            "checkpoint (docs/lerobot_vla.md)")
    return cfg
