"""Flow `synthesize`: steered rollouts of composed tasks, filtered and recorded up to parity
(deployment `synthesize/default`).

The runner is a parameter, and a flow's task runner is fixed when it is called, so the rounds
run in the subflow `steered-rounds` built with that runner (flows.runners.with_runner); its
process owns the manifest and the recording, the mapped `steered-shard` tasks go wherever the
runner puts them.
"""
from __future__ import annotations

from pathlib import Path

from prefect import flow, get_run_logger

from actvla.manifest.checkpoints import newest_checkpoint
from flows.runners import with_runner
from schemas.runner import RunnerConfig
from schemas.synthesis import SynthesisReport, SynthesizeStage
from tasks.synthesize import synthesize_with_shards


@flow(name="synthesize")
def synthesize_flow(
    workspace: Path = Path("workspace"),
    stage: SynthesizeStage = SynthesizeStage(),
    checkpoint_dir: Path | None = None,
    runner: RunnerConfig = RunnerConfig(),
) -> SynthesisReport:
    """Steer `checkpoint_dir` (default: the workspace's newest checkpoint) on the stage's compositions."""
    workspace = Path(workspace).resolve()  # shards on other processes or hosts need absolute paths
    checkpoint = Path(checkpoint_dir or newest_checkpoint(workspace)).resolve()
    return with_runner(steered_rounds, runner)(workspace, checkpoint, stage)


@flow(name="steered-rounds")
def steered_rounds(workspace: Path, checkpoint_dir: Path, stage: SynthesizeStage) -> SynthesisReport:
    report = synthesize_with_shards(workspace, checkpoint_dir, stage)
    get_run_logger().info("synthesize: %s", synthesis_summary(report))
    return report


def synthesis_summary(report: SynthesisReport) -> str:
    accepted = sum(c.accepted for c in report.compositions)
    attempts = sum(c.attempts for c in report.compositions)
    parity = ", ".join(f"{s} {'–' if r is None else f'{r:.2f}'}" for s, r in report.parity.items())
    return f"{accepted} accepted of {attempts} attempts over {len(report.compositions)} compositions; parity {parity}"
