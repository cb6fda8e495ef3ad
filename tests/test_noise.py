"""DART-style originals: the simulator executes perturbed actions, the dataset records the clean labels."""
from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from actvla.manifest.db import open_manifest
from actvla.manifest.episodes import get_attempt
from actvla.originals import ORIGIN, attempt, stage_demonstrations, staging_dir
from actvla.recording.staged import record_staged
from actvla.sim.env import LiberoEnv
from actvla.sim.noise import ExecutionNoise
from actvla.sim.rollout import verify_replay
from actvla.sim.suites import load_suite
from actvla.trajectories import load_trajectory, save_trajectory
from schemas.config import ActionNoise, OriginalsConfig
from schemas.episode import Verdict
from schemas.recording import STATE_ONLY
from test_recording import dataset_matches_manifest, read_dataset

NOISE = ActionNoise(translation_std=0.1, hold_steps=4)


def test_execution_noise_is_seeded_held_for_its_steps_and_spares_the_gripper():
    label = np.array([0.2, -0.1, 0.0, 0.0, 0.0, 0.0, 1.0])
    a, b, c = (ExecutionNoise(NOISE, seed) for seed in (3, 3, 4))
    run_a = np.stack([a.perturb(k, label) for k in range(12)])
    run_b = np.stack([b.perturb(k, label) for k in range(12)])
    run_c = np.stack([c.perturb(k, label) for k in range(12)])
    np.testing.assert_array_equal(run_a, run_b)  # replayable: the seed decides everything
    assert not np.allclose(run_a, run_c)
    offsets = run_a - label
    assert np.all(offsets[:, 6] == 0) and np.all(offsets[:, 3:6] == 0)  # gripper and (rotation_std 0) rotation untouched
    for start in (0, 4, 8):  # one offset per hold window, a new one in the next
        np.testing.assert_array_equal(offsets[start:start + 4], np.repeat(offsets[start:start + 1], 4, axis=0))
    assert not np.allclose(offsets[0], offsets[4])
    big = ExecutionNoise(ActionNoise(translation_std=1.0), 0)
    assert np.all(np.abs(np.stack([big.perturb(k, np.ones(7)) for k in range(20)])) <= 1.0)


def test_a_drawn_miss_lifts_the_hand_at_the_labels_first_closing_and_leaves_the_rest_alone():
    """grasp_miss: the episode's first closing is executed with the hand going up for MISS_STEPS steps; every
    other step, and every step of an episode not drawn to miss, is what the same noise without misses executes."""
    from actvla.sim.noise import MISS_LIFT, MISS_STEPS

    labels = np.zeros((20, 7))
    labels[:, 6] = -1.0
    labels[8:12, 6] = labels[15:, 6] = 1.0  # two closings: only the first is missed
    missing = NOISE.model_copy(update={"grasp_miss": 1.0})
    plain_noise, missing_noise = ExecutionNoise(NOISE, 5), ExecutionNoise(missing, 5)
    plain = np.stack([plain_noise.perturb(k, label) for k, label in enumerate(labels)])
    missed = np.stack([missing_noise.perturb(k, label) for k, label in enumerate(labels)])
    lifted = np.zeros(20, dtype=bool)
    lifted[8:8 + MISS_STEPS] = True
    np.testing.assert_array_equal(missed[lifted, :3], np.repeat(MISS_LIFT[None], MISS_STEPS, axis=0))
    np.testing.assert_array_equal(missed[~lifted], plain[~lifted])
    np.testing.assert_array_equal(missed[:, 3:], plain[:, 3:])  # rotation and gripper as the labels say
    drawn = [ExecutionNoise(NOISE.model_copy(update={"grasp_miss": 0.3}), s).misses for s in range(400)]
    assert 0.24 < np.mean(drawn) < 0.36
    assert NOISE.key == "dart(t=0.1,r=0,hold=4)" and missing.key == "dart(t=0.1,r=0,hold=4,miss=1)"  # old uids stay


def test_noise_config_refuses_a_non_positive_std():
    with pytest.raises(ValidationError, match="translation_std"):
        ActionNoise(translation_std=0.0)


def test_noisy_originals_replay_the_executed_actions_and_record_the_labels(tmp_path):
    suite = load_suite("libero_goal")
    task = suite.task("put the cream cheese in the bowl")
    cfg = OriginalsConfig(workspace=tmp_path / "a", suite="libero_goal", tasks=(task.instruction,), episodes=1,
                          recording=STATE_ONLY, noise=NOISE)
    clean = cfg.model_copy(update={"noise": None})
    assert not {attempt(cfg, task, k, 50, "shipped")[0] for k in range(4)} & {attempt(clean, task, k, 50, "shipped")[0] for k in range(4)}

    paths = stage_demonstrations(cfg, task, [], progress=False)
    uid, traj, _ = load_trajectory(paths[-1])  # the staged file keeps both action streams
    assert traj.verdict == Verdict.ACCEPTED and traj.execution_noise == NOISE.key
    assert traj.labels.shape == traj.actions.shape and not np.allclose(traj.labels[:, :3], traj.actions[:, :3])
    np.testing.assert_array_equal(traj.labels[:, 6], traj.actions[:, 6])
    with LiberoEnv(task) as env:  # the executed actions, not the labels, reproduce the episode
        assert verify_replay(env, traj)[1].ok
        label_run = traj.model_copy(update={"actions": traj.labels})
        assert not verify_replay(env, label_run)[1].ok

    replayed = tmp_path / "b"  # staged without frames: recorded by replaying it
    save_trajectory(staging_dir(replayed, suite.name), uid, traj)
    record_staged(replayed, suite, ORIGIN, list(staging_dir(replayed, suite.name).glob("*.npz")), STATE_ONLY, "t",
                  progress=False)
    record_staged(cfg.workspace, suite, ORIGIN, paths, STATE_ONLY, "t", progress=False)
    for ws in (cfg.workspace, replayed):
        ds = read_dataset(ws / "datasets/libero_goal/scripted")
        np.testing.assert_array_equal(np.stack([ds[i]["action"].numpy() for i in range(len(ds))]),
                                      traj.labels.astype(np.float32))
        assert dataset_matches_manifest(ws, ws / "datasets/libero_goal/scripted") == 1
        with open_manifest(ws) as m:
            assert get_attempt(m, uid).execution_noise == NOISE.key
