"""Where each LeRobot VLA's text latents are read and steered, registered by LeRobot policy type (`FAMILIES`).

A family tells the adapter (policy.py), for its checkpoints: the module per decoder layer whose
forward pre-hook sees the residual stream entering that layer in the prefix pass (`Backbone.blocks`),
whether steering must write into that very tensor (`in_place`), where the language tokens sit in the
prefix (`language_start`), and what loading needs offline (the transformers shim, the spec's
options, the tokenizer step's overrides, the model-building context).

π0 / π0.5 (PaliGemma's Gemma). The prefix [SigLIP tokens of every camera (empty-camera slots
included), language tokens] runs through the Gemma decoder once per query, with `use_cache=True`;
the denoising steps run only the action expert over the cached keys and values. The blocks are the
decoder layers `model.paligemma_with_expert.paligemma.model.language_model.layers[l]`, called as
modules only in that prefix pass (training's joint pass calls their parts directly), whose first
positional argument is the residual stream entering layer l; a steered copy is handed on. The
language tokens are the last `tokenizer_max_length` positions of the prefix.

SmolVLA (SmolVLM's Llama text model, driven by `SmolVLMWithExpertModel.forward`). That forward never
calls a decoder layer: for layer l it calls `forward_attn_layer` (or `forward_cross_attn_layer`),
which hands each stream's residual `hidden_states` (the list entry `inputs_embeds[i]`) to
`layer.input_layernorm(...)` — a module call, so its pre-hooks fire — and projects Q, K, V from the
result; `forward` then adds that same `hidden_states` object back as the residual
(`out_emb += hidden_states`) before the MLP half. The blocks are therefore the VLM layers'
`input_layernorm`s: their input is the residual stream entering layer l, and steering adds the delta
to it *in place*, so the norm, Q/K/V (hence the K/V cache) and the residual all see the steered
tensor — the layer computes exactly what it would on h + delta. Nothing else holds the old value: at
layer 0 the tensor is `embed_prefix`'s fresh output (sample_actions reads only its masks afterwards),
at layer l > 0 the previous layer's fresh `out_emb`. The VLM's norms run only for the VLM stream: in
the prefix pass (`inputs_embeds=[prefix, None]` with `use_cache`, the config's default — without it
LeRobot 0.6.1's own inference fails in the first cross-attention layer — so the pass fills the cache
and every layer goes through `forward_attn_layer` whatever `attention_mode`), once per query; the denoising passes hand
`[None, suffix]`, so the VLM stream is skipped, the expert layers use their own norms (not hooked)
and the cross-attention layers read the cached, steered K/V. It all runs under `torch.no_grad`
(`predict_action_chunk`), so the in-place write breaks no autograd history. (Training's joint pass
would call the same norms; the adapter never hooks training.)

SmolVLA's prefix is [per camera: (<fake_token_around_image><global-img> when
`add_image_special_tokens`) image tokens (<fake_token_around_image>), language tokens, one state
token], zero-padded at the end up to `prefix_length` when that is longer. A camera gives
(H/p)·(W/p)/s² image tokens (H, W: `resize_imgs_with_padding`, else the camera's size; p the vision
patch; s the connector's `scale_factor`), and `config.image_features` are the cameras (its
`empty_camera_*` slots included), so the language starts after them; every prefix's length is checked
against that layout. LeRobot's saved preprocessor pads the prompt to the batch's longest
(`pad_language_to="longest"`); the adapter pads it to `tokenizer_max_length`, as π0's does, so slot k
is the k-th token in every query and the state token is never a text slot. The extra positions are
padding (pad mask false: no token attends to them, their position ids repeat the last real one), so
the real tokens compute what they compute under LeRobot's padding (tests/test_lerobot_vla.py: the
same actions as lerobot-eval's input). The prompt is the instruction and a newline.

SmolVLA loading: `load_vlm_weights=true` (a checkpoint fine-tuned from smolvla_base) makes LeRobot load
the VLM's pretrained weights from `vlm_model_name` in bfloat16 before `model.safetensors` overwrites
every one of them. The adapter builds that VLM from its config instead (only
`AutoModelForImageTextToText.from_pretrained` is replaced, by a random initialisation from
`AutoConfig` in bfloat16), so LeRobot's own construction runs unchanged around it — the expert from
the VLM's bfloat16 text config, its float32 cross-attention projections — and needs the VLM's config
and processor files only; the adapter's strict weight check proves the checkpoint covered every weight.
"""
from __future__ import annotations

from contextlib import AbstractContextManager, contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator
from unittest import mock

import torch

from actvla.policy.lerobot_vla.compat import ensure_pi_gemma_compat, ensure_smolvla_compat
from actvla.policy.lerobot_vla.tiny import TOKENIZER_DIR, VLM_DIR, read_tiny, tiny_architecture


