"""The `Policy` protocol around LeRobot's π0 / π0.5 / SmolVLA (`PreTrainedPolicy.from_pretrained(local dir)`).

Acting. A frame batch (ours: actvla.policy.controller / lockstep / the latents' cached frames)
becomes the observation LeRobot's LIBERO env would give (actvla.policy.lerobot_vla.observations),
then goes through the checkpoint's own saved preprocessor (rename, normalise, π0.5's state
discretisation into the prompt, tokenisation, device) and `policy.predict_action_chunk`; the
saved postprocessor unnormalises. `chunk_len` is the config's `chunk_size`, `n_execute` its
`n_action_steps` (what `select_action` plays of each chunk). A batch of B frames (several
lockstep envs) is one forward.

Where the hooks sit and which positions are the instruction's: per LeRobot type, in
actvla.policy.lerobot_vla.backbones (π0/π0.5: pre-hooks on PaliGemma's Gemma decoder layers, the
language tokens last in the prefix; SmolVLA: in-place pre-hooks on each SmolVLM decoder layer's
`input_layernorm`, the language tokens after the image tokens, before the state token). The
hooks act in the prefix pass, once per query, whose K/V cache every denoising step reads, so
steering there steers the whole chunk. Language slot k is the k-th token the tokenizer gives
(right-padded to `tokenizer_max_length`; PaliGemma's begins with <bos>): π0's prompt is the instruction and a newline, π0.5's
"Task: <instruction>, State: <8 discretised numbers>;\\nAction: ", SmolVLA's the instruction and a
newline. The text slots are the first `text_len` of them (default: all, padding included, combined
slot by slot as actvla.latents describes); `?text_len=N` restricts capture and steering to the first
N (for π0.5, e.g. to stay before the state tokens). Latents are float32 on the CPU, shape
(B, n_layers, text_len, d) with d the VLM's text width; steering deltas are cast to the model's dtype.
"""
from __future__ import annotations

import sys
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, Mapping

import numpy as np
import torch

from actvla.console import route_prints
from actvla.policy.hooks import pre_hooks, steering_hooks
from actvla.policy.lerobot_vla.backbones import FAMILIES
from actvla.policy.lerobot_vla.observations import ENV_KEYS, OBS_STATE, RENDER_PROFILE, check_features, env_observation
from schemas.policy import CameraModelConfig, PolicyInputs

SUPPORTED = tuple(FAMILIES)
DTYPES = ("float32", "bfloat16")


class _CaptureDone(Exception):
    """Raised by the last layer's capture hook: the rest of the forward is not needed."""


@dataclass(frozen=True)
class LeRobotVlaConfig:
    """What the stages read of a policy's config: `model` is the camera-only observation contract
    (the env renders both cameras at `image_size`; frames carry no object poses; privileged strategies
    are refused), with the Gemma's sizes; `lerobot` is the checkpoint's own PreTrainedConfig."""

    model: CameraModelConfig
    lerobot: object


class PromptCheck:
    """`check(instruction)` raises when the checkpoint's prompt for it would be truncated by the tokenizer."""

    def __init__(self, tokenizer, max_length: int, policy_type: str):
        self.tokenizer, self.max_length, self.policy_type = tokenizer, max_length, policy_type

    def prompt(self, instruction: str) -> str:
        if self.policy_type == "pi05":  # the longest state string: eight 3-digit bins
            cleaned = instruction.strip().replace("_", " ").replace("\n", " ")
            return f"Task: {cleaned}, State: {' '.join(['255'] * 8)};\nAction: "
        return instruction if instruction.endswith("\n") else f"{instruction}\n"

    def check(self, instruction: str) -> None:
        n = len(self.tokenizer(self.prompt(instruction))["input_ids"])
        if n > self.max_length:
            raise ValueError(f"the {self.policy_type} prompt of {instruction!r} is {n} tokens, longer than the "
                             f"checkpoint's tokenizer_max_length={self.max_length}: it would be truncated")


