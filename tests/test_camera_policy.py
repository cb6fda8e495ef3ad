"""The camera-only VLA: what it reads, its hooks, its frame cache and training on LeRobot camera datasets."""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from actvla.policy.camera_vla.configuration_camera_vla import CAMERA_KEYS, OBSERVATION_KEYS
from actvla.policy.camera_vla.modeling_camera_vla import CameraVlaPolicy, random_shift
from actvla.policy.controller import env_options
from actvla.policy.tokenizer import WordTokenizer
from schemas.policy import CameraModelConfig, FeatureStats, PolicyConfig, PolicyInputs, get_preset
from test_policy import assert_packed_gradients_are_the_full_sequences

TASKS = ("reach the red square", "reach the blue square")
SIZE = 32


def untrained(**fields) -> CameraVlaPolicy:
    model = CameraModelConfig(d_model=32, n_layers=3, n_heads=2, cnn_channels=(8, 16, 16), keypoints=4,
                              image_patch_grid=2, image_size=SIZE, chunk_len=4, n_execute=2, **fields)
    tok = WordTokenizer.build(TASKS, [], model.max_text_len)
    stats = FeatureStats(proprio_mean=(0.0,) * 8, proprio_std=(1.0,) * 8, action_mean=(0.0,) * 7,
                         action_std=(1.0,) * 7)
    torch.manual_seed(0)
    return CameraVlaPolicy(PolicyConfig(model=model, vocab=tuple(tok.vocab), instances=(), stats=stats))


def frame_batch(b: int = 3, seed: int = 0, task: str | list[str] = TASKS[0]) -> dict:
    rng = np.random.default_rng(seed)
    batch = {k: rng.random((b, 3, SIZE, SIZE), dtype=np.float32) for k in CAMERA_KEYS}
    batch["observation.state"] = rng.standard_normal((b, 8)).astype(np.float32)
    batch["task"] = task
    return batch


def test_the_policy_reads_the_cameras_state_and_instruction_only():
    assert OBSERVATION_KEYS == ("observation.images.image", "observation.images.wrist_image", "observation.state",
                                "task")
    policy = untrained()
    # the contract the stages render, record and choose strategies by
    assert policy.inputs == PolicyInputs(features=OBSERVATION_KEYS, privileged=False, image_size=SIZE)
    assert env_options(policy) == {"render": True, "image_size": SIZE, "render_profile": "fast"}
    batch = frame_batch()
    plain = policy.predict_chunk(batch)
    # simulator state a frame may carry is never read: poses, joints, instance names change nothing
    privileged = {**batch, "observation.objects": np.full((3, 14), 9.0, np.float32),
                  "observation.joint_pos": np.ones((3, 7), np.float32), "instances": ["plate_1", "bowl_1"]}
    np.testing.assert_array_equal(policy.predict_chunk(privileged), plain)
    assert set(policy.featurizer(privileged)) == {"images", "proprio", "text", "text_mask"}
    # ... while every key it does read moves the actions
    for key in policy.inputs.features:
        moved = dict(batch)
        moved[key] = TASKS[1] if key == "task" else np.asarray(batch[key]) * 0.5 + 0.25
        assert not np.allclose(policy.predict_chunk(moved), plain), key
    without = {k: v for k, v in batch.items() if k != CAMERA_KEYS[1]}
    with pytest.raises(ValueError, match="wrist_image"):
        policy.predict_chunk(without)
    wrong_size = {**batch, CAMERA_KEYS[0]: np.zeros((3, 3, 16, 16), np.float32)}
    with pytest.raises(ValueError, match=f"at {SIZE}x{SIZE}"):
        policy.predict_chunk(wrong_size)


