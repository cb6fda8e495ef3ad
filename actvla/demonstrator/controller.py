"""The scripted pick-and-place demonstrator: a small phase machine on privileged object poses.

Its actions become behaviour-cloning labels, so motion is shaped for learnability: every
moving step commands at least `min_speed` toward the current goal (no creeping onto hover
waypoints, whose near-zero labels a cloned policy stalls on), approach-and-descend and
lift-carry-lower are single blended "funnel" motions (the allowed height above the goal
shrinks with the horizontal error, so corners are cut instead of stopping above them), and
every command is a deterministic function of the current state.

Phases: reach (above the object, then down onto the grasp point) → close → carry (lift
clear of everything on the way, move over the target, lower into contact) → release → retreat.
With `Motion.regrasps`, a closing that misses (the fingers shut beside the object, or the hand
pushed off the grasp point while they close) opens and rises clear (regrasp) and reaches again,
instead of giving up: the labels of a recovery.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np

from actvla.demonstrator.grasps import (
    CENTRE, Approach, GraspSpec, SceneGrasp, approach_costs, choose_approach, grasp_point, grasp_spec,
)
from actvla.sim.goal import PickPlaceGoal, parse_goal
from actvla.sim.scene import Scene

MAX_TRANSLATION = 0.05  # metres per step at action 1.0 (OSC_POSE output_max)
MAX_ROTATION = 0.5  # radians per step at action 1.0
OPEN, CLOSE = -1.0, 1.0
OPEN_GAP = 0.06  # finger gap (m) of an open hand (release and regrasp wait for it)


class Phase(StrEnum):
    REACH = "reach"
    CLOSE = "close"
    REGRASP = "regrasp"
    CARRY = "carry"
    RELEASE = "release"
    RETREAT = "retreat"


@dataclass(frozen=True)
class Motion:
    """Tuning of the motions; defaults were tuned on libero_goal and libero_spatial."""

    min_speed: float = 0.3  # action-norm floor while moving toward a goal
    gain: float = 1.0  # proportional gain on the position error (1 = goal at the target)
    funnel_slope: float = 3.0  # allowed height above a goal per metre of horizontal error
    approach_clearance: float = 0.04  # hand above the object's top before the final descent
    carry_clearance: float = 0.035  # object's bottom above every obstacle on the way
    # the lowering aims the object's bottom this far below the target surface, so it ends in contact
    # (release on touch or stall) rather than settling onto a point above it, where DART-noised demos
    # label both up and down and a cloned policy hovers with the object
    place_depth: float = 0.02
    grasp_tol: float = 0.005  # hand within this (xy) of the grasp point to close
    grasp_tol_z: float = 0.008
    place_tol: float = 0.01  # object within this (xy) of the target to lower the last bit
    close_steps: tuple[int, int] = (6, 14)  # min/max steps of closing before lifting
    release_steps: tuple[int, int] = (3, 10)
    stall_steps: int = 4  # lowering made no progress this long over the target: release
    stuck_steps: int = 25  # hand moved < 2 mm in this many reach/carry steps: give up
    retreat_height: float = 0.08
    settle_steps: int = 25  # steps to wait after retreating before giving up
    slip_limit: float = 0.05  # object moved this far from where the hand held it = dropped
    regrasps: int = 0  # missed closings recovered from (open, rise clear, reach again); 0 = give up at the first
    regrasp_drift: float = 0.015  # (with regrasps) hand this far off the grasp point while closing on nothing: a miss
    regrasp_steps: int = 30  # most steps of opening and rising clear before reaching again


class ScriptedDemonstrator:
    """Controller protocol (`reset`, `act`, `gave_up`) for single pick-and-place goals.

    `grasp`: the scene's grasp (`actvla.demonstrator.collect.scene_grasp`), taken whatever the
    state: the candidate approach (rim or fixed grip, see grasps.approach_costs; None chooses per
    state) and the rim inset (None keeps the object's spec).
    """

    def __init__(self, motion: Motion = Motion(), grasp: SceneGrasp = SceneGrasp()):
        self.motion = motion
        self.scene_grasp = grasp
        self.gave_up = ""

    # -- protocol ------------------------------------------------------------------------------
    def reset(self, env, obs: dict) -> None:
        """Plan from the settled scene; raises UnsupportedTaskError for goals it cannot perform."""
        self.scene = Scene(env.inner)
        self.goal: PickPlaceGoal = parse_goal(env.inner, env.task.instruction)
        box = self.scene.box(self.goal.obj)
        self.spec: GraspSpec = grasp_spec(self.scene.category(self.goal.obj), box)
        if self.scene_grasp.rim_inset is not None:
            self.spec = replace(self.spec, rim_inset=self.scene_grasp.rim_inset)
        self.target_xy = self.scene.pos(self.goal.target)[:2]
        self.approach = self._choose_approach()
        self.hand_rot_goal = _yaw_mat(self.approach.yaw) @ _quat_xyzw_to_mat(obs["robot0_eef_quat"])
        self._enter(Phase.REACH)
        self.gave_up = ""
        self.hold: np.ndarray | None = None
        self.regrasps_left = self.motion.regrasps

    def act(self, obs: dict) -> np.ndarray:
        hand = np.asarray(obs["robot0_eef_pos"], dtype=np.float64)
        gap = float(obs["robot0_gripper_qpos"][0] - obs["robot0_gripper_qpos"][1])
        gap_speed = float(abs(obs["robot0_gripper_qvel"][0]) + abs(obs["robot0_gripper_qvel"][1]))
        step = getattr(self, f"_{self.phase.value}")
        goal, grip = step(hand, gap, gap_speed)
        self.phase_steps += 1
        self._watch_progress(hand)
        return np.concatenate([self._translate(hand, goal), self._keep_orientation(obs), [grip]])

    # -- phases: each returns (hand goal, gripper command) and may switch the phase ------------
    def _reach(self, hand, gap, gap_speed):
        box = self.scene.box(self.goal.obj)
        g = grasp_point(self.spec, self.scene.frame(self.goal.obj), self.approach)
        xy_err = float(np.linalg.norm(g[:2] - hand[:2]))
        above = box.hi[2] + self.motion.approach_clearance - g[2]
        goal = g.copy()
        goal[2] += min(above, self.motion.funnel_slope * xy_err)
        if xy_err < self.motion.grasp_tol and abs(hand[2] - g[2]) < self.motion.grasp_tol_z:
            self._enter(Phase.CLOSE)
            self.hold = g
        return goal, OPEN

    def _choose_approach(self) -> Approach:
        """The scene's approach, else the rim where the wide hand stays clear of neighbours and within easy reach."""
        inputs = self.approach_inputs()
        if self.scene_grasp.approach is None:
            return choose_approach(*inputs)
        return approach_costs(*inputs)[self.scene_grasp.approach][0]

    def approach_inputs(self) -> tuple:
        """(spec, frame, place centre, obstacles, shoulder): what the approach is chosen from."""
        frame, box = self.scene.frame(self.goal.obj), self.scene.box(self.goal.obj)
        pick = grasp_point(self.spec, frame, CENTRE)
        place = np.array([*self.target_xy, self._target_surface() + pick[2] - box.lo[2]])
        obstacles = self.scene.geom_boxes(exclude={self.goal.obj})
        return self.spec, frame, place, obstacles, self.scene.robot_shoulder()

    def _close(self, hand, gap, gap_speed):
        lo, hi = self.motion.close_steps
        closed = self.phase_steps >= hi or (self.phase_steps >= lo and gap_speed < 0.01)
        drifted = self.regrasps_left > 0 and float(np.linalg.norm(hand - self.hold)) > self.motion.regrasp_drift
        if (closed or drifted) and not self.scene.is_grasped(self.goal.obj):
            if self.regrasps_left:
                self.regrasps_left -= 1
                self._enter(Phase.REGRASP)
                return self._regrasp(hand, gap, gap_speed)
            self.gave_up = f"grasp missed {self.goal.obj} (the fingers do not both touch it)"
        elif closed:
            self._start_carry(hand)
        return self.hold, CLOSE

    def _regrasp(self, hand, gap, gap_speed):
        """Open and rise straight to the approach height over the grasp point, then reach again."""
        goal = grasp_point(self.spec, self.scene.frame(self.goal.obj), self.approach)
        goal[2] = self.scene.box(self.goal.obj).hi[2] + self.motion.approach_clearance
        risen = abs(hand[2] - goal[2]) < self.motion.grasp_tol_z and gap > OPEN_GAP
        if risen or self.phase_steps >= self.motion.regrasp_steps:
            self._enter(Phase.REACH)
        return goal, OPEN

    def _start_carry(self, hand) -> None:
        s, g, m = self.scene, self.goal, self.motion
        box = s.box(g.obj)
        self.target_xy = s.pos(g.target)[:2]
        surface = self._target_surface()
        self.aim_bottom = surface - m.place_depth  # where the lowering aims: below the surface, so it ends in contact
        half_width = float(box.size[:2].max() / 2)
        obstacles = s.highest_along(box.center[:2], self.target_xy, half_width + 0.02, exclude={g.obj})
        self.carry_bottom = max(obstacles, surface) + m.carry_clearance
        self.grip_offset = float(np.linalg.norm(box.center - hand))
        self.cleared = False
        self.want_ceiling = np.inf  # the allowed height only ever shrinks (see _carry)
        self.lowest_bottom, self.stalled_steps = np.inf, 0  # progress of the final lowering
        self._enter(Phase.CARRY)

    def _target_surface(self) -> float:
        s, g = self.scene, self.goal
        if g.target_is_site:
            site_top = float(s.pos(g.target)[2] + s.site_half_size(g.target)[2])
            return max(site_top, s.surface_z(g.target_body, self.target_xy))
        return s.surface_z(g.target, self.target_xy)

    def _carry(self, hand, gap, gap_speed):
        s, g, m = self.scene, self.goal, self.motion
        box = s.box(g.obj)
        if abs(np.linalg.norm(box.center - hand) - self.grip_offset) > m.slip_limit:
            self.gave_up = f"dropped {g.obj} while carrying it"
        bottom = float(box.lo[2])
        obj_xy = s.pos(g.obj)[:2]
        xy_err_vec = self.target_xy - obj_xy
        xy_err = float(np.linalg.norm(xy_err_vec))
        # move sideways only once (nearly) clear of the obstacles, descend as the target comes close
        self.cleared = self.cleared or bottom > self.carry_bottom - 0.03
        lift_gate = 1.0 if self.cleared else float(np.clip(1.0 - (self.carry_bottom - bottom) / 0.03, 0.0, 1.0))
        # a ratchet: a perturbed step that widens the horizontal error is corrected sideways, never by
        # climbing back up the funnel, so the labels over the target only point down
        want_bottom = self.aim_bottom + min(self.carry_bottom - self.aim_bottom, m.funnel_slope * xy_err)
        if self.cleared:
            want_bottom = self.want_ceiling = min(self.want_ceiling, want_bottom)
        goal = hand.copy()
        goal[:2] += xy_err_vec * lift_gate
        goal[2] += want_bottom - bottom
        touching = s.in_contact(g.obj, g.target_body)
        # the hand can be wider than the container (a basket): when lowering stalls, drop from there
        if xy_err < m.place_tol:
            self.stalled_steps = self.stalled_steps + 1 if bottom > self.lowest_bottom - 0.001 else 0
            self.lowest_bottom = min(self.lowest_bottom, bottom)
        else:
            self.lowest_bottom, self.stalled_steps = np.inf, 0
        stalled = self.stalled_steps >= m.stall_steps
        # (a target without collision geometry under it, e.g. a bare site region, is never touched)
        if xy_err < m.place_tol and (bottom - self.aim_bottom < 0.008 or touching or stalled):
            self._enter(Phase.RELEASE)
            self.hold = hand.copy()
        return goal, CLOSE

    def _release(self, hand, gap, gap_speed):
        lo, hi = self.motion.release_steps
        if self.phase_steps >= hi or (self.phase_steps >= lo and gap > OPEN_GAP):
            self._enter(Phase.RETREAT)
            self.hold = self.hold + np.array([0.0, 0.0, self.motion.retreat_height])
        return self.hold, OPEN

    def _retreat(self, hand, gap, gap_speed):
        if self.phase_steps > self.motion.settle_steps:
            self.gave_up = f"placed {self.goal.obj} but the goal {self.goal.relation} {self.goal.target} does not hold"
        return self.hold, OPEN

    def _enter(self, phase: Phase) -> None:
        self.phase = phase
        self.phase_steps = 0
        self.recent_hands: list[np.ndarray] = []

    def _watch_progress(self, hand: np.ndarray) -> None:
        """Give up when the hand is stuck (blocked by a fixture, arm stretched) instead of idling out the budget."""
        if self.phase not in (Phase.REACH, Phase.CARRY):
            return
        self.recent_hands = [*self.recent_hands[-(self.motion.stuck_steps - 1):], hand.copy()]
        if len(self.recent_hands) == self.motion.stuck_steps:
            if np.linalg.norm(self.recent_hands[-1] - self.recent_hands[0]) < 0.002:
                self.gave_up = f"hand stuck while in phase {self.phase.value} (blocked or out of reach)"

    # -- low-level commands ---------------------------------------------------------------------
    def _translate(self, hand: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Saturated proportional step toward the goal with a speed floor (no creeping)."""
        v = self.motion.gain * (goal - hand) / MAX_TRANSLATION
        n = float(np.linalg.norm(v))
        if n > 1.0:
            return v / n
        if n < 1e-3:
            return np.zeros(3)
        floor = self.motion.min_speed if self.phase in (Phase.REACH, Phase.CARRY, Phase.RETREAT) else 0.0
        return v * max(1.0, floor / n) if n < floor else v

    def _keep_orientation(self, obs: dict) -> np.ndarray:
        """Turn toward the grasp orientation (hand pointing down, yawed), world-frame axis-angle."""
        rot = _quat_xyzw_to_mat(obs["robot0_eef_quat"])
        err = _mat_to_axis_angle(self.hand_rot_goal @ rot.T)
        return np.clip(err / MAX_ROTATION, -1.0, 1.0)


def _quat_xyzw_to_mat(q) -> np.ndarray:
    x, y, z, w = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _yaw_mat(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _mat_to_axis_angle(r: np.ndarray) -> np.ndarray:
    angle = float(np.arccos(np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)))
    if angle < 1e-8:
        return np.zeros(3)
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sin(angle))
    return axis * angle
