"""LeRobot's π0 / π0.5 / SmolVLA as our Policy (actvla.policy.lerobot_vla), offline: the real LeRobot classes,
processors and from_pretrained on tiny randomly initialised checkpoints written here (tiny.py), with a local tokenizer
(π0/π0.5) or a local SmolVLM directory (SmolVLA)."""
from __future__ import annotations

import json
import math
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from actvla.policy.checkpoint import load_policy, read_record
from actvla.policy.hooks import pre_hooks
from actvla.policy.lerobot_vla import checkpoint_sha256, parse_spec
from actvla.policy.lerobot_vla.tiny import write_tiny_checkpoint
from actvla.policy.steering import TextSteering, mean_text_latents

os.environ.setdefault("HF_HUB_OFFLINE", "1")
TASK_A = "put the cream cheese in the bowl"
TASK_B = "put the bowl on the plate"
OOD_TASK = "put the cream cheese on the plate"
TEXTS = (TASK_A, TASK_B, OOD_TASK)
KINDS = ("pi05", "pi0", "smolvla")


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("lerobot-ckpts")
    return {kind: write_tiny_checkpoint(root / kind, kind, texts=TEXTS) for kind in KINDS}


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
    """By hand: the prefix embeddings LeRobot's model builds, and where its language tokens sit in it (π0/π0.5: last;
    SmolVLA: after the image tokens of every camera, before the one state token)."""
    inputs = policy.policy_inputs(batch)
    tokens, mask = inputs["observation.language.tokens"], inputs["observation.language.attention_mask"]
    model = policy.lerobot.model
    if policy.policy_type == "smolvla":
        images, masks = policy.lerobot.prepare_images(inputs)
        embs, _, _ = model.embed_prefix(images, masks, tokens, mask, state=policy.lerobot.prepare_state(inputs))
        start = sum(model.vlm_with_expert.embed_image(image).shape[1] for image in images)
        language = model.vlm_with_expert.embed_language_tokens(tokens) * math.sqrt(embs.shape[-1])
        assert torch.equal(embs[:, start:start + tokens.shape[1]], language)
        assert embs.shape[1] == start + tokens.shape[1] + 1  # then the state token
    else:
        images, masks = policy.lerobot._preprocess_images(inputs)
        embs, _, _ = model.embed_prefix(images, masks, tokens, mask)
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



def test_loading_a_checkpoint_in_a_command_keeps_lerobots_loading_chatter_off_the_console(checkpoints, tmp_path,
                                                                                           capfd):
    """LeRobot's π0.5 prints its loading steps and logs warnings about every checkpoint on the root logger: inside
    an entry point's console they go to the log file, the console stays clean."""
    from actvla.console import console

    with console(tmp_path, "evaluate"):
        policy = load_policy(f"lerobot:{checkpoints['pi05']}")
        policy.predict_chunk(frames(1))
    out, err = capfd.readouterr()
    assert "Loading model from" not in out + err and "Vision embedding key" not in out + err, out + err
    logged = (tmp_path / "logs" / "evaluate.log").read_text()
    assert "Loading model from" in logged and "Vision embedding key might need handling" in logged

@pytest.mark.parametrize("kind", KINDS)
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
    assert TASK_B in batch["task"][1] and (kind != "pi05") == batch["task"][0].endswith("\n")


@pytest.mark.parametrize("kind", KINDS)
def test_capture_returns_the_residual_stream_per_layer_at_the_language_token_positions(policies, kind):
    policy = policies[kind]
    batch = frames(2, task=[TASK_A, TASK_B])
    latents = policy.capture_text_latents(batch)
    assert latents.shape == (2, policy.n_layers, policy.text_len, policy.config.model.d_model) == (2, 3, 48, 64)
    embs, slots = language_slots(policy, batch)
    assert torch.equal(latents[:, 0], embs[:, slots].float())  # layer 0's input there: the token embeddings
    seen = []
    handle = policy.blocks[2].register_forward_pre_hook(lambda _m, args: seen.append(args[0].clone()))
    try:
        torch.manual_seed(0)
        policy.predict_chunk(batch)
    finally:
        handle.remove()
    assert len(seen) == 1  # the hooked blocks run once per query: the prefix pass (denoising runs the expert only)
    assert torch.equal(latents[:, 2], seen[0][:, slots])
    mean = mean_text_latents(policy, [frames(2, seed=1), frames(3, seed=2)])  # a base task's latent
    both = torch.cat([policy.capture_text_latents(frames(2, seed=1)), policy.capture_text_latents(frames(3, seed=2))])
    assert torch.allclose(mean, both.mean(0), atol=1e-6)


@pytest.mark.parametrize("kind", KINDS)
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

    handle = policy.blocks[1].register_forward_pre_hook(keep(1, unsteered_inputs))
    try:
        plain = policy.capture_text_latents(batch)
    finally:
        handle.remove()

    with policy.steer(deltas):
        handles = [policy.blocks[l].register_forward_pre_hook(keep(l)) for l in range(policy.n_layers)]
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
            if kind == "smolvla":  # into the norm's input itself: the layer adds that tensor back as its residual
                args[0][:, slots] += delta
                return None
            x = args[0].clone()
            x[:, slots] = x[:, slots] + delta
            return (x, *args[1:])
        return hook

    torch.manual_seed(0)
    unsteered = policy.predict_chunk(batch)
    handles = [policy.blocks[l].register_forward_pre_hook(by_hand(d)) for l, d in deltas.items()]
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


