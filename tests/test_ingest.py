"""Ingest of LeRobot v3 LIBERO datasets written here with lerobot itself (not with our recorder)."""
from __future__ import annotations

import numpy as np
import pytest

from actvla.audit import audit
from actvla.manifest.db import open_manifest
from actvla.manifest.episodes import get_attempt
from actvla.recording.ingest import IncompatibleDataset, IngestConflict, ingest_lerobot_dataset
from schemas.episode import Origin, Verdict

TASKS = ["put the bowl on the plate", "put the cream cheese in the bowl"]


OBJECTS = [f"bowl_1.{s}" for s in ("x", "y", "z", "qx", "qy", "qz", "qw")]


def write_public_style_dataset(root, *, image="observation.images.image", wrist="observation.images.wrist_image",
                               state="observation.state", action="action", state_dim=8, dtype="video",
                               lengths=(4, 3), tasks=TASKS, fps=10, size=64, offset=0, objects=False):
    """A LIBERO-like dataset in the layout of the public LeRobot ones, through lerobot's own API.

    `offset` shifts every state and action value: a dataset of the same size with other content."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = {
        image: {"dtype": dtype, "shape": (size, size, 3), "names": ["height", "width", "channel"]},
        wrist: {"dtype": dtype, "shape": (size, size, 3), "names": ["height", "width", "channel"]},
        state: {"dtype": "float32", "shape": (state_dim,), "names": [f"s{i}" for i in range(state_dim)]},
        action: {"dtype": "float32", "shape": (7,), "names": [f"a{i}" for i in range(7)]},
    }
    if objects:
        features["observation.objects"] = {"dtype": "float32", "shape": (len(OBJECTS),), "names": OBJECTS}
    ds = LeRobotDataset.create("someone/libero_goal_demo", fps=fps, features=features, root=root,
                               robot_type="panda", use_videos=dtype == "video")
    rng = np.random.default_rng(0)
    for e, n in enumerate(lengths):
        for k in range(n):
            ds.add_frame({
                image: rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
                wrist: rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
                state: np.full(state_dim, 10 * e + k + offset, np.float32),
                action: np.full(7, -(10 * e + k + offset), np.float32),
                "task": tasks[e % len(tasks)],
                **({"observation.objects": np.zeros(len(OBJECTS), np.float32)} if objects else {}),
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
    with pytest.raises(IngestConflict, match="is a different dataset"):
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


def test_a_different_dataset_of_the_same_size_is_a_conflict_until_reingest_is_asked_for(tmp_path):
    ws = tmp_path / "ws"
    first = write_public_style_dataset(tmp_path / "first")
    second = write_public_style_dataset(tmp_path / "second", offset=100)  # same episodes and frames, other data
    ingest_lerobot_dataset(first, "someone/demos", ws, "libero_goal")

    for repo_id in ("someone/demos", "someone/demos-v2"):
        with pytest.raises(IngestConflict) as refused:
            ingest_lerobot_dataset(second, repo_id, ws, "libero_goal")
        message = str(refused.value)
        assert str(first) in message and str(second) in message and "--reingest" in message
    assert float(read(ws / "datasets/libero_goal/ingested")[0]["observation.state"][0]) == 0.0  # kept the first

    assert ingest_lerobot_dataset(first, "someone/a-copy", ws, "libero_goal").already_ingested  # same content

    result = ingest_lerobot_dataset(second, "someone/demos-v2", ws, "libero_goal", reingest=True)
    assert not result.already_ingested and result.episodes == 2
    assert float(read(ws / result.dataset_root)[0]["observation.state"][0]) == 100.0
    with open_manifest(ws) as m:
        assert m.fetchone("SELECT count(*) FROM episodes")[0] == 2
        assert m.fetchall("SELECT repo_id, source_path, content_sha256 FROM ingests") == [
            ("someone/demos-v2", str(second.resolve()), result.content_sha256)]
        assert m.fetchone("SELECT DISTINCT run_id FROM episodes")[0] == "ingest:someone/demos-v2"
    assert ingest_lerobot_dataset(second, "someone/demos-v2", ws, "libero_goal").already_ingested

    with pytest.raises(IngestConflict, match="repo id 'someone/demos-v2' already names another dataset"):
        ingest_lerobot_dataset(first, "someone/demos-v2", ws, "my_goal", register_unknown_tasks=True)


def test_instructions_must_be_tasks_of_the_suite_unless_registered_on_request(tmp_path):
    ws = tmp_path / "ws"
    src = write_public_style_dataset(tmp_path / "download", tasks=["  Put the BOWL on   the plate ", "do a backflip"])
    with pytest.raises(IncompatibleDataset, match="'do a backflip'") as refused:
        ingest_lerobot_dataset(src, "someone/odd", ws, "libero_goal")
    assert "--register-unknown-tasks" in str(refused.value) and "put the bowl on the plate" not in str(
        refused.value).split("The suite's tasks")[0]
    assert not (ws / "datasets").exists()

    result = ingest_lerobot_dataset(src, "someone/odd", ws, "libero_goal", register_unknown_tasks=True)
    assert result.tasks == ("do a backflip", "put the bowl on the plate")
    assert result.unregistered_tasks == ("do a backflip",)
    with open_manifest(ws) as m:
        assert get_attempt(m, "libero_goal/ingested/000000").task == "put the bowl on the plate"
        assert m.fetchall("SELECT instruction, name, bddl_path IS NOT NULL FROM tasks ORDER BY 1") == [
            ("do a backflip", None, False), ("put the bowl on the plate", "put_the_bowl_on_the_plate", True)]


@pytest.mark.parametrize(
    "originals, message",
    [({"fps": 20}, "recorded at 10 fps, the scripted originals of libero_goal .* at 20 fps"),
     ({"fps": 10, "size": 128}, r"has images of shape \(64, 64, 3\), the scripted originals of libero_goal .* \(128, 128, 3\)")],
)
def test_fps_and_image_size_must_match_the_suites_originals(tmp_path, originals, message):
    ws = tmp_path / "ws"
    write_public_style_dataset(ws / "datasets/libero_goal/scripted", dtype="image", lengths=(2,), **originals)
    src = write_public_style_dataset(tmp_path / "download", dtype="image", lengths=(2,))
    with pytest.raises(IncompatibleDataset, match=message):
        ingest_lerobot_dataset(src, "someone/slow", ws, "libero_goal")
    assert not (ws / "datasets/libero_goal/ingested").exists()
    elsewhere = ingest_lerobot_dataset(src, "someone/slow", ws, "my_goal", register_unknown_tasks=True)
    assert elsewhere.episodes == 1  # a suite without originals takes it


def test_suite_and_task_rows_say_what_the_suite_is(tmp_path):
    from actvla.manifest.episodes import register_named_suite, register_suite
    from actvla.sim.suites import load_suite

    ws = tmp_path / "ws"
    ingest_lerobot_dataset(write_public_style_dataset(tmp_path / "download"), "someone/demos", ws, "libero_goal")
    with open_manifest(ws) as m:
        assert m.fetchall("SELECT kind, source FROM suites") == [("libero", "libero_goal")]
        assert m.fetchone("SELECT count(*) FROM tasks WHERE name IS NULL OR bddl_path IS NULL")[0] == 0

    # a workspace an older ingest wrote (kind 'ingested', tasks by instruction only), then `originals`
    m = open_manifest(tmp_path / "old")
    register_named_suite(m, "libero_goal", kind="ingested", source="someone/demos (/data)", step_budget=300,
                         instructions=TASKS)
    register_suite(m, load_suite("libero_goal"))  # what `actvla originals --suite libero_goal` enters
    assert m.fetchall("SELECT kind, source FROM suites") == [("libero", "libero_goal")]
    assert m.fetchall("SELECT name FROM tasks WHERE instruction = ?", [TASKS[0]]) == [("put_the_bowl_on_the_plate",)]
    assert m.fetchone("SELECT count(*) FROM tasks WHERE bddl_path IS NULL")[0] == 0


def test_ingest_says_which_policies_can_train_on_the_dataset(tmp_path, capsys):
    from actvla.cli import main

    src = write_public_style_dataset(tmp_path / "download", dtype="image", lengths=(2,))
    assert main(["--workspace", str(tmp_path / "ws"), "ingest", "--from", str(src), "--repo-id", "someone/demos",
                 "--suite", "libero_goal"]) == 0
    out = capsys.readouterr().out  # cameras + state, no object poses: the camera-only model trains on it, no other
    assert "trainable with the training presets camera, camera-smoke" in out
    assert "not: smoke, default, paper need observation.objects" in out

    with_objects = write_public_style_dataset(tmp_path / "objects", dtype="image", lengths=(2,), objects=True)
    result = ingest_lerobot_dataset(with_objects, "someone/with-objects", tmp_path / "ws2", "libero_goal")
    assert "smoke" in result.trainable_presets
    assert result.training_note.startswith("trainable with the training presets")

    assert main(["--workspace", str(tmp_path / "ws"), "ingest", "--from", str(with_objects), "--repo-id",
                 "someone/with-objects", "--suite", "libero_goal"]) == 2
    assert "--reingest" in capsys.readouterr().err


def test_a_copied_workspace_knows_its_ingested_source(tmp_path):
    from actvla.copy_originals import copy_originals

    src = write_public_style_dataset(tmp_path / "download", dtype="image", lengths=(2,))
    ingest_lerobot_dataset(src, "someone/demos", tmp_path / "old", "libero_goal")
    assert copy_originals(tmp_path / "old", tmp_path / "new").rows_inserted["ingests"] == 1
    assert ingest_lerobot_dataset(src, "someone/demos", tmp_path / "new", "libero_goal").already_ingested
