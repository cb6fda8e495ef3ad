"""Blind control steps: robosuite's ``env.step`` without the work that does not move the simulation.

A stock LIBERO step runs, per physics substep, ``mj_forward`` twice (robosuite's loop and the
controller's update), the controller, ``mj_step`` (which runs the forward pass again) and an
update of ~50 observables; afterwards the success predicate three times and the observation
dict. Only the controller's inputs (position and velocity stages) and one integration per
substep shape the trajectory, so a blind step runs ``mj_step1`` (position + velocity stages),
robosuite's OSC maths unchanged (its inputs gathered without the repeated name look-ups and
kept in buffers, the element-wise glue between its kernels fused into three small numba
kernels: copies, and +, -, *, min/max in numpy's order, no fast-math so no fused
multiply-adds), and ``mj_step2`` (actuation, constraint solve, integration): the same
floating-point work on the same state, hence bitwise-equal states (tests/test_render.py checks
whole episodes against the stock step, the fallback numpy path and each kernel against numpy). Keep the controller inputs' array layouts as robosuite makes them: e.g.
indexing the mass matrix with ``np.ix_`` instead of two fancy indexes flips last bits (the
numba kernels are compiled per layout; fancy indexing yields Fortran-ordered blocks).

Where a blind step's time goes (libero_goal, 2 shared cores, hot-loop medians; see
bench/bench_render.py). Per substep:
- MuJoCo: mj_step1 ~45 µs + mj_step2 ~10 µs; a single mj_step costs the same (61.5 µs split,
  62.0 single, 61.1 with the controller as an ``mjcb_control`` callback inside mj_step: no gain,
  so the split stays). Replaying the episode's controls runs at ~66-69 µs per substep, but
  inside a blind step the same calls take ~75 µs (cache and branch-predictor pollution); that
  penalty did not shrink when the Python glue shrank (74.8 µs before, 76.4 after, same run):
  it comes from the controller's numba/LAPACK working set, not from the amount of Python.
- the controller, 28 µs (40.3 before, same run): robosuite's numba kernels ~19 µs
  (opspace_matrices 16.8 — a 7×7 inverse and three SVD pseudo-inverses —, nullspace torques
  1.3, orientation error 0.95), which must run as they are to keep the bits; input gather 2.7
  (mj_jacSite 0.55, the two velocity products 1.0, one copying kernel for the Jacobian blocks
  and the inertia block 0.6, read straight from MjData's sparse inertia instead of
  mj_fullM + fancy indexing); the desired-wrench kernel ~0.5; the BLAS products (numpy's,
  unchanged: wrench 0.9, J^T w 0.6); the finishing kernel (bias + nullspace, np.clip, gripper,
  ctrl writes) ~0.7; remaining Python ~2.5. Numba's dispatch is cheap (~0.2 µs + 0.05 per
  array argument; calling the compiled entry point directly saves 0.1-0.25 µs, not done), but
  returning fresh arrays costs ~0.4 µs each, so the small kernels write into buffers.
Per control step: set_goal 21 µs (with its gather), begin_step 2.8, _post_process 4.4,
_check_success 1.4; robosuite's history buffers (~0.15 ms) are skipped (see policy_control).
So a blind step runs at ~0.58-0.60 of the same episode's raw mj_step rate (0.50-0.51 before
these changes in the same side-by-side run): the physics proper is ~62% of it, robosuite's
OSC kernels ~17%, and what remains is ~12 µs per substep of glue, gathers and BLAS calls.

Observables: a blind step updates none (``LiberoEnv.step_blind``); an observed one
(``LiberoEnv.step``) runs robosuite's update in the substeps where it samples, and only there
(ObservableClock), so its observation is the stock step's, bit for bit (tests/test_render.py), at
~3x the stock rate and ~0.9 of a blind step's (bench/bench_render.py).
"""
from __future__ import annotations

from contextlib import contextmanager

import numba
import numpy as np

from actvla.sim import headless  # noqa: F401

import mujoco  # noqa: E402
from robosuite.utils.control_utils import nullspace_torques, opspace_matrices, orientation_error  # noqa: E402


class UnsupportedIntegratorError(ValueError):
    """The model's integrator has several stages; robosuite's own step must run it."""


