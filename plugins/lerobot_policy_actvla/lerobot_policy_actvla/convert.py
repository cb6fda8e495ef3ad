"""Convert between actvla's camera checkpoints and LeRobot's pretrained_model directories.

    python -m lerobot_policy_actvla.convert to-lerobot <actvla checkpoint dir> <out dir>
    python -m lerobot_policy_actvla.convert to-actvla <lerobot pretrained_model dir> <out dir>

The mapping is exact both ways: the network's state dict is the same tensors (LeRobot's keys
carry the prefix `model.`), the config's model fields, vocabulary and stats are the same values,
so one batch gives the same actions through either. `to-actvla` writes an actvla checkpoint
(model.safetensors, config.json, checkpoint.json) that `actvla evaluate --checkpoint <out dir>`
reads; its record names the training dataset(s) of train_config.json when they are on this
machine (so evaluation's scene-overlap check sees them), the steps and seed; lerobot-train does
not keep a final loss, so the record's final_loss is -1 (unknown).
"""
from __future__ import annotations

import argparse
import hashlib
import json
from pathlib import Path

from actvla.manifest.episodes import code_version
from actvla.policy.camera_vla.modeling_camera_vla import CameraVlaPolicy
from actvla.policy.checkpoint import load_policy, read_record, sha256_file, write_checkpoint
from schemas.policy import CheckpointRecord, DatasetSlice, PolicyConfig, TrainPreset
from lerobot_policy_actvla.configuration_actvla_camera import POLICY_TYPE, ActvlaCameraConfig
from lerobot_policy_actvla.modeling_actvla_camera import ActvlaCameraPolicy
from lerobot_policy_actvla.processor_actvla_camera import make_actvla_camera_pre_post_processors

UNKNOWN_LOSS = -1.0


def config_from_actvla(config: PolicyConfig, recipe: TrainPreset | None = None) -> ActvlaCameraConfig:
    """The LeRobot config of an actvla camera PolicyConfig (and, when known, its training recipe)."""
    m = config.model
    if getattr(m, "type", None) != "camera_vla":
        raise ValueError(f"only the camera-only model converts to {POLICY_TYPE}; this config is {type(m).__name__}")
    fields = m.model_dump(exclude={"type", "observation", "chunk_len", "n_execute"})
    fields["cnn_channels"] = list(fields["cnn_channels"])
    train = {}
    if recipe is not None:
        train = dict(loss=recipe.loss, gripper_loss_weight=recipe.gripper_loss_weight, optimizer_lr=recipe.lr,
                     optimizer_weight_decay=recipe.weight_decay, optimizer_grad_clip_norm=recipe.grad_clip,
                     scheduler_warmup_steps=recipe.warmup_steps)
    out = ActvlaCameraConfig(chunk_size=m.chunk_len, n_action_steps=m.n_execute, **fields, **train)
    out.input_features, out.output_features = ActvlaCameraConfig.features_for(m)
    out.set_data(config.vocab, config.stats)
    if out.policy_config() != config:
        raise AssertionError("the converted config does not give back the checkpoint's PolicyConfig")
    return out


def save_lerobot(policy: ActvlaCameraPolicy, out: Path) -> Path:
    """policy.save_pretrained plus its processors: what lerobot-eval --policy.path=<out> loads."""
    out = Path(out)
    policy.save_pretrained(out)
    pre, post = make_actvla_camera_pre_post_processors(policy.config)
    pre.save_pretrained(out)
    post.save_pretrained(out)
    return out


def to_lerobot(checkpoint: Path, out: Path) -> Path:
    """An actvla camera checkpoint (its weights' sha256 checked) as a LeRobot pretrained_model directory."""
    actvla = load_policy(checkpoint)
    if not isinstance(actvla, CameraVlaPolicy):
        raise ValueError(f"{checkpoint} is a {type(actvla).__name__} checkpoint; only the camera-only model converts")
    record = read_record(checkpoint)
    policy = ActvlaCameraPolicy(config_from_actvla(actvla.config, record.recipe))
    policy.model.load_state_dict(actvla.model.state_dict(), strict=True)
    save_lerobot(policy.eval(), out)
    (Path(out) / "actvla_checkpoint.json").write_text(record.model_dump_json(indent=2) + "\n")  # provenance
    return Path(out)


def _train_config(pretrained: Path) -> dict:
    path = Path(pretrained) / "train_config.json"
    return json.loads(path.read_text()) if path.exists() else {}


def _dataset_slices(train: dict) -> tuple[DatasetSlice, ...]:
    """The training dataset of a lerobot-train run, when its root is on this machine."""
    from actvla.policy.data import fingerprint

    ds = train.get("dataset") or {}
    root = ds.get("root")
    if not root or not (Path(root) / "meta" / "info.json").exists():
        return ()
    root = Path(root).resolve()
    info = json.loads((root / "meta" / "info.json").read_text())
    episodes = ds.get("episodes")
    if episodes is None:
        episodes, frames = list(range(int(info["total_episodes"]))), int(info["total_frames"])
    else:
        from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

        meta = LeRobotDatasetMetadata(ds.get("repo_id") or f"local/{root.name}", root=root)
        lengths = dict(zip(meta.episodes["episode_index"], meta.episodes["length"]))
        frames = int(sum(lengths[e] for e in episodes))
    return (DatasetSlice(root=str(root), fingerprint=fingerprint(root), episodes=tuple(int(e) for e in episodes),
                         frames=frames, instances=()),)


def to_actvla(pretrained: Path, out: Path) -> CheckpointRecord:
    """A LeRobot actvla_camera pretrained_model directory as an actvla checkpoint directory."""
    pretrained = Path(pretrained)
    policy = ActvlaCameraPolicy.from_pretrained(pretrained)
    train = _train_config(pretrained)
    steps, seed, batch = int(train.get("steps") or 1), int(train.get("seed") or 0), int(train.get("batch_size") or 1)
    recipe = TrainPreset.model_validate(policy.recipe.model_dump() | {"steps": steps, "batch_size": batch})
    digest = sha256_file(pretrained / "model.safetensors")[:10]
    record = CheckpointRecord(
        checkpoint_id=f"lerobot-{POLICY_TYPE}-seed{seed}-{digest}", path="", sha256="",
        preset=f"lerobot:{POLICY_TYPE}", seed=seed, steps=steps, final_loss=UNKNOWN_LOSS, train_wall_s=0.0,
        samples_per_s=0.0, datasets=_dataset_slices(train), code_version=code_version(), recipe=recipe,
    )
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    return write_checkpoint(Path(out), policy.as_actvla(), record, {})


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m lerobot_policy_actvla.convert", description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    a = sub.add_parser("to-lerobot", help="actvla camera checkpoint -> LeRobot pretrained_model directory")
    a.add_argument("checkpoint", type=Path)
    a.add_argument("out", type=Path)
    b = sub.add_parser("to-actvla", help="LeRobot pretrained_model directory -> actvla checkpoint directory")
    b.add_argument("pretrained", type=Path)
    b.add_argument("out", type=Path)
    args = parser.parse_args(argv)
    if args.command == "to-lerobot":
        print(f"LeRobot {POLICY_TYPE} policy at {to_lerobot(args.checkpoint, args.out)}")
    else:
        record = to_actvla(args.pretrained, args.out)
        print(f"actvla checkpoint {record.checkpoint_id} at {record.path} (sha256 {record.sha256[:12]})")


if __name__ == "__main__":
    main()