def test_smolvla_steering_reaches_the_residual_its_decoder_layer_adds_back(policies):
    """SmolVLM's decoder layers are never called as modules (SmolVLMWithExpertModel.forward calls their parts), so the
    hook sits on each layer's input_layernorm and steers in place. Layer 1's output (layer 2's input) is then what
    layer 1 computes from h + δ through the norm (Q, K, V) *and* the residual: here lerobot's attention half
    (forward_attn_layer) and the residual and MLP half by hand, on the steered input. A hook that hands the norm a
    steered copy instead (the residual kept unsteered) gives another output: the in-place write is what reaches the
    residual."""
    from lerobot.policies.common.vla_utils import make_att_2d_masks

    policy = policies["smolvla"]
    assert policy.lerobot.config.attention_mode == "cross_attn"  # denoising: layers 0, 2 self-, layer 1 cross-attention
    batch = frames(2)
    delta = torch.randn(policy.text_len, policy.d_model, generator=torch.Generator().manual_seed(1))
    seen: dict = {}

    def keep(name):
        return lambda _m, args: seen.__setitem__(name, args[0].clone())

    with pre_hooks([(policy.blocks[1], keep("plain")), (policy.blocks[2], keep("plain next"))]):
        plain = policy.capture_text_latents(batch)
    with policy.steer({1: delta}), pre_hooks([(policy.blocks[1], keep("in")), (policy.blocks[2], keep("next"))]):
        policy.capture_text_latents(batch)
    _, slots = language_slots(policy, batch)
    assert torch.equal(seen["in"][:, slots], plain[:, 1] + delta)

    inputs = policy.policy_inputs(batch)
    model, vlm = policy.lerobot.model, policy.lerobot.model.vlm_with_expert
    images, masks = policy.lerobot.prepare_images(inputs)
    _, pad, att = model.embed_prefix(images, masks, inputs["observation.language.tokens"],
                                     inputs["observation.language.attention_mask"],
                                     state=policy.lerobot.prepare_state(inputs))
    layers = vlm.get_vlm_model().text_model.layers
    x = seen["in"]
    (attention,), _ = vlm.forward_attn_layer([layers, [None] * len(layers)], [x, None], 1, torch.cumsum(pad, 1) - 1,
                                             make_att_2d_masks(pad, att), 2, vlm.config.text_config.head_dim,
                                             use_cache=False)
    residual = layers[1].self_attn.o_proj(attention) + x
    assert torch.equal(layers[1].mlp(layers[1].post_attention_layernorm(residual)) + residual, seen["next"])
    assert not torch.allclose(seen["next"], seen["plain next"])

    def norm_only(_m, args):
        x = args[0].clone()
        x[:, slots] += delta
        return (x,)

    with pre_hooks([(policy.blocks[1], norm_only), (policy.blocks[2], keep("norm only next"))]):
        policy.capture_text_latents(batch)
    assert not torch.allclose(seen["norm only next"], seen["next"])


def test_smolvla_with_load_vlm_weights_is_built_as_lerobot_builds_it_without_the_vlms_weights(tmp_path):
    """A checkpoint fine-tuned from smolvla_base says load_vlm_weights=true: LeRobot loads the VLM's pretrained weights
    (here: saved in the tiny VLM directory) in bfloat16, then model.safetensors overwrites them. The adapter builds the
    VLM from its config alone and gets the same model: every parameter and buffer of the same dtype and value, the same
    actions; steering casts the float32 delta to the bfloat16 residual."""
    from lerobot.policies.factory import get_policy_class

    directory = write_tiny_checkpoint(tmp_path / "svla", "smolvla", texts=TEXTS, vlm_weights=True)
    assert json.loads((directory / "config.json").read_text())["load_vlm_weights"] is True
    ours = load_policy(f"lerobot:{directory}")
    theirs = get_policy_class("smolvla").from_pretrained(str(directory), local_files_only=True)
    mine, lerobots = ours.lerobot.state_dict(keep_vars=True), theirs.state_dict(keep_vars=True)
    mine |= dict(ours.lerobot.named_buffers())
    lerobots |= dict(theirs.named_buffers())
    assert mine.keys() == lerobots.keys()
    assert all(mine[k].dtype == lerobots[k].dtype and torch.equal(mine[k], lerobots[k]) for k in mine)
    assert ours.blocks[1].weight.dtype == torch.bfloat16
    inputs = ours.policy_inputs(frames(2))
    torch.manual_seed(0)
    expected = theirs.predict_action_chunk(inputs)
    torch.manual_seed(0)
    assert torch.equal(ours.lerobot.predict_action_chunk(inputs), expected)
    delta = torch.full((ours.text_len, ours.d_model), 0.5)
    plain = ours.capture_text_latents(frames(2))
    with ours.steer({1: delta}):
        steered = ours.capture_text_latents(frames(2))
    assert torch.equal(steered[:, 1], (plain[:, 1].bfloat16() + delta.bfloat16()).float())


