"""The synthesize flow on configured task runners: a real two-worker Dask cluster, and a real kill.

The workspace holds real scripted originals of both base tasks, a smoke checkpoint, its
latents and the reference composition "put the cream cheese on the plate"; the scripted
driver is the accept path (tests/test_synthesis.py), so every round records episodes.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from prefect import flow, task
from prefect.settings import PREFECT_API_URL, PREFECT_HOME, temporary_settings
from prefect.task_runners import ProcessPoolTaskRunner, ThreadPoolTaskRunner
from prefect_dask import DaskTaskRunner

from actvla.manifest.db import open_manifest
from flows._runtime import ephemeral_settings
from flows.runners import task_runner, with_runner
from flows.synthesize import synthesize_flow
from schemas.runner import RunnerConfig
from schemas.synthesis import SynthesisConfig, SynthesizeStage
from test_synthesis import OOD_TASK, STATE_ONLY, checkpoint_of, episodes_written, synthesis_workspace


REPO = Path(__file__).resolve().parent.parent
SCRIPTED = dict(driver="scripted", envs_per_worker=1, recording=STATE_ONLY)


def test_task_runner_by_configuration():
    threads = task_runner(RunnerConfig(kind="threads", max_workers=3))
    assert isinstance(threads, ThreadPoolTaskRunner) and threads._max_workers == 3
    assert isinstance(task_runner(RunnerConfig(kind="processes", max_workers=2)), ProcessPoolTaskRunner)
    remote = task_runner(RunnerConfig(kind="dask", address="tcp://10.0.0.5:8786"))
    assert isinstance(remote, DaskTaskRunner) and remote.address == "tcp://10.0.0.5:8786"
    local = task_runner(RunnerConfig(kind="dask", max_workers=2))
    assert local.address is None and local.cluster_kwargs == {"threads_per_worker": 1, "processes": True, "n_workers": 2}
    flow = with_runner(synthesize_flow, RunnerConfig(kind="threads"))
    assert isinstance(flow.task_runner, ThreadPoolTaskRunner) and flow.name == "synthesize"


@task
def _api_seen() -> tuple[int, str | None]:
    return os.getpid(), PREFECT_API_URL.value()


@flow(task_runner=ProcessPoolTaskRunner(max_workers=1))
def _api_in_a_task_process() -> tuple[int, str | None]:
    return _api_seen.submit().result()


def test_serverless_runs_share_one_temporary_server_with_their_task_processes(tmp_path):
    """`python -m flows.pipeline` (ephemeral mode): a spawned task process reports to the flow's server
    instead of starting a temporary server of its own."""
    with temporary_settings(updates={PREFECT_HOME: tmp_path / "home"}, restore_defaults={PREFECT_API_URL}):
        with ephemeral_settings():
            url = PREFECT_API_URL.value()
            pid, seen = _api_in_a_task_process()
    assert url and seen == url and pid != os.getpid()


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    return synthesis_workspace(tmp_path_factory.mktemp("scale_out_ws") / "ws")


@pytest.fixture()
def ws(base, tmp_path) -> Path:
    return Path(shutil.copytree(base, tmp_path / "ws"))


def attempts(ws: Path) -> list[tuple]:
    """(attempt, worker, verdict, dataset index, uid) of every steered attempt, in attempt order."""
    with open_manifest(ws, read_only=True) as m:
        return m.fetchall("""SELECT s.attempt, s.worker, e.verdict, e.dataset_episode_index, e.episode_uid FROM
                             synthetic_episodes s JOIN episodes e USING (episode_uid) ORDER BY s.attempt""")


def test_steered_shards_fan_out_over_a_local_two_worker_dask_cluster(prefect_harness, ws):
    from distributed import Client, LocalCluster

    stage = SynthesizeStage(config=SynthesisConfig(workers=2, target_per_composition=2, max_attempts=4, **SCRIPTED))
    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cluster:
        with Client(cluster) as client:
            dask_pids = set(client.run(os.getpid).values())
        runner = RunnerConfig(kind="dask", address=cluster.scheduler_address)
        (outcome,) = synthesize_flow(ws, stage, checkpoint_of(ws), runner).compositions

    rows = attempts(ws)
    accepted = [r for r in rows if r[2] == "accepted"]
    assert outcome.instruction == OOD_TASK and outcome.accepted == len(accepted) >= 1 and outcome.attempts == len(rows)
    assert [r[0] for r in rows] == list(range(len(rows))) and len(rows) <= 4
    assert sorted(r[3] for r in accepted) == list(range(len(accepted)))  # dataset positions 0.., no gaps
    # round 1 = workers × envs_per_worker = 2 shards of one attempt, one on each Dask worker process
    first_round = {int(r[1].rsplit(":", 1)[1]) for r in rows[:2]}
    assert len(first_round) == 2 and first_round <= dask_pids and os.getpid() not in first_round
    info = json.loads((ws / "datasets" / "libero_goal_ood" / "synthetic" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == len(accepted)
    # the pipeline's steps are Prefect task runs: shards (rollout + filter), then recording to Parquet
    from prefect.client.orchestration import get_client

    with get_client(sync_client=True) as client:
        names = [t.name for t in client.read_task_runs()]
    assert sum(n.startswith("steered shard ") for n in names) == len(rows)  # one attempt per shard here
    assert "record libero_goal_ood" in names


KILLED_FLOW = textwrap.dedent("""
    import sys
    from pathlib import Path
    from flows.synthesize import synthesize_flow
    from schemas.runner import RunnerConfig
    from schemas.synthesis import SynthesizeStage
    stage = SynthesizeStage.model_validate_json(sys.argv[3])
    synthesize_flow(Path(sys.argv[1]), stage, Path(sys.argv[2]), RunnerConfig(kind="processes", max_workers=1))
