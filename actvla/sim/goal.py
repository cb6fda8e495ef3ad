"""What a task asks for, read from its BDDL goal: pick one object, place it on/in a target."""
from __future__ import annotations

from dataclasses import dataclass

from actvla.sim.scene import Scene


class UnsupportedTaskError(ValueError):
    """The scripted demonstrator cannot perform this task's goal (e.g. drawers, knobs, pushing)."""


@dataclass(frozen=True)
class PickPlaceGoal:
    """`(On|In obj target)`: `target` is an object, a fixture or a region site of one."""

    relation: str  # "on" or "in"
    obj: str
    target: str
    target_body: str  # the object or fixture the placed object ends up touching
    target_is_site: bool


_UNSUPPORTED_HINT = (
    "The scripted demonstrator performs single pick-and-place goals — (On obj target) or "
    "(In obj target) with a movable obj and an object, fixture top or object region as target; "
    "drawers (Open/Close), knobs (Turnon/Turnoff), pushing along the table and multi-part goals "
    "need demonstrations from another source (e.g. ingest a LeRobot LIBERO dataset)."
)


def parse_goal(inner, instruction: str = "") -> PickPlaceGoal:
    """The pick-and-place goal of a LIBERO env's parsed BDDL problem, or UnsupportedTaskError."""
    goal = inner.parsed_problem["goal_state"]
    label = f"task {instruction!r} with goal {goal}" if instruction else f"goal {goal}"
    # a side condition the init already set (the stove left on) is no work: only On/In and unmet ones remain
    pending = [p for p in goal if str(p[0]).lower() in ("on", "in") or not inner._eval_predicate(p)]
    if len(pending) != 1:
        raise UnsupportedTaskError(
            f"{label}: {len(pending)} predicates to achieve, not one. {_UNSUPPORTED_HINT}")
    relation = str(pending[0][0]).lower()
    if relation not in ("on", "in") or len(pending[0]) != 3:
        raise UnsupportedTaskError(f"{label}: predicate {relation!r} is not On/In. {_UNSUPPORTED_HINT}")
    obj, target = (str(x).lower() for x in pending[0][1:])
    scene = Scene(inner)
    if not scene.is_object(obj):
        raise UnsupportedTaskError(f"{label}: {obj!r} is not a movable object of the scene. {_UNSUPPORTED_HINT}")
    if scene.is_site(target):
        parent = scene.site_parent(target)
        if parent is None or scene.category(parent) == "table":
            raise UnsupportedTaskError(
                f"{label}: target {target!r} is a table region (a pushing/placing-on-table goal). {_UNSUPPORTED_HINT}"
            )
        if relation == "in" and scene.is_fixture(parent):
            raise UnsupportedTaskError(
                f"{label}: putting something in {target!r} needs the fixture opened first. {_UNSUPPORTED_HINT}"
            )
        return PickPlaceGoal(relation, obj, target, parent, True)
    if scene.is_object(target) or scene.is_fixture(target):
        return PickPlaceGoal(relation, obj, target, target, False)
    raise UnsupportedTaskError(f"{label}: target {target!r} is not an object, fixture or region. {_UNSUPPORTED_HINT}")
