"""The evaluation stage: check everything, run the missing episodes in parallel, report.

`evaluate` first resolves suites, tasks, the checkpoint and the steering and refuses bad
input before any episode runs. Evaluations already in the manifest for the same
(checkpoint sha256, suite, task, seed, preset, steering, budget) are reused, not redone.
Each finished (task, seed) is written to the manifest at once, so a killed run resumes
there. Outputs go to `<workspace>/evaluations/<run-id>/`: results.md, results.json,
success.png, videos/*.mp4 and the blind trajectories (trajectories/*.npz, replayable).
"""
from __future__ import annotations

import uuid
from collections import defaultdict
from dataclasses import replace
from pathlib import Path
from typing import Callable, Sequence

from tqdm import tqdm

from actvla.benchmarks import PACKAGED_SUITES
from actvla.evaluation.protocol import EpisodeJob, episode_jobs, step_budget
from actvla.evaluation.results import average, bar_plot, markdown, suite_results, write_text
from actvla.evaluation.scenes import check_held_out
from actvla.evaluation.steering import load_latents, resolve_steering
from actvla.evaluation.videos import pick_for_videos, render_video
from actvla.evaluation.workers import WorkerSetup, run_episodes
from actvla.manifest.db import open_manifest
from actvla.manifest.episodes import code_version
from actvla.manifest.evaluations import evaluation_id, get_evaluation, record_evaluation
from actvla.policy.checkpoint import load_policy, read_record
from actvla.policy.controller import checked_n_execute
from actvla.sim.scene_id import scene_fingerprint
from actvla.sim.suites import load_suite
from actvla.trajectories import save_trajectory
from actvla.workspace import compositions_dir
from schemas.episode import Trajectory
from schemas.evaluation import (
    EpisodeResult, EvalPreset, EvaluationReport, SteeringSpec, TaskEvaluation, TaskSteering, get_eval_preset,
)
from schemas.policy import CheckpointRecord
from schemas.suite import SuiteSpec, TaskSpec

VIDEO_SIZE = 256
ENVS_PER_WORKER = 1  # lockstep envs per worker; 1: this policy's forward is cheap beside the physics (docs/benchmarks.md)


def evaluations_dir(workspace: Path) -> Path:
    return Path(workspace) / "evaluations"


def resolve_suite(workspace: Path, name: str) -> SuiteSpec:
    """A BDDL directory, a packaged suite (the benchmark with its held-out scenes, even where the workspace
    composed a suite of that name: evaluate that one by its directory), a composed suite of the workspace
    (`compositions/<name>/`), or a LIBERO suite."""
    if Path(name).is_dir():
        return load_suite(str(Path(name).resolve()))
    if name in PACKAGED_SUITES:
        return load_suite(name)
    composed = compositions_dir(workspace, name)
    if composed.is_dir():
        return load_suite(str(composed.resolve()))
    try:
        return load_suite(name)
    except ValueError as exc:
        raise ValueError(f"{exc}; nor is there a composed suite at {composed} (run `actvla compose` first)") from None


def select_tasks(suites: list[SuiteSpec], tasks: Sequence[str] | None) -> list[tuple[SuiteSpec, list[TaskSpec]]]:
    """Every task of every suite, or the named ones (each must be in some suite)."""
    if not tasks:
        return [(s, list(s.tasks)) for s in suites]
    chosen: dict[str, list[TaskSpec]] = defaultdict(list)
    for name in tasks:
        found = [(s, t) for s in suites for t in s.tasks if name.strip().lower() in (t.instruction, t.name)]
        if not found:
            if len(suites) == 1:
                suites[0].task(name)  # raises, listing the suite's tasks
            raise ValueError(f"unknown task {name!r}: not in any of the suites {[s.name for s in suites]}")
        for s, t in found:
            if t not in chosen[s.name]:
                chosen[s.name].append(t)
    return [(s, chosen[s.name]) for s in suites if chosen[s.name]]


def _check_instructions(policy, instructions: set[str]) -> None:
    for text in sorted(instructions):
        policy.featurizer.text.check(text)  # raises when the instruction is longer than the model's text slots


