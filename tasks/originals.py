"""Prefect tasks of the originals stage (thin wrappers over actvla.originals)."""
from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task

from actvla import originals
from actvla.console import progress_bars
from actvla.recording.staged import record_staged
from actvla.trajectories import staged
from schemas.config import AttemptOutcome, OriginalsConfig
from schemas.episode import EpisodeAttempt
from schemas.suite import SuiteSpec, TaskSpec


@task(name="select-tasks")
def select_tasks(cfg: OriginalsConfig) -> tuple[SuiteSpec, list[TaskSpec], dict[str, str]]:
    return originals.select_tasks(cfg)


@task(name="known-attempts", task_run_name="known attempts of {task.name}")
def known_attempts(cfg: OriginalsConfig, task: TaskSpec) -> list[AttemptOutcome]:
    return originals.outcomes_of(cfg.workspace, task.suite, task)


@task(name="scripted-rollouts", task_run_name="scripted rollouts of {task.name}")
def scripted_rollouts(cfg: OriginalsConfig, task: TaskSpec, known: list[AttemptOutcome]) -> list[Path]:
    """Blind demonstrations of one task, staged on disk (safe to run many in parallel)."""
    return originals.stage_demonstrations(cfg, task, known, progress=False)


@task(name="leftover-staged")
def leftover_staged(cfg: OriginalsConfig, suite: SuiteSpec) -> list[Path]:
    """Trajectories a killed run staged but never recorded."""
    return list(staged(originals.staging_dir(cfg.workspace, suite.name)))


@task(name="recorded-originals")
def recorded_originals(cfg: OriginalsConfig, suite: SuiteSpec, paths: list[Path], run_id: str) -> list[EpisodeAttempt]:
    """Replay with cameras, verify, write the dataset and the manifest (one writer per dataset)."""
    return record_staged(cfg.workspace, suite, originals.ORIGIN, set(paths), cfg.recording, run_id,
                        progress=progress_bars())


@task(name="originals-report")
def originals_report(cfg: OriginalsConfig, suite: SuiteSpec, tasks: list[TaskSpec], skipped: dict[str, str], run_id: str):
    report = originals.summarize(cfg, suite, tasks, skipped, run_id)
    get_run_logger().info("originals %s: %d accepted of %d attempts over %d tasks", suite.name,
                          sum(t.accepted for t in report.tasks), sum(t.attempts for t in report.tasks), len(report.tasks))
    return report
