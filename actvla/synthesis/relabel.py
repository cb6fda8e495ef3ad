"""Relabel steering (beyond the paper): chain A's skill and B's skill on the policy's inputs.

Text-latent steering moves the hidden states of the instruction; on our compact policy that
moves the grasp but not the place: holding the composed object, the policy carries it to
where A's demonstrations took that object, whatever the text says (notebook/results.md §12, §26,
§27). It has both halves, A's grasp of the object and B's carry of B's object to B's target,
but never saw this object with that target. So this strategy shows it what its demonstrations showed: until the
composed object is lifted, A's instruction with the object named as A's object (A's skill: grasp
it); from then on, B's instruction with the held object named as B's object (B's skill: carry it
to B's target). A name swaps with the scene's own instance of that name, so the scene keeps
one object per name. With a backdrop (RelabelParams.backdrop), B's skill also sees
B's own scene: every other instance where B's first frame has it, the held object and the
composed target where they really are, since B's carry follows the scene it was shown as
much as the target (notebook/results.md §28). With a grasp mapping (RelabelParams.grasp_map,
actvla.synthesis.grasp_map), A's skill sees the composed object where its grasp of A's object lands on
it, and each skill sees the closed hand as its originals held theirs. Recorded episodes keep the true names, poses and
the composed instruction: the relabeling is how the rollout is driven, never what is recorded.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from actvla.compose.base_tasks import goal_spec
from actvla.compose.bddl import parse_bddl_file
from actvla.policy.controller import PolicyController, checked_n_execute
from actvla.policy.featurize import object_poses
from actvla.recording.features import frame_from_obs, scene_instances
from actvla.sim.env import LiberoEnv
from actvla.sim.naming import canonical_names
from actvla.sim.suites import load_init_states, load_suite
from actvla.synthesis.grasp_map import GraspView
from actvla.synthesis.lockstep import Observe, remember_before_replans, stack_frames
from schemas.compose import TaskRef
from schemas.recording import STATE_ONLY
from schemas.steering import GraspMapping
from schemas.synthesis import BaseScene, RelabelNames


def placement_of(bddl_path: Path) -> tuple[str, str]:
    """The names (actvla.sim.naming) of the object a pick-and-place BDDL task moves and of the instance
    it puts it on or in."""
    scene = parse_bddl_file(bddl_path)
    goal = goal_spec(scene)
    if isinstance(goal, str):
        raise ValueError(f"{bddl_path}: relabel steering needs a single pick-and-place goal: {goal}")
    names = canonical_names(dict((*scene.fixtures, *scene.objects)))
    return names[goal.object], names.get(goal.target_owner, goal.target_owner)


def relabel_names(composed_bddl: Path, a: TaskRef, b: TaskRef, backdrop: bool = False) -> RelabelNames:
    """What relabel steering swaps (and, with `backdrop`, shows) for a composed task (its BDDL file) of
    base tasks A and B."""
    task_a, task_b = (load_suite(t.suite).task(t.instruction) for t in (a, b))
    obj, target = placement_of(composed_bddl)
    return RelabelNames(obj=obj, a_obj=placement_of(task_a.bddl_path)[0], b_obj=placement_of(task_b.bddl_path)[0],
                        target=target, b_scene=base_scene(b.suite, b.instruction) if backdrop else None)


@functools.lru_cache(maxsize=64)
def base_scene(suite: str, instruction: str) -> BaseScene:
    """A base task's scene in its first frame from init state 0 (or seed 0 where it has no init states);
    one env build per task and process."""
    task = load_suite(suite).task(instruction)
    init = load_init_states(task)
    instances = scene_instances(task)
    with LiberoEnv(task) as env:
        obs, _ = env.reset(0, None if init is None else init[0])
        frame = frame_from_obs(env, obs, np.zeros(7, dtype=np.float32), task.instruction, instances, STATE_ONLY)
    poses = np.asarray(frame["observation.objects"], dtype=np.float64).reshape(len(instances), 7)
    return BaseScene(instances=instances, poses=tuple(tuple(p) for p in poses.tolist()))


def swapped(instances: list[str], name: str, as_name: str) -> list[str]:
    """`instances` with `name` called `as_name` and any instance called `as_name` called `name`."""
    return [as_name if n == name else name if n == as_name else n for n in instances]


def relabeled(frame: dict, prompt: str, name: str, as_name: str) -> dict:
    """A frame batch (PolicyController.frame_batch) prompted with `prompt`, its object `name` called `as_name`."""
    return {**frame, "task": prompt, "instances": swapped(list(frame["instances"]), name, as_name)}


def hidden(frame: dict, name: str) -> dict:
    """A frame batch of one with instance `name` (where present) shown absent (the recorder's zero pose)."""
    names = list(frame["instances"])
    if name not in names:
        return frame
    poses = np.array(frame["observation.objects"], dtype=np.float32).reshape(len(names), 7)
    poses[names.index(name)] = 0.0
    return {**frame, "observation.objects": poses.reshape(1, -1)}


def shown_in(frame: dict, scene: BaseScene, keep: tuple[str, ...]) -> dict:
    """A frame batch of one whose instances are `scene`'s at `scene`'s poses, but those named in `keep`
    (present in the frame) at their poses in `frame`."""
    real = dict(zip(frame["instances"], object_poses(frame)[0]))
    kept = [n for n in keep if n in real]
    names = list(scene.instances) + [n for n in kept if n not in scene.instances]
    home = dict(zip(scene.instances, np.asarray(scene.poses, dtype=np.float32)))
    poses = np.stack([real[n] if n in kept else home[n] for n in names])
    return {**frame, "instances": names, "observation.objects": poses.reshape(1, -1)}


class RelabeledPolicyBatch:
    """A policy on n lockstep envs of one composed task, each env in phase A until its object is lifted, then B.

    Envs in different phases share a query but not a prompt, so each phase gets its own batched forward."""

    def __init__(self, policy, names: RelabelNames, prompt_a: str, prompt_b: str, lift_m: float,
                 n_execute: int | None = None, grasp_map: GraspMapping = "off", hide_a_object: bool = False):
        if grasp_map != "off" and names.grasp is None:
            raise ValueError("grasp_map needs the base tasks' grasps: plan with RelabelNames.grasp (grasp_map.base_grasps)")
        self.policy, self.names, self.prompts, self.lift_m = policy, names, (prompt_a, prompt_b), lift_m
        self.grasp_map, self.hide_a_object = grasp_map, hide_a_object
        self.n_execute = checked_n_execute(policy, n_execute, None)

    def begin(self, n: int) -> None:
        self._frames: list[PolicyController | None] = [None] * n
        self._plans: list[list[np.ndarray]] = [[] for _ in range(n)]
        self._lowest: list[float | None] = [None] * n
        self._grasps: list[GraspView | None] = [None] * n
        self._closing = [False] * n  # whether the last executed action closed the gripper
        self.in_b = [False] * n

    def reset(self, i: int, env: LiberoEnv, obs: dict) -> None:
        instances = scene_instances(env.task)
        if self.names.obj not in instances:
            raise ValueError(f"relabel: the scene has no {self.names.obj!r} (its objects: {list(instances)})")
        frames = PolicyController(self.policy, self.prompts[0], n_execute=self.n_execute)
        frames.reset(env, obs)
        self._frames[i] = frames
        if self.grasp_map != "off":
            self._grasps[i] = GraspView(self.names.grasp, env, self.names.obj, self.grasp_map)

    def act(self, active: list[int], observe: Observe) -> np.ndarray:
        phases: dict[bool, list[tuple[int, dict]]] = {False: [], True: []}
        for i in (i for i in active if not self._plans[i]):
            frame = self._frames[i].frame_batch(observe(i))
            self._track_lift(i, frame)
            phases[self.in_b[i]].append((i, self._relabeled(i, frame, self.in_b[i])))
        for group in phases.values():
            if group:
                chunks = self.policy.predict_chunk(stack_frames([f for _, f in group]))
                for (i, _), chunk in zip(group, chunks):
                    self._plans[i] = list(chunk[: self.n_execute])
        actions = np.stack([np.clip(self._plans[i].pop(0), -1.0, 1.0) for i in active])
        for i, action in zip(active, actions):
            self._closing[i] = bool(action[-1] > 0)
        remember_before_replans(self._frames, self._plans, active, observe)
        return actions

    def _relabeled(self, i: int, frame: dict, in_b: bool) -> dict:
        n = self.names
        grasp = self._grasps[i]
        if grasp is not None:
            grasp.observe(frame["observation.state"][0], self._closing[i])
        if not in_b:
            frame = relabeled(frame, self.prompts[0], n.obj, n.a_obj)
            if self.hide_a_object and n.obj != n.a_obj:
                frame = hidden(frame, n.obj)  # after the swap, the scene's own A object goes by the composed one's name
            if grasp is not None:
                frame = grasp.with_fingers(grasp.aligned(frame, list(frame["instances"]).index(n.a_obj)), False)
            return frame
        frame = relabeled(frame, self.prompts[1], n.obj, n.b_obj)
        frame = frame if n.b_scene is None else shown_in(frame, n.b_scene, (n.b_obj, n.target))
        return frame if grasp is None else grasp.with_fingers(frame, True)

    def _track_lift(self, i: int, frame: dict) -> None:
        """Phase B from the first query at which the object stands `lift_m` above its lowest height so far."""
        k = list(frame["instances"]).index(self.names.obj)
        z = float(object_poses(frame)[0, k, 2])
        low = self._lowest[i]
        self._lowest[i] = z if low is None else min(low, z)
        if z - self._lowest[i] >= self.lift_m:
            self.in_b[i] = True

    def gave_up(self, i: int) -> str:
        return ""