""")


def test_killed_synthesize_flow_resumes_without_duplicates_or_lost_episodes(prefect_harness, ws, tmp_path):
    """SIGKILL to the flow's process group (the flow and its shard process) once an episode is recorded."""
    checkpoint = checkpoint_of(ws)
    stage = SynthesizeStage(config=SynthesisConfig(workers=1, target_per_composition=3, max_attempts=8, **SCRIPTED))
    info = ws / "datasets" / "libero_goal_ood" / "synthetic" / "meta" / "info.json"
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env |= {"PREFECT_API_URL": PREFECT_API_URL.value(), "PREFECT_HOME": str(tmp_path / "prefect-home")}
    with (tmp_path / "killed.log").open("w") as log:
        proc = subprocess.Popen([sys.executable, "-c", KILLED_FLOW, str(ws), str(checkpoint), stage.model_dump_json()],
                                cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    deadline = time.monotonic() + 300
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if episodes_written(info) >= 1:
                break
            time.sleep(0.2)
        log = (tmp_path / "killed.log").read_text()
        assert proc.poll() is None, f"the flow ended before it could be killed:\n{log[-3000:]}"
        time.sleep(1.5)  # into the next round: rolling out, staging or recording
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.wait()
    first = [r for r in attempts(ws) if r[3] == 0]
    assert len(first) == 1

    (outcome,) = synthesize_flow(ws, stage, checkpoint, RunnerConfig(kind="threads")).compositions
    rows = attempts(ws)
    accepted = [r for r in rows if r[2] == "accepted"]
    assert outcome.stopped == "target" and outcome.accepted == len(accepted) == 3
    assert sorted(r[3] for r in accepted) == [0, 1, 2] and first[0][4] in {r[4] for r in accepted}  # none lost
    assert [r[0] for r in rows] == list(range(len(rows))) == list(range(outcome.attempts))  # none twice
    assert json.loads(info.read_text())["total_episodes"] == 3
    with open_manifest(ws, read_only=True) as m:
        assert m.fetchone("SELECT count(*) FROM synthetic_episodes s ANTI JOIN episodes e USING (episode_uid)") == (0,)
