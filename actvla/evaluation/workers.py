"""Episode workers: each loads the checkpoint once and builds its envs once per task.

`run_episodes` yields (job, trajectory) as episodes finish. Consecutive jobs of one task run in
lockstep batches of `WorkerSetup.envs_per_worker` envs, one batched policy forward per query
(actvla.synthesis.lockstep, as synthesis does); a batch of one is a plain rollout. The batches
depend only on the job list, so any number of workers rolls out the same episodes. With one
worker it runs in this process; with more it uses a spawn-context process pool
(`actvla.process_pool`), each process holding one `EpisodeRunner` made by the pool initializer.
Episodes run blind; rendering happens later, by replay, for the few videos.
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from actvla.evaluation.protocol import EpisodeJob
from actvla.evaluation.steering import make_batch_controller, make_controller
from actvla.policy.checkpoint import load_policy
from actvla.policy.controller import env_options
from actvla.process_pool import spawn_pool
from actvla.sim.env import LiberoEnv
from actvla.sim.rollout import rollout
from actvla.sim.suites import load_init_states
from actvla.synthesis.lockstep import Start, lockstep_rollouts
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
    envs_per_worker: int = 1  # episodes of one task stepped in lockstep


class EpisodeRunner:
    """Runs batches of episode jobs with one loaded policy and the envs of the current task."""

    def __init__(self, setup: WorkerSetup):
        self.setup = setup
        self.policy = load_policy(setup.checkpoint_dir)
        self._envs: list[LiberoEnv] = []
        self._task = None
        self._init: np.ndarray | None = None

    def _envs_for(self, task, n: int) -> list[LiberoEnv]:
        if self._task != task:
            self.close()
            self._task, self._init = task, load_init_states(task)
        while len(self._envs) < n:
            self._envs.append(LiberoEnv(task, **env_options(self.policy)))
        return self._envs[:n]

    def run(self, jobs: list[EpisodeJob]) -> list[Trajectory]:
        """The trajectories of a batch of jobs of one task, in lockstep (one episode: a plain rollout)."""
        first = jobs[0]
        envs = self._envs_for(first.task, len(jobs))
        steer = (self.setup.task_steering or {}).get((first.task.suite, first.task.instruction))
        args = (self.policy, first.task.instruction, self.setup.steering, steer, self.setup.latents)
        torch.manual_seed(first.env_seed)  # any policy noise follows the batch's first episode seed
        starts = [Start(j.env_seed, None if j.init_state_id < 0 else self._init[j.init_state_id], j.init_state_id)
                  for j in jobs]
        if len(jobs) == 1:
            s = starts[0]
            return [rollout(envs[0], make_controller(*args, n_execute=self.setup.n_execute), seed=s.seed,
                            init_state=s.init_state, init_state_id=s.init_state_id, step_budget=first.step_budget)]
        controller = make_batch_controller(*args, n_execute=self.setup.n_execute)
        return lockstep_rollouts(envs, controller, starts, first.step_budget)

    def close(self) -> None:
        for env in self._envs:
            env.close()
        self._envs, self._task = [], None


def batches(jobs: list[EpisodeJob], size: int) -> list[list[EpisodeJob]]:
    """Consecutive jobs of one task and budget, `size` at a time."""
    out: list[list[EpisodeJob]] = []
    for job in jobs:
        last = out[-1] if out else None
        if last and len(last) < size and (last[0].task, last[0].step_budget) == (job.task, job.step_budget):
            last.append(job)
        else:
            out.append([job])
    return out


_RUNNER: EpisodeRunner | None = None


def _init_worker(setup: WorkerSetup) -> None:
    global _RUNNER
    torch.set_num_threads(setup.torch_threads)
    _RUNNER = EpisodeRunner(setup)


def _run_in_worker(batch: list[EpisodeJob]) -> list[tuple[EpisodeJob, Trajectory]]:
    return list(zip(batch, _RUNNER.run(batch)))


def run_episodes(
    jobs: Iterable[EpisodeJob], setup: WorkerSetup, workers: int
) -> Iterator[tuple[EpisodeJob, Trajectory]]:
    """(job, trajectory) for every job, in completion order."""
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    work = batches(list(jobs), setup.envs_per_worker)
    if not work:
        return
    if workers == 1:
        threads = torch.get_num_threads()
        torch.set_num_threads(setup.torch_threads)
        runner = EpisodeRunner(setup)
        try:
            for batch in work:
                yield from zip(batch, runner.run(batch))
        finally:
            runner.close()
            torch.set_num_threads(threads)
        return
    with spawn_pool(min(workers, len(work)), _init_worker, (setup,)) as pool:
        # a bounded window in job order: a worker never returns to a task it left (one env build each)
        pending, queue = set(), iter(work)
        for batch in queue:
            pending.add(pool.submit(_run_in_worker, batch))
            if len(pending) >= 2 * workers:
                break
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for future in done:
                yield from future.result()
                nxt = next(queue, None)
                if nxt is not None:
                    pending.add(pool.submit(_run_in_worker, nxt))
