"""Atomic publishing of a LeRobot dataset's files: lerobot writes aside, finished files are renamed in.

lerobot 0.6.1 writes parquet files in place (a footer only at close) and rewrites
``meta/info.json``, ``meta/stats.json`` and ``meta/tasks.parquet`` in place, so a process
killed while it writes leaves a file that plain ``LeRobotDataset`` cannot open (``Parquet
magic bytes not found in footer``). Readers that are not actvla (lerobot-train, a
notebook) must never see that, so lerobot writes into a work copy ``<root>.wip`` (hard
links of the committed immutable files, copies of the mutable meta files) and each
finished episode is published into ``<root>`` file by file: new files appear by a hard
link (a name either points at a complete file or does not exist), rewritten meta files by
``os.replace``, and ``meta/info.json`` last, since a reader takes its episode count from
it and everything it then counts is already in place. A dataset's first episode is
assembled in ``<root>.new`` and renamed to ``<root>`` whole. A kill during publishing leaves
the dataset loadable (at most files no metadata points at yet); the undo journal
(journal.py) removes them on the next open.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

from actvla.recording.journal import is_mutable

PUBLISHED_DIRS = ("data", "meta", "videos")  # anything else in the work copy is lerobot's scratch (images/)


def work_dir(root: Path) -> Path:
    return root.with_name(root.name + ".wip")


def prepare(root: Path) -> Path:
    """A fresh work copy of the committed dataset for lerobot to write into (absent, for lerobot to
    create, when there is no dataset yet); returns its path."""
    work = work_dir(root)
    shutil.rmtree(work, ignore_errors=True)
    shutil.rmtree(_assembly_dir(root), ignore_errors=True)  # a first episode killed while being published
    if not root.exists():
        return work
    work.mkdir(parents=True)
    for rel in _files(root):
        (work / rel).parent.mkdir(parents=True, exist_ok=True)
        if is_mutable(rel):
            shutil.copy2(root / rel, work / rel)  # lerobot truncates these: a link would tear the published one
        else:
            os.link(root / rel, work / rel)
    return work


def publish(work: Path, root: Path) -> None:
    """Make the work copy's finished files the dataset's, in an order every prefix of which loads."""
    target = root if root.exists() else _assembly_dir(root)
    for rel in sorted(_to_publish(work, target), key=_rank):
        dst = target / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        if is_mutable(rel):
            tmp = dst.with_name(dst.name + ".publish")
            shutil.copy2(work / rel, tmp)
            os.replace(tmp, dst)
        else:
            os.link(work / rel, dst)
    if target != root:
        os.rename(target, root)


def discard(root: Path) -> None:
    """Remove the work copy (the writer is closed; every episode is published)."""
    shutil.rmtree(work_dir(root), ignore_errors=True)


def _to_publish(work: Path, target: Path) -> list[str]:
    """Files of the work copy the dataset lacks, and the mutable meta files (rewritten each episode)."""
    return [rel for rel in _files(work) if rel.split("/")[0] in PUBLISHED_DIRS and not Path(rel).name.startswith(("tmp", "."))
            and (is_mutable(rel) or not (target / rel).exists())]


def _rank(rel: str) -> tuple[int, str]:
    """Data and videos first, then the episode index, then the meta files that count them, info.json last."""
    if rel == "meta/info.json":
        return 3, rel
    if is_mutable(rel):
        return 2, rel
    return (1 if rel.startswith("meta/") else 0), rel


def _files(root: Path) -> list[str]:
    if not root.exists():
        return []
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file())


def _assembly_dir(root: Path) -> Path:
    return root.with_name(root.name + ".new")
