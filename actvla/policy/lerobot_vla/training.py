"""Retraining a LeRobot checkpoint with its own recipe: lerobot-train, from its weights, on the dataset it was
trained on plus a chain's accepted synthetic episodes.

- The recipe is the checkpoint's `train_config.json` (lerobot-train saves it in `pretrained_model/`
  beside `config.json`): optimizer, scheduler, steps, batch size, seed, `rename_map`, dataset options,
  as it was trained. A checkpoint without one is refused: its recipe is unknown, and lerobot-train's
  defaults (100 000 steps, batch 8) are not it. `LeRobotRetrainConfig.overrides` depart from it on purpose.
- The data. lerobot-train 0.6.1 takes one dataset (`DatasetConfig.repo_id` is one string; a list raises
  NotImplementedError in `TrainPipelineConfig.validate` and `make_dataset`), so the original dataset
  (train_config's `dataset.root`, else `$HF_LEROBOT_HOME/<repo_id>`) and the synthetic episodes are merged
  into one LeRobot v3 dataset in the workspace by lerobot's `aggregate_datasets`, each source first cut
  to the episodes taken (`delete_episodes`) and the features the policy trains on (`remove_feature`:
  its inputs under their dataset names, and `action`), in the original's metadata (feature names,
  robot type). The merge is built in a temporary directory and renamed into place, so a reader sees no
  dataset or the whole one.
- lerobot-train runs in its own process (`python -m actvla.policy.lerobot_vla.train_main`: lerobot's
  `main` after the transformers shim, and a tiny test checkpoint's architecture), with `policy.path` =
  the checkpoint (its weights), the spec's device, no wandb, no hub, no env evaluation (the evaluate
  stage's job), `HF_HUB_OFFLINE=1`. It writes into a temporary directory renamed into place when it
  exits 0, so a run directory that exists holds a finished training; the run's name hashes the start,
  its sources and the overrides, so a rerun finds it instead of training again.
- The result is `lerobot:<run>/train/checkpoints/<step>/pretrained_model` with the start spec's options;
  its record is `read_record`'s (the hash of its files), whose datasets are the merge's sources (the start's
  dataset and the synthetic episodes: training_data.py, written beside the weights, since lerobot-train saw
  only the merged copy). It is entered in the workspace's `checkpoints` table like a checkpoint `train` made.
"""
from __future__ import annotations

import copy
import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence
from urllib.parse import urlencode

from schemas.lerobot import LeRobotRetrainConfig
from schemas.policy import CheckpointRecord

TRAIN_CONFIG = "train_config.json"
RUNS_DIR = "lerobot_train"  # <workspace>/lerobot_train/<run>/{dataset,train,lerobot_train.log}
CARRIED = ("actvla_tiny.json", "tokenizer", "vlm")  # files the adapter reads beside LeRobot's, kept with the weights
LEROBOT_DEFAULTS = ("timestamp", "frame_index", "episode_index", "index", "task_index")
EMPTY_CAMERA = "observation.images.empty_camera_"


@dataclass(frozen=True)
class Source:
    """A LeRobot dataset to train on: all its episodes (`episodes` None) or those indices."""

    root: Path
    episodes: tuple[int, ...] | None = None


@dataclass(frozen=True)
class LeRobotRetraining:
    spec: str  # the retrained checkpoint's `lerobot:` spec, with the start's options
    record: CheckpointRecord
    recorded: bool  # an earlier run trained it: nothing was trained now


def read_train_config(directory: Path) -> dict | None:
    """The checkpoint's train_config.json as a dict, None when it has none."""
    path = Path(directory) / TRAIN_CONFIG
    return json.loads(path.read_text()) if path.is_file() else None


def training_dataset_root(train: dict) -> Path:
    """Where the dataset of a train config lies on this machine (lerobot's own lookup: root, else the cache)."""
    from lerobot.utils.constants import HF_LEROBOT_HOME

    dataset = train.get("dataset") or {}
    return Path(dataset["root"]).expanduser() if dataset.get("root") else HF_LEROBOT_HOME / str(dataset.get("repo_id"))


