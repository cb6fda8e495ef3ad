"""Rollout videos rendered by replaying blind trajectories with the agentview camera.

Evaluation itself never renders; a handful of episodes per suite are re-simulated with
cameras on (bitwise the same run, see actvla.sim.rollout.Replay) and encoded as H.264 MP4
through PyAV. Frames are flipped upright (robosuite renders in OpenGL row order).
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

import av
import numpy as np

from actvla.sim.env import LiberoEnv
from actvla.sim.rollout import Replay
from schemas.episode import Trajectory
from schemas.recording import FPS
from schemas.suite import TaskSpec

CAMERA_KEY = "agentview_image"
FFMPEG_LOG = logging.getLogger("ffmpeg")


def pick_for_videos(episodes: list[tuple[TaskSpec, Trajectory]], count: int) -> list[tuple[TaskSpec, Trajectory]]:
    """Up to `count` replayable episodes, alternating successes and failures so both kinds are seen."""
    wins = [(task, t) for task, t in episodes if t.success and t.init_state.size]
    losses = [(task, t) for task, t in episodes if not t.success and t.init_state.size]
    picked: list[tuple[TaskSpec, Trajectory]] = []
    while len(picked) < count and (wins or losses):
        for pool in (wins, losses):
            if pool and len(picked) < count:
                picked.append(pool.pop(0))
    return picked


def render_video(task: TaskSpec, traj: Trajectory, path: Path, *, image_size: int = 256) -> tuple[Path, str]:
    """Replay `traj` with cameras and write an MP4; returns (path, '' or why the replay differed)."""
    frames, problem = replay_frames(task, traj, image_size=image_size)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return write_mp4(frames, path), problem


def replay_frames(task: TaskSpec, traj: Trajectory, *, image_size: int = 256) -> tuple[list[np.ndarray], str]:
    """The upright agentview frames of `traj` replayed with cameras (its start, then after every action), and ''
    or why the replay differed from the rollout."""
    frames: list[np.ndarray] = []
    with LiberoEnv(task, render=True, image_size=image_size) as env:
        run = Replay(env, traj)
        for obs, _action in run:
            frames.append(np.ascontiguousarray(obs[CAMERA_KEY][::-1]))
        final = env.observe()
        frames.append(np.ascontiguousarray(final[CAMERA_KEY][::-1]))
        check = run.check
    return frames, "" if check.ok else check.reason


def write_mp4(frames: list[np.ndarray], path: Path, fps: int = FPS) -> Path:
    """Encode (H, W, 3) uint8 frames; written to a temporary name and renamed into place."""
    if not frames:
        raise ValueError(f"no frames to write to {path}")
    tmp = path.with_name(f".{path.stem}.tmp.mp4")
    height, width = frames[0].shape[:2]
    # FFmpeg's messages (libx264's encoder statistics, ~20 lines a video) become records of the "ffmpeg" logger,
    # not stderr lines: lerobot's encoder restores FFmpeg's printing callback after each recording
    level, logs = av.logging.get_level(), []
    av.logging.set_level(av.logging.INFO)
    try:
        with av.logging.Capture(local=False) as logs:
            _encode(frames, tmp, fps, width, height)
    finally:
        av.logging.set_level(level)
        for lib_level, name, message in logs:
            FFMPEG_LOG.log(av.logging.adapt_level(lib_level), "[%s] %s", name, message.strip())
    os.replace(tmp, path)
    return path


def _encode(frames: list[np.ndarray], tmp: Path, fps: int, width: int, height: int) -> None:
    with av.open(str(tmp), mode="w") as container:
        stream = container.add_stream("h264", rate=fps)
        stream.width, stream.height, stream.pix_fmt = width, height, "yuv420p"
        for frame in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
