"""deployments/: a real Prefect server and process worker run `act-pipeline/smoke` (every stage) end to end.

The module starts the server (own PREFECT_HOME, a free port on 127.0.0.1) and the worker
through the same scripts `make server` / `make worker` / `make deploy` / `make run` use, and
stops both by PID afterwards, also when a test fails.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
import urllib.request
from pathlib import Path

import pytest
import yaml
from prefect.flows import load_flow_from_entrypoint

from actvla.manifest import open_manifest
from actvla.manifest.compositions import read_compositions
from schemas.headline import PRESETS as HEADLINE_PRESETS
from schemas.headline import HeadlineConfig
from schemas.pipeline import PRESETS, PipelineConfig

ROOT = Path(__file__).resolve().parents[1]
DEPLOYMENTS = ROOT / "deployments"
SERVER_READY_S = 180  # measured 11-35 s on 2 busy cores
RUN_TIMEOUT_S = 600  # the smoke run (every stage) took ~2 min from submission to Completed on 2 busy cores


def _deployments() -> list[dict]:
    return yaml.safe_load((DEPLOYMENTS / "prefect.yaml").read_text())["deployments"]


def test_prefect_yaml_has_a_deployment_per_preset_and_per_stage_on_the_process_pool():
    names = set()
    for d in _deployments():
        flow = load_flow_from_entrypoint(str(ROOT / d["entrypoint"]))
        names.add(f"{flow.name}/{d['name']}")
        assert d["work_pool"]["name"] == "actvla-process"
        if flow.name == "act-pipeline":
            assert PipelineConfig.model_validate(d["parameters"]["config"]).preset == d["name"]
        if flow.name == "act-headline":
            assert HeadlineConfig.model_validate(d["parameters"]["config"]).preset == d["name"]
    stages = {"originals/default", "compose/default", "train/default", "evaluate/default", "latents/default",
              "synthesize/default"}
    assert names == {*(f"act-pipeline/{p}" for p in PRESETS), *(f"act-headline/{p}" for p in HEADLINE_PRESETS), *stages}


# -- a real server and worker ----------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(script: str, env: dict, log: Path) -> subprocess.Popen:
    """Its own session, so stopping it reaches the flow-run subprocesses it started as well."""
    with log.open("w") as fh:
        return subprocess.Popen([str(DEPLOYMENTS / script)], env=env, stdout=fh, stderr=subprocess.STDOUT,
                                start_new_session=True)


def _stop(proc: subprocess.Popen) -> None:
    """SIGINT first (a worker ignores SIGTERM until then), SIGKILL to its process group if it lingers."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            pass
    try:
        os.killpg(proc.pid, signal.SIGKILL)  # the group it leads: children that outlived it
    except ProcessLookupError:
        pass
    proc.wait(timeout=10)


def _wait_healthy(url: str, server: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + SERVER_READY_S
    while time.monotonic() < deadline:
        if server.poll() is not None:
            pytest.fail(f"Prefect server exited with {server.returncode}:\n{log.read_text()[-3000:]}")
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            pass
        time.sleep(1)
    pytest.fail(f"Prefect server not healthy after {SERVER_READY_S} s:\n{log.read_text()[-3000:]}")


def _script(name: str, *args: str, env: dict, timeout: float) -> subprocess.CompletedProcess:
    return subprocess.run([str(DEPLOYMENTS / name), *args], env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def prefect_stack(tmp_path_factory):
    """Server up, pool and deployments registered, a worker polling; yields the env the scripts need."""
    base = tmp_path_factory.mktemp("prefect-stack")
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env |= {"PREFECT_HOME": str(base / "home"), "ACTVLA_PREFECT_PORT": str(port), "PREFECT_WORKER_QUERY_SECONDS": "2"}
    started: list[subprocess.Popen] = []
    try:
        server = _start("server.sh", env, base / "server.log")
        started.append(server)
        _wait_healthy(f"http://127.0.0.1:{port}/api", server, base / "server.log")
        deployed = _script("deploy.sh", env=env, timeout=300)
        assert deployed.returncode == 0, deployed.stdout[-3000:] + deployed.stderr[-3000:]
        started.append(_start("worker.sh", env, base / "worker.log"))
        yield env, base
    finally:
        for proc in reversed(started):
            _stop(proc)


def test_smoke_deployment_runs_every_stage_on_the_worker(prefect_stack, tmp_path):
    env, base = prefect_stack
    workspace = tmp_path / "ws"
    config = json.dumps({"preset": "smoke", "workspace": str(workspace)})
    run = _script("run.sh", "act-pipeline/smoke", "-p", f"config={config}", "--watch-timeout", str(RUN_TIMEOUT_S),
                  env=env, timeout=RUN_TIMEOUT_S + 60)
    worker_log = (base / "worker.log").read_text()
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-2000:] + worker_log[-3000:]
    assert "Flow run finished successfully in 'Completed'" in run.stdout

    with open_manifest(workspace, read_only=True) as m:
        rows = read_compositions(m)
        count = lambda sql: m.fetchone(sql)[0]  # noqa: E731
        scripted = count("SELECT count(*) FROM episodes WHERE origin = 'scripted' AND verdict = 'accepted'")
        synthetic = count("SELECT count(*) FROM episodes WHERE origin = 'synthetic' AND verdict = 'accepted'")
        provenance = count("SELECT count(*) FROM synthetic_episodes")
        checkpoints, latents = count("SELECT count(*) FROM checkpoints"), count("SELECT count(*) FROM latents")
        evaluated = count("SELECT count(DISTINCT checkpoint_sha256) FROM evaluations")
    valid = [r for r in rows if r.verdict.value == "valid"]
    assert valid and {(r.base_a.suite, r.base_b.suite) for r in rows} == {("libero_goal", "libero_goal")}
    assert all(r.bddl_path.is_file() for r in valid)
    # originals of both base tasks, their latents, accepted synthetic episodes, two checkpoints, both evaluated
    assert (scripted, latents, checkpoints, evaluated) == (2, 2, 2, 2)
    assert 1 <= synthetic <= provenance <= 4
    assert f"compose: {len(rows)} compositions: {len(valid)} valid" in worker_log  # the stage logged through Prefect


def test_run_with_parameters_that_do_not_validate_is_refused_by_the_server(prefect_stack):
    env, _ = prefect_stack
    run = _script("run.sh", "act-pipeline/smoke", "-p", 'config={"preset": "tiny"}', env=env, timeout=120)
    assert run.returncode != 0
    assert "config.preset" in run.stdout and "'tiny' is not one of" in run.stdout
