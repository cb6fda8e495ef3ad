"""The held-out rule at evaluation: a checkpoint is not scored on a scene its training data started from.

The scenes of an evaluated task are its published ones (every shipped init state, whether this
preset runs it or not) and, for a task that samples placements, the scenes its episodes' env
seeds draw. They are compared by fingerprint (actvla.sim.scene_id) with the start scenes of the
checkpoint's training episodes, as the manifest records them.
"""
from __future__ import annotations

from pathlib import Path

from actvla.evaluation.protocol import episode_jobs
from actvla.manifest.db import Manifest
from actvla.manifest.scenes import record_evaluation_scenes, training_rows
from actvla.publish import published_training_rows
from actvla.sim.env import LiberoEnv
from actvla.sim.scene_id import layout_of, published_scenes
from schemas.evaluation import EvalPreset
from schemas.policy import CheckpointRecord
from schemas.suite import SuiteSpec, TaskSpec

SHOWN = 5  # overlapping episodes named in the refusal


class SceneOverlapError(ValueError):
    """The checkpoint's training data holds a scene the evaluation would score it on."""


def task_scenes(task: TaskSpec, preset: EvalPreset, published: dict[int, str]) -> set[str]:
    """Every scene an evaluation of `task` under `preset` uses or publishes (`published`: its shipped ones)."""
    if published:
        return set(published.values())
    layout = layout_of(task)
    with LiberoEnv(task) as env:
        return {layout.fingerprint(env.sampled_start(j.env_seed))
                for seed in range(preset.seeds) for j in episode_jobs(task, seed, preset)}


def check_held_out(
    manifest: Manifest, workspace: Path, record: CheckpointRecord, selection: list[tuple[SuiteSpec, list[TaskSpec]]],
    preset: EvalPreset, *, allow_overlap: bool = False, checkpoint_dir: Path | None = None,
) -> int:
    """Training episodes of `record` that start from a scene of the evaluated tasks (0 on a clean split):
    those this workspace's manifest knows, and those a published checkpoint lists (`checkpoint_dir`,
    actvla.publish).

    Enters the tasks' published scenes in `evaluation_scenes`. Raises SceneOverlapError when the
    count is not 0, unless `allow_overlap` (the report then carries the count)."""
    scenes: dict[str, str] = {}
    for suite, tasks in selection:
        for task in tasks:
            published = published_scenes(task)
            record_evaluation_scenes(manifest, suite.name, task.instruction, published)
            scenes.update({s: f"{suite.name}: {task.instruction}" for s in task_scenes(task, preset, published)})
    rows = training_rows(manifest, workspace, record)
    if checkpoint_dir is not None:
        known = {r[0] for r in rows}
        rows += [r for r in published_training_rows(checkpoint_dir, record) if r[0] not in known]
    overlap = [r for r in rows if r[4] in scenes]
    if overlap and not allow_overlap:
        named = "\n  ".join(f"{o} episode {uid[:12]} ({suite}: {task}) starts from the scene of {scenes[scene]}"
                            for uid, suite, task, o, scene in overlap[:SHOWN])
        more = f"\n  … and {len(overlap) - SHOWN} more" if len(overlap) > SHOWN else ""
        raise SceneOverlapError(
            f"checkpoint {record.checkpoint_id} was trained on {len(overlap)} episodes that start from scenes this "
            f"evaluation would score it on:\n  {named}{more}\nA score there is not held out. Record originals from "
            "other placements (`actvla originals` does by default; --placements shipped starts from the evaluation's "
            "init states) and retrain, or pass --allow-scene-overlap to score it anyway (the report names the count)."
        )
    return len(overlap)
