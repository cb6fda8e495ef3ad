"""Prefect task of the retraining stage (thin wrapper over actvla.synthesis.iterate.retrain_chain)."""
from __future__ import annotations

from pathlib import Path

from prefect import task
from prefect.cache_policies import NO_CACHE

from actvla.console import progress_bars
from actvla.synthesis.iterate import retrain_chain
from schemas.config import TrainConfig
from schemas.lerobot import LeRobotRetrainConfig
from schemas.policy import CheckpointRecord
from schemas.synthesis import ChainRetraining, SynthesisReport


@task(name="retrained-checkpoint", cache_policy=NO_CACHE)  # the checkpoints and the manifest are the cache
def retrained_checkpoint(
    workspace: Path, start: CheckpointRecord, synthesis: SynthesisReport, ood_suites: list[str], steered: list[str],
    cfg: TrainConfig, steerings: list[str], start_spec: str | None = None,
    lerobot: LeRobotRetrainConfig = LeRobotRetrainConfig(),
) -> ChainRetraining:
    """Retrain `start` on its datasets plus the rollouts the `steered` checkpoints accepted under `steerings`
    (every steering when empty), or find it trained. A LeRobot start (`start_spec`: its `lerobot:` spec, default
    its directory) is retrained by lerobot-train with its own train config and `lerobot`'s overrides."""
    return retrain_chain(workspace, start, ood_suites, steered, synthesis, progress=progress_bars(),
                         allow_imbalance=cfg.allow_imbalance, steerings=steerings, start_spec=start_spec,
                         lerobot=lerobot)
