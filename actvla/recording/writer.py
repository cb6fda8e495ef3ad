"""The owner of one LeRobot v3 dataset, ``<workspace>/datasets/<suite>/<origin>``.

Every episode is its own transaction (see journal.py): journal → frames → save_episode →
finalize → publish → manifest row → journal removed. lerobot writes into a work copy and a
finished episode's files are published into the dataset atomically (publish.py), so a plain
``LeRobotDataset`` opens the dataset after a kill at any moment. A process killed anywhere in there leaves the
dataset either without the episode (rolled back on the next open) or with it and its
manifest row (kept). An episode found in the dataset without a manifest row is rolled
back rather than adopted: its provenance (seed, run, code version) lived only in the dead
process, and re-recording it from its seed and init state is deterministic.

After each episode the open parquet files are closed (the dataset is then readable and
consistent on disk) and lerobot's writer is pointed at fresh files, the state
``LeRobotDataset.resume`` would leave, without resume's reload of all episode metadata
(measured: that reload grows with the episode count, ~1.6 s at 60 episodes). So every
episode owns one data, one metadata and one video file per camera, and no file of a
committed episode is ever written again.

Cost (cProfile, state-only, 10 episodes of 100 frames, ~0.2–0.3 s each): lerobot's
``save_episode`` is ~90% of it, and ~75% is its ``embed_images``, a per-row ``datasets.map``
that runs even without image features; the journal, fsyncs, closing and reopening the
parquet files and the DuckDB row together were ~8% (~0.02 s) while the manifest kept one
connection; since each manifest operation opens its own (so stages can share a workspace),
the episode's lookup and insert add ~0.04 s. Batching several episodes into one transaction
would save little and is not done; the state-only recording stage's
real cost was replaying each trajectory (see staged.py).
"""
from __future__ import annotations

import contextlib
import fcntl
import logging
from pathlib import Path
from typing import Iterable

from actvla.console import quiet_datasets
from actvla.manifest.db import Manifest
from actvla.manifest.episodes import CompanionRows, dataset_episode_indices, get_attempt, insert_attempts
from actvla.recording import journal, publish
from actvla.recording.features import dataset_features
from actvla.workspace import dataset_root
from schemas.episode import EpisodeAttempt, Origin, Verdict
from schemas.recording import RecordingConfig

log = logging.getLogger(__name__)
ROBOT_TYPE = "panda"


class DatasetMismatch(ValueError):
    """The dataset on disk and the manifest (or the requested features) disagree."""


def repo_id_for(suite: str, origin: Origin | str) -> str:
    return f"actvla/{suite}_{Origin(origin).value}"