def test_capture_and_steering_follow_the_formula():
    policy = untrained()
    batch = frame_batch(b=2)
    latents = policy.capture_text_latents(batch)
    m = policy.config.model
    assert latents.shape == (2, m.n_layers, m.max_text_len, m.d_model)
    deltas = {1: torch.randn(m.max_text_len, m.d_model), 2: torch.randn(m.max_text_len, m.d_model)}
    with policy.steer(deltas):
        steered = policy.predict_chunk(batch)

    def by_hand(delta):
        def hook(_module, args):
            x = args[0].clone()
            x[:, : m.max_text_len] += delta
            return (x, *args[1:])
        return hook

    handles = [policy.model.blocks[k].register_forward_pre_hook(by_hand(v)) for k, v in deltas.items()]
    try:
        expected = policy.predict_chunk(batch)
    finally:
        for h in handles:
            h.remove()
    np.testing.assert_allclose(steered, expected, rtol=1e-5, atol=1e-5)
    assert not np.allclose(steered, policy.predict_chunk(batch))
    with policy.steer(deltas):
        moved = policy.capture_text_latents(batch)
    torch.testing.assert_close(moved[:, 1], latents[:, 1] + deltas[1])


def test_packed_text_slots_give_every_row_its_full_sequence_outputs_latents_and_gradients():
    """Text reads only text, so its slots are computed once per distinct instruction of a batch (the training
    speed-up): each row of a mixed batch must get what its whole sequence gives it, steered or not."""
    policy = untrained()
    model = policy.model
    batch = frame_batch(b=5, seed=3, task=[TASKS[0], TASKS[1], TASKS[0], TASKS[0], TASKS[1]])
    inputs = policy.featurizer(batch)
    first, rows = model.text_rows(inputs)
    assert model.packs_text and len(first) == 2
    assert rows.tolist() in ([0, 1, 0, 0, 1], [1, 0, 1, 1, 0])
    full = model(inputs, full_sequence=True)
    torch.testing.assert_close(model(inputs), full, atol=1e-6, rtol=0)
    m = policy.config.model
    with policy.steer({1: torch.randn(m.max_text_len, m.d_model)}):
        torch.testing.assert_close(model(inputs), model(inputs, full_sequence=True), atol=1e-6, rtol=0)
    for i in range(5):  # latents per row, as the row alone gives them
        alone = {k: (v[i:i + 1] if k != "task" else v[i]) for k, v in batch.items()}
        torch.testing.assert_close(policy.capture_text_latents(batch)[i:i + 1], policy.capture_text_latents(alone),
                                   atol=1e-6, rtol=0)
    assert_packed_gradients_are_the_full_sequences(model, inputs)
    assert not untrained(text_attends_to="all").model.packs_text


@pytest.mark.parametrize("attends, depends", [("text", False), ("all", True)])
def test_text_latents_read_the_images_only_when_text_attends_to_all(attends, depends):
    policy = untrained(text_attends_to=attends)
    a = policy.capture_text_latents(frame_batch(b=1, seed=1))
    b = policy.capture_text_latents(frame_batch(b=1, seed=2))
    assert torch.allclose(a[:, 0], b[:, 0])  # the input embeddings are the instruction's
    assert torch.allclose(a[:, 1:], b[:, 1:]) is not depends


def test_random_shift_moves_images_by_whole_pixels_within_the_pad():
    images = torch.arange(2 * 1 * 3 * 8 * 8, dtype=torch.float32).view(2, 1, 3, 8, 8)
    shifted = random_shift(images, 2, torch.Generator().manual_seed(0))
    assert shifted.shape == images.shape
    centre = images[..., 2:6, 2:6]
    for i in range(2):  # the unpadded centre of each image is found again, shifted by at most 2 pixels
        found = [(dy, dx) for dy in range(-2, 3) for dx in range(-2, 3)
                 if torch.equal(shifted[i, ..., 2 + dy:6 + dy, 2 + dx:6 + dx], centre[i])]
        assert found
    assert torch.equal(random_shift(images, 0, torch.Generator()), images)


