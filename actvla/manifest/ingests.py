"""The `ingests` table (migration 10): which source dataset each ingested dataset root holds.

A source is identified by its content (`content_sha256` of its data parquet files and its
meta/info.json, meta/episodes and meta/tasks), not by its counts or its repo id, so a second
dataset of the same size is told apart from a repeat of the first.
"""
from __future__ import annotations

from dataclasses import dataclass

from actvla.manifest.db import Manifest, register_migration

register_migration(
    10,
    "ingests: the source (repo id, path, content sha256, fps) of every ingested dataset root",
    [
        """CREATE TABLE ingests (
            dataset_root VARCHAR PRIMARY KEY,
            suite VARCHAR NOT NULL,
            repo_id VARCHAR NOT NULL,
            source_path VARCHAR NOT NULL,
            content_sha256 VARCHAR NOT NULL,
            episodes INTEGER NOT NULL,
            frames INTEGER NOT NULL,
            fps DOUBLE NOT NULL,
            ingested_at TIMESTAMPTZ NOT NULL DEFAULT current_timestamp
        )""",
    ],
)


@dataclass(frozen=True)
class IngestRecord:
    dataset_root: str
    suite: str
    repo_id: str
    source_path: str
    content_sha256: str
    episodes: int
    frames: int
    fps: float


_COLUMNS = ", ".join(IngestRecord.__dataclass_fields__)


def record_ingest(manifest: Manifest, record: IngestRecord) -> None:
    """Enter (or, for a dataset root being re-ingested, replace) what a dataset root was ingested from."""
    values = [getattr(record, c) for c in IngestRecord.__dataclass_fields__]
    manifest.fetchall(
        f"INSERT OR REPLACE INTO ingests ({_COLUMNS}) VALUES ({', '.join('?' for _ in values)})", values
    )


def ingests(manifest: Manifest, *, dataset_root: str | None = None, repo_id: str | None = None) -> list[IngestRecord]:
    """Ingest records of one dataset root or of one repo id."""
    rows = manifest.fetchall(
        f"SELECT {_COLUMNS} FROM ingests WHERE dataset_root = coalesce(?, dataset_root) "
        "AND repo_id = coalesce(?, repo_id) ORDER BY dataset_root",
        [dataset_root, repo_id],
    )
    return [IngestRecord(*r) for r in rows]


def forget_ingest(manifest: Manifest, dataset_root: str) -> int:
    """Delete a dataset root's ingest record and its episode rows in one transaction (before its files
    are replaced: an ingest that then dies finds a dataset without rows and redoes it); returns the rows."""
    with manifest.transaction() as con:
        n = con.execute("SELECT count(*) FROM episodes WHERE dataset_root = ?", [dataset_root]).fetchone()[0]
        con.execute("DELETE FROM episodes WHERE dataset_root = ?", [dataset_root])
        con.execute("DELETE FROM ingests WHERE dataset_root = ?", [dataset_root])
    return int(n)
