"""Objects go by their category: LIBERO's names where it kept its convention, the truth where it did not."""
from __future__ import annotations

import re

import numpy as np
import pytest

from actvla.recording.features import object_poses, scene_instances
from actvla.sim.env import LiberoEnv
from actvla.sim.naming import canonical_names
from actvla.sim.scene import Scene, unplaced_objects
from actvla.sim.suites import load_suite
from reference_data import REFERENCE_OOD



def test_names_follow_the_category_and_keep_conforming_ones():
    names = canonical_names({"akita_black_bowl_2": "akita_black_bowl", "cream_cheese_1": "akita_black_bowl",
                             "akita_black_bowl_1": "cream_cheese", "chocolate_pudding_1": "butter", "floor": "floor"})
    assert names == {"akita_black_bowl_2": "akita_black_bowl_2", "cream_cheese_1": "akita_black_bowl_1",
                     "akita_black_bowl_1": "cream_cheese_1", "chocolate_pudding_1": "butter_1", "floor": "floor"}


@pytest.mark.parametrize("suite", ["libero_goal", "libero_spatial", "libero_object", "libero_90"])
def test_libero_suites_keep_their_instance_names(suite):
    """Datasets recorded before names were canonical stay valid: LIBERO's own scenes follow the convention."""
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    for task in load_suite(suite).tasks:
        problem = robosuite_parse_problem(str(task.bddl_path))
        instances = sorted(i for s in ("fixtures", "objects") for c, ii in problem[s].items() if c != "table" for i in ii)
        assert list(scene_instances(task)) == instances, task.instruction


def test_a_reference_scene_with_misnamed_objects_is_named_by_category():
    task = load_suite(str(REFERENCE_OOD / "libero_goal_ood")).task("put the orange juice on the stove")
    names = scene_instances(task)  # its wine bottle is called cream_cheese_1 in the BDDL
    assert "wine_bottle_1" in names and not any(re.match("cream_cheese", n) for n in names)
    with LiberoEnv(task) as env:
        assert sorted(env.object_bodies) == list(names)
        assert env.object_bodies["wine_bottle_1"] == env.inner.obj_body_id["cream_cheese_1"]


@pytest.mark.parametrize("suite", ["libero_goal", "libero_spatial", "libero_object", "libero_90", "libero_10"])
def test_libero_suites_place_every_object_they_declare(suite):
    """So recordings of LIBERO's own suites are the same with or without the unplaced-object rule."""
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    for task in load_suite(suite).tasks:
        assert unplaced_objects(robosuite_parse_problem(str(task.bddl_path))) == set(), task.instruction


def test_an_object_the_scene_never_places_is_recorded_as_absent():
    task = load_suite(str(REFERENCE_OOD / "libero_spatial_ood")).task("put the bowl next to the plate on the stove")
    names = scene_instances(task)
    with LiberoEnv(task) as env:
        env.reset(0)
        assert Scene(env.inner).unplaced() == {"glazed_rim_porcelain_ramekin_1", "akita_black_bowl_2"}
        assert env.inner.sim.data.body_xpos[env.inner.obj_body_id["glazed_rim_porcelain_ramekin_1"]][2] < 0.1
        assert set(env.object_bodies) == set(names) - {"glazed_rim_porcelain_ramekin_1", "akita_black_bowl_2"}
        poses = object_poses(env, names).reshape(len(names), 7)
    for name, pose in zip(names, poses):
        assert (np.abs(pose).sum() == 0) == (name in {"glazed_rim_porcelain_ramekin_1", "akita_black_bowl_2"}), name
