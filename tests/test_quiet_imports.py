"""What the Makefile installs keeps library imports quiet: LeRobot's default video decoder (torchcodec) loads on
the FFmpeg libraries it installs, and robosuite finds its private macro file.

Without them every stage printed a 19-line torchcodec traceback (LeRobot then fell back to PyAV) and
robosuite's three-line macro-file nag."""
from __future__ import annotations

import subprocess
import sys

from lerobot.utils.import_utils import get_safe_default_video_backend


def test_lerobot_decodes_video_with_torchcodec(caplog):
    assert get_safe_default_video_backend() == "torchcodec"
    assert "cannot be loaded" not in caplog.text


def test_importing_the_simulator_and_lerobot_prints_nothing():
    code = "import actvla.sim.env, actvla.recording.writer, lerobot.datasets.lerobot_dataset"
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr
    assert run.stdout == "" and run.stderr == ""
