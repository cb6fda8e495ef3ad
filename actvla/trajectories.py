"""Staged trajectories: blind rollouts saved atomically, one file each, until they are recorded.

Rollout workers (scripted or steered) write here; the recorder reads from here. A rerun of a
killed stage finds what was already rolled out and does not roll it out again, and the file
name is the episode uid, so one attempt can never be staged twice.
"""
from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Iterator

import numpy as np

from schemas.episode import Trajectory

_META = "__meta__"
_FRAME = "frame:"


def episode_uid(origin: str, suite: str, task: str, seed: int, init_state_id: int, salt: str = "") -> str:
    """Stable id of one attempt: the same inputs always give the same uid (idempotent reruns)."""
    key = "|".join([origin, suite, task, str(seed), str(init_state_id), salt])
    return hashlib.sha1(key.encode()).hexdigest()[:16]


def save_trajectory(
    directory: Path, uid: str, traj: Trajectory, extra: dict | None = None, frames: dict[str, np.ndarray] | None = None
) -> Path:
    """Stage one rollout; `frames` are optional per-step arrays captured during it (see load_frames)."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    meta = traj.model_dump(exclude={"init_state", "actions", "labels", "final_state"}, mode="json")
    meta["uid"] = uid
    meta["extra"] = extra or {}
    path = directory / f"{uid}.npz"
    tmp = directory / f".{uid}.tmp.npz"
    np.savez(
        tmp,
        init_state=traj.init_state,
        actions=traj.actions,
        final_state=traj.final_state,
        **({} if traj.labels is None else {"labels": traj.labels}),
        **{_FRAME + k: v for k, v in (frames or {}).items()},
        **{_META: np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8)},
    )
    os.replace(tmp, path)
    return path


def load_trajectory(path: Path) -> tuple[str, Trajectory, dict]:
    """(uid, trajectory, extra) of one staged file."""
    with np.load(path) as z:
        meta = json.loads(z[_META].tobytes().decode())
        traj = Trajectory(
            **{k: v for k, v in meta.items() if k not in ("uid", "extra")},
            init_state=z["init_state"],
            actions=z["actions"],
            final_state=z["final_state"],
            labels=z["labels"] if "labels" in z.files else None,
        )
    return meta["uid"], traj, meta["extra"]


def load_frames(path: Path) -> dict[str, np.ndarray] | None:
    """The per-step arrays staged with a trajectory, or None when it was staged without them."""
    with np.load(path) as z:
        frames = {k[len(_FRAME):]: z[k] for k in z.files if k.startswith(_FRAME)}
    return frames or None


def staged(directory: Path) -> Iterator[Path]:
    """Completed staged files (temporary files of a killed writer are ignored)."""
    directory = Path(directory)
    if directory.exists():
        yield from sorted(p for p in directory.glob("*.npz") if not p.name.startswith("."))
