"""Prefect task of act-pipeline's last stage: its arms compared (thin wrapper over actvla.pipeline_results)."""
from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task
from prefect.artifacts import create_markdown_artifact
from prefect.cache_policies import NO_CACHE

from actvla.pipeline_results import pipeline_results, results_markdown, results_summary, write_results
from schemas.evaluation import EvaluationReport
from schemas.pipeline import PipelineConfig
from schemas.policy import CheckpointRecord
from schemas.synthesis import SynthesisReport


@task(name="pipeline-results", cache_policy=NO_CACHE)  # the files are the output; a kept video is not re-rendered
def compared_arms(
    workspace: Path, cfg: PipelineConfig, start: CheckpointRecord, original: EvaluationReport,
    retrained: EvaluationReport, passes: list[SynthesisReport], seconds: dict[str, float],
) -> dict:
    """results.json, results.md, results.png and the before/after video under <workspace>/pipeline/ (`start`: arm
    (a)'s checkpoint, trained by the run or given to it)."""
    results = pipeline_results(cfg, start, original, retrained, passes, seconds)
    results = write_results(workspace, results, original, retrained)
    create_markdown_artifact(key="pipeline-results", markdown=results_markdown(results),
                             description=f"arms (a) and (c) of preset {cfg.preset}")
    get_run_logger().info("results: %s", results_summary(results))
    return results