def test_the_adapter_refuses_other_lerobot_types_and_options_a_type_has_not(checkpoints, tmp_path):
    from lerobot.policies.factory import make_policy_config

    act = tmp_path / "act"
    act.mkdir()
    make_policy_config("act")._save_pretrained(act)
    for name in ("model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
        (act / name).write_text("{}")
    with pytest.raises(ValueError, match=r"a LeRobot 'act' checkpoint; the adapter runs pi05, pi0, smolvla"):
        load_policy(f"lerobot:{act}")
    with pytest.raises(ValueError, match="SmolVLA's config has no dtype"):
        load_policy(f"lerobot:{checkpoints['smolvla']}?dtype=bfloat16")
    with pytest.raises(ValueError, match="the vlm option names SmolVLA's VLM directory; a pi05 checkpoint has none"):
        load_policy(f"lerobot:{checkpoints['pi05']}?vlm=/nowhere")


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


def lerobot_eval_and_ours(policy, checkpoint: Path) -> tuple[dict, list[dict]]:
    """One simulator state of a real libero_goal task as lerobot-eval hands it to `policy`, and as the adapter does.
    LeRobot's path is lerobot-eval's: lerobot.envs.libero.LiberoEnv._format_raw_obs (its camera mapping) ->
    preprocess_observation (as the vector env batches it) -> LiberoProcessorStep (flip, 8-d state) -> the checkpoint's
    preprocessor built as lerobot_eval.py builds it. Ours: PolicyController.frame_batch (and the recorder's frame, as
    latents read it) -> LeRobotVlaPolicy.policy_inputs. LeRobot's env wraps our simulator (its `_env`), so both read
    one render (our stock profile is the OffScreenRenderEnv's renderer: a ControlEnv with cameras)."""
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
        preprocessor, _ = make_pre_post_processors(cfg, pretrained_path=str(checkpoint), preprocessor_overrides={
            "device_processor": {"device": str(cfg.device)}, "rename_observations_processor": {"rename_map": {}}})
        theirs = preprocessor(env_preprocessor(observation))

        controller = PolicyController(policy, TASK_A)
        controller.reset(env, raw)
        recorded = frame_from_obs(env, raw, np.zeros(7), TASK_A, scene_instances(env.task), RecordingConfig(image_size=size))
        cached = {k: np.asarray(v)[None] for k, v in recorded.items() if k.startswith("observation.")}
        ours = [policy.policy_inputs(controller.frame_batch(raw)), policy.policy_inputs({**cached, "task": TASK_A})]
    finally:
        env.close()
    image = theirs["observation.images.image"]
    assert image.shape == (1, 3, size, size) and not torch.equal(image, image.flip(2, 3))  # the flip is seen
    keys = [k for k, v in theirs.items() if isinstance(v, torch.Tensor)]
    assert sorted(keys) == sorted(["observation.images.image", "observation.images.image2", "observation.state",
                                   "observation.language.tokens", "observation.language.attention_mask"])
    return theirs, ours


def test_the_adapter_hands_the_policy_exactly_what_lerobots_libero_env_would(checkpoints, policies):
    """The silent-0 % guard (π0.5): images, state, tokens, mask and prompt bitwise lerobot-eval's."""
    theirs, ours = lerobot_eval_and_ours(policies["pi05"], checkpoints["pi05"])
    for inputs in ours:
        for key, value in theirs.items():
            if isinstance(value, torch.Tensor):
                assert torch.equal(inputs[key], value), key
        assert inputs["task"] == theirs["task"]


def test_smolvla_gets_lerobots_libero_observation_and_its_prompt_padded_to_the_text_slots(checkpoints, policies):
    """SmolVLA: images and prompt bitwise lerobot-eval's, the normalised state to float32 rounding (our frames compute
    the axis-angle in float64, LiberoProcessorStep in float32: 1 ulp apart here; π0.5's quantile normalisation happens
    to round it away). Its saved preprocessor pads the tokens to the batch's longest prompt; the adapter pads them to
    tokenizer_max_length (fixed text slots): the same tokens, then padding that no token attends to, so the actions
    are lerobot-eval's up to float rounding."""
    policy = policies["smolvla"]
    theirs, ours = lerobot_eval_and_ours(policy, checkpoints["smolvla"])
    tokens, mask = theirs["observation.language.tokens"], theirs["observation.language.attention_mask"]
    n = tokens.shape[1]
    assert mask.all() and n < policy.language_len  # lerobot-eval's: this prompt's own length
    for inputs in ours:
        for key in ("observation.images.image", "observation.images.image2"):
            assert torch.equal(inputs[key], theirs[key]), key
        assert torch.allclose(inputs["observation.state"], theirs["observation.state"], atol=1e-7, rtol=0)
        assert inputs["task"] == theirs["task"] == [f"{TASK_A}\n"]
        assert inputs["observation.language.tokens"].shape == (1, policy.language_len)
        assert torch.equal(inputs["observation.language.tokens"][:, :n], tokens)
        assert torch.equal(inputs["observation.language.attention_mask"][:, :n], mask)
        assert not inputs["observation.language.attention_mask"][:, n:].any()
        torch.manual_seed(0)
        expected = policy.lerobot.predict_action_chunk(theirs)
        torch.manual_seed(0)
        actions = policy.lerobot.predict_action_chunk(inputs)
        assert torch.allclose(actions, expected, atol=1e-5, rtol=0)


def write_train_config(checkpoint: Path, dataset_root: Path, **fields) -> Path:
    """What lerobot-train saves beside a checkpoint it trained (its TrainPipelineConfig, by LeRobot's own writer),
    as if `checkpoint` had been trained on `dataset_root` with `fields` (steps, batch_size, rename_map, ...)."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    policy = PreTrainedConfig.from_pretrained(str(checkpoint))
    TrainPipelineConfig(dataset=DatasetConfig(repo_id="someone/libero_goal", root=str(dataset_root)), policy=policy,
                        **fields)._save_pretrained(Path(checkpoint))
    return Path(checkpoint) / "train_config.json"


def test_the_recording_of_a_lerobot_checkpoint_is_the_format_of_its_training_data(checkpoints, policies, tmp_path):
    """Cameras it reads under its training data's names (input names, mapped back through the train config's
    rename_map), its input image size, that dataset's fps label, the stock renderer; an explicit other recording
    is refused."""
    from lerobot.datasets import LeRobotDataset

    from actvla.policy.lerobot_vla.recording import lerobot_recording, recording_for
    from actvla.recording.features import dataset_features
    from schemas.recording import RecordingConfig
    from schemas.synthesis import SynthesisConfig

    plain = lerobot_recording(parse_spec(checkpoints["pi05"]))  # no train config: the checkpoint's own input names
    inputs = policies["pi05"].inputs  # derived from the files alone, it agrees with the loaded adapter
    assert (plain.image_size, plain.render_profile) == (inputs.image_size, inputs.render_profile)
    assert plain == RecordingConfig(image_size=64, render_profile="stock", storage="video", fps=20,
                                    camera_keys=("observation.images.image", "observation.images.image2"))
    assert [k for k, v in dataset_features((), plain).items() if v["dtype"] == "video"] == [
        "observation.images.image", "observation.images.image2"]

    data = LeRobotDataset.create("someone/front", fps=10, root=tmp_path / "front", robot_type="panda", features={
        "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None}}, use_videos=False)
    for _ in range(2):
        data.add_frame({"observation.state": np.zeros(8, np.float32), "action": np.zeros(7, np.float32), "task": TASK_A})
    data.save_episode()
    data.finalize()
    front = write_tiny_checkpoint(tmp_path / "front-ck", "pi05", texts=TEXTS, image_size=96,
                                  cameras=("observation.images.image",))
    write_train_config(front, tmp_path / "front", rename_map={"observation.images.front": "observation.images.image"})
    derived = lerobot_recording(parse_spec(f"lerobot:{front}"))
    assert (derived.cameras, derived.camera_keys, derived.image_size, derived.fps) == (
        ("agentview",), ("observation.images.front",), 96, 10)

    spec = f"lerobot:{checkpoints['pi05']}?device=cpu"
    assert recording_for(spec, SynthesisConfig()).recording == plain  # unset: derived
    assert recording_for(spec, SynthesisConfig(recording=plain)).recording == plain  # set to the same: kept
    with pytest.raises(ValueError, match=r"render_profile='fast' \(needs 'stock'\).*camera_keys=\(\) \(needs .*image2.*"
                                         r"Leave SynthesisConfig.recording unset"):
        recording_for(spec, SynthesisConfig(recording=RecordingConfig(image_size=64)))
    no_cameras = SynthesisConfig(recording=RecordingConfig(image_size=64))
    assert recording_for(tmp_path, no_cameras) is no_cameras  # not a LeRobot checkpoint: unchanged


def test_a_dataset_reopens_only_at_its_fps_and_retraining_overrides_are_checked_on_the_command_line(tmp_path, capsys):
    from actvla.cli import main
    from actvla.manifest.db import open_manifest
    from actvla.recording.writer import DatasetMismatch, EpisodeWriter
    from schemas.episode import EpisodeAttempt
    from schemas.recording import STATE_ONLY

    frame = {"observation.state": np.zeros(8, np.float32), "observation.joint_pos": np.zeros(7, np.float32),
             "observation.objects": np.zeros(7, np.float32), "action": np.zeros(7, np.float32), "task": TASK_A}
    attempt = EpisodeAttempt(episode_uid="e0", suite="libero_goal", task=TASK_A, origin="scripted", seed=0,
                             init_state_id=0, success=True, steps=2, step_budget=10, verdict="accepted", reason="",
                             code_version="test", run_id="r")
    with open_manifest(tmp_path) as m:
        with EpisodeWriter(tmp_path, "libero_goal", "scripted", ("plate_1",), m, STATE_ONLY) as writer:
            writer.write_episode(attempt, [frame, frame])
        with pytest.raises(DatasetMismatch, match="recorded at 20 fps, this writer records 10"):
            EpisodeWriter(tmp_path, "libero_goal", "scripted", ("plate_1",), m, STATE_ONLY.model_copy(update={"fps": 10}))
    for setting, message in (("steps", "give KEY=VALUE"), ("output_dir=/x", "set by the retraining itself")):
        assert main(["--workspace", str(tmp_path), "iterate", "--ood-suite", "libero_goal_ood", "--checkpoint",
                     str(tmp_path), "--lerobot-train", setting]) == 2
        assert message in capsys.readouterr().err


@pytest.fixture(scope="module")
def factory(tmp_path_factory):
    """A workspace around a tiny π0.5 checkpoint 'trained' (its train_config.json) on the workspace's camera originals
    (64², stock, the checkpoint's format; its wrist camera renamed observation.images.wrist_image ->
    observation.images.image2 by the train config), its latents of both base tasks and a composition of them."""
    from actvla.latents import extract_latents
    from actvla.originals import run_originals
    from schemas.compose import TaskRef
    from schemas.config import OriginalsConfig
    from schemas.recording import RecordingConfig
    from schemas.synthesis import LatentConfig
    from test_synthesis import add_composition

    root = tmp_path_factory.mktemp("lerobot-factory")
    os.environ.setdefault("HF_DATASETS_CACHE", str(root / ".hf-cache"))
    ws = root / "ws"
    run_originals(OriginalsConfig(workspace=ws, suite="libero_goal", tasks=(TASK_A, TASK_B), episodes=1,
                                  recording=RecordingConfig(image_size=64, render_profile="stock")), progress=False)
    checkpoint = write_tiny_checkpoint(root / "pi05", "pi05", texts=TEXTS)
    write_train_config(checkpoint, ws / "datasets" / "libero_goal" / "scripted", steps=30_000, batch_size=32, seed=7,
                       num_workers=4, rename_map={"observation.images.wrist_image": "observation.images.image2"})
    spec = f"lerobot:{checkpoint}?text_len=16"
    refs = [TaskRef(suite="libero_goal", instruction=t) for t in (TASK_A, TASK_B)]
    latents = extract_latents(ws, Path(spec), refs, LatentConfig(frames_per_episode=4))
    assert [(x.n_layers, x.text_len, x.d_model) for x in latents] == [(3, 16, 64)] * 2
    add_composition(ws, "lerobot_ood", lam=4)
    return ws, spec


def test_a_lerobot_spec_steers_a_synthesis_on_a_composed_task_and_refuses_a_recording_it_was_not_trained_on(factory):
    """tli-steered attempts of the composed task through `synthesize` (2 lockstep envs, one batched forward per
    query); privileged strategies and a recording other than its training data's are refused before any rollout."""
    from actvla.manifest.db import open_manifest
    from actvla.synthesis import synthesize
    from schemas.recording import RecordingConfig
    from schemas.steering import RelabelParams, TliParams
    from schemas.synthesis import SynthesisConfig

    ws, spec = factory
    cfg = SynthesisConfig(strategies=(TliParams(lam=4),), max_attempts=2, step_budget=6, target_per_composition=1,
                          workers=1, envs_per_worker=2)
    with pytest.raises(ValueError, match=r"sets another recording: image_size=128 \(needs 64\), render_profile='fast'"):
        synthesize(ws, Path(spec), ["lerobot_ood"], cfg.model_copy(update={"recording": RecordingConfig()}),
                   progress=False)
    with pytest.raises(ValueError, match="relabel rewrites object poses or identities"):
        synthesize(ws, Path(spec), ["lerobot_ood"], cfg.model_copy(update={"strategies": (RelabelParams(),)}),
                   progress=False)
    report = synthesize(ws, Path(spec), ["lerobot_ood"], cfg, progress=False)
    (outcome,) = report.compositions
    assert report.checkpoint_sha256 == read_record(spec).sha256 and outcome.attempts == 2
    with open_manifest(ws, read_only=True) as manifest:
        rows = manifest.fetchall("""SELECT s.steering, e.verdict FROM synthetic_episodes s JOIN episodes e
                                    USING (episode_uid) WHERE s.steering LIKE 'policy:%'""")
    assert rows == [("policy:add:scale=1:layers=1..", "over_budget")] * 2


