"""The `checkpoints` table (migrations 30-39): every trained policy with its sha256 and data."""
from __future__ import annotations

import json
from pathlib import Path

from actvla.manifest.db import Manifest, register_migration
from schemas.policy import CheckpointRecord

register_migration(
    30,
    "checkpoints: trained policies, their weights' sha256 and the datasets/episodes they saw",
    [
        """CREATE TABLE checkpoints (
            checkpoint_id VARCHAR PRIMARY KEY,
            path VARCHAR NOT NULL,
            sha256 VARCHAR NOT NULL,
            preset VARCHAR NOT NULL,
            seed INTEGER NOT NULL,
            steps INTEGER NOT NULL,
            final_loss DOUBLE,
            train_wall_s DOUBLE,
            samples_per_s DOUBLE,
            episodes INTEGER NOT NULL,
            frames INTEGER NOT NULL,
            datasets JSON NOT NULL,
            code_version VARCHAR,
            created_at TIMESTAMPTZ NOT NULL
        )""",
    ],
)

_COLUMNS = (
    "checkpoint_id, path, sha256, preset, seed, steps, final_loss, train_wall_s, samples_per_s, "
    "episodes, frames, datasets, code_version, created_at"
)


def record_checkpoint(manifest: Manifest, record: CheckpointRecord) -> None:
    """Insert or replace the row of `record.checkpoint_id` (reruns are idempotent)."""
    datasets = json.dumps([d.model_dump() for d in record.datasets])
    with manifest.transaction() as con:
        con.execute("DELETE FROM checkpoints WHERE checkpoint_id = ?", [record.checkpoint_id])
        con.execute(
            f"INSERT INTO checkpoints ({_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
            [
                record.checkpoint_id, record.path, record.sha256, record.preset, record.seed, record.steps,
                record.final_loss, record.train_wall_s, record.samples_per_s, record.episodes, record.frames,
                datasets, record.code_version, record.created_at,
            ],
        )


def get_checkpoint(manifest: Manifest, checkpoint_id: str) -> CheckpointRecord:
    row = manifest.fetchone(f"SELECT {_COLUMNS} FROM checkpoints WHERE checkpoint_id = ?", [checkpoint_id])
    if row is None:
        known = [r[0] for r in manifest.fetchall("SELECT checkpoint_id FROM checkpoints ORDER BY created_at")]
        raise KeyError(f"no checkpoint {checkpoint_id!r} in {manifest.path}; known: {known or 'none (run train)'}")
    return _record(row)


def list_checkpoints(manifest: Manifest) -> list[CheckpointRecord]:
    rows = manifest.fetchall(f"SELECT {_COLUMNS} FROM checkpoints ORDER BY created_at")
    return [_record(r) for r in rows]


def newest_checkpoint(workspace: Path) -> Path:
    """Directory of the most recently trained checkpoint of a workspace."""
    from actvla.manifest.db import open_manifest

    with open_manifest(workspace) as manifest:
        records = list_checkpoints(manifest)
    if not records:
        raise FileNotFoundError(f"no checkpoint in {workspace}; train one first (`actvla train`) or pass --checkpoint DIR")
    return Path(records[-1].path)


def _record(row: tuple) -> CheckpointRecord:
    fields = dict(zip([c.strip() for c in _COLUMNS.split(",")], row))
    fields.pop("episodes"), fields.pop("frames")
    fields["datasets"] = json.loads(fields["datasets"])
    return CheckpointRecord.model_validate(fields)
