"""Recording real LIBERO episodes into LeRobot v3 datasets, reading them back, and crash safety.

The crash tests SIGKILL a real recording process at three points (inside an episode,
after lerobot's finalize but before the manifest row, after the manifest row but before
the journal is cleared) and check that the next writer leaves dataset and manifest equal.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from actvla.manifest.db import open_manifest
from actvla.manifest.episodes import code_version, dataset_episode_indices, get_attempt
from actvla.recording import journal, publish
from actvla.recording.features import (
    dataset_features,
    frame_from_obs,
    quat_to_axis_angle,
    scene_instances,
    suite_instances,
)
from actvla.recording.writer import DatasetMismatch, EpisodeWriter
from actvla.sim.env import LiberoEnv
from actvla.sim.suites import load_init_states, load_suite
from schemas.episode import EpisodeAttempt, Origin, Verdict
from schemas.recording import STATE_ONLY, RecordingConfig
from reference_data import REFERENCE_OOD

REPO = Path(__file__).resolve().parent.parent
OOD_GOAL = REFERENCE_OOD / "libero_goal_ood"
NAMES = ("akita_black_bowl_1", "flat_stove_1")


def attempt(uid: str, steps: int, suite: str = "libero_goal", task: str = "put the bowl on the plate",
            origin: Origin = Origin.SCRIPTED, verdict: Verdict = Verdict.ACCEPTED) -> EpisodeAttempt:
    return EpisodeAttempt(
        episode_uid=uid, suite=suite, task=task, origin=origin, seed=0, init_state_id=0,
        success=verdict == Verdict.ACCEPTED, steps=steps, step_budget=300, verdict=verdict,
        code_version=code_version(), run_id="test",
    )


def plain_frames(n: int, names=NAMES, task: str = "put the bowl on the plate", start: float = 0.0,
                 config: RecordingConfig = STATE_ONLY):
    """Frames with the contract's shapes (for tests about the writer, not about LIBERO)."""
    rng = np.random.default_rng(int(start))
    for k in range(n):
        value = start + k
        size = config.image_size
        images = {f"observation.images.{key}": rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
                  for key, cam in (("image", "agentview"), ("wrist_image", "robot0_eye_in_hand"))
                  if cam in config.cameras}
        yield {**images,
            "observation.state": np.full(8, value, np.float32),
            "observation.joint_pos": np.full(7, value, np.float32),
            "observation.objects": np.full(7 * len(names), value, np.float32),
            "action": np.full(7, value, np.float32),
            "task": task,
        }


def read_dataset(root: Path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"actvla/{root.parent.name}_{root.name}", root=root)


def dataset_matches_manifest(workspace: Path, root: Path) -> int:
    """Assert the dataset is readable and its episodes are exactly the manifest's rows; return the count."""
    with open_manifest(workspace) as m:
        indices = dataset_episode_indices(m, root.relative_to(workspace).as_posix())
    if not indices:
        assert not (root / "meta" / "info.json").exists() or json.loads(
            (root / "meta" / "info.json").read_text())["total_episodes"] == 0
        return 0
    ds = read_dataset(root)
    assert indices == list(range(ds.num_episodes))
    assert len(ds) == ds.meta.total_frames == sum(ds.meta.episodes["length"])
    return ds.num_episodes


# -- features -------------------------------------------------------------------------
def test_suite_object_list_is_the_union_of_its_scenes_without_the_table():
    suite = load_suite(str(OOD_GOAL))
    names = suite_instances(suite)
    assert "basket_1" in names and "bbq_sauce_1" in names and "flat_stove_1" in names
    assert "main_table" not in names
    assert list(names) == sorted(names)
    assert all(set(scene_instances(t)) <= set(names) for t in suite.tasks)
    assert any(set(scene_instances(t)) != set(names) for t in suite.tasks)  # scenes differ inside the suite


def test_quaternion_to_axis_angle():
    angle = 0.7
    q = np.array([0, 0, np.sin(angle / 2), np.cos(angle / 2)])  # xyzw, about z
    np.testing.assert_allclose(quat_to_axis_angle(q), [0, 0, angle], atol=1e-12)
    np.testing.assert_array_equal(quat_to_axis_angle(np.array([0, 0, 0, 1.0])), np.zeros(3))


