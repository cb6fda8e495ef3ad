"""The camera-only VLA as the LeRobot policy type `actvla_camera` (plugins/lerobot_policy_actvla):
lerobot-train trains it on a LeRobot camera dataset, the checkpoint loads with from_pretrained and acts on
LeRobot batches, and the converter maps actvla and LeRobot checkpoints onto each other exactly."""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("lerobot_policy_actvla", reason="the plugin is installed by `make setup`")

from lerobot_policy_actvla.configuration_actvla_camera import ActvlaCameraConfig  # noqa: E402
from lerobot_policy_actvla.convert import config_from_actvla, to_actvla, to_lerobot  # noqa: E402
from lerobot_policy_actvla.modeling_actvla_camera import ActvlaCameraPolicy, resize_images  # noqa: E402

from actvla.policy.camera_vla.configuration_camera_vla import CAMERA_KEYS  # noqa: E402
from actvla.policy.checkpoint import load_policy, write_checkpoint  # noqa: E402
from schemas.policy import CheckpointRecord, get_preset  # noqa: E402
from test_camera_policy import SIZE, TASKS, frame_batch, untrained, write_camera_dataset  # noqa: E402

LEROBOT_TRAIN = Path(shutil.which("lerobot-train") or Path(sys.executable).with_name("lerobot-train"))
DATASET_SIZE = 48  # the dataset's images; the policy reads SIZE (32): LeRobot batches are resized by the policy
SMALL = ["--policy.d_model=32", "--policy.n_layers=2", "--policy.n_heads=2", "--policy.cnn_channels=[8,16,16]",
         "--policy.keypoints=4", "--policy.image_patch_grid=2", f"--policy.image_size={SIZE}", "--policy.chunk_size=4",
         "--policy.n_action_steps=2"]


def lerobot_batch(b: int = 2, size: int = DATASET_SIZE, seed: int = 0, tasks=TASKS) -> dict:
    """A batch as LeRobot's preprocessor hands it over: float CHW images in [0, 1], state, task strings."""
    g = torch.Generator().manual_seed(seed)
    batch = {k: torch.rand(b, 3, size, size, generator=g) for k in CAMERA_KEYS}
    batch["observation.state"] = torch.randn(b, 8, generator=g)
    batch["task"] = [tasks[i % len(tasks)] for i in range(b)]
    return batch


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """`lerobot-train --policy.type=actvla_camera` for 2 steps on a camera dataset lerobot wrote; its pretrained_model."""
    tmp = tmp_path_factory.mktemp("lerobot-train")
    root = write_camera_dataset(tmp / "cams", size=DATASET_SIZE)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_LEROBOT_HOME": str(tmp / "lerobot-home"),
           "HF_DATASETS_CACHE": str(tmp / "hf-datasets"), "WANDB_MODE": "disabled"}
    cmd = [str(LEROBOT_TRAIN), "--policy.type=actvla_camera", "--policy.push_to_hub=false", *SMALL,
           f"--dataset.repo_id=test/{root.name}", f"--dataset.root={root}", f"--output_dir={tmp / 'out'}",
           "--steps=2", "--batch_size=4", "--num_workers=0", "--save_freq=2", "--log_freq=1", "--wandb.enable=false"]
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    pretrained = tmp / "out" / "checkpoints" / "last" / "pretrained_model"
    assert (pretrained / "model.safetensors").exists() and (pretrained / "config.json").exists()
    return pretrained


def test_lerobot_train_checkpoint_loads_and_acts_on_lerobot_batches(trained):
    from lerobot.policies.factory import make_pre_post_processors

    policy = ActvlaCameraPolicy.from_pretrained(trained)
    c = policy.config
    assert c.type == "actvla_camera" and (c.image_size, c.chunk_size, c.n_action_steps) == (SIZE, 4, 2)
    assert sorted(c.vocab) == sorted(["<pad>", "<unk>", "reach", "the", "red", "blue", "square"])
    assert len(c.state_mean) == 8 and len(c.action_std) == 7
    assert list(c.input_features) == [*CAMERA_KEYS, "observation.state"]  # all it reads (besides the task)
    pre, post = make_pre_post_processors(c, pretrained_path=str(trained))
    batch = pre(lerobot_batch())
    action = post(policy.select_action(batch))
    assert action.shape == (2, 7) and torch.isfinite(action).all() and action.abs().max() <= 1.0
    assert set(action[:, -1].tolist()) <= {-1.0, 1.0}  # the gripper is classified: open or closed


