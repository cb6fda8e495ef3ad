"""The originals stage: scripted demonstrations of base tasks, recorded as LeRobot datasets.

Two steps, so that rollouts can run in parallel while one process owns the dataset:
1. `stage_demonstrations` — blind scripted rollouts of one task, each saved as a staged
   trajectory (parallel-safe: touches no dataset and no manifest);
2. `actvla.recording.staged.record_staged` — re-simulates every staged trajectory with
   cameras on, verifies the replay bitwise, writes accepted episodes to the dataset and
   every attempt to the manifest. State-only recordings stage each rollout's frames with it
   (`FrameCapture`) and are written from those, without a replay.
Demonstrations start from placements that no evaluation scores on (actvla.sim.placements).
Attempt k of a task always uses seed `cfg.seed + k` and init state `k mod N`, and the order of
attempts depends only on the outcomes before it (`attempt_order`), so a rerun re-derives the
same uids and repeats nothing that reached the manifest.
"""
from __future__ import annotations

import uuid
from collections.abc import Generator
from pathlib import Path

from pydantic import BaseModel
from tqdm import tqdm

from actvla.demonstrator import ScriptedDemonstrator, UnsupportedTaskError, parse_goal
from actvla.demonstrator.collect import task_grasp
from actvla.demonstrator.controller import Motion
from actvla.manifest import open_manifest
from actvla.recording.staged import FrameCapture, record_staged, stamp, staged_for
from actvla.sim.env import LiberoEnv
from actvla.sim.placements import perturbed_state, resolve_placements
from actvla.sim.rollout import rollout
from actvla.sim.scene_id import check_training_seed, layout_of
from actvla.sim.suites import load_init_states, load_suite
from actvla.trajectories import episode_uid, load_trajectory, save_trajectory, staged
from actvla.workspace import dataset_root, runs_dir
from schemas.config import ActionNoise, AttemptOutcome, OriginalsConfig
from schemas.episode import Origin, Verdict
from schemas.suite import SuiteSpec, TaskSpec

ORIGIN = Origin.SCRIPTED


class TaskTally(BaseModel):
    suite: str
    task: str
    accepted: int
    attempts: int


class OriginalsReport(BaseModel):
    suite: str
    dataset_root: str
    run_id: str
    tasks: list[TaskTally]
    skipped: dict[str, str] = {}

    def as_table(self) -> str:
        lines = [f"originals of {self.suite} → {self.dataset_root} (run {self.run_id})", "",
                 "| task | accepted | attempts |", "|---|---:|---:|"]
        lines += [f"| {t.task} | {t.accepted} | {t.attempts} |" for t in self.tasks]
        lines += [f"| {task} | skipped: {why} | |" for task, why in self.skipped.items()]
        return "\n".join(lines)


REGRASPS = 2  # missed closings a demonstrator recovers from when its noise draws misses


def demonstrator_motion(noise: ActionNoise | None) -> Motion:
    """The demonstrator's motion under `noise`: one that misses grasps on purpose must also recover from them."""
    return Motion(regrasps=REGRASPS) if noise is not None and noise.grasp_miss else Motion()


def staging_dir(workspace: Path, suite: str) -> Path:
    return runs_dir(workspace) / "staged" / suite / ORIGIN.value


def select_tasks(cfg: OriginalsConfig) -> tuple[SuiteSpec, list[TaskSpec], dict[str, str]]:
    """The tasks to demonstrate; with none named, every task the demonstrator supports.

    Episodes are keyed by instruction, so a task whose instruction another scene of the suite
    shares (libero_90 has such pairs) is skipped, and refused when named.
    """
    suite = load_suite(str(cfg.suite))
    shared = suite.shared_instructions()

    def reason_against(task: TaskSpec) -> str:
        if task.instruction in shared:
            return (f"suite {suite.name!r} has several tasks with this instruction ({', '.join(shared[task.instruction])}) "
                    "and episodes are keyed by instruction: pick one scene with `actvla subset` and record that "
                    "directory (`--suite DIR`)")
        reason = unsupported_reason(task)
        return f"the scripted demonstrator cannot do it: {reason}" if reason else ""

    if cfg.tasks:
        tasks = [suite.task(t) for t in cfg.tasks]
        for task in tasks:
            reason = reason_against(task)
            if reason:
                raise ValueError(f"cannot record {task.instruction!r}: {reason}")
        return suite, tasks, {}
    tasks, skipped = [], {}
    for task in suite.tasks:
        reason = reason_against(task)
        if reason:
            skipped[task.instruction] = reason
        else:
            tasks.append(task)
    return suite, tasks, skipped


def unsupported_reason(task: TaskSpec) -> str:
    """Empty if the demonstrator can perform the task's goal, else why not."""
    with LiberoEnv(task) as env:
        try:
            parse_goal(env.inner, task.instruction)
        except UnsupportedTaskError as exc:
            return str(exc)
    return ""


def attempt(cfg: OriginalsConfig, task: TaskSpec, k: int, n_init: int | None, placements: str) -> tuple[str, int, int]:
    """(uid, seed, init_state_id) of attempt k: seed `cfg.seed + k`, init state k mod n_init (the state a
    perturbed start was shifted from)."""
    init_id = k % n_init if n_init is not None else -1
    seed = check_training_seed(cfg.seed + k, f"originals of {task.instruction!r}, attempt {k}")
    salt = cfg.noise.key if cfg.noise else ""  # noisy and clean attempts are different episodes
    if placements == "perturbed":  # a perturbed start is another scene than the shipped state it came from
        salt += "|perturbed"
    return episode_uid(ORIGIN.value, task.suite, task.instruction, seed, init_id, salt), seed, init_id


