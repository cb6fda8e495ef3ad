"""Compose stage without building envs: BDDL parsing/writing, grammar, enumeration, scenes, tables."""
from __future__ import annotations

import csv
import glob
from pathlib import Path

import pytest

from actvla.compose.base_tasks import load_base_tasks, read_base_task
from actvla.compose.bddl import BddlParseError, parse_bddl, parse_bddl_file, render_bddl
from actvla.compose.declared import read_declared_table
from actvla.compose.grammar import (
    InstructionGrammarError,
    compose_instruction,
    equivalent,
    exclusion_reason,
    parse_instruction,
)
from actvla.compose.pairing import enumerate_candidates
from actvla.compose.reference import DEFAULT_PAIRS
from actvla.sim.suites import load_suite
from reference_data import REFERENCE_OOD

LIBERO_BDDL = Path(load_suite("libero_goal").tasks[0].bddl_path).parent.parent
SPATIAL_CENTER = "pick up the black bowl from table center and place it on the plate"
SPATIAL_COOKIE = "pick up the black bowl on the cookie box and place it on the plate"


@pytest.fixture(scope="module")
def base_tasks():
    return load_base_tasks("libero_goal") + load_base_tasks("libero_spatial")


@pytest.fixture(scope="module")
def candidates(base_tasks):
    return enumerate_candidates(base_tasks)


def _candidate(candidates, a: str, b: str):
    (c,) = [c for c in candidates if c.a.instruction == a and c.b.instruction == b]
    return c


# -- BDDL ------------------------------------------------------------------------------
BDDL_FILES = sorted(
    glob.glob(str(LIBERO_BDDL / "libero_goal" / "*.bddl"))
    + glob.glob(str(LIBERO_BDDL / "libero_spatial" / "*.bddl"))
    + glob.glob(str(LIBERO_BDDL / "libero_object" / "*.bddl"))
    + glob.glob(str(LIBERO_BDDL / "libero_10" / "*.bddl"))
    + glob.glob(str(REFERENCE_OOD / "*" / "*.bddl"))
)


def test_every_libero_and_reference_bddl_round_trips():
    assert len(BDDL_FILES) == 60
    for f in BDDL_FILES:
        scene = parse_bddl_file(Path(f))
        assert parse_bddl(render_bddl(scene)) == scene, f


def test_rendered_bddl_reads_the_same_in_libero_parser(tmp_path):
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    spatial = "libero_spatial/" + SPATIAL_COOKIE.replace(" ", "_") + ".bddl"
    for name in ("libero_goal/put_the_bowl_on_the_stove.bddl", spatial):
        original = LIBERO_BDDL / name
        written = tmp_path / original.name
        written.write_text(render_bddl(parse_bddl_file(original)))
        theirs, ours = robosuite_parse_problem(str(original)), robosuite_parse_problem(str(written))
        theirs.pop("problem_name", None), ours.pop("problem_name", None)
        assert ours == theirs


def test_parsed_scene_has_fixtures_objects_regions_and_goal():
    scene = parse_bddl_file(LIBERO_BDDL / "libero_spatial" / (SPATIAL_CENTER.replace(" ", "_") + ".bddl"))
    assert scene.problem == "LIBERO_Tabletop_Manipulation"
    assert ("flat_stove_1", "flat_stove") in scene.fixtures
    assert [n for n, c in scene.objects if c == "akita_black_bowl"] == ["akita_black_bowl_1", "akita_black_bowl_2"]
    assert scene.region("main_table_table_center").ranges == ((-0.1, -0.01, -0.05, 0.01),)
    assert scene.region("main_table_cabinet_region").yaw_rotation[0][0] == pytest.approx(2.6613777765410678)
    assert [(p.name, p.args) for p in scene.goal] == [("On", ("akita_black_bowl_1", "plate_1"))]


@pytest.mark.parametrize(
    "text, problem",
    [
        ("(define (problem P) (:domain robosuite)", "unclosed"),
        ("(define (problem P)))", "unbalanced"),
        ("(foo)", "exactly one (define"),
        ("(define (problem P) (:language x) (:regions) (:fixtures) (:objects) (:init))", "missing goal"),
        ("(define (problem P) (:bogus 1))", "unknown section ':bogus'"),
        ("(define (problem P) (:language x) (:regions) (:fixtures a -) (:objects) (:init) (:goal (On a b)))", "'-'"),
    ],
)
def test_bddl_that_does_not_parse_names_the_defect(text, problem):
    with pytest.raises(BddlParseError, match="broken.bddl") as err:
        parse_bddl(text, source="broken.bddl")
    assert problem in str(err.value)


