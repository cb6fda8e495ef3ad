"""The scripted demonstrator on real LIBERO scenes: it succeeds, and it refuses what it cannot do."""
from __future__ import annotations


import numpy as np
import pytest

from actvla.demonstrator import ScriptedDemonstrator, UnsupportedTaskError, collect, parse_goal
from actvla.demonstrator.collect import task_grasp
from actvla.demonstrator.controller import Motion
from actvla.demonstrator.grasps import GRASPS, HAND_OPENING, RIM_INSETS, SceneGrasp, grasp_point, grip_approach
from actvla.sim.scene import Scene
from actvla.sim.env import LiberoEnv
from actvla.sim.rollout import rollout
from actvla.sim.suites import load_init_states, load_suite
from schemas.config import ActionNoise
from schemas.episode import Verdict
from reference_data import REFERENCE_OOD



@pytest.mark.parametrize(
    ("suite", "instruction", "init_id"),
    [
        ("libero_goal", "put the bowl on the plate", 2),
        ("libero_spatial", "pick up the black bowl on the cookie box and place it on the plate", 0),
        ("libero_90", "put the frying pan on the stove", 0),  # a fixed grip on the pan's wall
        ("libero_90", "put the right moka pot on the stove", 1),  # the handle; the stove is already on
    ],
)
def test_succeeds_from_a_shipped_init_state(suite, instruction, init_id):
    task = load_suite(suite).task(instruction)
    init = load_init_states(task)[init_id]
    with LiberoEnv(task) as env:
        traj = rollout(env, ScriptedDemonstrator(), seed=init_id, init_state=init, init_state_id=init_id,
                       step_budget=task.step_budget)
        assert traj.verdict == Verdict.ACCEPTED, traj.reason
        assert env.check_success()
    assert traj.success and 0 < traj.steps <= task.step_budget
    assert np.all(np.abs(traj.actions) <= 1.0)
    grip = traj.actions[:, 6]
    assert grip[0] == -1.0 and (grip == 1.0).any()  # starts open, closes on the object


def test_collect_cycles_shipped_init_states_with_consecutive_seeds():
    task = load_suite("libero_goal").task("put the cream cheese in the bowl")
    trajs = list(collect(task, 2, seed0=5))
    assert [(t.seed, t.init_state_id) for t in trajs] == [(5, 0), (6, 1)]
    np.testing.assert_array_equal(trajs[0].init_state, load_init_states(task)[0])
    assert all(t.verdict == Verdict.ACCEPTED for t in trajs), [t.reason for t in trajs]


def test_composed_task_with_sampled_placements(tmp_path):
    # the BDDL file alone (the packaged suite's held-out init states stay behind): placements sampled at reset
    bddl = REFERENCE_OOD / "libero_goal_ood" / "put_the_cream_cheese_on_the_plate.bddl"
    (tmp_path / bddl.name).write_text(bddl.read_text())
    task = load_suite(str(tmp_path)).task("put the cream cheese on the plate")
    traj = next(collect(task, 1))
    assert traj.init_state_id == -1 and traj.init_state.size > 0
    assert traj.verdict == Verdict.ACCEPTED, traj.reason


@pytest.mark.parametrize(
    ("instruction", "why"),
    [("open the middle drawer of the cabinet", "'open' is not On/In"), ("turn on the stove", "'turnon'"),
     ("push the plate to the front of the stove", "table region")],
)
def test_unsupported_task_raises_a_clear_error(instruction, why):
    task = load_suite("libero_goal").task(instruction)
    with pytest.raises(UnsupportedTaskError, match="scripted demonstrator performs single pick-and-place") as err:
        next(collect(task, 1))
    assert why in str(err.value) and instruction in str(err.value)


def test_goal_parsing_names_object_and_target():
    task = load_suite("libero_goal").task("put the wine bottle on top of the cabinet")
    with LiberoEnv(task) as env:
        goal = parse_goal(env.inner)
    assert (goal.relation, goal.obj, goal.target, goal.target_body, goal.target_is_site) == (
        "on", "wine_bottle_1", "wooden_cabinet_1_top_side", "wooden_cabinet_1", True)