class BlindStepper:
    """Steps one robosuite/LIBERO env (``inner``) the way its ``step`` does, observables aside."""

    def __init__(self, inner):
        self._bind(inner)

    def _bind(self, inner) -> None:
        """Look up what stays fixed while the env keeps its MjData (views, indexes, buffers)."""
        model = inner.sim.model._model
        if model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4:
            raise UnsupportedIntegratorError("fast stepping needs a one-stage integrator (mj_step2 does not run RK4)")
        self._inner = inner
        self._data = inner.sim.data._data
        self._substeps = int(inner.control_timestep / inner.model_timestep)
        self._clock = ObservableClock(inner)
        self._arms = [_OscArm(robot) if _OscArm.applies(robot) else None for robot in inner.robots]
        self._slices = []
        cutoff = 0
        for robot in inner.robots:
            self._slices.append(slice(cutoff, cutoff + robot.action_dim))
            cutoff += robot.action_dim
        # the common case, one OSC arm and nothing else: a loop without the per-robot dispatch
        self._single = self._arms[0] if len(self._arms) == 1 else None

    def step(self, action: np.ndarray, *, observed: bool = False) -> bool:
        """Advance one control step; returns the task's success predicate afterwards.

        `observed`: also update the observables as robosuite's step does (see ObservableClock), so
        that ``inner._get_observations()`` is then the stock step's observation, bit for bit."""
        inner = self._inner
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (inner.action_dim,):
            raise ValueError(f"action must have shape ({inner.action_dim},), got {action.shape}")
        if inner.done:
            raise ValueError("executing action in terminated episode (horizon reached); reset the env")
        if inner.sim.data._data is not self._data:  # a hard reset rebuilt the simulation
            self._bind(inner)
        model, data = inner.sim.model._model, self._data
        inner.timestep += 1
        last = self._substeps - 1
        step1, step2 = mujoco.mj_step1, mujoco.mj_step2
        plan = self._clock.plan(self._substeps) if observed else None
        with _forward_suppressed(inner.sim), _fast_controller_updates(self._arms):
            if self._single is not None:
                arm = self._single
                for substep in range(self._substeps):
                    step1(model, data)  # what robosuite's sim.forward() gave the controller
                    if substep == 0:
                        arm.policy_control(action, substep == last)
                    else:
                        arm.control(substep == last)
                    step2(model, data)
                    if plan is not None:
                        plan.after_substep(substep)
            else:
                robot_actions = [action[s] for s in self._slices]
                fast = [(arm, a) for arm, a in zip(self._arms, robot_actions) if arm is not None]
                slow = [(robot, a) for arm, robot, a in zip(self._arms, inner.robots, robot_actions) if arm is None]
                for substep in range(self._substeps):
                    step1(model, data)
                    for arm, a in fast:
                        if substep == 0:
                            arm.policy_control(a, substep == last)
                        else:
                            arm.control(substep == last)
                    for robot, a in slow:
                        robot.control(a, policy_step=substep == 0)
                    step2(model, data)
                    if plan is not None:
                        plan.after_substep(substep)
            for arm in self._arms:
                if arm is not None:
                    arm.end_step()
        if plan is not None:
            plan.finish()
        inner.cur_time += inner.control_timestep
        inner.done = (inner.timestep >= inner.horizon) and not inner.ignore_done
        inner._post_process()  # LIBERO's object-state bookkeeping (e.g. stove on/off), as in _post_action
        return bool(inner._check_success())