def recipe_of(directory: Path, cfg: LeRobotRetrainConfig = LeRobotRetrainConfig()) -> dict:
    """The checkpoint's train config, refused with the fix when it has none, its dataset is not here, or `cfg`
    overrides a field it does not have."""
    directory = Path(directory)
    train = read_train_config(directory)
    if train is None:
        raise ValueError(
            f"the LeRobot checkpoint {directory} has no {TRAIN_CONFIG}, so the recipe it was trained with is unknown "
            "and it cannot be retrained with it (lerobot-train's defaults are not that recipe). lerobot-train saves "
            f"one beside config.json in every checkpoints/<step>/pretrained_model: copy the {TRAIN_CONFIG} of the run "
            "that trained it into the checkpoint directory")
    root = training_dataset_root(train)
    if not (root / "meta" / "info.json").is_file():
        raise ValueError(
            f"the dataset the checkpoint {directory} was trained on ({(train.get('dataset') or {}).get('repo_id')!r}, "
            f"looked for at {root}) is not on this machine: download it there (hf download "
            "--repo-type dataset <repo_id> --local-dir <root>) or set dataset.root in its train_config.json")
    train_config(train, cfg, "check", root, root)
    return train


def training_features(checkpoint: Path, train: dict) -> tuple[str, ...]:
    """The dataset features the policy trains on: its inputs under their dataset names (its train config's
    rename_map maps dataset names to the policy's) and the action, plus LeRobot's index features."""
    config = json.loads((Path(checkpoint) / "config.json").read_text())
    dataset_name = {new: old for old, new in (train.get("rename_map") or {}).items()}
    inputs = [dataset_name.get(k, k) for k in config.get("input_features", {}) if not k.startswith(EMPTY_CAMERA)]
    return tuple(dict.fromkeys([*inputs, *config.get("output_features", {"action": None}), *LEROBOT_DEFAULTS]))


# -- the merged dataset ---------------------------------------------------------------------------
def merge_datasets(sources: Sequence[Source], keep: Sequence[str], dest: Path, repo_id: str) -> Path:
    """One LeRobot v3 dataset at `dest` of `sources` (the first one's metadata), each cut to its episodes and
    to the features `keep`. Built beside `dest` and renamed into place: `dest` is whole or absent; a
    dataset already at `dest` is returned as it is."""
    dest = Path(dest)
    if (dest / "meta" / "info.json").is_file():
        return dest
    from lerobot.datasets import aggregate_datasets

    work = dest.with_name(f".{dest.name}.tmp")
    shutil.rmtree(work, ignore_errors=True)  # a killed merge's (the caller holds the run's lock)
    work.mkdir(parents=True)
    first = _info(sources[0].root)
    parts = [_cut(s, keep, first, work / f"part-{i}", f"{repo_id}-part-{i}") for i, s in enumerate(sources)]
    aggregate_datasets(repo_ids=[f"{repo_id}-part-{i}" for i in range(len(parts))], aggr_repo_id=repo_id,
                       roots=parts, aggr_root=work / "merged")
    _fsync_tree(work / "merged")
    os.rename(work / "merged", dest)
    _fsync_dir(dest.parent)
    shutil.rmtree(work, ignore_errors=True)
    return dest


def _info(root: Path) -> dict:
    return json.loads((Path(root) / "meta" / "info.json").read_text())


def _cut(source: Source, keep: Sequence[str], first: dict, out: Path, repo_id: str) -> Path:
    """`source` as the merge takes it: its episodes, the features `keep` in the first source's metadata. The
    source itself where nothing changes; otherwise a copy under `out` (the source is never written)."""
    info = _info(source.root)
    missing = [k for k in keep if k not in info["features"]]
    if missing:
        raise ValueError(f"{source.root} lacks feature(s) {missing} that the policy trains on: it was not recorded "
                         "in the format of the checkpoint's training data (docs/lerobot_vla.md, recording)")
    _check_compatible(source.root, info, first, keep)
    held = set(range(info["total_episodes"]))
    if source.episodes is not None and (not source.episodes or not set(source.episodes) <= held):
        raise ValueError(f"episodes {list(source.episodes)} of {source.root} are not among its {len(held)}: name "
                         "at least one it holds, or leave the dataset out")
    drop_episodes = sorted(held - set(source.episodes)) if source.episodes is not None else []
    extra = [k for k in info["features"] if k not in keep]
    if not drop_episodes and not extra and _relabelled(info, first, keep) == info:
        return Path(source.root)
    from lerobot.datasets import LeRobotDataset, delete_episodes, remove_feature

    dataset = LeRobotDataset(repo_id, root=source.root)
    if drop_episodes:
        dataset = delete_episodes(dataset, drop_episodes, output_dir=out / "episodes", repo_id=repo_id)
    if extra:
        dataset = remove_feature(dataset, extra, output_dir=out / "features", repo_id=repo_id)
    root = Path(dataset.root)
    if root == Path(source.root):
        shutil.copytree(source.root, out / "copy")
        root = out / "copy"
    (root / "meta" / "info.json").write_text(json.dumps(_relabelled(_info(root), first, keep), indent=4))
    return root