def evaluate(
    workspace: Path,
    checkpoint_dir: Path,
    suites: Sequence[str],
    tasks: Sequence[str] | None = None,
    preset: str | EvalPreset = "default",
    steering: SteeringSpec | None = None,
    *,
    workers: int = 2,
    progress: bool = True,
    on_episode: Callable[[int, int], None] | None = None,
    allow_scene_overlap: bool = False,
    envs_per_worker: int = ENVS_PER_WORKER,
) -> EvaluationReport:
    """Evaluate a checkpoint on suites (LIBERO names, packaged suites, composed suite names or BDDL dirs).

    Refuses (SceneOverlapError) a checkpoint trained on an episode that starts from a scene of the
    evaluated tasks (actvla.evaluation.scenes), unless `allow_scene_overlap`: the report then counts them.

    `envs_per_worker`: episodes of a task each worker steps in lockstep, one batched forward per query
    (actvla.evaluation.workers); the same value gives the same episodes whatever `workers` is.

    `on_episode(done, total)` is called after every episode run (not for reused evaluations),
    e.g. to report progress to an orchestrator.

    `workers` > 1 starts spawned processes: a calling script needs the usual
    `if __name__ == "__main__":` guard, and daemonic callers (Dask workers) must pass 1.
    """
    workspace = Path(workspace)
    preset = get_eval_preset(preset)
    if workers < 1 or envs_per_worker < 1:
        raise ValueError(f"workers and envs_per_worker must be >= 1, got {workers} and {envs_per_worker}")
    if not suites:
        raise ValueError("no suites to evaluate: name at least one (e.g. libero_goal)")
    record = read_record(checkpoint_dir)
    policy = load_policy(checkpoint_dir)  # refuses a config that does not match the code, or altered weights
    selection = select_tasks([resolve_suite(workspace, s) for s in suites], tasks)
    setup, task_steering = _steering_setup(workspace, Path(checkpoint_dir), steering, selection, policy)
    setup = replace(setup, n_execute=preset.n_execute, envs_per_worker=envs_per_worker)
    absent = [str(t.bddl_path) for _, ts in selection for t in ts if not t.bddl_path.exists()]
    if absent:
        raise FileNotFoundError(f"BDDL files of the evaluated tasks are missing: {absent}")
    needed = {t.instruction for _, ts in selection for t in ts}
    needed |= {x for s in task_steering.values() for x in (s.base_a, s.base_b)}
    _check_instructions(policy, needed)
    checked_n_execute(policy, preset.n_execute, None)
    reads = policy.inputs
    del policy
    with open_manifest(workspace) as manifest:
        overlap = check_held_out(manifest, workspace, record, selection, preset, allow_overlap=allow_scene_overlap,
                                 checkpoint_dir=Path(checkpoint_dir))

    run_id = uuid.uuid4().hex[:12]
    reused, units = _plan(workspace, record, selection, preset, steering, task_steering)
    run_dir = evaluations_dir(workspace) / run_id
    run_dir.mkdir(parents=True)
    done = _run_units(workspace, units, setup, workers, run_id, run_dir, record, preset, progress, on_episode)

    rows = [*reused, *(row for row, _ in done.values())]
    videos, mismatches = _videos(selection, done, preset, run_dir)
    description = steering.describe() if steering else None
    report = _report(run_id, run_dir, record, reads, preset, description, rows, videos, mismatches, overlap)
    write_text(run_dir / "results.json", report.model_dump_json(indent=2) + "\n")
    write_text(run_dir / "results.md", markdown(report))
    bar_plot(report, run_dir / "success.png")
    return report


def _steering_setup(workspace, checkpoint_dir, spec, selection, policy) -> tuple[WorkerSetup, dict]:
    if spec is None:
        return WorkerSetup(checkpoint_dir=checkpoint_dir), {}
    resolved: dict[tuple[str, str], TaskSteering] = {}
    with open_manifest(workspace) as manifest:
        for suite, tasks in selection:
            for instruction, s in resolve_steering(manifest, workspace, spec, suite, tasks).items():
                resolved[(suite.name, instruction)] = s
    latents = None
    if spec.strategy.uses_latents:
        bases = {x for s in resolved.values() for x in (s.base_a, s.base_b)}
        latents = load_latents(spec, bases, policy.n_layers)
    return WorkerSetup(checkpoint_dir, spec, resolved, latents), resolved


class _Unit:
    """One (suite, task, seed) still to run: its id, steering key and jobs."""

    def __init__(self, evaluation_id: str, steering: str | None, lam: int | None, jobs: list[EpisodeJob]):
        self.evaluation_id = evaluation_id
        self.steering = steering
        self.lam = lam
        self.jobs = jobs
        self.trajectories: dict[int, Trajectory] = {}


