"""Acting, text-latent capture and steering for models whose first sequence positions are the text slots.

Both of our models (the state-reading one and the camera-only one) put the instruction's
text slots first and run a stack of blocks whose first argument is the residual stream;
capture and steering are forward pre-hooks on those blocks, so the models' forward code has
no special cases for them. A subclass sets `config` (with `.model`), `featurizer` (frame
batch -> model inputs, and actions back) and `model` (with `.blocks`, `packs_text` and
`text_rows`).
"""
from __future__ import annotations

from contextlib import AbstractContextManager
from typing import Literal, Mapping

import numpy as np
import torch

from actvla.policy.hooks import pre_hooks, steering_hooks


class PrefixPolicy:
    """The `Policy` protocol (actvla.policy.protocol) over a text-first block stack."""

    @property
    def n_layers(self) -> int:
        return self.config.model.n_layers

    @property
    def text_len(self) -> int:
        return self.config.model.max_text_len

    @property
    def d_model(self) -> int:
        return self.config.model.d_model

    @property
    def chunk_len(self) -> int:
        return self.config.model.chunk_len

    @property
    def n_execute(self) -> int:
        return self.config.model.n_execute

    @torch.no_grad()
    def predict_chunk(self, batch: Mapping) -> np.ndarray:
        """Unnormalised action chunks (B, chunk_len, action_dim) for a frame batch."""
        out = self.model(self.featurizer(batch)).numpy()
        return self.featurizer.unnormalize_actions(out)

    @torch.no_grad()
    def capture_text_latents(self, batch: Mapping) -> torch.Tensor:
        """(B, n_layers, text_len, d): the residual stream entering each block, at the text slots."""
        captured: list[torch.Tensor] = []
        t = self.text_len

        def grab(_module, args):
            captured.append(args[0][:, :t].detach().clone())

        inputs = self.featurizer(batch)
        with pre_hooks((blk, grab) for blk in self.model.blocks):
            self.model(inputs)
        latents = torch.stack(captured, 1)  # packed text: one row per distinct instruction
        return latents[self.model.text_rows(inputs)[1]] if self.model.packs_text else latents

    def steer(
        self, deltas_per_layer: Mapping[int, torch.Tensor], mode: Literal["add", "replace"] = "add"
    ) -> AbstractContextManager[None]:
        """Within the block, forward passes get h_l[text] += delta_l ('add') or := delta_l ('replace').

        Keys are block indices 0..n_layers-1; values broadcast to (B, text_len, d), e.g. (text_len, d).
        """
        t = self.text_len
        return pre_hooks(steering_hooks(self.model.blocks, deltas_per_layer, mode, slots=lambda _x: slice(0, t),
                                        text_len=t, width=self.d_model))