def _check_compatible(root: Path, info: dict, first: dict, keep: Sequence[str]) -> None:
    """Refuse a source the merge cannot take beside the first, naming what differs and why."""
    if info["fps"] != first["fps"]:
        raise ValueError(
            f"{root} is labelled {info['fps']} fps and the checkpoint's training data {first['fps']}: the merge needs "
            "one fps. Synthetic episodes take the training dataset's label when it is on this machine while they "
            "are recorded (docs/lerobot_vla.md): record them again with it there")
    for key in keep:
        a, b = info["features"][key], first["features"][key]
        same = (a["dtype"], list(a["shape"])) == (b["dtype"], list(b["shape"]))
        if same and a["dtype"] == "video":
            ours, theirs = (_video_format(f) for f in (a, b))
            same, detail = ours == theirs, f"video {ours} vs {theirs}"
        else:
            detail = f"{a['dtype']} {list(a['shape'])} vs {b['dtype']} {list(b['shape'])}"
        if not same:
            raise ValueError(f"feature {key!r} of {root} differs from the checkpoint's training data ({detail}): "
                             "they cannot be merged into one dataset for lerobot-train")


def _video_format(feature: dict) -> dict:
    from lerobot.configs import VIDEO_ENCODER_INFO_KEYS

    return {k: v for k, v in (feature.get("info") or {}).items() if k not in VIDEO_ENCODER_INFO_KEYS}


def _relabelled(info: dict, first: dict, keep: Sequence[str]) -> dict:
    """`info` with the first source's robot type and feature names (metadata only: same dtypes and shapes)."""
    out = copy.deepcopy(info)
    out["robot_type"] = first.get("robot_type")
    for key in keep:
        if key in out["features"]:
            out["features"][key]["names"] = first["features"][key].get("names")
    return out


def _fsync_tree(root: Path) -> None:
    for path in sorted(Path(root).rglob("*"), reverse=True):
        if path.is_file():
            with open(path, "rb") as fh:
                os.fsync(fh.fileno())
        else:
            _fsync_dir(path)
    _fsync_dir(Path(root))


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# -- lerobot-train ----------------------------------------------------------------------------------
def retrain(workspace: Path, spec, synthetic: dict[Path, Sequence[int]], cfg: LeRobotRetrainConfig = LeRobotRetrainConfig(),
            *, progress: bool = True, num_threads: int | None = None) -> LeRobotRetraining:
    """lerobot-train with the checkpoint's recipe from its weights on its training dataset plus the `synthetic`
    episodes ({dataset root: indices}), or the run an earlier call finished (module docstring). `spec`: the
    start's LeRobotSpec; `num_threads`: the trainer process's torch threads (default: torch's)."""
    import lerobot

    from actvla.manifest.checkpoints import record_checkpoint
    from actvla.manifest.db import open_manifest
    from actvla.policy.checkpoint import read_record
    from actvla.policy.lerobot_vla.spec import checkpoint_sha256
    from actvla.policy.lerobot_vla.training_data import TRAINING_DATA_FILE, dataset_slice, write_training_data

    start = Path(spec.directory)
    train = recipe_of(start, cfg)
    sources = [Source(training_dataset_root(train))]
    sources += [Source(Path(root).resolve(), tuple(sorted(set(e)))) for root, e in sorted(synthetic.items()) if e]
    key = hashlib.sha256(json.dumps({
        "start": checkpoint_sha256(start), "lerobot": lerobot.__version__, "overrides": list(cfg.overrides),
        "sources": [[str(s.root), _info(s.root)["total_episodes"], s.episodes] for s in sources],
    }, sort_keys=True).encode()).hexdigest()
    run = Path(workspace) / RUNS_DIR / f"{json.loads((start / 'config.json').read_text())['type']}-{key[:16]}"
    run.mkdir(parents=True, exist_ok=True)
    with _locked(run):
        recorded = (run / "train").is_dir()
        if not recorded:
            dataset = merge_datasets(sources, training_features(start, train), run / "dataset", f"actvla/{run.name}")
            _train(start, spec.device, train, cfg, dataset, run, progress, num_threads)
        pretrained = _last_pretrained(run / "train")
        if not (pretrained / TRAINING_DATA_FILE).is_file():  # its record's datasets: the held-out rule reads them
            write_training_data(pretrained, [dataset_slice(s.root, s.episodes) for s in sources])
    new_spec = spec_like(pretrained, spec)
    record = read_record(new_spec)
    with open_manifest(workspace) as manifest:  # a checkpoint of the workspace: newest_checkpoint, audit
        record_checkpoint(manifest, record)
    return LeRobotRetraining(spec=new_spec, record=record, recorded=recorded)


