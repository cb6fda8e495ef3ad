"""Table definitions of the manifest, as numbered migrations (see db.register_migration).

- ``suites``: one row per suite; ``base_suite`` names the original suite whose volume a
  synthetic (OOD) suite is measured against (NULL for an original suite).
- ``tasks``: the tasks of each suite.
- ``episodes``: one row per *attempted* episode, accepted or not. ``dataset_root`` is
  relative to the workspace (``datasets/<suite>/<origin>``) so a workspace can move;
  it and ``dataset_episode_index`` are set for accepted episodes only. ``execution_noise`` names the
  perturbation of executed actions (``ActionNoise.key``; '' = none) of DART-style originals,
  whose dataset ``action`` is the demonstrator's clean label. ``scene`` is the fingerprint of the
  scene the episode started from (actvla.sim.scene_id; NULL where unknown: ingested episodes and
  rows written before v4).
- ``parity`` (view): per original suite, accepted original episodes (scripted + ingested)
  vs accepted synthetic episodes of the suite itself and of every suite whose
  ``base_suite`` it is, and their ratio synthetic / original.
"""
from actvla.manifest.db import register_migration

register_migration(
    1,
    "suites, tasks and episodes",
    [
        """CREATE TABLE suites (
            name VARCHAR PRIMARY KEY,
            kind VARCHAR NOT NULL,
            source VARCHAR NOT NULL,
            step_budget INTEGER NOT NULL,
            base_suite VARCHAR,
            registered_at TIMESTAMPTZ DEFAULT current_timestamp
        )""",
        """CREATE TABLE tasks (
            suite VARCHAR NOT NULL,
            instruction VARCHAR NOT NULL,
            name VARCHAR,
            task_index INTEGER,
            bddl_path VARCHAR,
            step_budget INTEGER NOT NULL,
            PRIMARY KEY (suite, instruction)
        )""",
        """CREATE TABLE episodes (
            episode_uid VARCHAR PRIMARY KEY,
            suite VARCHAR NOT NULL,
            task VARCHAR NOT NULL,
            origin VARCHAR NOT NULL CHECK (origin IN ('scripted', 'ingested', 'synthetic')),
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
            CHECK ((verdict = 'accepted') = (dataset_root IS NOT NULL AND dataset_episode_index IS NOT NULL))
        )""",
        "CREATE UNIQUE INDEX episodes_dataset_position ON episodes (dataset_root, dataset_episode_index)",
    ],
)

register_migration(
    2,
    "parity view",
    [
        """CREATE VIEW parity AS
        WITH accepted AS (
            SELECT e.origin, coalesce(s.base_suite, e.suite) AS base_suite
            FROM episodes e LEFT JOIN suites s ON s.name = e.suite
            WHERE e.verdict = 'accepted'
        ),
        per_suite AS (
            SELECT base_suite AS suite,
                   count(*) FILTER (WHERE origin IN ('scripted', 'ingested')) AS original_accepted,
                   count(*) FILTER (WHERE origin = 'synthetic') AS synthetic_accepted
            FROM accepted GROUP BY base_suite
        )
        SELECT suite, original_accepted, synthetic_accepted,
               CASE WHEN original_accepted = 0 THEN NULL
                    ELSE synthetic_accepted::DOUBLE / original_accepted END AS ratio
        FROM per_suite ORDER BY suite""",
    ],
)

register_migration(
    3,
    "episodes.execution_noise: how a (scripted) episode's executed actions were perturbed",
    [  # DuckDB alters no table that an index depends on: drop it around the ALTER
        "DROP INDEX episodes_dataset_position",
        "ALTER TABLE episodes ADD COLUMN execution_noise VARCHAR NOT NULL DEFAULT ''",
        "CREATE UNIQUE INDEX episodes_dataset_position ON episodes (dataset_root, dataset_episode_index)",
    ],
)

register_migration(
    4,
    "episodes.scene: the fingerprint of the scene an episode started from",
    [
        "DROP INDEX episodes_dataset_position",
        "ALTER TABLE episodes ADD COLUMN scene VARCHAR",
        "CREATE UNIQUE INDEX episodes_dataset_position ON episodes (dataset_root, dataset_episode_index)",
    ],
)
