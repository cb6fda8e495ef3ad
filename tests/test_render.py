"""Fast rendering and blind stepping change nothing about the simulated trajectory.

Real LIBERO scenes in MuJoCo; states are compared bit for bit over whole episodes.
"""
from __future__ import annotations

import numpy as np
import pytest

from actvla.sim.env import LiberoEnv
from actvla.sim.render import MeshData, simplify_mesh
from actvla.sim.suites import load_init_states, load_suite

TASK = "put the bowl on the plate"


@pytest.fixture(scope="module", autouse=True)
def render_cache(tmp_path_factory):
    """One render-model cache for this module, so the simplified scene is built once."""
    mp = pytest.MonkeyPatch()
    mp.setenv("ACTVLA_RENDER_CACHE", str(tmp_path_factory.mktemp("render-cache")))
    yield
    mp.undo()


@pytest.fixture(scope="module")
def task():
    return load_suite("libero_goal").task(TASK)


@pytest.fixture(scope="module")
def init_states(task):
    return load_init_states(task)


def wandering_actions(n: int, seed: int) -> np.ndarray:
    """A smooth random walk of the hand with the gripper toggling: contacts, grasps, joint limits."""
    rng = np.random.default_rng(seed)
    arm = np.clip(np.cumsum(rng.normal(0.0, 0.25, (n, 6)), axis=0) * 0.3, -1.0, 1.0)
    gripper = np.where((np.arange(n) // 40) % 2 == 0, -1.0, 1.0)[:, None]
    return np.concatenate([arm, gripper], axis=1)


def stepped_states(env: LiberoEnv, seed: int, init, actions, *, blind: bool, extras: list | None = None):
    """States after each step, by robosuite's stock step or by a blind one; `extras` collects what
    robosuite keeps outside the sim state."""
    _, start = env.reset(seed, init, stock=not blind)
    states, successes = [start], []
    robot = env.inner.robots[0]
    for a in actions:
        successes.append(env.step_blind(a) if blind else env.step(a, stock=True).success)
        states.append(env.sim_state())
        if extras is not None:
            extras.append(np.concatenate([robot.gripper.current_action, robot.torques, robot.controller.torques]))
    return np.array(states), successes


def observed_episode(env: LiberoEnv, seed: int, init, actions, *, stock: bool) -> tuple[list[dict], np.ndarray, list[bool]]:
    """The observations step() returns over an episode (the reset's first), states and successes."""
    obs, start = env.reset(seed, init, stock=stock)
    observations, states, successes = [obs], [start], []
    for a in actions:
        result = env.step(a, stock=stock)
        observations.append(result.obs)
        states.append(env.sim_state())
        successes.append(result.success)
    return observations, np.array(states), successes


def assert_same_observations(stock: list[dict], fast: list[dict]) -> None:
    assert len(stock) == len(fast)
    for t, (s, f) in enumerate(zip(stock, fast)):
        assert list(s) == list(f), f"step {t}: observation keys differ"
        for key in s:
            assert np.array_equal(s[key], f[key]), f"step {t}: {key} differs"


def _kernel_signatures():
    from robosuite.utils.control_utils import nullspace_torques, opspace_matrices, orientation_error

    return {k.__name__: list(k.signatures) for k in (nullspace_torques, opspace_matrices, orientation_error)}


def test_blind_steps_are_bitwise_the_stock_steps_over_whole_episodes(task, init_states):
    actions = wandering_actions(task.step_budget, seed=0)
    stock_extras, blind_extras = [], []
    with LiberoEnv(task) as env:
        stock, stock_success = stepped_states(env, 7, init_states[0], actions, blind=False, extras=stock_extras)
        stock_signatures = _kernel_signatures()
        blind, blind_success = stepped_states(env, 7, init_states[0], actions, blind=True, extras=blind_extras)
        # robosuite's numba kernels got the argument layouts the stock step gives them (no new specialisation)
        assert _kernel_signatures() == stock_signatures
        assert env._blind._arms[0]._fused, "the libero Panda arm should take the fused path"
        # a second blind episode in the same env: nothing may carry over (robosuite rebuilds controllers on reset)
        again, _ = stepped_states(env, 7, init_states[0], actions[:60], blind=True)
    assert np.abs(stock[-1] - stock[0]).max() > 0.05, "the episode should move the scene"
    assert np.array_equal(stock, blind)
    assert blind_success == stock_success
    # the scalar gripper update and the trimmed OSC path leave robosuite's own bookkeeping as stock does
    assert np.array_equal(np.array(stock_extras), np.array(blind_extras))
    assert np.array_equal(again, stock[:61])


def test_blind_steps_without_the_fused_kernels_are_bitwise_the_stock_steps(task, init_states):
    """The numpy fallback (non-contiguous arms, other grippers) runs the same maths."""
    actions = wandering_actions(70, seed=5)
    with LiberoEnv(task) as env:
        stock, _ = stepped_states(env, 2, init_states[6], actions, blind=False)
        env.step_blind(actions[0])  # build the stepper, then switch its arm to the fallback
        env._blind._arms[0]._fused = False
        blind, _ = stepped_states(env, 2, init_states[6], actions, blind=True)
    assert np.array_equal(stock, blind)


def test_fused_kernels_do_numpys_operations_bit_for_bit():
    from actvla.sim.fast_step import _desired_wrench, _finish

    rng = np.random.default_rng(0)
    for _ in range(200):
        goal, pos, pos_vel, ori_err, ori_vel = (rng.normal(0, 1, 3) * 10.0 ** rng.integers(-6, 3) for _ in range(5))
        kp = rng.uniform(1, 300, 6)
        kd = 2 * np.sqrt(kp) * rng.uniform(0.5, 2)
        gains = np.array([kp[0:3], kd[0:3], kp[3:6], kd[3:6]])
        force, torque = np.empty(3), np.empty(3)
        _desired_wrench(goal, pos, pos_vel, ori_err, ori_vel, gains, force, torque)
        # run_controller's own expressions
        assert np.array_equal(force, np.multiply(np.array(goal - pos), np.array(kp[0:3])) + np.multiply(-pos_vel, kd[0:3]))
        assert np.array_equal(torque, np.multiply(np.array(ori_err), np.array(kp[3:6])) + np.multiply(-ori_vel, kd[3:6]))

        task_t, bias, null_t = (rng.normal(0, 1, 7) * 10.0 ** rng.integers(-3, 3) for _ in range(3))
        low, high = -rng.uniform(0.5, 90, 7), rng.uniform(0.5, 90, 7)
        now, step = rng.uniform(-1, 1, 2), np.array([-1.0, 1.0]) * rng.uniform(0, 0.5) * rng.choice([-1.0, 0.0, 1.0])
        g_bias, g_weight = rng.normal(0, 0.02, 2), rng.uniform(0, 0.04, 2)
        ctrl, torques, clipped, grip_now = np.zeros(12), np.empty(7), np.empty(7), now.copy()
        _finish(task_t, null_t, bias, low, high, ctrl, 1, grip_now, step, g_bias, g_weight, np.array([9, 10]), torques, clipped)
        expected = task_t + bias
        expected += null_t
        assert np.array_equal(torques, expected)
        assert np.array_equal(clipped, np.clip(expected, low, high)) and np.array_equal(ctrl[1:8], clipped)
        assert np.array_equal(grip_now, np.clip(now + step, -1.0, 1.0))
        assert np.array_equal(ctrl[9:11], g_bias + g_weight * np.clip(now + step, -1.0, 1.0))


def test_fused_gather_copies_robosuites_controller_inputs(task, init_states):
    import mujoco

    with LiberoEnv(task) as env:
        env.reset(3, init_states[3])
        for a in wandering_actions(20, seed=6):
            env.step_blind(a)
        arm, c = env._blind._arms[0], env.inner.robots[0].controller
        m, d = env.inner.sim.model._model, env.inner.sim.data._data
        mujoco.mj_step1(m, d)
        pos_vel, ori_vel, joint_pos, joint_vel, j_pos, j_ori, j_full, mass = arm._gather()
        c.update(force=True)  # libero-pro's update: sim.forward() (the same stages), then robosuite's gathers
        for mine, theirs in [(pos_vel, c.ee_pos_vel), (ori_vel, c.ee_ori_vel), (joint_pos, c.joint_pos),
                             (joint_vel, c.joint_vel), (j_pos, c.J_pos), (j_ori, c.J_ori), (j_full, c.J_full),
                             (mass, c.mass_matrix)]:
            assert np.array_equal(mine, theirs)
            assert mine.flags.f_contiguous == theirs.flags.f_contiguous and mine.flags.c_contiguous == theirs.flags.c_contiguous


def test_blind_step_rejects_a_wrong_action_shape(task):
    with LiberoEnv(task) as env:
        env.reset(0, None)
        with pytest.raises(ValueError, match="shape"):
            env.step_blind(np.zeros(6))


@pytest.mark.parametrize("suite", ["libero_goal", "libero_spatial"])
def test_fast_steps_observe_what_the_stock_step_observes(suite):
    """step()'s fast path returns robosuite's observation bit for bit (sampled one substep before
    the step's end), with the same states and successes, over a whole episode."""
    task = load_suite(suite).tasks[3]
    init = load_init_states(task)[2]
    actions = wandering_actions(120, seed=4)
    with LiberoEnv(task) as env:
        stock_obs, stock_states, stock_success = observed_episode(env, 5, init, actions, stock=True)
        fast_obs, fast_states, fast_success = observed_episode(env, 5, init, actions, stock=False)
        final = env.observe()
    assert_same_observations(stock_obs, fast_obs)
    assert np.array_equal(stock_states, fast_states) and stock_success == fast_success
    # what robosuite returns is not the state at the step's end (which observe() builds)
    assert not np.array_equal(final["robot0_joint_pos"], fast_obs[-1]["robot0_joint_pos"])


def test_fast_steps_update_observables_on_another_clock_every_substep(task, init_states):
    """An observable sampled at its own rate (here 10 Hz against the others' 20) is not planned
    ahead: every substep runs robosuite's update, and the observations stay the stock ones."""
    actions = wandering_actions(40, seed=2)
    with LiberoEnv(task) as env:
        env.inner.modify_observable("robot0_eef_pos", "sampling_rate", 10)
        stock_obs, _, _ = observed_episode(env, 3, init_states[4], actions, stock=True)
        fast_obs, _, _ = observed_episode(env, 3, init_states[4], actions, stock=False)
    assert_same_observations(stock_obs, fast_obs)
    eef = np.array([o["robot0_eef_pos"] for o in fast_obs[1:]])
    assert (np.abs(np.diff(eef, axis=0)).max(axis=1) == 0).sum() >= 15  # held between its samples: the clock applied


def test_observe_after_blind_steps_reports_the_current_state(task, init_states):
    with LiberoEnv(task) as env:
        env.reset(1, init_states[1])
        for a in wandering_actions(15, seed=3):
            env.step_blind(a)
        obs = env.observe()
        joints = env.inner.robots[0]._ref_joint_pos_indexes
        assert np.array_equal(obs["robot0_joint_pos"], env.inner.sim.data.qpos[joints])


def test_fast_rendering_leaves_the_physics_bitwise_unchanged(task, init_states):
    actions = wandering_actions(100, seed=1)
    with LiberoEnv(task) as plain:
        reference, _ = stepped_states(plain, 3, init_states[2], actions, blind=False)
    with LiberoEnv(task, render=True) as fast:
        rendered, _ = stepped_states(fast, 3, init_states[2], actions, blind=False)
    assert np.array_equal(reference, rendered)


def test_fast_images_look_like_stock_images_and_follow_the_state(task, init_states):
    actions = wandering_actions(12, seed=2)
    frames = {}
    for profile in ("stock", "fast"):
        with LiberoEnv(task, render=True, render_profile=profile) as env:
            obs, _ = env.reset(5, init_states[3])
            seq = [obs]
            for a in actions:
                seq.append(env.step(a).obs)
            frames[profile] = seq
    for cam in ("agentview_image", "robot0_eye_in_hand_image"):
        stock, fast = frames["stock"][-1][cam], frames["fast"][-1][cam]
        assert fast.shape == stock.shape == (128, 128, 3) and fast.dtype == np.uint8
        mae = np.abs(fast.astype(float) - stock).mean()
        upright_mae = np.abs(fast[::-1].astype(float) - stock).mean()
        assert mae < 12.0, f"{cam}: fast image too far from stock (MAE {mae:.1f})"
        assert mae < upright_mae, f"{cam}: fast image not in robosuite's row order"
        moved = np.abs(frames["fast"][0][cam].astype(float) - fast).mean()
        assert moved > 1.0, f"{cam}: image did not change while the robot moved"


def test_frustum_culling_changes_no_pixel(task, init_states):
    from dataclasses import replace

    from actvla.sim.env import CAMERAS
    from actvla.sim.render import FastRenderer, FastRenderSettings

    with LiberoEnv(task) as env:
        env.reset(4, init_states[4])
        sim, xml = env.inner.sim, env.inner.model.get_xml()
        culled = FastRenderer(sim, xml, CAMERAS, image_size=64)
        full = FastRenderer(sim, xml, CAMERAS, image_size=64, settings=replace(FastRenderSettings(), frustum_cull=False))
        try:
            hidden = 0
            for a in wandering_actions(6, seed=4):
                env.step(a)
                a_frames, b_frames = culled.render_all(), full.render_all()
                hidden += int((culled.model.geom_group == 5).sum())
                for cam in CAMERAS:
                    assert np.array_equal(a_frames[cam], b_frames[cam]), cam
            assert hidden > 0, "the wrist camera should not see the whole scene"
        finally:
            culled.close()
            full.close()


def test_unknown_render_profile_is_a_clear_error(task):
    with pytest.raises(ValueError, match="fast, stock"):
        LiberoEnv(task, render=True, render_profile="quick")


def _uv_sphere(n: int) -> MeshData:
    theta, phi = np.meshgrid(np.linspace(0, np.pi, n), np.linspace(0, 2 * np.pi, 2 * n), indexing="ij")
    vert = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1).reshape(-1, 3)
    uv = np.stack([phi / (2 * np.pi), theta / np.pi], -1).reshape(-1, 2)
    idx = np.arange(n * 2 * n).reshape(n, 2 * n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    face = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return MeshData(vert, face, uv, face.copy())


def test_simplify_mesh_meets_the_face_budget_and_keeps_shape_and_texture_range():
    mesh = _uv_sphere(80)
    simple = simplify_mesh(mesh, 600)
    assert 4 <= len(simple.face) <= 600 < len(mesh.face)
    assert simple.face.max() < len(simple.vert) and simple.facetex.max() < len(simple.texcoord)
    np.testing.assert_allclose(simple.vert.min(0), mesh.vert.min(0), atol=0.15)
    np.testing.assert_allclose(simple.vert.max(0), mesh.vert.max(0), atol=0.15)
    assert simple.texcoord.min() >= 0.0 and simple.texcoord.max() <= 1.0
    radius = np.linalg.norm(simple.vert, axis=1)
    assert radius.min() > 0.8, "clustered vertices should stay near the surface"


def test_simplify_mesh_respects_the_minimum_cell_and_keeps_tiny_meshes_valid():
    mesh = _uv_sphere(40)  # radius 1: extent 2
    coarse = simplify_mesh(mesh, 10_000, min_cell=0.25)  # at most 8 cells across
    assert len(coarse.face) < len(mesh.face) and len(coarse.vert) <= 9**3
    tiny = simplify_mesh(mesh, 10_000, min_cell=5.0)  # cell larger than the mesh: still a valid MuJoCo mesh
    assert len(tiny.vert) >= 4 and len(tiny.face) >= 1


def test_simplify_mesh_leaves_small_meshes_alone():
    mesh = _uv_sphere(8)
    assert simplify_mesh(mesh, 10_000) is mesh
