"""Recording staged trajectories: replay with cameras, verify bitwise, write dataset + manifest.

Shared by every origin (scripted originals, steered synthetic rollouts, teacher replays): a rollout worker
stages blind trajectories (actvla.trajectories), and this single writer per dataset turns
them into LeRobot episodes. A replay that does not reproduce its rollout is rejected as
`replay_mismatch` and rolled back, so no dataset holds frames of an episode that did not happen.

State-only datasets skip the replay when the rollout staged its own frames (`FrameCapture`,
used by the scripted originals): the frames are then the rollout's observations themselves (a
test checks them bitwise against a replay's).
Profiled on state-only libero_spatial demos (~86 steps): the replay's `env.step`s were
~2.3 s of the ~2.5 s an episode cost, lerobot's `save_episode` ~0.25 s, our journal and
manifest row ~0.02 s; bench_recording.py measures 2.2–3.1 s per episode by replay vs ~0.2 s
from staged frames. The synthesis workers stage no frames, so their episodes are replayed.
"""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np
from pydantic import ValidationError
from tqdm import tqdm

from actvla.manifest import open_manifest
from actvla.manifest.episodes import CompanionRows, code_version, insert_attempts, register_suite
from actvla.manifest.scenes import record_evaluation_scenes
from actvla.recording.features import frame_from_obs, suite_instances
from actvla.recording.writer import EpisodeWriter
from actvla.sim.env import LiberoEnv
from actvla.sim.rollout import Replay
from actvla.sim.scene_id import published_scenes, scene_fingerprint
from actvla.trajectories import load_frames, load_trajectory
from schemas.episode import EpisodeAttempt, Origin, Trajectory, Verdict
from schemas.recording import STATE_ONLY, RecordingConfig
from schemas.suite import SuiteSpec, TaskSpec

log = logging.getLogger(__name__)


def record_staged(
    workspace: Path, suite: SuiteSpec, origin: Origin, paths: Iterable[Path], recording: RecordingConfig,
    run_id: str, *, progress: bool = True, companions: CompanionRows | None = None,
) -> list[EpisodeAttempt]:
    """Replay staged trajectories with cameras, record accepted ones, enter every attempt.

    State-only recordings take the frames staged with a trajectory instead of replaying it.
    A staged file is deleted once its attempt is in the manifest. `companions` writes other
    tables' rows about each attempt (its provenance) in the transaction of its `episodes` row."""
    paths = claim(sorted(paths), recording, run_id)
    rows: list[EpisodeAttempt] = []
    envs: dict[str, LiberoEnv] = {}
    objects = suite_instances(suite)
    with open_manifest(workspace) as manifest:
        register_suite(manifest, suite)
        published: set[str] = set()
        writer = EpisodeWriter(workspace, suite.name, origin, objects, manifest, recording)
        try:
            for path in tqdm(paths, desc=f"record {suite.name}", disable=not progress):
                uid, traj, _ = load_trajectory(path)
                if traj.task not in published:  # before the task's first row: the audit never sees it unchecked
                    _publish_scenes(manifest, suite.task(traj.task))
                    published.add(traj.task)
                attempt = _attempt(uid, traj, origin, run_id, suite.task(traj.task))
                if traj.verdict != Verdict.ACCEPTED:
                    insert_attempts(manifest, [attempt], companions)
                    rows.append(attempt)
                elif not recording.cameras and (frames := _staged_frames(path, traj, objects)) is not None:
                    rows.append(writer.write_episode(attempt, frames, companions))
                else:
                    task = suite.task(traj.task)
                    if task.instruction not in envs:
                        envs[task.instruction] = LiberoEnv(
                            task, render=bool(recording.cameras), image_size=recording.image_size,
                            render_profile=recording.render_profile,
                        )
                    env = envs[task.instruction]
                    rows.append(_record_one(writer, manifest, env, traj, attempt, objects, recording, companions))
                _unstage(path)
        finally:
            writer.close()
            for env in envs.values():
                env.close()
    return rows


def claim(paths: list[Path], recording: RecordingConfig, run_id: str) -> list[Path]:
    """The staged files this recording may record: each is stamped (a sidecar `<uid>.owner.json`) with the
    run and recording configuration that first tried to record it, before anything can refuse that run.
    Files stamped with another configuration (e.g. a camera run refused for a state-only dataset) are
    discarded, never recorded under this one; their rollouts are deterministic, so a run with that
    configuration rolls them out again."""
    mine, foreign = [], {}
    for path in paths:
        owner = _owner(path)
        if owner is None:
            stamp(path, recording, run_id)
            mine.append(path)
        elif owner["recording"] == recording.model_dump(mode="json"):
            mine.append(path)
        else:
            foreign.setdefault((owner["run_id"], json.dumps(owner["recording"])), []).append(path)
    for (run, config), dropped in foreign.items():
        log.warning("discarding %d staged attempts of run %s (recording %s): this run records with %s; a run with "
                    "that configuration rolls them out again", len(dropped), run, config,
                    recording.model_dump_json())
        for path in dropped:
            _unstage(path)
    return mine


