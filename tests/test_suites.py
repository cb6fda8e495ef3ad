"""Suites whose scenes repeat an instruction (libero_90 does): tasks are found by name, never guessed."""
from __future__ import annotations

import shutil

import pytest

from actvla.originals import select_tasks
from actvla.sim.suites import load_suite
from schemas.config import OriginalsConfig

SHARED = "put the bowl on the plate"
OTHER = "put the bowl on the stove"


@pytest.fixture(scope="module")
def twin_suite(tmp_path_factory):
    """A BDDL directory where two files (two 'scenes') carry the same instruction, and one does not."""
    goal = load_suite("libero_goal")
    d = tmp_path_factory.mktemp("suites") / "twins"
    d.mkdir()
    shutil.copy(goal.task(SHARED).bddl_path, d / "SCENE_A_bowl_plate.bddl")
    shutil.copy(goal.task(SHARED).bddl_path, d / "SCENE_B_bowl_plate.bddl")
    shutil.copy(goal.task(OTHER).bddl_path, d / "SCENE_A_bowl_stove.bddl")
    return d


def test_a_shared_instruction_is_refused_naming_each_scene_and_a_name_finds_one(twin_suite):
    suite = load_suite(str(twin_suite))
    with pytest.raises(ValueError, match="SCENE_A_bowl_plate, SCENE_B_bowl_plate"):
        suite.task(SHARED)
    assert suite.task("scene_b_bowl_plate").name == "SCENE_B_bowl_plate"  # BDDL names in any case
    assert suite.task(OTHER).name == "SCENE_A_bowl_stove"
    assert suite.shared_instructions() == {SHARED: ["SCENE_A_bowl_plate", "SCENE_B_bowl_plate"]}


def test_originals_skip_tasks_whose_instruction_another_scene_shares(twin_suite, tmp_path):
    _, tasks, skipped = select_tasks(OriginalsConfig(workspace=tmp_path, suite=str(twin_suite)))
    assert [t.name for t in tasks] == ["SCENE_A_bowl_stove"]
    assert "keyed by instruction" in skipped[SHARED]
    with pytest.raises(ValueError, match="keyed by instruction"):
        select_tasks(OriginalsConfig(workspace=tmp_path, suite=str(twin_suite), tasks=("SCENE_B_bowl_plate",)))


def test_a_subset_picks_one_scene_per_instruction_and_records_as_a_suite(twin_suite, tmp_path):
    from actvla.sim.suites import write_subset

    out = tmp_path / "picked"
    suite = write_subset(str(twin_suite), ["SCENE_B_bowl_plate", OTHER], out)
    assert suite.name == "picked"
    assert sorted(t.name for t in suite.tasks) == ["SCENE_A_bowl_stove", "SCENE_B_bowl_plate"]
    assert suite.task(SHARED).name == "SCENE_B_bowl_plate"  # unambiguous in the subset
    assert write_subset(str(twin_suite), ["SCENE_B_bowl_plate", OTHER], out).tasks == suite.tasks  # rerun: no-op
    with pytest.raises(ValueError, match="share the instruction"):
        write_subset(str(twin_suite), ["SCENE_A_bowl_plate", "SCENE_B_bowl_plate"], tmp_path / "both")
    with pytest.raises(ValueError, match="other BDDL files"):
        write_subset(str(twin_suite), ["SCENE_A_bowl_plate"], out)
