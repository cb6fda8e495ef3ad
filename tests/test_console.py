"""Quiet, visible progress (issue 46): an entry point's console holds its progress bars, summary lines, warnings
and errors; library noise (FFmpeg's encoder statistics, LIBERO's prints, Python warnings of libraries, Prefect's
engine lines) goes to <workspace>/logs/<command>.log, and --verbose brings it back to the console."""
from __future__ import annotations

import logging
import os
import signal
import subprocess
import sys
import time
import types
import warnings
from pathlib import Path

import av
import numpy as np
import pytest

from actvla import console as con
from actvla.evaluation.videos import write_mp4
from actvla.process_pool import spawn_pool

ROOT = Path(__file__).resolve().parents[1]
LIBERO_INFO = "[info] Applying task order index 0"


def _noisy_module() -> types.ModuleType:
    """A module that prints as LIBERO's benchmark module does."""
    module = types.ModuleType("noisy")
    exec("def announce():\n    print('[info] Applying task order index 0 for benchmark x')\n"
         "def complain():\n    print('[warning] No tasks found for benchmark: x')\n", module.__dict__)
    return con.route_prints(module, "libero")


def _log(workspace: Path, command: str) -> str:
    return con.log_path(workspace, command).read_text()


def test_library_noise_goes_to_the_log_file_and_real_warnings_to_the_console(tmp_path, capfd):
    noisy = _noisy_module()
    with con.console(tmp_path, "stage") as kept:
        assert con.progress_bars()
        noisy.announce()
        warnings.warn("No artists with labels found to put in legend", UserWarning)
        logging.getLogger("prefect.task_runs").info("Finished in state Completed()")
        logging.getLogger("prefect.task_runs").info("compose: %d valid", 3)
        logging.getLogger("actvla.recording.writer").warning("rolling back unfinished episodes %s", ["e1"])
        noisy.complain()
    out, err = capfd.readouterr()
    assert "Applying task order" not in out + err and "legend" not in err and "Finished in state" not in err
    assert "compose: 3 valid" in err  # a stage's summary line
    assert "warning: rolling back unfinished episodes ['e1']" in err  # a real problem stays visible
    assert "No tasks found" in err  # and so do LIBERO's own warnings
    log = _log(tmp_path, "stage")
    for line in (LIBERO_INFO, "No artists with labels", "Finished in state Completed()", "compose: 3 valid",
                 "rolling back unfinished episodes"):
        assert line in log
    assert kept.diverted >= 3  # the three noise records (a process where Prefect set up its logging adds its own)
    assert "library log lines in" in err  # where to look
    assert not con.progress_bars() and con.LOG_FILE_ENV not in os.environ  # undone


def test_verbose_shows_the_noise_on_the_console_too(tmp_path, capfd):
    noisy = _noisy_module()
    with con.console(tmp_path, "stage", verbose=True):
        noisy.announce()
        warnings.warn("No artists with labels found to put in legend", UserWarning)
    err = capfd.readouterr().err
    assert LIBERO_INFO in err and "No artists with labels" in err
    assert LIBERO_INFO in _log(tmp_path, "stage")


def test_a_quiet_command_writes_no_log_file(tmp_path):
    with con.console(tmp_path / "ws", "audit"):
        pass
    assert not (tmp_path / "ws").exists()


def test_encoder_statistics_go_to_the_log_file(tmp_path, capfd):
    """lerobot's recording leaves FFmpeg's printing callback installed; libx264 then printed ~20 lines a video."""
    av.logging.restore_default_callback()
    frames = [np.full((32, 32, 3), i * 20, np.uint8) for i in range(10)]
    with con.console(tmp_path, "evaluate"):
        write_mp4(frames, tmp_path / "a.mp4")
    out, err = capfd.readouterr()
    assert "libx264" not in out + err
    assert "[libx264]" in _log(tmp_path, "evaluate") and (tmp_path / "a.mp4").stat().st_size > 0
    with con.console(tmp_path, "evaluate", verbose=True):
        write_mp4(frames, tmp_path / "b.mp4")
    assert "[libx264]" in capfd.readouterr().err


