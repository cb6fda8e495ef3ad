"""The steered rollout worker: one ShardJob -> blind trajectories staged in its own shard directory.

`run_shard` is plain Python with no manifest access (the parent, or a Prefect task mapping
it, owns the manifest), so any number of them can run at once in processes or on a Dask
cluster. Each trajectory is saved atomically as soon as its lockstep batch ends, with its
provenance (a SyntheticAttempt) as the staged file's `extra`; a worker killed mid-shard
therefore keeps every trajectory it finished, and a rerun skips them. Attempt k of a
(composition, λ) always has the same seed, init state and uid.
"""
from __future__ import annotations

import os
import socket
import time
from pathlib import Path

import torch
from pydantic import BaseModel

from actvla.latents import read_latent_file
from actvla.policy.checkpoint import load_policy
from actvla.policy.controller import env_options
from actvla.sim.env import LiberoEnv
from actvla.sim.scene_id import check_training_seed
from actvla.sim.suites import load_init_states, load_suite
from actvla.steering import Steered, strategy_of
from actvla.synthesis.lockstep import BatchController, ScriptedBatch, Start, lockstep_rollouts
from actvla.trajectories import episode_uid, save_trajectory
from actvla.workspace import compositions_dir, runs_dir
from schemas.episode import Origin
from schemas.suite import TaskSpec
from schemas.steering import Strategy
from schemas.synthesis import CompositionPlan, ShardJob, SynthesisConfig, SyntheticAttempt

ORIGIN = Origin.SYNTHETIC


class ShardResult(BaseModel):
    worker: str
    paths: list[Path]
    attempts: int
    accepted: int
    steps: int
    wall_s: float


def staging_root(workspace: Path, ood_suite: str) -> Path:
    """`<workspace>/runs/staged/<ood-suite>/synthetic/<worker>/<uid>.npz`: one directory per shard."""
    return runs_dir(workspace) / "staged" / ood_suite / ORIGIN.value


def attempt_start(cfg: SynthesisConfig, k: int, n_init: int | None) -> tuple[int, int]:
    """(env seed, init_state_id) of attempt k: start index j = cfg.seed + k gives env seed j and init
    state j mod N (-1 = placements sampled from the seed), so a config that starts at another seed
    also starts from other init states. Seeds stay below those kept for evaluation (actvla.sim.scene_id)."""
    j = check_training_seed(cfg.seed + k, f"synthesis attempt {k}")
    return j, (j % n_init if n_init else -1)


def attempt_uid(
    plan: CompositionPlan, checkpoint_sha256: str, cfg: SynthesisConfig, strategy: Strategy, lam: int, k: int,
    n_init: int | None,
) -> str:
    seed, init_id = attempt_start(cfg, k, n_init)
    salt = f"{checkpoint_sha256[:16]}|{cfg.steering_key(strategy)}|lam={lam}|{plan.composition_id}"
    return episode_uid(ORIGIN.value, plan.ood_suite, plan.instruction, seed, init_id, salt)


def composed_task(workspace: Path, plan: CompositionPlan) -> TaskSpec:
    return load_suite(str(compositions_dir(workspace, plan.ood_suite).resolve())).task(plan.instruction)


class _Cache:
    """Per process: the loaded policy and the envs of the last task (env builds cost ~1 s each)."""

    def __init__(self):
        self.policy_dir: Path | None = None
        self.policy = None
        self.task: tuple | None = None  # (task, env options) of the envs held
        self.envs: list[LiberoEnv] = []

    def policy_of(self, checkpoint_dir: Path):
        if self.policy_dir != Path(checkpoint_dir):
            self.policy, self.policy_dir = load_policy(checkpoint_dir), Path(checkpoint_dir)
        return self.policy

    def envs_of(self, task: TaskSpec, n: int, options: dict) -> list[LiberoEnv]:
        """`n` envs of `task` built with `options` (LiberoEnv keywords: cameras for a policy that reads them)."""
        key = (task, tuple(sorted(options.items())))
        if self.task != key:
            self.close()
            self.task = key
        while len(self.envs) < n:
            self.envs.append(LiberoEnv(task, **options))
        return self.envs[:n]

    def close(self) -> None:
        for env in self.envs:
            env.close()
        self.envs, self.task = [], None


