"""Torn states after a kill (issue 45): real processes SIGKILLed while they write, real LeRobot
datasets read back by plain `LeRobotDataset` in another process (offline), real DuckDB manifests."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from actvla.audit import audit
from actvla.manifest.db import open_manifest
from actvla.recording import journal
from actvla.recording.writer import EpisodeWriter
from schemas.recording import STATE_ONLY
from test_recording import NAMES, dataset_matches_manifest

REPO = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent

# Records 4 state-only episodes; with kill_episode/kill_close it SIGKILLs itself inside the
# kill_close-th ParquetWriter.close of episode kill_episode, before the footer is written: the
# moment a parquet file (1: the episode's data, 2: its row of the episode index) is on disk but torn.
WRITER = textwrap.dedent("""
    import os, signal, sys
    sys.path.insert(0, {tests!r})
    import pyarrow.parquet as pq
    from test_recording import NAMES, attempt, plain_frames
    from schemas.recording import STATE_ONLY
    from actvla.manifest.db import open_manifest
    from actvla.recording.writer import EpisodeWriter

    ws, kill_episode, kill_close = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    state = {{"episode": 0, "closes": 0}}
    close = pq.ParquetWriter.close

    def torn_close(self, *a, **k):
        if state["episode"] == kill_episode:
            state["closes"] += 1
            if state["closes"] == kill_close:
                os.kill(os.getpid(), signal.SIGKILL)
        return close(self, *a, **k)

    pq.ParquetWriter.close = torn_close
    with open_manifest(ws) as m, EpisodeWriter(ws, "libero_goal", "scripted", NAMES, m, STATE_ONLY) as w:
        for k in range(4):
            state["episode"] = k
            w.write_episode(attempt(f"ep{{k}}", 5 + k), plain_frames(5 + k, start=10 * k))
            print("DONE", k, state["closes"] if k == kill_episode else "", flush=True)
""")

# Plain lerobot, no actvla: what lerobot-train or a notebook does with the dataset.
PLAIN_READER = textwrap.dedent("""
    import json, sys
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    ds = LeRobotDataset(sys.argv[1], root=sys.argv[2])
    frames = [ds[i]["episode_index"].item() for i in range(len(ds))]
    print(json.dumps({"episodes": ds.num_episodes, "frames": len(frames),
                      "lengths": list(ds.meta.episodes["length"]), "per_frame": frames}))
""")


def write(ws: Path, kill_episode: int = -1, kill_close: int = 0, kill_after_s: float | None = None) -> list[str]:
    """Run the writer process; kill it at its own parquet close, or `kill_after_s` after its first episode."""
    script = ws / "writer.py"
    ws.mkdir(parents=True, exist_ok=True)
    script.write_text(WRITER.format(tests=str(TESTS)))
    proc = subprocess.Popen([sys.executable, str(script), str(ws), str(kill_episode), str(kill_close)],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, cwd=REPO)
    lines = []
    for line in proc.stdout:
        lines.append(line.strip())
        if kill_after_s is not None and line.startswith("DONE 0"):
            time.sleep(kill_after_s)
            proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=300)
    return lines if proc.returncode == -signal.SIGKILL else pytest.fail(f"the writer was not killed: {lines}")


def plain_load(root: Path) -> dict:
    """Open the dataset with plain LeRobotDataset, offline, in a process that never imported actvla."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_CACHE": str(root.parent.parent.parent / ".hf-cache")}
    out = subprocess.run([sys.executable, "-c", PLAIN_READER, f"actvla/{root.parent.name}_{root.name}", str(root)],
                         capture_output=True, text=True, env=env, cwd=root.parent.parent.parent)
    assert out.returncode == 0, f"plain LeRobotDataset cannot open {root}:\n{out.stderr[-1500:]}"
    return json.loads(out.stdout.strip().splitlines()[-1])


def assert_loads_whole(root: Path) -> dict:
    """The dataset a plain reader sees holds whole episodes only, every frame readable."""
    seen = plain_load(root)
    assert seen["episodes"] >= 1 and seen["frames"] == sum(seen["lengths"][: seen["episodes"]])
    assert seen["lengths"][: seen["episodes"]] == [5 + k for k in range(seen["episodes"])]
    return seen


