"""Why an episode failed, in one manifest-friendly phrase.

"No success within 300 steps" says nothing about what to fix. A pick-and-place episode fails
in a few distinguishable ways, and they call for different remedies (a policy that grasps the
wrong object needs other data than one that carries the right object and never lets go), so
every over-budget episode's reason names its failure mode:

    no success within 300 steps; held: cream_cheese_1 still in the gripper, 9 cm from plate_1

The mode is the word after "; " (SQL: `regexp_extract(reason, '; (\\w+):', 1)`). An
`ObjectWatch` follows the height of every movable object during the episode (one array read
per step) and classifies at the end from the goal, the lifts and the final grasp.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from actvla.sim.goal import UnsupportedTaskError, parse_goal
from actvla.sim.scene import Scene

LIFT_M = 0.03  # an object counts as lifted once it rose this far above where it settled


class FailureMode(StrEnum):
    WRONG_OBJECT = "wrong_object"  # the goal object never left the table; another one did
    NOT_LIFTED = "not_lifted"  # nothing was lifted
    HELD = "held"  # the goal object is still in the gripper at the end
    RELEASED = "released"  # the goal object was lifted and let go, but the goal does not hold


@dataclass(frozen=True)
class FailureFacts:
    """What the classification needs, measured in the simulator at the end of an episode."""

    obj: str
    target: str
    lifted: tuple[str, ...]  # objects that rose LIFT_M above their settled height at some step
    held: bool  # the goal object is grasped at the end
    distance_m: float  # goal object to target at the end


def classify(facts: FailureFacts) -> tuple[FailureMode, str]:
    """(mode, phrase) for a failed pick-and-place episode."""
    others = [o for o in facts.lifted if o != facts.obj]
    cm = f"{100 * facts.distance_m:.0f} cm from {facts.target}"
    if facts.obj not in facts.lifted:
        if others:
            return FailureMode.WRONG_OBJECT, f"lifted {', '.join(others)} instead of {facts.obj}"
        return FailureMode.NOT_LIFTED, f"{facts.obj} never lifted"
    also = f" (also lifted {', '.join(others)})" if others else ""
    if facts.held:
        return FailureMode.HELD, f"{facts.obj} still in the gripper, {cm}{also}"
    return FailureMode.RELEASED, f"{facts.obj} let go, {cm}{also}"


class ObjectWatch:
    """Follows the movable objects of one episode from its settled start; `describe()` at the end."""

    def __init__(self, inner):
        self._inner = inner
        self._names = list(inner.objects_dict)
        self._ids = np.array([inner.obj_body_id[n] for n in self._names], dtype=np.int64)
        self._xpos = inner.sim.data._data.xpos
        self._z0 = self._xpos[self._ids, 2].copy()
        self._rise = np.zeros(len(self._names))

    def update(self) -> None:
        np.maximum(self._rise, self._xpos[self._ids, 2] - self._z0, out=self._rise)

    def facts(self) -> FailureFacts | None:
        """The measurements for classify(), or None when the task is not a single pick-and-place goal."""
        try:
            goal = parse_goal(self._inner)
        except UnsupportedTaskError:
            return None
        scene = Scene(self._inner)
        name = scene.names  # what the objects go by outside the simulator (actvla.sim.naming)
        lifted = tuple(name[n] for n, r in zip(self._names, self._rise) if r >= LIFT_M)
        distance = float(np.linalg.norm(scene.pos(goal.obj) - scene.pos(goal.target)))
        return FailureFacts(name[goal.obj], name.get(goal.target, goal.target), lifted, scene.is_grasped(goal.obj),
                            distance)

    def describe(self) -> str:
        """'mode: phrase' for the episode so far, or '' when there is no pick-and-place goal to judge."""
        facts = self.facts()
        if facts is None:
            return ""
        mode, phrase = classify(facts)
        return f"{mode}: {phrase}"


def failure_mode_of(verdict: str, reason: str) -> str:
    """The failure mode a failed episode's reason names; its verdict when it names none (gave up, an
    exception, a record written before failure modes existed, a goal that is not pick-and-place)."""
    head, sep, detail = reason.partition("; ")
    mode = detail.split(":", 1)[0] if sep else ""
    return mode if mode in {m.value for m in FailureMode} else verdict


def over_budget_reason(step_budget: int, watch: ObjectWatch | None) -> str:
    """The reason of an episode that ran out of steps, with its failure mode when it has one."""
    base = f"no success within {step_budget} steps"
    try:
        detail = watch.describe() if watch is not None else ""
    except Exception as exc:  # a diagnosis must never cost the episode its record
        detail = f"unclassified: {type(exc).__name__}: {exc}"
    return f"{base}; {detail}" if detail else base