_CACHE = _Cache()


def run_shard(job: ShardJob) -> ShardResult:
    """Roll out the job's attempts (indices of its (composition, λ) sequence) in lockstep groups; stage each."""
    threads = torch.get_num_threads()
    torch.set_num_threads(job.cfg.torch_threads)
    try:
        return _run_shard(job)
    finally:
        torch.set_num_threads(threads)


def _run_shard(job: ShardJob) -> ShardResult:
    started = time.perf_counter()
    cfg, plan = job.cfg, job.plan
    task = composed_task(job.workspace, plan)
    init = load_init_states(task)
    n_init = None if init is None else len(init)
    budget = cfg.step_budget or task.step_budget
    directory = staging_root(job.workspace, plan.ood_suite) / job.worker
    controller = _controller(job, task)
    worker = f"{job.worker}@{socket.gethostname()}:{os.getpid()}"
    todo = [k for k in job.attempts if not (directory / f"{_uid(job, k, n_init)}.npz").exists()]
    paths = [directory / f"{_uid(job, k, n_init)}.npz" for k in job.attempts if k not in todo]
    accepted = steps = 0
    options = env_options(_CACHE.policy_of(job.checkpoint_dir)) if cfg.driver == "policy" else {}
    for group in _groups(todo, cfg.envs_per_worker):
        envs = _CACHE.envs_of(task, len(group), options)
        starts = []
        for k in group:
            seed, init_id = attempt_start(cfg, k, n_init)
            starts.append(Start(seed, None if init is None else init[init_id], init_id))
        for k, traj in zip(group, lockstep_rollouts(envs, controller, starts, budget)):
            uid = _uid(job, k, n_init)
            extra = SyntheticAttempt(
                episode_uid=uid, composition_id=plan.composition_id, ood_suite=plan.ood_suite, task=plan.instruction,
                base_a=plan.base_a, base_b=plan.base_b, latent_a=plan.latent_a, latent_b=plan.latent_b, lam=job.lam,
                phase=job.phase, attempt=k, checkpoint_sha256=job.checkpoint_sha256, steering=cfg.steering_key(job.strategy),
                seed=traj.seed, init_state_id=traj.init_state_id, worker=worker, verdict=traj.verdict.value,
                reason=traj.reason,
            )
            paths.append(save_trajectory(directory, uid, traj, extra.model_dump(mode="json")))
            accepted += traj.success
            steps += traj.steps
    return ShardResult(worker=worker, paths=paths, attempts=len(todo), accepted=accepted, steps=steps,
                       wall_s=time.perf_counter() - started)


def _uid(job: ShardJob, k: int, n_init: int | None) -> str:
    return attempt_uid(job.plan, job.checkpoint_sha256, job.cfg, job.strategy, job.lam, k, n_init)


def _groups(items: list[int], size: int) -> list[list[int]]:
    return [items[i:i + size] for i in range(0, len(items), size)]


def _controller(job: ShardJob, task: TaskSpec) -> BatchController:
    if job.cfg.driver == "scripted":
        return ScriptedBatch()
    plan = job.plan
    latents = None
    if job.strategy.uses_latents:
        latents = tuple(read_latent_file(job.workspace / path)[1] for path in (plan.latent_a_path, plan.latent_b_path))
    steered = Steered(task.instruction, plan.base_a, plan.base_b, job.lam, latents, plan.relabel)
    return strategy_of(job.strategy).batch(_CACHE.policy_of(job.checkpoint_dir), steered)


def close_worker() -> None:
    """Close this process's cached envs (the pool's processes exit with theirs)."""
    _CACHE.close()
