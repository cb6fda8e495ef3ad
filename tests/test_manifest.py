"""The manifest schema, idempotent inserts, the parity view and the audit report (real DuckDB)."""
from __future__ import annotations

import json
from pathlib import Path

import duckdb
import pytest

from actvla.audit import audit
from actvla.manifest.db import open_manifest
from actvla.manifest.episodes import (
    accepted_count,
    code_version,
    get_attempt,
    insert_attempts,
    register_named_suite,
    register_suite,
)
from schemas.episode import EpisodeAttempt, Origin, Verdict
from schemas.suite import SuiteSpec, TaskSpec


def _suite(name: str, instructions: list[str]) -> SuiteSpec:
    tasks = tuple(
        TaskSpec(suite=name, name=i.replace(" ", "_"), instruction=i, bddl_path=Path(f"/nowhere/{i}.bddl"),
                 step_budget=300, index=k)
        for k, i in enumerate(instructions)
    )
    return SuiteSpec(name=name, kind="bddl_dir", source="/nowhere", step_budget=300, tasks=tasks)


def _attempt(uid: str, suite: str, task: str, origin: Origin, verdict: Verdict = Verdict.ACCEPTED,
             index: int | None = None) -> EpisodeAttempt:
    accepted = verdict == Verdict.ACCEPTED
    return EpisodeAttempt(
        episode_uid=uid, suite=suite, task=task, origin=origin, seed=7, init_state_id=3, success=accepted,
        steps=120, step_budget=300, verdict=verdict, reason="" if accepted else "never succeeded",
        dataset_root=f"datasets/{suite}/{origin.value}" if accepted else None,
        dataset_episode_index=index if accepted else None, code_version=code_version(), run_id="run-1",
    )


@pytest.fixture
def manifest(tmp_path):
    with open_manifest(tmp_path) as m:
        yield m


def test_schema_has_the_tables_and_columns_of_the_contract(manifest):
    tables = {r[0] for r in manifest.fetchall("SELECT table_name FROM information_schema.tables")}
    assert {"suites", "tasks", "episodes", "parity"} <= tables
    columns = [r[0] for r in manifest.fetchall(
        "SELECT column_name FROM information_schema.columns WHERE table_name = 'episodes' ORDER BY ordinal_position"
    )]
    assert columns == list(EpisodeAttempt.model_fields)
    assert manifest.version() >= 2


def test_reopening_does_not_reapply_migrations(tmp_path):
    with open_manifest(tmp_path) as m:
        insert_attempts(m, [_attempt("a", "libero_goal", "t", Origin.SCRIPTED, index=0)])
        version = m.version()
        applied = m.fetchone("SELECT count(*) FROM schema_version")[0]
    with open_manifest(tmp_path) as m:
        assert m.version() == version
        assert m.fetchone("SELECT count(*) FROM schema_version")[0] == applied
        assert get_attempt(m, "a").dataset_episode_index == 0


def test_insert_is_idempotent_on_episode_uid(manifest):
    row = _attempt("ep-1", "libero_goal", "put the bowl on the plate", Origin.SCRIPTED, index=0)
    assert insert_attempts(manifest, [row]) == 1
    assert insert_attempts(manifest, [row, row.model_copy(update={"run_id": "run-2"})]) == 0
    stored = get_attempt(manifest, "ep-1")
    assert stored.run_id == "run-1" and stored.origin == Origin.SCRIPTED and stored.seed == 7


def test_rejected_attempt_with_dataset_position_is_refused(manifest):
    bad = _attempt("r", "libero_goal", "t", Origin.SYNTHETIC, Verdict.OVER_BUDGET).model_copy(
        update={"dataset_root": "datasets/libero_goal/synthetic", "dataset_episode_index": 0}
    )
    with pytest.raises(ValueError, match="accepted episodes need both"):
        insert_attempts(manifest, [bad])
    with pytest.raises(duckdb.ConstraintException), manifest.connect() as con:  # the table itself enforces it too
        con.execute(
            "INSERT INTO episodes VALUES ('x','s','t','scripted',0,0,true,1,1,'accepted','',NULL,NULL,'c','r',now(),'',NULL)"
        )


