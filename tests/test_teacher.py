"""The teacher (issue 43): accepted policy rollouts of composed tasks replayed with both cameras, as training
data for the camera-only policy, with origin `teacher` and their own provenance.

Real LIBERO, real LeRobot datasets, a real DuckDB manifest. The source workspace's accepted synthetic episodes come
from the scripted driver of the synthesis workers (a smoke policy accepts nothing in a test's time); the scripted
demonstrator's episodes are exactly what `teach` must refuse, so the test relabels the steering key of two of them
in the source manifest to a policy's (`policy:none`) to stand in for what a policy-driven acceptance records: same
tables, same dataset, same start fields. The others stay `scripted:` and are refused.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from actvla.audit import audit
from actvla.cli import main
from actvla.evaluation.scenes import SceneOverlapError, check_held_out
from actvla.manifest.db import open_manifest
from actvla.manifest.synthesis import synthetic_share
from actvla.originals import run_originals
from actvla.policy.checkpoint import read_record
from actvla.policy.train import check_parity
from actvla.sim.env import LiberoEnv
from actvla.sim.scene_id import scene_fingerprint
from actvla.sim.suites import load_suite
from actvla.synthesis import synthesize
from actvla.teacher import staging_root, teach
from schemas.config import OriginalsConfig
from schemas.evaluation import get_eval_preset
from schemas.recording import RecordingConfig
from schemas.synthesis import SynthesisConfig
from test_audit_docs import doc_query
from test_synthesis import OOD_TASK, SCRIPTED, TASK_A, TASK_B, checkpoint_of, synthesis_workspace

OOD = "libero_goal_ood"
AT_64 = RecordingConfig(image_size=64)


def sql(ws: Path, query: str, params=()) -> list[tuple]:
    with open_manifest(ws, read_only=True) as m:
        return m.fetchall(query, list(params))


def episode_table(root: Path, index: int) -> tuple[Path, pa.Table]:
    """The data file holding one episode of a dataset (each episode owns its files) and that episode's rows."""
    for f in sorted((root / "data").glob("chunk-*/*.parquet")):
        table = pq.read_table(f)
        if index in table.column("episode_index").to_pylist():
            return f, table
    raise AssertionError(f"episode {index} not in {root}")


def actions_of(table: pa.Table) -> np.ndarray:
    return np.asarray(table.column("action").to_pylist(), dtype=np.float32)


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> dict:
    """A source workspace with >= 3 accepted synthetic episodes: #0 relabelled policy-driven (taught), #1 relabelled
    policy-driven with its dataset actions zeroed (its replay fails), the rest scripted (refused)."""
    ws = synthesis_workspace(tmp_path_factory.mktemp("teacher_source") / "ws")
    synthesize(ws, checkpoint_of(ws), [OOD], SynthesisConfig(target_per_composition=3, max_attempts=8, **SCRIPTED),
               progress=False)
    rows = sql(ws, """SELECT e.episode_uid, e.dataset_episode_index, e.steps, e.scene, s.steering, s.checkpoint_sha256
                      FROM episodes e JOIN synthetic_episodes s USING (episode_uid)
                      WHERE e.verdict = 'accepted' ORDER BY e.dataset_episode_index""")
    assert len(rows) >= 3 and all(r[4].startswith("scripted:") for r in rows)
    good, broken = rows[0], rows[1]
    with open_manifest(ws) as m, m.transaction() as con:  # stands in for a policy-driven acceptance (module doc)
        con.execute("UPDATE synthetic_episodes SET steering = 'policy:none' WHERE list_contains(?, episode_uid)",
                    [[good[0], broken[0]]])
    path, table = episode_table(ws / "datasets" / OOD / "synthetic", broken[1])
    zeros = pa.array([[0.0] * 7] * len(table), table.schema.field("action").type)
    pq.write_table(table.set_column(table.schema.get_field_index("action"), "action", zeros), path)
    return {"ws": ws, "good": good, "broken": broken, "scripted": rows[2:]}


@pytest.fixture(scope="module")
def target(source, tmp_path_factory) -> dict:
    """A fresh workspace with camera originals of the base tasks at 64², then taught from the source."""
    ws = tmp_path_factory.mktemp("teacher_target") / "ws"
    run_originals(OriginalsConfig(workspace=ws, suite="libero_goal", tasks=(TASK_A, TASK_B), episodes=1,
                                  recording=AT_64), progress=False)
    report = teach(ws, source["ws"], [OOD], AT_64, progress=False)
    return {"ws": ws, "report": report}