@pytest.mark.parametrize("kill_close", [1, 2])  # the data file, then the episode index
def test_a_kill_while_a_parquet_file_is_written_leaves_a_dataset_plain_lerobot_opens(tmp_path, kill_close):
    ws, root = tmp_path / "ws", tmp_path / "ws/datasets/libero_goal/scripted"
    lines = write(ws, kill_episode=2, kill_close=kill_close)
    assert lines[:2] == ["DONE 0", "DONE 1"] and not any(line.startswith("DONE 2") for line in lines)
    assert journal.journal_dir(root).exists()  # the killed writer's episode awaits its rollback

    assert assert_loads_whole(root)["episodes"] == 2
    with open_manifest(ws) as m, EpisodeWriter(ws, "libero_goal", "scripted", NAMES, m, STATE_ONLY):
        pass  # the next actvla writer rolls the unfinished episode back
    assert dataset_matches_manifest(ws, root) == 2 and assert_loads_whole(root)["episodes"] == 2


@pytest.mark.parametrize("kill_after_s", [0.0, 0.15, 0.4])
def test_a_kill_at_any_moment_leaves_a_dataset_plain_lerobot_opens(tmp_path, kill_after_s):
    ws, root = tmp_path / "ws", tmp_path / "ws/datasets/libero_goal/scripted"
    write(ws, kill_after_s=kill_after_s)
    assert_loads_whole(root)
    with open_manifest(ws) as m, EpisodeWriter(ws, "libero_goal", "scripted", NAMES, m, STATE_ONLY):
        pass
    assert dataset_matches_manifest(ws, root) == assert_loads_whole(root)["episodes"]


def test_audit_reports_a_pending_rollback(tmp_path):
    ws, root = tmp_path / "ws", tmp_path / "ws/datasets/libero_goal/scripted"
    write(ws, kill_episode=1, kill_close=1)
    report = audit(ws)
    (pending,) = report.pending_rollbacks
    assert (pending.dataset_root, pending.episode_uids, pending.resolution) == (
        "datasets/libero_goal/scripted", ["ep1"], "rolled back")
    assert json.loads(report.model_dump_json())["pending_rollbacks"][0]["episode_uids"] == ["ep1"]
    text = report.as_text()
    assert "datasets/libero_goal/scripted" in text and "ep1" in text and "rolled back" in text

    with open_manifest(ws) as m, EpisodeWriter(ws, "libero_goal", "scripted", NAMES, m, STATE_ONLY):
        pass
    assert audit(ws).pending_rollbacks == [] and "pending rollback" not in audit(ws).as_text()


# -- one synthetic episode, two tables --------------------------------------------------
OOD_SUITE = "libero_goal_ood"

# Runs record_synthetic and SIGKILLs itself right after the argv[2]-th manifest transaction commits.
SYNTHETIC_RECORDER = textwrap.dedent("""
    import os, signal, sys
    from pathlib import Path
    from actvla.manifest.db import Manifest
    from actvla.synthesis.run import record_synthetic
    from schemas.recording import STATE_ONLY

    ws, kill_after = Path(sys.argv[1]), int(sys.argv[2])
    transaction, count = Manifest.transaction, [0]

    def counted(self, *a, **k):
        inner = transaction(self, *a, **k)

        class Counted:
            def __enter__(self):
                return inner.__enter__()

            def __exit__(self, *exc):
                out = inner.__exit__(*exc)
                count[0] += 1
                if count[0] == kill_after:
                    os.kill(os.getpid(), signal.SIGKILL)
                return out

        return Counted()

    Manifest.transaction = counted
    record_synthetic(ws, "libero_goal_ood", STATE_ONLY, "killed", False)
    print("FINISHED", count[0], flush=True)
""")


