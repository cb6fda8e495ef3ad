"""The teacher: another policy's accepted composed-task rollouts, replayed with both cameras, as training data.

A MimicGen-like generator for the camera-only policy, kept apart from the paper's self-steering. The state-reading
policy (trained on the base tasks only) steered by any strategy, privileged inputs allowed (the simulator is the
generator), produced accepted synthetic episodes in a source workspace; `teach` rebuilds each one from what that
workspace recorded — its start (env seed + init state id, the composed task's BDDL in the source's compositions/)
and its dataset's actions — re-simulates it blind, re-judges success with LIBERO's predicate, and hands the
trajectory to the same staged recorder as every other origin (`actvla.recording.staged`): replayed with both
cameras at the requested size, checked bitwise against the blind re-simulation, written into
`<workspace>/datasets/<ood-suite>/teacher` one transaction per episode, with its scene fingerprint and, in the same
transaction, its provenance row in `teacher_episodes` (source workspace, source episode, checkpoint, steering).

Only episodes a policy drove are taught (steering keys `policy:...`): the scripted demonstrator run on a composed
task (`scripted:...`) is new demonstrations, which the method exists to avoid, and is refused. A replay that is not
a success (the source's actions are float32 in its dataset, a LIBERO version may place a scene otherwise, a dataset
may be damaged) is entered in the manifest with its verdict and reason and never recorded as training data. Teacher
episode uids derive from the source episode, so a rerun skips every episode already taught (or already failed).
"""
from __future__ import annotations

import hashlib
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from actvla.manifest.db import open_manifest
from actvla.manifest.teacher import taught, teacher_provenance_of
from actvla.recording.staged import record_staged, staged_for
from actvla.sim.env import LiberoEnv
from actvla.sim.rollout import ACTION_DIM
from actvla.sim.scene_id import scene_fingerprint
from actvla.sim.suites import load_init_states, load_suite
from actvla.trajectories import episode_uid, load_trajectory, save_trajectory, staged
from actvla.workspace import compositions_dir, runs_dir
from schemas.episode import Origin, Trajectory, Verdict
from schemas.recording import CAMERA_NAMES, RecordingConfig
from schemas.suite import TaskSpec
from schemas.teacher import POLICY_DRIVER, SCRIPTED_DRIVER, TeachOutcome, TeacherAttempt, TeachReport

ORIGIN = Origin.TEACHER
TEACHER_RECORDING = RecordingConfig(image_size=64)  # both cameras, at the camera presets' image size


@dataclass(frozen=True)
class SourceEpisode:
    """An accepted synthetic episode of the source workspace, as its manifest records it."""

    uid: str
    suite: str
    task: str
    seed: int
    init_state_id: int
    steps: int
    step_budget: int
    dataset_root: str
    dataset_episode_index: int
    scene: str | None
    checkpoint_sha256: str
    steering: str


def staging_root(workspace: Path, ood_suite: str, source: Path) -> Path:
    """`<workspace>/runs/staged/<ood-suite>/teacher/<source hash>/<uid>.npz`: one directory per source workspace."""
    tag = hashlib.sha1(str(Path(source).resolve()).encode()).hexdigest()[:10]
    return runs_dir(workspace) / "staged" / ood_suite / ORIGIN.value / tag


def teacher_uid(episode: SourceEpisode) -> str:
    """A teacher episode's uid: derived from its source episode (whose uid names checkpoint, steering and start),
    so a rerun, or the same episode taught from a copy of its workspace, finds it taught."""
    return episode_uid(ORIGIN.value, episode.suite, episode.task, episode.seed, episode.init_state_id, episode.uid)


def source_episodes(source: Path, ood_suite: str) -> list[SourceEpisode]:
    """The accepted synthetic episodes of `ood_suite` in the source workspace's manifest (read-only), in dataset order."""
    with open_manifest(source, read_only=True) as m:
        rows = m.fetchall(
            """SELECT e.episode_uid, e.suite, e.task, e.seed, e.init_state_id, e.steps, e.step_budget, e.dataset_root,
                      e.dataset_episode_index, e.scene, s.checkpoint_sha256, s.steering
               FROM episodes e JOIN synthetic_episodes s USING (episode_uid)
               WHERE e.verdict = 'accepted' AND e.origin = 'synthetic' AND e.suite = ?
               ORDER BY e.dataset_root, e.dataset_episode_index""",
            [ood_suite],
        )
    return [SourceEpisode(*r) for r in rows]


