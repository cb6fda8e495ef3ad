"""LeRobot's π0 / π0.5 as our Policy (actvla.policy.lerobot_vla), offline: the real LeRobot classes, processors
and from_pretrained on tiny randomly initialised checkpoints written here (tiny.py), with a local tokenizer."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from actvla.policy.checkpoint import load_policy, read_record
from actvla.policy.lerobot_vla import checkpoint_sha256, parse_spec
from actvla.policy.lerobot_vla.tiny import write_tiny_checkpoint
from actvla.policy.steering import TextSteering, mean_text_latents

os.environ.setdefault("HF_HUB_OFFLINE", "1")
TASK_A = "put the cream cheese in the bowl"
TASK_B = "put the bowl on the plate"
OOD_TASK = "put the cream cheese on the plate"
TEXTS = (TASK_A, TASK_B, OOD_TASK)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("lerobot-ckpts")
    return {kind: write_tiny_checkpoint(root / kind, kind, texts=TEXTS) for kind in ("pi05", "pi0")}


@pytest.fixture(scope="module")
def policies(checkpoints):
    return {kind: load_policy(f"lerobot:{path}") for kind, path in checkpoints.items()}


def frames(b: int = 3, seed: int = 0, task=TASK_A, size: int = 64, channel_first: bool = False) -> dict:
    rng = np.random.default_rng(seed)
    images = {k: rng.integers(0, 256, (b, size, size, 3), dtype=np.uint8)
              for k in ("observation.images.image", "observation.images.wrist_image")}
    if channel_first:  # as PolicyController.frame_batch hands them
        images = {k: v.transpose(0, 3, 1, 2).astype(np.float32) / 255.0 for k, v in images.items()}
    return {**images, "observation.state": rng.normal(0, 0.3, (b, 8)).astype(np.float32), "task": task}


def language_slots(policy, batch) -> tuple[torch.Tensor, slice]:
    """By hand: the prefix embeddings LeRobot's model builds, and where its language tokens sit in it."""
    inputs = policy.policy_inputs(batch)
    images, masks = policy.lerobot._preprocess_images(inputs)
    embs, _, _ = policy.lerobot.model.embed_prefix(images, masks, inputs["observation.language.tokens"],
                                                   inputs["observation.language.attention_mask"])
    start = embs.shape[1] - policy.lerobot.config.tokenizer_max_length
    return embs, slice(start, start + policy.text_len)


def test_a_lerobot_spec_loads_through_load_policy_and_its_record_hashes_its_files(checkpoints, tmp_path):
    path = checkpoints["pi05"]
    record = read_record(f"lerobot:{path}")
    assert record.sha256 == checkpoint_sha256(path) and record.checkpoint_id == f"lerobot-pi05-{record.sha256[:12]}"
    assert read_record(path).model_dump(exclude={"created_at"}) == record.model_dump(exclude={"created_at"})  # a dir
    spec = parse_spec(Path(f"lerobot:{path}?device=cpu&dtype=float32&text_len=12").resolve())  # as stages resolve it
    assert (spec.directory, spec.device, spec.dtype, spec.text_len) == (path, "cpu", "float32", 12)
    with pytest.raises(ValueError, match="unknown option"):
        parse_spec(f"lerobot:{path}?precision=half")
    other = shutil.copytree(path, tmp_path / "other")  # the normalisation statistics change what it does
    stats = next(other.glob("policy_postprocessor_step_*_unnormalizer_processor.safetensors"))
    stats.write_bytes(stats.read_bytes()[:-1] + b"\x01")
    assert checkpoint_sha256(other) != record.sha256


@pytest.mark.parametrize("kind", ["pi05", "pi0"])
def test_predict_chunk_returns_a_chunk_of_seven_d_actions_per_frame_in_one_forward(policies, kind):
    policy = policies[kind]
    cfg = policy.lerobot.config
    assert (policy.chunk_len, policy.n_execute) == (cfg.chunk_size, cfg.n_action_steps) == (4, 2)
    torch.manual_seed(0)
    actions = policy.predict_chunk(frames(3))
    assert actions.shape == (3, 4, 7) and actions.dtype == np.float32 and np.isfinite(actions).all()
    torch.manual_seed(0)  # cached frames (uint8 HWC) and controller frames (float CHW) are the same input
    assert np.array_equal(policy.predict_chunk(frames(3, channel_first=True)), actions)
    batch = policy.policy_inputs(frames(2, task=[TASK_A, TASK_B]))
    assert batch["observation.language.tokens"].shape == (2, cfg.tokenizer_max_length)
    assert TASK_B in batch["task"][1] and (kind == "pi0") == batch["task"][0].endswith("\n")


