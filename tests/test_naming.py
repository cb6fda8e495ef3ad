"""Objects go by their category: LIBERO's names where it kept its convention, the truth where it did not."""
from __future__ import annotations

import re

import pytest

from actvla.recording.features import scene_instances
from actvla.sim.env import LiberoEnv
from actvla.sim.naming import canonical_names
from actvla.sim.suites import load_suite
from reference_data import REFERENCE_OOD, needs_reference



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


@needs_reference
def test_a_reference_scene_with_misnamed_objects_is_named_by_category():
    task = load_suite(str(REFERENCE_OOD / "libero_goal_ood")).task("put the orange juice on the stove")
    names = scene_instances(task)  # its wine bottle is called cream_cheese_1 in the BDDL
    assert "wine_bottle_1" in names and not any(re.match("cream_cheese", n) for n in names)
    with LiberoEnv(task) as env:
        assert sorted(env.object_bodies) == list(names)
        assert env.object_bodies["wine_bottle_1"] == env.inner.obj_body_id["cream_cheese_1"]
