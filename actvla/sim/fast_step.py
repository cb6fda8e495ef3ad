"""Blind control steps: robosuite's ``env.step`` without the work that does not move the simulation.

A stock LIBERO step runs, per physics substep, ``mj_forward`` twice (robosuite's loop and the
controller's update), the controller, ``mj_step`` (which runs the forward pass again) and an
update of ~50 observables; afterwards the success predicate three times and the observation
dict. Only the controller's inputs (position and velocity stages) and one integration per
substep shape the trajectory, so a blind step runs ``mj_step1`` (position + velocity stages),
robosuite's OSC maths unchanged (its inputs gathered without the repeated name look-ups), and
``mj_step2`` (actuation, constraint solve, integration): the same floating-point work on the
same state, hence bitwise-equal states (tests/test_render.py checks whole episodes against
the stock step). Keep the controller inputs' array layouts as robosuite makes them: e.g.
indexing the mass matrix with ``np.ix_`` instead of two fancy indexes flips last bits (the
numba kernels are compiled per layout; fancy indexing yields Fortran-ordered blocks).

Where a blind step's time goes (libero_goal, 2 shared cores; see bench/bench_render.py): per
substep, MuJoCo's physics ~65 µs in a tight mj_step loop but ~75–80 µs between the Python
controller calls (cache and branch-predictor pollution); robosuite's OSC numba kernels
~19 µs (opspace_matrices: a 7×7 inverse and three SVD pseudo-inverses, 16.5 µs; nullspace
torques 1.3; orientation error 0.9), which must run as they are to keep the bits; numpy
BLAS products and input gathering ~8 µs; remaining Python glue ~15 µs (it was ~35 before
the trimmed run_controller, the scalar gripper update and the slice/copy gathers). Per
control step, robosuite's policy substep cost ~0.37 ms (9% of a blind step), two thirds of
it history buffers nothing in LIBERO reads; now only its set_goal runs (~0.1 ms).
_post_process + _check_success cost ~6 µs per step (not worth skipping). So a blind step runs
at ~0.45–0.5 of the same episode's raw mj_step rate: the physics proper is ~55% of it, and
what remains is dominated by the controller arithmetic that has to stay as it is.

Observables are not updated: after blind steps, ``LiberoEnv.observe()`` rebuilds the obs.
"""
from __future__ import annotations

from contextlib import contextmanager

import numpy as np

from actvla.sim import headless  # noqa: F401

import mujoco  # noqa: E402
from robosuite.utils.control_utils import nullspace_torques, opspace_matrices, orientation_error  # noqa: E402


class BlindStepper:
    """Steps one robosuite/LIBERO env (``inner``) the way its ``step`` does, observables aside."""

    def __init__(self, inner):
        model = inner.sim.model._model
        if model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
            raise ValueError("blind stepping needs a one-stage integrator (mj_step2 does not run RK4); use step()")
        self._inner = inner
        self._substeps = int(inner.control_timestep / inner.model_timestep)
        self._arms = [_OscArm(robot) if _OscArm.applies(robot) else None for robot in inner.robots]
        self._slices = []
        cutoff = 0
        for robot in inner.robots:
            self._slices.append(slice(cutoff, cutoff + robot.action_dim))
            cutoff += robot.action_dim

    def step(self, action: np.ndarray) -> bool:
        """Advance one control step; returns the task's success predicate afterwards."""
        inner = self._inner
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (inner.action_dim,):
            raise ValueError(f"action must have shape ({inner.action_dim},), got {action.shape}")
        if inner.done:
            raise ValueError("executing action in terminated episode (horizon reached); reset the env")
        model, data = inner.sim.model._model, inner.sim.data._data
        inner.timestep += 1
        robot_actions = [action[s] for s in self._slices]
        fast = [(arm, a) for arm, a in zip(self._arms, robot_actions) if arm is not None]
        slow = [(robot, a) for arm, robot, a in zip(self._arms, inner.robots, robot_actions) if arm is None]
        with _forward_suppressed(inner.sim), _fast_controller_updates(self._arms):
            for substep in range(self._substeps):
                mujoco.mj_step1(model, data)  # what robosuite's sim.forward() gave the controller
                for arm, a in fast:
                    if substep == 0:
                        arm.policy_control(a)
                    else:
                        arm.control(a)
                for robot, a in slow:
                    robot.control(a, policy_step=substep == 0)
                mujoco.mj_step2(model, data)
            for arm, _a in fast:
                arm.end_step()
        inner.cur_time += inner.control_timestep
        inner.done = (inner.timestep >= inner.horizon) and not inner.ignore_done
        inner._post_process()  # LIBERO's object-state bookkeeping (e.g. stove on/off), as in _post_action
        return bool(inner._check_success())