def write_camera_dataset(root: Path, *, names=("observation.images.image", "observation.images.wrist_image",
                                               "observation.state", "action"),
                         tasks=TASKS, episodes=2, steps=12, use_videos=True, size=48) -> Path:
    """A LeRobot v3 dataset written by lerobot itself: two cameras, state, actions, no object poses.
    The agentview image shows a square whose colour the frame's task names, where the action points."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("HF_DATASETS_CACHE", str(Path(root).parent / ".hf-cache"))
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    image = {"dtype": "video" if use_videos else "image", "shape": (size, size, 3), "names": ["height", "width", "channel"]}
    features = {names[0]: image, names[1]: image,
                names[2]: {"dtype": "float32", "shape": (8,), "names": None},
                names[3]: {"dtype": "float32", "shape": (7,), "names": None}}
    ds = LeRobotDataset.create(f"test/{Path(root).name}", fps=20, features=features, root=root,
                               use_videos=use_videos)
    rng = np.random.default_rng(0)
    for t, task in enumerate(tasks):
        for _ in range(episodes):
            x, y = rng.integers(4, size - 12, 2)
            for step in range(steps):
                agent = np.full((size, size, 3), 40, np.uint8)
                agent[y:y + 8, x:x + 8, t * 2] = 250
                wrist = np.full((size, size, 3), 10 * step, np.uint8)
                action = np.zeros(7, np.float32)
                action[:2] = (x - size / 2, y - size / 2)
                ds.add_frame({names[0]: agent, names[1]: wrist, names[2]: rng.standard_normal(8).astype(np.float32),
                              names[3]: action, "task": task})
            ds.save_episode()
    ds.finalize()
    return root


@pytest.mark.parametrize("use_videos", [True, False])
def test_frame_cache_holds_what_lerobot_decodes_in_frame_order(tmp_path, use_videos):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from actvla.policy.data import load_camera_frames

    root = write_camera_dataset(tmp_path / "cams", use_videos=use_videos)
    model = CameraModelConfig(image_size=48)
    frames = load_camera_frames(root, model, tmp_path / "cache")
    assert len(frames) == 4 * 12 and frames.describe().instances == ()
    cached = sorted((tmp_path / "cache").glob("*.npy"))
    assert len(cached) == 2
    stamps = [p.stat().st_mtime_ns for p in cached]
    ds = LeRobotDataset(f"test/{root.name}", root=root)
    for i in (0, 13, 47):
        item = ds[i]
        assert int(item["episode_index"]) == frames.episode_index[i]
        for key in CAMERA_KEYS:
            theirs = (item[key].permute(1, 2, 0).numpy() * 255).round()
            ours = np.asarray(frames.images[key][frames.rows[i]], dtype=np.float64)
            assert np.abs(ours - theirs).mean() < 3.0, (key, i)
    again = load_camera_frames(root, model, tmp_path / "cache", episodes=[1, 3])
    assert [p.stat().st_mtime_ns for p in sorted((tmp_path / "cache").glob("*.npy"))] == stamps  # built once
    np.testing.assert_array_equal(np.unique(again.episode_index), [1, 3])
    np.testing.assert_array_equal(again.images[CAMERA_KEYS[0]][again.rows], frames.images[CAMERA_KEYS[0]][again.rows])
    smaller = load_camera_frames(root, CameraModelConfig(image_size=24), tmp_path / "cache")
    assert smaller.images[CAMERA_KEYS[0]].shape[1:] == (24, 24, 3)


def test_a_state_only_dataset_is_refused_naming_the_cameras(tmp_path):
    from actvla.policy.data import load_camera_frames
    from policy_datasets import write_reach_dataset

    root = write_reach_dataset(tmp_path / "state", episodes_per_task=1, steps=3)
    with pytest.raises(ValueError, match="observation.images.image.*record the originals with cameras"):
        load_camera_frames(root, CameraModelConfig(), tmp_path / "cache")


def test_an_ingested_lerobot_camera_dataset_trains_without_object_poses(tmp_path):
    """openpi's names (image, wrist_image, state, actions), LIBERO instructions, no observation.objects."""
    from actvla.policy.checkpoint import load_policy
    from actvla.policy.train import train
    from actvla.recording.ingest import ingest_lerobot_dataset

    tasks = ("put the bowl on the plate", "put the cream cheese in the bowl")
    src = write_camera_dataset(tmp_path / "openpi", names=("image", "wrist_image", "state", "actions"), tasks=tasks,
                               size=64)
    ws = tmp_path / "ws"
    result = ingest_lerobot_dataset(src, "someone/libero_goal_cams", ws, "libero_goal")
    assert "camera" in result.trainable_presets
    preset = get_preset("camera-smoke")
    root = ws / result.dataset_root
    record = train(ws, [root], preset, seed=0, progress=False)
    assert record.frames == 4 * 12 and record.datasets[0].instances == ()
    policy = load_policy(record.path)
    assert isinstance(policy, CameraVlaPolicy)
    again = train(ws, [root], preset, seed=0, progress=False)
    assert again.checkpoint_id == record.checkpoint_id and again.sha256 == record.sha256