def test_select_action_executes_n_action_steps_of_each_chunk(trained):
    policy = ActvlaCameraPolicy.from_pretrained(trained)
    first, second = lerobot_batch(seed=1), lerobot_batch(seed=2)
    chunk_1, chunk_2 = policy.predict_action_chunk(first), policy.predict_action_chunk(second)
    assert chunk_1.shape == (2, 4, 7) and not torch.allclose(chunk_1, chunk_2)
    policy.reset()
    got = [policy.select_action(b) for b in (first, second, second, first)]  # a new chunk at calls 0 and 2
    expected = [chunk_1[:, 0], chunk_1[:, 1], chunk_2[:, 0], chunk_2[:, 1]]
    for g, e in zip(got, expected):
        torch.testing.assert_close(g, e.clamp(-1, 1), rtol=0, atol=0)
    policy.select_action(first)
    policy.reset()  # an env reset drops the rest of the chunk
    torch.testing.assert_close(policy.select_action(second), chunk_2[:, 0].clamp(-1, 1), rtol=0, atol=0)


def test_training_loss_masks_padded_chunk_steps(trained):
    policy = ActvlaCameraPolicy.from_pretrained(trained).eval()  # eval: no random shift, so losses compare
    batch = lerobot_batch(b=3)
    batch["action"] = torch.randn(3, 4, 7)
    batch["action_is_pad"] = torch.tensor([[False, False, True, True]] * 3)
    loss, info = policy.forward(batch)
    moved = {**batch, "action": batch["action"].clone()}
    moved["action"][:, 2:] += 5.0
    assert torch.equal(policy.forward(moved)[0], loss) and info["loss"] == pytest.approx(float(loss))
    moved["action"][:, 0] += 5.0
    assert not torch.equal(policy.forward(moved)[0], loss)
    policy.train()
    loss, _ = policy.forward(batch)
    loss.backward()
    assert all(p.grad is not None for p in policy.model.cameras.parameters())


def test_a_missing_camera_is_refused_naming_rename_map(trained):
    config = ActvlaCameraPolicy.from_pretrained(trained).config
    config.input_features = {k: v for k, v in config.input_features.items() if k != CAMERA_KEYS[1]}
    with pytest.raises(ValueError, match="wrist_image.*--rename_map"):
        config.validate_features()
    if torch.cuda.is_available():  # without CUDA LeRobot itself falls back to the CPU first
        with pytest.raises(ValueError, match="device=cpu"):
            ActvlaCameraConfig(device="cuda")


def _actvla_checkpoint(directory: Path, **fields) -> Path:
    policy = untrained(**fields)
    with torch.no_grad():  # non-trivial stats, so a mapping that dropped them would show
        for p in policy.model.parameters():
            p.add_(0.01 * torch.randn_like(p))
    stats = policy.config.stats.model_copy(update={"proprio_mean": tuple(np.linspace(-1, 1, 8)),
                                                   "action_std": tuple(np.linspace(0.5, 2, 7))})
    from actvla.policy.camera_vla.modeling_camera_vla import CameraVlaPolicy

    policy = CameraVlaPolicy(policy.config.model_copy(update={"stats": stats}), policy.model)
    record = CheckpointRecord(checkpoint_id="camera-test", path="", sha256="", preset="camera-smoke", seed=0, steps=1,
                              final_loss=0.5, train_wall_s=1.0, samples_per_s=1.0, datasets=(), code_version="test",
                              recipe=get_preset("camera-smoke").model_copy(update={"model": policy.config.model}))
    write_checkpoint(directory, policy, record, {})
    return directory