def _plan(workspace, record: CheckpointRecord, selection, preset: EvalPreset, spec: SteeringSpec | None,
          task_steering: dict[tuple[str, str], TaskSteering]):
    reused: list[TaskEvaluation] = []
    units: list[_Unit] = []
    with open_manifest(workspace) as manifest:
        for suite, tasks in selection:
            for task in tasks:
                steer = task_steering.get((suite.name, task.instruction))
                description, lam = (spec.describe(), steer.lam) if spec else (None, None)
                for seed in range(preset.seeds):
                    eid = evaluation_id(record.sha256, suite.name, task.instruction, seed, preset.key(), description,
                                        lam, step_budget(task, preset))
                    known = get_evaluation(manifest, eid)
                    if known is not None:
                        reused.append(known.model_copy(update={"reused": True}))
                    else:
                        units.append(_Unit(eid, description, lam, episode_jobs(task, seed, preset)))
    return reused, units


def _run_units(workspace, units, setup, workers, run_id, run_dir, record, preset, progress, on_episode=None):
    """Run every job; each (task, seed) goes to the manifest as soon as its episodes are in."""
    by_job = {(u.jobs[0].task.suite, u.jobs[0].task.instruction, u.jobs[0].seed): u for u in units}
    done: dict[str, tuple[TaskEvaluation, _Unit]] = {}
    jobs = [j for u in units for j in u.jobs]
    bar = tqdm(total=len(jobs), desc="evaluate episodes", unit="ep", disable=not progress)
    successes = finished = 0  # finished: tqdm's own count stays 0 while it is disabled
    try:
        for job, traj in run_episodes(jobs, setup, workers):
            unit = by_job[(job.task.suite, job.task.instruction, job.seed)]
            unit.trajectories[job.episode] = traj
            save_trajectory(run_dir / "trajectories", f"{unit.evaluation_id}-{job.episode:04d}", traj)
            successes += traj.success
            bar.update(1)
            bar.set_postfix(success=f"{successes}/{bar.n}")
            finished += 1
            if on_episode is not None:
                on_episode(finished, len(jobs))
            if len(unit.trajectories) == len(unit.jobs):
                row = _row(unit, run_id, record, preset)
                with open_manifest(workspace) as manifest:
                    record_evaluation(manifest, row)
                done[unit.evaluation_id] = (row, unit)
    finally:
        bar.close()
    return done


def _row(unit: _Unit, run_id, record: CheckpointRecord, preset: EvalPreset) -> TaskEvaluation:
    first = unit.jobs[0]
    episodes = tuple(
        EpisodeResult(
            episode=j.episode, env_seed=j.env_seed, init_state_id=j.init_state_id,
            success=unit.trajectories[j.episode].success, steps=unit.trajectories[j.episode].steps,
            verdict=unit.trajectories[j.episode].verdict.value, reason=unit.trajectories[j.episode].reason,
            scene=scene_fingerprint(j.task, unit.trajectories[j.episode].init_state),
        )
        for j in unit.jobs
    )
    successes = sum(e.success for e in episodes)
    return TaskEvaluation(
        evaluation_id=unit.evaluation_id, checkpoint_id=record.checkpoint_id, checkpoint_sha256=record.sha256,
        suite=first.task.suite, task=first.task.instruction, seed=first.seed, episodes=len(episodes),
        successes=successes, success_rate=successes / len(episodes), step_budget=first.step_budget,
        steering=unit.steering, steering_lam=unit.lam, preset=preset.key(), run_id=run_id, code_version=code_version(),
        episode_results=episodes,
    )


def _videos(selection, done, preset: EvalPreset, run_dir: Path) -> tuple[list[Path], list[str]]:
    """A few replay-rendered episodes per suite, from the episodes this run rolled out."""
    videos, mismatches = [], []
    for suite, _tasks in selection:
        episodes = [(u.jobs[0].task, t) for _, u in done.values() if u.jobs[0].task.suite == suite.name
                    for _, t in sorted(u.trajectories.items())]
        for task, traj in pick_for_videos(episodes, preset.videos_per_suite):
            outcome = "success" if traj.success else "failure"
            name = f"{suite.name}__{task.name}__envseed{traj.seed}__{outcome}.mp4"
            path, problem = render_video(task, traj, run_dir / "videos" / name, image_size=VIDEO_SIZE)
            videos.append(path)
            if problem:
                mismatches.append(f"{name}: {problem}")
    return videos, mismatches


def _report(run_id, run_dir, record, reads, preset, description, rows, videos, mismatches, overlap) -> EvaluationReport:
    rows = sorted(rows, key=lambda r: (r.suite, r.task, r.seed))
    suites = suite_results(rows)
    return EvaluationReport(
        run_id=run_id, run_dir=run_dir, checkpoint_id=record.checkpoint_id, checkpoint_sha256=record.sha256,
        policy_reads=reads, preset=preset.key(), steering=description, evaluations=tuple(rows), suites=tuple(suites),
        average_success_rate=average(suites), videos=tuple(videos), replay_mismatches=tuple(mismatches),
        scene_overlap=overlap,
    )
