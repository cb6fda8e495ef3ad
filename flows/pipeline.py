"""Flow `act-pipeline`: the stages of the method in order, each a subflow.

    originals -> compose -> train (or a given policy) -> evaluate
                                  -> [latents -> synthesize -> retrain] x iterations -> evaluate (retrained) -> results

train/evaluate give the original-only arm; latents of that checkpoint steer the synthesis of
the composed tasks; retrain is the same recipe on originals + synthetic, evaluated with the
same protocol; `results` compares the two arms (table, plot, a before/after video of a composed
task: actvla.pipeline_results) under `<workspace>/pipeline/`. With iterations > 1, each further
pass steers the previous pass's retrained checkpoint (notebook/results.md §14: a policy retrained on a few accepted rollouts composes far
more often), until the compositions are at parity or a retraining adds no episode. Each
retraining takes train's datasets plus the rollouts this run's passes accepted (as `actvla
iterate` does), so a rerun replays the passes exactly. Every stage is idempotent through the
manifest (uids, checkpoint ids, cached verdicts, reused evaluations and latents, attempt
tallies), so a rerun repeats no work.
Adding a stage is adding its line below (and its section to `schemas.pipeline.PipelineConfig`).
Without a server: `python -m flows.pipeline --preset smoke` (what `make pipeline` runs).
"""
from __future__ import annotations

import argparse
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from prefect import flow
from prefect.artifacts import create_markdown_artifact

from actvla.console import console
from actvla.originals import OriginalsReport
from actvla.pipeline_results import results_markdown, results_summary
from actvla.policy.checkpoint import read_record
from actvla.policy.lerobot_vla.spec import parse_spec
from actvla.policy.lerobot_vla.training import spec_like
from actvla.synthesis.iterate import chain_scope, iteration_config
from actvla.synthesis.lam import steerings
from flows._runtime import ephemeral_settings
from flows.compose import compose_flow
from flows.latents import latents_flow
from flows.originals import originals
from flows.synthesize import synthesis_summary, synthesize_flow
from flows.train import evaluate_flow, retrain_flow, train_flow
from schemas.evaluation import EvaluationReport
from schemas.lerobot import LEROBOT_PREFIX, LeRobotRetrainConfig
from schemas.pipeline import PRESETS, PipelineConfig, PipelineReport
from schemas.policy import CheckpointRecord
from schemas.synthesis import LatentsStage, SynthesizeStage, TargetScope
from tasks.pipeline_results import compared_arms


@flow(name="act-pipeline")
def act_pipeline(config: PipelineConfig = PipelineConfig()) -> PipelineReport:
    """Run every stage of the data factory on one workspace."""
    workspace = config.workspace.resolve()
    stages: dict[str, str] = {}
    seconds: dict[str, float] = {}  # wall time per stage
    for stage in config.originals:
        with timed(seconds, "originals"):
            recorded = originals(stage.model_copy(update={"workspace": workspace}))
        seconds[f"originals {recorded.suite}"] = seconds.pop("originals")  # a BDDL directory's suite is its name
        stages[f"originals {recorded.suite}"] = originals_summary(recorded)
    with timed(seconds, "compose"):
        stages["compose"] = compose_flow(workspace, config.compose).summary()
    if config.train is None and config.policy is None:  # the later stages need a checkpoint (PipelineConfig checks)
        return _report(config, workspace, stages, seconds)
    if config.policy is not None:
        checkpoint = read_record(config.policy)
        stages["policy"] = f"checkpoint {checkpoint.checkpoint_id} ({config.policy})"
    else:
        with timed(seconds, "train"):
            checkpoint = train_flow(workspace, config.train)
        stages["train"] = checkpoint_summary(checkpoint)
    original = None
    if config.evaluate is not None:
        with timed(seconds, "evaluate"):
            original = evaluate_flow(workspace, config.evaluate, location(checkpoint, config))
        stages["evaluate"] = evaluation_summary(original)
    retrained, steered_shas, passes = None, [], []
    for i in range(1, config.iterations + 1):
        steered = checkpoint if retrained is None else retrained
        steered_shas.append(steered.sha256)
        suffix = "" if config.iterations == 1 else f" {i}"
        if config.latents is not None:
            with timed(seconds, "latents" + suffix):
                records = latents_flow(workspace, latents_stage(config), location(steered, config))
            stages["latents" + suffix] = f"{len(records)} base tasks of checkpoint {steered.checkpoint_id}"
        synthesized = None
        if config.synthesize is not None:
            scope = None if config.retrain is None else chain_scope(workspace, checkpoint, config.synthesize.ood_suites,
                                                                    steered_shas, steerings(config.synthesize.config))
            with timed(seconds, "synthesize" + suffix):
                synthesized = synthesize_flow(workspace, iteration_stage(config.synthesize, i, scope),
                                              location(steered, config), config.runner)
            stages["synthesize" + suffix] = synthesis_summary(synthesized)
            passes.append(synthesized)
        if config.retrain is None:
            break
        with timed(seconds, "retrain" + suffix):
            retraining = retrain_flow(workspace, checkpoint, synthesized, list(config.synthesize.ood_suites),
                                      steered_shas, config.retrain, list(steerings(config.synthesize.config)),
                                      start_spec=config.policy)
        retrained = retraining.checkpoint
        same = retrained.checkpoint_id == steered.checkpoint_id
        stages["retrain" + suffix] = checkpoint_summary(retrained) + (" (no new synthetic episodes)" if same else "")
        if same or retraining.at_target:
            break
    if retrained is not None and original is not None:
        with timed(seconds, "evaluate retrained"):
            evaluated = evaluate_flow(workspace, config.evaluate, location(retrained, config))
        stages["evaluate retrained"] = evaluation_summary(evaluated)
        with timed(seconds, "results"):
            results = compared_arms(workspace, config, checkpoint, original, evaluated, passes, dict(seconds))
        stages["results"] = results_summary(results)
        return _report(config, workspace, stages, seconds, results_markdown(results))
    return _report(config, workspace, stages, seconds)