def test_goal_side_condition_counts_only_when_the_init_did_not_set_it():
    task = load_suite("libero_90").task("put the right moka pot on the stove")  # (And (On …) (Turnon stove))
    with LiberoEnv(task) as env:
        goal = parse_goal(env.inner)
    assert (goal.obj, goal.target, goal.target_body) == ("moka_pot_1", "flat_stove_1_cook_region", "flat_stove_1")
    task = load_suite("libero_90").task("KITCHEN_SCENE3_turn_on_the_stove_and_put_the_frying_pan_on_it")  # stove off
    with LiberoEnv(task) as env, pytest.raises(UnsupportedTaskError, match="2 predicates to achieve"):
        parse_goal(env.inner)


@pytest.mark.parametrize(("instruction", "obj"), [("put the frying pan on the stove", "chefmate_8_frypan_1"),
                                                  ("put the moka pot on the stove", "moka_pot_1")])
def test_fixed_grips_lie_on_a_geom_the_fingers_straddle(instruction, obj):
    task = load_suite("libero_90").task(instruction)
    with LiberoEnv(task) as env:
        env.reset(0, load_init_states(task)[0])
        scene, m, d = Scene(env.inner), env.inner.sim.model._model, env.inner.sim.data._data
        frame, spec = scene.frame(obj), GRASPS[scene.category(obj)]
        for grip in spec.grips:
            approach = grip_approach(grip, frame)
            point = grasp_point(spec, frame, approach)
            fingers = np.array([-np.sin(approach.yaw), np.cos(approach.yaw), 0.0])  # world y turned by the yaw
            holding = []
            for g in scene._geoms_of(env.inner.obj_body_id[obj]):
                rot = d.geom_xmat[g].reshape(3, 3)
                if np.all(np.abs(rot.T @ (point - d.geom_xpos[g])) <= m.geom_size[g]):
                    holding.append(float(np.abs(rot.T @ fingers) @ m.geom_size[g]))  # half-extent across
            assert holding, f"{grip} lies on none of {obj}'s geoms"
            assert min(holding) < HAND_OPENING / 4, f"{grip}: the fingers cannot straddle its geom"


def test_near_tied_approaches_go_to_the_first():
    from actvla.demonstrator.grasps import NEAR_TIE, first_near_best

    assert first_near_best([0.3, 0.0, 0.0]) == 0  # a sliver of overlap does not flip the rim
    assert first_near_best([NEAR_TIE + 0.5, 0.0, 0.0]) == 1
    assert first_near_best([NEAR_TIE + 0.5, 0.4, 0.0]) == 1


def test_the_scene_choice_minimises_the_worst_state_and_ties_go_first():
    from actvla.demonstrator.grasps import scene_choice

    assert scene_choice([[0.0, 0.0, 5.0], [3.0, 0.0, 0.0]]) == 1  # rim 0 is blocked in one state, rim 2 in another
    assert scene_choice([[0.5, 0.0, 0.0], [0.0, 0.3, 0.0]]) == 0


def test_the_scene_approach_is_one_grasp_where_a_choice_per_state_switches():
    """The bowl next to the plate: the robot-side rim is blocked in a few shipped init states,
    so a choice per state switches rims there (bimodal demos, and the policy failed exactly in
    those states); the scene's approach holds one rim in all of them."""
    from actvla.demonstrator.collect import scene_approach

    task = load_suite("libero_spatial").task("pick up the black bowl next to the plate and place it on the plate")
    init = load_init_states(task)
    with LiberoEnv(task) as env:
        scene = scene_approach(env, init)
        per_state, fixed = set(), set()
        for k in (0, 4, 33):  # 4 and 33 block the robot-side rim
            for chosen, approach in ((per_state, None), (fixed, scene)):
                obs, _ = env.reset(k, init[k])
                demonstrator = ScriptedDemonstrator(grasp=SceneGrasp(approach))
                demonstrator.reset(env, obs)
                chosen.add(demonstrator.approach)
    assert len(per_state) > 1 and len(fixed) == 1, (per_state, fixed)


def test_the_rim_inset_is_the_one_the_simulator_accepts_by_trial():
    """The bowl in the top drawer: pinched 8 mm inside the rim, the outer finger lands on the
    drawer's near wall in some scenes and the bowl is never lifted; the trial takes the deeper
    inset there. The bowl on the table keeps the first one (a deeper pinch misses on a grate)."""
    from actvla.demonstrator.collect import scene_grasp

    drawer = load_suite("libero_spatial").task(
        "pick up the black bowl in the top drawer of the wooden cabinet and place it on the plate")
    init = load_init_states(drawer)
    with LiberoEnv(drawer) as env:
        chosen = scene_grasp(env, init, drawer.step_budget)
        assert chosen.rim_inset == RIM_INSETS[1], chosen
        for grasp, succeeds in ((SceneGrasp(chosen.approach, RIM_INSETS[0]), False), (chosen, True)):
            traj = rollout(env, ScriptedDemonstrator(grasp=grasp), seed=2, init_state=init[2], init_state_id=2,
                           step_budget=drawer.step_budget)
            assert traj.success == succeeds, (grasp, traj.reason)
    table = load_suite("libero_goal").task("put the bowl on the plate")
    with LiberoEnv(table) as env:
        assert scene_grasp(env, load_init_states(table), table.step_budget).rim_inset == RIM_INSETS[0]


