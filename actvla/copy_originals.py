"""A workspace seeded with another one's originals, so that an experiment starts clean without re-recording.

Arms of a comparison must not share synthetic data, checkpoints or latents (bench/headline.py
refuses a workspace whose synthetic episodes another checkpoint steered), while recording a
thousand scripted demonstrations again takes an hour. Copied: every scripted and ingested
dataset (byte for byte), their `episodes` rows, the `suites` and `tasks` rows of their suites
and the BDDL validation cache. Not copied: compositions (their BDDL paths point into the
source; `actvla compose` recreates them, reusing the cached validations), checkpoints,
latents, evaluations and synthetic data.

Reruns are idempotent and resumable: a dataset already in place with the same files is kept,
one that differs (any file's content) is refused, and rows already in the manifest are left as they are. Datasets
are copied to a hidden sibling and renamed into place, and the rows are inserted in one
transaction after them, so an interrupted copy never leaves rows without their dataset.
"""
from __future__ import annotations

import hashlib
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from actvla.manifest.db import Manifest, open_manifest
from actvla.manifest.episodes import ORIGINAL_ORIGINS
from actvla.recording.writer import lock_dataset
from schemas.config import CopiedDataset, OriginalsCopy

_ORIGINS = tuple(o.value for o in ORIGINAL_ORIGINS)


def copy_originals(source: Path, dest: Path) -> OriginalsCopy:
    """Copy `source`'s original datasets and their manifest rows into workspace `dest`."""
    source, dest = Path(source), Path(dest)
    if not (source / "manifest.duckdb").exists():
        raise FileNotFoundError(f"{source} is not a workspace (no manifest.duckdb): pass the workspace to copy from")
    if source.resolve() == dest.resolve():
        raise ValueError(f"source and destination are the same workspace ({source}): pass another --workspace")
    with open_manifest(source, read_only=True) as src:
        rows = _original_rows(src)
    roots = sorted({r for r in _column(rows["episodes"], "dataset_root") if r})
    if not roots:
        raise ValueError(f"{source} holds no accepted original episodes: record some there with `actvla originals`")
    datasets = []
    for rel in roots:
        copied = _copy_dataset(source / rel, dest / rel)
        n = sum(1 for r in _column(rows["episodes"], "dataset_root") if r == rel)
        datasets.append(CopiedDataset(root=rel, episodes=n, copied=copied))
    with open_manifest(dest) as m:
        inserted = _insert(m, rows)
    return OriginalsCopy(source=source, workspace=dest, datasets=tuple(datasets), rows_inserted=inserted)


def _original_rows(m: Manifest) -> dict[str, tuple[list[str], list[tuple]]]:
    """{table: (columns, rows)} of what a copy carries."""
    origins = ", ".join(f"'{o}'" for o in _ORIGINS)
    suites = f"(SELECT DISTINCT suite FROM episodes WHERE origin IN ({origins}))"
    queries = {
        "suites": f"SELECT * FROM suites WHERE name IN {suites}",
        "tasks": f"SELECT * FROM tasks WHERE suite IN {suites}",
        "episodes": f"SELECT * FROM episodes WHERE origin IN ({origins})",
        "bddl_validations": "SELECT * FROM bddl_validations",
    }
    out = {}
    with m.connect() as con:
        if con.execute("SELECT count(*) FROM duckdb_tables() WHERE table_name = 'ingests'").fetchone()[0]:
            queries["ingests"] = "SELECT * FROM ingests"  # what each ingested root holds (absent before v10)
        for table, sql in queries.items():
            cur = con.execute(sql)
            out[table] = ([d[0] for d in cur.description], cur.fetchall())
    return out


def _column(table: tuple[list[str], list[tuple]], name: str) -> list:
    columns, rows = table
    i = columns.index(name)
    return [r[i] for r in rows]


def _copy_dataset(src: Path, dst: Path) -> bool:
    """Copy one LeRobot dataset directory; False when an identical copy is already in place."""
    if not (src / "meta" / "info.json").exists():
        raise FileNotFoundError(f"the manifest names dataset {src}, but it has no meta/info.json: is {src.parent} complete?")
    with _locked(src, must=False), _locked(dst, must=True):
        if dst.exists():
            if _listing(dst) != _listing(src):
                raise ValueError(
                    f"{dst} already holds a different dataset than {src}: copy into a fresh workspace "
                    "(or remove that directory if it is a leftover)"
                )
            return False
        staging = dst.with_name(f".{dst.name}.copying")
        shutil.rmtree(staging, ignore_errors=True)
        shutil.copytree(src, staging)
        os.replace(staging, dst)
        return True


def _listing(root: Path) -> list[tuple[str, str]]:
    """(relative path, sha256) of every file: what makes two copies of a dataset the same."""
    return sorted((str(p.relative_to(root)), _sha256(p)) for p in root.rglob("*") if p.is_file())


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@contextmanager
def _locked(root: Path, must: bool) -> Iterator[None]:
    """The dataset's writer lock (see actvla.recording.writer): no recording may run while it is copied.
    `must=False` (the source) tolerates a read-only workspace, where no writer can be running."""
    try:
        fh = lock_dataset(root)
    except PermissionError:
        if must:
            raise
        fh = None
    try:
        yield
    finally:
        if fh is not None:
            fh.close()


def _insert(m: Manifest, rows: dict[str, tuple[list[str], list[tuple]]]) -> dict[str, int]:
    """Insert every row not present yet (by primary key), all tables in one transaction."""
    counts = {}
    with m.transaction() as con:
        for table, (columns, values) in rows.items():
            before = con.execute(f"SELECT count(*) FROM {table}").fetchone()[0]
            if values:
                marks = ", ".join("?" for _ in columns)
                con.executemany(
                    f"INSERT INTO {table} ({', '.join(columns)}) VALUES ({marks}) ON CONFLICT DO NOTHING", values)
            counts[table] = con.execute(f"SELECT count(*) FROM {table}").fetchone()[0] - before
    return counts
