"""Pre/post-processors of actvla_camera: LeRobot's default scaffold (rename, batch dimension, device,
normaliser, unnormaliser, back to the CPU) with identity normalisation: the policy normalises state
and actions itself with the stats in its config (configuration_actvla_camera), and tokenises the
`task` strings, which the pipeline passes through."""
from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import PolicyAction, PolicyProcessorPipeline, make_default_pre_post_processors

from lerobot_policy_actvla.configuration_actvla_camera import ActvlaCameraConfig


def make_actvla_camera_pre_post_processors(
    config: ActvlaCameraConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    return make_default_pre_post_processors(config, dataset_stats, normalizer_device=config.device)
