"""Ingest of LeRobot v3 LIBERO datasets written here with lerobot itself (not with our recorder)."""
from __future__ import annotations

import numpy as np
import pytest

from actvla.audit import audit
from actvla.manifest.db import open_manifest
from actvla.manifest.episodes import get_attempt
from actvla.recording.ingest import IncompatibleDataset, ingest_lerobot_dataset
from schemas.episode import Origin, Verdict

TASKS = ["put the bowl on the plate", "put the cream cheese in the bowl"]


def write_public_style_dataset(root, *, image="observation.images.image", wrist="observation.images.wrist_image",
                               state="observation.state", action="action", state_dim=8, dtype="video",
                               lengths=(4, 3)):
    """A LIBERO-like dataset in the layout of the public LeRobot ones, through lerobot's own API."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        image: {"dtype": dtype, "shape": (64, 64, 3), "names": ["height", "width", "channel"]},
        wrist: {"dtype": dtype, "shape": (64, 64, 3), "names": ["height", "width", "channel"]},
        state: {"dtype": "float32", "shape": (state_dim,), "names": [f"s{i}" for i in range(state_dim)]},
        action: {"dtype": "float32", "shape": (7,), "names": [f"a{i}" for i in range(7)]},
    }
    ds = LeRobotDataset.create("someone/libero_goal_demo", fps=10, features=features, root=root,
                               robot_type="panda", use_videos=dtype == "video")
    rng = np.random.default_rng(0)
    for e, n in enumerate(lengths):
        for k in range(n):
            ds.add_frame({
                image: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
                wrist: rng.integers(0, 255, (64, 64, 3), dtype=np.uint8),
                state: np.full(state_dim, 10 * e + k, np.float32),
                action: np.full(7, -(10 * e + k), np.float32),
                "task": TASKS[e % len(TASKS)],
            })
        ds.save_episode()
    ds.finalize()
    return root


def read(root):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset("actvla/ingested", root=root)


def test_ingest_public_names_registers_episodes_and_is_idempotent(tmp_path):
    src = write_public_style_dataset(tmp_path / "download")
    ws = tmp_path / "ws"
    result = ingest_lerobot_dataset(src, "someone/libero_goal_demo", ws, "libero_goal")
    assert (result.episodes, result.frames, result.renamed_features) == (2, 7, {})
    assert result.dataset_root == "datasets/libero_goal/ingested"
    assert set(result.tasks) == set(TASKS)

    ds = read(ws / result.dataset_root)
    assert ds.num_episodes == 2 and len(ds) == 7
    assert float(ds[5]["observation.state"][0]) == 11.0
    with open_manifest(ws) as m:
        row = get_attempt(m, "libero_goal/ingested/000001")
        assert (row.origin, row.verdict, row.steps, row.dataset_episode_index) == (
            Origin.INGESTED, Verdict.ACCEPTED, 3, 1)
        assert row.task == TASKS[1] and row.step_budget == 300
        assert m.fetchone("SELECT count(*) FROM tasks WHERE suite = 'libero_goal'")[0] == 2
    assert [(p.suite, p.original_accepted) for p in audit(ws).parity] == [("libero_goal", 2)]

    again = ingest_lerobot_dataset(src, "someone/libero_goal_demo", ws, "libero_goal")
    assert again.already_ingested and again.episodes == 2
    assert audit(ws).attempted == 2

    other = write_public_style_dataset(tmp_path / "other", lengths=(2,))
    with pytest.raises(ValueError, match="already holds an ingested dataset"):
        ingest_lerobot_dataset(other, "someone/else", ws, "libero_goal")


def test_ingest_maps_older_public_feature_names(tmp_path):
    src = write_public_style_dataset(tmp_path / "download", image="image", wrist="wrist_image", state="state",
                                     action="actions", dtype="image")
    ws = tmp_path / "ws"
    result = ingest_lerobot_dataset(src, "someone/libero_pngs", ws, "libero_goal")
    assert result.renamed_features == {
        "image": "observation.images.image", "wrist_image": "observation.images.wrist_image",
        "state": "observation.state", "actions": "action"}
    source, mapped = read(src), read(ws / result.dataset_root)
    assert set(mapped.meta.camera_keys) == {"observation.images.image", "observation.images.wrist_image"}
    for i in (0, 6):
        np.testing.assert_array_equal(mapped[i]["observation.images.wrist_image"], source[i]["wrist_image"])
        np.testing.assert_array_equal(mapped[i]["action"], source[i]["actions"])
    assert "observation.state" in mapped.meta.stats and "state" not in mapped.meta.stats
    assert read(src).meta.features.keys() >= {"image", "state"}  # the user's copy is untouched


@pytest.mark.parametrize(
    "kwargs, message",
    [({"state_dim": 9}, r"feature 'observation.state' has shape \(9,\); expected float32 of shape \(8,\)"),
     ({"action": "effort"}, r"missing feature 'action' \(also looked for actions\)")],
)
def test_mismatching_features_are_named_and_nothing_is_written(tmp_path, kwargs, message):
    src = write_public_style_dataset(tmp_path / "download", dtype="image", lengths=(2,), **kwargs)
    ws = tmp_path / "ws"
    with pytest.raises(IncompatibleDataset, match=message):
        ingest_lerobot_dataset(src, "someone/bad", ws, "libero_goal")
    assert not (ws / "datasets").exists()


def test_a_directory_that_is_no_dataset_is_named(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(IncompatibleDataset, match="no meta/info.json"):
        ingest_lerobot_dataset(tmp_path / "empty", "x/y", tmp_path / "ws", "libero_goal")


def test_unwritable_workspace_is_named(tmp_path):
    src = write_public_style_dataset(tmp_path / "download", dtype="image", lengths=(2,))
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    with pytest.raises(PermissionError, match="--workspace"):
        ingest_lerobot_dataset(src, "x/y", blocker / "ws", "libero_goal")


def test_a_second_ingest_into_the_same_dataset_at_once_is_refused(tmp_path):
    from actvla.recording.writer import lock_dataset
    from actvla.workspace import dataset_root

    src = write_public_style_dataset(tmp_path / "download")
    ws = tmp_path / "ws"
    with lock_dataset(dataset_root(ws, "libero_goal", "ingested")):  # another ingest holds it
        with pytest.raises(RuntimeError, match="being written by another process"):
            ingest_lerobot_dataset(src, "someone/libero_goal_demo", ws, "libero_goal")
    assert not (ws / "datasets" / "libero_goal" / "ingested").exists()
    assert ingest_lerobot_dataset(src, "someone/libero_goal_demo", ws, "libero_goal").episodes == 2