class _OscArm:
    """robosuite's SingleArm.control, OSC run_controller and the OSC input update (libero-pro's
    robosuite-1.4 bridge) for one arm, on the substeps that are not policy steps: the name
    look-ups done once, Python call overhead trimmed, the same floating-point operations on
    the same arrays (numba kernels called with the same argument layouts)."""

    @staticmethod
    def applies(robot) -> bool:
        from robosuite.controllers.osc import OperationalSpaceController

        c = robot.controller
        update = getattr(type(c), "update", None)
        return (
            type(robot).__name__ == "SingleArm"
            and robot.has_gripper
            and type(c) is OperationalSpaceController
            and c.interpolator_pos is None
            and c.interpolator_ori is None
            and getattr(update, "__name__", "") == "_modern_controller_update"
        )

    def __init__(self, robot):
        from robosuite.models.grippers.panda_gripper import PandaGripper

        sim = robot.sim
        self.robot = robot
        self._model, self._data = sim.model._model, sim.data._data
        m = self._model
        self._site = sim.model.site_name2id(robot.controller.eef_name)
        self._qpos_index = np.asarray(robot.controller.qpos_index)
        self._qvel_index = np.asarray(robot.controller.qvel_index)
        self._qvel_slice = _as_slice(self._qvel_index)
        self._block = self._qvel_slice if isinstance(self._qvel_slice, slice) else None
        self._control_dim = robot.controller.control_dim
        self._jacp, self._jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        self._full_mass = np.zeros((m.nv, m.nv))
        self._arm_actuators = np.asarray(robot._ref_joint_actuator_indexes)
        self._arm_ctrl = _as_slice(self._arm_actuators)
        self._torque_low = m.actuator_ctrlrange[self._arm_actuators, 0].copy()
        self._torque_high = m.actuator_ctrlrange[self._arm_actuators, 1].copy()
        self._gripper_actuators = np.asarray([sim.model.actuator_name2id(a) for a in robot.gripper.actuators])
        ctrl_range = m.actuator_ctrlrange[self._gripper_actuators]
        self._gripper_bias = 0.5 * (ctrl_range[:, 1] + ctrl_range[:, 0])
        self._gripper_weight = 0.5 * (ctrl_range[:, 1] - ctrl_range[:, 0])
        # PandaGripper.format_action (clip(current + [-1, 1] * speed * sign(a), -1, 1)) in scalar floats:
        # the same IEEE operations on two numbers, without numpy's per-call overhead
        self._scalar_gripper = type(robot.gripper).format_action is PandaGripper.format_action and len(self._gripper_actuators) == 2
        self._gripper_step = (0.0, 0.0)
        self._gripper_now: list[float] = []

    @property
    def controller(self):
        """robosuite builds a new controller on every reset, so it is looked up, not kept."""
        return self.robot.controller

    def update_inputs(self, force: bool = False) -> None:
        """Controller.update without its sim.forward(): mj_step1 has just computed these stages."""
        c, m, d = self.robot.controller, self._model, self._data
        if not (c.new_update or force):
            return
        jacp, jacr, qv = self._jacp, self._jacr, self._qvel_index
        mujoco.mj_jacSite(m, d, jacp, jacr, self._site)
        c.ee_pos = d.site_xpos[self._site].copy()
        c.ee_ori_mat = d.site_xmat[self._site].reshape(3, 3).copy()
        c.ee_pos_vel = np.dot(jacp, d.qvel)
        c.ee_ori_vel = np.dot(jacr, d.qvel)
        c.joint_pos = d.qpos[self._qpos_index]
        c.joint_vel = d.qvel[qv]
        mujoco.mj_fullM(m, d, self._full_mass)
        if self._block is None:
            c.J_pos, c.J_ori = jacp[:, qv], jacr[:, qv]
            c.mass_matrix = self._full_mass[qv, :][:, qv]  # robosuite's layout, see top
        else:  # a contiguous arm: the same values in the same (Fortran) layout that fancy indexing yields
            b = self._block
            c.J_pos, c.J_ori = jacp[:, b].copy(order="F"), jacr[:, b].copy(order="F")
            c.mass_matrix = self._full_mass[b, b].copy(order="F")
        c.J_full = np.concatenate((c.J_pos, c.J_ori))  # what np.vstack builds, without its wrappers
        c.new_update = False

    def begin_step(self, action: np.ndarray) -> None:
        """After set_goal: what stays fixed for the rest of the control step — goal, gains (set
        only in set_goal) and the gripper's per-substep increment."""
        c = self.robot.controller
        self._goal_pos, self._goal_ori = c.goal_pos, np.array(c.goal_ori)  # run_controller's own copy of goal_ori
        self._kp_pos, self._kp_ori, self._kd_pos, self._kd_ori = c.kp[0:3], c.kp[3:6], c.kd[0:3], c.kd[3:6]
        if self._scalar_gripper:
            sign = float(np.sign(action[self._control_dim]))
            speed = self.robot.gripper.speed
            self._gripper_step = (-1.0 * speed * sign, 1.0 * speed * sign)  # ([-1, 1] * speed) * sign, as numpy
            self._gripper_now = [float(v) for v in self.robot.gripper.current_action]

    def policy_control(self, action: np.ndarray) -> None:
        """SingleArm.control(policy_step=True): robosuite's own set_goal, then the substep path.

        Skipped: SingleArm's history buffers (recent_qpos, recent_ee_acc, ...): no LIBERO code,
        observable or predicate reads them (only robosuite's Wipe reward does), and they cost
        ~0.15 ms per step (sensor look-ups, a 10-tap convolution per axis)."""
        self.robot.controller.set_goal(action[: self._control_dim])
        self.begin_step(action)
        self.control(action)

    def end_step(self) -> None:
        if self._scalar_gripper:
            self.robot.gripper.current_action = np.array(self._gripper_now)

    def control(self, action: np.ndarray) -> None:
        """SingleArm.control for a substep that is not a policy step."""
        robot, d = self.robot, self._data
        robot.torques = np.minimum(np.maximum(self._run_controller(), self._torque_low), self._torque_high)  # np.clip
        if self._scalar_gripper:
            now, step = self._gripper_now, self._gripper_step
            for k in (0, 1):
                now[k] = min(max(now[k] + step[k], -1.0), 1.0)
            bias, weight = self._gripper_bias, self._gripper_weight
            d.ctrl[self._gripper_actuators] = (bias[0] + weight[0] * now[0], bias[1] + weight[1] * now[1])
        else:
            gripper_action_actual = robot.gripper.format_action(action[self._control_dim :])
            d.ctrl[self._gripper_actuators] = self._gripper_bias + self._gripper_weight * gripper_action_actual
        d.ctrl[self._arm_ctrl] = robot.torques

    def _run_controller(self) -> np.ndarray:
        """OperationalSpaceController.run_controller (no interpolators) with its input update,
        operation for operation. Rewritten only where IEEE arithmetic guarantees the same bits:
        a + (-b) * c is a - b * c, and copies that are only read are skipped."""
        self.update_inputs()
        c = self.robot.controller
        ori_error = orientation_error(self._goal_ori, c.ee_ori_mat)
        desired_force = (self._goal_pos - c.ee_pos) * self._kp_pos - c.ee_pos_vel * self._kd_pos
        desired_torque = ori_error * self._kp_ori - c.ee_ori_vel * self._kd_ori
        lambda_full, lambda_pos, lambda_ori, nullspace_matrix = opspace_matrices(c.mass_matrix, c.J_full, c.J_pos, c.J_ori)
        if c.uncoupling:
            wrench = np.concatenate([np.dot(lambda_pos, desired_force), np.dot(lambda_ori, desired_torque)])
        else:
            wrench = np.dot(lambda_full, np.concatenate([desired_force, desired_torque]))
        torques = np.dot(c.J_full.T, wrench) + self._data.qfrc_bias[self._qvel_slice]
        torques += nullspace_torques(c.mass_matrix, nullspace_matrix, c.initial_joint, c.joint_pos, c.joint_vel)
        c.torques = torques
        c.new_update = True
        return torques


def _as_slice(index: np.ndarray):
    """A contiguous index as a slice (a view, no gather); other indexes unchanged."""
    index = np.asarray(index)
    if len(index) and np.array_equal(index, np.arange(index[0], index[0] + len(index))):
        return slice(int(index[0]), int(index[0]) + len(index))
    return index


@contextmanager
def _fast_controller_updates(arms):
    """Route the controllers' update() to the look-up-free copy for the duration of a step."""
    active = [arm for arm in arms if arm is not None]
    for arm in active:
        arm.controller.update = arm.update_inputs
    try:
        yield
    finally:
        for arm in active:
            del arm.controller.update


@contextmanager
def _forward_suppressed(sim):
    """The controller's own ``sim.forward()`` would recompute what mj_step1 just computed."""
    sim.forward = _no_forward
    try:
        yield
    finally:
        del sim.forward


def _no_forward() -> None:
    return None