@pytest.mark.parametrize("fields", [{}, {"text_attends_to": "all", "gripper": "regress"}])
def test_conversion_round_trip_is_exact(tmp_path, fields):
    ours = _actvla_checkpoint(tmp_path / "actvla", **fields)
    theirs = to_lerobot(ours, tmp_path / "lerobot")
    actvla_policy = load_policy(ours)
    lerobot_policy = ActvlaCameraPolicy.from_pretrained(theirs)
    assert lerobot_policy.actvla_config == actvla_policy.config
    assert lerobot_policy.config.optimizer_lr == get_preset("camera-smoke").lr  # the recipe travels too
    for tasks in ([TASKS[0], TASKS[1], TASKS[0]], ["reach the purple circle"] * 3):  # unknown words too
        batch = frame_batch(b=3, task=tasks)
        lerobot_in = {k: torch.from_numpy(v) if isinstance(v, np.ndarray) else v for k, v in batch.items()}
        np.testing.assert_array_equal(lerobot_policy.predict_action_chunk(lerobot_in).numpy(),
                                      actvla_policy.predict_chunk(batch))
    back = to_actvla(theirs, tmp_path / "back")
    again = load_policy(back.path)  # the sha256 of its weights checked
    assert again.config == actvla_policy.config and back.preset == "lerobot:actvla_camera"
    mine, yours = actvla_policy.model.state_dict(), again.model.state_dict()
    assert mine.keys() == yours.keys() and all(torch.equal(mine[k], yours[k]) for k in mine)


def test_a_lerobot_trained_checkpoint_converts_for_actvla(trained, tmp_path):
    lerobot_policy = ActvlaCameraPolicy.from_pretrained(trained)
    record = to_actvla(trained, tmp_path / "ckpt")
    ours = load_policy(record.path)
    assert record.steps == 2 and record.recipe.batch_size == 4
    (dataset,) = record.datasets  # the training dataset, for evaluation's scene-overlap check
    assert dataset.episodes == (0, 1, 2, 3) and dataset.frames == 4 * 12
    batch = lerobot_batch(b=2, size=DATASET_SIZE, seed=3)
    resized = {**batch, **{k: resize_images(batch[k], SIZE) for k in CAMERA_KEYS}}
    np.testing.assert_array_equal(lerobot_policy.predict_action_chunk(batch).numpy(), ours.predict_chunk(resized))
    with pytest.raises(ValueError, match=f"at {SIZE}x{SIZE}"):  # actvla's policy itself reads its own size only
        ours.predict_chunk(batch)
    assert config_from_actvla(ours.config).policy_config() == ours.config


def test_lerobot_eval_runs_the_checkpoint_on_libero_with_the_shipped_init_states(trained, tmp_path):
    """`lerobot-eval --env.type=libero`: one short libero_goal episode from the init states libero-pro ships
    (written where LeRobot's LIBERO env looks for them), the wrist camera renamed to the policy's key."""
    import json

    from lerobot_policy_actvla.libero_init_states import write_init_states

    libero = write_init_states(tmp_path / "libero", ("libero_goal",))
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "LIBERO_CONFIG_PATH": str(libero),
           "HF_LEROBOT_HOME": str(tmp_path / "lerobot-home"), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [str(LEROBOT_TRAIN.with_name("lerobot-eval")), f"--policy.path={trained}", "--env.type=libero",
           "--env.task=libero_goal", "--env.task_ids=[0]", f"--env.observation_height={SIZE}",
           f"--env.observation_width={SIZE}", "--env.episode_length=10", "--eval.batch_size=1", "--eval.n_episodes=1",
           "--eval.use_async_envs=false", f"--output_dir={tmp_path / 'eval'}",
           '--rename_map={"observation.images.image2": "observation.images.wrist_image"}']
    run = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    info = json.loads((tmp_path / "eval" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 1