def spec_like(directory: Path, spec) -> str:
    """The `lerobot:` spec of `directory` with the options (device, rename, ...) of the LeRobotSpec `spec`."""
    query = urlencode(spec.options)
    return f"lerobot:{Path(directory).resolve()}" + (f"?{query}" if query else "")


def _train(start: Path, device: str, train: dict, cfg: LeRobotRetrainConfig, dataset: Path, run: Path,
           progress: bool, num_threads: int | None) -> None:
    work = run / ".train.tmp"
    shutil.rmtree(work, ignore_errors=True)  # a killed training's (lerobot-train refuses an existing output_dir)
    config, policy_args = train_config(train, cfg, f"actvla/{run.name}", dataset, work)
    config_path = run / "lerobot_train_config.json"
    config_path.write_text(json.dumps(config, indent=2))
    log_path = run / "lerobot_train.log"
    command = [sys.executable, "-m", "actvla.policy.lerobot_vla.train_main", f"--config_path={config_path}",
               f"--policy.path={start}", f"--policy.device={device}", "--policy.push_to_hub=false", *policy_args]
    if progress:
        print(f"lerobot-train: {start} on {dataset} ({_info(dataset)['total_episodes']} episodes), log {log_path}",
              flush=True)
    env = {**os.environ, "HF_HUB_OFFLINE": "1"}
    if num_threads is not None:
        env["OMP_NUM_THREADS"] = str(num_threads)  # torch's intra-op threads in that process
    with open(log_path, "w") as log:
        done = subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, env=env)
    if done.returncode != 0:
        tail = "".join(log_path.read_text().splitlines(keepends=True)[-30:])
        raise RuntimeError(f"lerobot-train exited with {done.returncode} (log {log_path}):\n{tail}")
    pretrained = _last_pretrained(work)
    for name in CARRIED:
        if (start / name).is_dir():
            shutil.copytree(start / name, pretrained / name)
        elif (start / name).is_file():
            shutil.copy2(start / name, pretrained / name)
    _fsync_tree(work)
    os.rename(work, run / "train")
    _fsync_dir(run)


def train_config(train: dict, cfg: LeRobotRetrainConfig, repo_id: str, dataset: Path, output_dir: Path
                 ) -> tuple[dict, list[str]]:
    """(the config file, the --policy.* arguments) of a retraining: the checkpoint's train config on the merged
    dataset, writing to `output_dir`, locally, without wandb, hub or env evaluation, with `cfg`'s overrides
    (refused when the train config has no such field)."""
    config = copy.deepcopy(train)
    for name in ("policy", "checkpoint_path", "job"):
        config.pop(name, None)  # the policy comes from the checkpoint itself (policy.path); a local job
    data = {k: v for k, v in (config.get("dataset") or {}).items() if k != "repo_type"}
    config["dataset"] = {**data, "repo_id": repo_id, "root": str(dataset), "episodes": None, "revision": None,
                         "streaming": False}
    config.update(output_dir=str(output_dir), resume=False, env=None, save_checkpoint_to_hub=False,
                  wandb={**(config.get("wandb") or {}), "enable": False})
    policy_args, policy = [], train.get("policy") or {}
    for field, value in cfg.overrides:
        if field.startswith("policy."):
            _set(copy.deepcopy(policy), field.removeprefix("policy."), value)  # refuses a field it has not
            policy_args.append(f"--{field}={value}")
        else:
            _set(config, field, value)
    return config, policy_args


def _set(config: dict, field: str, value: str) -> None:
    """config[a][b]... = value for field 'a.b...' (JSON where it parses, else the string), refusing unknown fields."""
    *parents, name = field.split(".")
    node = config
    for part in parents:
        if not isinstance(node.get(part), dict):
            raise ValueError(f"lerobot-train override {field!r}: the train config has no section {part!r}")
        node = node[part]
    if name not in node:
        raise ValueError(f"lerobot-train override {field!r}: the train config has no field {name!r} there "
                         f"(it has {', '.join(sorted(node))})")
    try:
        node[name] = json.loads(value)
    except ValueError:
        node[name] = value


def _last_pretrained(output_dir: Path) -> Path:
    """The pretrained_model of the last checkpoint lerobot-train saved (its `last` link, resolved)."""
    last = Path(output_dir) / "checkpoints" / "last"
    if not last.exists():
        raise RuntimeError(f"lerobot-train saved no checkpoint under {output_dir}/checkpoints")
    return (Path(output_dir) / "checkpoints" / os.readlink(last)) / "pretrained_model"


class _locked:
    """One retraining of a run at a time (across processes)."""

    def __init__(self, run: Path):
        self.path = Path(run).with_name(Path(run).name + ".lock")

    def __enter__(self):
        self.fh = open(self.path, "w")
        fcntl.flock(self.fh, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        self.fh.close()
