"""Grasp mapping for relabel steering (beyond the paper): A's grasp shown on the composed object, each skill's own closed hand.

Under relabel, A's skill brings the hand to the composed object, then either never closes it (the
policy closes where A's demonstrations closed relative to A's object's body origin, and a bbq sauce's
grasp point sits 2.3 cm above a cream cheese's) or closes it and never lifts (it waits for the fingers
to close as far as on A's object: 1.5 cm on the wine bottle's neck, where the milk carton stops them at
5.4 cm; notebook/results.md §30). So, in A's phase, the composed object is shown at A's object's
orientation and shifted by the difference of the two grasp points (the demonstrator's grasp model),
so that A's grasp of what it sees lands on the composed object's; and once the closing fingers stop,
they are shown as the phase's base task's originals held theirs (the median finger state over the
frames that command the gripper closed). What is recorded stays the true state.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from actvla.compose.base_tasks import goal_spec
from actvla.compose.bddl import parse_bddl_file
from actvla.demonstrator.grasps import CENTRE, grasp_point, grasp_spec
from actvla.manifest.episodes import ORIGINAL_ORIGINS
from actvla.policy.data import data_files, task_names
from actvla.policy.featurize import FINGERS, PREVIOUS_STATE
from actvla.recording.features import object_poses as recorded_poses
from actvla.sim.env import LiberoEnv
from actvla.sim.scene import Scene
from actvla.sim.suites import load_init_states, load_suite
from actvla.workspace import dataset_root
from schemas.compose import TaskRef
from schemas.synthesis import BaseGrasps

STOPPED_M = 5e-4  # the closing fingers have stopped when their gap moves less than this between two queries


def grasp_offset(scene: Scene, instance: str) -> np.ndarray:
    """The demonstrator's grasp point of an object minus its body origin (m, world frame), as it stands now."""
    frame = scene.frame(instance)
    spec = grasp_spec(scene.category(instance), scene.box(instance))
    return grasp_point(spec, frame, CENTRE) - frame.pos


def base_grasps(workspace: Path, a: TaskRef, b: TaskRef) -> BaseGrasps:
    """What grasp_map shows of base tasks A and B: A's object's grasp in A's first frame, both tasks' held fingers."""
    category, offset, quat = first_frame_grasp(a.suite, a.instruction)
    return BaseGrasps(a_category=category, a_offset=offset, a_quat=quat, a_held=held_fingers(workspace, a),
                      b_held=held_fingers(workspace, b))


@functools.lru_cache(maxsize=64)
def first_frame_grasp(suite: str, instruction: str) -> tuple[str, tuple[float, ...], tuple[float, ...]]:
    """(category, grasp offset, orientation x y z w) of the object a base task moves, in its first frame from
    init state 0 (seed 0 where it has none); one env build per task and process."""
    task = load_suite(suite).task(instruction)
    goal = goal_spec(parse_bddl_file(task.bddl_path))
    if isinstance(goal, str):
        raise ValueError(f"{instruction!r} ({suite}): grasp mapping needs a single pick-and-place goal: {goal}")
    init = load_init_states(task)
    with LiberoEnv(task) as env:
        env.reset(0, None if init is None else init[0])
        scene = Scene(env.inner)
        quat = recorded_poses(env, (scene.names[goal.object],))[3:7]
        offset = grasp_offset(scene, goal.object)
        return scene.category(goal.object), tuple(map(float, offset)), tuple(map(float, quat))


def held_fingers(workspace: Path, ref: TaskRef) -> tuple[float, float]:
    """Median finger joint positions over the frames of a base task's originals that command the gripper closed."""
    looked = []
    for origin in ORIGINAL_ORIGINS:
        root = dataset_root(workspace, ref.suite, origin.value)
        looked.append(str(root))
        if not (root / "meta" / "info.json").exists():
            continue
        held = _held_states(root, ref.instruction)
        if len(held):
            return tuple(float(v) for v in np.median(held, axis=0))
    raise ValueError(
        f"grasp mapping needs the closed hand of {ref.instruction!r} ({ref.suite}), and no originals in {looked} "
        f"close the gripper on it: record them first (`actvla originals --suite {ref.suite} --task '{ref.instruction}'`)"
    )


def _held_states(root: Path, instruction: str) -> np.ndarray:
    """(F, 2) finger joint positions of the task's frames whose action closes the gripper."""
    ids = {i for i, t in task_names(root).items() if t == instruction}
    table = pq.ParquetDataset([str(f) for f in data_files(root)]).read(
        columns=["observation.state", "action", "task_index"])
    mine = np.isin(table.column("task_index").to_numpy(), list(ids))
    state = np.stack(table.column("observation.state").to_numpy(zero_copy_only=False))[mine]
    action = np.stack(table.column("action").to_numpy(zero_copy_only=False))[mine]
    return state[action[:, -1] > 0][:, FINGERS]


class GraspView:
    """One env's grasp mapping: the composed object aligned to A's grasp in A's phase, held fingers once they stop."""

    def __init__(self, grasps: BaseGrasps, env: LiberoEnv, obj: str, fingers: str):
        self.grasps, self.fingers = grasps, fingers
        self.scene = Scene(env.inner)
        self.instance = {name: inst for inst, name in self.scene.names.items()}[obj]
        self.align = self.scene.category(self.instance) != grasps.a_category
        self._gap: float | None = None
        self.held = False

    def observe(self, state: np.ndarray, closing: bool) -> None:
        """Called once per query with the true state and whether the last executed action closed the gripper."""
        gap = float(state[FINGERS.start] - state[FINGERS.start + 1])
        self.held = closing and self._gap is not None and abs(gap - self._gap) < STOPPED_M
        self._gap = gap

    def aligned(self, frame: dict, index: int) -> dict:
        """A's phase: the frame batch (of one) with the composed object, in slot `index`, where A's grasp of A's
        object lands on it (unchanged where it is of A's object's category)."""
        if not self.align:
            return frame
        poses = np.array(frame["observation.objects"], dtype=np.float32).reshape(-1, 7)
        shift = grasp_offset(self.scene, self.instance) - np.asarray(self.grasps.a_offset)
        poses[index, :3] += shift.astype(np.float32)
        poses[index, 3:] = self.grasps.a_quat
        return {**frame, "observation.objects": poses.reshape(1, -1)}

    def with_fingers(self, frame: dict, in_b: bool) -> dict:
        """The frame batch with the fingers, once held, as the phase's base task's originals held theirs (B's phase:
        only with fingers 'ab')."""
        if not self.held or (in_b and self.fingers != "ab"):
            return frame
        held = self.grasps.b_held if in_b else self.grasps.a_held
        out = dict(frame)
        for key in ("observation.state", PREVIOUS_STATE):  # held fingers have stopped: no motion either
            if key in frame:
                state = np.array(frame[key], dtype=np.float32).reshape(1, -1)
                state[0, FINGERS] = held
                out[key] = state
        return out
