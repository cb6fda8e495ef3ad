"""An undo journal that makes appending episodes to a LeRobot v3 dataset all-or-nothing.

lerobot 0.6.1 keeps a parquet writer open across episodes, buffers episode metadata and
rewrites ``meta/info.json`` / ``meta/stats.json`` / ``meta/tasks.parquet`` in place; a
dataset is only readable after ``finalize()``, and a process killed before that leaves a
footer-less parquet file and counters that disagree with the data. Reopened with
``resume()``, lerobot starts new data / video / episode-metadata files and never touches
old ones except the files under ``meta/`` (not ``meta/episodes``).

So before a batch is written we journal the list of files and copies of those mutable
meta files; rolling back deletes every file not on the list and restores the copies.
The journal is a sibling directory ``<root>.txn``, made complete before it is renamed
into place, and names the episode uids of the batch: it is removed only after those
uids are committed to the manifest, so on reopen "journal present" + "uids in manifest"
means the batch finished (keep it) and "uids absent" means it did not (roll back).
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

STATE_FILE = "journal.json"
SAVED = "saved"


def journal_dir(root: Path) -> Path:
    return root.with_name(root.name + ".txn")


def begin(root: Path, episode_uids: list[str]) -> None:
    """Record the dataset's committed state before anything of this batch is written."""
    final = journal_dir(root)
    if final.exists():
        raise RuntimeError(f"{final} exists: a previous batch was not resolved; reopen the writer to recover")
    tmp = final.with_name(final.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    existed = root.exists()
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()) if existed else []
    for rel in files:
        if is_mutable(rel):
            dst = tmp / SAVED / rel
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(root / rel, dst)
    state = {"existed": existed, "files": files, "episode_uids": episode_uids}
    (tmp / STATE_FILE).write_text(json.dumps(state))
    _fsync_dir(tmp)
    os.rename(tmp, final)


def pending_uids(root: Path) -> list[str] | None:
    """The uids of an unresolved batch, or None when there is none."""
    jdir = journal_dir(root)
    for leftover in (".tmp", ".done"):  # a journal never completed, or one already resolved
        shutil.rmtree(jdir.with_name(jdir.name + leftover), ignore_errors=True)
    state = jdir / STATE_FILE
    if not state.exists():
        return None
    return json.loads(state.read_text())["episode_uids"]


def commit(root: Path) -> None:
    """Forget the undo information: the batch is in the dataset and in the manifest."""
    _remove(journal_dir(root))


def rollback(root: Path) -> None:
    """Put the dataset back to its state at `begin` (files of the batch removed, meta restored)."""
    jdir = journal_dir(root)
    state = json.loads((jdir / STATE_FILE).read_text())
    if not state["existed"]:
        shutil.rmtree(root, ignore_errors=True)
    elif root.exists():
        keep = set(state["files"])
        for p in sorted(root.rglob("*"), key=lambda p: len(p.parts), reverse=True):
            rel = str(p.relative_to(root))
            if p.is_file() or p.is_symlink():
                if rel not in keep:
                    p.unlink()
            elif p.is_dir() and not any(p.iterdir()):
                p.rmdir()
        saved = jdir / SAVED
        for rel in state["files"]:
            if is_mutable(rel):
                tmp = root / (rel + ".restore")
                shutil.copy2(saved / rel, tmp)
                os.replace(tmp, root / rel)
    _remove(jdir)


def is_mutable(rel: str) -> bool:
    """Files lerobot rewrites in place when appending: everything in meta/ except meta/episodes/."""
    parts = Path(rel).parts
    return len(parts) >= 2 and parts[0] == "meta" and parts[1] != "episodes"


def _remove(path: Path) -> None:
    if not path.exists():
        return
    doomed = path.with_name(path.name + ".done")
    shutil.rmtree(doomed, ignore_errors=True)
    os.rename(path, doomed)  # atomic: the journal is either there or gone
    shutil.rmtree(doomed)


def _fsync_dir(path: Path) -> None:
    for p in path.rglob("*"):
        if p.is_file():
            with open(p, "rb") as fh:
                os.fsync(fh.fileno())
