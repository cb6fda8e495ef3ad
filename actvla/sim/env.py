"""A LIBERO environment with a reproducible reset protocol.

Every rollout and every replay starts the same way: ``seed → reset → set_init_state →
zero carried-over controller state → settle``. Fixtures (cabinet, stove, rack) are not part
of MuJoCo's saved state and move at random on every reset, so the seed is part of an
episode's identity; with ``hard_reset=False`` the gripper command and the solver warm
start would otherwise leak from one episode into the next.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from actvla.sim import headless  # noqa: F401
from actvla.sim.fast_step import BlindStepper, UnsupportedIntegratorError
from actvla.sim.outcome import ObjectWatch, over_budget_reason
from actvla.sim.render import FastRenderer, add_camera_observables, check_profile
from actvla.sim.scene import Scene
from schemas.suite import TaskSpec

SETTLE_STEPS = 10
MAX_PLACEMENT_TRIES = 100
NOOP_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)
CAMERAS = ("agentview", "robot0_eye_in_hand")


@dataclass
class StepResult:
    obs: dict
    success: bool


class LiberoEnv:
    """One LIBERO task in MuJoCo, with or without cameras (the physics is the same)."""

    def __init__(self, task: TaskSpec, *, render: bool = False, image_size: int = 128, render_profile: str = "fast"):
        """render_profile: 'fast' (simplified render copy, see actvla.sim.render) or 'stock' (robosuite's renderer)."""
        from libero.libero.envs.env_wrapper import ControlEnv

        self.task = task
        self.render = render
        self.image_size = image_size
        self.render_profile = check_profile(render_profile)
        stock_cameras = render and render_profile == "stock"
        if not task.bddl_path.exists():
            raise FileNotFoundError(f"BDDL file of task {task.instruction!r} not found: {task.bddl_path}")
        try:
            self._env = ControlEnv(
                bddl_file_name=str(task.bddl_path),
                has_offscreen_renderer=stock_cameras,
                use_camera_obs=stock_cameras,
                camera_names=list(CAMERAS),
                camera_heights=image_size,
                camera_widths=image_size,
                hard_reset=False,
            )
        except Exception as exc:  # BDDL parse errors surface as bare KeyErrors/AssertionErrors
            raise ValueError(
                f"cannot build task {task.instruction!r} from {task.bddl_path}: {type(exc).__name__}: {exc}. "
                "Check that the BDDL file parses and names only objects and regions LIBERO knows."
            ) from exc
        self._blind = None
        self._renderer = None
        self._watch: ObjectWatch | None = None
        if render and not stock_cameras:
            self._renderer = FastRenderer(self.inner.sim, self.inner.model.get_xml(), CAMERAS, image_size=image_size)
            add_camera_observables(self.inner, self._renderer)

    # -- episode protocol -------------------------------------------------------------
    def reset(self, seed: int, init_state: np.ndarray | None = None, *, stock: bool = False) -> tuple[dict, np.ndarray]:
        """Reset reproducibly; returns (obs after settling, the pre-settle state to store).

        A sampled start is set as an init state too, so that a rollout observes what its replay from
        the stored state observes (robosuite's observables otherwise sample one substep apart; the
        physics is the same). `stock`: settle with robosuite's own steps (see step)."""
        self._place(seed, sampled=init_state is None)
        start = self.sim_state() if init_state is None else np.asarray(init_state, dtype=np.float64)
        obs = self._env.set_init_state(start)
        self._zero_carryover()
        start_state = self.sim_state()
        for _ in range(SETTLE_STEPS):
            obs = self._observed_step(NOOP_ACTION, stock)
        self._watch = ObjectWatch(self.inner)
        return obs, start_state

    def sampled_start(self, seed: int) -> np.ndarray:
        """The pre-settle state `reset(seed)` starts from without an init state: LIBERO's placements at `seed`."""
        self._place(seed, sampled=True)
        return self.sim_state()

    def _place(self, seed: int, *, sampled: bool) -> None:
        """LIBERO's placements at `seed`, a function of the seed alone.

        LIBERO puts an object that starts on a fixture's region (a bowl on the stove) where that
        fixture's site stood before the reset placed the fixture anew: one reset at a seed gives
        another scene after every history (the previous episode's draw). A second reset at the same
        seed reads the sites of the fixtures this seed placed. An init state sets every object, so
        one reset (fixtures only) serves it."""
        for _ in range(2 if sampled else 1):
            self._env.seed(seed)
            self._sample_placements()

    def _sample_placements(self) -> dict:
        """The inner env's reset, retried on a failed placement sample as LIBERO's wrapper does.

        LIBERO's own `ControlEnv.reset` retries in a `finally: continue`, which swallows every
        exception and hangs forever on a real error; here only RandomizationError is retried.
        """
        from robosuite.utils.errors import RandomizationError

        for _ in range(MAX_PLACEMENT_TRIES):
            try:
                return self._env.env.reset()
            except RandomizationError:
                continue
        raise RuntimeError(
            f"task {self.task.instruction!r}: no valid object placement in {MAX_PLACEMENT_TRIES} samples; "
            f"check the init regions of {self.task.bddl_path}"
        )

    def step(self, action: np.ndarray, *, stock: bool = False) -> StepResult:
        """One control step and the observation robosuite's `env.step` returns.

        By default through the fast stepper (actvla.sim.fast_step), which gives the stock step's
        simulation and observation bit for bit at ~3x its rate; `stock=True` runs robosuite's own
        step (the reference the tests compare against)."""
        action = np.asarray(action, dtype=np.float64)
        obs = self._observed_step(action, stock)
        self._watched()
        return StepResult(obs=obs, success=bool(self._env.check_success()))

    def _observed_step(self, action: np.ndarray, stock: bool = False) -> dict:
        stepper = None if stock else self._stepper()
        if stepper is None:
            return self._env.step(action)[0]
        stepper.step(action, observed=True)
        return self.inner._get_observations()

    def step_blind(self, action: np.ndarray) -> bool:
        """A step that updates no observable: the same simulation as step(), bitwise; returns
        success. observe() then builds the observation at the step's end, which is not the one
        step() returns (robosuite samples one substep earlier, see ObservableClock)."""
        stepper = self._stepper()
        if stepper is None:
            return self.step(action).success
        success = stepper.step(action)
        self._watched()
        return success

    def _stepper(self) -> BlindStepper | None:
        """The fast stepper; None where it does not apply (an RK4 integrator), and the stock step runs."""
        if self._blind is None:
            try:
                self._blind = BlindStepper(self.inner)
            except UnsupportedIntegratorError:
                self._blind = False
        return self._blind or None

    def _watched(self) -> None:
        if self._watch is not None:
            self._watch.update()

    def over_budget_reason(self, step_budget: int) -> str:
        """Why the episode since the last reset has not succeeded (see actvla.sim.outcome)."""
        return over_budget_reason(step_budget, self._watch)

    def observe(self) -> dict:
        """The observation dict at the current state (e.g. after blind steps)."""
        return self.inner._get_observations(force_update=True)

    def _zero_carryover(self) -> None:
        inner = self._env.env
        for robot in inner.robots:
            robot.gripper.current_action = np.zeros_like(robot.gripper.current_action)
            robot.controller.reset_goal()
        inner.sim.data.qacc_warmstart[:] = 0.0

    # -- state ------------------------------------------------------------------------
    def sim_state(self) -> np.ndarray:
        return np.asarray(self._env.get_sim_state(), dtype=np.float64).copy()

    @cached_property
    def object_bodies(self) -> dict[str, int]:
        """{name an object or fixture goes by (actvla.sim.naming): its MuJoCo body id}, for what the scene
        holds: an object its BDDL file declares but never places is left out, so recordings write it as absent."""
        scene = Scene(self.inner)
        unplaced = scene.unplaced()
        return {key: self.inner.obj_body_id[i] for i, key in scene.names.items() if i not in unplaced}

    def check_success(self) -> bool:
        return bool(self._env.check_success())

    @property
    def inner(self):
        """The robosuite/LIBERO environment (for object poses, regions and predicates)."""
        return self._env.env

    def close(self) -> None:
        self._env.close()
        if self._renderer is not None:
            self._renderer.close()

    def __enter__(self) -> "LiberoEnv":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