def test_recording_config_rejects_unknown_or_repeated_cameras():
    with pytest.raises(ValueError):
        RecordingConfig(cameras=("frontview",))
    with pytest.raises(ValueError, match="twice"):
        RecordingConfig(cameras=("agentview", "agentview"))
    assert "observation.images.image" not in dataset_features(NAMES, STATE_ONLY)


@pytest.fixture(scope="module")
def goal_task():
    return load_suite("libero_goal").tasks[0]


def test_recorded_camera_episode_reads_back_with_lerobot(tmp_path, goal_task):
    """Both cameras as video, 128², read by LeRobotDataset: images upright, state/objects from the sim."""
    config = RecordingConfig()
    names = suite_instances(load_suite("libero_goal"))
    actions = [np.array([0.4, 0.0, -0.2, 0, 0, 0, -1.0]), np.array([0, 0.4, 0, 0, 0, 0.3, 1.0])] * 2
    raw, frames = [], []
    with LiberoEnv(goal_task, render=True, image_size=config.image_size) as env:
        obs, _ = env.reset(0, load_init_states(goal_task)[0])
        for a in actions:
            frames.append(frame_from_obs(env, obs, a, goal_task.instruction, names, config))
            raw.append(obs)
            obs = env.step(a).obs
        fixture = env.inner.obj_body_id["wooden_cabinet_1"]
    with open_manifest(tmp_path) as m, EpisodeWriter(tmp_path, "libero_goal", "scripted", names, m, config) as w:
        row = w.write_episode(attempt("cam-0", len(actions), task=goal_task.instruction), iter(frames))
    assert (row.dataset_root, row.dataset_episode_index) == ("datasets/libero_goal/scripted", 0)

    ds = read_dataset(tmp_path / row.dataset_root)
    assert ds.fps == 20 and ds.num_episodes == 1 and len(ds) == len(actions)
    assert ds.meta.video_keys == ["observation.images.image", "observation.images.wrist_image"]
    item = ds[1]
    assert item["task"] == goal_task.instruction
    np.testing.assert_allclose(item["action"].numpy(), actions[1].astype(np.float32))
    state = np.concatenate([raw[1]["robot0_eef_pos"], quat_to_axis_angle(raw[1]["robot0_eef_quat"]),
                            raw[1]["robot0_gripper_qpos"]])
    np.testing.assert_allclose(item["observation.state"].numpy(), state, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(item["observation.joint_pos"].numpy(), raw[1]["robot0_joint_pos"], atol=1e-6)
    objects = item["observation.objects"].numpy().reshape(-1, 7)
    names_feature = ds.features["observation.objects"]["names"]
    assert names_feature[:7] == [f"{names[0]}.{f}" for f in ("x", "y", "z", "qx", "qy", "qz", "qw")]
    bowl = names.index("akita_black_bowl_1")
    np.testing.assert_allclose(objects[bowl, :3], raw[1]["akita_black_bowl_1_pos"], atol=1e-6)
    np.testing.assert_allclose(objects[bowl, 3:], raw[1]["akita_black_bowl_1_quat"], atol=1e-6)  # xyzw
    assert fixture is not None and np.linalg.norm(objects[names.index("wooden_cabinet_1"), 3:]) == pytest.approx(1)

    for key, cam in (("observation.images.image", "agentview_image"),
                     ("observation.images.wrist_image", "robot0_eye_in_hand_image")):
        decoded = (item[key].numpy().transpose(1, 2, 0) * 255).astype(np.float32)
        upright = raw[1][cam][::-1, ::-1].astype(np.float32)
        as_simulated = raw[1][cam].astype(np.float32)
        err_upright = np.abs(decoded - upright).mean()
        assert err_upright < 12, f"{key}: decoded frame differs from the rotated camera image by {err_upright}"
        assert err_upright < 0.5 * np.abs(decoded - as_simulated).mean()


def test_state_only_frames_from_a_real_env_and_reopen_appends(tmp_path, goal_task, capfd):
    names = suite_instances(load_suite("libero_goal"))
    init = load_init_states(goal_task)

    def episode(env, k, n=5):
        obs, _ = env.reset(k, init[k])
        for step in range(n):
            a = np.array([0.1 * step, 0, 0, 0, 0, 0, -1.0])
            yield frame_from_obs(env, obs, a, goal_task.instruction, names, STATE_ONLY)
            obs = env.step(a).obs

    with LiberoEnv(goal_task, render=False) as env:
        with pytest.raises(ValueError, match="render=True.*cameras=\\(\\)"):
            frame_from_obs(env, env.reset(0, init[0])[0], np.zeros(7), "t", names, RecordingConfig())
        with open_manifest(tmp_path) as m:
            with EpisodeWriter(tmp_path, "libero_goal", "scripted", names, m, STATE_ONLY) as w:
                for k in range(2):
                    w.write_episode(attempt(f"e{k}", 5, task=goal_task.instruction), episode(env, k))
            with EpisodeWriter(tmp_path, "libero_goal", "scripted", names, m, STATE_ONLY) as w:  # reopened
                row = w.write_episode(attempt("e2", 5, task=goal_task.instruction), episode(env, 2))
                assert row.dataset_episode_index == 2

                def must_not_run():
                    raise AssertionError("a recorded uid must not be re-rendered")
                    yield

                again = w.write_episode(attempt("e2", 5, task=goal_task.instruction), must_not_run())
                assert again.dataset_episode_index == 2
    # no Hugging Face "Map" bar per episode, also after reopening (lerobot's readers turn the bars back on)
    assert "Map" not in capfd.readouterr().err
    root = tmp_path / "datasets/libero_goal/scripted"
    assert dataset_matches_manifest(tmp_path, root) == 3
    ds = read_dataset(root)
    assert ds.meta.episodes["length"] == [5, 5, 5]
    assert ds.meta.total_tasks == 1
    with LiberoEnv(goal_task, render=False) as env:  # each episode holds its own frames, in order
        for k in range(3):
            expected = np.stack([f["observation.objects"] for f in episode(env, k)])
            got = np.stack([ds[5 * k + i]["observation.objects"].numpy() for i in range(5)])
            np.testing.assert_array_equal(got, expected)
            assert [int(ds[5 * k + i]["frame_index"]) for i in range(5)] == list(range(5))


def test_writer_refuses_a_different_feature_set_on_reopen(tmp_path):
    with open_manifest(tmp_path) as m:
        with EpisodeWriter(tmp_path, "libero_goal", "scripted", NAMES, m, STATE_ONLY) as w:
            w.write_episode(attempt("a", 3), plain_frames(3))
        with pytest.raises(DatasetMismatch, match=r"'observation.objects' float32 \[14\], but this writer records "
                                                  r"float32 \[21\]"):
            EpisodeWriter(tmp_path, "libero_goal", "scripted", NAMES + ("plate_1",), m, STATE_ONLY)
        with pytest.raises(DatasetMismatch, match=r"'observation.images.image' missing"):
            EpisodeWriter(tmp_path, "libero_goal", "scripted", NAMES, m, RecordingConfig())
        with EpisodeWriter(tmp_path, "libero_goal", "scripted", NAMES, m, STATE_ONLY) as w:  # lock was released
            assert w.num_episodes() == 1


def test_writer_refuses_episodes_that_do_not_belong(tmp_path):
    with open_manifest(tmp_path) as m, EpisodeWriter(tmp_path, "libero_goal", "scripted", NAMES, m, STATE_ONLY) as w:
        with pytest.raises(ValueError, match="only accepted"):
            w.write_episode(attempt("r", 3, verdict=Verdict.OVER_BUDGET), plain_frames(3))
        with pytest.raises(ValueError, match="only accepted"):
            w.write_episode(attempt("o", 3, origin=Origin.SYNTHETIC), plain_frames(3))
        with pytest.raises(ValueError, match="2 frames but its attempt says 3 steps"):
            w.write_episode(attempt("short", 3), plain_frames(2))
        with pytest.raises(RuntimeError, match="another process"):
            EpisodeWriter(tmp_path, "libero_goal", "scripted", NAMES, m, STATE_ONLY)
        assert w.num_episodes() == 0 and get_attempt(m, "short") is None


def test_error_inside_an_episode_rolls_it_back(tmp_path):
    def broken(n):
        yield from plain_frames(n)
        raise RuntimeError("replay diverged")

    with open_manifest(tmp_path) as m, EpisodeWriter(tmp_path, "libero_goal", "scripted", NAMES, m, STATE_ONLY) as w:
        w.write_episode(attempt("a", 3), plain_frames(3))
        with pytest.raises(RuntimeError, match="replay diverged"):
            w.write_episode(attempt("b", 4), broken(2))
        assert get_attempt(m, "b") is None and w.num_episodes() == 1
        assert not journal.journal_dir(w.root).exists()
        w.write_episode(attempt("c", 4), plain_frames(4, start=10))
    root = tmp_path / "datasets/libero_goal/scripted"
    assert dataset_matches_manifest(tmp_path, root) == 2
    ds = read_dataset(root)
    assert ds.meta.episodes["length"] == [3, 4]
    assert float(ds[3]["action"][0]) == 10.0  # the second episode is c's, not a leftover of b


def test_unwritable_dataset_location_is_named(tmp_path):
    (tmp_path / "datasets").write_text("not a directory")
    with open_manifest(tmp_path) as m:
        with pytest.raises(PermissionError, match="cannot write datasets.*--workspace"):
            EpisodeWriter(tmp_path, "libero_goal", "scripted", NAMES, m, STATE_ONLY)


def test_dataset_changed_behind_the_manifests_back_is_refused(tmp_path):
    with open_manifest(tmp_path) as m, EpisodeWriter(tmp_path, "libero_goal", "scripted", NAMES, m, STATE_ONLY) as w:
        w.write_episode(attempt("a", 3), plain_frames(3))
    (tmp_path / "manifest.duckdb").unlink()
    with open_manifest(tmp_path) as m:
        with pytest.raises(DatasetMismatch, match="holds 1 episodes but the manifest lists indices none"):
            EpisodeWriter(tmp_path, "libero_goal", "scripted", NAMES, m, STATE_ONLY)


# -- real kills -----------------------------------------------------------------------
CHILD = textwrap.dedent("""
    import os, signal, sys, time
    sys.path.insert(0, {tests!r})
    from test_recording import NAMES, attempt, plain_frames
    from schemas.recording import RecordingConfig
    VIDEO = RecordingConfig()  # both cameras, streamed video: the kill also leaves encoder temp files
    import actvla.recording.writer as writer_mod
    from actvla.manifest.db import open_manifest
    from actvla.recording.writer import EpisodeWriter
    ws, kill_at, first = sys.argv[1], sys.argv[2], int(sys.argv[3])

    def die(*a, **k):
        os.kill(os.getpid(), signal.SIGKILL)

    if kill_at == "before_manifest_row":
        writer_mod.insert_attempts = die
    elif kill_at == "before_journal_cleared":
        writer_mod.journal.commit = die

    def slow_frames(n):
        for k, f in enumerate(plain_frames(n, config=VIDEO)):
            if k == 2:
                print("IN-EPISODE", flush=True)
                time.sleep(30)
            yield f

    with open_manifest(ws) as m, EpisodeWriter(ws, "libero_goal", "scripted", NAMES, m, VIDEO) as w:
        for k in range(first, first + 3):
            frames = slow_frames(5) if kill_at == "mid_episode" and k == first + 1 else plain_frames(5, config=VIDEO)
            w.write_episode(attempt(f"ep{{k}}", 5), frames)
            print("DONE", k, flush=True)
""")


def run_child(workspace: Path, kill_at: str, first: int) -> list[str]:
    script = workspace / "child.py"
    script.write_text(CHILD.format(tests=str(Path(__file__).parent)))
    proc = subprocess.Popen([sys.executable, str(script), str(workspace), kill_at, str(first)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=REPO)
    lines = []
    for line in proc.stdout:
        lines.append(line.strip())
        if kill_at == "mid_episode" and line.startswith("IN-EPISODE"):
            time.sleep(0.5)
            proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=120)
    if kill_at != "none":
        assert proc.returncode == -signal.SIGKILL, lines
    else:
        assert proc.returncode == 0, lines
    return lines


@pytest.mark.parametrize(
    "kill_at, kept",
    [("mid_episode", 1),  # killed while frames of the 2nd episode arrive: the 1st survives
     ("before_manifest_row", 0),  # dataset finalized, no manifest row: rolled back
     ("before_journal_cleared", 1)],  # manifest row committed: the episode is kept
)
def test_sigkill_leaves_no_half_episode_and_the_next_run_continues(tmp_path, kill_at, kept):
    root = tmp_path / "datasets/libero_goal/scripted"
    lines = run_child(tmp_path, kill_at, first=0)
    assert lines.count("DONE 0") == (1 if kill_at == "mid_episode" else 0)
    if kill_at != "mid_episode":
        assert journal.journal_dir(root).exists()  # the dead process left its batch unresolved

    if kill_at == "mid_episode":  # the encoder's half-written video lies in lerobot's work copy, never in the dataset
        assert any(p.name.startswith("tmp") for p in publish.work_dir(root).rglob("*"))
        assert not any(p.name.startswith("tmp") for p in root.rglob("*"))
    with open_manifest(tmp_path) as m, EpisodeWriter(tmp_path, "libero_goal", "scripted", NAMES, m, RecordingConfig()):
        pass  # opening recovers
    assert not journal.journal_dir(root).exists() and not publish.work_dir(root).exists()
    if root.exists():
        assert not any(p.name.startswith("tmp") for p in root.rglob("*"))
    assert dataset_matches_manifest(tmp_path, root) == kept

    run_child(tmp_path, "none", first=kept)  # the next run continues where the dataset stopped
    assert dataset_matches_manifest(tmp_path, root) == kept + 3
    with open_manifest(tmp_path) as m:
        assert [get_attempt(m, f"ep{k}").dataset_episode_index for k in range(kept + 3)] == list(range(kept + 3))


# -- state-only recording from the rollout's own frames -------------------------------
def test_state_only_originals_record_their_rollout_frames_without_replay(tmp_path, monkeypatch):
    """Frames staged by FrameCapture during the rollout = the frames a replay records, bitwise;
    recording them builds no env, and a staged file without frames is still replayed."""
    import actvla.recording.staged as staged_mod
    from actvla.originals import ORIGIN, stage_demonstrations, staging_dir
    from actvla.recording.staged import record_staged
    from actvla.trajectories import load_frames, load_trajectory, save_trajectory
    from schemas.config import OriginalsConfig

    suite = load_suite("libero_goal")
    task = suite.task("put the bowl on the plate")
    cfg = OriginalsConfig(workspace=tmp_path / "a", suite="libero_goal", tasks=(task.instruction,), episodes=1,
                          recording=STATE_ONLY)
    paths = stage_demonstrations(cfg, task, [], progress=False)
    uid, traj, _ = load_trajectory(paths[-1])
    assert traj.verdict == Verdict.ACCEPTED and len(load_frames(paths[-1])["observation.state"]) == traj.steps

    replayed = tmp_path / "b"  # the same trajectory staged without frames: recorded by replaying it
    save_trajectory(staging_dir(replayed, suite.name), uid, traj)
    rows_b = record_staged(replayed, suite, ORIGIN, list((staging_dir(replayed, suite.name)).glob("*.npz")),
                           STATE_ONLY, "test", progress=False)

    def no_env(*a, **k):
        raise AssertionError("a state-only recording with staged frames must not build an env")

    monkeypatch.setattr(staged_mod, "LiberoEnv", no_env)
    rows_a = record_staged(cfg.workspace, suite, ORIGIN, paths, STATE_ONLY, "test", progress=False)
    assert [r.episode_uid for r in rows_a if r.verdict == Verdict.ACCEPTED] == [uid] == [r.episode_uid for r in rows_b]
    assert not any(p.exists() for p in paths)
    a, b = (read_dataset(ws / "datasets/libero_goal/scripted") for ws in (cfg.workspace, replayed))
    assert len(a) == len(b) == traj.steps
    for key in ("observation.state", "observation.joint_pos", "observation.objects", "action"):
        np.testing.assert_array_equal(np.stack([a[i][key].numpy() for i in range(len(a))]),
                                      np.stack([b[i][key].numpy() for i in range(len(b))]), err_msg=key)
    assert dataset_matches_manifest(cfg.workspace, cfg.workspace / "datasets/libero_goal/scripted") == 1
