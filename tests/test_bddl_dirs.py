"""Directories of BDDL files as suites (issue 45): a verdict per file, LIBERO's types checked at parse
time, excluded base tasks named, and one instruction rule for LIBERO's tasks wherever they sit."""
from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from actvla.cli import main
from actvla.compose.bddl import BddlParseError, parse_bddl
from actvla.manifest import open_manifest
from actvla.manifest.compositions import read_compositions
from actvla.originals import select_tasks
from actvla.sim.suites import load_suite, write_subset
from schemas.config import OriginalsConfig

BOWL_PLATE, CHEESE_BOWL = "put the bowl on the plate", "put the cream cheese in the bowl"
GOAL = load_suite("libero_goal")


def _goal_text(instruction: str) -> str:
    return GOAL.task(instruction).bddl_path.read_text()


@pytest.fixture()
def mixed_dir(tmp_path) -> Path:
    """Two LIBERO goal tasks, one truncated file and one with an object type LIBERO does not know."""
    d = tmp_path / "mixed"
    d.mkdir()
    for instruction in (BOWL_PLATE, CHEESE_BOWL):
        shutil.copy(GOAL.task(instruction).bddl_path, d)
    (d / "broken.bddl").write_text(_goal_text(BOWL_PLATE)[:400])
    (d / "teapot.bddl").write_text(_goal_text(BOWL_PLATE).replace("wine_bottle_1 - wine_bottle", "wine_bottle_1 - flying_teapot"))
    load_suite.cache_clear()
    return d


def test_a_directory_keeps_its_valid_files_and_names_each_bad_one_with_its_reason(mixed_dir):
    suite = load_suite(str(mixed_dir))
    assert sorted(t.instruction for t in suite.tasks) == [BOWL_PLATE, CHEESE_BOWL]
    reasons = {r.path.name: r.reason for r in suite.rejected}
    assert sorted(reasons) == ["broken.bddl", "teapot.bddl"]
    assert str(mixed_dir / "broken.bddl") in reasons["broken.bddl"] and "unclosed '('" in reasons["broken.bddl"]
    assert str(mixed_dir / "teapot.bddl") in reasons["teapot.bddl"] and "'flying_teapot'" in reasons["teapot.bddl"]
    assert len(suite.file_verdicts()) == 4


def test_compose_goes_on_with_the_valid_files_and_strict_refuses_before_recording(mixed_dir, tmp_path, capsys):
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "compose", "--suite", str(mixed_dir), "--strict"]) == 2
    err = capsys.readouterr().err
    assert "--strict: 2 BDDL file(s)" in err and "broken.bddl" in err and "teapot.bddl" in err
    assert not ws.exists()  # nothing recorded

    assert main(["--workspace", str(ws), "compose", "--suite", str(mixed_dir)]) == 0
    out = capsys.readouterr().out
    assert "2 of 4 BDDL files valid" in out
    assert f"left out: {mixed_dir / 'teapot.bddl'}: object wine_bottle_1 has type 'flying_teapot'" in out
    with open_manifest(ws) as m:
        valid = read_compositions(m, valid_only=True)
    assert [c.instruction for c in valid] == ["put the cream cheese on the plate"]


def test_originals_go_on_with_the_valid_files_and_strict_refuses(mixed_dir, tmp_path, capsys):
    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "originals", "--suite", str(mixed_dir), "--strict", "--no-cameras"]) == 2
    assert "broken.bddl" in capsys.readouterr().err and not ws.exists()
    suite, tasks, _ = select_tasks(OriginalsConfig(workspace=ws, suite=str(mixed_dir), tasks=(BOWL_PLATE,)))
    assert [t.instruction for t in tasks] == [BOWL_PLATE] and len(suite.rejected) == 2


def test_a_directory_without_a_valid_file_is_refused_with_every_reason(mixed_dir, tmp_path, capsys):
    for good in (BOWL_PLATE, CHEESE_BOWL):
        (mixed_dir / (good.replace(" ", "_") + ".bddl")).unlink()
    load_suite.cache_clear()
    assert main(["--workspace", str(tmp_path / "ws"), "compose", "--suite", str(mixed_dir)]) == 2
    err = capsys.readouterr().err
    assert "holds no valid BDDL file" in err and "broken.bddl" in err and "flying_teapot" in err


def test_unknown_object_fixture_and_problem_types_fail_at_parse_time_naming_type_and_file():
    text = _goal_text(BOWL_PLATE)
    with pytest.raises(BddlParseError, match=r"x\.bddl: object plate_1 has type 'plat'.*e\.g\. plate"):
        parse_bddl(text.replace("plate_1 - plate", "plate_1 - plat"), source="x.bddl")
    with pytest.raises(BddlParseError, match=r"fixture flat_stove_1 has type 'gas_stove'"):
        parse_bddl(text.replace("flat_stove_1 - flat_stove", "flat_stove_1 - gas_stove"), source="x.bddl")
    with pytest.raises(BddlParseError, match=r"unknown problem class 'LIBERO_Moon_Manipulation'"):
        parse_bddl(text.replace("LIBERO_Tabletop_Manipulation", "LIBERO_Moon_Manipulation"), source="x.bddl")


