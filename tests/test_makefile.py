"""The Makefile's workspace paths: `make … WORKSPACE=DIR` works with an absolute and a relative DIR."""
from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# A throwaway target that prints what every recipe's environment gets from the Makefile.
SHOW = 'show-workspace-env: ; @echo "$$HF_DATASETS_CACHE|$$PREFECT_HOME"'


def exported_paths(*make_args: str) -> tuple[str, str]:
    """HF_DATASETS_CACHE and PREFECT_HOME as a recipe run by `make` sees them."""
    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_HOME", "HF_DATASETS_CACHE", "WORKSPACE")}
    out = subprocess.run(
        ["make", "--no-print-directory", "-C", str(REPO), "--eval", SHOW, "show-workspace-env", *make_args],
        capture_output=True, text=True, check=True, env=env,
    ).stdout.strip()
    cache, prefect = out.split("|")
    return cache, prefect


@pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")
@pytest.mark.parametrize(
    "args, workspace",
    [(("WORKSPACE=/data/my_ws",), Path("/data/my_ws")),
     (("WORKSPACE=runs/ws1",), REPO / "runs" / "ws1"),
     ((), REPO / "workspace")],
)
def test_workspace_paths_are_absolute_and_under_the_workspace(args, workspace):
    cache, prefect = exported_paths(*args)
    assert (cache, prefect) == (f"{workspace}/.cache/hf-datasets", f"{workspace}/.prefect")


@pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")
def test_demo_runs_the_default_pipeline_then_the_audit_in_the_workspace():
    env = {k: v for k, v in os.environ.items() if k != "WORKSPACE"}
    # -o: the venv counts as installed, so the dry run lists the demo's own commands only
    out = subprocess.run(["make", "--no-print-directory", "-C", str(REPO), "-n", "-o", ".venv/.installed", "demo",
                          "WORKSPACE=/data/ws"], capture_output=True, text=True, check=True, env=env).stdout
    out = out.splitlines()
    pipeline = [i for i, line in enumerate(out) if "-m flows.pipeline --preset default --workspace /data/ws" in line]
    audit = [i for i, line in enumerate(out) if line.endswith("actvla --workspace /data/ws audit")]
    assert len(pipeline) == len(audit) == 1 and pipeline[0] < audit[0]