def attempt_order(n_init: int | None, tries: int) -> Generator[int, bool | None, None]:
    """Attempt indices in the order they run; `send` each one's acceptance to get the next.

    The r-th attempt at init state i is attempt i + r·n_init (its own seed). A rejected attempt
    is retried at the same init state, up to `tries` in a row, before the next state: the states
    the demonstrator fails in are the hard scenes, and moving on at once would leave them out of
    the demonstrations. Without shipped states every attempt samples its own scene.
    """
    if n_init is None:
        k = 0
        while True:
            yield k
            k += 1
    used, i = [0] * n_init, 0
    while True:
        for _ in range(tries):
            k = i + used[i] * n_init
            used[i] += 1
            if (yield k):
                break
        i = (i + 1) % n_init


def stage_demonstrations(
    cfg: OriginalsConfig, task: TaskSpec, known: list[AttemptOutcome], *, progress: bool = True
) -> list[Path]:
    """Blind-roll out attempts of one task until `cfg.episodes` are accepted; returns staged files.

    `known` are the attempts already in the manifest: they count toward the episodes and the
    attempt budget, are not redone, and steer the order as they did when they ran.
    """
    outcome = {k.episode_uid: k.accepted for k in known}
    accepted, attempts = sum(outcome.values()), len(outcome)
    directory = staging_dir(cfg.workspace, task.suite)
    init = load_init_states(task)
    placements = resolve_placements(cfg.placements, task.suite, init is not None)
    init = None if placements == "sampled" else init
    n_init = None if init is None else len(init)
    order = attempt_order(n_init, cfg.tries_per_init)
    paths: list[Path] = []
    env = grasp = None
    bar = tqdm(total=cfg.episodes, initial=min(accepted, cfg.episodes), desc=task.instruction[:40],
               disable=not progress, leave=False)
    ok = None
    try:
        while accepted < cfg.episodes:
            uid, seed, init_id = attempt(cfg, task, order.send(ok), n_init, placements)
            if uid in outcome:
                ok = outcome[uid]
                continue
            if attempts >= cfg.max_attempts:
                break
            path = directory / f"{uid}.npz"
            if path.exists() and staged_for(path, cfg.recording):  # staged by a run that died before recording it
                traj = load_trajectory(path)[1]
            else:
                if env is None:
                    env = LiberoEnv(task)
                    grasp = task_grasp(env, task)
                controller = ScriptedDemonstrator(demonstrator_motion(cfg.noise), grasp)
                if not cfg.recording.cameras:  # state-only: keep the frames, so recording need not replay
                    controller = FrameCapture(controller, env)
                start = None if init is None else init[init_id]
                if placements == "perturbed":
                    start = perturbed_state(layout_of(task), start, seed)
                traj = rollout(
                    env, controller, seed=seed, init_state=start, init_state_id=init_id,
                    step_budget=task.step_budget, noise=cfg.noise,
                )
                frames = controller.frames() if isinstance(controller, FrameCapture) else None
                save_trajectory(directory, uid, traj, frames=frames)
                stamp(path, cfg.recording, "staged")  # whatever records it later records it under this configuration
            paths.append(path)
            attempts += 1
            ok = traj.verdict == Verdict.ACCEPTED
            accepted += ok
            bar.update(int(ok))
    finally:
        bar.close()
        if env is not None:
            env.close()
    return paths


def run_originals(cfg: OriginalsConfig, *, progress: bool = True) -> OriginalsReport:
    """Both steps for every selected task, in this process (the CLI path; flows fan out instead)."""
    suite, tasks, skipped = select_tasks(cfg)
    run_id = uuid.uuid4().hex[:12]
    staged_paths: list[Path] = list(staged(staging_dir(cfg.workspace, suite.name)))
    for task in tasks:
        staged_paths += stage_demonstrations(cfg, task, outcomes_of(cfg.workspace, suite.name, task), progress=progress)
    record_staged(cfg.workspace, suite, ORIGIN, set(staged_paths), cfg.recording, run_id, progress=progress)
    return summarize(cfg, suite, tasks, skipped, run_id)


def outcomes_of(workspace: Path, suite: str, task: TaskSpec) -> list[AttemptOutcome]:
    """Attempts of one task already in the manifest (what a rerun must not redo)."""
    with open_manifest(workspace) as manifest:
        rows = manifest.fetchall(
            "SELECT episode_uid, verdict = 'accepted' FROM episodes WHERE suite = ? AND task = ? AND origin = ?",
            [suite, task.instruction, ORIGIN.value],
        )
    return [AttemptOutcome(episode_uid=uid, accepted=ok) for uid, ok in rows]


def summarize(cfg: OriginalsConfig, suite: SuiteSpec, tasks: list[TaskSpec], skipped: dict[str, str], run_id: str) -> OriginalsReport:
    tallies = []
    for task in tasks:
        known = outcomes_of(cfg.workspace, suite.name, task)
        tallies.append(TaskTally(suite=suite.name, task=task.instruction,
                                 accepted=sum(k.accepted for k in known), attempts=len(known)))
    root = dataset_root(cfg.workspace, suite.name, ORIGIN.value)
    return OriginalsReport(suite=suite.name, dataset_root=str(root), run_id=run_id, tasks=tallies, skipped=skipped)
