"""The `Policy` protocol: what rollouts, latent capture and synthesis depend on.

Any VLA can join the pipeline by offering these members; `inputs` (schemas.policy.PolicyInputs)
declares which frame features it reads and whether any is privileged simulator state. How the
LeRobot VLAs do it (actvla/policy/lerobot_vla/, without copying their forward code):

- `predict_chunk`: the frame dict becomes what lerobot-eval's LIBERO env would give, the
  checkpoint's own preprocessor normalises and tokenises, `predict_action_chunk` on the whole
  batch, its postprocessor unnormalises: (B, chunk_len, 7) actions.
- `text_len`: the language-token slots of the prefix (π0/π0.5: the last `tokenizer_max_length`
  positions; SmolVLA: after the image tokens, before the state token).
- `capture_text_latents` and `steer`: forward pre-hooks (actvla/policy/hooks.py) where the
  residual stream enters each VLM decoder layer, at the language slots, in the prefix pass whose
  K/V cache every denoising step reads: π0/π0.5 on the Gemma decoder layers; SmolVLA, whose
  forward calls its layers' parts rather than the layers, on each layer's `input_layernorm`,
  steering its input in place (the same tensor is the residual the layer adds back).
"""
from __future__ import annotations

from contextlib import AbstractContextManager
from typing import Literal, Mapping, Protocol, runtime_checkable

import numpy as np
import torch

from schemas.policy import PolicyInputs


@runtime_checkable
class Policy(Protocol):
    n_layers: int
    text_len: int
    d_model: int  # width of the steered residual stream
    chunk_len: int
    n_execute: int
    inputs: PolicyInputs  # what it reads from a frame: the stages render, record and choose strategies by it

    def predict_chunk(self, batch: Mapping) -> np.ndarray:
        """Unnormalised actions (B, chunk_len, action_dim) for a batch of frame dicts."""

    def capture_text_latents(self, batch: Mapping) -> torch.Tensor:
        """(B, n_layers, text_len, d): the residual stream entering each layer, at the text positions."""

    def steer(
        self, deltas_per_layer: Mapping[int, torch.Tensor], mode: Literal["add", "replace"] = "add"
    ) -> AbstractContextManager[None]:
        """Context manager: forward passes inside it add (or write) the given deltas at the text positions."""
