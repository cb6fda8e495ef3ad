"""Prefect task of the training stage (thin wrapper over actvla.policy.train)."""
from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task

from actvla.console import progress_bars
from actvla.policy.train import train
from actvla.workspace import dataset_roots
from schemas.config import TrainConfig
from schemas.policy import CheckpointRecord


@task(name="trained-checkpoint")
def trained_checkpoint(workspace: Path, cfg: TrainConfig) -> CheckpointRecord:
    """Train the configured recipe on the workspace's datasets of its origins (or find the identical checkpoint)."""
    roots = dataset_roots(workspace, cfg.origins)
    record = train(workspace, roots, cfg.recipe, cfg.seed, progress=progress_bars(),
                   allow_imbalance=cfg.allow_imbalance)
    get_run_logger().info("train: checkpoint %s (loss %.4f, %d episodes)", record.checkpoint_id, record.final_loss,
                          record.episodes)
    return record