def refusal(episode: SourceEpisode) -> str:
    """Why an episode is not taught ('' = it is: a policy drove it)."""
    if episode.steering.startswith(POLICY_DRIVER):
        return ""
    if episode.steering.startswith(SCRIPTED_DRIVER):
        return (f"refused: driven by the scripted demonstrator ({episode.steering}), i.e. new demonstrations of a "
                "composed task, not a policy's rollout; the teacher replays policy-driven episodes only")
    return f"refused: steering key {episode.steering!r} names no policy driver (policy:...)"


def teach(
    workspace: Path, source: Path, ood_suites: Sequence[str], recording: RecordingConfig = TEACHER_RECORDING,
    *, progress: bool = True,
) -> TeachReport:
    """Replay every accepted, policy-driven synthetic episode of `ood_suites` in `source` with both cameras into
    `<workspace>/datasets/<ood-suite>/teacher`; returns what became of each (recorded, failed, refused, already)."""
    workspace, source = Path(workspace).resolve(), Path(source).resolve()
    if set(recording.cameras) != set(CAMERA_NAMES):
        raise ValueError(f"teacher episodes are replayed with both cameras ({', '.join(CAMERA_NAMES)}): they are "
                         f"training data for the camera-only policy; the recording names {recording.cameras}")
    if not ood_suites:
        raise ValueError("name at least one composed suite to teach (--ood-suite libero_goal_ood)")
    run_id = uuid.uuid4().hex[:12]
    outcomes: list[TeachOutcome] = []
    for ood in dict.fromkeys(ood_suites):
        outcomes += _teach_suite(workspace, source, ood, recording, run_id, progress)
    return TeachReport(source_workspace=str(source), run_id=run_id, outcomes=tuple(outcomes))


def _teach_suite(workspace: Path, source: Path, ood: str, recording: RecordingConfig, run_id: str,
                 progress: bool) -> list[TeachOutcome]:
    directory = compositions_dir(source, ood)
    if not directory.is_dir():
        raise ValueError(f"{source} has no composed suite {ood!r} ({directory} does not exist): name a suite "
                         "`actvla compose` wrote there, e.g. libero_goal_ood")
    suite = load_suite(str(directory.resolve()))
    episodes = source_episodes(source, ood)
    uids = {e.uid: teacher_uid(e) for e in episodes}
    with open_manifest(workspace) as m:
        done = taught(m, list(uids.values()))
    staging = staging_root(workspace, ood, source)
    todo = [e for e in episodes if not refusal(e) and uids[e.uid] not in done]
    _stage(staging, suite.task, todo, uids, source, recording)
    paths = list(staged(staging))  # this run's and what a killed run of this source staged but never recorded
    provenance = [TeacherAttempt.model_validate(load_trajectory(p)[2]) for p in paths]
    rows = {r.episode_uid: r for r in record_staged(workspace, suite, ORIGIN, paths, recording, run_id,
                                                    progress=progress, companions=teacher_provenance_of(provenance))}
    outcomes = []
    for e in episodes:
        uid = uids[e.uid]
        out = dict(ood_suite=ood, task=e.task, source_episode_uid=e.uid, source_steering=e.steering, frames=e.steps)
        if why := refusal(e):
            outcomes.append(TeachOutcome(**out, status="refused", reason=why))
        elif uid in done:
            verdict, reason = done[uid]
            outcomes.append(TeachOutcome(**out, status="already", episode_uid=uid, verdict=verdict, reason=reason))
        elif uid in rows:
            row = rows[uid]
            ok = row.verdict == Verdict.ACCEPTED
            outcomes.append(TeachOutcome(**out, status="recorded" if ok else "failed", episode_uid=uid,
                                         verdict=row.verdict.value, reason=row.reason))
        else:  # discarded by the recorder: staged by a run with another recording configuration
            outcomes.append(TeachOutcome(**out, status="failed", episode_uid=uid, reason=(
                "not recorded: a run with another recording configuration had staged it (discarded); rerun")))
    return outcomes


