"""Prefect task of the latents stage (thin wrapper over actvla.latents)."""
from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task
from prefect.artifacts import create_table_artifact

from actvla.latents import composition_base_tasks, extract_latents
from schemas.synthesis import LatentRecord, LatentsStage


@task(name="text-latents")
def text_latents(workspace: Path, checkpoint_dir: Path, stage: LatentsStage) -> list[LatentRecord]:
    """Mean text latents of the base tasks the selected compositions use; rows already computed are reused."""
    bases = composition_base_tasks(workspace, stage.ood_suites, stage.tasks)
    records = extract_latents(workspace, checkpoint_dir, bases, stage.config)
    get_run_logger().info("latents: %d base tasks of checkpoint %s", len(records), records[0].checkpoint_id)
    create_table_artifact(
        key="latents", description=f"mean text latents of checkpoint {records[0].checkpoint_id}",
        table=[{"suite": r.suite, "base task": r.instruction, "latent_id": r.latent_id, "episodes": len(r.episodes),
                "frames": r.frames, "file": r.path} for r in records],
    )
    return records