def test_a_smolvla_spec_gives_latents_and_steers_a_synthesis_on_a_composed_task(factory):
    """The factory's camera originals, a tiny SmolVLA: latents of both base tasks (its text width, 3 layers, 16 slots),
    then tli-steered attempts of their composition through `synthesize` (2 lockstep envs); relabel is refused."""
    from actvla.latents import extract_latents
    from actvla.manifest.db import open_manifest
    from actvla.synthesis import synthesize
    from schemas.compose import TaskRef
    from schemas.steering import RelabelParams, TliParams
    from schemas.synthesis import LatentConfig, SynthesisConfig
    from test_synthesis import add_composition

    ws, _ = factory
    spec = f"lerobot:{write_tiny_checkpoint(ws.parent / 'smolvla', 'smolvla', texts=TEXTS)}?text_len=16"
    refs = [TaskRef(suite="libero_goal", instruction=t) for t in (TASK_A, TASK_B)]
    latents = extract_latents(ws, Path(spec), refs, LatentConfig(frames_per_episode=4))
    assert [(x.n_layers, x.text_len, x.d_model) for x in latents] == [(3, 16, 64)] * 2
    add_composition(ws, "smolvla_ood", lam=4)
    cfg = SynthesisConfig(strategies=(TliParams(lam=4),), max_attempts=2, step_budget=6, target_per_composition=1,
                          workers=1, envs_per_worker=2)
    with pytest.raises(ValueError, match="relabel rewrites object poses or identities"):
        synthesize(ws, Path(spec), ["smolvla_ood"], cfg.model_copy(update={"strategies": (RelabelParams(),)}),
                   progress=False)
    report = synthesize(ws, Path(spec), ["smolvla_ood"], cfg, progress=False)
    (outcome,) = report.compositions
    assert report.checkpoint_sha256 == read_record(spec).sha256 and outcome.attempts == 2
    with open_manifest(ws, read_only=True) as manifest:
        rows = manifest.fetchall("""SELECT s.steering, e.verdict FROM synthetic_episodes s JOIN episodes e
                                    USING (episode_uid) WHERE s.ood_suite = 'smolvla_ood'""")
    assert rows == [("policy:add:scale=1:layers=1..", "over_budget")] * 2


