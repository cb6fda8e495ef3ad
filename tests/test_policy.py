"""The compact VLA: tokenizer, data checks, training stage, checkpoints, capture and steering."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
import torch

from actvla.manifest.checkpoints import get_checkpoint, list_checkpoints
from actvla.manifest.db import open_manifest
from actvla.policy.actvla_vla.modeling_actvla_vla import ActVlaPolicy
from actvla.policy.checkpoint import WEIGHTS_FILE, load_policy, sha256_file
from actvla.policy.data import load_frames
from actvla.policy.protocol import Policy
from actvla.policy.steering import TextSteering, alpha, mean_text_latents
from actvla.policy.tokenizer import PAD_ID, UNK_ID, WordTokenizer, instance_words
from actvla.policy.train import train
from policy_datasets import TASKS, write_reach_dataset
from schemas.policy import ModelConfig, TrainPreset, get_preset

SCENE_A = ("akita_black_bowl_1", "plate_1", "wooden_cabinet_1")
SCENE_B = ("akita_black_bowl_1", "akita_black_bowl_2", "plate_1", "cookies_1")
# enough steps for the tiny model to learn the reach task (a few seconds on one core); no Fourier
# bands: on 32 random-scene episodes they let it memorise scenes instead of learning "reach the named object"
LEARN = TrainPreset(
    name="learn", steps=400, batch_size=64, lr=3e-3, warmup_steps=20,
    model=ModelConfig(d_model=32, n_layers=2, n_heads=2, chunk_len=4, n_execute=2, position_bands=0),
)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    ws = tmp_path_factory.mktemp("policy_ws")
    os.environ.setdefault("HF_DATASETS_CACHE", str(ws / ".hf-cache"))
    write_reach_dataset(ws / "datasets" / "scene_a" / "scripted", SCENE_A, seed=0)
    write_reach_dataset(ws / "datasets" / "scene_b" / "scripted", SCENE_B, seed=1)
    return ws


@pytest.fixture(scope="module")
def roots(workspace):
    return [workspace / "datasets" / "scene_a" / "scripted", workspace / "datasets" / "scene_b" / "scripted"]


@pytest.fixture(scope="module")
def learned(workspace, roots):
    return train(workspace, roots, LEARN, seed=0, progress=False)


def frame(eef, poses, instances, task):
    return {
        "observation.state": np.r_[eef, 0, 0, 0, 0.04, -0.04].astype(np.float32)[None],
        "observation.joint_pos": np.zeros((1, 7), np.float32),
        "observation.objects": poses.reshape(1, -1).astype(np.float32),
        "instances": list(instances),
        "task": task,
    }


def random_scene(rng, instances):
    poses = np.zeros((len(instances), 7), np.float32)
    poses[:, :3] = rng.uniform([-0.3, -0.3, 0.8], [0.3, 0.3, 0.95], (len(instances), 3))
    poses[:, 6] = 1.0
    return rng.uniform([-0.3, -0.3, 0.9], [0.3, 0.3, 1.2]).astype(np.float32), poses


# -- tokenizer ----------------------------------------------------------------------
def test_tokenizer_aligns_words_left_and_pads_after():
    tok = WordTokenizer.build(["put the bowl on the plate"], ["flat_stove_1"], max_text_len=8)
    ids = tok.encode("put the stove on the plate")
    assert ids[:6] == [tok.word_id(w) for w in "put the stove on the plate".split()]
    assert ids[6:] == [PAD_ID, PAD_ID]
    assert tok.encode("put the banana")[2] == UNK_ID
    assert instance_words("akita_black_bowl_1") == ["akita", "black", "bowl"]
    with pytest.raises(ValueError, match="max_text_len"):
        tok.encode("one two three four five six seven eight nine")


# -- data contract --------------------------------------------------------------------
def test_dataset_missing_a_feature_is_refused_before_training(tmp_path):
    root = write_reach_dataset(tmp_path / "datasets" / "s" / "scripted", SCENE_A, episodes_per_task=1, steps=3,
                               objects=False)
    with pytest.raises(ValueError, match="observation.objects"):
        train(tmp_path, [root], "smoke", progress=False)
    assert not (tmp_path / "checkpoints").exists()
    with pytest.raises(FileNotFoundError, match="LeRobot v3 dataset"):
        train(tmp_path, [tmp_path / "nowhere"], "smoke", progress=False)


def test_load_frames_reads_every_frame_in_episode_order(roots):
    frames = load_frames(roots[0], ModelConfig())
    assert frames.instances == list(SCENE_A)
    assert len(frames) == 2 * 16 * 10 and frames.objects.shape == (320, 21)
    assert (np.diff(frames.episode_index) >= 0).all()
    assert set(frames.tasks) == set(TASKS)


def test_load_frames_takes_only_the_episodes_asked_for_and_names_a_missing_one(roots):
    every = load_frames(roots[0], ModelConfig())
    some = load_frames(roots[0], ModelConfig(), episodes=[5, 2])
    assert some.describe().episodes == (2, 5) and len(some) == 20 and some.fingerprint == every.fingerprint
    assert (some.action == every.action[np.isin(every.episode_index, [2, 5])]).all()
    with pytest.raises(ValueError, match=r"has no episode \[32, 40\]: ask only for episodes it holds"):
        load_frames(roots[0], ModelConfig(), episodes=[1, 32, 40])


def test_each_frames_previous_state_is_the_step_before_it_and_its_own_at_an_episodes_start(roots):
    frames = load_frames(roots[0], ModelConfig(), episodes=[2, 5])
    previous = frames.previous_state()
    starts = np.flatnonzero(np.r_[True, np.diff(frames.episode_index) != 0])
    assert starts.tolist() == [0, 10]
    np.testing.assert_array_equal(previous[starts], frames.state[starts])
    inner = np.setdiff1d(np.arange(len(frames)), starts)
    np.testing.assert_array_equal(previous[inner], frames.state[inner - 1])
    batch = frames.batch(np.array([10, 11]), "reach the plate")
    np.testing.assert_array_equal(batch["previous.observation.state"], frames.state[[10, 10]])
    assert batch["task"] == "reach the plate" and batch["instances"] == list(SCENE_A)


def test_finger_motion_is_the_fingers_change_since_the_previous_step_and_a_batch_without_it_is_named():
    from actvla.policy.featurize import PREVIOUS_STATE, proprio_array, proprio_feature_count

    model = ModelConfig(finger_motion=True)
    batch = frame([0.1, 0.2, 0.9], np.zeros((1, 7)), ["plate_1"], "reach the plate")
    batch[PREVIOUS_STATE] = np.r_[0.1, 0.2, 0.9, 0, 0, 0, 0.039, -0.039].astype(np.float32)[None]
    proprio = proprio_array(batch, model)
    assert proprio.shape == (1, proprio_feature_count(model)) == (1, proprio_feature_count(ModelConfig()) + 2)
    np.testing.assert_allclose(proprio[0, -2:], [0.001, -0.001], atol=1e-6)
    np.testing.assert_array_equal(proprio[0, :-2], proprio_array(batch, ModelConfig())[0])
    policy = untrained("text", finger_motion=True)
    assert policy.predict_chunk(batch).shape == (1, 4, 7)
    assert policy.inputs.previous_state and PREVIOUS_STATE in policy.inputs.features
    del batch[PREVIOUS_STATE]
    with pytest.raises(ValueError, match=r"lacks \['previous.observation.state'\]"):
        policy.predict_chunk(batch)


def test_finger_motion_names_its_own_checkpoint_and_leaves_the_ids_of_checkpoints_without_it_as_they_were():
    from actvla.policy.train import _checkpoint_id

    smoke = get_preset("smoke")
    moving = smoke.model_copy(update={"model": smoke.model.model_copy(update={"finger_motion": True})})
    # the ids these recipes had before the field existed (no datasets hashed)
    assert (_checkpoint_id(smoke, 0, []), _checkpoint_id(get_preset("default"), 3, [])) == \
        ("smoke-seed0-9022e0b26f", "default-seed3-a73a13eed0")
    assert _checkpoint_id(moving, 0, []) != _checkpoint_id(smoke, 0, [])


# -- training stage and checkpoints --------------------------------------------------------
def test_smoke_training_writes_a_recorded_checkpoint_and_reruns_idempotently(workspace, roots):
    record = train(workspace, roots, "smoke", seed=3, progress=False)
    ckpt = workspace / "checkpoints" / record.checkpoint_id
    assert {p.name for p in ckpt.iterdir()} >= {WEIGHTS_FILE, "config.json", "checkpoint.json", "loss.png", "loss.csv"}
    assert record.sha256 == sha256_file(ckpt / WEIGHTS_FILE)
    assert [d.frames for d in record.datasets] == [320, 320] and record.episodes == 64
    assert record.datasets[1].instances == SCENE_B
    mtime = (ckpt / WEIGHTS_FILE).stat().st_mtime_ns
    again = train(workspace, roots, "smoke", seed=3, progress=False)
    assert again.checkpoint_id == record.checkpoint_id and (ckpt / WEIGHTS_FILE).stat().st_mtime_ns == mtime
    with open_manifest(workspace) as m:
        row = get_checkpoint(m, record.checkpoint_id)
        assert row.sha256 == record.sha256 and row.datasets == record.datasets
        assert [r.checkpoint_id for r in list_checkpoints(m)].count(record.checkpoint_id) == 1
    other_seed = train(workspace, roots, "smoke", seed=4, progress=False)
    assert other_seed.checkpoint_id != record.checkpoint_id
    subset = train(workspace, roots, "smoke", seed=3, progress=False, episodes={roots[1]: range(8)})
    assert subset.checkpoint_id != record.checkpoint_id
    assert [d.episodes for d in subset.datasets] == [tuple(range(32)), tuple(range(8))]
    with pytest.raises(ValueError, match="not among the datasets to train on"):
        train(workspace, roots[:1], "smoke", seed=3, progress=False, episodes={roots[1]: [0]})


def median_cosine_to_named_object(policy) -> float:
    rng = np.random.default_rng(123)
    cosines = []
    for _ in range(20):
        eef, poses = random_scene(rng, SCENE_B)
        for task, target in TASKS.items():
            direction = poses[SCENE_B.index(target), :3] - eef
            pred = policy.predict_chunk(frame(eef, poses, SCENE_B, task))[0, 0, :3]
            cosines.append(pred @ direction / (np.linalg.norm(pred) * np.linalg.norm(direction)))
    return float(np.median(cosines))


def test_trained_policy_follows_the_instruction(learned):
    policy = load_policy(learned.path)
    assert isinstance(policy, Policy)
    assert median_cosine_to_named_object(policy) > 0.8


def test_training_with_scene_shifts_still_follows_the_instruction(workspace, roots):
    shifted = LEARN.model_copy(update={"name": "learn-shift", "scene_shift_m": 0.1})
    assert median_cosine_to_named_object(load_policy(train(workspace, roots, shifted, seed=0, progress=False).path)) > 0.8


def test_minilm_text_encoder_trains_follows_the_instruction_and_refuses_long_text(workspace, roots):
    minilm = LEARN.model_copy(update={
        "name": "learn-minilm", "model": LEARN.model.model_copy(update={"text_encoder": "minilm", "max_text_len": 8}),
    })
    record = train(workspace, roots, minilm, seed=0, progress=False)
    policy = load_policy(record.path, expect=minilm.model)
    assert policy.model.word is None and policy.model.text_in.in_features == 384
    assert median_cosine_to_named_object(policy) > 0.8
    eef, poses = random_scene(np.random.default_rng(4), SCENE_B)
    lat_plate = policy.capture_text_latents(frame(eef, poses, SCENE_B, "reach the plate"))
    lat_bowl = policy.capture_text_latents(frame(eef, poses, SCENE_B, "reach the bowl"))
    assert lat_plate.shape == (1, 2, 8, 32)
    # [CLS] reach the plate [SEP]: slots 5.. are padding, the same for every 5-token instruction at layer 0;
    # MiniLM's states are contextual, so even [CLS] and "reach" differ between the two
    torch.testing.assert_close(lat_plate[0, 0, 5:], lat_bowl[0, 0, 5:])
    assert not torch.allclose(lat_plate[0, 0, :5], lat_bowl[0, 0, :5], atol=1e-3)
    with pytest.raises(ValueError, match="MiniLM tokens.*raise ModelConfig.max_text_len"):
        policy.predict_chunk(frame(eef, poses, SCENE_B, "reach the plate next to the akita black bowl please"))


def test_checkpoint_round_trip_and_mismatch_errors(learned, tmp_path):
    policy = load_policy(learned.path, expect=LEARN.model)
    eef, poses = random_scene(np.random.default_rng(0), SCENE_A)
    batch = frame(eef, poses, SCENE_A, "reach the plate")
    again = load_policy(learned.path)
    np.testing.assert_array_equal(policy.predict_chunk(batch), again.predict_chunk(batch))
    with pytest.raises(ValueError, match="another model config.*d_model"):
        load_policy(learned.path, expect=ModelConfig())
    import shutil

    copy = tmp_path / "ckpt"
    shutil.copytree(learned.path, copy)
    cfg = json.loads((copy / "config.json").read_text())
    cfg["model"]["n_layers"] = 3
    (copy / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="do not match its config"):
        load_policy(copy)
    (copy / WEIGHTS_FILE).write_bytes(b"corrupt")
    with pytest.raises(ValueError, match="sha256"):
        load_policy(copy)


# -- capture and steering --------------------------------------------------------------
def untrained(text_attends_to: str, **model_fields) -> ActVlaPolicy:
    from actvla.policy.featurize import proprio_feature_count
    from schemas.policy import FeatureStats, PolicyConfig

    torch.manual_seed(0)
    tok = WordTokenizer.build(TASKS, SCENE_B, max_text_len=6)
    model = ModelConfig(d_model=32, n_layers=3, n_heads=2, max_text_len=6, chunk_len=4, n_execute=2,
                        text_attends_to=text_attends_to, **model_fields)
    width = proprio_feature_count(model)
    stats = FeatureStats(
        proprio_mean=(0.0,) * width, proprio_std=(1.0,) * width, object_pos_mean=(0, 0, 0), object_pos_std=(1, 1, 1),
        action_mean=(0.0,) * 7, action_std=(1.0,) * 7,
    )
    return ActVlaPolicy(PolicyConfig(model=model, vocab=tuple(tok.vocab), instances=SCENE_B, stats=stats))


def test_text_latents_are_a_function_of_the_instruction_only_when_text_attends_to_text():
    rng = np.random.default_rng(0)
    scene1, scene2 = random_scene(rng, SCENE_B), random_scene(rng, SCENE_B)
    for mode, independent in (("text", True), ("all", False)):
        policy = untrained(mode)
        lat1 = policy.capture_text_latents(frame(*scene1, SCENE_B, "reach the plate"))
        lat2 = policy.capture_text_latents(frame(*scene2, SCENE_B, "reach the plate"))
        assert lat1.shape == (1, 3, 6, 32)
        assert torch.allclose(lat1[:, 0], lat2[:, 0])  # layer-0 input: embeddings only
        assert torch.allclose(lat1, lat2, atol=1e-6) is independent


@pytest.mark.parametrize("mode", ["add", "replace"])
def test_steering_layer0_to_another_instruction_reproduces_that_instruction(mode):
    policy = untrained("text")
    eef, poses = random_scene(np.random.default_rng(1), SCENE_B)
    a, b = frame(eef, poses, SCENE_B, "reach the bowl"), frame(eef, poses, SCENE_B, "reach the plate")
    t_a, t_b = policy.capture_text_latents(a)[0], policy.capture_text_latents(b)[0]
    plain_a, plain_b = policy.predict_chunk(a), policy.predict_chunk(b)
    assert not np.allclose(plain_a, plain_b)
    delta = t_a[0] - t_b[0] if mode == "add" else t_a[0]
    with policy.steer({0: delta}, mode=mode):
        steered = policy.predict_chunk(b)
    np.testing.assert_allclose(steered, plain_a, atol=1e-5)
    np.testing.assert_array_equal(policy.predict_chunk(b), plain_b)  # hooks gone after the block
    with policy.steer({2: torch.zeros_like(t_a[2])}):
        np.testing.assert_allclose(policy.predict_chunk(b), plain_b, atol=1e-6)
    with pytest.raises(ValueError, match="out of range"):
        with policy.steer({3: t_a[0]}):
            pass


def test_packed_text_slots_give_the_full_sequence_outputs_steering_latents_and_gradients():
    """Text attends only to text, so the model computes the text slots once per distinct instruction of a
    batch: each row must get what the whole sequence gives it, whatever mix of instructions the batch holds."""
    policy = untrained("text")
    model = policy.model
    rng = np.random.default_rng(4)
    tasks = ["reach the plate", "reach the bowl", "reach the plate", "reach the cookies", "reach the bowl"]
    frames = [frame(*random_scene(rng, SCENE_B), SCENE_B, t) for t in tasks]
    parts = [policy.featurizer(f) for f in frames]
    inputs = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
    first, rows = model.text_rows(inputs)
    assert len(first) == 3 and torch.equal(inputs["text"][first][rows], inputs["text"])
    full = model(inputs, full_sequence=True)
    torch.testing.assert_close(model(inputs), full, atol=1e-6, rtol=0)
    with policy.steer({1: torch.randn(6, 32), 2: torch.randn(6, 32)}):  # the hooks see the packed text slots
        steered = model(inputs)
        torch.testing.assert_close(steered, model(inputs, full_sequence=True), atol=1e-6, rtol=0)
    assert not torch.allclose(steered, full, atol=1e-3)
    seen: list[torch.Tensor] = []
    handles = [b.register_forward_pre_hook(lambda _m, args: seen.append(args[0][:, :6].clone())) for b in model.blocks]
    try:
        model(inputs, full_sequence=True)
    finally:
        for h in handles:
            h.remove()
    per_row = torch.stack(seen, 1)  # (B, n_layers, text_len, d) of the full sequence
    for i, f in enumerate(frames):
        torch.testing.assert_close(policy.capture_text_latents(f), per_row[i:i + 1], atol=1e-6, rtol=0)
    assert_packed_gradients_are_the_full_sequences(model, inputs)


def assert_packed_gradients_are_the_full_sequences(model, inputs) -> None:
    """Every parameter's gradient of a loss through the packed forward equals the full sequence's."""
    grads = []
    for full in (False, True):
        model.zero_grad()
        model(inputs, full_sequence=full).square().sum().backward()
        grads.append([torch.zeros_like(p) if p.grad is None else p.grad.clone() for p in model.parameters()])
    for packed, whole in zip(*grads):
        torch.testing.assert_close(packed, whole, atol=1e-5, rtol=1e-4)


def test_object_slots_that_hold_nothing_are_dropped_and_change_no_output():
    """Absent instances and padding (datasets with shorter instance lists) are masked keys nobody reads: the
    model drops them per batch, and its outputs are those of the whole padded sequence."""
    from actvla.policy.actvla_vla import modeling_actvla_vla as modeling

    policy = untrained("text")
    rng = np.random.default_rng(5)
    frames = [frame(*random_scene(rng, SCENE_B), SCENE_B, t) for t in ("reach the plate", "reach the bowl", "reach the plate")]
    for f, absent in zip(frames, ([1, 3], [0], [1, 2, 3])):
        f["observation.objects"].reshape(4, 7)[absent] = 0.0  # the recorder's absent instance
    parts = [policy.featurizer(f) for f in frames]
    inputs = {k: torch.cat([p[k] for p in parts]) for k in parts[0]}
    padded = {k: torch.cat([v, torch.zeros_like(v[:, :2])], 1) if k.startswith("object") else v
              for k, v in inputs.items()}  # two more slots, as _pad_objects widens a shorter instance list
    kept = modeling.present_objects(padded)
    assert kept["object_mask"].tolist() == [[True, True, False], [True, True, True], [True, False, False]]
    assert torch.equal(kept["object_words"][0], inputs["object_words"][0, [0, 2, 1]])  # present first, in order
    assert torch.equal(kept["objects"][1], inputs["objects"][1, 1:])
    compact = policy.model(padded)
    torch.testing.assert_close(compact, policy.model(padded, full_sequence=True), atol=1e-6, rtol=0)
    torch.testing.assert_close(compact, policy.model(inputs, full_sequence=True), atol=1e-6, rtol=0)
    all_text = untrained("all").model  # text that sees the objects: no packing, the slots still drop
    torch.testing.assert_close(all_text(padded), all_text(inputs, full_sequence=True), atol=1e-6, rtol=0)


def test_steering_schedule_goes_from_towards_a_to_towards_b():
    t_a, t_b = torch.ones(3, 6, 8), torch.zeros(3, 6, 8)
    s = TextSteering(t_a, t_b, lam=4)
    assert alpha(0, 4) == 0 and alpha(5, 4) == 1 and alpha(50, 4) == 1
    first, last = s.deltas(0), s.deltas(5)
    assert sorted(first) == [1, 2]  # layers l >= 1
    assert torch.equal(first[1], t_a[1] - t_b[1]) and torch.equal(last[1], -(t_a[1] - t_b[1]))
    mid = TextSteering(t_a, t_b, lam=4, mode="replace", layers=[0]).deltas(2)
    assert torch.allclose(mid[0], torch.full((6, 8), 0.6))
    with pytest.raises(ValueError, match="n_layers, text_len, d"):
        TextSteering(t_a[0], t_b[0], lam=4)


def test_mean_text_latents_averages_frames():
    policy = untrained("all")
    rng = np.random.default_rng(2)
    batches = [frame(*random_scene(rng, SCENE_B), SCENE_B, "reach the plate") for _ in range(3)]
    mean = mean_text_latents(policy, batches)
    expected = torch.stack([policy.capture_text_latents(b)[0] for b in batches]).mean(0)
    torch.testing.assert_close(mean, expected)


def test_presets_are_known_and_unknown_ones_are_refused():
    assert get_preset("smoke").steps < get_preset("default").steps < get_preset("paper").steps
    with pytest.raises(ValueError, match="choose one of"):
        get_preset("huge")


def test_learned_identity_and_image_options_run_and_a_bad_batch_is_named():
    from actvla.policy.controller import env_options
    from schemas.policy import PolicyConfig

    base = untrained("text").config
    rng = np.random.default_rng(3)
    batch = frame(*random_scene(rng, SCENE_B), SCENE_B, "reach the plate")
    learned = ActVlaPolicy(base.model_copy(update={"model": base.model.model_copy(update={"identity": "learned"})}))
    assert learned.predict_chunk(batch).shape == (1, 4, 7)
    image_model = base.model.model_copy(update={"observation": "image", "image_size": 32, "image_patch_grid": 2})
    images = ActVlaPolicy(PolicyConfig(**{**base.model_dump(), "model": image_model.model_dump()}))
    with pytest.raises(ValueError, match="observation.images"):
        images.predict_chunk(batch)
    cams = {k: rng.uniform(size=(1, 3, 32, 32)) for k in ("observation.images.image", "observation.images.wrist_image")}
    assert images.predict_chunk({**batch, **cams}).shape == (1, 4, 7)
    assert images.capture_text_latents({**batch, **cams}).shape == (1, 3, 6, 32)
    with pytest.raises(ValueError, match="lacks.*observation.objects"):
        learned.predict_chunk({k: v for k, v in batch.items() if k != "observation.objects"})
    # the declared inputs are what it needs: privileged object poses and names, cameras only when it has them
    assert learned.inputs.privileged and learned.inputs.image_size is None
    assert images.inputs.image_size == 32 and env_options(images)["image_size"] == 32 and env_options(learned) == {}
    full = {**batch, **cams}
    for key in images.inputs.features:
        with pytest.raises((ValueError, KeyError)):
            images.predict_chunk({k: v for k, v in full.items() if k != key})


def test_fourier_position_features_resolve_centimetres_and_are_zero_for_absent_objects():
    from actvla.policy.featurize import fourier_features, object_feature_count

    x = np.array([[0.100], [0.108]], np.float32)  # 8 mm apart
    f = fourier_features(x, 6)
    assert f.shape == (2, 12) and np.allclose(np.square(f[:, :6]) + np.square(f[:, 6:]), 1.0, atol=1e-5)
    assert np.abs(f[0, 5] - f[1, 5]) > 0.5  # the finest band (64 cycles/m) separates them clearly
    assert fourier_features(x, 0).shape == (2, 0)
    base = untrained("text").config
    policy = ActVlaPolicy(base.model_copy(update={"model": base.model.model_copy(update={"position_bands": 4})}))
    eef, poses = random_scene(np.random.default_rng(1), SCENE_B)
    poses[1] = 0.0  # an instance absent from the scene is recorded as zeros
    obs = policy.featurizer.observation(frame(eef, poses, SCENE_B, "reach the plate"))
    assert obs["objects"].shape == (1, len(SCENE_B), object_feature_count(policy.config.model))
    assert not obs["object_mask"][0, 1] and float(obs["objects"][0, 1].abs().sum()) == 0.0


def test_a_scene_shift_in_feature_space_is_the_featurized_moved_scene():
    """Training's scene_shift_m moves hand and objects in the precomputed features: it must give what
    featurizing the moved poses gives, and leave the hand-relative features as they were."""
    base = untrained("text").config
    policy = ActVlaPolicy(base.model_copy(update={"model": base.model.model_copy(update={"position_bands": 6})}))
    eef, poses = random_scene(np.random.default_rng(2), SCENE_B)
    poses[1] = 0.0  # absent: stays all zeros
    delta = np.array([0.037, -0.052, 0.0], np.float32)
    moved = poses.copy()
    moved[[0, 2, 3], :3] += delta
    f = policy.featurizer
    here = f.observation(frame(eef, poses, SCENE_B, "reach the plate"))
    there = f.observation(frame(eef + delta, moved, SCENE_B, "reach the plate"))
    shifted = f.shifted(here, torch.from_numpy(delta)[None])
    for key in ("proprio", "objects"):
        assert torch.allclose(shifted[key], there[key], atol=1e-4), key
        assert not torch.allclose(shifted[key], here[key], atol=1e-3), key
    assert torch.equal(shifted["objects"][..., 7:10], here["objects"][..., 7:10])  # relative to the hand


def test_hand_frame_features_are_those_of_the_moved_scene_and_need_joint_positions_off():
    """positions='hand': moving hand and objects together changes nothing the policy sees."""
    base = untrained("text").config
    hand = ModelConfig(**{**base.model.model_dump(), "positions": "hand", "use_joint_pos": False})
    stats = base.stats.model_copy(update={"proprio_mean": (0.0,) * 5, "proprio_std": (1.0,) * 5})
    f = ActVlaPolicy(base.model_copy(update={"model": hand, "stats": stats})).featurizer
    eef, poses = random_scene(np.random.default_rng(3), SCENE_B)
    delta = np.array([0.21, -0.13, 0.0], np.float32)
    here = frame(eef, poses, SCENE_B, "reach the plate")
    there = frame(eef + delta, poses + np.r_[delta, np.zeros(4, np.float32)], SCENE_B, "reach the plate")
    a, b = f.observation(here), f.observation(there)
    assert a["proprio"].shape[-1] == 5 and a["objects"].shape[-1] == 4 + 3 + 6 * hand.position_bands
    for key in ("proprio", "objects"):
        assert torch.allclose(a[key], b[key], atol=1e-4), key
    absolute = ActVlaPolicy(base).featurizer
    assert not torch.allclose(absolute.observation(here)["objects"], absolute.observation(there)["objects"], atol=1e-3)
    with pytest.raises(ValueError, match="positions='hand'.*set use_joint_pos=false"):
        ModelConfig(positions="hand")


def test_a_hand_frame_policy_trains_and_follows_the_instruction(workspace, roots):
    model = ModelConfig(**{**LEARN.model.model_dump(), "positions": "hand", "use_joint_pos": False})
    hand = LEARN.model_copy(update={"name": "learn-hand", "model": model})
    assert median_cosine_to_named_object(load_policy(train(workspace, roots, hand, seed=0, progress=False).path)) > 0.8


def test_gripper_is_a_logit_trained_by_cross_entropy_and_executed_as_open_or_close():
    from actvla.policy.train import chunk_loss

    base = untrained("text").config
    policy = ActVlaPolicy(base)
    assert base.model.gripper == "classify"
    actions = np.array([[0.2, 0, 0, 0, 0, 0, 1.0], [0.2, 0, 0, 0, 0, 0, -1.0]], np.float32)
    target = policy.featurizer.normalize_actions(actions)
    assert target[:, -1].tolist() == [1.0, 0.0]
    logits = np.array([[0.0] * 6 + [3.0], [0.0] * 6 + [-0.1]], np.float32)
    executed = policy.featurizer.unnormalize_actions(logits)
    assert executed[:, -1].tolist() == [1.0, -1.0]
    np.testing.assert_allclose(executed[:, :6], policy.featurizer.unnormalize_actions(np.zeros((2, 7), np.float32))[:, :6])
    preset = TrainPreset(name="t", steps=1, batch_size=1, lr=1e-3, model=base.model)
    t = torch.from_numpy(target)[None]
    right, wrong = torch.from_numpy(target)[None].clone(), torch.from_numpy(target)[None].clone()
    right[..., -1], wrong[..., -1] = torch.tensor([8.0, -8.0]), torch.tensor([-8.0, 8.0])
    valid = torch.ones(1, 2, dtype=torch.bool)
    assert float(chunk_loss(right, t, valid, preset)) < 0.01 < 5 < float(chunk_loss(wrong, t, valid, preset))


def test_preset_overrides_are_validated_and_name_the_bad_key():
    from schemas.policy import with_overrides

    wide = with_overrides(get_preset("default"), ["steps=5000", "model.position_bands=0", "name=wide"])
    assert (wide.steps, wide.model.position_bands, wide.name) == (5000, 0, "wide")
    assert wide.model.d_model == get_preset("default").model.d_model
    with pytest.raises(ValueError, match="known key.*model.position_bands"):
        with_overrides(get_preset("default"), ["model.bands=3"])
    with pytest.raises(ValueError, match="steps"):
        with_overrides(get_preset("default"), ["steps=-1"])


def test_every_preset_trains_the_hand_frame_and_the_absolute_one_is_two_overrides_away():
    from schemas.policy import with_overrides

    for name in ("smoke", "default", "paper"):
        model = get_preset(name).model
        assert (model.positions, model.use_joint_pos) == ("hand", False), name
    absolute = with_overrides(get_preset("default"), ["model.positions=absolute", "model.use_joint_pos=true"])
    assert (absolute.model.positions, absolute.model.use_joint_pos) == ("absolute", True)
    assert ModelConfig().positions == "absolute"  # what a checkpoint without the field was trained with
    with pytest.raises(ValueError, match="model.positions=absolute --set model.use_joint_pos=true"):
        with_overrides(get_preset("default"), ["model.use_joint_pos=true"])


def test_training_refuses_synthetic_data_above_parity_or_without_its_originals(tmp_path):
    from actvla.manifest.episodes import insert_attempts
    from actvla.policy.train import check_parity
    from schemas.episode import EpisodeAttempt, Origin, Verdict

    ws = tmp_path / "ws"
    original, synthetic = ws / "datasets/libero_goal/scripted", ws / "datasets/libero_goal_ood/synthetic"

    def rows(suite, origin, n):
        return [EpisodeAttempt(episode_uid=f"{suite}-{origin.value}-{k}", suite=suite, task="t", origin=origin, seed=k,
                               init_state_id=k, success=True, steps=5, step_budget=10, verdict=Verdict.ACCEPTED,
                               dataset_root=f"datasets/{suite}/{origin.value}", dataset_episode_index=k,
                               code_version="test", run_id="r") for k in range(n)]

    with open_manifest(ws) as m:
        insert_attempts(m, rows("libero_goal", Origin.SCRIPTED, 4) + rows("libero_goal_ood", Origin.SYNTHETIC, 4))
    check_parity(ws, [original.resolve(), synthetic.resolve()], allow_imbalance=False)  # 4 per 4: at parity
    with pytest.raises(ValueError, match="lacks its base suite's originals.*allow_imbalance"):
        check_parity(ws, [synthetic.resolve()], allow_imbalance=False)
    with pytest.raises(ValueError, match="1.00 synthetic episodes per original.*above parity"):
        check_parity(ws, [original.resolve(), synthetic.resolve()], allow_imbalance=False, limit=0.5)
    # a mix that takes 2 of the 4 (one chain's slice of a dataset another chain records into too) is at 0.50
    check_parity(ws, [original.resolve(), synthetic.resolve()], allow_imbalance=False, limit=0.5,
                 episodes={synthetic.resolve(): [0, 1]})
    with pytest.raises(ValueError, match="0.75 synthetic episodes per original"):
        check_parity(ws, [original.resolve(), synthetic.resolve()], allow_imbalance=False, limit=0.5,
                     episodes={synthetic.resolve(): [0, 1, 3]})
    check_parity(ws, [synthetic.resolve()], allow_imbalance=True)


# -- phantom distractors -------------------------------------------------------------
def test_phantoms_are_other_scenes_objects_of_categories_the_frame_lacks_at_their_initial_poses(roots):
    from actvla.policy.distractors import DistractorBank
    from actvla.policy.featurize import Featurizer, object_poses
    from actvla.policy.train import TrainingTensors, build_config

    hand = LEARN.model_copy(update={"model": LEARN.model.model_copy(update={"positions": "hand", "use_joint_pos": False})})
    datasets = [load_frames(r, hand.model) for r in roots]  # scene_a, scene_b
    featurizer = Featurizer(build_config(hand, datasets))
    data = TrainingTensors(featurizer, datasets, hand.model.chunk_len)
    bank = DistractorBank(featurizer, datasets, per_frame=2, seed=0)
    # scene_a (bowl, plate, cabinet) lacks only the cookies; scene_b (two bowls, plate, cookies) only the cabinet
    assert bank.names == ["akita_black_bowl_1", "akita_black_bowl_2", "cookies_1", "plate_1", "wooden_cabinet_1"]
    assert bank.allowed.tolist() == [[False, False, True, False, False], [False, False, False, False, True]]
    gen = torch.Generator().manual_seed(0)
    idx = torch.arange(len(data))
    inputs, _, _ = data.batch(idx)
    out = bank.add(inputs, data.eef[idx], data.dataset_row[idx], gen)
    n = inputs["objects"].shape[1]
    assert out["objects"].shape[1] == n + 2 and torch.equal(out["objects"][:, :n], inputs["objects"])
    on = out["object_mask"][:, n:]
    assert on[:, 1].sum() == 0  # one candidate per scene: the second slot never holds a phantom
    assert 0.3 < on[:, 0].float().mean() < 0.7  # 0..per_frame phantoms, uniform over the ones available
    words = out["object_words"][:, n]
    cookies, cabinet = (featurizer.instance_tensors([name])["object_words"][0] for name in ("cookies_1", "wooden_cabinet_1"))
    in_a = data.dataset_row[idx] == 0
    assert (words[in_a & on[:, 0]] == cookies).all() and (words[~in_a & on[:, 0]] == cabinet).all()
    assert not out["objects"][:, n:][~on].any()  # an empty slot is a masked zero token
    # a phantom sits where its own scene placed it at an episode's start, seen from this frame's hand
    rel = out["objects"][:, n, 4:7] * torch.tensor(featurizer.config.stats.object_pos_std) + data.eef[idx]
    d_b = datasets[1]
    starts = object_poses({"observation.objects": d_b.objects[np.r_[True, np.diff(d_b.episode_index) != 0]]})
    cookie_starts = torch.from_numpy(starts[:, d_b.instances.index("cookies_1"), :3])
    gap = torch.cdist(rel[in_a & on[:, 0]], cookie_starts).min(1).values
    assert gap.max() < 1e-3  # metres (float32 normalisation); another pose would be centimetres off


def test_training_with_phantoms_still_follows_the_instruction_and_names_its_own_checkpoint(workspace, roots, learned):
    haunted = LEARN.model_copy(update={"name": "learn", "distractors": 2})
    record = train(workspace, roots, haunted, seed=0, progress=False)
    assert record.checkpoint_id != learned.checkpoint_id and record.recipe.distractors == 2
    assert median_cosine_to_named_object(load_policy(record.path)) > 0.8


def test_training_refuses_datasets_recorded_at_different_rates(tmp_path):
    """A 10 fps dataset beside 20 fps ones (an ingest, say): one action chunk would span different times."""
    slow = write_reach_dataset(tmp_path / "slow", episodes_per_task=1, steps=4, fps=10)
    fast = write_reach_dataset(tmp_path / "fast", episodes_per_task=1, steps=4)
    with pytest.raises(ValueError, match=r"different rates \(.*slow at 10 fps, .*fast at 20 fps\).*resample"):
        train(tmp_path / "ws", [slow, fast], "smoke", progress=False)
