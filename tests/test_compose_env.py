"""Compose stage against real LIBERO envs: validation verdicts and the end-to-end stage."""
from __future__ import annotations

import shutil
import pytest

from actvla.compose import compose
from actvla.compose.base_tasks import load_base_tasks
from actvla.compose.bddl import render_bddl
from actvla.compose.pairing import enumerate_candidates
from actvla.compose.reference import DEFAULT_PAIRS
from actvla.compose.validate import validate_bddl
from actvla.manifest import open_manifest
from actvla.manifest.compositions import read_compositions
from actvla.sim.suites import load_suite
from schemas.compose import Predicate


HEADER = "suite,instruction,bddl_file,task_a_suite,task_a_instruction,task_b_suite,task_b_instruction,lambda_policy_queries"
CHEESE, BOWL_STOVE = "put the cream cheese in the bowl", "put the bowl on the stove"


@pytest.fixture(scope="module")
def goal_candidates():
    return enumerate_candidates(load_base_tasks("libero_goal") + load_base_tasks("libero_spatial"))


def _scene(candidates, a, b):
    (c,) = [c for c in candidates if (c.a.instruction, c.b.instruction) == (a, b)]
    return c


def test_generated_cross_suite_bddl_builds_and_validates(goal_candidates, tmp_path):
    c = _scene(goal_candidates, "pick up the black bowl from table center and place it on the plate", BOWL_STOVE)
    path = tmp_path / "put_the_bowl_at_table_center_on_the_stove.bddl"
    path.write_text(render_bddl(c.scene))
    valid, reason = validate_bddl(path, suite=c.ood_suite, instruction=c.instruction)
    assert valid, reason


def test_goal_satisfied_at_reset_is_invalid(goal_candidates, tmp_path):
    c = _scene(goal_candidates, CHEESE, "put the bowl on the plate")
    init = tuple(p for p in c.scene.init if p.args[0] != "cream_cheese_1") + (
        Predicate(name="On", args=("cream_cheese_1", "plate_1")),
    )
    path = tmp_path / "already.bddl"
    path.write_text(render_bddl(c.scene.model_copy(update=dict(init=init))))
    valid, reason = validate_bddl(path, suite=c.ood_suite, instruction=c.instruction)
    assert not valid and "goal already satisfied at reset" in reason


def test_scene_libero_cannot_build_is_invalid(goal_candidates, tmp_path):
    c = _scene(goal_candidates, CHEESE, "put the bowl on the plate")
    objects = tuple((n, "no_such_object" if n == "plate_1" else cat) for n, cat in c.scene.objects)
    path = tmp_path / "unknown_object.bddl"
    path.write_text(render_bddl(c.scene.model_copy(update=dict(objects=objects))))
    valid, reason = validate_bddl(path, suite=c.ood_suite, instruction=c.instruction)
    assert not valid and reason.startswith("env does not build")


