"""Tiny, randomly initialised π0 / π0.5 / SmolVLA checkpoints in LeRobot's own format, for offline tests.

LeRobot's pi0/pi05 build their PaliGemma + Gemma-expert stack from fixed variants
(`gemma_300m`, `gemma_2b`: about 1 B parameters with the SigLIP tower at the smallest) and load
the PaliGemma tokenizer from the hub. Here the real classes (PI0Policy / PI05Policy, their
processors, `from_pretrained`) run unchanged; only the sizes they build are shrunk, by patching
three names in the modeling module while a policy is constructed (`tiny_architecture`):
`get_gemma_config` (width, depth, heads of both Gemmas), the PaliGemma constructor (a 1-layer
SigLIP with small patches, projection to the tiny width, a small vocabulary) and the expert's
constructor (small vocabulary). The tokenizer is a word-level one built with `tokenizers` and
saved next to the checkpoint; the saved preprocessor names that directory, so nothing
reaches the hub.

A checkpoint written by `write_tiny_checkpoint` carries `TINY_FILE` with its dimensions;
`actvla.policy.lerobot_vla.load_lerobot_policy` applies the same patch when it finds that file,
so every stage (and worker process) can load it. A real checkpoint has no such file.

SmolVLA needs no patch: with `load_vlm_weights=false` it builds its VLM from
`AutoConfig.from_pretrained(vlm_model_name)` and reads `AutoProcessor.from_pretrained(vlm_model_name)`,
and both take a directory. `write_tiny_vlm` writes one (`VLM_DIR` in the checkpoint): a tiny
SmolVLMConfig (a 1-layer vision tower, a Llama text model of `dims`) and a SmolVLMProcessor whose
word-level tokenizer names SmolVLM's image tokens; the checkpoint's config and saved tokenizer step name it.
"""
from __future__ import annotations

import json
import re
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator, Sequence
from unittest import mock

import torch

TINY_FILE = "actvla_tiny.json"
TOKENIZER_DIR = "tokenizer"
VLM_DIR = "vlm"  # a SmolVLA checkpoint's VLM config, processor and tokenizer
SPECIAL = ["<pad>", "<eos>", "<bos>", "<unk>"]
# SmolVLM's tokenizer names its image tokens; SmolVLA reads fake_image_token_id and global_image_token_id
SMOLVLM_TOKENS = {"fake_image_token": "<fake_token_around_image>", "global_image_token": "<global-img>",
                  "image_token": "<image>", "end_of_utterance_token": "<end_of_utterance>", "video_token": "<video>"}
SMOLVLM_IMAGE = 32  # the tiny SmolVLA's vision input (resize_imgs_with_padding): 4 tokens per camera


@dataclass(frozen=True)
class TinyDims:
    width: int = 64
    depth: int = 3
    mlp_dim: int = 128
    num_heads: int = 8  # LeRobot's joint (training) attention reshapes to 8 heads
    head_dim: int = 8
    expert_width: int = 32
    expert_mlp_dim: int = 64
    vocab_size: int = 1024
    vision_width: int = 32
    vision_patch: int = 8
    vision_layers: int = 1
    vision_mlp_dim: int = 64
    vision_heads: int = 2
    image_resolution: int = 32  # what the model resizes its cameras to (π0.5: 224)


# LeRobot's own π0.5 sizes (gemma_2b VLM, gemma_300m expert, SigLIP so400m/14 at 224²) with a small vocabulary:
# as heavy per forward as the real model, for benchmarks (bench/bench_lerobot_vla.py), randomly initialised
PI05_SIZED = TinyDims(width=2048, depth=18, mlp_dim=16_384, num_heads=8, head_dim=256, expert_width=1024,
                      expert_mlp_dim=4096, vision_width=1152, vision_patch=14, vision_layers=27, vision_mlp_dim=4304,
                      vision_heads=16, image_resolution=224)


def _modeling(policy_type: str):
    if policy_type == "pi05":
        from lerobot.policies.pi05 import modeling_pi05 as m
    elif policy_type == "pi0":
        from lerobot.policies.pi0 import modeling_pi0 as m
    else:
        raise ValueError(f"the tiny architecture patch is for pi0 and pi05 (SmolVLA needs none), not {policy_type!r}")
    return m