@dataclass(frozen=True)
class Backbone:
    blocks: tuple[torch.nn.Module, ...]  # blocks[l]'s forward pre-hook sees the residual entering decoder layer l
    in_place: bool  # steering writes into that input: the caller keeps using the same tensor as the residual
    d_model: int
    n_heads: int
    language_start: Callable[[int], int]  # the prefix's length -> the position of its first language token


class PaliGemmaFamily:
    """π0 and π0.5."""

    def compat(self) -> None:
        ensure_pi_gemma_compat()

    def configure(self, cfg, directory: Path, *, dtype: str | None, vlm: str | None) -> Path | None:
        """Apply the spec's options to the config; the tokenizer directory to read (None: the preprocessor's)."""
        if vlm is not None:
            raise ValueError(f"the vlm option names SmolVLA's VLM directory; a {cfg.type} checkpoint has none")
        if dtype is not None:
            cfg.dtype = dtype
        local = Path(directory) / TOKENIZER_DIR
        return local if local.is_dir() else None

    def tokenizer_step(self) -> dict:
        """Overrides of the saved preprocessor's tokenizer step (its padding is already max_length)."""
        return {}

    def building(self, cfg, directory: Path) -> AbstractContextManager[None]:
        """A tiny test checkpoint's architecture patch (tiny.py); nothing for a real one."""
        tiny = read_tiny(directory)
        return tiny_architecture(cfg.type, tiny) if tiny is not None else nullcontext()

    def backbone(self, policy, language_len: int, image_size: int) -> Backbone:
        paligemma = policy.model.paligemma_with_expert.paligemma
        text = paligemma.config.text_config

        def language_start(length: int) -> int:
            if length < language_len:
                raise RuntimeError(f"a decoder layer saw {length} positions, fewer than the {language_len} "
                                   "language tokens: not the prefix pass")
            return length - language_len

        return Backbone(blocks=tuple(paligemma.model.language_model.layers), in_place=False,
                        d_model=int(text.hidden_size), n_heads=int(text.num_attention_heads),
                        language_start=language_start)


class SmolVLMFamily:
    """SmolVLA."""

    def compat(self) -> None:
        ensure_smolvla_compat()

    def configure(self, cfg, directory: Path, *, dtype: str | None, vlm: str | None) -> Path | None:
        """`vlm` (else the checkpoint's own `vlm/`) becomes `vlm_model_name`, whose tokenizer is SmolVLA's."""
        if dtype is not None:
            raise ValueError("SmolVLA's config has no dtype: LeRobot runs its VLM in bfloat16 when the checkpoint "
                             "says load_vlm_weights=true, else in float32; drop the spec's dtype option")
        local = Path(directory) / VLM_DIR
        chosen = Path(vlm).expanduser() if vlm is not None else local if local.is_dir() else None
        if chosen is not None:
            cfg.vlm_model_name = str(chosen)
        return chosen

    def tokenizer_step(self) -> dict:
        """Pad the prompt to tokenizer_max_length, not the batch's longest (module docstring)."""
        return {"padding": "max_length"}

    @contextmanager
    def building(self, cfg, directory: Path) -> Iterator[None]:
        """With load_vlm_weights, the VLM from its config in the dtype LeRobot loads its weights in (module docstring)."""
        if not cfg.load_vlm_weights:
            yield
            return
        from lerobot.policies.smolvla import smolvlm_with_expert as swe

        def from_config(model_id, torch_dtype="bfloat16", **_kwargs):
            config = swe.AutoConfig.from_pretrained(model_id)
            return swe.SmolVLMForConditionalGeneration._from_config(config, dtype=getattr(torch, torch_dtype))

        with mock.patch.object(swe.AutoModelForImageTextToText, "from_pretrained", from_config):
            yield

    def backbone(self, policy, language_len: int, image_size: int) -> Backbone:
        cfg, vlm = policy.config, policy.model.vlm_with_expert
        text, vision = vlm.config.text_config, vlm.config.vision_config
        height, width = (cfg.resize_imgs_with_padding[1], cfg.resize_imgs_with_padding[0]) \
            if cfg.resize_imgs_with_padding is not None else (image_size, image_size)
        per_camera = (height // vision.patch_size) * (width // vision.patch_size) // vlm.config.scale_factor ** 2
        n_image = (per_camera + (3 if cfg.add_image_special_tokens else 0)) * len(cfg.image_features)
        expected = max(n_image + language_len + 1, cfg.prefix_length)

        def language_start(length: int) -> int:
            if length != expected:
                raise RuntimeError(
                    f"a SmolVLM layer saw {length} positions, not the prefix's {expected} ({n_image} image tokens, "
                    f"{language_len} language tokens, 1 state token, prefix_length={cfg.prefix_length})")
            return n_image

        layers = vlm.get_vlm_model().text_model.layers
        return Backbone(blocks=tuple(layer.input_layernorm for layer in layers), in_place=True,
                        d_model=int(text.hidden_size), n_heads=int(text.num_attention_heads),
                        language_start=language_start)


FAMILIES = {"pi05": PaliGemmaFamily(), "pi0": PaliGemmaFamily(), "smolvla": SmolVLMFamily()}
