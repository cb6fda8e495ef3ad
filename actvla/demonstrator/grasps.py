"""Where the hand closes on an object, by object category (with a size-based fallback).

The Panda fingers close along the world y axis when the hand points down (the pose every
LIBERO episode starts in); a rim grasp sits on an edge of the object and pinches the wall,
turning the hand 90° when the edge nearest the robot is the best one. Objects whose box
misleads (a pan's handle skews it, a moka pot is a solid body with no rim) list fixed grips
instead, points on a handle or wall in the object's frame, with the hand yawed to match.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from actvla.sim.scene import Box, ObjectFrame

MIN_FINGER_HEIGHT = 0.012  # grasp point above the object's bottom, so the pads clear the table
FINGER_REACH = 0.026  # the palm sits ~3.2 cm above the grip site: deepest grasp below an object's top
HAND_OPENING = 0.075  # widest object the open fingers straddle with some room
COMFORT_REACH = 0.76  # grip site from the shoulder axis, horizontally, before the arm is near stretched
# collision boxes of the Panda hand around the grip site: the palm (~21 cm wide along the
# finger axis) and the span of the open fingers
HAND_BOXES = (
    (np.array([-0.035, -0.105, 0.024]), np.array([0.035, 0.105, 0.126])),
    (np.array([-0.012, -0.07, -0.015]), np.array([0.012, 0.07, 0.05])),
)
# how far inside the outer edge a rim grasp pinches the wall (m), tried in this order per task
# (collect.scene_grasp): 8 mm lifts the bowl off the stove's grate, where 32 mm missed every grasp;
# in the top drawer the outer finger lands on the drawer's near wall at 8 mm, and 32 mm lifts it
# (the bowl slides onto the far finger; notebook/results.md §10-11)
RIM_INSETS = (0.008, 0.032)
# approach costs this close to the lowest count as a tie (2 cm of overreach, 20 cm³ of overlap of
# the hand boxes above): taking the first candidate then keeps one grasp per scene, where an exact
# argmin flips between opposite rims on sub-millimetre differences and makes the demonstrations bimodal
NEAR_TIE = 2.0


@dataclass(frozen=True)
class Grip:
    """A grasp fixed in the object's body frame: `point` where the grip site closes, `axis`
    the local horizontal direction the fingers close along (across a handle or a wall)."""

    point: tuple[float, float, float]
    axis: tuple[float, float]


@dataclass(frozen=True)
class GraspSpec:
    """`height`: where the fingers close, as a fraction of the object's height above its bottom
    (capped at FINGER_REACH below the top: tall bottles are taken by the neck).
    `rim`: pinch the wall at an edge instead of closing around the centre (wide bowls).
    `rim_inset`: how far inside the outer edge the wall is pinched (m); a task's demonstrations
    may take another of RIM_INSETS (SceneGrasp).
    `grips`: candidate grasps fixed in the object's frame (choose_approach picks one); height
    then only sets the reference centre of the reach and collision costs."""

    height: float
    rim: bool = False
    rim_inset: float = RIM_INSETS[0]
    grips: tuple[Grip, ...] = ()


# every entry was exercised on the base suites or the reference OOD scenes
GRASPS: dict[str, GraspSpec] = {
    "akita_black_bowl": GraspSpec(height=0.6, rim=True),
    "cream_cheese": GraspSpec(height=0.5),
    "butter": GraspSpec(height=0.5),
    "chocolate_pudding": GraspSpec(height=0.5),
    "wine_bottle": GraspSpec(height=1.0),  # the neck: the body is too far below the palm
    "milk": GraspSpec(height=1.0),
    "orange_juice": GraspSpec(height=1.0),
    "tomato_sauce": GraspSpec(height=0.6),
    "bbq_sauce": GraspSpec(height=0.6),
    # 20 cm pan, handle (geom g1) along local +x: the handle, or the 4 cm wall at the back or sides
    "chefmate8_frypan": GraspSpec(height=0.6, grips=(
        Grip(point=(0.2, 0.0, 0.044), axis=(0.0, 1.0)),
        Grip(point=(-0.087, 0.0, 0.03), axis=(1.0, 0.0)),
        Grip(point=(0.0, 0.092, 0.03), axis=(0.0, 1.0)),
        Grip(point=(0.0, -0.093, 0.03), axis=(0.0, 1.0)),
    )),
    # a solid 7-8 cm prism (no rim, as wide as the open hand): the handle's upright (geom g14) at local +y
    "moka_pot": GraspSpec(height=0.6, grips=(Grip(point=(0.0, 0.075, 0.045), axis=(1.0, 0.0)),)),
}


def grasp_spec(category: str, box: Box) -> GraspSpec:
    """The table's entry, else a rim grasp for anything wider than the hand, else mid-height."""
    if category in GRASPS:
        return GRASPS[category]
    if box.size[:2].min() > HAND_OPENING:
        return GraspSpec(height=0.6, rim=True)
    return GraspSpec(height=0.5)


@dataclass(frozen=True)
class Approach:
    """Where a grasp sits relative to the object's centre: `direction` (unit, in xy) along the
    finger axis, and the hand's yaw (rad, world z) that turns the finger axis onto it; or the
    fixed `grip` it takes."""

    direction: tuple[float, float]
    yaw: float
    grip: Grip | None = None


@dataclass(frozen=True)
class SceneGrasp:
    """The grasp every demonstration of a task takes (collect.scene_grasp): `approach`, the index
    into approach_costs' candidates (None: chosen per state), and `rim_inset` (None: the spec's)."""

    approach: int | None = None
    rim_inset: float | None = None