def test_the_synthesis_flow_derives_a_lerobot_checkpoints_recording_before_it_plans(factory, prefect_harness):
    """The flow's stage leaves `recording` unset: its planning (the originals check, the progress) and the shards
    both take the checkpoint's format, as `synthesize` does, instead of refusing originals of another size."""
    from flows.synthesize import synthesize_flow
    from schemas.runner import RunnerConfig
    from schemas.steering import TliParams
    from schemas.synthesis import SynthesisConfig, SynthesizeStage

    ws, spec = factory
    stage = SynthesizeStage(ood_suites=("lerobot_ood",), config=SynthesisConfig(
        strategies=(TliParams(lam=4),), max_attempts=1, step_budget=4, target_per_composition=1, workers=1,
        envs_per_worker=1))
    (outcome,) = synthesize_flow(ws, stage, Path(spec), RunnerConfig(kind="threads")).compositions
    assert outcome.attempts >= 1


def test_the_pipeline_starts_from_a_lerobot_spec_instead_of_training(factory, prefect_harness):
    """act-pipeline with `policy` (and train null): evaluation, latents and a steered synthesis of the composed task
    all run on the spec's checkpoint, which the manifest names by its hash; train and policy together are refused."""
    from flows.pipeline import act_pipeline
    from actvla.manifest.db import open_manifest
    from schemas.config import EvaluateConfig
    from schemas.pipeline import PipelineConfig
    from schemas.steering import TliParams
    from schemas.synthesis import SynthesisConfig, SynthesizeStage

    ws, spec = factory
    with pytest.raises(ValueError, match="set train to null"):
        PipelineConfig(preset="default", workspace=ws, policy=spec)
    config = PipelineConfig(  # the default preset's synthesis records state-only: the spec's format replaces it
        preset="default", workspace=ws, policy=spec, train=None, retrain=None, originals=(),
        evaluate=EvaluateConfig(suites=("libero_goal",), tasks=(TASK_A,), workers=1, preset={
            "name": "lerobot-pipeline", "seeds": 1, "episodes": 1, "videos_per_suite": 0, "step_budget": 5}),
        synthesize=SynthesizeStage(ood_suites=("lerobot_ood",), config=SynthesisConfig(
            strategies=(TliParams(lam=4),), max_attempts=1, step_budget=4, target_per_composition=1, workers=1,
            envs_per_worker=1)))
    report = act_pipeline(config)
    sha = read_record(spec).sha256
    assert "train" not in report.stages and sha[:12] in report.stages["policy"]
    assert {"evaluate", "latents", "synthesize"} <= set(report.stages)
    with open_manifest(ws, read_only=True) as m:
        assert m.fetchall("SELECT DISTINCT checkpoint_sha256 FROM evaluations") == [(sha,)]
        assert (sha,) in m.fetchall("SELECT DISTINCT checkpoint_sha256 FROM synthetic_episodes")


