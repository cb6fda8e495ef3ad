"""The recording of a LeRobot checkpoint's synthetic episodes: the format of the dataset it was trained on.

Its accepted rollouts are retrained on with lerobot-train beside that dataset (training.py), so
they are recorded as that dataset is, derived from the checkpoint's files (no weights are loaded)
rather than set by hand:

- cameras: those the checkpoint reads (the env's `observation.images.image` is the agentview,
  `observation.images.image2` the wrist camera, after the rename of the spec, else of its saved
  preprocessor), each under the name its training data gave it: the checkpoint's input feature
  name, mapped back through the `rename_map` of its `train_config.json` (lerobot-train renamed the
  dataset's names to the policy's with it);
- image size: the checkpoint's declared input image shape (the public LeRobot LIBERO datasets: 256²);
- fps label: the training dataset's `meta/info.json` where that dataset is on this machine
  (train_config's `dataset.root`, else `$HF_LEROBOT_HOME/<repo_id>`), else LIBERO's control rate, 20;
- render profile: the adapter's renderer (observations.RENDER_PROFILE: stock, robosuite's own, as LIBERO's
  data was rendered); AV1 video.

`recording_for(location, cfg)` is the one derivation: synthesis calls it (actvla.synthesis.run.synthesize)
and so does the flow before it plans; a config that left `recording` unset gets it, one that set another
recording is refused, naming what differs.
"""
from __future__ import annotations

import json
from pathlib import Path

from actvla.policy.lerobot_vla.observations import ENV_KEYS, RENDER_PROFILE, check_features
from actvla.policy.lerobot_vla.spec import LeRobotSpec, parse_spec
from actvla.policy.lerobot_vla.training import read_train_config, training_dataset_root
from schemas.recording import CAMERA_NAMES, FPS, IMAGE_KEYS, RecordingConfig
from schemas.synthesis import SynthesisConfig

RENAME_STEP = "rename_observations_processor"  # the registry name of LeRobot's RenameObservationsProcessorStep


def lerobot_recording(spec: LeRobotSpec) -> RecordingConfig:
    """The recording config of a LeRobot checkpoint's synthetic episodes (module docstring)."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    config = json.loads((spec.directory / "config.json").read_text())
    inputs = {k: PolicyFeature(type=FeatureType[v["type"]], shape=tuple(v["shape"]))
              for k, v in (config.get("input_features") or {}).items()}
    rename = dict(spec.rename_map) or saved_rename_map(spec.directory)
    image_size = check_features(inputs, rename, config.get("type", "lerobot"))
    train = read_train_config(spec.directory) or {}
    dataset_name = {policy_key: data_key for data_key, policy_key in (train.get("rename_map") or {}).items()}
    cameras, keys = [], []
    for camera in CAMERA_NAMES:
        env_key = ENV_KEYS[IMAGE_KEYS[camera]]
        key = rename.get(env_key, env_key)
        if key in inputs:
            cameras.append(camera)
            keys.append(dataset_name.get(key, key))
    default = [IMAGE_KEYS[c] for c in cameras]
    return RecordingConfig(image_size=image_size, cameras=tuple(cameras),
                           camera_keys=() if keys == default else tuple(keys), fps=_training_fps(train),
                           storage="video", render_profile=RENDER_PROFILE)


def saved_rename_map(directory: Path) -> dict[str, str]:
    """The rename map of the checkpoint's saved preprocessor (what the adapter applies without a spec rename)."""
    saved = json.loads((Path(directory) / "policy_preprocessor.json").read_text())
    for step in saved.get("steps", []):
        if step.get("registry_name") == RENAME_STEP:
            return dict((step.get("config") or {}).get("rename_map") or {})
    return {}


def _training_fps(train: dict) -> int:
    root = training_dataset_root(train) if train else None
    info = None if root is None else root / "meta" / "info.json"
    return int(json.loads(info.read_text())["fps"]) if info is not None and info.is_file() else FPS


def recording_for(location: str | Path, cfg: SynthesisConfig) -> SynthesisConfig:
    """`cfg` with the recording a LeRobot checkpoint's synthetic episodes need (`location`: a spec or a
    checkpoint directory); other checkpoints' configs unchanged.

    A config that set `recording` explicitly and differently is refused: those episodes could not be trained
    on beside the checkpoint's own data, and nothing downstream would say why."""
    spec = parse_spec(location)
    if spec is None:
        return cfg
    want = lerobot_recording(spec)
    if "recording" not in cfg.model_fields_set:
        return cfg.model_copy(update={"recording": want})
    if cfg.recording != want:
        have, need = cfg.recording.model_dump(), want.model_dump()
        diff = ", ".join(f"{k}={have[k]!r} (needs {need[k]!r})" for k in need if have[k] != need[k])
        raise ValueError(
            f"the LeRobot checkpoint {spec.directory} records its synthetic episodes in the format of the "
            f"data it was trained on, and this synthesis config sets another recording: {diff}. Leave "
            "SynthesisConfig.recording unset (on the command line: drop --no-cameras) and it is derived from the "
            "checkpoint (docs/lerobot_vla.md)")
    return cfg