@contextmanager
def tiny_architecture(policy_type: str, dims: TinyDims = TinyDims()) -> Iterator[None]:
    """While inside, LeRobot's `policy_type` ('pi0' | 'pi05') builds the tiny stack of `dims`."""
    m = _modeling(policy_type)
    real_vlm, real_expert = m.PaliGemmaForConditionalGenerationWithPiGemma, m.PiGemmaForCausalLM

    def gemma_config(variant: str):
        if variant == "gemma_2b":  # the VLM
            return m.GemmaConfig(dims.width, dims.depth, dims.mlp_dim, dims.num_heads, 1, dims.head_dim)
        return m.GemmaConfig(dims.expert_width, dims.depth, dims.expert_mlp_dim, dims.num_heads, 1, dims.head_dim)

    def vlm(config):
        v = config.vision_config
        v.hidden_size, v.intermediate_size, v.num_hidden_layers = dims.vision_width, dims.vision_mlp_dim, dims.vision_layers
        v.num_attention_heads, v.patch_size, v.projection_dim = dims.vision_heads, dims.vision_patch, dims.width
        config.text_config.vocab_size = dims.vocab_size
        config._vocab_size = dims.vocab_size  # noqa: SLF001
        config.image_token_index = dims.vocab_size - 1
        return real_vlm(config=config)

    def expert(config):
        config.vocab_size = dims.vocab_size
        return real_expert(config=config)

    with mock.patch.object(m, "get_gemma_config", gemma_config), \
            mock.patch.object(m, "PaliGemmaForConditionalGenerationWithPiGemma", vlm), \
            mock.patch.object(m, "PiGemmaForCausalLM", expert):
        yield


def read_tiny(directory: Path) -> TinyDims | None:
    path = Path(directory) / TINY_FILE
    return TinyDims(**json.loads(path.read_text())) if path.exists() else None


def _word_tokenizer(texts: Sequence[str], special: Sequence[str], vocab_size: int):
    """A lower-casing word-level tokenizer over `special`, the words of `texts`, the numbers 0..255, π0.5's prompt
    words and punctuation."""
    from tokenizers import Tokenizer, models, normalizers, pre_tokenizers

    words = {w for t in texts for w in re.findall(r"\w+|[^\w\s]", t.lower())}
    words |= {str(i) for i in range(256)} | {"task", "state", "action", ":", ",", ";", "."}
    vocab = {tok: i for i, tok in enumerate([*special, *sorted(words)])}
    if len(vocab) > vocab_size:
        raise ValueError(f"{len(vocab)} words do not fit the tiny vocabulary of {vocab_size}")
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.normalizer = normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    return tok, vocab


def write_tokenizer(directory: Path, texts: Sequence[str], vocab_size: int = TinyDims.vocab_size) -> Path:
    """A word-level tokenizer saved as a transformers fast tokenizer that `AutoTokenizer.from_pretrained(directory)`
    loads offline. Like PaliGemma's it prepends <bos>."""
    from tokenizers import processors
    from transformers import PreTrainedTokenizerFast

    tok, vocab = _word_tokenizer(texts, SPECIAL, vocab_size)
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", vocab["<bos>"])])
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<bos>", eos_token="<eos>", pad_token="<pad>",
                                   unk_token="<unk>")
    directory = Path(directory)
    fast.save_pretrained(str(directory))
    return directory