def test_the_pipeline_from_a_lerobot_spec_retrains_it_with_lerobot_train_and_compares_the_arms(
        factory, prefect_harness, tmp_path):
    """policy + evaluate + synthesize + retrain: the retraining is lerobot-train with the checkpoint's recipe and the
    pipeline's overrides, the retrained spec is evaluated with the same protocol, and `results` takes the given
    checkpoint's seed and the policy's own inputs (camera-only) instead of a train config. On a copy of the
    factory's workspace and checkpoint: the iterate test below retrains the same chain. A random tiny policy
    composes nothing, so the accepted rollout is the scripted driver's (plumbing, as the results say)."""
    from flows.pipeline import act_pipeline
    from schemas.config import EvaluateConfig, TrainConfig
    from schemas.pipeline import PipelineConfig
    from schemas.steering import TliParams
    from schemas.synthesis import SynthesisConfig, SynthesizeStage

    source, factory_spec = factory
    ws = tmp_path / "ws"
    shutil.copytree(source, ws)
    checkpoint = shutil.copytree(parse_spec(factory_spec).directory, tmp_path / "pi05")  # the same sha256
    write_train_config(checkpoint, ws / "datasets" / "libero_goal" / "scripted", steps=30_000, batch_size=32, seed=7,
                       num_workers=4, rename_map={"observation.images.wrist_image": "observation.images.image2"})
    spec = f"lerobot:{checkpoint}?text_len=16"
    base = dict(preset="default", workspace=ws, policy=spec, train=None, originals=())
    with pytest.raises(ValueError, match="retrain is our trainer's recipe, but policy .* is a LeRobot checkpoint"):
        PipelineConfig(**base, retrain=TrainConfig(origins=("scripted", "synthetic")))
    with pytest.raises(ValueError, match=r"lerobot-train's overrides .*\(preset: Extra inputs are not permitted\)"):
        PipelineConfig(**base, retrain={"preset": "default"})
    assert PipelineConfig(**base).retrain.overrides == ()  # the preset's retraining: the checkpoint's own recipe
    config = PipelineConfig(
        **base, retrain={"overrides": [["steps", "2"], ["batch_size", "2"], ["num_workers", "0"]]},
        evaluate=EvaluateConfig(suites=("libero_goal", "lerobot_ood"), tasks=(TASK_A, OOD_TASK), workers=1, preset={
            "name": "lerobot-pipeline", "seeds": 1, "episodes": 1, "videos_per_suite": 0, "step_budget": 5}),
        synthesize=SynthesizeStage(ood_suites=("lerobot_ood",), config=SynthesisConfig(
            driver="scripted", strategies=(TliParams(lam=4),), max_attempts=1, target_per_composition=1, workers=1,
            envs_per_worker=1)))
    report = act_pipeline(config)

    start = read_record(spec)
    results = json.loads((ws / "pipeline" / "results.json").read_text())
    assert results["checkpoints"]["original"] == start.checkpoint_id
    retrained = results["checkpoints"]["synthetic"]
    assert retrained != start.checkpoint_id and retrained in report.stages["retrain"]
    assert (results["training_seed"], results["recipe"], results["start"]["given"]) == (7, None, spec)
    assert not results["privileged"]["policy_privileged"] and "no privileged state" in results["privileged"]["policy"]
    assert "scripted demonstrator" in results["privileged"]["synthesis"]
    assert set(results["arms"]["synthetic"]) == {f"libero_goal: {TASK_A}", f"lerobot_ood: {OOD_TASK}"}
    assert "Arm (a): the given policy" in report.comparison
    trained = {p.resolve() for p in ws.rglob("train_config.json") if p.parent.name == "pretrained_model"}
    (recipe,) = [json.loads(p.read_text()) for p in trained]  # lerobot-train's, in the workspace
    assert (recipe["steps"], recipe["batch_size"], recipe["seed"]) == (2, 2, 7)

    # the retrained checkpoint is the workspace's, and its record names what it was trained on (not the merged copy):
    # the start's 2 originals and the accepted rollout, whose start scenes the held-out rule reads in the manifest
    from actvla.manifest.checkpoints import get_checkpoint
    from actvla.manifest.db import open_manifest
    from actvla.manifest.scenes import training_rows

    (directory,) = {p.parent for p in trained}
    record = read_record(directory)
    assert {(Path(d.root).relative_to(ws).as_posix(), d.episodes) for d in record.datasets} == {
        ("datasets/libero_goal/scripted", (0, 1)), ("datasets/lerobot_ood/synthetic", (0,))}
    (trained_on,) = read_record(spec).datasets  # the start's: its train config's dataset
    assert (Path(trained_on.root), trained_on.episodes) == ((ws / "datasets/libero_goal/scripted").resolve(), (0, 1))
    with open_manifest(ws, read_only=True) as m:
        assert get_checkpoint(m, retrained).sha256 == record.sha256
        assert sorted(r[3] for r in training_rows(m, ws, record)) == ["scripted", "scripted", "synthetic"]