def test_two_episodes_cannot_claim_one_dataset_position(manifest):
    insert_attempts(manifest, [_attempt("a", "libero_goal", "t", Origin.SCRIPTED, index=0)])
    with pytest.raises(duckdb.ConstraintException):
        insert_attempts(manifest, [_attempt("b", "libero_goal", "t", Origin.SCRIPTED, index=0)])
    assert get_attempt(manifest, "b") is None  # the failed transaction left nothing


def _fill_parity(m) -> None:
    register_suite(m, _suite("libero_goal", ["put the cream cheese in the bowl", "put the bowl on the plate"]))
    register_suite(m, _suite("libero_goal_ood", ["put the cream cheese on the plate"]))  # base by its name
    rows = [_attempt(f"s{i}", "libero_goal", "put the cream cheese in the bowl", Origin.SCRIPTED, index=i)
            for i in range(3)]
    rows += [_attempt("i0", "libero_goal", "put the bowl on the plate", Origin.INGESTED, index=0)]
    rows += [_attempt("s-fail", "libero_goal", "put the bowl on the plate", Origin.SCRIPTED, Verdict.FAILED)]
    rows += [_attempt(f"y{i}", "libero_goal_ood", "put the cream cheese on the plate", Origin.SYNTHETIC, index=i)
             for i in range(2)]
    rows += [_attempt(f"y-over{i}", "libero_goal_ood", "put the cream cheese on the plate", Origin.SYNTHETIC,
                      Verdict.OVER_BUDGET) for i in range(3)]
    insert_attempts(m, rows)


def test_parity_counts_ood_synthetic_against_its_base_suite(manifest):
    _fill_parity(manifest)
    rows = manifest.fetchall("SELECT suite, original_accepted, synthetic_accepted, ratio FROM parity")
    assert rows == [("libero_goal", 4, 2, 0.5)]
    assert accepted_count(manifest, "libero_goal", origin=Origin.SCRIPTED) == 3
    assert accepted_count(manifest, "libero_goal_ood", task="put the cream cheese on the plate") == 2


def test_parity_of_a_suite_without_originals_has_no_ratio(manifest):
    register_named_suite(manifest, "orphan_ood", kind="bddl_dir", source="x", step_budget=300, instructions=["t"])
    insert_attempts(manifest, [_attempt("y", "orphan_ood", "t", Origin.SYNTHETIC, index=0)])
    assert manifest.fetchall("SELECT * FROM parity") == [("orphan_ood", 0, 1, None)]


def test_an_explicit_base_suite_overrides_the_naming_convention(manifest):
    register_suite(manifest, _suite("libero_spatial_ood", ["put the milk on the plate"]), base_suite="libero_goal")
    register_suite(manifest, _suite("libero_spatial", ["t"]))
    assert manifest.fetchall("SELECT name, base_suite FROM suites ORDER BY name") == [
        ("libero_spatial", None), ("libero_spatial_ood", "libero_goal")]


def test_a_suite_cannot_be_its_own_base(manifest):
    with pytest.raises(ValueError, match="own base suite"):
        register_suite(manifest, _suite("libero_goal", ["t"]), base_suite="libero_goal")


def test_audit_reports_parity_tasks_and_verdicts(tmp_path):
    with open_manifest(tmp_path) as m:
        _fill_parity(m)
    report = audit(tmp_path)
    assert (report.attempted, report.accepted) == (10, 6)
    assert [(p.suite, p.ratio) for p in report.parity] == [("libero_goal", 0.5)]
    by_key = {(t.suite, t.task, t.origin): t for t in report.tasks}
    plate = by_key[("libero_goal", "put the bowl on the plate", "scripted")]
    assert (plate.attempted, plate.accepted, plate.rejected) == (1, 0, 1)
    ood = by_key[("libero_goal_ood", "put the cream cheese on the plate", "synthetic")]
    assert (ood.attempted, ood.accepted) == (5, 2)
    assert {(v.verdict, v.episodes) for v in report.verdicts if v.suite == "libero_goal_ood"} == {
        ("accepted", 2), ("over_budget", 3)}

    as_json = json.loads(report.model_dump_json())
    assert as_json["parity"][0]["synthetic_accepted"] == 2
    assert any(t["rejected"] == 3 for t in as_json["tasks"])
    text = report.as_text()
    assert "libero_goal" in text and "0.50" in text and "put the cream cheese on the plate" in text


