"""Checkpoint directory: model.safetensors + config.json + checkpoint.json (record) + loss curve.

Written into a temporary sibling and renamed into place, so a directory that exists is
complete. Loading checks the config against the code and the weights against the
recorded sha256 before a policy is built.

`read_record` and `load_policy` also take a LeRobot π0/π0.5 checkpoint: a spec
`lerobot:/path/to/checkpoint[?device=cuda&dtype=bfloat16...]` or a directory holding a LeRobot
policy's config.json and no checkpoint.json (actvla.policy.lerobot_vla, docs/lerobot_vla.md).
"""
from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

from safetensors.torch import load_file, save_file

from actvla.files import replaced_directory
from actvla.policy.actvla_vla.configuration_actvla_vla import load_config, save_config
from actvla.policy.actvla_vla.modeling_actvla_vla import ActVlaModel, ActVlaPolicy
from actvla.policy.camera_vla.modeling_camera_vla import CameraVlaModel, CameraVlaPolicy
from actvla.policy.prefix import PrefixPolicy
from schemas.policy import CameraModelConfig, CheckpointRecord, ModelConfig, PolicyConfig

WEIGHTS_FILE = "model.safetensors"
RECORD_FILE = "checkpoint.json"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_checkpoint(directory: Path, policy: PrefixPolicy, record: CheckpointRecord, extra_files: dict[str, Path]) -> CheckpointRecord:
    """Atomically create `directory`; returns the record with path and sha256 filled in."""
    directory = Path(directory)
    with replaced_directory(directory) as tmp:
        weights = tmp / WEIGHTS_FILE
        save_file({k: v.contiguous() for k, v in policy.model.state_dict().items()}, str(weights))
        save_config(policy.config, tmp)
        for name, src in extra_files.items():
            shutil.copyfile(src, tmp / name)
        record = record.model_copy(update={"path": str(directory.resolve()), "sha256": sha256_file(weights)})
        (tmp / RECORD_FILE).write_text(record.model_dump_json(indent=2) + "\n")
    return record


def _lerobot_spec(directory):
    from actvla.policy.lerobot_vla.spec import parse_spec

    return parse_spec(directory)


def read_record(directory: Path) -> CheckpointRecord:
    spec = _lerobot_spec(directory)
    if spec is not None:
        from actvla.policy.lerobot_vla.spec import lerobot_record

        return lerobot_record(spec)
    path = Path(directory) / RECORD_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: {directory} is not a complete actvla checkpoint")
    return CheckpointRecord.model_validate(json.loads(path.read_text()))


def verified_record(directory: Path) -> CheckpointRecord:
    """The record of an actvla checkpoint whose weights hash to what it says; raises on altered weights."""
    record = read_record(directory)
    weights = Path(directory) / WEIGHTS_FILE
    digest = sha256_file(weights)
    if digest != record.sha256:
        raise ValueError(f"{weights} has sha256 {digest[:12]}…, the record says {record.sha256[:12]}…: altered weights")
    return record


def build_policy(config: PolicyConfig) -> PrefixPolicy:
    """An untrained policy of the model type the config names."""
    if isinstance(config.model, CameraModelConfig):
        return CameraVlaPolicy(config, CameraVlaModel(config.model, len(config.vocab)))
    return ActVlaPolicy(config, ActVlaModel(config.model, len(config.vocab), len(config.instances)))


def load_policy(directory: Path, expect: ModelConfig | CameraModelConfig | None = None) -> PrefixPolicy:
    """Rebuild the policy of a checkpoint; refuses a mismatching config or altered weights."""
    spec = _lerobot_spec(directory)
    if spec is not None:
        if expect is not None:
            raise ValueError(f"{directory} is a LeRobot checkpoint; it has no actvla model config to compare")
        from actvla.policy.lerobot_vla.spec import load_lerobot_policy

        return load_lerobot_policy(spec)
    directory = Path(directory)
    config = load_config(directory, expect)
    record = verified_record(directory)
    weights = directory / WEIGHTS_FILE
    policy = build_policy(config)
    state = load_file(str(weights))
    try:
        policy.model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise ValueError(f"weights in {weights} do not match its config.json: {exc}") from exc
    policy.model.eval()
    return policy