class LeRobotVlaPolicy:
    """π0 / π0.5 / SmolVLA from a local LeRobot checkpoint directory, as our `Policy` (actvla.policy.protocol)."""

    def __init__(self, directory: Path, *, device: str = "cpu", dtype: str | None = None,
                 rename_map: Mapping[str, str] | None = None, tokenizer: str | None = None,
                 text_len: int | None = None, vlm: str | None = None):
        from lerobot.configs import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors
        from lerobot.processor import RenameObservationsProcessorStep, TokenizerProcessorStep

        self.directory = Path(directory)
        for name in ("config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json"):
            if not (self.directory / name).exists():
                raise FileNotFoundError(
                    f"{self.directory / name} not found: a LeRobot checkpoint directory (…/pretrained_model, as "
                    "lerobot-train saves it) holds config.json, model.safetensors and the saved pre/post-processors")
        cfg = PreTrainedConfig.from_pretrained(str(self.directory), local_files_only=True)
        if cfg.type not in SUPPORTED:
            raise ValueError(f"{self.directory} is a LeRobot {cfg.type!r} checkpoint; the adapter runs "
                             f"{', '.join(SUPPORTED)}")
        family = FAMILIES[cfg.type]
        family.compat()
        if dtype is not None and dtype not in DTYPES:
            raise ValueError(f"dtype must be one of {DTYPES}, not {dtype!r}")
        own_tokenizer = family.configure(cfg, self.directory, dtype=dtype, vlm=vlm)
        cfg.device = device
        cfg.pretrained_path = str(self.directory)
        self.policy_type = cfg.type

        tokenizer_step = family.tokenizer_step()
        if tokenizer is not None or own_tokenizer is not None:
            tokenizer_step["tokenizer_name"] = str(tokenizer or own_tokenizer)
        overrides: dict = {"device_processor": {"device": device}}
        if tokenizer_step:
            overrides["tokenizer_processor"] = tokenizer_step
        if rename_map:
            overrides["rename_observations_processor"] = {"rename_map": dict(rename_map)}
        self.preprocessor, self.postprocessor = make_pre_post_processors(
            cfg, pretrained_path=str(self.directory), preprocessor_overrides=overrides)
        renames = [s for s in self.preprocessor.steps if isinstance(s, RenameObservationsProcessorStep)]
        self.rename_map = dict(renames[0].rename_map) if renames else {}
        self.image_size = check_features(cfg.input_features, self.rename_map, cfg.type)
        tokenizers = [s for s in self.preprocessor.steps if isinstance(s, TokenizerProcessorStep)]
        if not tokenizers:
            raise ValueError(f"{self.directory}: the saved preprocessor has no tokenizer step")

        policy_class = get_policy_class(cfg.type)
        route_prints(sys.modules[policy_class.__module__], "lerobot")  # its loading prints: to the log file
        with family.building(cfg, self.directory):
            self.lerobot = policy_class.from_pretrained(str(self.directory), config=cfg, local_files_only=True)
        self._check_weights()
        self.lerobot.eval()

        self.language_len = int(cfg.tokenizer_max_length)
        self._text_len = self.language_len if text_len is None else int(text_len)
        if not 1 <= self._text_len <= self.language_len:
            raise ValueError(f"text_len={self._text_len} must be in 1..tokenizer_max_length={self.language_len}")
        self.backbone = family.backbone(self.lerobot, self.language_len, self.image_size)
        self.blocks = self.backbone.blocks
        self.d_model = self.backbone.d_model
        heads = self.backbone.n_heads
        self.config = LeRobotVlaConfig(
            model=CameraModelConfig(
                d_model=self.d_model, n_layers=len(self.blocks), n_heads=heads if self.d_model % heads == 0 else 1,
                max_text_len=self._text_len, image_size=self.image_size, chunk_len=int(cfg.chunk_size),
                n_execute=int(cfg.n_action_steps), action_dim=int(cfg.output_features["action"].shape[0]),
                state_dim=8,
            ),
            lerobot=cfg,
        )
        from types import SimpleNamespace

        self.featurizer = SimpleNamespace(text=PromptCheck(tokenizers[0].input_tokenizer, self.language_len, cfg.type))

    def _check_weights(self) -> None:
        """LeRobot's `from_pretrained` prints and carries on with random weights when the file does not match the
        config; load the file once more, strictly, so a mismatch (or a weight the file lacks) is an error here."""
        from safetensors.torch import load_file

        state = load_file(str(self.directory / "model.safetensors"))
        fix = getattr(self.lerobot, "_fix_pytorch_state_dict_keys", None)  # π0/π0.5's renames of older key names
        if fix is not None:
            state = fix(state, self.lerobot.config)
        state = {k if k.startswith("model.") else f"model.{k}": v for k, v in state.items()}
        try:
            self.lerobot.load_state_dict(state, strict=True)
        except RuntimeError as exc:
            raise ValueError(f"{self.directory / 'model.safetensors'} does not match its config.json: {exc}") from exc

    # -- the Policy protocol ----------------------------------------------------------
    @property
    def n_layers(self) -> int:
        return len(self.blocks)

    @property
    def text_len(self) -> int:
        return self._text_len

    @property
    def chunk_len(self) -> int:
        return int(self.lerobot.config.chunk_size)

    @property
    def n_execute(self) -> int:
        return int(self.lerobot.config.n_action_steps)

    def policy_inputs(self, batch: Mapping) -> dict:
        """What `predict_action_chunk` is handed for a frame batch: the checkpoint's preprocessor applied to the
        observation LeRobot's LIBERO env would give (exactly lerobot-eval's input, tests/test_lerobot_vla.py)."""
        return self.preprocessor(env_observation(batch))

    @property
    def inputs(self) -> PolicyInputs:
        """Both cameras at the checkpoint's size, the 8-d state, the instruction, from the stock renderer
        (RENDER_PROFILE: the fast profile's images differ from LIBERO's own renders, MAE 4.8/255)."""
        return PolicyInputs(features=(*ENV_KEYS, OBS_STATE, "task"), privileged=False, image_size=self.image_size,
                            render_profile=RENDER_PROFILE)

    @torch.no_grad()
    def predict_chunk(self, batch: Mapping) -> np.ndarray:
        """Unnormalised (B, chunk_len, 7) actions for a frame batch, one forward for the whole batch."""
        actions = self.lerobot.predict_action_chunk(self.policy_inputs(batch))
        return self.postprocessor(actions).float().numpy()

    def _slots(self, x: torch.Tensor) -> slice:
        start = self.backbone.language_start(x.shape[1])
        return slice(start, start + self._text_len)

    @torch.no_grad()
    def capture_text_latents(self, batch: Mapping) -> torch.Tensor:
        """(B, n_layers, text_len, d) float32: the residual stream entering each decoder layer at the text slots,
        from the prefix pass (the forward stops after the last layer's input is taken)."""
        captured: list[torch.Tensor] = []
        n = self.n_layers

        def grab(_module, args):
            x = args[0]
            captured.append(x[:, self._slots(x)].detach().float().cpu().clone())
            if len(captured) == n:
                raise _CaptureDone

        inputs = self.policy_inputs(batch)
        with pre_hooks((block, grab) for block in self.blocks):
            try:
                self.lerobot.predict_action_chunk(inputs)
            except _CaptureDone:
                pass
        if len(captured) != n:
            raise RuntimeError(f"captured {len(captured)} of {n} decoder layers: the prefix pass did not run them")
        return torch.stack(captured, 1)

    def steer(self, deltas_per_layer: Mapping[int, torch.Tensor],
              mode: Literal["add", "replace"] = "add") -> AbstractContextManager[None]:
        """Within the block, the prefix pass gets h_l[text] += delta_l ('add') or := delta_l ('replace') at the
        input of decoder layer l; keys 0..n_layers-1, values broadcast to (B, text_len, d), e.g. (text_len, d)."""
        return pre_hooks(steering_hooks(self.blocks, deltas_per_layer, mode, slots=self._slots,
                                        text_len=self._text_len, width=self.d_model, in_place=self.backbone.in_place))


__all__ = ["LeRobotVlaPolicy", "LeRobotVlaConfig", "SUPPORTED", "ENV_KEYS", "OBS_STATE"]