def stage_synthetic(ws: Path) -> list[str]:
    """Three staged synthetic attempts of a composed task (real short rollouts), accepted, rejected, accepted."""
    import shutil

    import numpy as np

    from actvla.sim.env import LiberoEnv
    from actvla.sim.rollout import rollout
    from actvla.sim.suites import load_suite
    from actvla.synthesis.worker import staging_root
    from actvla.trajectories import save_trajectory
    from reference_data import REFERENCE_OOD
    from schemas.episode import Verdict
    from schemas.synthesis import SyntheticAttempt

    directory = ws / "compositions" / OOD_SUITE
    directory.mkdir(parents=True)
    shutil.copy(REFERENCE_OOD / OOD_SUITE / "put_the_cream_cheese_on_the_plate.bddl", directory)
    task = load_suite(str(directory)).tasks[0]

    class Still:
        def reset(self, env, obs):
            pass

        def act(self, obs):
            return np.array([0.2, 0, 0, 0, 0, 0, -1.0])

    uids = []
    with LiberoEnv(task) as env:
        for k, ok in enumerate([True, False, True]):
            traj = rollout(env, Still(), seed=k, init_state=None, init_state_id=-1, step_budget=4)
            if ok:  # the recorder trusts the staged verdict; the replay checks states and success
                traj = traj.model_copy(update={"verdict": Verdict.ACCEPTED, "reason": ""})
            uid = f"syn{k}"
            provenance = SyntheticAttempt(
                episode_uid=uid, composition_id="cmp", ood_suite=OOD_SUITE, task=task.instruction, base_a="a",
                base_b="b", latent_a="la", latent_b="lb", lam=24, phase="main", attempt=k, checkpoint_sha256="sha",
                steering="scripted:text", seed=k, init_state_id=-1, worker="w", verdict=traj.verdict.value)
            save_trajectory(staging_root(ws, OOD_SUITE) / "shard", uid, traj, extra=provenance.model_dump())
            uids.append(uid)
    return uids


def tables_agree(ws: Path) -> tuple[int, int]:
    """Every synthetic `episodes` row has its provenance row and every provenance row its `episodes` row, and
    the dataset holds exactly the accepted ones; returns (episodes rows, dataset episodes)."""
    with open_manifest(ws, read_only=True) as m:
        orphans = m.fetchall("SELECT episode_uid FROM synthetic_episodes ANTI JOIN episodes USING (episode_uid)")
        bare = m.fetchall("SELECT episode_uid FROM episodes WHERE origin = 'synthetic' "
                          "AND episode_uid NOT IN (SELECT episode_uid FROM synthetic_episodes)")
        rows = m.fetchone("SELECT count(*) FROM episodes")[0]
    assert orphans == [] and bare == [], f"provenance without episode {orphans}, episode without provenance {bare}"
    return rows, dataset_matches_manifest(ws, ws / "datasets" / OOD_SUITE / "synthetic")


def test_a_kill_between_transactions_never_leaves_one_table_ahead(tmp_path):
    """Kill the recorder after each of its manifest transactions in turn: the tables always agree, and the
    next recording finishes the job."""
    from actvla.synthesis.run import record_synthetic

    base = tmp_path / "base"
    uids = stage_synthetic(base)
    for kill_after in range(1, 50):
        import shutil

        ws = Path(shutil.copytree(base, tmp_path / f"kill{kill_after}"))
        out = subprocess.run([sys.executable, "-c", SYNTHETIC_RECORDER, str(ws), str(kill_after)], cwd=REPO,
                             capture_output=True, text=True, timeout=600)
        if out.returncode == 0:
            assert "FINISHED" in out.stdout and kill_after > len(uids)
            break
        assert out.returncode == -signal.SIGKILL, out.stderr[-2000:]
        tables_agree(ws)
        record_synthetic(ws, OOD_SUITE, STATE_ONLY, "rerun", False)
        assert tables_agree(ws) == (3, 2)
    else:
        pytest.fail("the recorder never finished")


# -- staged work belongs to its configuration -------------------------------------------
def stage_original(ws: Path, instruction: str, seed: int) -> Path:
    """One staged scripted attempt (a real short rollout, no staged frames) of a libero_goal task."""
    import numpy as np

    from actvla.originals import staging_dir
    from actvla.sim.env import LiberoEnv
    from actvla.sim.rollout import rollout
    from actvla.sim.suites import load_suite
    from actvla.trajectories import episode_uid, save_trajectory
    from schemas.episode import Verdict

    task = load_suite("libero_goal").task(instruction)

    class Push:
        def reset(self, env, obs):
            pass

        def act(self, obs):
            return np.array([0.2, 0, 0, 0, 0, 0, -1.0])

    with LiberoEnv(task) as env:
        traj = rollout(env, Push(), seed=seed, init_state=None, init_state_id=-1, step_budget=4)
    traj = traj.model_copy(update={"verdict": Verdict.ACCEPTED, "reason": ""})
    uid = episode_uid("scripted", "libero_goal", instruction, seed, -1)
    return save_trajectory(staging_dir(ws, "libero_goal"), uid, traj)