@contextmanager
def timed(seconds: dict[str, float], stage: str) -> Iterator[None]:
    """Enter the wall time of the block in `seconds[stage]`."""
    start = time.monotonic()
    try:
        yield
    finally:
        seconds[stage] = time.monotonic() - start


def _report(config: PipelineConfig, workspace: Path, stages: dict[str, str], seconds: dict[str, float],
            comparison: str = "") -> PipelineReport:
    report = PipelineReport(preset=config.preset, workspace=workspace, stages=stages, seconds=seconds,
                            comparison=comparison)
    create_markdown_artifact(key="act-pipeline", markdown=report.as_markdown(), description=f"preset {config.preset}")
    return report


def iteration_stage(stage: SynthesizeStage, i: int, scope: TargetScope | None) -> SynthesizeStage:
    """Pass i steers from starts no earlier pass used, toward targets counted on this run's chain when it
    retrains (`scope`; None: on the whole dataset) (actvla.synthesis.iterate.iteration_config)."""
    return stage.model_copy(update={"config": iteration_config(stage.config, i, scope)})


def latents_stage(config: PipelineConfig) -> LatentsStage:
    """Latents for the compositions synthesize will steer (every valid one when there is no synthesize)."""
    synth = config.synthesize
    if synth is None:
        return LatentsStage(config=config.latents)
    return LatentsStage(ood_suites=synth.ood_suites, tasks=synth.tasks, config=config.latents)


def originals_summary(report: OriginalsReport) -> str:
    accepted, attempts = sum(t.accepted for t in report.tasks), sum(t.attempts for t in report.tasks)
    return f"{accepted} accepted of {attempts} attempts over {len(report.tasks)} tasks into {report.dataset_root}"


def location(record: CheckpointRecord, config: PipelineConfig) -> Path:
    """Where the stages load `record` from: its directory, as a `lerobot:` spec with the options of the run's
    `policy` (device, dtype, ...) when the run started from a LeRobot checkpoint."""
    spec = parse_spec(config.policy) if config.policy is not None else None
    return Path(record.path if spec is None else spec_like(record.path, spec))


def checkpoint_summary(record: CheckpointRecord) -> str:
    origins = sorted({Path(d.root).name for d in record.datasets})
    data = f"{record.episodes} episodes of {', '.join(origins)}"
    return f"checkpoint {record.checkpoint_id} (loss {record.final_loss:.4f}, {data})"


def evaluation_summary(report: EvaluationReport) -> str:
    return ", ".join(f"{s.suite} {s.success_rate:.0%}" for s in report.suites)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flows.pipeline", description="run act-pipeline without a server")
    p.add_argument("--preset", choices=list(PRESETS), default="default")
    p.add_argument("--workspace", type=Path, default=Path("workspace"))
    p.add_argument("--runner", choices=["threads", "processes", "dask"], help="task runner of the steered shards")
    p.add_argument("--dask-address", help="scheduler of an existing Dask cluster (with --runner dask)")
    p.add_argument("--policy", metavar="CHECKPOINT_OR_SPEC",
                   help="start from this checkpoint instead of training one, e.g. "
                   "'lerobot:/path/pretrained_model?device=cuda' (docs/lerobot_vla.md)")
    p.add_argument("--lerobot-train", action="append", default=[], metavar="KEY=VALUE",
                   help="with a 'lerobot:' --policy: depart from its own recipe in the retraining (lerobot-train "
                   "--KEY=VALUE), e.g. --lerobot-train steps=2000; repeatable")
    p.add_argument("--verbose", "-v", action="store_true",
                   help="Prefect's run logs and library output on the console too; they always go to "
                   "<workspace>/logs/pipeline.log")
    args = p.parse_args(argv)
    runner = {"kind": args.runner or ("dask" if args.dask_address else None), "address": args.dask_address}
    runner = {k: v for k, v in runner.items() if v is not None}  # the rest comes from the preset
    if args.lerobot_train and not str(args.policy or "").startswith(LEROBOT_PREFIX):
        p.error("--lerobot-train retrains a LeRobot checkpoint: give it with --policy 'lerobot:/path/pretrained_model'")
    start = {"policy": args.policy, "train": None} if args.policy else {}
    if args.lerobot_train:
        start["retrain"] = LeRobotRetrainConfig.from_arguments(args.lerobot_train)
    config = PipelineConfig(preset=args.preset, workspace=args.workspace, **({"runner": runner} if runner else {}),
                            **start)
    with console(args.workspace, "pipeline", verbose=args.verbose):  # Prefect's run logs: the log file
        with ephemeral_settings():
            report = act_pipeline(config)
        print(report.as_markdown())
    return 0


if __name__ == "__main__":
    sys.exit(main())
