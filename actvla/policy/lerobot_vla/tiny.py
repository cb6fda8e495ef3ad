"""Tiny, randomly initialised π0 / π0.5 checkpoints in LeRobot's own format, for offline tests.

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
SPECIAL = ["<pad>", "<eos>", "<bos>", "<unk>"]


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


def _modeling(policy_type: str):
    if policy_type == "pi05":
        from lerobot.policies.pi05 import modeling_pi05 as m
    elif policy_type == "pi0":
        from lerobot.policies.pi0 import modeling_pi0 as m
    else:
        raise ValueError(f"tiny checkpoints exist for pi0 and pi05, not {policy_type!r}")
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
        v.hidden_size, v.intermediate_size, v.num_hidden_layers = dims.vision_width, 2 * dims.vision_width, 1
        v.num_attention_heads, v.patch_size, v.projection_dim = 2, dims.vision_patch, dims.width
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


def write_tokenizer(directory: Path, texts: Sequence[str], vocab_size: int = TinyDims.vocab_size) -> Path:
    """A word-level tokenizer (words of `texts`, the numbers 0..255, π0.5's prompt words and punctuation),
    saved as a transformers fast tokenizer that `AutoTokenizer.from_pretrained(directory)` loads offline.
    Like PaliGemma's it prepends <bos>."""
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    words = {w for t in texts for w in re.findall(r"\w+|[^\w\s]", t.lower())}
    words |= {str(i) for i in range(256)} | {"task", "state", "action", ":", ",", ";", "."}
    vocab = {tok: i for i, tok in enumerate(SPECIAL + sorted(words))}
    if len(vocab) > vocab_size:
        raise ValueError(f"{len(vocab)} words do not fit the tiny vocabulary of {vocab_size}")
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    tok.normalizer = __import__("tokenizers").normalizers.Lowercase()
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.post_processor = processors.TemplateProcessing(single="<bos> $A", special_tokens=[("<bos>", vocab["<bos>"])])
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, bos_token="<bos>", eos_token="<eos>", pad_token="<pad>",
                                   unk_token="<unk>")
    directory = Path(directory)
    fast.save_pretrained(str(directory))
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
    extra_input_features: dict[str, tuple[str, tuple[int, ...]]] | None = None,
) -> Path:
    """A randomly initialised LeRobot `policy_type` checkpoint (config.json, model.safetensors and the saved
    pre/post-processors, as `lerobot-train` writes them) whose inputs are `cameras` at `image_size`² and the 8-d
    state; `extra_input_features` {key: ('STATE' | 'VISUAL', shape)} adds inputs (e.g. one the env cannot give)."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors, make_policy_config
    from lerobot.processor import tokenizer_processor

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    tokenizer_dir = write_tokenizer(directory / TOKENIZER_DIR, texts, dims.vocab_size)
    inputs = {key: PolicyFeature(type=FeatureType.VISUAL, shape=(3, image_size, image_size)) for key in cameras}
    inputs["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(8,))
    for key, (kind, shape) in (extra_input_features or {}).items():
        inputs[key] = PolicyFeature(type=FeatureType[kind], shape=tuple(shape))
    cfg = make_policy_config(
        policy_type, device="cpu", chunk_size=chunk_size, n_action_steps=n_action_steps,
        tokenizer_max_length=tokenizer_max_length, image_resolution=(32, 32), num_inference_steps=2,
        input_features=inputs, output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(7,))},
        push_to_hub=False,
    )
    torch.manual_seed(seed)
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
    pre.save_pretrained(str(directory))
    post.save_pretrained(str(directory))
    (directory / TINY_FILE).write_text(json.dumps({**asdict(dims)}, indent=2) + "\n")
    return directory