class ObservableClock:
    """Which substeps of a control step robosuite's observable updates would sample in.

    robosuite updates every observable after each of a step's 25 substeps; an observable runs its
    sensor once per sampling period, in the first substep of it when it has no delay, and otherwise
    only advances a timer. LIBERO samples at the control rate, in the step's 24th substep after its
    reset's settling steps, so `env.step`'s observation shows the scene one substep (2 ms) before
    the step ends, not at its end. The timers do not depend on the physics: for observables that
    share one clock (same timer, sampling period, no delay) the sampling substeps are planned
    before the step, the real update runs there alone, and the timers of the other substeps are
    advanced here with robosuite's float operations. Observables on other clocks get the real
    update after every substep.
    """

    def __init__(self, inner):
        self._inner = inner

    def _shared(self) -> tuple[list, float, bool, float] | None:
        enabled = [o for o in self._inner._observables.values() if o._enabled]
        if not enabled:
            return None
        first = enabled[0]
        clock = (first._time_since_last_sample, first._sampled, first._sampling_timestep)
        if any((o._time_since_last_sample, o._sampled, o._sampling_timestep) != clock or o._current_delay != 0.0
               for o in enabled):
            return None
        return enabled, *clock

    def plan(self, substeps: int) -> "StepPlan":
        shared = self._shared()
        if shared is None:
            return StepPlan(self._inner, None, {}, (0.0, False))
        enabled, t, sampled, period = shared
        dt = self._inner.model_timestep
        samples: dict[int, tuple[float, bool]] = {}
        for k in range(substeps):
            before = (t, sampled)
            t += dt  # Observable.update, without the sensor
            sample = not sampled and period >= t
            if t >= period and not (sampled or sample):
                sample = True  # robosuite's late sample (its "sampling rate too low" warning)
            if sample:
                samples[k] = before
                sampled = True
            if t >= period:
                t %= period
                sampled = False
        return StepPlan(self._inner, enabled, samples, (t, sampled))


class StepPlan:
    """One control step's observable updates (see ObservableClock)."""

    def __init__(self, inner, enabled: list | None, samples: dict[int, tuple[float, bool]], end: tuple[float, bool]):
        self._inner, self._enabled, self._samples, self._end = inner, enabled, samples, end
        self._every_substep = enabled is None

    def after_substep(self, k: int) -> None:
        if self._every_substep:
            self._inner._update_observables()
            return
        before = self._samples.get(k)
        if before is None:
            return
        for o in self._enabled:
            o._time_since_last_sample, o._sampled = before
        self._inner._update_observables()
        if any(o._current_delay != 0.0 for o in self._enabled):  # a delayer drew a delay: plan no further
            self._every_substep = True

    def finish(self) -> None:
        if not self._every_substep:
            for o in self._enabled:
                o._time_since_last_sample, o._sampled = self._end