def test_missing_bddl_file_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.bddl"):
        parse_bddl_file(tmp_path / "nope.bddl")


# -- grammar ---------------------------------------------------------------------------
def test_grammar_splits_the_phrasings_of_the_base_suites():
    p = parse_instruction("pick up the black bowl next to the cookie box and place it on the plate")
    assert (p.object_noun, p.location_phrase, p.relation_phrase, p.target_phrase) == (
        "black bowl",
        "next to the cookie box",
        "on",
        "the plate",
    )
    p = parse_instruction("put the wine bottle on top of the cabinet")
    assert (p.verb, p.object_noun, p.location_phrase, p.relation_phrase, p.target_phrase) == (
        "put",
        "wine bottle",
        None,
        "on top of",
        "the cabinet",
    )
    p = parse_instruction("pick up the book and place it in the back compartment of the caddy")
    assert (p.object_noun, p.target_phrase) == ("book", "the back compartment of the caddy")
    p = parse_instruction("put the bowl in the top drawer of the wooden cabinet on top of the cabinet")
    assert (p.object_noun, p.location_phrase) == ("bowl", "in the top drawer of the wooden cabinet")
    assert p.relation_phrase == "on top of"


def test_every_base_instruction_parses_or_is_excluded_with_a_reason():
    from libero.libero import benchmark

    registry = benchmark.get_benchmark_dict()
    kept = 0
    for suite in ("libero_goal", "libero_spatial", "libero_object", "libero_10"):
        bench = registry[suite]()
        for i in range(bench.n_tasks):
            text = bench.get_task(i).language
            if exclusion_reason(text) is None:
                parse_instruction(text)
                kept += 1
    assert kept == 6 + 10 + 10 + 1


@pytest.mark.parametrize(
    "text, reason",
    [
        ("open the middle drawer of the cabinet", "drawer"),
        ("turn on the stove", "knob"),
        ("push the plate to the front of the stove", "pushes"),
        ("put both moka pots on the stove", "two objects"),
        ("open the top drawer and put the bowl inside", "2 steps"),
        ("put the yellow and white mug in the microwave and close it", "2 steps"),
    ],
)
def test_non_pick_and_place_shapes_are_named(text, reason):
    assert reason in exclusion_reason(text)
    with pytest.raises(InstructionGrammarError, match=reason):
        parse_instruction(text)


@pytest.mark.parametrize("text", ["stack the bowls", "put bowl plate", "place the plate", ""])
def test_instruction_outside_the_grammar_says_what_is_accepted(text):
    with pytest.raises(InstructionGrammarError, match="put the X on/in/on top of the Y"):
        parse_instruction(text)


def test_composed_instruction_recombines_the_parts():
    a = parse_instruction(SPATIAL_CENTER)
    b = parse_instruction("put the bowl on the stove")
    assert compose_instruction("bowl", a.location_phrase, b.relation_phrase, b.target_phrase) == (
        "put the bowl at table center on the stove"
    )


def test_equivalence_ignores_wording_but_not_meaning():
    center = "put the bowl at table center on"
    assert equivalent(f"{center} the cabinet", f"{center} top of the cabinet")
    assert equivalent("put the bowl on cookie box on the stove", "put the bowl on the cookie box on the stove")
    assert not equivalent("put the bowl on the cookie box on the stove", "put the bowl next to the cookie box on the stove")
    assert not equivalent("put the cream cheese on the plate", "put the cream cheese in the plate")
    assert not equivalent("put the cream cheese on the plate", "put the wine bottle on the plate")


# -- base tasks and enumeration -------------------------------------------------------
def test_base_tasks_know_object_and_target(base_tasks):
    by = {t.instruction: t for t in base_tasks}
    assert by["put the bowl on the stove"].goal.target == "flat_stove_1_cook_region"
    assert by["put the bowl on the stove"].goal.target_kind.value == "fixture_region"
    assert by["put the cream cheese in the bowl"].goal.target_kind.value == "object"
    assert by[SPATIAL_COOKIE].goal.object == "akita_black_bowl_1"
    assert by[SPATIAL_COOKIE].parts.location_phrase == "on the cookie box"
    excluded = {t.instruction: t.exclusion for t in base_tasks if not t.eligible}
    assert set(excluded) == {
        "open the middle drawer of the cabinet",
        "open the top drawer and put the bowl inside",
        "push the plate to the front of the stove",
        "turn on the stove",
    }


