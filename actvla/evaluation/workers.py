"""Episode workers: each loads the checkpoint once and builds an env once per task.

`run_episodes` yields (job, trajectory) as episodes finish. With one worker it runs in this
process; with more it uses a spawn-context process pool (`actvla.process_pool`), each
process holding one `EpisodeRunner` made by the pool initializer. Episodes run blind;
rendering happens later, by replay, for the few videos.
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from actvla.evaluation.protocol import EpisodeJob
from actvla.evaluation.steering import make_controller
from actvla.policy.checkpoint import load_policy
from actvla.process_pool import spawn_pool
from actvla.sim.env import LiberoEnv
from actvla.sim.rollout import rollout
from actvla.sim.suites import load_init_states
from schemas.episode import Trajectory
from schemas.evaluation import SteeringSpec, TaskSteering


@dataclass(frozen=True)
class WorkerSetup:
    """What every worker needs besides its jobs (sent once per process)."""

    checkpoint_dir: Path
    steering: SteeringSpec | None = None
    task_steering: dict[tuple[str, str], TaskSteering] | None = None  # (suite, instruction) -> resolved
    latents: dict[str, torch.Tensor] | None = None
    n_execute: int | None = None  # the preset's override of the checkpoint's n_execute
    torch_threads: int = 1


class EpisodeRunner:
    """Runs episode jobs with one loaded policy and the env of the current task."""

    def __init__(self, setup: WorkerSetup):
        self.setup = setup
        self.policy = load_policy(setup.checkpoint_dir)
        self._env: LiberoEnv | None = None
        self._init: np.ndarray | None = None

    def _env_for(self, job: EpisodeJob) -> LiberoEnv:
        if self._env is None or self._env.task != job.task:
            self.close()
            self._env = LiberoEnv(job.task)
            self._init = load_init_states(job.task)
        return self._env

    def run(self, job: EpisodeJob) -> Trajectory:
        env = self._env_for(job)
        key = (job.task.suite, job.task.instruction)
        steer = (self.setup.task_steering or {}).get(key)
        controller = make_controller(self.policy, job.task.instruction, self.setup.steering, steer, self.setup.latents,
                                     n_execute=self.setup.n_execute)
        torch.manual_seed(job.env_seed)  # any policy noise follows the episode's seed
        init = None if job.init_state_id < 0 else self._init[job.init_state_id]
        return rollout(
            env, controller, seed=job.env_seed, init_state=init, init_state_id=job.init_state_id,
            step_budget=job.step_budget,
        )

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None


_RUNNER: EpisodeRunner | None = None


def _init_worker(setup: WorkerSetup) -> None:
    global _RUNNER
    torch.set_num_threads(setup.torch_threads)
    _RUNNER = EpisodeRunner(setup)


def _run_in_worker(job: EpisodeJob) -> tuple[EpisodeJob, Trajectory]:
    return job, _RUNNER.run(job)


def run_episodes(
    jobs: Iterable[EpisodeJob], setup: WorkerSetup, workers: int
) -> Iterator[tuple[EpisodeJob, Trajectory]]:
    """(job, trajectory) for every job, in completion order."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    jobs = list(jobs)
    if not jobs:
        return
    if workers == 1:
        threads = torch.get_num_threads()
        torch.set_num_threads(setup.torch_threads)
        runner = EpisodeRunner(setup)
        try:
            for job in jobs:
                yield job, runner.run(job)
        finally:
            runner.close()
            torch.set_num_threads(threads)
        return
    with spawn_pool(min(workers, len(jobs)), _init_worker, (setup,)) as pool:
        # a bounded window in job order: a worker never returns to a task it left (one env build each)
        pending, queue = set(), iter(jobs)
        for job in queue:
            pending.add(pool.submit(_run_in_worker, job))
            if len(pending) >= 2 * workers:
                break
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                yield future.result()
                nxt = next(queue, None)
                if nxt is not None:
                    pending.add(pool.submit(_run_in_worker, nxt))
