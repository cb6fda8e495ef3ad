"""The `Policy` protocol: what rollouts, latent capture and synthesis depend on.

Any VLA can join the pipeline by offering these members; `inputs` (schemas.policy.PolicyInputs)
declares which frame features it reads and whether any is privileged simulator state. How a LeRobot VLA (π0, π0.5,
SmolVLA) would do it, without copying its forward code:

- `predict_chunk`: build the policy's batch from the frame dict (its preprocessor does the
  normalisation and tokenisation) and call `policy.predict_action_chunk(batch)`; return the
  unnormalised (B, chunk_len, 7) actions.
- `text_len`: the language-token slots of the prefix (π0/π0.5: the PaliGemma tokenizer's
  `tokenizer_max_length`; SmolVLA: its language tokens), left-aligned as the tokenizer pads.
- `capture_text_latents`: register `forward_pre_hook`s on the decoder layers of the VLM
  backbone (e.g. `paligemma.language_model.layers[l]` for π0, the SmolVLM text model
  layers for SmolVLA); each hook copies `args[0]` (or `kwargs["hidden_states"]`) at the
  language-token positions of the prefix; stack to (B, n_layers, text_len, d).
- `steer`: the same hooks, returning the hidden states with the delta added (or written)
  at those positions. With KV caching (π0 computes the prefix once per query), the hooks
  act during the prefix pass, which is exactly where the text positions are computed.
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