class EpisodeWriter:
    """Appends whole episodes to one suite+origin dataset and enters them in the manifest."""

    def __init__(
        self,
        workspace: Path,
        suite: str,
        origin: Origin | str,
        object_names: tuple[str, ...],
        manifest: Manifest,
        config: RecordingConfig = RecordingConfig(),
    ):
        self.workspace = Path(workspace)
        self.suite = suite
        self.origin = Origin(origin)
        self.config = config
        self.manifest = manifest
        self.features = dataset_features(tuple(object_names), config)
        self.root = dataset_root(self.workspace, suite, self.origin.value)
        self.rel_root = self.root.relative_to(self.workspace).as_posix()
        self.repo_id = repo_id_for(suite, self.origin)
        self.work = publish.work_dir(self.root)  # where lerobot writes; finished episodes are published to root
        self._lock = lock_dataset(self.root)
        self._ds = None  # the open lerobot dataset, created or resumed on the first episode
        try:
            self.recover()
            self._check_features()
        except BaseException:
            self.close()
            raise

    # -- recovery ---------------------------------------------------------------------
    def recover(self) -> None:
        """Resolve a batch a killed process left behind, then check dataset == manifest."""
        uids = journal.pending_uids(self.root)
        if uids is not None:
            committed = {u for u in uids if get_attempt(self.manifest, u) is not None}
            if committed == set(uids):
                log.info("keeping episodes %s of %s: they reached the manifest", uids, self.root)
                journal.commit(self.root)
            else:
                log.warning("rolling back unfinished episodes %s of %s", uids, self.root)
                journal.rollback(self.root)
        self._reconcile()

    def _reconcile(self) -> None:
        in_dataset = self.num_episodes()
        in_manifest = dataset_episode_indices(self.manifest, self.rel_root)
        if in_manifest != list(range(in_dataset)):
            raise DatasetMismatch(
                f"{self.root} holds {in_dataset} episodes but the manifest lists indices "
                f"{_summary(in_manifest)} for it. The dataset was changed outside actvla or the manifest "
                f"({self.manifest.path}) was replaced; restore the matching manifest, or delete {self.root} "
                f"and its rows (DELETE FROM episodes WHERE dataset_root = '{self.rel_root}') to re-record."
            )

    def _check_features(self) -> None:
        if self.num_episodes() == 0:
            return
        from lerobot.datasets.io_utils import load_info

        info = load_info(self.root)
        if info.fps != self.config.fps:
            raise DatasetMismatch(f"{self.root} was recorded at {info.fps} fps, this writer records {self.config.fps}: "
                                  "record with the dataset's recording config, or into another workspace")
        on_disk = {k: v for k, v in info.features.items() if k in self.features}
        extra = set(info.features) - set(self.features) - _LEROBOT_DEFAULTS
        for key, spec in self.features.items():
            have = on_disk.get(key)
            if have is None or _norm(have) != _norm(spec):
                raise DatasetMismatch(
                    f"{self.root} was recorded with feature {key!r} {_describe(have, spec)}. Record with the "
                    "dataset's recording config and object list, or into another workspace."
                )
        if extra:
            raise DatasetMismatch(f"{self.root} has features {sorted(extra)} that this writer does not record")

    # -- writing ----------------------------------------------------------------------
    def write_episode(
        self, attempt: EpisodeAttempt, frames: Iterable[dict], companions: CompanionRows | None = None
    ) -> EpisodeAttempt:
        """Append an accepted attempt's frames; returns its manifest row (with dataset position).
        `companions`: other tables' rows about the episode, written in its row's transaction.

        Idempotent: an uid already in the manifest is returned as it is and `frames` is not
        consumed (so a rerun does not even render it).
        """
        existing = get_attempt(self.manifest, attempt.episode_uid)
        if existing is not None:
            return existing
        if attempt.verdict != Verdict.ACCEPTED or attempt.origin != self.origin or attempt.suite != self.suite:
            raise ValueError(
                f"episode {attempt.episode_uid} ({attempt.suite}/{attempt.origin.value}, {attempt.verdict.value}) "
                f"does not belong in {self.root}: only accepted {self.suite}/{self.origin.value} episodes are "
                "recorded; enter rejected attempts with manifest.episodes.insert_attempts"
            )
        journal.begin(self.root, [attempt.episode_uid])
        ds = None
        try:
            ds = self._dataset()
            n = 0
            for frame in frames:
                ds.add_frame(dict(frame))  # lerobot pops keys from the dict it is given
                n += 1
            if n == 0 or n != attempt.steps:
                raise ValueError(
                    f"episode {attempt.episode_uid} has {n} frames but its attempt says {attempt.steps} steps; "
                    "record one frame (obs before the action, the action) per step"
                )
            index = ds.meta.total_episodes
            quiet_datasets()  # again: lerobot's readers turn the bars back on when they finish (SuppressProgressBars)
            ds.save_episode()
            _make_durable(ds)
            publish.publish(self.work, self.root)
            row = attempt.model_copy(
                update={"dataset_root": self.rel_root, "dataset_episode_index": index}
            )
            insert_attempts(self.manifest, [row], companions)
        except BaseException:
            if ds is not None:
                _abandon(ds)
            self._ds = None  # lerobot's in-memory counters no longer match the disk
            journal.rollback(self.root)
            raise
        journal.commit(self.root)
        return row

    def _dataset(self):
        if self._ds is None:
            self._ds = self._open_dataset()
        return self._ds

    def _open_dataset(self):
        from lerobot.datasets.lerobot_dataset import LeRobotDataset

        quiet_datasets()  # no "Map" bar per episode on the console
        common = {"streaming_encoding": self.config.streaming_encoding}
        if self.num_episodes() == 0:
            import shutil

            shutil.rmtree(self.root, ignore_errors=True)  # a dataset created but never given an episode
            publish.prepare(self.root)  # absent: lerobot creates it
            return LeRobotDataset.create(
                self.repo_id,
                fps=self.config.fps,
                features=self.features,
                root=self.work,
                robot_type=ROBOT_TYPE,
                use_videos=self.config.storage == "video",
                **common,
            )
        return LeRobotDataset.resume(self.repo_id, root=publish.prepare(self.root), **common)

    def num_episodes(self) -> int:
        info = self.root / "meta" / "info.json"
        if not info.exists():
            return 0
        import json

        return int(json.loads(info.read_text())["total_episodes"])

    def close(self) -> None:
        if self._ds is not None:
            self._ds.finalize()  # stops the encoder threads; every episode is already published
            self._ds = None
        if self._lock is not None:
            publish.discard(self.root)
            self._lock.close()
            self._lock = None

    def __enter__(self) -> "EpisodeWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_LEROBOT_DEFAULTS = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