def test_staged_work_of_a_refused_configuration_is_not_recorded_by_a_later_run(tmp_path, caplog):
    from actvla.originals import ORIGIN, staging_dir
    from actvla.recording.staged import record_staged
    from actvla.recording.writer import DatasetMismatch
    from actvla.sim.suites import load_suite
    from actvla.trajectories import staged
    from schemas.recording import RecordingConfig

    ws, suite = tmp_path / "ws", load_suite("libero_goal")
    first = stage_original(ws, "put the bowl on the plate", 0)
    record_staged(ws, suite, ORIGIN, [first], STATE_ONLY, "state-run", progress=False)  # a state-only dataset

    refused = [stage_original(ws, "put the cream cheese in the bowl", k) for k in (1, 2)]
    with pytest.raises(DatasetMismatch, match="observation.images.image"):
        record_staged(ws, suite, ORIGIN, refused, RecordingConfig(), "camera-run", progress=False)
    assert all(p.exists() for p in refused)  # left staged by the refused camera run

    other = stage_original(ws, "open the middle drawer of the cabinet", 3)
    with caplog.at_level("WARNING", logger="actvla.recording.staged"):
        rows = record_staged(ws, suite, ORIGIN, list(staged(staging_dir(ws, "libero_goal"))), STATE_ONLY, "later-run",
                             progress=False)
    assert [r.task for r in rows] == ["open the middle drawer of the cabinet"]
    assert "discarding 2 staged attempts of run camera-run" in caplog.text
    assert list(staging_dir(ws, "libero_goal").iterdir()) == [] and not other.exists()
    with open_manifest(ws, read_only=True) as m:
        assert m.fetchall("SELECT DISTINCT run_id, task FROM episodes ORDER BY 1") == [
            ("later-run", "open the middle drawer of the cabinet"), ("state-run", "put the bowl on the plate")]


def test_staged_work_carries_its_configuration_from_staging_and_another_configuration_rolls_it_out_again(tmp_path):
    """A run killed between staging and recording leaves stamped files: a later run with another recording
    configuration re-simulates the same attempt for itself instead of recording the other run's rollout."""
    from actvla.originals import stage_demonstrations
    from actvla.recording.staged import staged_for
    from actvla.sim.suites import load_suite
    from actvla.trajectories import load_trajectory
    from schemas.config import OriginalsConfig
    from schemas.recording import RecordingConfig

    task = load_suite("libero_goal").task("put the bowl on the plate")
    cameras = OriginalsConfig(workspace=tmp_path, suite="libero_goal", tasks=(task.instruction,), episodes=1,
                              recording=RecordingConfig())
    (path,) = stage_demonstrations(cameras, task, [], progress=False)  # then killed: never recorded
    assert staged_for(path, RecordingConfig()) and not staged_for(path, STATE_ONLY)

    state_only = cameras.model_copy(update={"recording": STATE_ONLY})
    (again,) = stage_demonstrations(state_only, task, [], progress=False)
    assert again == path and staged_for(path, STATE_ONLY) and not staged_for(path, RecordingConfig())
    assert load_trajectory(path)[1].verdict.value == "accepted"
    # a stamp written before a recording field existed is that field's default, not another configuration
    owner = path.with_name(path.stem + ".owner.json")
    stamped = json.loads(owner.read_text())
    del stamped["recording"]["fps"], stamped["recording"]["camera_keys"]
    owner.write_text(json.dumps(stamped))
    assert staged_for(path, STATE_ONLY) and not staged_for(path, STATE_ONLY.model_copy(update={"fps": 10}))
    owner.write_text(json.dumps({**stamped, "recording": {"cameras": "not a list"}}))
    assert not staged_for(path, STATE_ONLY)
