"""Relabel steering (beyond the paper): chain A's skill and B's skill on the policy's inputs.

Text-latent steering moves the hidden states of the instruction; on our compact policy that
moves the grasp but not the place: holding the composed object, the policy carries it to
where A's demonstrations took that object, whatever the text says (docs/results.md §12, §26,
§27). It has both halves, A's grasp of the object and B's carry of B's object to B's target,
but never saw this object with that target. So this mode shows it what its demonstrations showed: until the
composed object is lifted, A's instruction with the object named as A's object (A's skill: grasp
it); from then on, B's instruction with the held object named as B's object (B's skill: carry it
to B's target). A name swaps with the scene's own instance of that name, so the scene keeps
one object per name. Recorded episodes keep the true names and the composed instruction: the
relabeling is how the rollout is driven, never what is recorded.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from actvla.compose.base_tasks import goal_spec
from actvla.compose.bddl import parse_bddl_file
from actvla.policy.controller import PolicyController, checked_n_execute
from actvla.policy.featurize import object_poses
from actvla.recording.features import scene_instances
from actvla.sim.env import LiberoEnv
from actvla.sim.naming import canonical_names
from actvla.sim.suites import load_suite
from actvla.synthesis.lockstep import Observe, stack_frames
from schemas.compose import TaskRef
from schemas.synthesis import RelabelNames

def moved_object(bddl_path: Path) -> str:
    """The name (actvla.sim.naming) of the object a pick-and-place BDDL task moves."""
    scene = parse_bddl_file(bddl_path)
    goal = goal_spec(scene)
    if isinstance(goal, str):
        raise ValueError(f"{bddl_path}: relabel steering needs a single pick-and-place goal: {goal}")
    return canonical_names(dict((*scene.fixtures, *scene.objects)))[goal.object]


def relabel_names(composed_bddl: Path, a: TaskRef, b: TaskRef) -> RelabelNames:
    """What relabel steering swaps for a composed task (its BDDL file) of base tasks A and B."""
    a_bddl, b_bddl = (load_suite(t.suite).task(t.instruction).bddl_path for t in (a, b))
    return RelabelNames(obj=moved_object(composed_bddl), a_obj=moved_object(a_bddl), b_obj=moved_object(b_bddl))


def swapped(instances: list[str], name: str, as_name: str) -> list[str]:
    """`instances` with `name` called `as_name` and any instance called `as_name` called `name`."""
    return [as_name if n == name else name if n == as_name else n for n in instances]


def relabeled(frame: dict, prompt: str, name: str, as_name: str) -> dict:
    """A frame batch (PolicyController.frame_batch) prompted with `prompt`, its object `name` called `as_name`."""
    return {**frame, "task": prompt, "instances": swapped(list(frame["instances"]), name, as_name)}


class RelabeledPolicyBatch:
    """A policy on n lockstep envs of one composed task, each env in phase A until its object is lifted, then B.

    Envs in different phases share a query but not a prompt, so each phase gets its own batched forward."""

    def __init__(self, policy, names: RelabelNames, prompt_a: str, prompt_b: str, lift_m: float,
                 n_execute: int | None = None):
        self.policy, self.names, self.prompts, self.lift_m = policy, names, (prompt_a, prompt_b), lift_m
        self.n_execute = checked_n_execute(policy, n_execute, None)

    def begin(self, n: int) -> None:
        self._frames: list[PolicyController | None] = [None] * n
        self._plans: list[list[np.ndarray]] = [[] for _ in range(n)]
        self._lowest: list[float | None] = [None] * n
        self.in_b = [False] * n

    def reset(self, i: int, env: LiberoEnv, obs: dict) -> None:
        instances = scene_instances(env.task)
        if self.names.obj not in instances:
            raise ValueError(f"relabel: the scene has no {self.names.obj!r} (its objects: {list(instances)})")
        frames = PolicyController(self.policy, self.prompts[0], n_execute=self.n_execute)
        frames.reset(env, obs)
        self._frames[i] = frames

    def act(self, active: list[int], observe: Observe) -> np.ndarray:
        phases: dict[bool, list[tuple[int, dict]]] = {False: [], True: []}
        for i in (i for i in active if not self._plans[i]):
            frame = self._frames[i].frame_batch(observe(i))
            self._track_lift(i, frame)
            names = (self.names.b_obj, self.prompts[1]) if self.in_b[i] else (self.names.a_obj, self.prompts[0])
            phases[self.in_b[i]].append((i, relabeled(frame, names[1], self.names.obj, names[0])))
        for group in phases.values():
            if group:
                chunks = self.policy.predict_chunk(stack_frames([f for _, f in group]))
                for (i, _), chunk in zip(group, chunks):
                    self._plans[i] = list(chunk[: self.n_execute])
        return np.stack([np.clip(self._plans[i].pop(0), -1.0, 1.0) for i in active])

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


class RelabeledController:
    """The same on one env (the rollout Controller protocol): relabel steering at inference."""

    def __init__(self, policy, names: RelabelNames, prompt_a: str, prompt_b: str, lift_m: float,
                 n_execute: int | None = None):
        self._batch = RelabeledPolicyBatch(policy, names, prompt_a, prompt_b, lift_m, n_execute)
        self.gave_up = ""

    def reset(self, env: LiberoEnv, obs: dict) -> None:
        self._batch.begin(1)
        self._batch.reset(0, env, obs)

    def act(self, obs: dict) -> np.ndarray:
        return self._batch.act([0], lambda i: obs)[0]