@pytest.mark.parametrize("kind", ["pi05", "pi0"])
def test_capture_returns_the_residual_stream_per_layer_at_the_language_token_positions(policies, kind):
    policy = policies[kind]
    batch = frames(2, task=[TASK_A, TASK_B])
    latents = policy.capture_text_latents(batch)
    assert latents.shape == (2, policy.n_layers, policy.text_len, policy.config.model.d_model) == (2, 3, 48, 64)
    embs, slots = language_slots(policy, batch)
    assert torch.equal(latents[:, 0], embs[:, slots].float())  # layer 0's input there: the token embeddings
    seen = []
    handle = policy.layers[2].register_forward_pre_hook(lambda _m, args: seen.append(args[0].clone()))
    try:
        torch.manual_seed(0)
        policy.predict_chunk(batch)
    finally:
        handle.remove()
    assert len(seen) == 1  # the layers run once per query: the prefix pass (denoising runs the expert only)
    assert torch.equal(latents[:, 2], seen[0][:, slots])
    mean = mean_text_latents(policy, [frames(2, seed=1), frames(3, seed=2)])  # a base task's latent
    both = torch.cat([policy.capture_text_latents(frames(2, seed=1)), policy.capture_text_latents(frames(3, seed=2))])
    assert torch.allclose(mean, both.mean(0), atol=1e-6)


@pytest.mark.parametrize("kind", ["pi05", "pi0"])
def test_steering_changes_the_hidden_states_exactly_by_the_schedule(policies, kind):
    policy = policies[kind]
    batch = frames(2)
    g = torch.Generator().manual_seed(0)
    t_a, t_b = (torch.randn(policy.n_layers, policy.text_len, 64, generator=g) for _ in range(2))
    steering = TextSteering(t_a, t_b, lam=3)
    deltas = steering.deltas(1)  # α = 1/4: layers 1.. get (1 − 2α)(T_A − T_B)
    assert sorted(deltas) == [1, 2] and torch.equal(deltas[1], 0.5 * (t_a[1] - t_b[1]))
    inputs, unsteered_inputs = {}, {}

    def keep(l, into=inputs):
        return lambda _m, args: into.__setitem__(l, args[0].clone())

    handle = policy.layers[1].register_forward_pre_hook(keep(1, unsteered_inputs))
    try:
        plain = policy.capture_text_latents(batch)
    finally:
        handle.remove()

    with policy.steer(deltas):
        handles = [policy.layers[l].register_forward_pre_hook(keep(l)) for l in range(policy.n_layers)]
        try:
            steered = policy.capture_text_latents(batch)
        finally:
            for h in handles:
                h.remove()
    assert torch.equal(steered[:, 0], plain[:, 0])
    assert torch.equal(steered[:, 1], plain[:, 1] + deltas[1])
    _, slots = language_slots(policy, batch)
    outside = torch.ones(inputs[1].shape[1], dtype=torch.bool)
    outside[slots] = False
    assert torch.equal(inputs[1][:, slots], plain[:, 1] + deltas[1])
    assert torch.equal(inputs[1][:, outside], unsteered_inputs[1][:, outside])  # image tokens untouched
    assert not torch.equal(steered[:, 2], plain[:, 2] + deltas[2])  # layer 2 also sees layer 1's change

    def by_hand(delta):  # the formula, hooked by hand at the language positions
        def hook(_m, args):
            x = args[0].clone()
            x[:, slots] = x[:, slots] + delta
            return (x, *args[1:])
        return hook

    torch.manual_seed(0)
    unsteered = policy.predict_chunk(batch)
    handles = [policy.layers[l].register_forward_pre_hook(by_hand(d)) for l, d in deltas.items()]
    try:
        torch.manual_seed(0)
        expected = policy.predict_chunk(batch)
    finally:
        for h in handles:
            h.remove()
    with policy.steer(deltas):
        torch.manual_seed(0)
        actions = policy.predict_chunk(batch)
    assert np.array_equal(actions, expected) and not np.array_equal(actions, unsteered)
    with policy.steer({1: t_b[1]}, mode="replace"):
        assert torch.equal(policy.capture_text_latents(batch)[:, 1], t_b[1].expand(2, -1, -1))
    with pytest.raises(ValueError, match="out of range"):
        with policy.steer({3: t_a[0]}):
            pass