def test_the_camera_policy_steers_synthesis_with_its_own_text_latents_on_rendered_envs(tmp_path):
    """Real LIBERO: camera originals, a camera-smoke checkpoint, its latents, tli-steered attempts of a composed
    task that see both cameras (a frame without them would end the attempt in an error, not over the budget)."""
    from actvla.latents import extract_latents
    from actvla.manifest.db import open_manifest
    from actvla.originals import run_originals
    from actvla.policy.train import train
    from actvla.synthesis import synthesize
    from schemas.compose import TaskRef
    from schemas.config import OriginalsConfig
    from schemas.recording import RecordingConfig
    from schemas.steering import RelabelParams, TliParams
    from schemas.synthesis import LatentConfig, SynthesisConfig
    from test_synthesis import TASK_A, TASK_B, add_composition

    ws = tmp_path / "ws"
    os.environ.setdefault("HF_DATASETS_CACHE", str(tmp_path / ".hf-cache"))
    cameras = RecordingConfig(image_size=64)
    run_originals(OriginalsConfig(workspace=ws, suite="libero_goal", tasks=(TASK_A, TASK_B), episodes=1,
                                  recording=cameras), progress=False)
    record = train(ws, [ws / "datasets" / "libero_goal" / "scripted"], "camera-smoke", seed=0, progress=False)
    refs = [TaskRef(suite="libero_goal", instruction=t) for t in (TASK_A, TASK_B)]
    latents = extract_latents(ws, Path(record.path), refs, LatentConfig(frames_per_episode=20))
    m = get_preset("camera-smoke").model
    assert [(x.n_layers, x.text_len, x.d_model) for x in latents] == [(m.n_layers, m.max_text_len, m.d_model)] * 2
    add_composition(ws, "camera_ood", lam=4)
    cfg = SynthesisConfig(strategies=(TliParams(lam=4),), max_attempts=2, step_budget=8, target_per_composition=1,
                          workers=1, envs_per_worker=2, recording=cameras)
    (outcome,) = synthesize(ws, Path(record.path), ["camera_ood"], cfg, progress=False).compositions
    assert outcome.attempts == 2
    with open_manifest(ws, read_only=True) as manifest:
        rows = manifest.fetchall("""SELECT s.steering, e.verdict FROM synthetic_episodes s JOIN episodes e
                                    USING (episode_uid)""")
    assert rows == [("policy:add:scale=1:layers=1..", "over_budget")] * 2
    with pytest.raises(ValueError, match="relabel rewrites object poses or identities"):
        synthesize(ws, Path(record.path), ["camera_ood"], cfg.model_copy(update={"strategies": (RelabelParams(),)}),
                   progress=False)


def test_the_camera_headline_preset_trains_the_camera_recipe_and_steers_without_privileged_state():
    from actvla.steering import strategy_of
    from schemas.headline import HeadlineConfig

    cfg = HeadlineConfig(preset="camera")
    assert isinstance(cfg.train_preset.model, CameraModelConfig)
    chains = [cfg.synthesis, cfg.tli_synthesis]
    assert not [s.name for c in chains for s in c.strategies if strategy_of(s).privileged]
    sizes = {o.recording.image_size for o in cfg.originals} | {c.recording.image_size for c in chains}
    assert sizes == {cfg.train_preset.model.image_size} and all(o.recording.cameras for o in cfg.originals)
