"""LeRobot's default video decoder loads here: torchcodec, on the FFmpeg libraries the Makefile installs.

Without them LeRobot printed a 19-line torchcodec traceback at every import and fell back to PyAV."""
from __future__ import annotations

from lerobot.utils.import_utils import get_safe_default_video_backend


def test_lerobot_decodes_video_with_torchcodec(caplog):
    assert get_safe_default_video_backend() == "torchcodec"
    assert "cannot be loaded" not in caplog.text
