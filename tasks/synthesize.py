"""Prefect side of the synthesis stage: the `steered-shard` task and the glue around actvla.synthesis.

`synthesize` (actvla) owns the rounds and the manifest; it runs in the flow's process. Each
round's ShardJobs go through `ShardFanOut`, which maps `steered-shard` over them with `.map`,
so the shards (rollout + the predicate-within-budget filter) run wherever the flow's task
runner puts them (threads, local processes, a Dask cluster), and moves a progress artifact as
shards finish; then the `synthetic-episodes` task records the round to Parquet. The
staging directory and the manifest are the cache: a rerun skips every staged or recorded
attempt, so no Prefect result cache is used.
"""
from __future__ import annotations

import threading
from pathlib import Path
from typing import Iterator

from prefect import task
from prefect.artifacts import create_progress_artifact, create_table_artifact, update_progress_artifact
from prefect.cache_policies import NO_CACHE
from prefect.futures import as_completed

from actvla.console import from_environment, progress_bars
from actvla.manifest.db import open_manifest
from actvla.manifest.synthesis import accepted_in_dataset
from actvla.policy.checkpoint import read_record
from actvla.policy.lerobot_vla.recording import recording_for
from actvla.synthesis import record_synthetic, run_shard, synthesize
from actvla.synthesis.plan import plan_compositions
from actvla.synthesis.worker import ShardResult
from schemas.recording import RecordingConfig
from schemas.synthesis import CompositionPlan, ShardJob, SynthesisReport, SynthesizeStage, TargetScope

_ONE_SHARD_AT_A_TIME = threading.Lock()


def run_one_shard_at_a_time(job: ShardJob) -> ShardResult:
    """run_shard caches its envs and policy per process: two threads must not step the same envs."""
    with _ONE_SHARD_AT_A_TIME:
        return run_shard(job)


@task(name="steered-shard", task_run_name="steered shard {job.worker}", cache_policy=NO_CACHE)
def steered_shard(job: ShardJob) -> ShardResult:
    """One shard's attempts, rolled out blind and staged (no manifest access); one at a time per process.

    Task runners pickle this function by value (cloudpickle), so it refers to the lock only through
    a module-level function, which pickles by reference."""
    from_environment()  # on a process runner: Prefect's and the libraries' lines to the entry point's log file
    return run_one_shard_at_a_time(job)


@task(name="synthetic-episodes", task_run_name="record {ood_suite}", cache_policy=NO_CACHE)
def synthetic_episodes(workspace: Path, ood_suite: str, recording: RecordingConfig, run_id: str, progress: bool) -> None:
    """The round's staged rollouts to Parquet: provenance rows, replay with cameras, the accepted ones
    into `<workspace>/datasets/<ood-suite>/synthetic` (the filter's verdicts come from the shards)."""
    record_synthetic(workspace, ood_suite, recording, run_id, progress)


class SynthesisProgress:
    """A progress artifact: accepted episodes in the dataset toward the targets of the compositions synthesized (in %)."""

    def __init__(self, workspace: Path, plans: list[CompositionPlan], scope: TargetScope | None = None):
        self.workspace, self.scope = workspace, scope
        self.targets = {p.composition_id: p.target for p in plans}
        self.accepted = self._recount()
        self.rounds = 0
        self.artifact_id = create_progress_artifact(
            progress=self.percent(), key="synthesis-progress", description=self._describe("before the first round")
        )

    def _recount(self) -> dict[str, int]:
        with open_manifest(self.workspace) as m:
            return {cid: accepted_in_dataset(m, cid, self.scope) for cid in self.targets}

    def percent(self) -> float:
        done = sum(min(self.accepted[c], t) for c, t in self.targets.items())
        return 100.0 * done / sum(self.targets.values())

    def _describe(self, when: str) -> str:
        return f"accepted {sum(self.accepted.values())} of {sum(self.targets.values())} wanted ({when})"

    def _update(self, when: str) -> None:
        update_progress_artifact(self.artifact_id, progress=self.percent(), description=self._describe(when))

    def round_started(self, jobs: list[ShardJob]) -> None:
        self.rounds += 1
        self.accepted = self._recount()  # the previous round is recorded by now
        self._update(f"round {self.rounds}: {len(jobs)} shards")

    def shard_done(self, job: ShardJob, result: ShardResult) -> None:
        self.accepted[job.plan.composition_id] += result.accepted  # blind successes; recording may still reject
        self._update(f"round {self.rounds}: shard {job.worker} done")

    def finished(self) -> None:
        self.accepted = self._recount()
        self._update(f"finished after {self.rounds} rounds")


class ShardFanOut:
    """`map_shards` for actvla.synthesis.synthesize: `steered-shard`.map over a round's jobs, results as they end."""

    def __init__(self, progress: SynthesisProgress | None = None):
        self.progress = progress

    def __call__(self, jobs: list[ShardJob]) -> Iterator[ShardResult]:
        if self.progress is not None:
            self.progress.round_started(jobs)
        futures = steered_shard.map(jobs)
        job_of = {f.task_run_id: job for f, job in zip(futures, jobs)}
        for future in as_completed(futures):
            result = future.result()
            if self.progress is not None:
                self.progress.shard_done(job_of[future.task_run_id], result)
            yield result


def synthesize_with_shards(workspace: Path, checkpoint_dir: Path, stage: SynthesizeStage) -> SynthesisReport:
    """synthesize() with its shards mapped as Prefect tasks; call it from a flow (it maps on that flow's runner)."""
    sha = read_record(checkpoint_dir).sha256
    config = recording_for(checkpoint_dir, stage.config)  # a LeRobot checkpoint's: its training data's format
    plans = plan_compositions(workspace, sha, stage.ood_suites, config, None, stage.tasks)
    progress = SynthesisProgress(workspace, plans, config.target_scope)
    report = synthesize(workspace, checkpoint_dir, stage.ood_suites, config, tasks=stage.tasks, progress=progress_bars(),
                        map_shards=ShardFanOut(progress), recorder=synthetic_episodes)
    progress.finished()
    publish_synthesis(workspace, report)
    return report


def publish_synthesis(workspace: Path, report: SynthesisReport) -> None:
    """Yield per composition and the manifest's parity view, as table artifacts."""
    create_table_artifact(
        key="synthesis-yield", description=f"steered rollouts of checkpoint {report.checkpoint_sha256[:12]}",
        table=[{"OOD suite": c.ood_suite, "composition": c.instruction, "λ": c.lam, "λ from": c.lam_source, "steering": c.steering,
                "accepted": c.accepted, "attempts": c.attempts, "yield": round(c.accepted / c.attempts, 3) if c.attempts
                else None, "in dataset": c.in_dataset, "target": c.target, "stopped": c.stopped} for c in report.compositions],
    )
    create_table_artifact(key="parity", table=parity_rows(workspace),
                          description="manifest parity view: accepted synthetic / original episodes per original suite")


def parity_rows(workspace: Path) -> list[dict]:
    with open_manifest(workspace) as m:
        rows = m.fetchall("SELECT suite, original_accepted, synthetic_accepted, ratio FROM parity")
    return [{"suite": s, "original accepted": o, "synthetic accepted": n, "ratio": None if r is None else round(r, 3)}
            for s, o, n, r in rows]