def test_policy_rollouts_are_replayed_with_both_cameras_and_recorded_with_provenance(source, target):
    ws, report = target["ws"], target["report"]
    good, broken = source["good"], source["broken"]
    by_source = {o.source_episode_uid: o for o in report.outcomes}
    assert len(by_source) == 2 + len(source["scripted"])
    assert by_source[good[0]].status == "recorded" and by_source[good[0]].verdict == "accepted"
    failed = by_source[broken[0]]
    assert (failed.status, failed.verdict) == ("failed", "failed") and "do not succeed when re-simulated" in failed.reason
    for row in source["scripted"]:  # the scripted demonstrator on a composed task: new demonstrations, never taught
        refused = by_source[row[0]]
        assert refused.status == "refused" and refused.episode_uid is None and "scripted demonstrator" in refused.reason
    table = report.as_table()
    assert "1 recorded, 1 failed" in table and f"{len(source['scripted'])} refused" in table

    # a LeRobot dataset with both cameras at 64², the source episode's frames and actions
    root = ws / "datasets" / OOD / "teacher"
    info = json.loads((root / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 1 and info["total_frames"] == good[2]
    for camera in ("observation.images.image", "observation.images.wrist_image"):
        assert info["features"][camera]["shape"][:2] == [64, 64]
    assert {"observation.state", "observation.joint_pos", "observation.objects", "action"} <= set(info["features"])
    _, taught = episode_table(root, 0)
    _, original = episode_table(source["ws"] / "datasets" / OOD / "synthetic", good[1])
    np.testing.assert_array_equal(actions_of(taught), actions_of(original))
    assert list(pq.read_table(root / "meta" / "tasks.parquet").to_pandas().index) == [OOD_TASK]
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    frame = LeRobotDataset(f"actvla/{OOD}_teacher", root=root)[0]
    assert tuple(frame["observation.images.image"].shape) == (3, 64, 64)

    # manifest: origin teacher, the source's start scene; the failed replay entered but not in the dataset
    rows = sql(ws, """SELECT e.origin, e.verdict, e.dataset_root, e.dataset_episode_index, e.steps, e.scene,
                             t.source_workspace, t.source_episode_uid, t.source_checkpoint_sha256, t.source_steering,
                             t.verdict, t.reason
                      FROM episodes e JOIN teacher_episodes t USING (episode_uid) ORDER BY t.source_episode_uid""")
    by_uid = {r[7]: r for r in rows}
    assert set(by_uid) == {good[0], broken[0]}
    ok = by_uid[good[0]]
    assert ok[:5] == ("teacher", "accepted", f"datasets/{OOD}/teacher", 0, good[2]) and ok[5] == good[3]
    assert ok[6:] == (str(source["ws"].resolve()), good[0], good[5], "policy:none", "accepted", "")
    bad = by_uid[broken[0]]
    assert bad[:4] == ("teacher", "failed", None, None) and bad[10] == "failed" and bad[11] == failed.reason
    assert sql(ws, "SELECT count(*) FROM episodes WHERE origin = 'synthetic'") == [(0,)]
    documented = sql(ws, doc_query(6))  # docs/audit.md's teacher lineage query
    assert [(r[2], r[7], r[9]) for r in documented] == [("accepted", good[0], "policy:none"),
                                                        ("failed", broken[0], "policy:none")]
    assert not list(staging_root(ws, OOD, source["ws"]).glob("*.npz"))  # staged files go once recorded

    # the audit shows teacher beside synthetic, never as synthetic
    (parity,) = [p for p in audit(ws).parity if p.suite == "libero_goal"]
    assert (parity.original_accepted, parity.synthetic_accepted, parity.teacher_accepted) == (2, 0, 1)
    assert "teacher" in audit(ws).as_text()


def test_a_rerun_teaches_nothing_again(source, target, capsys):
    ws = target["ws"]
    before = sql(ws, "SELECT count(*) FROM episodes"), sql(ws, "SELECT count(*) FROM teacher_episodes")
    assert main(["--workspace", str(ws), "teach", "--from", str(source["ws"]), "--ood-suite", OOD,
                 "--image-size", "64"]) == 0
    out = capsys.readouterr().out
    assert "2 already" in out and "recorded" not in out.split("\n")[-2]
    assert (sql(ws, "SELECT count(*) FROM episodes"), sql(ws, "SELECT count(*) FROM teacher_episodes")) == before
    info = json.loads((ws / "datasets" / OOD / "teacher" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 1


def test_camera_policy_trains_on_originals_plus_teacher_held_to_parity_per_task(target):
    ws = target["ws"]
    scripted, teacher = ws / "datasets" / "libero_goal" / "scripted", ws / "datasets" / OOD / "teacher"
    with open_manifest(ws, read_only=True) as m:  # 1 teacher episode of the composed task per original per task
        assert synthetic_share(m, OOD, "libero_goal", origin="teacher") == (1.0, OOD_TASK)
        assert synthetic_share(m, OOD, "libero_goal") is None  # no synthetic episode: teacher is not synthetic
    with pytest.raises(ValueError, match="1.00 teacher episodes per original episode of libero_goal"):
        check_parity(ws, [scripted.resolve(), teacher.resolve()], False, limit=0.5)
    with pytest.raises(ValueError, match="teacher data of libero_goal_ood but the mix lacks its base suite"):
        check_parity(ws, [teacher.resolve()], False)
    assert main(["--workspace", str(ws), "train", "--preset", "camera-smoke", "--dataset", str(scripted),
                 "--dataset", str(teacher)]) == 0
    (checkpoint,) = (ws / "checkpoints").iterdir()
    record = read_record(checkpoint)
    assert [(Path(d.root), len(d.episodes)) for d in record.datasets] == [(scripted.resolve(), 2), (teacher.resolve(), 1)]


def test_the_held_out_check_covers_teacher_episodes(source, target, tmp_path):
    """An evaluation whose published scenes include a teacher episode's start refuses the checkpoint trained on it."""
    ws = target["ws"]
    (checkpoint,) = (ws / "checkpoints").iterdir()  # the previous test's: originals + teacher
    record = read_record(checkpoint)
    (seed, scene), = sql(ws, "SELECT seed, scene FROM episodes WHERE origin = 'teacher' AND verdict = 'accepted'")
    clean = load_suite(str(source["ws"] / "compositions" / OOD))  # sampled at evaluation seeds: held out
    task = clean.task(OOD_TASK)
    with LiberoEnv(task) as env:  # an evaluation scene that is the teacher episode's start
        start = env.sampled_start(seed)
    assert scene_fingerprint(task, start) == scene
    suite_dir = tmp_path / "heldout_ood"
    suite_dir.mkdir()
    shutil.copy(task.bddl_path, suite_dir)
    np.savez(suite_dir / f"{task.bddl_path.stem}.init.npz", init_states=np.stack([start]))
    suite = load_suite(str(suite_dir))  # (suites are cached by path: loaded once its init file is there)
    assert suite.tasks[0].init_states_path is not None
    with open_manifest(ws) as m:
        with pytest.raises(SceneOverlapError, match=r"1 episodes .*\n  teacher episode"):
            check_held_out(m, ws, record, [(suite, list(suite.tasks))], get_eval_preset("smoke"))
        assert check_held_out(m, ws, record, [(clean, list(clean.tasks))], get_eval_preset("smoke")) == 0
    (row,) = [o for o in audit(ws).scene_overlap if o.suite == "heldout_ood"]
    assert (row.overlapping_episodes, row.by_origin) == (1, {"teacher": 1})


def test_the_headline_teacher_arm_trains_the_camera_recipe_on_originals_plus_replays_within_parity(source, target,
                                                                                                    tmp_path):
    """Arm (c') of act-headline: teach (a no-op here: every source episode was met) -> train the camera recipe on the
    base originals + the teacher's replays of the evaluated composed task, at most parity of them per task."""
    from actvla.headline.run import teacher_arm, teacher_within_parity
    from schemas.headline import HeadlineConfig

    ws = Path(shutil.copytree(target["ws"], tmp_path / "ws"))
    ood = {OOD: [OOD_TASK]}
    assert teacher_within_parity(ws, ood) == {ws / "datasets" / OOD / "teacher": [0]}
    assert teacher_within_parity(ws, {OOD: ["put the wine bottle on the stove"]}) == {}  # no replay of it
    cfg = HeadlineConfig(preset="camera", workspace=ws, recipe="camera-smoke", teacher_from=source["ws"],
                         base_suites=("libero_goal",), ood_suites=(OOD,), ood_tasks=(OOD_TASK,), training_seeds=(0,))
    record = teacher_arm(cfg, 0, ood)  # may be the copied workspace's checkpoint of the same data, by its id
    assert [("/".join(Path(d.root).parts[-3:]), d.episodes) for d in record.datasets] == [
        ("datasets/libero_goal/scripted", (0, 1)), (f"datasets/{OOD}/teacher", (0,))]
    assert teacher_arm(cfg.model_copy(update={"teacher_from": None}), 0, ood) is None
    with pytest.raises(ValueError, match="teacher_from trains a camera-only policy"):
        HeadlineConfig(preset="paper", teacher_from=source["ws"])