def _norm(spec: dict) -> dict:
    return {"dtype": spec["dtype"], "shape": list(spec["shape"]), "names": spec.get("names")}


def _describe(have: dict | None, want: dict) -> str:
    if have is None:
        return f"missing, but this writer records {_norm(want)}"
    a, b = _norm(have), _norm(want)
    if (a["dtype"], a["shape"]) != (b["dtype"], b["shape"]):
        return f"{a['dtype']} {a['shape']}, but this writer records {b['dtype']} {b['shape']}"
    only_disk = [n for n in a["names"] or [] if n not in (b["names"] or [])]
    only_ours = [n for n in b["names"] or [] if n not in (a["names"] or [])]
    return f"other names (only in the dataset: {only_disk[:8]}; only in this writer: {only_ours[:8]})"


def _make_durable(ds) -> None:
    """Close the episode's parquet files and start the next episode in new files.

    Mirrors the state `LeRobotDataset.resume` leaves (lerobot 0.6.1 internals): with no
    "latest episode" and the last episode as the known one, lerobot opens new data,
    metadata and video files instead of reopening (and truncating) the ones just closed.
    """
    ds.writer.close_writer()
    ds.meta._close_writer()
    last = {k: v[0] if isinstance(v, list) else v for k, v in ds.meta.latest_episode.items()}
    ds.meta.episodes = [last]
    ds.meta.latest_episode = None
    ds.writer._latest_episode = None


def _abandon(ds) -> None:
    """Stop lerobot's writer so that nothing (not even its __del__) touches the files again."""
    with contextlib.suppress(Exception):
        ds.writer.cancel_pending_videos()
    with contextlib.suppress(Exception):
        ds.clear_episode_buffer()
    with contextlib.suppress(Exception):
        ds.finalize()


def lock_dataset(root: Path):
    """One writer per dataset at a time (across processes)."""
    try:
        root.parent.mkdir(parents=True, exist_ok=True)
        fh = open(root.with_name(root.name + ".lock"), "w")
    except OSError as exc:
        raise PermissionError(
            f"cannot write datasets under {root.parent} ({exc.strerror}); pass a writable --workspace"
        ) from exc
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.close()
        raise RuntimeError(
            f"{root} is being written by another process; run one writer per suite and origin"
        ) from None
    return fh


def _summary(indices: list[int]) -> str:
    if not indices:
        return "none"
    return f"{len(indices)} rows, {indices[0]}..{indices[-1]}" if len(indices) > 5 else str(indices)