CENTRE = Approach((0.0, 0.0), 0.0)
# fingers along world y at yaw 0; yaw 90° turns them onto x, the rim nearest the robot
RIM_APPROACHES = (Approach((-1.0, 0.0), np.pi / 2), Approach((0.0, 1.0), 0.0), Approach((0.0, -1.0), 0.0))


def grasp_point(spec: GraspSpec, frame: ObjectFrame, approach: Approach) -> np.ndarray:
    """World point for the hand's grip site, planned in the object's frame.

    Height is measured along the object's own up axis; a rim grasp moves out from the axis
    toward the approach direction (projected into the object's horizontal plane) to the wall.
    """
    if approach.grip is not None:
        return frame.to_world(np.array(approach.grip.point))
    box, up = frame.box, frame.up
    k = int(np.argmax(np.abs(up)))
    height = float(box.size[k])
    bottom = float(box.lo[k] if up[k] > 0 else -box.hi[k])  # coordinate along `up`
    local = box.center.copy()
    local[k] = up[k] * (bottom + max(MIN_FINGER_HEIGHT, spec.height * height, height - FINGER_REACH))
    if spec.rim and any(approach.direction):
        d = frame.rot.T @ np.array([*approach.direction, 0.0])
        d -= up * (d @ up)
        d /= np.linalg.norm(d)
        local += d * (float(np.abs(d) @ box.size) / 2 - spec.rim_inset)
    return frame.to_world(local)


def choose_approach(
    spec: GraspSpec, frame: ObjectFrame, place_centre: np.ndarray, obstacles: Sequence[Box], shoulder: np.ndarray
) -> Approach:
    """The rim approach (or fixed grip) whose hand poses at pick and place collide and overreach least.

    `place_centre` is where the object's grasp centre will be at release. Cost: hand/obstacle
    overlap (per 10 cm³) plus horizontal reach beyond COMFORT_REACH from the shoulder (per
    cm; a stretched Panda loses its OSC authority). Ties, up to NEAR_TIE, go to the first
    (robot-side) approach.
    """
    costs = approach_costs(spec, frame, place_centre, obstacles, shoulder)
    if not costs:
        return CENTRE
    return costs[first_near_best([c for _, c in costs])][0]


def approach_costs(
    spec: GraspSpec, frame: ObjectFrame, place_centre: np.ndarray, obstacles: Sequence[Box], shoulder: np.ndarray
) -> list[tuple[Approach, float]]:
    """Every candidate approach with its cost (see choose_approach); empty for a centre grasp."""
    if spec.grips:
        candidates = tuple(grip_approach(g, frame) for g in spec.grips)
    elif spec.rim:
        candidates = RIM_APPROACHES
    else:
        return []
    pick_centre = grasp_point(spec, frame, CENTRE)
    obs_lo = np.array([b.lo for b in obstacles]).reshape(-1, 3)
    obs_hi = np.array([b.hi for b in obstacles]).reshape(-1, 3)

    def cost(a: Approach) -> float:
        offset = grasp_point(spec, frame, a) - pick_centre
        total = 0.0
        for centre in (pick_centre, place_centre):
            hand = centre + offset
            total += max(0.0, float(np.linalg.norm(hand[:2] - shoulder[:2])) - COMFORT_REACH) / 0.01
            for box_lo, box_hi in HAND_BOXES:
                lo, hi = _rotate_box(box_lo, box_hi, a.yaw)
                sides = np.clip(np.minimum(hand + hi, obs_hi) - np.maximum(hand + lo, obs_lo), 0.0, None)
                total += float(np.prod(sides, axis=1).sum()) / 1e-5
        return total

    return [(a, cost(a)) for a in candidates]


def scene_choice(costs_per_state: Sequence[Sequence[float]]) -> int:
    """Index of the approach to take in every init state of a scene: the lowest worst-case cost
    (ties as in choose_approach). One grasp per task keeps its demonstrations unimodal, where a
    choice per state switches rims in the states that block the usual one."""
    return first_near_best(np.max(np.asarray(costs_per_state, dtype=np.float64), axis=0).tolist())


def first_near_best(costs: Sequence[float], tie: float = NEAR_TIE) -> int:
    """Index of the first cost within `tie` of the lowest."""
    best = min(costs)
    return next(i for i, c in enumerate(costs) if c <= best + tie)


def grip_approach(grip: Grip, frame: ObjectFrame) -> Approach:
    """The hand yaw (within ±90°: the fingers are symmetric) that turns the fingers onto the grip's axis."""
    axis = frame.rot @ np.array([*grip.axis, 0.0])
    yaw = float(np.arctan2(axis[1], axis[0])) - np.pi / 2  # at yaw 0 the fingers lie along world y
    return Approach((0.0, 0.0), (yaw + np.pi / 2) % np.pi - np.pi / 2, grip)


def _rotate_box(lo: np.ndarray, hi: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """World-axis bounds of a hand box turned by `yaw` about z (exact at multiples of 90°)."""
    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    rot_centre = np.array([np.cos(yaw) * centre[0] - np.sin(yaw) * centre[1],
                           np.sin(yaw) * centre[0] + np.cos(yaw) * centre[1], centre[2]])
    rot_half = np.array([c * half[0] + s * half[1], s * half[0] + c * half[1], half[2]])
    return rot_centre - rot_half, rot_centre + rot_half