def test_text_len_restricts_the_text_slots_to_the_first_language_tokens(checkpoints, policies):
    short = load_policy(f"lerobot:{checkpoints['pi05']}?text_len=8")
    batch = frames(2)
    assert short.text_len == 8 and short.config.model.max_text_len == 8
    assert torch.equal(short.capture_text_latents(batch), policies["pi05"].capture_text_latents(batch)[:, :, :8])


def test_a_checkpoint_whose_inputs_the_environment_cannot_give_is_refused_by_name(tmp_path):
    extra = write_tiny_checkpoint(tmp_path / "extra", "pi05", texts=TEXTS,
                                  extra_input_features={"observation.environment_state": ("STATE", (12,))})
    with pytest.raises(ValueError, match=r"needs input feature\(s\) observation.environment_state \(STATE \[12\]\)"):
        load_policy(f"lerobot:{extra}")
    wrist = write_tiny_checkpoint(tmp_path / "wrist", "pi05", texts=TEXTS,
                                  cameras=("observation.images.image", "observation.images.wrist_image"))
    with pytest.raises(ValueError, match=r"observation.images.wrist_image \(VISUAL \[3, 64, 64\]\).*--rename_map"):
        load_policy(wrist)
    renamed = load_policy(f"lerobot:{wrist}?rename=observation.images.image2:observation.images.wrist_image")
    assert renamed.predict_chunk(frames(1)).shape == (1, 4, 7)
    with pytest.raises(ValueError, match="tokenizer_max_length=48: it would be truncated"):
        renamed.featurizer.text.check(" ".join([TASK_A] * 8))


def test_the_adapter_hands_the_policy_exactly_what_lerobots_libero_env_would(checkpoints, policies):
    """The silent-0 % guard. One simulator state of a real libero_goal task; LeRobot's path is lerobot-eval's:
    lerobot.envs.libero.LiberoEnv._format_raw_obs (its camera mapping) -> preprocess_observation (as the vector
    env batches it) -> LiberoProcessorStep (flip, 8-d state) -> the checkpoint's preprocessor built as
    lerobot_eval.py builds it. Ours: PolicyController.frame_batch (and the recorder's frame, as latents read
    it) -> LeRobotVlaPolicy.policy_inputs. LeRobot's env wraps our simulator (its `_env`), so both read one
    render (our stock profile is the OffScreenRenderEnv's renderer: a ControlEnv with cameras)."""
    from libero.libero import benchmark
    from lerobot.envs.configs import LiberoEnv as LiberoEnvConfig
    from lerobot.envs.libero import LiberoEnv as LeRobotLiberoEnv
    from lerobot.envs.utils import preprocess_observation
    from lerobot.policies.factory import make_pre_post_processors

    from actvla.policy.controller import PolicyController
    from actvla.recording.features import frame_from_obs, scene_instances
    from actvla.sim.env import LiberoEnv
    from actvla.sim.suites import load_suite
    from schemas.recording import RecordingConfig

    policy = policies["pi05"]
    size = policy.config.model.image_size
    env = LiberoEnv(load_suite("libero_goal").task(TASK_A), render=True, image_size=size, render_profile="stock")
    try:
        obs, _ = env.reset(seed=3)
        for _ in range(3):
            obs = env.step(np.array([0.3, 0.0, -0.2, 0.0, 0.0, 0.1, 1.0])).obs
        suite = benchmark.get_benchmark_dict()["libero_goal"]()
        theirs_env = LeRobotLiberoEnv(suite, [t.language for t in suite.tasks].index(TASK_A), "libero_goal",
                                      obs_type="pixels_agent_pos", observation_width=size, observation_height=size,
                                      init_states=False)
        theirs_env._env = env._env
        raw = env.inner._get_observations(force_update=True)
        formatted = theirs_env._format_raw_obs(raw)
        vector = {"pixels": {k: v[None] for k, v in formatted["pixels"].items()},
                  "robot_state": {g: {k: np.asarray(v)[None] for k, v in d.items()}
                                  for g, d in formatted["robot_state"].items()}}
        observation = preprocess_observation(vector)
        observation["task"] = [TASK_A]
        env_preprocessor, _ = LiberoEnvConfig().get_env_processors()
        cfg = policy.lerobot.config
        preprocessor, _ = make_pre_post_processors(cfg, pretrained_path=str(checkpoints["pi05"]), preprocessor_overrides={
            "device_processor": {"device": str(cfg.device)}, "rename_observations_processor": {"rename_map": {}}})
        theirs = preprocessor(env_preprocessor(observation))

        controller = PolicyController(policy, TASK_A)
        controller.reset(env, raw)
        recorded = frame_from_obs(env, raw, np.zeros(7), TASK_A, scene_instances(env.task), RecordingConfig(image_size=size))
        cached = {k: np.asarray(v)[None] for k, v in recorded.items() if k.startswith("observation.")}
        for ours in (policy.policy_inputs(controller.frame_batch(raw)), policy.policy_inputs({**cached, "task": TASK_A})):
            keys = [k for k, v in theirs.items() if isinstance(v, torch.Tensor)]
            assert sorted(keys) == sorted(["observation.images.image", "observation.images.image2", "observation.state",
                                           "observation.language.tokens", "observation.language.attention_mask"])
            for key in keys:
                assert torch.equal(ours[key], theirs[key]), key
            assert ours["task"] == theirs["task"]
        image = theirs["observation.images.image"]
        assert image.shape == (1, 3, size, size) and not torch.equal(image, image.flip(2, 3))  # the flip is seen
    finally:
        env.close()