class _OscArm:
    """robosuite's SingleArm.control, OSC run_controller and the OSC input update (libero-pro's
    robosuite-1.4 bridge) for one arm: the name look-ups done once, MuJoCo's arrays read
    through views made once, the controller's inputs kept in locals (written to the controller
    once, at the last substep, as robosuite leaves them), robosuite's numba kernels called with
    the argument layouts robosuite gives them, and the element-wise glue between them fused
    into two small numba kernels doing the same IEEE operations in the same order."""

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
        m, d = self._model, self._data
        self._site = sim.model.site_name2id(robot.controller.eef_name)
        self._qpos_index = np.asarray(robot.controller.qpos_index)
        self._qvel_index = np.asarray(robot.controller.qvel_index)
        self._qvel_slice = _as_slice(self._qvel_index)
        self._control_dim = robot.controller.control_dim
        self._jacp, self._jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        self._full_mass = np.zeros((m.nv, m.nv))
        # views into MjData, made once (its buffers live as long as the MjData)
        self._qvel = d.qvel
        self._ee_pos = d.site_xpos[self._site]
        self._ee_ori_mat = d.site_xmat[self._site].reshape(3, 3)
        self._arm_actuators = np.asarray(robot._ref_joint_actuator_indexes)
        self._arm_ctrl = _as_slice(self._arm_actuators)
        self._torque_low = m.actuator_ctrlrange[self._arm_actuators, 0].copy()
        self._torque_high = m.actuator_ctrlrange[self._arm_actuators, 1].copy()
        self._gripper_actuators = np.asarray([sim.model.actuator_name2id(a) for a in robot.gripper.actuators], dtype=np.int64)
        ctrl_range = m.actuator_ctrlrange[self._gripper_actuators]
        self._gripper_bias = 0.5 * (ctrl_range[:, 1] + ctrl_range[:, 0])
        self._gripper_weight = 0.5 * (ctrl_range[:, 1] - ctrl_range[:, 0])
        # PandaGripper.format_action (clip(current + [-1, 1] * speed * sign(a), -1, 1)) element by
        # element: the same IEEE operations on two numbers, without numpy's per-call overhead
        self._scalar_gripper = type(robot.gripper).format_action is PandaGripper.format_action and len(self._gripper_actuators) == 2
        self._gripper_step = np.zeros(2)
        self._gripper_now = np.zeros(2)
        self._gains = np.zeros((4, 3))  # kp_pos, kd_pos, kp_ori, kd_ori, fixed within a control step
        self._force, self._torque, self._wrench = np.zeros(3), np.zeros(3), np.zeros(6)
        qpos_slice, mass_index = _as_slice(self._qpos_index), _mass_gather_index(m, self._qvel_index)
        # the fused path: a contiguous arm (joints, dofs, actuators), a Panda gripper and a
        # sparse-inertia gather; otherwise the same maths through numpy calls
        self._fused = (
            isinstance(qpos_slice, slice)
            and isinstance(self._qvel_slice, slice)
            and isinstance(self._arm_ctrl, slice)
            and self._scalar_gripper
            and mass_index is not None
        )
        if self._fused:
            n = len(self._qvel_index)
            self._joint_pos, self._joint_vel = d.qpos[qpos_slice], d.qvel[self._qvel_slice]
            # robosuite's input layouts (fancy indexing yields Fortran-ordered blocks, np.vstack of
            # those a Fortran-ordered stack): the numba kernels are compiled per layout
            self._j_pos, self._j_ori = np.zeros((3, n), order="F"), np.zeros((3, n), order="F")
            self._j_full, self._mass = np.zeros((6, n), order="F"), np.zeros((n, n), order="F")
            self._torques, self._clipped = np.zeros(n), np.zeros(n)
            self._gather_args = (self._jacp, self._jacr, self._qvel_slice.start, _sparse_mass(d), mass_index,
                                 self._j_pos, self._j_ori, self._j_full, self._mass)
            self._finish_args = (d.qfrc_bias[self._qvel_slice], self._torque_low, self._torque_high, d.ctrl,
                                 self._arm_ctrl.start, self._gripper_now, self._gripper_step, self._gripper_bias,
                                 self._gripper_weight, self._gripper_actuators, self._torques, self._clipped)

    @property
    def controller(self):
        """robosuite builds a new controller on every reset, so it is looked up, not kept."""
        return self.robot.controller

    def _gather(self):
        """The controller's inputs after mj_step1, as _modern_controller_update computes them
        (without its sim.forward: mj_step1 has just computed these stages), in robosuite's
        layouts. On the fused path the arrays are this arm's buffers and views into MjData,
        valid until the next mj_step2 and copied where kept (see _record)."""
        m, d, jacp, jacr = self._model, self._data, self._jacp, self._jacr
        mujoco.mj_jacSite(m, d, jacp, jacr, self._site)
        qvel = self._qvel
        pos_vel, ori_vel = np.dot(jacp, qvel), np.dot(jacr, qvel)
        if self._fused:
            _gather_arm(*self._gather_args)  # copies only: Jacobian columns, mass block
            return pos_vel, ori_vel, self._joint_pos, self._joint_vel, self._j_pos, self._j_ori, self._j_full, self._mass
        qv = self._qvel_index
        j_pos, j_ori = jacp[:, qv], jacr[:, qv]
        j_full = np.concatenate((j_pos, j_ori))  # what np.vstack builds, without its wrappers
        mujoco.mj_fullM(m, d, self._full_mass)
        mass = self._full_mass[qv, :][:, qv]  # robosuite's layout, see top
        return pos_vel, ori_vel, d.qpos[self._qpos_index], d.qvel[qv], j_pos, j_ori, j_full, mass

    def _record(self, c, inputs) -> None:
        """The controller's input attributes as robosuite's update() leaves them (own arrays,
        layouts kept: np.array copies in the source's order)."""
        pos_vel, ori_vel, joint_pos, joint_vel, j_pos, j_ori, j_full, mass = inputs
        c.ee_pos = self._ee_pos.copy()
        c.ee_ori_mat = self._ee_ori_mat.copy()
        c.ee_pos_vel, c.ee_ori_vel = pos_vel, ori_vel
        c.joint_pos, c.joint_vel = np.array(joint_pos), np.array(joint_vel)
        c.J_pos, c.J_ori, c.J_full, c.mass_matrix = np.array(j_pos), np.array(j_ori), np.array(j_full), np.array(mass)

    def update_inputs(self, force: bool = False) -> None:
        """Controller.update (robosuite calls it from set_goal on the policy substep)."""
        c = self.robot.controller
        if not (c.new_update or force):
            return
        self._record(c, self._gather())
        c.new_update = False

    def begin_step(self, action: np.ndarray) -> None:
        """After set_goal: what stays fixed for the rest of the control step — goal, gains (set
        only in set_goal) and the gripper's per-substep increment."""
        c = self.robot.controller
        self._goal_pos, self._goal_ori = c.goal_pos, np.array(c.goal_ori)  # run_controller's own copy of goal_ori
        self._gains[0], self._gains[1], self._gains[2], self._gains[3] = c.kp[0:3], c.kd[0:3], c.kp[3:6], c.kd[3:6]
        self._initial_joint = c.initial_joint
        self._uncoupling = c.uncoupling
        if self._scalar_gripper:
            sign = float(np.sign(action[self._control_dim]))
            speed = self.robot.gripper.speed
            self._gripper_step[:] = (-1.0 * speed * sign, 1.0 * speed * sign)  # ([-1, 1] * speed) * sign, as numpy
            self._gripper_now[:] = self.robot.gripper.current_action
        else:
            self._gripper_action = action[self._control_dim :]

    def policy_control(self, action: np.ndarray, last: bool = False) -> None:
        """SingleArm.control(policy_step=True): robosuite's own set_goal, then the substep path.

        Skipped: SingleArm's history buffers (recent_qpos, recent_ee_acc, ...): no LIBERO code,
        observable or predicate reads them (only robosuite's Wipe reward does), and they cost
        ~0.15 ms per step (sensor look-ups, a 10-tap convolution per axis).

        A controller robosuite has just built (every reset does) holds the inputs of its
        construction and no pending update, and robosuite's policy substep runs on those: that
        substep is robosuite's own here, and the fast path takes over from the next."""
        if not self.robot.controller.new_update:
            self.robot.control(action, policy_step=True)
            self.begin_step(action)
            return
        self.robot.controller.set_goal(action[: self._control_dim])
        self.begin_step(action)
        self.control(last)

    def end_step(self) -> None:
        if self._scalar_gripper:
            self.robot.gripper.current_action = self._gripper_now.copy()

    def control(self, last: bool = False) -> None:
        """SingleArm.control + OperationalSpaceController.run_controller (no interpolators) for
        one substep, operation for operation. Rewritten only where IEEE arithmetic guarantees the
        same bits: a + (-b) * c is a - b * c, np.clip is min(max(.)), element-wise operations
        fused into a kernel in the same order, results written into buffers instead of fresh
        arrays, and copies that are only read are skipped."""
        inputs = self._gather()
        pos_vel, ori_vel, joint_pos, joint_vel, j_pos, j_ori, j_full, mass = inputs
        ori_error = orientation_error(self._goal_ori, self._ee_ori_mat)
        force, torque, wrench = self._force, self._torque, self._wrench
        _desired_wrench(self._goal_pos, self._ee_pos, pos_vel, ori_error, ori_vel, self._gains, force, torque)
        lambda_full, lambda_pos, lambda_ori, nullspace_matrix = opspace_matrices(mass, j_full, j_pos, j_ori)
        if self._uncoupling:  # np.concatenate([np.dot(lambda_pos, force), np.dot(lambda_ori, torque)])
            np.dot(lambda_pos, force, out=wrench[:3])
            np.dot(lambda_ori, torque, out=wrench[3:])
        else:
            wrench = np.dot(lambda_full, np.concatenate([force, torque]))
        null_torques = nullspace_torques(mass, nullspace_matrix, self._initial_joint, joint_pos, joint_vel)
        if self._fused:
            _finish(np.dot(j_full.T, wrench), null_torques, *self._finish_args)
            torques, clipped = self._torques, self._clipped
            if last:
                torques, clipped = torques.copy(), clipped.copy()
        else:
            torques = np.dot(j_full.T, wrench) + self._data.qfrc_bias[self._qvel_slice]
            torques += null_torques
            clipped = np.minimum(np.maximum(torques, self._torque_low), self._torque_high)  # np.clip
            self._actuate_gripper()
            self._data.ctrl[self._arm_ctrl] = clipped
        if last:  # leave robosuite's bookkeeping as its own step does
            c = self.robot.controller
            self._record(c, inputs)
            c.torques = torques
            c.new_update = True
            self.robot.torques = clipped

    def _actuate_gripper(self) -> None:
        d = self._data
        if self._scalar_gripper:
            now, step = self._gripper_now, self._gripper_step
            for k in (0, 1):
                now[k] = min(max(now[k] + step[k], -1.0), 1.0)
            d.ctrl[self._gripper_actuators] = self._gripper_bias + self._gripper_weight * now
        else:
            gripper_action_actual = self.robot.gripper.format_action(self._gripper_action)
            d.ctrl[self._gripper_actuators] = self._gripper_bias + self._gripper_weight * gripper_action_actual