def test_enumeration_finds_the_twelve_reference_repairings(candidates):
    with DEFAULT_PAIRS.open() as fh:
        rows = list(csv.DictReader(fh))
    found = 0
    for row in rows:
        matches = [
            c
            for c in candidates
            if (c.a.suite, c.a.instruction, c.b.suite, c.b.instruction)
            == (row["task_a_suite"], row["task_a_instruction"], row["task_b_suite"], row["task_b_instruction"])
            and c.scene is not None
            and equivalent(c.instruction, row["instruction"])
        ]
        found += len(matches)
    assert found == 12  # the other 8 substitute a new object or target


def test_pairs_that_are_no_new_task_are_rejected_with_the_reason(candidates):
    def reason(a, b):
        return _candidate(candidates, a, b).rejection

    assert "already a base task" in reason("put the wine bottle on the rack", "put the wine bottle on top of the cabinet")
    assert "A's object itself" in reason("put the bowl on the stove", "put the cream cheese in the bowl")
    assert "takes only wine_bottle" in reason("put the cream cheese in the bowl", "put the wine bottle on the rack")
    on_stove = "pick up the black bowl on the stove and place it on the plate"
    assert "goal holds at reset" in reason(on_stove, "put the bowl on the stove")
    assert all(c.rejection or c.scene is not None for c in candidates)


def test_a_scene_several_pairs_build_is_composed_once_from_the_closest_pair(candidates):
    composed = [(c.ood_suite, c.scene) for c in candidates if c.scene is not None]
    assert len(composed) == len(set(composed))
    plate = [c for c in candidates if c.instruction == "put the cream cheese on the plate"]
    (kept,) = [c for c in plate if c.scene is not None]
    assert kept.b.instruction == "put the bowl on the plate"  # A's suite, over libero_spatial's ten bowl-on-plate
    duplicates = [c for c in plate if c.rejection and c.rejection.startswith("duplicate")]
    assert len(duplicates) == 10 and all("'put the bowl on the plate')" in c.rejection for c in duplicates)
    cabinet = [c for c in candidates if c.scene is not None and c.instruction.endswith("on top of the cabinet")]
    # B moving the bowl (A's object, or what the cream cheese goes in) over B moving the wine bottle
    assert {c.b.instruction for c in cabinet} == {"put the bowl on top of the cabinet"} and len(cabinet) == 10


def test_cross_suite_scene_brings_the_fixture_to_where_b_finds_it(candidates, base_tasks):
    c = _candidate(candidates, SPATIAL_CENTER, "put the bowl on the stove")
    goal_scene = next(t.scene for t in base_tasks if t.instruction == "put the bowl on the stove")
    assert c.ood_suite == "libero_spatial_ood" and c.instruction == "put the bowl at table center on the stove"
    assert [(p.name, p.args) for p in c.scene.goal] == [("On", ("akita_black_bowl_1", "flat_stove_1_cook_region"))]
    assert c.scene.region("main_table_stove_region") == goal_scene.region("main_table_stove_region")
    assert c.scene.region("flat_stove_1_cook_region") is not None
    assert c.scene.obj_of_interest == ("akita_black_bowl_1", "flat_stove_1_cook_region")
    assert c.scene.language == c.instruction


def test_objects_on_the_target_are_taken_away(candidates):
    c = _candidate(candidates, SPATIAL_COOKIE, "put the bowl on top of the cabinet")
    names = [n for n, _ in c.scene.objects]
    assert "akita_black_bowl_2" not in names  # it starts on the cabinet top in this scene
    assert not any("akita_black_bowl_2" in p.args for p in c.scene.init)
    assert "akita_black_bowl_1" in names


def test_base_task_with_unparsable_bddl_is_an_error(tmp_path):
    from schemas.suite import TaskSpec

    bad = tmp_path / "put_the_bowl_on_the_plate.bddl"
    bad.write_text("(define (problem P)")
    task = TaskSpec(
        suite="s", name=bad.stem, instruction="put the bowl on the plate", bddl_path=bad, step_budget=1, index=0
    )
    with pytest.raises(BddlParseError, match="unclosed"):
        read_base_task(task)


# -- declared table -------------------------------------------------------------------
def test_declared_reference_table_reads_all_rows():
    rows = read_declared_table(DEFAULT_PAIRS)
    assert len(rows) == 20 and all(r.rejection is None and r.text for r in rows)
    assert rows[3].lambda_policy_queries == 12


def test_declared_table_without_required_columns_is_refused(tmp_path):
    table = tmp_path / "t.csv"
    table.write_text("suite,instruction\nx,y\n")
    with pytest.raises(ValueError, match="missing column.*bddl_file"):
        read_declared_table(table)
    with pytest.raises(FileNotFoundError, match="compositions table not found"):
        read_declared_table(tmp_path / "absent.csv")
