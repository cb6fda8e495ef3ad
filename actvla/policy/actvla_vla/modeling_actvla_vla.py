"""The compact VLA: a π0-like prefix (text + observation tokens) and an action readout.

Sequence layout: [text slots (max_text_len)] [proprio] [object tokens (N)] [image tokens]
[readout]. The prefix attends bidirectionally within itself (text positions optionally
only to text); the readout token attends to everything and the prefix never to it; the
readout's final state is mapped to the whole action chunk (one token instead of
chunk_len queries: the sequence length is what CPU training time scales with). Each Block takes the residual stream as its first argument, so
capture and steering are forward pre-hooks on the blocks: the forward code has no
special cases for them.

When text attends only to text (the default), the text slots are a function of the
instruction alone, so they are computed once per distinct instruction of a batch and the
other positions read their keys and values by row: the same outputs (up to float rounding)
for about half the tokens (20 text slots of 29 in a default-preset frame; a batch holds at
most a few dozen instructions). The blocks' first argument is then those text slots, (U, t, d).
Object slots that hold no object (absent from the scene, or padding up to the widest dataset's
instance list: 20 for the libero_90 kitchen tasks, whose scenes place 4–6) are dropped per
batch before the blocks: no token ever reads them, and the object tokens are a set.
"""
from __future__ import annotations

from typing import Mapping, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from actvla.policy.featurize import CAMERA_KEYS, PREVIOUS_STATE, Featurizer, object_feature_count, proprio_feature_count
from actvla.policy.prefix import PrefixPolicy
from actvla.policy.text import MINILM_DIM
from actvla.policy.tokenizer import PAD_ID
from schemas.policy import ModelConfig, PolicyConfig, PolicyInputs

TEXT, PROPRIO, OBJECT, IMAGE, READOUT = range(5)