@numba.njit(cache=True)
def _gather_arm(jacp, jacr, start, sparse_mass, mass_index, j_pos, j_ori, j_full, mass):
    """Copies only: the arm's Jacobian columns into J_pos, J_ori and their stack J_full, and
    the arm's block of the inertia (mass[i, j] = sparse_mass[mass_index[i, j]])."""
    n = j_pos.shape[1]
    for k in range(n):
        for r in range(3):
            j_pos[r, k] = jacp[r, start + k]
            j_ori[r, k] = jacr[r, start + k]
            j_full[r, k] = jacp[r, start + k]
            j_full[3 + r, k] = jacr[r, start + k]
    for i in range(n):
        for j in range(n):
            mass[i, j] = sparse_mass[mass_index[i, j]]


@numba.njit(cache=True)
def _desired_wrench(goal_pos, ee_pos, pos_vel, ori_error, ori_vel, gains, force, torque):
    """run_controller's desired force and torque: (goal - pos) * kp - vel * kd per element
    (gains rows: kp_pos, kd_pos, kp_ori, kd_ori); no fast-math, so no fused multiply-add."""
    for k in range(3):
        force[k] = (goal_pos[k] - ee_pos[k]) * gains[0, k] - pos_vel[k] * gains[1, k]
        torque[k] = ori_error[k] * gains[2, k] - ori_vel[k] * gains[3, k]