def _stage(directory: Path, task_of, todo: list[SourceEpisode], uids: dict[str, str], source: Path,
           recording: RecordingConfig) -> None:
    """Rebuild each episode's trajectory blind and stage it, with its provenance as the staged file's `extra`."""
    actions = _dataset_actions(source, todo)
    envs: dict[str, LiberoEnv] = {}
    try:
        for e in todo:
            uid = uids[e.uid]
            path = directory / f"{uid}.npz"
            if path.exists() and staged_for(path, recording):
                continue  # staged by a killed run: recorded below
            task = task_of(e.task)
            if task.instruction not in envs:
                envs[task.instruction] = LiberoEnv(task)
            traj = rebuild(envs[task.instruction], task, e, actions.get(e.uid))
            extra = TeacherAttempt(
                episode_uid=uid, ood_suite=e.suite, task=e.task, source_workspace=str(source),
                source_episode_uid=e.uid, source_checkpoint_sha256=e.checkpoint_sha256, source_steering=e.steering,
                seed=e.seed, init_state_id=e.init_state_id, verdict=traj.verdict.value, reason=traj.reason,
            )
            save_trajectory(directory, uid, traj, extra.model_dump(mode="json"))
    finally:
        for env in envs.values():
            env.close()


def rebuild(env: LiberoEnv, task: TaskSpec, e: SourceEpisode, actions: np.ndarray | str | None) -> Trajectory:
    """The source episode re-simulated blind from its recorded start with its dataset's actions; accepted only if
    LIBERO's predicate holds after the last one. `actions`: (T, 7), or why they could not be read."""
    def failed(verdict: Verdict, reason: str, start=np.zeros(0), acts=np.zeros((0, ACTION_DIM)), final=np.zeros(0)):
        return Trajectory(suite=e.suite, task=e.task, seed=e.seed, init_state_id=e.init_state_id, init_state=start,
                          actions=acts, final_state=final, success=False, step_budget=e.step_budget,
                          verdict=verdict, reason=f"teacher replay: {reason}")

    if not isinstance(actions, np.ndarray):
        return failed(Verdict.EXCEPTION, actions or f"no frames of episode {e.dataset_episode_index} in "
                      f"{e.dataset_root} of the source")
    if len(actions) != e.steps:
        return failed(Verdict.EXCEPTION, f"the source dataset holds {len(actions)} frames of episode "
                      f"{e.dataset_episode_index}, its manifest {e.steps}")
    try:
        init = None
        if e.init_state_id >= 0:
            states = load_init_states(task)
            if states is None or e.init_state_id >= len(states):
                return failed(Verdict.EXCEPTION, f"init state {e.init_state_id} of {task.bddl_path} is not there")
            init = states[e.init_state_id]
        _, start = env.reset(e.seed, init)
        scene = scene_fingerprint(task, start)
        if e.scene is not None and scene != e.scene:
            return failed(Verdict.FAILED, f"the start at seed {e.seed} is another scene than the source episode's "
                          f"({scene} vs {e.scene}): another LIBERO or BDDL?", start)
        for action in actions:
            env.step(action)
        final = env.sim_state()
        if not env.check_success():
            return failed(Verdict.FAILED, f"the source's {len(actions)} actions do not succeed when re-simulated: "
                          f"{env.over_budget_reason(len(actions))}", start, actions, final)
    except Exception as exc:  # a broken episode is a reported outcome, not a crash of the stage
        return failed(Verdict.EXCEPTION, f"{type(exc).__name__}: {exc}")
    return Trajectory(suite=e.suite, task=e.task, seed=e.seed, init_state_id=e.init_state_id, init_state=start,
                      actions=actions, final_state=final, success=True, step_budget=e.step_budget,
                      verdict=Verdict.ACCEPTED)


def _dataset_actions(source: Path, episodes: list[SourceEpisode]) -> dict[str, np.ndarray | str]:
    """{source uid: (T, 7) float64 actions of its dataset episode in frame order, or why they could not be read}."""
    out: dict[str, np.ndarray | str] = {}
    by_root: dict[str, list[SourceEpisode]] = {}
    for e in episodes:
        by_root.setdefault(e.dataset_root, []).append(e)
    for rel, group in by_root.items():
        root = source / rel
        files = sorted((root / "data").glob("chunk-*/*.parquet"))
        if not files:
            out.update({e.uid: f"the source dataset {root} has no data files" for e in group})
            continue
        try:
            table = pq.ParquetDataset([str(f) for f in files]).read(columns=["episode_index", "frame_index", "action"])
        except (OSError, pa.ArrowException) as exc:
            out.update({e.uid: f"cannot read {root}: {exc}" for e in group})
            continue
        for e in group:
            rows = table.filter(pc.equal(table.column("episode_index"), e.dataset_episode_index))
            if len(rows) == 0:
                continue
            rows = rows.take(pc.sort_indices(rows, [("frame_index", "ascending")]))
            values = rows.column("action").combine_chunks().values.to_numpy(zero_copy_only=False)
            out[e.uid] = np.asarray(values, dtype=np.float64).reshape(len(rows), ACTION_DIM)
    return out