class Block(nn.Module):
    """Pre-LN transformer block; its input `x` is the residual stream h_l."""

    def __init__(self, m: ModelConfig):
        super().__init__()
        self.n_heads = m.n_heads
        self.norm1 = nn.LayerNorm(m.d_model)
        self.qkv = nn.Linear(m.d_model, 3 * m.d_model)
        self.proj = nn.Linear(m.d_model, m.d_model)
        self.norm2 = nn.LayerNorm(m.d_model)
        self.mlp = nn.Sequential(
            nn.Linear(m.d_model, m.ff_mult * m.d_model), nn.GELU(), nn.Linear(m.ff_mult * m.d_model, m.d_model)
        )
        self.dropout = nn.Dropout(m.dropout)

    def forward(self, x: torch.Tensor, allowed: torch.Tensor, rest: Rest | None = None):
        """x (B, S, d) with `allowed` (B, S, S) -> the next residual stream; or, with `rest`, the text slots of
        each distinct instruction (U, t, d) with `allowed` (U, t, t) -> (next text slots, next rest.x)."""
        q, k, v = self._qkv(x)
        out = self._finish(x, F.scaled_dot_product_attention(q, k, v, attn_mask=allowed[:, None]))
        if rest is None:
            return out
        qr, kr, vr = self._qkv(rest.x)
        k, v = torch.cat([k[rest.rows], kr], 2), torch.cat([v[rest.rows], vr], 2)  # keys in sequence order
        return out, self._finish(rest.x, F.scaled_dot_product_attention(qr, k, v, attn_mask=rest.allowed[:, None]))

    def _qkv(self, x: torch.Tensor) -> torch.Tensor:
        b, s, d = x.shape
        return self.qkv(self.norm1(x)).view(b, s, 3, self.n_heads, d // self.n_heads).permute(2, 0, 3, 1, 4)

    def _finish(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        b, s, d = x.shape
        x = x + self.dropout(self.proj(a.transpose(1, 2).reshape(b, s, d)))
        return x + self.dropout(self.mlp(self.norm2(x)))


class Rest(NamedTuple):
    """The positions after the text slots when the text is packed: their stream (B, r, d), each row's
    distinct instruction (B,), and what they attend to (B, r, t + r): text slots first, then their own."""

    x: torch.Tensor
    rows: torch.Tensor
    allowed: torch.Tensor


class ImageEncoder(nn.Module):
    """A small CNN per camera -> grid² patch tokens (the GPU option)."""

    def __init__(self, m: ModelConfig, n_cameras: int):
        super().__init__()
        self.cnn = nn.Sequential(
            nn.Conv2d(3, 32, 5, stride=2, padding=2), nn.GELU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(64, m.d_model, 3, stride=2, padding=1), nn.AdaptiveAvgPool2d(m.image_patch_grid),
        )
        self.camera = nn.Parameter(torch.zeros(n_cameras, 1, m.d_model))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        b, c = images.shape[:2]
        feats = self.cnn(images.flatten(0, 1)).flatten(2).transpose(1, 2)  # (B·C, grid², d)
        return (feats.view(b, c, -1, feats.shape[-1]) + self.camera).flatten(1, 2)


class TextFirstModel(nn.Module):
    """A block stack over [text slots] [the model's other tokens, readout last], and its action head.

    Both of our models are one: the text slots' input embeddings (learned word embeddings, or a linear
    map of frozen MiniLM states, actvla.policy.text, plus a position per slot; the parameters keep their
    names word, text_in, text_pos in the checkpoints), the attention pattern, and the packed forward
    (text computed once per distinct instruction when it attends only to text) live here once. A
    subclass sets m, kind (TEXT = 0), blocks, norm and head, and gives its other tokens (`rest`)."""

    def add_text_inputs(self, m, vocab_size: int) -> None:
        d = m.d_model
        self.word = nn.Embedding(vocab_size, d, padding_idx=PAD_ID) if m.text_encoder == "words" else None
        self.text_in = nn.Linear(MINILM_DIM, d) if m.text_encoder == "minilm" else None
        self.text_pos = nn.Parameter(torch.randn(m.max_text_len, d) * 0.02)

    def text_embeddings(self, inputs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        text = self.word(inputs["text"]) if self.word is not None else self.text_in(inputs["text_emb"])
        return text + self.text_pos

    def text_tokens(self, inputs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        return self.text_embeddings(inputs) + self.kind.weight[TEXT]

    def rest(self, inputs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """The tokens after the text slots (B, r, d), the readout last, and which of them hold a token (B, r)."""
        raise NotImplementedError

    @property
    def packs_text(self) -> bool:
        """Whether the text slots are computed once per distinct instruction (text attends only to text)."""
        return self.m.text_attends_to == "text"

    def text_rows(self, inputs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(first row of each distinct instruction (U,), each row's distinct instruction (B,))."""
        key = inputs["text"] if "text" in inputs else inputs["text_emb"].flatten(1)
        _, rows = torch.unique(key, dim=0, return_inverse=True)
        first = torch.full((int(rows.max()) + 1,), len(rows), dtype=torch.long)
        return first.scatter_reduce(0, rows, torch.arange(len(rows), device=rows.device), "amin"), rows

    def embed(self, inputs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(tokens (B, S, d), allowed-attention mask (B, S, S)): the whole sequence of every row."""
        text_mask = inputs["text_mask"]
        b, t = text_mask.shape
        rest, rest_valid = self.rest(inputs)
        x = torch.cat([self.text_tokens(inputs), rest], 1)
        key_ok = torch.cat([text_mask, rest_valid], 1)  # (B, S)
        s = x.shape[1]
        allowed = key_ok[:, None, :].expand(b, s, s).clone()
        allowed[:, : s - 1, s - 1] = False  # the prefix never reads the readout token
        if self.m.text_attends_to == "text":
            allowed[:, :t, t:] = False
        return x, allowed

    def forward(self, inputs: Mapping[str, torch.Tensor], full_sequence: bool = False) -> torch.Tensor:
        """Normalised action chunks (B, chunk_len, action_dim). `full_sequence`: the reference path, the text
        slots of every row: the same outputs, more tokens."""
        if full_sequence or not self.packs_text:
            x, allowed = self.embed(inputs)
            for block in self.blocks:
                x = block(x, allowed)
            return self.head(self.norm(x[:, -1])).view(-1, self.m.chunk_len, self.m.action_dim)
        first, rows = self.text_rows(inputs)
        text_mask = inputs["text_mask"]
        text = self.text_tokens({k: inputs[k][first] for k in ("text", "text_emb") if k in inputs})
        text_allowed = text_mask[first][:, None, :].expand(-1, text.shape[1], -1)
        rest, rest_valid = self.rest(inputs)
        b, r = rest_valid.shape
        allowed = torch.cat([text_mask[:, None, :].expand(b, r, -1), rest_valid[:, None, :].expand(b, r, r)], 2)
        allowed[:, : r - 1, -1] = False  # the prefix never reads the readout token
        for block in self.blocks:
            text, rest = block(text, text_allowed, Rest(x=rest, rows=rows, allowed=allowed))
        return self.head(self.norm(rest[:, -1])).view(-1, self.m.chunk_len, self.m.action_dim)


class ActVlaModel(TextFirstModel):
    def __init__(self, m: ModelConfig, vocab_size: int, n_instances: int):
        super().__init__()
        self.m = m
        d = m.d_model
        self.add_text_inputs(m, vocab_size)
        self.kind = nn.Embedding(5, d)
        self.proprio_in = nn.Linear(proprio_feature_count(m), d)
        self.object_in = nn.Sequential(nn.Linear(object_feature_count(m), d), nn.GELU(), nn.Linear(d, d))
        self.instance = nn.Embedding(n_instances + 1, d) if m.identity == "learned" else None
        self.images = ImageEncoder(m, n_cameras=2) if m.observation == "image" else None
        self.readout = nn.Parameter(torch.randn(1, d) * 0.02)
        self.blocks = nn.ModuleList(Block(m) for _ in range(m.n_layers))
        self.norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, m.chunk_len * m.action_dim)

    def identity(self, inputs: Mapping[str, torch.Tensor]) -> torch.Tensor:
        """Object identity: its category words embedded like the instruction, or a learned per-name vector."""
        if self.instance is not None:
            return self.instance(inputs["object_names"])
        if self.text_in is not None:
            return self.text_in(inputs["object_text_emb"])
        ids = inputs["object_words"]
        known = (ids != PAD_ID).unsqueeze(-1).float()
        return (self.word(ids) * known).sum(-2) / known.sum(-2).clamp(min=1.0)

    def rest(self, inputs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """The proprio, object, image and readout tokens (B, r, d), in sequence order, and which of them
        hold a token (B, r): objects may be padding."""
        b = inputs["text_mask"].shape[0]
        tokens = [
            (self.proprio_in(inputs["proprio"]) + self.kind.weight[PROPRIO]).unsqueeze(1),
            self.object_in(inputs["objects"]) + self.identity(inputs) + self.kind.weight[OBJECT],
        ]
        valid = [torch.ones(b, 1, dtype=torch.bool), inputs["object_mask"]]
        if self.images is not None:
            img = self.images(inputs["images"]) + self.kind.weight[IMAGE]
            tokens.append(img)
            valid.append(torch.ones(b, img.shape[1], dtype=torch.bool))
        tokens.append((self.readout + self.kind.weight[READOUT]).expand(b, -1, -1))
        valid.append(torch.ones(b, 1, dtype=torch.bool))
        return torch.cat(tokens, 1), torch.cat(valid, 1)

    def forward(self, inputs: Mapping[str, torch.Tensor], full_sequence: bool = False) -> torch.Tensor:
        """As TextFirstModel.forward; off the reference path the object slots that hold nothing are dropped too."""
        return super().forward(inputs if full_sequence else present_objects(inputs), full_sequence)


def present_objects(inputs: Mapping[str, torch.Tensor]) -> Mapping[str, torch.Tensor]:
    """`inputs` with the object slots narrowed to the most any row holds, each row's present objects first
    (in their order): masked slots are keys nobody reads, so dropping them changes no output."""
    mask = inputs["object_mask"]
    keep = int(mask.sum(1).max()) if mask.numel() else 0
    if keep == mask.shape[1]:
        return inputs
    order = torch.argsort((~mask).to(torch.int8), dim=1, stable=True)[:, :keep]
    rows = torch.arange(len(mask))[:, None]
    return {k: v[rows, order] if k.startswith("object") else v for k, v in inputs.items()}


class ActVlaPolicy(PrefixPolicy):
    """The `Policy` protocol over ActVlaModel: acting, text-latent capture and steering (actvla.policy.prefix)."""

    def __init__(self, config: PolicyConfig, model: ActVlaModel | None = None):
        self.config = config
        self.featurizer = Featurizer(config)
        self.model = model or ActVlaModel(config.model, len(config.vocab), len(config.instances))
        self.model.eval()

    @property
    def inputs(self) -> PolicyInputs:
        """Every object's simulator pose and instance name: privileged state."""
        m = self.config.model
        keys = ["observation.state", "observation.objects", "instances", "task"]
        keys += ["observation.joint_pos"] * m.use_joint_pos + list(CAMERA_KEYS) * (m.observation == "image")
        keys += [PREVIOUS_STATE] * m.finger_motion
        return PolicyInputs(features=tuple(keys), privileged=True, previous_state=m.finger_motion,
                            image_size=m.image_size if m.observation == "image" else None)
