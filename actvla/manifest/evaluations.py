"""The `evaluations` and `evaluation_episodes` tables (migrations 35-39).

One `evaluations` row per (checkpoint sha256, suite, task, seed, preset, steering and its
resolved λ, step budget) — the evaluation_id hashes exactly these — with its episodes in
`evaluation_episodes`. A row is written with its episodes in one transaction, so a row that
exists is complete and a rerun skips it.
"""
from __future__ import annotations

import hashlib

from actvla.manifest.db import Manifest, register_migration
from schemas.evaluation import EpisodeResult, TaskEvaluation

register_migration(
    35,
    "evaluations: success per checkpoint, suite, task, seed, preset and steering; and their episodes",
    [
        """CREATE TABLE evaluations (
            evaluation_id VARCHAR PRIMARY KEY,
            checkpoint_id VARCHAR NOT NULL,
            checkpoint_sha256 VARCHAR NOT NULL,
            suite VARCHAR NOT NULL,
            task VARCHAR NOT NULL,
            seed INTEGER NOT NULL,
            episodes INTEGER NOT NULL,
            successes INTEGER NOT NULL,
            success_rate DOUBLE NOT NULL,
            step_budget INTEGER NOT NULL,
            steering VARCHAR,
            steering_lam INTEGER,
            preset VARCHAR NOT NULL,
            run_id VARCHAR NOT NULL,
            code_version VARCHAR,
            created_at TIMESTAMPTZ NOT NULL
        )""",
        """CREATE TABLE evaluation_episodes (
            evaluation_id VARCHAR NOT NULL,
            episode INTEGER NOT NULL,
            env_seed BIGINT NOT NULL,
            init_state_id INTEGER NOT NULL,
            success BOOLEAN NOT NULL,
            steps INTEGER NOT NULL,
            verdict VARCHAR NOT NULL,
            reason VARCHAR NOT NULL,
            PRIMARY KEY (evaluation_id, episode)
        )""",
    ],
)

register_migration(
    36,
    "evaluation_episodes.scene: the fingerprint of each evaluated episode's start scene",
    ["ALTER TABLE evaluation_episodes ADD COLUMN scene VARCHAR"],
)

_COLUMNS = (
    "evaluation_id", "checkpoint_id", "checkpoint_sha256", "suite", "task", "seed", "episodes", "successes",
    "success_rate", "step_budget", "steering", "steering_lam", "preset", "run_id", "code_version", "created_at",
)
_EPISODE_COLUMNS = tuple(EpisodeResult.model_fields)


# 3: env seeds in the range kept for evaluation (actvla.sim.scene_id); 2: seed s starts at init state
# s·episodes (actvla.evaluation.protocol); 1: every seed at state 0
PROTOCOL = 3


def evaluation_id(
    checkpoint_sha256: str, suite: str, task: str, seed: int, preset: str, steering: str | None,
    steering_lam: int | None, step_budget: int,
) -> str:
    """Stable key of one evaluation: the same inputs always give the same id (reruns skip it).
    PROTOCOL is part of it, so rows of an earlier protocol are not reused."""
    lam = "" if steering_lam is None else str(steering_lam)
    key = "|".join([checkpoint_sha256, suite, task, str(seed), preset, steering or "", lam, str(step_budget),
                    f"protocol{PROTOCOL}"])
    return hashlib.sha1(key.encode()).hexdigest()[:16]


def record_evaluation(manifest: Manifest, row: TaskEvaluation) -> None:
    """Insert a row and its episodes together; an id already present is kept as it is."""
    if len(row.episode_results) != row.episodes:
        raise ValueError(f"evaluation {row.evaluation_id}: {len(row.episode_results)} episode rows for {row.episodes} episodes")
    with manifest.transaction() as con:
        if con.execute("SELECT 1 FROM evaluations WHERE evaluation_id = ?", [row.evaluation_id]).fetchone():
            return
        con.execute(
            f"INSERT INTO evaluations ({', '.join(_COLUMNS)}) VALUES ({', '.join('?' for _ in _COLUMNS)})",
            [getattr(row, c) for c in _COLUMNS],
        )
        con.executemany(
            f"INSERT INTO evaluation_episodes (evaluation_id, {', '.join(_EPISODE_COLUMNS)}) "
            f"VALUES (?, {', '.join('?' for _ in _EPISODE_COLUMNS)})",
            [[row.evaluation_id, *(getattr(e, c) for c in _EPISODE_COLUMNS)] for e in row.episode_results],
        )


def get_evaluation(manifest: Manifest, evaluation_id: str) -> TaskEvaluation | None:
    """The stored row with its episodes, or None."""
    with manifest.connect() as con:
        row = con.execute(
            f"SELECT {', '.join(_COLUMNS)} FROM evaluations WHERE evaluation_id = ?", [evaluation_id]
        ).fetchone()
        if row is None:
            return None
        episodes = con.execute(
            f"SELECT {', '.join(_EPISODE_COLUMNS)} FROM evaluation_episodes WHERE evaluation_id = ? ORDER BY episode",
            [evaluation_id],
        ).fetchall()
    return TaskEvaluation(
        **dict(zip(_COLUMNS, row)),
        episode_results=tuple(EpisodeResult(**dict(zip(_EPISODE_COLUMNS, e))) for e in episodes),
    )


def list_evaluations(manifest: Manifest, *, checkpoint_id: str | None = None) -> list[TaskEvaluation]:
    """Rows (without episodes) in creation order, optionally of one checkpoint."""
    rows = manifest.fetchall(
        f"SELECT {', '.join(_COLUMNS)} FROM evaluations WHERE (? IS NULL OR checkpoint_id = ?) "
        "ORDER BY created_at, suite, task, seed",
        [checkpoint_id, checkpoint_id],
    )
    return [TaskEvaluation(**dict(zip(_COLUMNS, r))) for r in rows]
