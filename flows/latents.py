"""Flow `latents`: mean text latents of a checkpoint for the base tasks of the compositions
(deployment `latents/default`)."""
from __future__ import annotations

from pathlib import Path

from prefect import flow

from actvla.manifest.checkpoints import newest_checkpoint
from schemas.synthesis import LatentRecord, LatentsStage
from tasks.latents import text_latents


@flow(name="latents")
def latents_flow(
    workspace: Path = Path("workspace"), stage: LatentsStage = LatentsStage(), checkpoint_dir: Path | None = None
) -> list[LatentRecord]:
    """Latents of `checkpoint_dir`, or of the workspace's newest checkpoint."""
    return text_latents(workspace, checkpoint_dir or newest_checkpoint(workspace), stage)
