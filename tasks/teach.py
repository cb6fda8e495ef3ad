"""Prefect task of the teacher stage (thin wrapper over actvla.teacher)."""
from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task
from prefect.artifacts import create_table_artifact

from actvla.teacher import TEACHER_RECORDING, teach
from schemas.recording import RecordingConfig
from schemas.teacher import TeachReport


@task(name="teach")
def teach_task(workspace: Path, source: Path, ood_suites: list[str],
               recording: RecordingConfig = TEACHER_RECORDING) -> TeachReport:
    """Another workspace's accepted policy rollouts of composed tasks, replayed with both cameras as teacher data."""
    report = teach(workspace, source, ood_suites, recording, progress=False)
    get_run_logger().info("teacher: %d recorded, %d failed, %d refused, %d already taught", report.count("recorded"),
                          report.count("failed"), report.count("refused"), report.count("already"))
    create_table_artifact(
        key="teacher", description=f"teacher replays of {report.source_workspace}",
        table=[o.model_dump(mode="json") for o in report.outcomes],
    )
    return report
