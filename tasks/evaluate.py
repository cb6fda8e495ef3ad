"""Prefect task of the evaluation stage (thin wrapper over actvla.evaluation.evaluate), and its artifacts."""
from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task
from prefect.artifacts import (
    create_markdown_artifact, create_progress_artifact, create_table_artifact, update_progress_artifact,
)

from actvla.console import progress_bars
from actvla.evaluation import evaluate
from schemas.config import EvaluateConfig
from schemas.evaluation import EvaluationReport


@task(name="evaluation")
def evaluation(workspace: Path, checkpoint_dir: Path, cfg: EvaluateConfig) -> EvaluationReport:
    """Evaluations already in the manifest are reused; the episodes still to run move a progress artifact."""
    progress = create_progress_artifact(progress=0.0, key="evaluation-progress", description="evaluation episodes")

    def on_episode(done: int, total: int) -> None:
        update_progress_artifact(progress, progress=100.0 * done / total, description=f"episodes {done}/{total}")

    report = evaluate(workspace, checkpoint_dir, cfg.suites, cfg.tasks, cfg.preset, workers=cfg.workers,
                      progress=progress_bars(), on_episode=on_episode)
    ran = sum(r.episodes for r in report.evaluations if not r.reused)
    update_progress_artifact(progress, progress=100.0, description=f"done: {ran} episodes run, the rest reused")
    publish_evaluation(report)
    get_run_logger().info("evaluate: checkpoint %s: %s", report.checkpoint_id,
                          ", ".join(f"{s.suite} {s.success_rate:.0%}" for s in report.suites))
    return report


def publish_evaluation(report: EvaluationReport) -> None:
    """results.md with the bar plot (a file link: the UI shows the path), and the per-task rows as a table."""
    plot = (report.run_dir / "success.png").resolve()
    create_markdown_artifact(
        key="evaluation", description=f"checkpoint {report.checkpoint_id}, average {report.average_success_rate:.1%}",
        markdown=(report.run_dir / "results.md").read_text() + f"\n![success rate per suite]({plot.as_uri()})\n\n"
        f"Bar plot: `{plot}`\n",
    )
    create_table_artifact(
        key="evaluation-tasks", description=f"checkpoint {report.checkpoint_id}, preset {report.preset}",
        table=[{"suite": r.suite, "task": r.task, "seed": r.seed, "successes": r.successes, "episodes": r.episodes,
                "success rate": round(r.success_rate, 3), "reused": r.reused}
               for r in sorted(report.evaluations, key=lambda r: (r.suite, r.task, r.seed))],
    )