def _worker_prints() -> str:
    _noisy_module().announce()
    return os.environ.get(con.LOG_FILE_ENV, "")


@pytest.mark.timeout(300)
def test_worker_processes_log_to_the_entry_points_file(tmp_path, capfd):
    with con.console(tmp_path, "synthesize"):
        with spawn_pool(1) as pool:
            assert pool.submit(_worker_prints).result() == str(con.log_path(tmp_path, "synthesize").resolve())
    assert "Applying task order" not in capfd.readouterr().err
    assert LIBERO_INFO in _log(tmp_path, "synthesize")


def _actvla(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    env.pop(con.VERBOSE_ENV, None)
    return subprocess.run([sys.executable, "-m", "actvla.cli", *args], capture_output=True, text=True, timeout=600,
                          env=env, cwd=ROOT)


@pytest.mark.timeout(900)
def test_a_stage_prints_its_progress_and_summary_not_the_library_noise(tmp_path):
    ws = str(tmp_path / "ws")
    run = _actvla("--workspace", ws, "compose", "--suite", "libero_goal")
    assert run.returncode == 0, run.stderr
    console_text = run.stdout + run.stderr
    assert "validate compositions" in run.stderr  # its progress bar
    assert "6 valid" in run.stdout  # its summary
    assert "Applying task order" not in console_text and "[info]" not in console_text
    assert LIBERO_INFO in (Path(ws) / "logs" / "compose.log").read_text()
    verbose = _actvla("--workspace", ws, "--verbose", "compose", "--suite", "libero_goal")
    assert verbose.returncode == 0, verbose.stderr
    assert LIBERO_INFO in verbose.stdout + verbose.stderr


def test_a_failed_command_on_a_new_workspace_leaves_no_workspace(tmp_path, monkeypatch):
    import actvla.cli as cli

    def fails(args):
        logging.getLogger("libero").info("[info] a record: the log file exists now")
        raise ValueError("refused")

    monkeypatch.setattr(cli, "_dispatch", fails)
    ws = tmp_path / "new"
    assert cli.main(["--workspace", str(ws), "audit"]) == 2
    assert not ws.exists()


def test_prefects_console_handler_made_before_stderr_was_redirected_gets_the_consoles_view(tmp_path, capfd):
    """Prefect's console handler holds the stream sys.stderr was when Prefect set up its logging (in a test run: an
    earlier test's capture); it is the console all the same, and the summary still reaches this stderr."""
    import io

    from prefect.logging.handlers import PrefectConsoleHandler

    earlier = io.StringIO()
    handler = PrefectConsoleHandler(stream=earlier)
    root = logging.getLogger()
    root.addHandler(handler)
    try:
        with con.console(tmp_path, "stage"):
            _noisy_module().announce()
            logging.getLogger("prefect.task_runs").info("compose: %d valid", 3)
    finally:
        root.removeHandler(handler)
    _, err = capfd.readouterr()
    assert "Applying task order" not in earlier.getvalue() + err
    assert "compose: 3 valid" in err and LIBERO_INFO in _log(tmp_path, "stage")


@pytest.mark.timeout(600)
def test_ctrl_c_ends_a_stage_with_a_sentence_and_the_rerun_goes_on(tmp_path):
    ws = tmp_path / "ws"
    argv = [sys.executable, "-m", "actvla.cli", "--workspace", str(ws), "originals", "--suite", "libero_goal",
            "--task", "put the bowl on the plate", "--no-cameras"]
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    # a background job may inherit SIGINT ignored; a user's terminal delivers it
    proc = subprocess.Popen([*argv, "--episodes", "3"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=env, cwd=ROOT, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    log = con.log_path(ws, "originals")
    deadline = time.monotonic() + 300
    while not log.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(3)  # inside the stage: building the scene or recording
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130, err
    assert "actvla originals: interrupted" in err and "Traceback" not in err
    rerun = subprocess.run([*argv, "--episodes", "1"], capture_output=True, text=True, env=env, cwd=ROOT, timeout=500)
    assert rerun.returncode == 0, rerun.stderr
