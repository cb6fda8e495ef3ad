"""The camera-only VLA: a π0-like prefix of text, state and image tokens, and an action readout.

Sequence: [text slots (max_text_len)] [state] [camera 0: keypoint token, grid² patch tokens]
[camera 1: …] [readout]. Each camera has its own small CNN (the agentview and the wrist view
look nothing alike), encoded without the instruction, as π0's vision tower is; the spatial
softmax gives one token of keypoint coordinates, an average pool the patch tokens. The
prefix attends bidirectionally within itself (text positions only to text unless
text_attends_to='all'); the readout attends to everything and nothing attends to it; its
final state is mapped to the whole action chunk. The blocks, the text slots and the packed
forward (text once per distinct instruction when it reads only text: 20 of the 32 positions of
a row) are the state-reading model's, so capture and steering are the same forward pre-hooks
(actvla.policy.prefix).
"""
from __future__ import annotations

from typing import Mapping

import torch
import torch.nn.functional as F
from torch import nn

from actvla.policy.actvla_vla.modeling_actvla_vla import Block, TextFirstModel
from actvla.policy.camera_vla.configuration_camera_vla import CAMERA_KEYS, OBSERVATION_KEYS
from actvla.policy.camera_vla.processing_camera_vla import CameraFeaturizer
from actvla.policy.prefix import PrefixPolicy
from schemas.policy import CameraModelConfig, PolicyConfig, PolicyInputs

TEXT, STATE, IMAGE, READOUT = range(4)


class CameraEncoder(nn.Module):
    """One camera's (B, 3, H, W) image -> (B, 1 + grid², d): a keypoint token, then the patch tokens."""

    def __init__(self, m: CameraModelConfig):
        super().__init__()
        layers, c_in = [], 3
        for i, c in enumerate(m.cnn_channels):
            k = 5 if i == 0 else 3
            layers += [nn.Conv2d(c_in, c, k, stride=2 if i < 2 else 1, padding=k // 2),
                       nn.GroupNorm(min(8, c), c), nn.GELU()]
            c_in = c
        self.cnn = nn.Sequential(*layers)
        self.keypoint_maps = nn.Conv2d(c_in, m.keypoints, 1)
        self.keypoint_in = nn.Linear(2 * m.keypoints, m.d_model)
        self.pool = nn.AdaptiveAvgPool2d(m.image_patch_grid)
        self.patch_in = nn.Linear(c_in, m.d_model)
        self.patch_pos = nn.Parameter(torch.randn(m.image_patch_grid ** 2, m.d_model) * 0.02)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        feats = self.cnn(image - 0.5)
        maps = self.keypoint_maps(feats)
        b, k, h, w = maps.shape
        attn = maps.flatten(2).softmax(-1).view(b, k, h, w)
        ys, xs = torch.linspace(-1, 1, h, device=maps.device), torch.linspace(-1, 1, w, device=maps.device)
        keypoints = torch.stack([(attn.sum(2) * xs).sum(-1), (attn.sum(3) * ys).sum(-1)], -1)  # (B, K, 2)
        patches = self.patch_in(self.pool(feats).flatten(2).transpose(1, 2)) + self.patch_pos
        return torch.cat([self.keypoint_in(keypoints.flatten(1)).unsqueeze(1), patches], 1)


class CameraVlaModel(TextFirstModel):
    def __init__(self, m: CameraModelConfig, vocab_size: int):
        super().__init__()
        self.m = m
        d = m.d_model
        self.add_text_inputs(m, vocab_size)
        self.kind = nn.Embedding(4, d)
        self.state_in = nn.Linear(m.state_dim, d)
        self.cameras = nn.ModuleList(CameraEncoder(m) for _ in CAMERA_KEYS)
        self.camera_id = nn.Parameter(torch.zeros(len(CAMERA_KEYS), 1, d))
        self.readout = nn.Parameter(torch.randn(1, d) * 0.02)
        self.blocks = nn.ModuleList(Block(m) for _ in range(m.n_layers))
        self.norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, m.chunk_len * m.action_dim)

    def rest(self, inputs: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """The state token, each camera's tokens and the readout (B, r, d); every one holds a token."""
        images = inputs["images"]
        b = images.shape[0]
        tokens = [(self.state_in(inputs["proprio"]) + self.kind.weight[STATE]).unsqueeze(1)]
        tokens += [enc(images[:, c]) + self.camera_id[c] + self.kind.weight[IMAGE] for c, enc in enumerate(self.cameras)]
        tokens.append((self.readout + self.kind.weight[READOUT]).expand(b, -1, -1))
        x = torch.cat(tokens, 1)
        return x, torch.ones(b, x.shape[1], dtype=torch.bool, device=x.device)


def random_shift(images: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """(B, C, 3, H, W) images each moved by up to `pad` pixels (edge-replicated): the training augmentation
    that keeps a small CNN from keying on exact pixel positions."""
    if pad == 0:
        return images
    b, c, ch, h, w = images.shape
    padded = F.pad(images.flatten(0, 1), (pad, pad, pad, pad), mode="replicate")
    dx, dy = (torch.randint(0, 2 * pad + 1, (2, b * c), generator=generator))
    dx, dy = dx.to(images.device), dy.to(images.device)
    rows = (dy[:, None] + torch.arange(h, device=images.device))[:, :, None]  # (N, H, 1)
    cols = (dx[:, None] + torch.arange(w, device=images.device))[:, None, :]  # (N, 1, W)
    n = torch.arange(b * c, device=images.device)[:, None, None]
    shifted = padded.permute(0, 2, 3, 1)[n, rows, cols]  # (N, H, W, 3)
    return shifted.permute(0, 3, 1, 2).reshape(b, c, ch, h, w)


class CameraVlaPolicy(PrefixPolicy):
    """The `Policy` protocol over CameraVlaModel."""

    def __init__(self, config: PolicyConfig, model: CameraVlaModel | None = None):
        if not isinstance(config.model, CameraModelConfig):
            raise TypeError(f"CameraVlaPolicy needs a camera_vla config, not {type(config.model).__name__}")
        self.config = config
        self.featurizer = CameraFeaturizer(config)
        self.model = model or CameraVlaModel(config.model, len(config.vocab))
        self.model.eval()

    @property
    def inputs(self) -> PolicyInputs:
        return PolicyInputs(features=OBSERVATION_KEYS, privileged=False, image_size=self.config.model.image_size)
