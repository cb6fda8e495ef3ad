"""Flow `originals`: scripted demonstrations of a suite's tasks, mapped over tasks."""
from __future__ import annotations

from prefect import flow, unmapped
from prefect.artifacts import create_markdown_artifact
from prefect.runtime import flow_run

from actvla.originals import OriginalsReport
from schemas.config import OriginalsConfig
from tasks.originals import (
    known_attempts,
    leftover_staged,
    originals_report,
    recorded_originals,
    scripted_rollouts,
    select_tasks,
)


@flow(name="originals")
def originals(cfg: OriginalsConfig) -> OriginalsReport:
    suite, tasks, skipped = select_tasks(cfg)
    known = [known_attempts(cfg, t) for t in tasks]
    rollouts = scripted_rollouts.map(unmapped(cfg), tasks, known)
    paths = leftover_staged(cfg, suite) + [p for f in rollouts for p in f.result()]
    run_id = (flow_run.get_id() or "local")[:12]
    if paths:  # nothing staged (a rerun of a finished stage): leave the dataset untouched
        recorded_originals(cfg, suite, paths, run_id)
    report = originals_report(cfg, suite, tasks, skipped, run_id)
    create_markdown_artifact(report.as_table(), key=f"originals-{suite.name}".replace("_", "-"))
    return report
