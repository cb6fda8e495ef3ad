"""LeRobot v3 datasets -> in-memory training frames (read from the parquet files directly).

The state-only data fits in memory, and reading the parquet columns with pyarrow is far
faster than LeRobotDataset's per-item __getitem__ (see bench/bench_train.py). Features
are checked against what the encoder needs before any work starts.
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from actvla.policy.featurize import CAMERA_KEYS, POSE_DIM, PREVIOUS_STATE
from actvla.policy.frames import frame_cache
from schemas.policy import CameraModelConfig, DatasetSlice, ModelConfig

POSE_SUFFIXES = ("x", "y", "z", "qx", "qy", "qz", "qw")


@dataclass
class DatasetFrames:
    """All frames of one dataset, in (episode, frame) order."""

    root: Path
    fingerprint: str
    instances: list[str]
    state: np.ndarray  # (F, 8)
    joint_pos: np.ndarray | None  # (F, 7)
    objects: np.ndarray  # (F, 7·N)
    action: np.ndarray  # (F, 7)
    episode_index: np.ndarray  # (F,)
    tasks: list[str]  # (F,)

    def __len__(self) -> int:
        return len(self.action)

    def previous_state(self) -> np.ndarray:
        """(F, 8) each frame's state one step earlier; an episode's first frame gets its own (no motion yet)."""
        previous = np.roll(self.state, 1, axis=0)
        first = np.ones(len(self), dtype=bool)
        first[1:] = self.episode_index[1:] != self.episode_index[:-1]
        previous[first] = self.state[first]
        return previous

    def batch(self, rows: np.ndarray | None = None, task: str | None = None) -> dict:
        """A frame batch (actvla.policy.featurize) of these rows (None: every frame), with `task` when given."""
        take = slice(None) if rows is None else rows
        batch = {"observation.state": self.state[take], "observation.objects": self.objects[take],
                 PREVIOUS_STATE: self.previous_state()[take], "instances": list(self.instances)}
        if self.joint_pos is not None:
            batch["observation.joint_pos"] = self.joint_pos[take]
        if task is not None:
            batch["task"] = task
        return batch

    def describe(self) -> DatasetSlice:
        return DatasetSlice(
            root=str(self.root),
            fingerprint=self.fingerprint,
            episodes=tuple(int(e) for e in np.unique(self.episode_index)),
            frames=len(self),
            instances=tuple(self.instances),
        )


def required_features(model: ModelConfig | CameraModelConfig) -> dict[str, int | None]:
    """Feature name -> required length (None: any) for a model config."""
    if isinstance(model, CameraModelConfig):
        return {"observation.state": model.state_dim, "action": model.action_dim, **dict.fromkeys(CAMERA_KEYS)}
    need: dict[str, int | None] = {
        "observation.state": model.state_dim,
        "observation.objects": None,
        "action": model.action_dim,
    }
    if model.use_joint_pos:
        need["observation.joint_pos"] = model.joint_dim
    if model.observation == "image":
        need["observation.images.image"] = None
        need["observation.images.wrist_image"] = None
    return need


@dataclass
class CameraFrames:
    """All frames of one dataset for the camera-only model: state, actions, instructions and the decoded
    cameras (memory-mapped from the frame cache), in (episode, frame) order. No object poses."""

    root: Path
    fingerprint: str
    state: np.ndarray  # (F, 8)
    action: np.ndarray  # (F, 7)
    episode_index: np.ndarray  # (F,)
    tasks: list[str]  # (F,)
    rows: np.ndarray  # (F,) each frame's row in the cached camera arrays
    images: dict[str, np.ndarray]  # camera key -> (F_all, H, W, 3) uint8

    def __len__(self) -> int:
        return len(self.action)

    def batch(self, rows: np.ndarray, task: str) -> dict:
        """A frame batch of these rows as CameraFeaturizer reads it (images (B, H, W, 3) uint8 as cached)."""
        cached = self.rows[rows]
        return {**{k: np.asarray(v[cached]) for k, v in self.images.items()}, "observation.state": self.state[rows],
                "task": task}

    def describe(self) -> DatasetSlice:
        return DatasetSlice(root=str(self.root), fingerprint=self.fingerprint,
                            episodes=tuple(int(e) for e in np.unique(self.episode_index)), frames=len(self),
                            instances=())


def load_camera_frames(
    root: Path, model: CameraModelConfig, cache_dir: Path, episodes: Iterable[int] | None = None,
    progress: bool = False,
) -> CameraFrames:
    """A dataset's frames for the camera-only model (or those of `episodes`); decodes its videos into the
    frame cache under `cache_dir` the first time."""
    root = Path(root).resolve()
    feats = read_info(root).get("features", {})
    for name, length in required_features(model).items():
        if name not in feats:
            hint = (f": the camera-only model reads {' and '.join(CAMERA_KEYS)}; record the originals with cameras "
                    "(no --no-cameras)") if name in CAMERA_KEYS else ""
            raise ValueError(f"dataset {root} lacks feature {name!r} that the camera-only model needs{hint}")
        if length is not None and list(feats[name].get("shape") or []) != [length]:
            raise ValueError(f"dataset {root}: feature {name!r} has shape {feats[name].get('shape')}, the model "
                             f"expects [{length}]")
        if name in CAMERA_KEYS and feats[name].get("dtype") not in ("video", "image"):
            raise ValueError(f"dataset {root}: {name!r} is stored as {feats[name].get('dtype')!r}, not as a video "
                             "or image feature")
    columns = ["observation.state", "action", "episode_index", "frame_index", "task_index"]
    table = pq.ParquetDataset([str(f) for f in data_files(root)]).read(columns=columns)
    table = table.take(pc.sort_indices(table, [("episode_index", "ascending"), ("frame_index", "ascending")]))
    rows, total = np.arange(len(table)), len(table)
    if episodes is not None:
        keep = _only_episodes(root, table.append_column("_row", pa.array(rows)), episodes)
        rows, table = keep.column("_row").to_numpy(), keep.drop_columns(["_row"])
    digest = fingerprint(root)
    images = frame_cache(root, {k: feats[k]["dtype"] for k in CAMERA_KEYS}, model.image_size, digest, cache_dir,
                         progress)
    for key, frames in images.items():
        if len(frames) != total:
            raise ValueError(f"dataset {root}: {key!r} decodes to {len(frames)} frames, its data holds {total}: "
                             "the videos and the parquet files disagree")
    task_by_index = task_names(root)

    def matrix(name: str) -> np.ndarray:
        col = table.column(name).combine_chunks()
        return col.values.to_numpy(zero_copy_only=False).reshape(len(table), -1).astype(np.float32)

    return CameraFrames(
        root=root, fingerprint=digest, state=matrix("observation.state"), action=matrix("action"),
        episode_index=table.column("episode_index").to_numpy(),
        tasks=[task_by_index[int(i)] for i in table.column("task_index").to_numpy()], rows=rows, images=images,
    )


def read_info(root: Path) -> dict:
    info_path = Path(root) / "meta" / "info.json"
    if not info_path.exists():
        raise FileNotFoundError(
            f"{root} is not a LeRobot v3 dataset (no meta/info.json); "
            "pass dataset roots like <workspace>/datasets/<suite>/<origin>"
        )
    return json.loads(info_path.read_text())


def check_features(root: Path, info: dict, model: ModelConfig) -> list[str]:
    """Raise on a missing/mis-sized feature; return the instance names of observation.objects."""
    feats = info.get("features", {})
    for name, length in required_features(model).items():
        if name not in feats:
            hint = " (an image model needs camera features; use observation='state' for state-only data)" \
                if name.startswith("observation.images") else ""
            raise ValueError(f"dataset {root} lacks feature {name!r} that the encoder needs{hint}")
        shape = list(feats[name].get("shape") or [])
        if length is not None and shape != [length]:
            raise ValueError(f"dataset {root}: feature {name!r} has shape {shape}, the model expects [{length}]")
    return instances_of(root, feats["observation.objects"])


def instances_of(root: Path, feature: dict) -> list[str]:
    """Instance names from observation.objects' names: '<instance>.x', ..., '<instance>.qw' per instance."""
    names = feature.get("names") or []
    if isinstance(names, dict):  # LeRobot also allows {"axes": [...]}
        names = next(iter(names.values()), [])
    if not names or len(names) % POSE_DIM:
        raise ValueError(
            f"dataset {root}: observation.objects needs names '<instance>.x', '.y', '.z', '.qx', '.qy', '.qz', "
            f"'.qw' per instance; got {len(names)} names"
        )
    instances = []
    for i in range(0, len(names), POSE_DIM):
        group = names[i:i + POSE_DIM]
        inst = group[0].rsplit(".", 1)[0]
        if group != [f"{inst}.{s}" for s in POSE_SUFFIXES]:
            raise ValueError(f"dataset {root}: observation.objects names {group} are not one instance's x..qw")
        instances.append(inst)
    return instances