def test_each_excluded_base_task_is_printed_with_its_reason(tmp_path, capsys):
    d = tmp_path / "lost"
    d.mkdir()
    shutil.copy(GOAL.task(BOWL_PLATE).bddl_path, d)
    lost = _goal_text(BOWL_PLATE).replace("Put the bowl on the plate", "put the bowl on the shelf")
    (d / "lost_goal.bddl").write_text(lost.replace("(On akita_black_bowl_1 plate_1)", "(On akita_black_bowl_1 main_table_shelf)"))
    load_suite.cache_clear()
    assert main(["--workspace", str(tmp_path / "ws"), "compose", "--suite", str(d)]) == 0
    out = capsys.readouterr().out
    assert ("excluded lost lost_goal ('put the bowl on the shelf'): goal target 'main_table_shelf' is neither an "
            "object nor a region of the scene") in out


@pytest.mark.parametrize("source", ["libero_goal", "libero_spatial", "libero_object", "libero_90"])
def test_a_subset_of_libero_tasks_keeps_libero_s_instructions(source, tmp_path):
    suite = load_suite(source)
    names = list(dict.fromkeys({t.instruction: t.name for t in suite.tasks}.values()))  # one scene per instruction
    subset = write_subset(source, names, tmp_path / "picked")
    assert {t.name: t.instruction for t in subset.tasks} == {t.name: t.instruction for t in suite.tasks if t.name in names}


def test_a_file_not_named_as_a_libero_task_takes_its_language(tmp_path):
    d = tmp_path / "renamed"
    d.mkdir()
    shutil.copy(GOAL.task(CHEESE_BOWL).bddl_path, d / "my_cheese_task.bddl")
    load_suite.cache_clear()
    assert load_suite(str(d)).task("my_cheese_task").instruction == "put the cream cheese on the bowl"


@pytest.fixture(scope="module")
def study_scenes(tmp_path_factory) -> Path:
    """libero_90's 17 study-room scenes: some instructions repeat across them (8.6 s to compose
    here, against 48 s for the whole of libero_90, whose 126 shared ids these reproduce)."""
    d = tmp_path_factory.mktemp("l90") / "study90"
    d.mkdir()
    for t in load_suite("libero_90").tasks:
        if t.name.startswith("STUDY_SCENE"):
            shutil.copy(t.bddl_path, d)
    return d


def test_libero_90_pairs_in_other_scenes_get_their_own_ids_and_the_manifest_matches_the_files(study_scenes, tmp_path):
    from actvla.compose import compose

    assert load_suite(str(study_scenes)).shared_instructions()  # the case: one instruction, several scenes
    report = compose(tmp_path / "ws", [str(study_scenes)])
    ids = [c.composition_id for c in report.compositions]
    assert len(set(ids)) == len(ids) == 156
    with open_manifest(tmp_path / "ws") as m:
        rows = read_compositions(m)
    assert len(rows) == len(ids)
    valid_files = sorted(Path(c.bddl_path).name for c in rows if c.verdict.value == "valid")
    on_disk = sorted(p.name for p in (tmp_path / "ws" / "compositions" / "study90_ood").glob("*.bddl"))
    assert valid_files == on_disk and len(on_disk) == len(report.valid())


def test_pairs_that_build_one_scene_in_other_words_are_one_task(tmp_path):
    from actvla.compose.base_tasks import load_base_tasks
    from actvla.compose.pairing import enumerate_candidates

    d = tmp_path / "worded"
    d.mkdir()
    for instruction in (BOWL_PLATE, CHEESE_BOWL):
        shutil.copy(GOAL.task(instruction).bddl_path, d)
    (d / "bowl_on_the_white_plate.bddl").write_text(
        _goal_text(BOWL_PLATE).replace("Put the bowl on the plate", "put the bowl on the white plate"))
    load_suite.cache_clear()
    cheese = [c for c in enumerate_candidates(load_base_tasks(str(d))) if c.a.goal.object == "cream_cheese_1"
              and c.b.goal.target == "plate_1"]
    assert sorted(c.instruction for c in cheese) == ["put the cream cheese on the plate", "put the cream cheese on the white plate"]
    kept, dropped = sorted(cheese, key=lambda c: c.scene is None)
    assert kept.scene is not None and dropped.scene is None
    assert dropped.rejection.startswith("duplicate:") and f"worded {kept.instruction!r}" in dropped.rejection


def test_libero_90_compositions_keep_the_qualifier_a_scene_needs_or_are_rejected_as_ambiguous():
    from actvla.compose.base_tasks import load_base_tasks
    from actvla.compose.pairing import enumerate_candidates

    candidates = enumerate_candidates(load_base_tasks("libero_90"))
    by_names = {(c.a.name, c.b.name): c for c in candidates}
    three_bowls = [c for c in candidates if c.a.name == "KITCHEN_SCENE2_put_the_middle_black_bowl_on_the_plate" and c.scene]
    assert three_bowls and all(c.instruction.startswith("put the middle black bowl ") for c in three_bowls)
    two_plates = by_names["LIVING_ROOM_SCENE5_put_the_red_mug_on_the_left_plate", "LIVING_ROOM_SCENE6_put_the_red_mug_on_the_plate"]
    assert two_plates.scene is None
    assert two_plates.rejection == ("ambiguous target: A's scene holds 2 objects of type plate and B's 'the plate' "
                                    "says which only in B's scene, where it is the only one")
    qualified = by_names["LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate", "LIVING_ROOM_SCENE5_put_the_red_mug_on_the_right_plate"]
    assert qualified.instruction == "put the white mug on the right plate" and qualified.scene is not None
