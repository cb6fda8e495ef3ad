"""Prefect tasks of the headline comparison (thin wrappers over actvla.headline.run), named after what they produce."""
from __future__ import annotations

from prefect import task

from actvla.audit import audit
from actvla.headline import run
from actvla.headline.results import headline_results, write_headline
from schemas.evaluation import EvalPreset, EvaluationReport, SteeringSpec
from schemas.headline import HeadlineConfig
from schemas.policy import CheckpointRecord
from schemas.synthesis import IterationsReport, SynthesisConfig


@task(name="subsets")
def subsets(cfg: HeadlineConfig) -> list[str]:
    return [str(p) for p in run.prepare_subsets(cfg)]


@task(name="original-checkpoint")
def original_checkpoint(cfg: HeadlineConfig, seed: int) -> CheckpointRecord:
    return run.original_arm(cfg, seed)


@task(name="arm-evaluation")
def arm_evaluation(cfg: HeadlineConfig, checkpoint: CheckpointRecord, tasks: dict[str, list[str]], preset: EvalPreset,
                   steering: SteeringSpec | None = None) -> EvaluationReport:
    return run.arm_evaluation(cfg, checkpoint, tasks, preset, steering)


@task(name="inference-steerings")
def inference_steerings(cfg: HeadlineConfig, checkpoint: CheckpointRecord, ood: dict[str, list[str]]) -> dict[str, SteeringSpec]:
    return run.inference_steerings(cfg, checkpoint, ood)


@task(name="synthetic-chain")
def synthetic_chain(cfg: HeadlineConfig, start: CheckpointRecord, synthesis: SynthesisConfig,
                    ood: dict[str, list[str]]) -> IterationsReport:
    return run.synthetic_chain(cfg, start, synthesis, ood)


@task(name="teacher-checkpoint")
def teacher_checkpoint(cfg: HeadlineConfig, seed: int, ood: dict[str, list[str]]) -> CheckpointRecord | None:
    return run.teacher_arm(cfg, seed, ood)


@task(name="headline-results")
def results_files(cfg: HeadlineConfig, arms: dict, chains: dict, command: str) -> dict:
    """results.json, headline.md, headline.png under `<workspace>/headline/`, with the manifest's scene overlap."""
    report = audit(cfg.workspace)
    evaluated = set(cfg.base_suites) | set(cfg.ood_suites)
    overlap = sum(o.overlapping_episodes for o in report.scene_overlap if o.suite in evaluated)
    results = headline_results(cfg, arms, chains, overlap, command)
    write_headline(cfg.workspace / "headline", results)
    return results