def data_files(root: Path) -> list[Path]:
    files = sorted((Path(root) / "data").glob("chunk-*/*.parquet"))
    if not files:
        raise FileNotFoundError(f"dataset {root} has no data/chunk-*/*.parquet; was it finalized?")
    return files


def task_names(root: Path) -> dict[int, str]:
    """{task_index: task} of a dataset (meta/tasks.parquet)."""
    tasks = pq.read_table(Path(root) / "meta" / "tasks.parquet").to_pandas()
    return {int(i): str(t) for t, i in zip(tasks.index, tasks["task_index"])}


def fingerprint(root: Path) -> str:
    h = hashlib.sha256()
    for f in [Path(root) / "meta" / "info.json", *data_files(root)]:
        h.update(f.relative_to(root).as_posix().encode())
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def load_frames(root: Path, model: ModelConfig, episodes: Iterable[int] | None = None) -> DatasetFrames:
    """A dataset's frames, or only those of `episodes` (its episode indices; each must be present)."""
    root = Path(root).resolve()
    info = read_info(root)
    instances = check_features(root, info, model)
    columns = ["observation.state", "observation.objects", "action", "episode_index", "frame_index", "task_index"]
    if model.use_joint_pos:
        columns.append("observation.joint_pos")
    table = pq.ParquetDataset([str(f) for f in data_files(root)]).read(columns=columns)
    order = pc.sort_indices(table, [("episode_index", "ascending"), ("frame_index", "ascending")])
    table = table.take(order)
    if episodes is not None:
        table = _only_episodes(root, table, episodes)
    task_by_index = task_names(root)

    def matrix(name: str) -> np.ndarray:
        col = table.column(name).combine_chunks()
        return col.values.to_numpy(zero_copy_only=False).reshape(len(table), -1).astype(np.float32)

    task_ids = table.column("task_index").to_numpy()
    return DatasetFrames(
        root=root,
        fingerprint=fingerprint(root),
        instances=instances,
        state=matrix("observation.state"),
        joint_pos=matrix("observation.joint_pos") if model.use_joint_pos else None,
        objects=matrix("observation.objects"),
        action=matrix("action"),
        episode_index=table.column("episode_index").to_numpy(),
        tasks=[task_by_index[int(i)] for i in task_ids],
    )


def _only_episodes(root: Path, table: pa.Table, episodes: Iterable[int]) -> pa.Table:
    wanted = sorted({int(e) for e in episodes})
    missing = sorted(set(wanted) - set(pc.unique(table.column("episode_index")).to_pylist()))
    if missing:
        raise ValueError(f"dataset {root} has no episode {missing[:10]}: ask only for episodes it holds "
                         "(meta/episodes, or the manifest's dataset_episode_index)")
    value_set = pa.array(wanted, table.schema.field("episode_index").type)
    return table.filter(pc.is_in(table.column("episode_index"), value_set=value_set))


def chunk_indices(episode_index: np.ndarray, chunk_len: int) -> tuple[np.ndarray, np.ndarray]:
    """For frame g: indices g..g+chunk_len-1 clipped at its episode's last frame, and which were clipped."""
    n = len(episode_index)
    last = np.empty(n, dtype=np.int64)
    boundaries = np.flatnonzero(np.diff(episode_index)) + 1
    for start, end in zip(np.r_[0, boundaries], np.r_[boundaries, n]):
        last[start:end] = end - 1
    raw = np.arange(n)[:, None] + np.arange(chunk_len)[None]
    return np.minimum(raw, last[:, None]), raw > last[:, None]