def test_compose_writes_validates_records_and_reruns_idempotently(goal_candidates, tmp_path):
    ref = DEFAULT_PAIRS.parent / "libero_goal_ood"
    stove = "put_the_cream_cheese_on_the_stove.bddl"  # declared with the very scene the enumeration builds
    (tmp_path / stove).write_text(render_bddl(_scene(goal_candidates, CHEESE, BOWL_STOVE).scene))
    shutil.copy(ref / "put_the_cream_cheese_in_the_basket.bddl", tmp_path)
    shutil.copy(ref / "put_the_cream_cheese_on_the_plate.bddl", tmp_path)
    (tmp_path / "broken.bddl").write_text("(define (problem P) (:domain robosuite)")
    preplaced = (ref / "put_the_cream_cheese_on_the_plate.bddl").read_text()
    preplaced = preplaced.replace("(On cream_cheese_1 main_table_cream_cheese_region)", "(On cream_cheese_1 plate_1)")
    (tmp_path / "preplaced.bddl").write_text(preplaced)
    table = tmp_path / "declared.csv"
    goal_ood, plate = "libero_goal_ood", "put the bowl on the plate"
    rows = [
        (goal_ood, "put the cream cheese in the basket", "put_the_cream_cheese_in_the_basket.bddl", CHEESE, BOWL_STOVE, "24"),
        (goal_ood, "put the cream cheese on the plate", "put_the_cream_cheese_on_the_plate.bddl", CHEESE, plate, "24"),
        (goal_ood, "put the milk on the plate", "absent.bddl", CHEESE, BOWL_STOVE, ""),
        (goal_ood, "put the milk on the plate", "broken.bddl", CHEESE, BOWL_STOVE, ""),
        (goal_ood, "put the milk on the plate", "broken.bddl", "put the milk in the fridge", BOWL_STOVE, ""),
        (goal_ood, "juggle the plates", "broken.bddl", CHEESE, BOWL_STOVE, ""),
        ("my_ood", "put the cream cheese on the plate", "preplaced.bddl", CHEESE, plate, ""),
        (goal_ood, "put the cream cheese on the stove", stove, CHEESE, BOWL_STOVE, "16"),
    ]
    lines = [f"{s},{i},{f},libero_goal,{a},libero_goal,{b},{lam}" for s, i, f, a, b, lam in rows]
    table.write_text("\n".join([HEADER, *lines]) + "\n")
    workspace = tmp_path / "ws"
    report = compose(workspace, ["libero_goal"], table)

    declared = [c for c in report.compositions if c.source.value == "declared"]
    reasons = [c.reason for c in declared]
    assert [c.verdict.value for c in declared[:2]] == ["valid", "valid"] and declared[0].lambda_policy_queries == 24
    assert "BDDL file not found" in reasons[2] and "absent.bddl" in reasons[2]
    assert "unclosed" in reasons[3] and "broken.bddl" in reasons[3]
    assert "unknown base task A" in reasons[4] and "put the milk in the fridge" in reasons[4]
    assert "outside the pick-and-place grammar" in reasons[5]
    assert all(c.verdict.value == "invalid" and c.bddl_path is None for c in declared[2:6])
    # a declared scene whose goal holds at reset is kept, with its reason, out of the suite directory
    assert declared[6].verdict.value == "invalid" and "goal already satisfied at reset" in declared[6].reason
    assert declared[6].bddl_path == workspace / "compositions" / "_rejected" / "my_ood" / "preplaced.bddl"
    assert declared[6].bddl_path.is_file() and not (workspace / "compositions" / "my_ood").exists()
    # the declared scene for "put the cream cheese on the plate" wins over the enumerated one
    enumerated_plate = [
        c for c in report.compositions if c.source.value == "enumerated" and c.instruction == declared[1].instruction
    ]
    assert enumerated_plate and all(c.verdict.value == "invalid" and "superseded" in c.reason for c in enumerated_plate)
    assert declared[1].bddl_path.read_text() == (tmp_path / "put_the_cream_cheese_on_the_plate.bddl").read_text()
    # the same scene enumerated as well stays one composition, the declared one, whose file is kept
    enumerated_stove = [c for c in report.compositions if c.source.value == "enumerated" and c.instruction == declared[7].instruction]
    assert declared[7].verdict.value == "valid" and declared[7].bddl_path.is_file()
    assert enumerated_stove and all("with the same scene" in c.reason and c.bddl_path is None for c in enumerated_stove)

    valid = {c.instruction for c in report.valid()}
    assert valid == {
        "put the cream cheese in the basket",
        "put the cream cheese on the plate",
        "put the cream cheese on the stove",
        "put the cream cheese on top of the cabinet",
        "put the wine bottle in the bowl",
        "put the wine bottle on the plate",
        "put the wine bottle on the stove",
    }
    assert {t.instruction for t in report.excluded_tasks} >= {"turn on the stove"}
    suite = load_suite(str(workspace / "compositions" / "libero_goal_ood"))
    assert {t.instruction for t in suite.tasks} == valid
    assert report.validated == len(valid) + 1

    again = compose(workspace, ["libero_goal"], table)
    assert again.validated == 0
    assert [c.model_dump() for c in again.compositions] == [c.model_dump() for c in report.compositions]
    with open_manifest(workspace, read_only=True) as m:
        rows = read_compositions(m)
    assert len(rows) == len(report.compositions)
    by_id = {r.composition_id: r for r in rows}
    for c in report.compositions:
        assert by_id[c.composition_id] == c


def test_the_command_line_composes_the_reference_ood_tasks_by_name(tmp_path, capsys):
    """`actvla compose --from-table reference` takes the package's table, as the pipeline's from_table does."""
    from actvla.cli import main

    ws = tmp_path / "ws"
    assert main(["--workspace", str(ws), "compose", "--from-table", "reference"]) == 0
    with open_manifest(ws) as m:
        declared = [c for c in read_compositions(m) if c.source.value == "declared"]
    suites = {c.ood_suite for c in declared}
    assert suites == {"libero_goal_ood", "libero_spatial_ood"} and len(declared) == 20
    assert all(c.verdict.value == "valid" for c in declared), [c.reason for c in declared if c.verdict.value != "valid"]
    capsys.readouterr()
    assert main(["--workspace", str(ws), "compose", "--from-table", str(tmp_path / "missing.csv")]) != 0
    assert "missing.csv (give a pairs.csv file, or 'reference' for the reference OOD tasks" in capsys.readouterr().err
