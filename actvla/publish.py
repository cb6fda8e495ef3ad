"""A checkpoint made portable: its files, and the scenes its training episodes started from.

`actvla evaluate` refuses to score a checkpoint on a scene it was trained on, by looking its
training episodes up in the workspace's manifest. A checkpoint copied to another machine (the
ones behind docs/results.md ship in `published/`) has no such manifest there, so publishing
writes those episodes' scene fingerprints beside the weights (`training_scenes.json`, tied to
the weights' sha256), and the check reads them wherever the checkpoint is evaluated.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

from actvla.files import replaced_directory
from actvla.manifest.db import open_manifest
from actvla.manifest.scenes import training_rows
from actvla.policy.checkpoint import read_record
from schemas.policy import CheckpointRecord

TRAINING_SCENES_FILE = "training_scenes.json"
COLUMNS = ("episode_uid", "suite", "task", "origin", "scene")


def publish_checkpoint(workspace: Path, checkpoint_dir: Path, out: Path) -> Path:
    """Copy `checkpoint_dir` to `out`/<checkpoint id>/ with its training episodes' scenes from `workspace`'s
    manifest (read only). Refuses a checkpoint whose training episodes the manifest does not all know."""
    workspace, checkpoint_dir = Path(workspace).resolve(), Path(checkpoint_dir)
    record = read_record(checkpoint_dir)
    outside = [d.root for d in record.datasets if not Path(d.root).resolve().is_relative_to(workspace)]
    if outside:
        raise ValueError(f"checkpoint {record.checkpoint_id} trained on datasets outside {workspace}: {outside}; "
                         "publish it from the workspace that recorded them (--workspace)")
    with open_manifest(workspace, read_only=True) as manifest:
        rows = training_rows(manifest, workspace, record)
    expected = sum(len(d.episodes) for d in record.datasets)
    unscened = [r[0] for r in rows if not r[4]]
    if len(rows) != expected or unscened:
        raise ValueError(f"the manifest of {workspace} knows {len(rows)} of checkpoint {record.checkpoint_id}'s "
                         f"{expected} training episodes, {len(unscened)} of them without a scene fingerprint: "
                         "a published list would not cover its training data (retrain on data this workspace "
                         "recorded)")
    target = Path(out) / record.checkpoint_id
    with replaced_directory(target) as tmp:
        shutil.copytree(checkpoint_dir, tmp, dirs_exist_ok=True)
        scenes = {"checkpoint_id": record.checkpoint_id, "sha256": record.sha256, "columns": list(COLUMNS),
                  "episodes": [list(r) for r in sorted(rows)]}
        (tmp / TRAINING_SCENES_FILE).write_text(json.dumps(scenes, indent=1) + "\n")
    return target


def published_training_rows(checkpoint_dir: Path, record: CheckpointRecord) -> list[tuple]:
    """The training episodes a published checkpoint lists ([] if it lists none), as `training_rows` gives them."""
    path = Path(checkpoint_dir) / TRAINING_SCENES_FILE
    if not path.exists():
        return []
    listed = json.loads(path.read_text())
    if listed.get("sha256") != record.sha256 or listed.get("columns") != list(COLUMNS):
        raise ValueError(f"{path} lists the training scenes of other weights (sha256 {str(listed.get('sha256'))[:12]}…, "
                         f"these are {record.sha256[:12]}…): publish the checkpoint again")
    return [tuple(r) for r in listed["episodes"]]
