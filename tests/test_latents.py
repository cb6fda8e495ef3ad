"""The latents stage on a real (tiny, state-only) LeRobot dataset and a real smoke checkpoint.

Checks what the mean is taken over (first K frames of the first N episodes of the task,
prompted with its own instruction), the safetensors file and its provenance row, reuse on
rerun, evaluation's steering reading the stage's output, and refusals.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from actvla.evaluation.steering import load_latents
from actvla.latents import extract_latents, latents_dir, latents_for, read_latent_file
from actvla.manifest.db import open_manifest
from actvla.manifest.latents import latents_of_checkpoint
from actvla.policy.checkpoint import load_policy, read_record
from actvla.policy.data import load_frames
from actvla.policy.train import train
from schemas.compose import TaskRef
from schemas.evaluation import SteeringSpec
from schemas.steering import TliParams
from schemas.synthesis import LatentConfig
from policy_datasets import write_goal_dataset

TASK_A = "put the cream cheese in the bowl"
TASK_B = "put the bowl on the plate"
EPISODES = (TASK_A, TASK_B, TASK_A)  # dataset episodes 0, 1, 2
FRAMES = 9
SMALL = LatentConfig(frames_per_episode=4, episodes=1)


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """(workspace, checkpoint dir): 3 real 9-step libero_goal episodes and a smoke policy trained on them."""
    ws = tmp_path_factory.mktemp("latents_ws")
    os.environ.setdefault("HF_DATASETS_CACHE", str(ws / ".hf-cache"))
    root = write_goal_dataset(
        ws / "datasets" / "libero_goal" / "scripted", EPISODES, FRAMES,
        lambda episode, step: np.array([0.4 * (-1) ** episode, 0.3, -0.2 * step / FRAMES, 0, 0, 0, -1.0]),
    )
    return ws, Path(train(ws, [root], "smoke", seed=0, progress=False).path)


def test_mean_over_first_frames_of_first_episodes_with_provenance(setup):
    ws, checkpoint = setup
    record = read_record(checkpoint)
    policy = load_policy(checkpoint)
    cfg = LatentConfig(frames_per_episode=4, episodes=2)
    (lat_a, lat_b) = extract_latents(ws, checkpoint, [TaskRef(suite="libero_goal", instruction=t) for t in (TASK_A, TASK_B)], cfg)

    # A has episodes 0 and 2, B only episode 1; K = 4 of their 9 frames each
    assert (lat_a.episodes, lat_a.frames, lat_b.episodes, lat_b.frames) == ((0, 2), 8, (1,), 4)
    assert lat_a.checkpoint_sha256 == record.sha256 and lat_a.dataset_root == "datasets/libero_goal/scripted"
    assert (lat_a.n_layers, lat_a.text_len, lat_a.d_model) == (policy.n_layers, policy.text_len, 32)

    frames = load_frames(ws / lat_a.dataset_root, policy.config.model)
    assert lat_a.dataset_fingerprint == frames.fingerprint
    rows = np.r_[0:4, 2 * FRAMES:2 * FRAMES + 4]  # episodes are in order: 0 -> rows 0..8, 2 -> rows 18..26
    # the smoke preset sees the hand frame: no joint positions
    batch = {"observation.state": frames.state[rows], "observation.objects": frames.objects[rows],
             "instances": frames.instances, "task": TASK_A}
    expected = policy.capture_text_latents(batch).mean(0)
    metadata, stored = read_latent_file(ws / lat_a.path)
    torch.testing.assert_close(stored, expected)
    assert metadata["instruction"] == TASK_A and metadata["latent_id"] == lat_a.latent_id
    assert not torch.allclose(stored, read_latent_file(ws / lat_b.path)[1])  # the instruction matters

    with open_manifest(ws) as m:
        assert set(latents_of_checkpoint(m, record.sha256)) >= {TASK_A, TASK_B}
    # evaluation's steering reads the stage's output directory directly
    table = load_latents(SteeringSpec(strategy=TliParams(), latents_file=latents_dir(ws, record.checkpoint_id)),
                         {TASK_A, TASK_B}, policy.n_layers)
    torch.testing.assert_close(table[TASK_A], expected)


def test_rerun_reuses_and_other_frames_make_a_new_id(setup):
    ws, checkpoint = setup
    ref = [TaskRef(suite="libero_goal", instruction=TASK_B)]
    (first,) = extract_latents(ws, checkpoint, ref, SMALL)
    stamp = (ws / first.path).stat().st_mtime_ns
    (again,) = extract_latents(ws, checkpoint, ref, SMALL)
    assert again == first and (ws / first.path).stat().st_mtime_ns == stamp
    (longer,) = extract_latents(ws, checkpoint, ref, LatentConfig(frames_per_episode=7, episodes=1))
    assert longer.latent_id != first.latent_id and longer.frames == 7

    (ws / longer.path).write_bytes(b"tampered")  # an altered file is refused, then recomputed by a rerun
    with pytest.raises(ValueError, match="missing or altered"):
        latents_for(ws, first.checkpoint_sha256, [TASK_B])
    (fixed,) = extract_latents(ws, checkpoint, ref, LatentConfig(frames_per_episode=7, episodes=1))
    assert fixed.latent_id == longer.latent_id
    assert latents_for(ws, first.checkpoint_sha256, [TASK_B])[TASK_B][0].frames == 7


def test_bad_input_is_refused(setup):
    ws, checkpoint = setup
    with pytest.raises(ValueError, match="no original demonstrations of 'put the bowl on the stove'.*actvla originals"):
        extract_latents(ws, checkpoint, [TaskRef(suite="libero_goal", instruction="put the bowl on the stove")], SMALL)
    with pytest.raises(ValueError, match="no base tasks"):
        extract_latents(ws, checkpoint, [], SMALL)
    with pytest.raises(ValueError, match="no latents of checkpoint .* for base tasks \\['put the wine bottle"):
        latents_for(ws, read_record(checkpoint).sha256, ["put the wine bottle on top of the cabinet"])