def write_tiny_vlm(directory: Path, texts: Sequence[str], dims: TinyDims = TinyDims()) -> Path:
    """A SmolVLM directory for `SmolVLAConfig.vlm_model_name`: config.json (SmolVLMConfig: a 1-layer vision tower
    reading SMOLVLM_IMAGE² in patches of `dims.vision_patch`, a Llama text model of `dims`) and the processor files
    (SmolVLMProcessor around a word-level tokenizer with SmolVLM's named image tokens; no <bos>)."""
    from transformers import (
        LlamaConfig, PreTrainedTokenizerFast, SmolVLMConfig, SmolVLMImageProcessor, SmolVLMProcessor,
        SmolVLMVideoProcessor,
    )
    from transformers.models.smolvlm.configuration_smolvlm import SmolVLMVisionConfig

    tok, vocab = _word_tokenizer(texts, ["<pad>", "<unk>", *SMOLVLM_TOKENS.values()], dims.vocab_size)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", unk_token="<unk>",
                                   extra_special_tokens=dict(SMOLVLM_TOKENS))
    text = LlamaConfig(vocab_size=dims.vocab_size, hidden_size=dims.width, intermediate_size=dims.mlp_dim,
                       num_hidden_layers=dims.depth, num_attention_heads=dims.num_heads, num_key_value_heads=1,
                       head_dim=dims.head_dim, pad_token_id=vocab["<pad>"])
    vision = SmolVLMVisionConfig(hidden_size=dims.vision_width, intermediate_size=2 * dims.vision_width,
                                 num_hidden_layers=1, num_attention_heads=2, image_size=SMOLVLM_IMAGE,
                                 patch_size=dims.vision_patch)
    scale = 2
    directory = Path(directory)
    SmolVLMConfig(text_config=text.to_dict(), vision_config=vision.to_dict(), scale_factor=scale,
                  image_token_id=vocab["<image>"]).save_pretrained(str(directory))
    SmolVLMProcessor(image_processor=SmolVLMImageProcessor(), tokenizer=fast, video_processor=SmolVLMVideoProcessor(),
                     image_seq_len=(SMOLVLM_IMAGE // dims.vision_patch) ** 2 // scale**2).save_pretrained(str(directory))
    return directory


def tiny_stats(state_dim: int = 8, action_dim: int = 7) -> dict[str, dict[str, torch.Tensor]]:
    """Made-up normalisation statistics (every mode LeRobot's normalisers read) for state and action."""
    def stats(n: int, scale: float) -> dict[str, torch.Tensor]:
        lo, hi = -scale * torch.ones(n), scale * torch.ones(n)
        return {"mean": torch.zeros(n), "std": scale * torch.ones(n) / 2, "min": lo, "max": hi,
                "q01": 0.98 * lo, "q99": 0.98 * hi, "q10": 0.8 * lo, "q90": 0.8 * hi}

    return {"observation.state": stats(state_dim, 1.0), "action": stats(action_dim, 1.0)}


def write_tiny_checkpoint(
    directory: Path, policy_type: str = "pi05", *, texts: Sequence[str] = (), image_size: int = 64,
    cameras: Sequence[str] = ("observation.images.image", "observation.images.image2"), chunk_size: int = 4,
    n_action_steps: int = 2, tokenizer_max_length: int = 48, dims: TinyDims = TinyDims(), seed: int = 0,
    extra_input_features: dict[str, tuple[str, tuple[int, ...]]] | None = None, vlm_weights: bool = False,
    denoising_steps: int = 2,
) -> Path:
    """A randomly initialised LeRobot `policy_type` checkpoint (config.json, model.safetensors and the saved
    pre/post-processors, as `lerobot-train` writes them) whose inputs are `cameras` at `image_size`² and the 8-d
    state; `extra_input_features` {key: ('STATE' | 'VISUAL', shape)} adds inputs (e.g. one the env cannot give);
    `denoising_steps`: the flow-matching steps per chunk (the real checkpoints: 10).
    SmolVLA only: `vlm_weights` saves the VLM's weights in `VLM_DIR` too and sets `load_vlm_weights=true`, as in a
    checkpoint fine-tuned from smolvla_base, so that LeRobot's own loading reads them."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors, make_policy_config
    from lerobot.processor import tokenizer_processor

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    smolvla = policy_type == "smolvla"
    if smolvla:
        vlm_dir = write_tiny_vlm(directory / VLM_DIR, texts, dims).resolve()
        sizes = dict(vlm_model_name=str(vlm_dir), load_vlm_weights=False, num_vlm_layers=dims.depth,
                     resize_imgs_with_padding=(SMOLVLM_IMAGE, SMOLVLM_IMAGE), num_steps=denoising_steps)
    else:
        tokenizer_dir = write_tokenizer(directory / TOKENIZER_DIR, texts, dims.vocab_size)
        sizes = dict(image_resolution=(dims.image_resolution,) * 2, num_inference_steps=denoising_steps)
    inputs = {key: PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size)) for key in cameras}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(8,))
    for key, (kind, shape) in (extra_input_features or {}).items():
        inputs[key] = PolicyFeature(type=FeatureType[kind], shape=tuple(shape))
    cfg = make_policy_config(
        policy_type, device="cpu", chunk_size=chunk_size, n_action_steps=n_action_steps,
        tokenizer_max_length=tokenizer_max_length, input_features=inputs,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))}, push_to_hub=False, **sizes,
    )
    torch.manual_seed(seed)
    if smolvla:
        policy = get_policy_class(policy_type)(cfg)
        if vlm_weights:
            policy.model.vlm_with_expert.vlm.save_pretrained(str(vlm_dir))
            cfg.load_vlm_weights = True
        policy.save_pretrained(str(directory))
        pre, post = make_pre_post_processors(cfg, dataset_stats=tiny_stats())  # its tokenizer: vlm_model_name's
    else:
        with tiny_architecture(policy_type, dims):
            policy = get_policy_class(policy_type)(cfg)
        policy.save_pretrained(str(directory))
        real = tokenizer_processor.AutoTokenizer.from_pretrained
        with mock.patch.object(tokenizer_processor.AutoTokenizer, "from_pretrained",
                               lambda name, *a, **k: real(str(tokenizer_dir), *a, **k)):
            pre, post = make_pre_post_processors(cfg, dataset_stats=tiny_stats())
        for step in pre.steps:
            if isinstance(step, tokenizer_processor.TokenizerProcessorStep):
                step.tokenizer_name = str(tokenizer_dir.resolve())
        (directory / TINY_FILE).write_text(json.dumps({**asdict(dims)}, indent=2) + "\n")
    pre.save_pretrained(str(directory))
    post.save_pretrained(str(directory))
    return directory