def test_evaluate_refuses_a_lerobot_checkpoint_whose_training_data_starts_from_an_evaluated_scene(tmp_path):
    """A planted overlap: the train config of a tiny π0.5 names a dataset recorded from LIBERO's shipped init
    states, the very scenes the evaluation uses; its record lists that data, and evaluate refuses before any
    rollout (allowed, the report counts the episode)."""
    from actvla.evaluation import evaluate
    from actvla.evaluation.scenes import SceneOverlapError
    from actvla.originals import run_originals
    from schemas.config import OriginalsConfig
    from schemas.evaluation import EvalPreset
    from schemas.recording import RecordingConfig

    ws = tmp_path / "ws"
    run_originals(OriginalsConfig(workspace=ws, suite="libero_goal", tasks=(TASK_A,), episodes=1, placements="shipped",
                                  recording=RecordingConfig(image_size=64, render_profile="stock")), progress=False)
    checkpoint = write_tiny_checkpoint(tmp_path / "pi05", "pi05", texts=TEXTS)
    write_train_config(checkpoint, ws / "datasets" / "libero_goal" / "scripted", steps=10)
    assert [d.episodes for d in read_record(checkpoint).datasets] == [(0,)]
    preset = {"name": "planted", "seeds": 1, "episodes": 1, "videos_per_suite": 0, "step_budget": 2}
    with pytest.raises(SceneOverlapError, match="trained on 1 episodes that start from scenes this evaluation"):
        evaluate(ws, Path(f"lerobot:{checkpoint}"), ["libero_goal"], [TASK_A], EvalPreset(**preset), workers=1,
                 progress=False)
    report = evaluate(ws, Path(f"lerobot:{checkpoint}"), ["libero_goal"], [TASK_A], EvalPreset(**preset), workers=1,
                      progress=False, allow_scene_overlap=True)
    assert report.scene_overlap == 1


