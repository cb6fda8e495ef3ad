"""Writing and counting manifest rows: suites, tasks and episode attempts.

Inserts are idempotent: the episode uid (and the suite / task keys) are primary keys and
a row already present is kept as it is, so a rerun that repeats work adds nothing.
"""
from __future__ import annotations

import subprocess
from functools import lru_cache
from pathlib import Path
from typing import Callable

from actvla.manifest.db import Manifest
from schemas.episode import EpisodeAttempt, Origin, Verdict
from schemas.suite import SuiteSpec

EPISODE_COLUMNS = tuple(EpisodeAttempt.model_fields)
ORIGINAL_ORIGINS = (Origin.SCRIPTED, Origin.INGESTED)


OOD_SUFFIX = "_ood"


def default_base_suite(suite_name: str) -> str | None:
    """By convention an OOD suite is measured against the suite it is named after (libero_goal_ood → libero_goal)."""
    return suite_name[: -len(OOD_SUFFIX)] if suite_name.endswith(OOD_SUFFIX) else None


def register_suite(manifest: Manifest, suite: SuiteSpec, *, base_suite: str | None = None) -> None:
    """Enter a suite and its tasks.

    `base_suite`: the original suite whose volume this (synthetic) suite's is compared with
    in the parity view; defaults to `default_base_suite(suite.name)`.

    A suite first entered by name only (kind 'ingested') takes this spec's kind and source, and
    its tasks without a name / BDDL file get them: the spec is what the suite is.
    """
    base_suite = base_suite or default_base_suite(suite.name)
    if base_suite == suite.name:
        raise ValueError(f"suite {suite.name!r} cannot be its own base suite; leave base_suite=None")
    with manifest.transaction() as con:
        con.execute(
            "INSERT INTO suites (name, kind, source, step_budget, base_suite) VALUES (?, ?, ?, ?, ?) "
            "ON CONFLICT (name) DO UPDATE SET base_suite = coalesce(excluded.base_suite, suites.base_suite), "
            "kind = CASE WHEN suites.kind = 'ingested' THEN excluded.kind ELSE suites.kind END, "
            "source = CASE WHEN suites.kind = 'ingested' THEN excluded.source ELSE suites.source END",
            [suite.name, suite.kind, suite.source, suite.step_budget, base_suite],
        )
        for t in suite.tasks:
            con.execute(
                "INSERT INTO tasks (suite, instruction, name, task_index, bddl_path, step_budget) "
                "VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (suite, instruction) DO UPDATE SET "
                "name = coalesce(tasks.name, excluded.name), "
                "task_index = coalesce(tasks.task_index, excluded.task_index), "
                "bddl_path = coalesce(tasks.bddl_path, excluded.bddl_path)",
                [suite.name, t.instruction, t.name, t.index, str(t.bddl_path), t.step_budget],
            )


def register_named_suite(
    manifest: Manifest, name: str, *, kind: str, source: str, step_budget: int, instructions: list[str]
) -> None:
    """Enter a suite known only by name and instructions (e.g. an ingested dataset's), or add
    instructions to a suite already entered (whose row is kept as it is)."""
    with manifest.transaction() as con:
        con.execute(
            "INSERT INTO suites (name, kind, source, step_budget) VALUES (?, ?, ?, ?) ON CONFLICT DO NOTHING",
            [name, kind, source, step_budget],
        )
        for instruction in instructions:
            con.execute(
                "INSERT INTO tasks (suite, instruction, step_budget) VALUES (?, ?, ?) ON CONFLICT DO NOTHING",
                [name, instruction, step_budget],
            )


CompanionRows = Callable[[object, list[EpisodeAttempt]], None]  # (connection, attempts): rows about these episodes


def insert_attempts(manifest: Manifest, attempts: list[EpisodeAttempt], companions: CompanionRows | None = None) -> int:
    """Insert attempts in one transaction; returns how many were new (uids already present are skipped).

    `companions` writes other tables' rows about the same episodes (a synthetic attempt's provenance) in
    that transaction, so no reader, and no kill, ever sees one table ahead of the other."""
    if not attempts:
        return 0
    placeholders = ", ".join("?" for _ in EPISODE_COLUMNS)
    sql = f"INSERT INTO episodes ({', '.join(EPISODE_COLUMNS)}) VALUES ({placeholders}) ON CONFLICT (episode_uid) DO NOTHING"
    with manifest.transaction() as con:
        before = con.execute("SELECT count(*) FROM episodes").fetchone()[0]
        for a in attempts:
            _check_consistent(a)
            con.execute(sql, [_sql_value(getattr(a, c)) for c in EPISODE_COLUMNS])
        if companions is not None:
            companions(con, attempts)
        after = con.execute("SELECT count(*) FROM episodes").fetchone()[0]
    return int(after - before)


def get_attempt(manifest: Manifest, episode_uid: str) -> EpisodeAttempt | None:
    row = manifest.fetchone(f"SELECT {', '.join(EPISODE_COLUMNS)} FROM episodes WHERE episode_uid = ?", [episode_uid])
    return None if row is None else EpisodeAttempt(**dict(zip(EPISODE_COLUMNS, row)))


def existing_uids(manifest: Manifest, uids: list[str]) -> set[str]:
    if not uids:
        return set()
    rows = manifest.fetchall("SELECT episode_uid FROM episodes WHERE list_contains(?, episode_uid)", [uids])
    return {r[0] for r in rows}


def dataset_episode_indices(manifest: Manifest, dataset_root: str) -> list[int]:
    """Episode indices the manifest says a dataset holds (accepted rows), ascending."""
    rows = manifest.fetchall(
        "SELECT dataset_episode_index FROM episodes WHERE dataset_root = ? ORDER BY 1", [dataset_root]
    )
    return [r[0] for r in rows]


def accepted_count(manifest: Manifest, suite: str, task: str | None = None, origin: Origin | None = None) -> int:
    sql = "SELECT count(*) FROM episodes WHERE verdict = 'accepted' AND suite = ?"
    params: list = [suite]
    if task is not None:
        sql += " AND task = ?"
        params.append(task)
    if origin is not None:
        sql += " AND origin = ?"
        params.append(str(origin))
    return int(manifest.fetchone(sql, params)[0])


@lru_cache(maxsize=1)
def code_version() -> str:
    """Git commit of the code that wrote a row (``+dirty`` when the tree has changes), else the package version."""
    repo = Path(__file__).resolve().parents[2]
    try:
        sha = subprocess.run(
            ["git", "-C", str(repo), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, check=True,
        ).stdout.strip()
        return sha + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        from importlib.metadata import version

        return f"actvla-{version('actvla')}"


def _check_consistent(a: EpisodeAttempt) -> None:
    placed = a.dataset_root is not None and a.dataset_episode_index is not None
    if (a.verdict == Verdict.ACCEPTED) != placed:
        raise ValueError(
            f"episode {a.episode_uid}: verdict {a.verdict.value} with dataset position "
            f"({a.dataset_root}, {a.dataset_episode_index}); accepted episodes need both, rejected ones neither"
        )


def _sql_value(value):
    return value.value if hasattr(value, "value") else value