def test_sampled_placements_take_the_grasp_of_the_shipped_scenes():
    """Next to the plate: judged on sampled placements the cheapest rim is another than on the
    shipped scenes, so demos recorded from both would grasp the bowl two ways (the bimodal clone
    of results §8). Every demonstration of a task takes the grasp of its shipped scenes."""
    from actvla.demonstrator.collect import scene_grasp, task_grasp

    task = load_suite("libero_spatial").task("pick up the black bowl next to the plate and place it on the plate")
    with LiberoEnv(task) as env:
        shipped = scene_grasp(env, load_init_states(task), task.step_budget)
        assert scene_grasp(env, None, task.step_budget).approach != shipped.approach
        assert task_grasp(env, task) == shipped


def test_one_scene_gets_one_grasp_across_its_init_states():
    """The bowl on the stove: an exact argmin picked three different rims over its shipped init
    states, and a policy cloned from those demos missed the grasp in half its episodes."""
    task = load_suite("libero_spatial").task("pick up the black bowl on the stove and place it on the plate")
    init = load_init_states(task)
    approaches = set()
    with LiberoEnv(task) as env:
        for k in range(0, len(init), 5):
            obs, _ = env.reset(k, init[k])
            demonstrator = ScriptedDemonstrator()
            demonstrator.reset(env, obs)
            approaches.add(demonstrator.approach)
    assert len(approaches) == 1, approaches


def test_under_noise_the_lowering_onto_the_target_only_goes_down():
    """The labels of the last steps before the release (or the success) never point up. Aiming at a
    point above the target, DART-perturbed demos overshot it and labelled the way back up, and a
    policy cloned from both directions hovered with the bowl over the plate until the budget ran out."""
    task = load_suite("libero_spatial").task("pick up the black bowl on the cookie box and place it on the plate")
    init = load_init_states(task)
    placed = 0
    with LiberoEnv(task) as env:
        for k in range(8):
            traj = rollout(env, ScriptedDemonstrator(), seed=k, init_state=init[k], init_state_id=k,
                           step_budget=task.step_budget, noise=ActionNoise(translation_std=0.15, hold_steps=5))
            if not traj.success:  # a perturbed grasp can miss; only placements are in question
                continue
            placed += 1
            closed = np.flatnonzero(traj.labels[:, 6] > 0)
            lowering = traj.labels[closed[-1] - 4:closed[-1] + 1, 2]
            assert (lowering <= 0.05).all(), (k, lowering.round(2))
    assert placed >= 5


def test_a_demonstrator_that_regrasps_recovers_from_a_miss_its_noise_draws_and_labels_the_recovery():
    """With grasp_miss, the hand is lifted as the fingers first close. A demonstrator without regrasps gives up
    on that miss; one with them opens, rises, reaches again and places the bowl, and its labels say so: an open
    command after the first closing, before the closing that carries."""
    task = load_suite("libero_goal").task("put the bowl on the plate")
    noise = ActionNoise(translation_std=0.15, hold_steps=5, grasp_miss=1.0)
    with LiberoEnv(task) as env:
        grasp = task_grasp(env, task)
        runs = {n: rollout(env, ScriptedDemonstrator(Motion(regrasps=n), grasp), seed=100, init_state=None,
                           init_state_id=-1, step_budget=task.step_budget, noise=noise) for n in (0, 2)}
    assert not runs[0].success and "grasp missed" in runs[0].reason
    assert runs[2].success
    closing = runs[2].labels[:, 6] > 0
    first = int(np.argmax(closing))
    assert (~closing[first:]).any() and np.sum(np.diff(closing.astype(int)) == 1) >= 1  # opened again, closed again
    assert runs[2].actions[first:first + 3, 2].min() == 1.0  # the executed miss: straight up as the fingers close
