"""Prefect task around the compose stage; the work itself is `actvla.compose.compose`."""
from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task
from prefect.artifacts import create_markdown_artifact

from actvla.compose import compose
from actvla.console import progress_bars
from schemas.compose import ComposeReport
from schemas.pipeline import ComposeConfig


@task(name="compose")
def compose_task(workspace: Path, config: ComposeConfig) -> ComposeReport:
    """Compose, validate and record; reruns are cheap because the manifest caches env verdicts."""
    report = compose(workspace, config.suites, config.from_table, progress=progress_bars())
    get_run_logger().info("compose: %s", report.summary())
    create_markdown_artifact(key="compose", markdown=compositions_markdown(report), description=report.summary())
    return report


def compositions_markdown(report: ComposeReport) -> str:
    """The valid compositions as a table: what later stages will roll out."""
    lines = [report.summary(), "", "| OOD suite | instruction | base A (object) | base B (target) | source |"]
    lines.append("|---|---|---|---|---|")
    for c in report.valid():
        lines.append(
            f"| {c.ood_suite} | {c.instruction} | {c.base_a.instruction} | {c.base_b.instruction} | {c.source.value} |"
        )
    return "\n".join(lines)