def test_audit_lists_registered_tasks_without_attempts(tmp_path):
    with open_manifest(tmp_path) as m:
        register_suite(m, _suite("libero_goal", ["open the top drawer"]))
    report = audit(tmp_path)
    assert [(t.task, t.origin, t.attempted) for t in report.tasks] == [("open the top drawer", None, 0)]
    assert "(none)" in report.as_text()  # no parity rows yet


def test_audit_of_a_workspace_without_manifest_says_what_to_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="run a stage first"):
        audit(tmp_path / "empty")


def test_unwritable_workspace_is_named(tmp_path):
    blocker = tmp_path / "a-file"  # a workspace below a regular file cannot be created, even by root
    blocker.write_text("")
    with pytest.raises(PermissionError, match="not writable.*--workspace"):
        open_manifest(blocker / "ws")


def test_migration_43_keeps_the_recorded_synthetic_attempts_and_admits_unsteered_ones(tmp_path):
    """A manifest written before mode 'none' (schema without migration 43) opens with its rows intact."""
    from actvla.manifest.db import MANIFEST_FILE, MIGRATIONS, code_schema_version
    from actvla.manifest.synthesis import insert_synthetic_attempts
    from schemas.synthesis import SyntheticAttempt

    code_schema_version()  # registers every table module's migrations
    old = duckdb.connect(str(tmp_path / MANIFEST_FILE))
    old.execute("CREATE TABLE schema_version (version INTEGER, description VARCHAR, "
                "applied_at TIMESTAMPTZ DEFAULT current_timestamp)")
    for version, description, statements in MIGRATIONS:
        if version != 43:
            for sql in statements:
                old.execute(sql)
            old.execute("INSERT INTO schema_version (version, description) VALUES (?, ?)", [version, description])
    row = dict(composition_id="c", ood_suite="x_ood", task="t", base_a="a", base_b="b", latent_a="la", latent_b="lb",
               lam=24, phase="main", attempt=0, checkpoint_sha256="sha", steering="policy:add:scale=1:layers=1..",
               seed=0, init_state_id=-1, worker="w", verdict="accepted", reason="")
    old.execute(f"INSERT INTO synthetic_episodes ({', '.join(['episode_uid', *row])}) VALUES "
                f"({', '.join('?' * (len(row) + 1))})", ["steered", *row.values()])
    with pytest.raises(duckdb.ConstraintException):  # the old table refuses λ = 0
        old.execute("UPDATE synthetic_episodes SET lam = 0")
    old.close()

    with open_manifest(tmp_path) as m:
        assert m.fetchall("SELECT episode_uid, lam, steering FROM synthetic_episodes") == [
            ("steered", 24, "policy:add:scale=1:layers=1..")]
        insert_synthetic_attempts(m, [SyntheticAttempt(**{**row, "lam": 0, "latent_a": "", "latent_b": "",
                                                          "steering": "policy:none"}, episode_uid="unsteered")])
        assert m.fetchall("SELECT episode_uid, lam FROM synthetic_episodes ORDER BY lam") == [("unsteered", 0), ("steered", 24)]
        with pytest.raises(duckdb.ConstraintException):
            insert_synthetic_attempts(m, [SyntheticAttempt(**{**row, "lam": -1}, episode_uid="negative")])
        assert 43 in {v for (v,) in m.fetchall("SELECT version FROM schema_version")}