def test_a_lerobot_spec_runs_the_latents_and_a_steered_synthesis_on_a_composed_task(checkpoints, tmp_path):
    """Real LIBERO: camera originals at the checkpoint's image size, the π0.5 checkpoint's latents of both base
    tasks through `extract_latents`, tli-steered attempts of the composed task through `synthesize` (2 lockstep
    envs, one batched forward per query); privileged strategies are refused for it."""
    from actvla.latents import extract_latents
    from actvla.manifest.db import open_manifest
    from actvla.originals import run_originals
    from actvla.synthesis import synthesize
    from schemas.compose import TaskRef
    from schemas.config import OriginalsConfig
    from schemas.recording import RecordingConfig
    from schemas.steering import RelabelParams, TliParams
    from schemas.synthesis import LatentConfig, SynthesisConfig
    from test_synthesis import add_composition

    ws = tmp_path / "ws"
    os.environ.setdefault("HF_DATASETS_CACHE", str(tmp_path / ".hf-cache"))
    spec = f"lerobot:{checkpoints['pi05']}?text_len=16"
    cameras = RecordingConfig(image_size=64)
    run_originals(OriginalsConfig(workspace=ws, suite="libero_goal", tasks=(TASK_A, TASK_B), episodes=1,
                                  recording=cameras), progress=False)
    refs = [TaskRef(suite="libero_goal", instruction=t) for t in (TASK_A, TASK_B)]
    latents = extract_latents(ws, Path(spec), refs, LatentConfig(frames_per_episode=4))
    record = read_record(spec)
    assert [(x.n_layers, x.text_len, x.d_model, x.checkpoint_sha256) for x in latents] == [(3, 16, 64, record.sha256)] * 2
    add_composition(ws, "lerobot_ood", lam=4)
    cfg = SynthesisConfig(strategies=(TliParams(lam=4),), max_attempts=2, step_budget=6, target_per_composition=1,
                          workers=1, envs_per_worker=2, recording=cameras)
    report = synthesize(ws, Path(spec), ["lerobot_ood"], cfg, progress=False)
    (outcome,) = report.compositions
    assert report.checkpoint_sha256 == record.sha256 and outcome.attempts == 2
    with open_manifest(ws, read_only=True) as manifest:
        rows = manifest.fetchall("""SELECT s.steering, e.verdict FROM synthetic_episodes s JOIN episodes e
                                    USING (episode_uid)""")
    assert rows == [("policy:add:scale=1:layers=1..", "over_budget")] * 2
    with pytest.raises(ValueError, match="relabel rewrites object poses or identities"):
        synthesize(ws, Path(spec), ["lerobot_ood"], cfg.model_copy(update={"strategies": (RelabelParams(),)}),
                   progress=False)


def test_rollouts_of_a_lerobot_checkpoint_render_both_cameras_at_its_size_with_the_stock_renderer(policies):
    """It was trained on LIBERO's own renders; the fast profile's look differs (docs/benchmarks.md)."""
    from actvla.policy.controller import env_options

    for policy in policies.values():
        assert env_options(policy) == {"render": True, "image_size": policy.config.model.image_size,
                                       "render_profile": "stock"}