@numba.njit(cache=True)
def _finish(task_torques, null_torques, bias, low, high, ctrl, arm_start, grip_now, grip_step, grip_bias, grip_weight,
            grip_actuators, torques, clipped):
    """(J^T w + bias) + nullspace torques, np.clip to the torque limits, the Panda gripper's
    clipped command update, both written to ctrl; torques and clipped are outputs."""
    for k in range(task_torques.shape[0]):
        t = task_torques[k] + bias[k]
        t = t + null_torques[k]
        torques[k] = t
        v = low[k] if t < low[k] else t  # np.maximum, then np.minimum (NaN passes through as there)
        v = high[k] if v > high[k] else v
        clipped[k] = v
        ctrl[arm_start + k] = v
    for k in range(grip_actuators.shape[0]):
        g = grip_now[k] + grip_step[k]
        g = -1.0 if g < -1.0 else g
        g = 1.0 if g > 1.0 else g
        grip_now[k] = g
        ctrl[grip_actuators[k]] = grip_bias[k] + grip_weight[k] * g


def _sparse_mass(data) -> np.ndarray:
    """The sparse inertia matrix that mj_fullM expands (``M`` in MuJoCo 3.17, ``qM`` before)."""
    return data.M if hasattr(data, "M") else data.qM


def _mass_gather_index(model, qvel_index: np.ndarray):
    """Indexes into the sparse inertia such that ``sparse[index].T`` is the arm's block of
    mj_fullM's dense matrix (which only copies entries; found by expanding 1, 2, 3, ... through
    mj_fullM itself), or None where the block holds structural zeros."""
    probe = mujoco.MjData(model)
    sparse = _sparse_mass(probe)
    sparse[:] = np.arange(1, sparse.shape[0] + 1, dtype=np.float64)
    dense = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, probe, dense)
    block = dense[qvel_index, :][:, qvel_index]
    if (block <= 0).any():
        return None
    return (block - 1).astype(np.int64)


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
