"""Scene identity: which physical scene an episode starts from, and the seeds kept for evaluation.

A scene is where the objects stand (and how a fixture's drawers or doors are set) when an
episode starts: the pre-settle simulator state, which is exactly what LIBERO's init files
hold. Its fingerprint hashes, per object and articulated fixture, its category and its joint
positions (1 mm / 1 mrad), sorted, so it ignores the task: the same scene under another
instruction or in another BDDL file has the same fingerprint, and a demonstration of any task
in an evaluation scene counts as overlap. Fixture poses are left out because every reset
jitters them by up to ~1 cm with the env seed, which the init state does not hold; for the same
reason the state after the settle steps (which rests objects on the jittered fixtures) would
fingerprint one scene differently per seed.

Env seeds from EVALUATION_SEED_START on are the evaluation's: evaluation episodes run on them,
the packaged suites' held-out init states were drawn from them, and no training stage may use
them (`check_training_seed`), so a sampled training scene never repeats an evaluation scene.
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from schemas.suite import TaskSpec

EVALUATION_SEED_START = 2_000_000_000  # [this, 2**31): evaluation episodes and held-out init-state draws
HELD_OUT_DRAW_START = 2_100_000_000  # packaged suites' init state k was sampled at env seed this + k
FREE_JOINT, BALL_JOINT = 0, 1  # mjtJoint: free (7 qpos), ball (4), slide / hinge (1)


def check_training_seed(seed: int, what: str) -> int:
    """`seed` if a training stage may start a rollout from it; else a clear error."""
    if seed >= EVALUATION_SEED_START:
        raise ValueError(
            f"{what}: env seed {seed} is in the range kept for evaluation (>= {EVALUATION_SEED_START:,}); "
            "training rollouts there could repeat evaluation scenes: start from a smaller --seed"
        )
    return seed


@dataclass(frozen=True)
class SceneLayout:
    """Where each object's and fixture's joints sit in a flattened state ([time, qpos, qvel])."""

    bodies: tuple[tuple[str, tuple[tuple[int, int], ...]], ...]  # (category, ((joint type, state index), ...))

    @classmethod
    def of(cls, inner) -> "SceneLayout":
        """From a LIBERO env (`LiberoEnv.inner`): every object and fixture with the joints of its body subtree."""
        model = inner.sim.model._model
        parent = model.body_parentid
        roots = {int(inner.obj_body_id[n]): n for n in [*inner.objects_dict, *inner.fixtures_dict]}
        joints: dict[int, list[tuple[int, int]]] = {b: [] for b in roots}
        for j in range(model.njnt):
            body = int(model.jnt_bodyid[j])
            while body not in roots and body > 0:
                body = int(parent[body])
            if body in roots:
                joints[body].append((int(model.jnt_type[j]), 1 + int(model.jnt_qposadr[j])))
        return cls(tuple(
            (getattr(inner.get_object(name), "category_name", name.rsplit("_", 1)[0]), tuple(joints[b]))
            for b, name in sorted(roots.items())
        ))

    def fingerprint(self, state: np.ndarray) -> str:
        """16 hex digits naming the scene of a flattened pre-settle state."""
        state = np.asarray(state, dtype=np.float64)
        entries = sorted((category, tuple(v for t, i in js for v in _joint_values(state, t, i)))
                         for category, js in self.bodies)
        return hashlib.sha1(repr(entries).encode()).hexdigest()[:16]


def _joint_values(state: np.ndarray, joint_type: int, i: int) -> tuple[int, ...]:
    """A joint's position on the fingerprint's grid (mm, mrad; a quaternion up to its sign)."""
    if joint_type == FREE_JOINT:
        return (*_grid(state[i:i + 3]), *_grid(_unsigned(state[i + 3:i + 7])))
    if joint_type == BALL_JOINT:
        return _grid(_unsigned(state[i:i + 4]))
    return _grid(state[i:i + 1])


def _unsigned(q: np.ndarray) -> np.ndarray:
    """q and -q are one rotation: take the one whose largest component is positive."""
    return -q if q[np.argmax(np.abs(q))] < 0 else q


def _grid(values: np.ndarray) -> tuple[int, ...]:
    return tuple(int(v) for v in np.rint(np.asarray(values) * 1000.0))


@lru_cache(maxsize=64)
def layout_of(task: TaskSpec) -> SceneLayout:
    """The task's layout, from a renderer-free env built once per process (~1 s)."""
    from actvla.sim.env import LiberoEnv

    with LiberoEnv(task) as env:
        return SceneLayout.of(env.inner)


def scene_fingerprint(task: TaskSpec, state: np.ndarray) -> str | None:
    """The fingerprint of a pre-settle state of `task` (None for an empty state: nothing known)."""
    state = np.asarray(state)
    return layout_of(task).fingerprint(state) if state.size else None


def published_scenes(task: TaskSpec) -> dict[int, str]:
    """{init state id: fingerprint} of the task's shipped init states (none for sampled placements)."""
    from actvla.sim.suites import load_init_states

    init = load_init_states(task)
    if init is None:
        return {}
    layout = layout_of(task)
    return {i: layout.fingerprint(s) for i, s in enumerate(init)}