def stamp(path: Path, recording: RecordingConfig, run_id: str) -> None:
    """Mark a staged file as work of `run_id` under `recording` (written whole, then renamed: a kill leaves no torn stamp)."""
    tmp = path.with_name(f".{path.stem}.owner.tmp")
    tmp.write_text(json.dumps({"run_id": run_id, "recording": recording.model_dump(mode="json")}))
    tmp.replace(_owner_file(path))


def staged_for(path: Path, recording: RecordingConfig) -> bool:
    """Whether a staged file may be recorded under `recording`: unstamped, or stamped with the same configuration."""
    owner = _owner(path)
    if owner is None:
        return True
    try:  # compared as configurations: a stamp written before a field existed holds that field's default
        return RecordingConfig.model_validate(owner["recording"]) == recording
    except ValidationError:
        return False


def _owner(path: Path) -> dict | None:
    owner = _owner_file(path)
    return json.loads(owner.read_text()) if owner.exists() else None


def _owner_file(path: Path) -> Path:
    return path.with_name(path.stem + ".owner.json")


def _unstage(path: Path) -> None:
    path.unlink()
    _owner_file(path).unlink(missing_ok=True)


class FrameCapture:
    """Wraps a rollout controller to keep each step's state-only frame as the rollout saw it.

    `act(obs)` is called with the observation before each action, when the simulator holds the
    same state a replay would yield with it, so these are the frames a replay would record.
    Object poses are kept for every body of the scene; the recorder maps them onto its dataset's
    object list (absent ones zero, as `object_poses` writes them).
    """

    def __init__(self, controller, env: LiberoEnv):
        self._controller, self._env = controller, env
        self._names = tuple(sorted(env.object_bodies))
        self._rows: list[dict] = []

    def reset(self, env: LiberoEnv, obs: dict) -> None:
        self._rows = []
        self._controller.reset(env, obs)

    def act(self, obs: dict):
        self._rows.append(frame_from_obs(self._env, obs, np.zeros(7), "", self._names, STATE_ONLY))
        return self._controller.act(obs)

    @property
    def gave_up(self) -> str:
        return getattr(self._controller, "gave_up", "")

    def frames(self) -> dict[str, np.ndarray]:
        """Arrays to stage with the trajectory (`save_trajectory(..., frames=...)`)."""
        def column(key: str, width: int) -> np.ndarray:
            return np.asarray([r[key] for r in self._rows], np.float32).reshape(len(self._rows), width)

        return {
            "observation.state": column("observation.state", 8),
            "observation.joint_pos": column("observation.joint_pos", 7),
            "objects": column("observation.objects", 7 * len(self._names)).reshape(len(self._rows), len(self._names), 7),
            "object_names": np.array(self._names, dtype=str),
        }


def _staged_frames(path: Path, traj: Trajectory, objects: tuple[str, ...]) -> Iterator[dict] | None:
    """The frames staged with `traj`, in the dataset's layout; None (replay instead) if there are none."""
    staged = load_frames(path)
    if staged is None or len(staged["observation.state"]) != traj.steps:
        return None
    column = {name: i for i, name in enumerate(staged["object_names"].tolist())}
    poses = np.zeros((traj.steps, len(objects), 7), np.float32)
    for j, name in enumerate(objects):
        if name in column:
            poses[:, j] = staged["objects"][:, column[name]]
    poses = poses.reshape(traj.steps, -1)
    actions = np.asarray(traj.targets, dtype=np.float32)
    return (
        {"observation.state": staged["observation.state"][k], "observation.joint_pos": staged["observation.joint_pos"][k],
         "observation.objects": poses[k], "action": actions[k], "task": traj.task}
        for k in range(traj.steps)
    )


class ReplayMismatch(RuntimeError):
    pass


def _record_one(writer, manifest, env, traj: Trajectory, attempt: EpisodeAttempt, objects, recording,
                companions: CompanionRows | None) -> EpisodeAttempt:
    run = Replay(env, traj)

    def frames() -> Iterator[dict]:
        for obs, label in zip((obs for obs, _ in run), traj.targets):  # executed actions drive the replay
            yield frame_from_obs(env, obs, label, traj.task, objects, recording)
        if not run.check.ok:  # raising here makes the writer roll the episode back
            raise ReplayMismatch(run.check.reason)

    try:
        return writer.write_episode(attempt, frames(), companions)
    except ReplayMismatch as exc:
        rejected = attempt.model_copy(update={"verdict": Verdict.REPLAY_MISMATCH, "reason": str(exc), "success": False})
        insert_attempts(manifest, [rejected], companions)
        return rejected


def _publish_scenes(manifest, task: TaskSpec) -> None:
    """A recorded task's shipped init states are the scenes LIBERO evaluates it on: enter them, so that the
    audit checks its episodes against them before any evaluation ran."""
    record_evaluation_scenes(manifest, task.suite, task.instruction, published_scenes(task))


def _attempt(uid: str, traj: Trajectory, origin: Origin, run_id: str, task: TaskSpec) -> EpisodeAttempt:
    return EpisodeAttempt(
        episode_uid=uid, suite=traj.suite, task=traj.task, origin=origin, seed=traj.seed,
        init_state_id=traj.init_state_id, success=traj.success, steps=traj.steps, step_budget=traj.step_budget,
        verdict=traj.verdict, reason=traj.reason, execution_noise=traj.execution_noise,
        code_version=code_version(), run_id=run_id, scene=scene_fingerprint(task, traj.init_state),
    )