def test_iterate_records_in_the_checkpoints_format_and_retrains_it_with_lerobot_train_on_its_data_and_the_rollouts(
        factory, checkpoints, tmp_path):
    """One pass of `synthesize_iterations` from the π0.5 spec. A random tiny policy composes nothing, so the accept
    path is the scripted demonstrator through the same workers (driver='scripted'); its accepted rollout is recorded
    as the checkpoint's training data is (names, shapes, fps; stock renders), then lerobot-train (its own process)
    runs the checkpoint's train_config.json, 2 steps instead of its 30 000, from its weights, on one merged dataset of
    its training data and that rollout; the result loads as a `lerobot:` spec with the start's options and acts."""
    from lerobot.datasets import LeRobotDataset
    from safetensors.torch import load_file

    from actvla.manifest.db import open_manifest
    from actvla.policy.lerobot_vla.training import Source, merge_datasets, recipe_of
    from actvla.sim.env import LiberoEnv
    from actvla.sim.suites import load_suite
    from actvla.synthesis.iterate import synthesize_iterations
    from schemas.lerobot import LeRobotRetrainConfig
    from schemas.steering import TliParams
    from schemas.synthesis import SynthesisConfig

    ws, spec = factory
    start = parse_spec(spec)
    cfg = SynthesisConfig(driver="scripted", strategies=(TliParams(lam=4),), target_per_composition=1, max_attempts=1,
                          workers=1, envs_per_worker=1)
    short = LeRobotRetrainConfig(overrides=(("steps", "2"), ("batch_size", "2"), ("num_workers", "0"), ("log_freq", "1")))
    with pytest.raises(ValueError, match="the train config has no field 'stepz'"):
        synthesize_iterations(ws, Path(spec), ["lerobot_ood"], cfg, 1, progress=False,
                              lerobot=LeRobotRetrainConfig(overrides=(("stepz", "2"),)))
    with pytest.raises(ValueError, match="has no train_config.json, so the recipe it was trained with is unknown"):
        synthesize_iterations(tmp_path / "none", Path(f"lerobot:{checkpoints['pi05']}"), ["lerobot_ood"], cfg, 1,
                              progress=False)
    report = synthesize_iterations(ws, Path(spec), ["lerobot_ood"], cfg, 1, progress=False, lerobot=short)
    (iteration,) = report.iterations
    assert iteration.synthesis.compositions[0].accepted == 1 and report.stopped == "parity"

    # the rollout is recorded as the checkpoint's training data: its camera names (which its train config renames
    # to the policy's inputs), its input size, its fps label
    originals, synthetic = ws / "datasets" / "libero_goal" / "scripted", ws / "datasets" / "lerobot_ood" / "synthetic"
    info, trained_on = (json.loads((r / "meta" / "info.json").read_text()) for r in (synthetic, originals))
    cameras = {k: v["shape"] for k, v in info["features"].items() if v["dtype"] == "video"}
    assert cameras == {"observation.images.image": [64, 64, 3], "observation.images.wrist_image": [64, 64, 3]}
    assert cameras == {k: v["shape"] for k, v in trained_on["features"].items() if v["dtype"] == "video"}
    rename = recipe_of(start.directory)["rename_map"]
    inputs = load_policy(spec).lerobot.config.input_features
    assert {rename.get(k, k): [s[2], s[0], s[1]] for k, s in cameras.items()} == {
        k: list(f.shape) for k, f in inputs.items() if f.type.name == "VISUAL"}
    assert info["fps"] == trained_on["fps"] == 20
    # rendered by robosuite's stock renderer: its first frame is that of a stock render of the start, not a fast one
    frame = LeRobotDataset("x/synthetic", root=synthetic)[0]["observation.images.image"].permute(1, 2, 0).numpy() * 255
    with open_manifest(ws, read_only=True) as manifest:
        (seed,) = manifest.fetchone("SELECT seed FROM episodes WHERE dataset_root = 'datasets/lerobot_ood/synthetic'")
    task = load_suite(str(ws / "compositions" / "lerobot_ood")).task(OOD_TASK)
    errors = {}
    for profile in ("stock", "fast"):
        env = LiberoEnv(task, render=True, image_size=64, render_profile=profile)
        try:
            obs, _ = env.reset(seed)
            errors[profile] = np.abs(obs["agentview_image"][::-1, ::-1].astype(np.float32) - frame).mean()
        finally:
            env.close()
    assert errors["stock"] < errors["fast"], errors

    # retrained by lerobot-train: from the checkpoint's weights, its recipe but the overrides, on one merged dataset
    retrained = report.final_checkpoint
    assert retrained.startswith("lerobot:") and retrained.endswith("/pretrained_model?text_len=16")
    after = parse_spec(retrained).directory
    recipe = json.loads((after / "train_config.json").read_text())
    assert (recipe["steps"], recipe["batch_size"], recipe["seed"], recipe["rename_map"]) == (
        2, 2, 7, {"observation.images.wrist_image": "observation.images.image2"})
    merged = Path(recipe["dataset"]["root"])
    merged_info = json.loads((merged / "meta" / "info.json").read_text())
    assert merged_info["total_episodes"] == 2 + 1  # both originals and the chain's accepted rollout
    assert sorted(merged_info["features"]) == sorted(["observation.images.image", "observation.images.wrist_image",
                                                      "observation.state", "action", "timestamp", "frame_index",
                                                      "episode_index", "index", "task_index"])
    assert "step:2 " in (merged.parent / "lerobot_train.log").read_text()
    before_weights, after_weights = (load_file(str(d / "model.safetensors")) for d in (start.directory, after))
    assert before_weights.keys() == after_weights.keys()
    assert any(not torch.equal(before_weights[k], after_weights[k]) for k in before_weights)  # it trained
    record = read_record(retrained)
    assert record.sha256 != read_record(spec).sha256 and (record.steps, record.seed) == (2, 7)
    policy = load_policy(retrained)
    assert policy.text_len == 16 and policy.predict_chunk(frames(1)).shape == (1, 4, 7)

    # a rerun replays the pass: no rollout, no training, the same checkpoint
    trained_at = (after / "model.safetensors").stat().st_mtime_ns
    again = synthesize_iterations(ws, Path(spec), ["lerobot_ood"], cfg, 1, progress=False, lerobot=short)
    assert again.final_checkpoint == retrained and again.iterations[0].synthesis.compositions[0].new_attempts == 0
    assert (after / "model.safetensors").stat().st_mtime_ns == trained_at

    # the merge is whole or absent: a killed merge's leftovers are cleared, the dataset appears by one rename
    dest = tmp_path / "merged"
    (tmp_path / ".merged.tmp" / "part-0").mkdir(parents=True)
    (tmp_path / ".merged.tmp" / "part-0" / "torn.parquet").write_bytes(b"PAR1")
    keep = list(merged_info["features"])
    merge_datasets([Source(originals), Source(synthetic, (0,))], keep, dest, "x/merged")
    assert not (tmp_path / ".merged.tmp").exists() and LeRobotDataset("x/merged", root=dest).num_episodes == 3


def test_rollouts_of_a_lerobot_checkpoint_render_both_cameras_at_its_size_with_the_stock_renderer(policies):
    """It was trained on LIBERO's own renders; the fast profile's look differs (docs/benchmarks.md)."""
    from actvla.policy.controller import env_options

    for policy in policies.values():
        assert env_options(policy) == {"render": True, "image_size": policy.config.model.image_size,
                                       "render_profile": "stock"}
