"""The `compositions` table (migrations 20-29) and the BDDL validation cache.

`compositions`: one row per base pair (A supplies the object, B the target), enumerated or
declared, valid or not, keyed by composition_id so reruns upsert. `bddl_validations`:
the env verdict per BDDL sha256 and validator version, so a rerun does not rebuild envs
for unchanged files (and a changed validator does not reuse old verdicts).
"""
from __future__ import annotations

from pathlib import Path

from actvla.manifest.db import Manifest, register_migration
from schemas.compose import Composition, CompositionSource, CompositionVerdict, TaskRef

register_migration(
    20,
    "compositions and bddl_validations",
    [
        """CREATE TABLE compositions (
            composition_id VARCHAR PRIMARY KEY,
            ood_suite VARCHAR NOT NULL,
            base_a_suite VARCHAR NOT NULL,
            base_a_instruction VARCHAR NOT NULL,
            base_b_suite VARCHAR NOT NULL,
            base_b_instruction VARCHAR NOT NULL,
            instruction VARCHAR,
            bddl_path VARCHAR,
            bddl_sha256 VARCHAR,
            verdict VARCHAR NOT NULL CHECK (verdict IN ('valid', 'invalid')),
            reason VARCHAR NOT NULL,
            lambda_policy_queries INTEGER,
            source VARCHAR NOT NULL CHECK (source IN ('enumerated', 'declared')),
            updated_at TIMESTAMPTZ DEFAULT current_timestamp
        )""",
        """CREATE TABLE bddl_validations (
            bddl_sha256 VARCHAR NOT NULL,
            validator VARCHAR NOT NULL,
            valid BOOLEAN NOT NULL,
            reason VARCHAR NOT NULL,
            validated_at TIMESTAMPTZ DEFAULT current_timestamp,
            PRIMARY KEY (bddl_sha256, validator)
        )""",
    ],
)

_COLUMNS = (
    "composition_id, ood_suite, base_a_suite, base_a_instruction, base_b_suite, base_b_instruction, "
    "instruction, bddl_path, bddl_sha256, verdict, reason, lambda_policy_queries, source"
)


def upsert_compositions(manifest: Manifest, compositions: list[Composition]) -> None:
    rows = [
        (
            c.composition_id,
            c.ood_suite,
            c.base_a.suite,
            c.base_a.instruction,
            c.base_b.suite,
            c.base_b.instruction,
            c.instruction,
            str(c.bddl_path) if c.bddl_path else None,
            c.bddl_sha256,
            c.verdict.value,
            c.reason,
            c.lambda_policy_queries,
            c.source.value,
        )
        for c in compositions
    ]
    with manifest.transaction() as con:
        if rows:
            con.executemany(
                f"INSERT OR REPLACE INTO compositions ({_COLUMNS}, updated_at) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, current_timestamp)",
                rows,
            )


def read_compositions(
    manifest: Manifest, *, ood_suite: str | None = None, valid_only: bool = False
) -> list[Composition]:
    sql = f"SELECT {_COLUMNS} FROM compositions WHERE (? IS NULL OR ood_suite = ?)"
    if valid_only:
        sql += " AND verdict = 'valid'"
    sql += " ORDER BY ood_suite, instruction, composition_id"
    rows = manifest.fetchall(sql, [ood_suite, ood_suite])
    return [
        Composition(
            composition_id=r[0],
            ood_suite=r[1],
            base_a=TaskRef(suite=r[2], instruction=r[3]),
            base_b=TaskRef(suite=r[4], instruction=r[5]),
            instruction=r[6],
            bddl_path=Path(r[7]) if r[7] else None,
            bddl_sha256=r[8],
            verdict=CompositionVerdict(r[9]),
            reason=r[10],
            lambda_policy_queries=r[11],
            source=CompositionSource(r[12]),
        )
        for r in rows
    ]


def cached_validation(manifest: Manifest, bddl_sha256: str, validator: str) -> tuple[bool, str] | None:
    row = manifest.fetchone(
        "SELECT valid, reason FROM bddl_validations WHERE bddl_sha256 = ? AND validator = ?", [bddl_sha256, validator]
    )
    return (bool(row[0]), row[1]) if row else None


def record_validation(manifest: Manifest, bddl_sha256: str, validator: str, valid: bool, reason: str) -> None:
    with manifest.transaction() as con:
        con.execute(
            "INSERT OR REPLACE INTO bddl_validations (bddl_sha256, validator, valid, reason, validated_at) "
            "VALUES (?, ?, ?, ?, current_timestamp)",
            [bddl_sha256, validator, valid, reason],
        )
