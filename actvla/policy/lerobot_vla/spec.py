"""Policy specs `lerobot:/path/to/checkpoint[?options]` and the provenance record of a LeRobot checkpoint.

Every stage takes a checkpoint path; `actvla.policy.checkpoint.load_policy` / `read_record` hand
a spec (or a directory that is a LeRobot checkpoint: config.json of a LeRobot policy type and
no actvla checkpoint.json) to this package. Options, as a URL query:

- `device=cuda` (default cpu; also cuda:1, mps), `dtype=bfloat16|float32` (default: the
  checkpoint's config);
- `rename=a:b,c:d`: observation keys renamed before the policy reads them, as lerobot-eval's
  `--rename_map` (the env gives observation.images.image, observation.images.image2, observation.state);
- `tokenizer=/dir`: a local tokenizer directory instead of the one the saved preprocessor names
  (a checkpoint's own `tokenizer/` subdirectory is used when present);
- `text_len=N`: only the first N language slots are text slots (actvla.policy.lerobot_vla.policy);
- `vlm=/dir` (SmolVLA): a local directory of its VLM's config and processor files instead of
  `vlm_model_name` (a checkpoint's own `vlm/` subdirectory is used when present).

The spec survives the stages' `Path(...).resolve()` (which prefixes the working directory):
everything after the last `lerobot:` is the spec. A LeRobot checkpoint has no checkpoint.json,
so its record is built from its files: `sha256` hashes the sha256 of each file that decides its
behaviour (model.safetensors, config.json, the saved pre/post-processors and their statistics,
the tiny-architecture file of a test checkpoint and the files of its own `vlm/` directory, whose config
builds a SmolVLA's VLM); the training fields actvla would have
recorded are zeros, and `checkpoint_id` is `lerobot-<type>-<sha256[:12]>`.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from urllib.parse import parse_qsl

from schemas.lerobot import LEROBOT_PREFIX
from schemas.policy import CheckpointRecord

ACTVLA_RECORD = "checkpoint.json"
LEROBOT_TYPES = ("pi05", "pi0", "smolvla", "pi0_fast")
OPTIONS = ("device", "dtype", "rename", "tokenizer", "text_len", "vlm")


@dataclass(frozen=True)
class LeRobotSpec:
    directory: Path
    device: str = "cpu"
    dtype: str | None = None
    rename_map: tuple[tuple[str, str], ...] = ()
    tokenizer: str | None = None
    text_len: int | None = None
    vlm: str | None = None
    options: dict = field(default_factory=dict, compare=False)


def parse_spec(spec: str | Path) -> LeRobotSpec | None:
    """The LeRobot spec in `spec`, or None when it names no LeRobot checkpoint (an actvla checkpoint dir)."""
    text = str(spec)
    if LEROBOT_PREFIX in text:
        rest = text[text.rindex(LEROBOT_PREFIX) + len(LEROBOT_PREFIX):]
        path, _, query = rest.partition("?")
        options = dict(parse_qsl(query, keep_blank_values=True, strict_parsing=bool(query)))
        unknown = sorted(set(options) - set(OPTIONS))
        if unknown:
            raise ValueError(f"unknown option(s) {unknown} in policy spec {text!r}; known: {', '.join(OPTIONS)}")
        renames = []
        for pair in filter(None, options.get("rename", "").split(",")):
            old, sep, new = pair.partition(":")
            if not sep or not old or not new:
                raise ValueError(f"rename option {pair!r} in {text!r} must be old_key:new_key")
            renames.append((old, new))
        return LeRobotSpec(
            directory=Path(path).expanduser().resolve(), device=options.get("device", "cpu"),
            dtype=options.get("dtype") or None, rename_map=tuple(renames), tokenizer=options.get("tokenizer") or None,
            text_len=int(options["text_len"]) if options.get("text_len") else None, vlm=options.get("vlm") or None,
            options=options,
        )
    directory = Path(spec)
    if is_lerobot_checkpoint(directory):
        return LeRobotSpec(directory=directory.resolve())
    return None


def is_lerobot_checkpoint(directory: Path) -> bool:
    """A directory with a LeRobot policy's config.json and no actvla checkpoint.json."""
    directory = Path(directory)
    config = directory / "config.json"
    if (directory / ACTVLA_RECORD).exists() or not config.is_file():
        return False
    try:
        return json.loads(config.read_text()).get("type") in LEROBOT_TYPES
    except (ValueError, AttributeError):
        return False


def behaviour_files(directory: Path) -> list[Path]:
    """The files whose content decides what the checkpoint does, in a fixed order."""
    from actvla.policy.lerobot_vla.tiny import TINY_FILE, VLM_DIR

    directory = Path(directory)
    required = [directory / "model.safetensors", directory / "config.json"]
    for path in required:
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: {directory} is not a LeRobot checkpoint directory "
                                    "(…/pretrained_model with config.json and model.safetensors)")
    processors = sorted(p for p in directory.glob("policy_*processor*") if p.is_file())
    tiny = [directory / TINY_FILE] if (directory / TINY_FILE).is_file() else []
    vlm = sorted(p for p in (directory / VLM_DIR).rglob("*") if p.is_file())
    return required + processors + tiny + vlm


@lru_cache(maxsize=64)
def _digest(listing: tuple[tuple[str, str, int, int], ...]) -> str:
    from actvla.policy.checkpoint import sha256_file

    lines = [f"{name} {sha256_file(Path(p))}" for name, p, _, _ in listing]
    return hashlib.sha256("\n".join(lines).encode()).hexdigest()


def checkpoint_sha256(directory: Path) -> str:
    """sha256 over the sha256 of each behaviour file (cached per process while sizes and mtimes stay)."""
    listing = tuple((p.relative_to(directory).as_posix(), str(p), p.stat().st_size, p.stat().st_mtime_ns)
                    for p in behaviour_files(directory))
    return _digest(listing)


def lerobot_record(spec: LeRobotSpec) -> CheckpointRecord:
    """The CheckpointRecord the stages' provenance reads, built from a LeRobot checkpoint's files."""
    import lerobot

    from actvla.policy.lerobot_vla.training_data import training_data

    directory = spec.directory
    sha = checkpoint_sha256(directory)
    kind = json.loads((directory / "config.json").read_text()).get("type", "lerobot")
    train = directory / "train_config.json"
    trained = json.loads(train.read_text()) if train.is_file() else {}
    return CheckpointRecord(
        checkpoint_id=f"lerobot-{kind}-{sha[:12]}", path=str(directory), sha256=sha, preset=f"lerobot:{kind}",
        seed=int(trained.get("seed") or 0), steps=int(trained.get("steps") or 0), final_loss=0.0, train_wall_s=0.0,
        samples_per_s=0.0, datasets=training_data(directory),
        code_version=f"lerobot {getattr(lerobot, '__version__', '?')}",
    )


def load_lerobot_policy(spec: LeRobotSpec):
    """The adapter (actvla.policy.lerobot_vla.policy.LeRobotVlaPolicy) of a spec."""
    from actvla.policy.lerobot_vla.policy import LeRobotVlaPolicy

    return LeRobotVlaPolicy(spec.directory, device=spec.device, dtype=spec.dtype, rename_map=dict(spec.rename_map),
                            tokenizer=spec.tokenizer, text_len=spec.text_len, vlm=spec.vlm)
