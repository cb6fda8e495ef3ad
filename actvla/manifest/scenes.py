"""Evaluation scenes and their overlap with training episodes (migrations 50-59).

- ``evaluation_scenes``: the published scenes of every evaluated task (one row per shipped init
  state, whether or not an evaluation ran it), written by `actvla evaluate`.
- ``evaluation_scene_set`` (view): per suite, every scene an evaluation uses: the published ones
  and those its episodes started from (tasks without init states sample theirs).
- ``scene_overlap`` (view): accepted training episodes (any origin) that start from a scene of an
  evaluated suite, one row per (evaluated suite, episode). The clean protocol keeps it empty.
"""
from __future__ import annotations

from pathlib import Path

from actvla.manifest.db import Manifest, register_migration
from schemas.policy import CheckpointRecord

register_migration(
    50,
    "evaluation_scenes; views evaluation_scene_set and scene_overlap",
    [
        """CREATE TABLE evaluation_scenes (
            suite VARCHAR NOT NULL,
            task VARCHAR NOT NULL,
            init_state_id INTEGER NOT NULL,
            scene VARCHAR NOT NULL,
            PRIMARY KEY (suite, task, init_state_id)
        )""",
        """CREATE VIEW evaluation_scene_set AS
        SELECT suite, task, scene FROM evaluation_scenes
        UNION
        SELECT v.suite, v.task, ee.scene FROM evaluation_episodes ee JOIN evaluations v USING (evaluation_id)
        WHERE ee.scene IS NOT NULL""",
        """CREATE VIEW scene_overlap AS
        SELECT DISTINCT s.suite AS evaluated_suite, e.episode_uid, e.suite, e.task, e.origin, e.scene
        FROM episodes e JOIN evaluation_scene_set s ON e.scene = s.scene
        WHERE e.verdict = 'accepted'""",
    ],
)


def record_evaluation_scenes(manifest: Manifest, suite: str, task: str, scenes: dict[int, str]) -> None:
    """Enter a task's published scenes ({init state id: fingerprint}); rows already there stay."""
    if not scenes:
        return
    with manifest.transaction() as con:
        con.executemany(
            "INSERT INTO evaluation_scenes (suite, task, init_state_id, scene) VALUES (?, ?, ?, ?) ON CONFLICT DO NOTHING",
            [[suite, task, i, s] for i, s in sorted(scenes.items())],
        )


def training_rows(manifest: Manifest, workspace: Path, record: CheckpointRecord) -> list[tuple]:
    """(episode_uid, suite, task, origin, scene) of the checkpoint's training episodes this manifest knows
    (a dataset outside the workspace has no rows here)."""
    workspace = Path(workspace).resolve()
    rows = []
    for d in record.datasets:
        try:
            root = Path(d.root).resolve().relative_to(workspace).as_posix()
        except ValueError:
            continue
        rows += manifest.fetchall(
            "SELECT episode_uid, suite, task, origin, scene FROM episodes WHERE dataset_root = ? "
            "AND list_contains(?, dataset_episode_index)",
            [root, list(d.episodes)],
        )
    return rows
