"""The teacher tables (migrations 51-59; 50 is the scenes module's).

- Migration 51 rebuilds ``episodes`` to admit origin ``teacher`` (DuckDB cannot drop the CHECK on
  ``origin``): the same columns in the same order, rows copied, its unique dataset-position index recreated.
  The views that read ``episodes`` (``parity``, ``scene_overlap``) bind by name and keep working; ``parity``
  counts no teacher episode as synthetic.
- ``teacher_episodes``: provenance of every teacher episode, accepted or not (actvla.teacher): the source
  workspace, the source synthetic episode, the checkpoint and steering key that drove it, the replay's verdict.
  Its outcome and dataset position are the ``episodes`` row of the same uid (origin ``teacher``), written in
  that row's transaction (`teacher_provenance_of`).
"""
from __future__ import annotations

from collections.abc import Sequence

from actvla.manifest.db import Manifest, register_migration
from actvla.manifest.episodes import CompanionRows
from schemas.episode import EpisodeAttempt
from schemas.teacher import TeacherAttempt

register_migration(
    51,
    "episodes: admit origin 'teacher' (another policy's accepted rollouts replayed with cameras)",
    [
        """CREATE TABLE episodes_v51 (
            episode_uid VARCHAR PRIMARY KEY,
            suite VARCHAR NOT NULL,
            task VARCHAR NOT NULL,
            origin VARCHAR NOT NULL CHECK (origin IN ('scripted', 'ingested', 'synthetic', 'teacher')),
            seed BIGINT NOT NULL,
            init_state_id INTEGER NOT NULL,
            success BOOLEAN NOT NULL,
            steps INTEGER NOT NULL,
            step_budget INTEGER NOT NULL,
            verdict VARCHAR NOT NULL,
            reason VARCHAR NOT NULL DEFAULT '',
            dataset_root VARCHAR,
            dataset_episode_index INTEGER,
            code_version VARCHAR NOT NULL,
            run_id VARCHAR NOT NULL,
            created_at TIMESTAMPTZ NOT NULL,
            execution_noise VARCHAR NOT NULL DEFAULT '',
            scene VARCHAR,
            CHECK ((verdict = 'accepted') = (dataset_root IS NOT NULL AND dataset_episode_index IS NOT NULL))
        )""",
        "INSERT INTO episodes_v51 SELECT episode_uid, suite, task, origin, seed, init_state_id, success, steps, "
        "step_budget, verdict, reason, dataset_root, dataset_episode_index, code_version, run_id, created_at, "
        "execution_noise, scene FROM episodes",
        "DROP INDEX episodes_dataset_position",
        "DROP TABLE episodes",
        "ALTER TABLE episodes_v51 RENAME TO episodes",
        "CREATE UNIQUE INDEX episodes_dataset_position ON episodes (dataset_root, dataset_episode_index)",
    ],
)

register_migration(
    52,
    "teacher_episodes: provenance of every teacher episode (source workspace, episode, checkpoint, steering)",
    [
        """CREATE TABLE teacher_episodes (
            episode_uid VARCHAR PRIMARY KEY,
            ood_suite VARCHAR NOT NULL,
            task VARCHAR NOT NULL,
            source_workspace VARCHAR NOT NULL,
            source_episode_uid VARCHAR NOT NULL,
            source_checkpoint_sha256 VARCHAR NOT NULL,
            source_steering VARCHAR NOT NULL,
            seed BIGINT NOT NULL,
            init_state_id INTEGER NOT NULL,
            verdict VARCHAR NOT NULL,
            reason VARCHAR NOT NULL,
            created_at TIMESTAMPTZ DEFAULT current_timestamp
        )""",
    ],
)

_COLUMNS = tuple(TeacherAttempt.model_fields)


def teacher_provenance_of(attempts: Sequence[TeacherAttempt]) -> CompanionRows:
    """Companion rows for `insert_attempts`: each teacher episode's provenance enters with its `episodes` row,
    with that row's verdict and reason (the camera replay's, which may differ from the blind re-judging's)."""
    by_uid = {a.episode_uid: a for a in attempts}

    def insert(con, episodes: list[EpisodeAttempt]) -> None:
        rows = [by_uid[e.episode_uid].model_copy(update={"verdict": e.verdict.value, "reason": e.reason})
                for e in episodes if e.episode_uid in by_uid]
        if rows:
            con.executemany(
                f"INSERT INTO teacher_episodes ({', '.join(_COLUMNS)}) VALUES ({', '.join('?' for _ in _COLUMNS)}) "
                "ON CONFLICT (episode_uid) DO NOTHING",
                [[getattr(r, c) for c in _COLUMNS] for r in rows],
            )

    return insert


def taught(manifest: Manifest, uids: Sequence[str]) -> dict[str, tuple[str, str]]:
    """{teacher episode uid: (verdict, reason)} of those among `uids` that already have an `episodes` row."""
    if not uids:
        return {}
    rows = manifest.fetchall(
        "SELECT episode_uid, verdict, reason FROM episodes WHERE origin = 'teacher' AND list_contains(?, episode_uid)",
        [list(uids)],
    )
    return {str(u): (str(v), str(r)) for u, v, r in rows}


def teacher_counts(con) -> dict[str, int]:
    """{base suite (or the suite itself, without one): accepted teacher episodes of it and of the suites measured
    against it}, the counts `actvla audit` shows beside the synthetic ones (grouped as the `parity` view groups
    them). `con`: an open connection (the audit reads every count from one)."""
    rows = con.execute(
        """SELECT coalesce(s.base_suite, e.suite), count(*) FROM episodes e LEFT JOIN suites s ON s.name = e.suite
           WHERE e.verdict = 'accepted' AND e.origin = 'teacher' GROUP BY ALL"""
    ).fetchall()
    return {str(suite): int(n) for suite, n in rows}
