"""The `latents` table (migration 40): every base task's mean text latents and their provenance.

One row per latent_id (checkpoint sha256 + task + dataset fingerprint + episodes + K), so a
rerun on the same checkpoint and data finds its row and file instead of recomputing.
"""
from __future__ import annotations

import json

from actvla.manifest.db import Manifest, register_migration
from schemas.synthesis import LatentRecord

register_migration(
    40,
    "latents: per-task mean text latents with checkpoint, dataset, episodes, frames and layers",
    [
        """CREATE TABLE latents (
            latent_id VARCHAR PRIMARY KEY,
            checkpoint_id VARCHAR NOT NULL,
            checkpoint_sha256 VARCHAR NOT NULL,
            suite VARCHAR NOT NULL,
            instruction VARCHAR NOT NULL,
            dataset_root VARCHAR NOT NULL,
            dataset_fingerprint VARCHAR NOT NULL,
            episodes JSON NOT NULL,
            frames INTEGER NOT NULL,
            frames_per_episode INTEGER NOT NULL,
            n_layers INTEGER NOT NULL,
            text_len INTEGER NOT NULL,
            d_model INTEGER NOT NULL,
            path VARCHAR NOT NULL,
            file_sha256 VARCHAR NOT NULL,
            created_at TIMESTAMPTZ NOT NULL
        )""",
        "CREATE INDEX latents_by_checkpoint ON latents (checkpoint_sha256, instruction)",
    ],
)

_COLUMNS = tuple(LatentRecord.model_fields)


def record_latent(manifest: Manifest, record: LatentRecord) -> None:
    """Insert or replace the row of `record.latent_id`."""
    values = [json.dumps(list(v)) if c == "episodes" else v for c, v in record.model_dump().items()]
    with manifest.transaction() as con:
        con.execute("DELETE FROM latents WHERE latent_id = ?", [record.latent_id])
        con.execute(f"INSERT INTO latents ({', '.join(_COLUMNS)}) VALUES ({', '.join('?' for _ in _COLUMNS)})", values)


def get_latent(manifest: Manifest, latent_id: str) -> LatentRecord | None:
    row = manifest.fetchone(f"SELECT {', '.join(_COLUMNS)} FROM latents WHERE latent_id = ?", [latent_id])
    return None if row is None else _record(row)


def latents_of_checkpoint(manifest: Manifest, checkpoint_sha256: str) -> dict[str, LatentRecord]:
    """{instruction: newest record} of one checkpoint."""
    rows = manifest.fetchall(
        f"SELECT {', '.join(_COLUMNS)} FROM latents WHERE checkpoint_sha256 = ? ORDER BY created_at", [checkpoint_sha256]
    )
    return {r.instruction: r for r in map(_record, rows)}


def _record(row: tuple) -> LatentRecord:
    fields = dict(zip(_COLUMNS, row))
    fields["episodes"] = tuple(json.loads(fields["episodes"]))
    return LatentRecord.model_validate(fields)
