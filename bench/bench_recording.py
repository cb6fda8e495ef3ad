"""Recording throughput and size: record_frames_per_s, record_bytes_per_frame, state-only s/episode.

Frames come from one real rendered LIBERO episode (libero_goal, both cameras, 128²) and are
then written through EpisodeWriter several times, so the numbers are the recording path
alone (journal, lerobot encode + parquet, files closed, manifest row), not the rendering.
Both storages are measured; video is the default because it wins on both counts.

State-only: scripted libero_spatial demos are staged once (FrameCapture keeps their frames),
then `record_staged` records the same staged files end to end both ways, alternating, in fresh
workspaces: from the staged frames (the default now) and by replaying each trajectory (the
old path, still used for rollouts staged without frames): record_state_only_s_per_episode vs
record_state_only_s_per_episode_replay; the writer alone (journal, lerobot save_episode,
files closed, manifest row) is record_state_only_writer_s_per_episode.

    .venv/bin/python bench/bench_recording.py [--episodes 8] [--steps 60] [--state-demos 8] [--only state]
"""
from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run as a script: `bench` is not installed

from actvla.manifest.db import open_manifest
from actvla.manifest.episodes import code_version
from actvla.recording.features import frame_from_obs, suite_instances
from actvla.recording.writer import EpisodeWriter
from actvla.sim.env import LiberoEnv
from actvla.sim.suites import load_init_states, load_suite
from bench.results import record_metrics
from schemas.episode import EpisodeAttempt
from schemas.recording import RecordingConfig


def rendered_frames(steps: int, config: RecordingConfig) -> tuple[list[dict], tuple[str, ...], str]:
    suite = load_suite("libero_goal")
    task = suite.tasks[0]
    names = suite_instances(suite)
    rng = np.random.default_rng(0)
    frames = []
    with LiberoEnv(task, render=True, image_size=config.image_size) as env:
        obs, _ = env.reset(0, load_init_states(task)[0])
        for _ in range(steps):
            action = np.concatenate([rng.uniform(-0.5, 0.5, 6), [rng.choice([-1.0, 1.0])]])
            frames.append(frame_from_obs(env, obs, action, task.instruction, names, config))
            obs = env.step(action).obs
    return frames, names, task.instruction


def measure(config: RecordingConfig, frames, names, instruction, episodes: int) -> tuple[float, float, list[float]]:
    with tempfile.TemporaryDirectory() as tmp:
        ws = Path(tmp)
        per_episode = []
        with open_manifest(ws) as m, EpisodeWriter(ws, "libero_goal", "scripted", names, m, config) as w:
            for k in range(episodes + 1):  # episode 0 warms up PyAV / the encoder once per process
                attempt = EpisodeAttempt(
                    episode_uid=f"bench-{k}", suite="libero_goal", task=instruction, origin="scripted", seed=k,
                    init_state_id=0, success=True, steps=len(frames), step_budget=300, verdict="accepted",
                    code_version=code_version(), run_id="bench",
                )
                t0 = time.perf_counter()
                w.write_episode(attempt, iter(frames))
                if k:
                    per_episode.append(time.perf_counter() - t0)
            size = sum(p.stat().st_size for p in w.root.rglob("*") if p.is_file())
    n = episodes * len(frames)
    return n / sum(per_episode), size / (n + len(frames)), per_episode


def state_only(demos: int, repeats: int = 2) -> dict[str, float]:
    """Seconds per accepted episode of `record_staged`, staged frames vs replay, same staged files."""
    from actvla.originals import ORIGIN, stage_demonstrations, staging_dir
    from actvla.recording.staged import record_staged
    from actvla.trajectories import load_trajectory, save_trajectory, staged
    from schemas.config import OriginalsConfig

    config = RecordingConfig(cameras=())
    suite = load_suite("libero_spatial")
    tasks = suite.tasks[:2]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        cfg = OriginalsConfig(workspace=tmp / "staged", suite="libero_spatial", episodes=max(1, demos // len(tasks)),
                              recording=config)
        for task in tasks:
            stage_demonstrations(cfg, task, [], progress=False)
        source = staging_dir(cfg.workspace, suite.name)
        without = tmp / "without_frames"  # the same trajectories as staged before frames were kept
        for path in staged(source):
            uid, traj, extra = load_trajectory(path)
            save_trajectory(without, uid, traj, extra)

        def run(src: Path, label: str) -> float:
            ws = tmp / label
            shutil.rmtree(ws, ignore_errors=True)
            shutil.copytree(src, staging_dir(ws, suite.name))
            t0 = time.perf_counter()
            rows = record_staged(ws, suite, ORIGIN, list(staged(staging_dir(ws, suite.name))), config, "bench",
                                 progress=False)
            return (time.perf_counter() - t0) / sum(r.verdict == "accepted" for r in rows)

        run(source, "warmup")  # imports, lerobot's first dataset, the manifest schema: once per process
        times = {"frames": [], "replay": []}
        for _ in range(repeats):
            times["replay"].append(run(without, "replay"))
            times["frames"].append(run(source, "frames"))
        steps = [load_trajectory(p)[1].steps for p in staged(source)]
        writer = _writer_only(config, steps)
    out = {k: statistics.median(v) for k, v in times.items()}
    out["writer"], out["demos"], out["mean_steps"] = writer, len(steps), statistics.mean(steps)
    print(f"state-only, {len(steps)} staged demos (mean {out['mean_steps']:.0f} steps): s/episode from staged frames "
          f"{times['frames']}, by replay {times['replay']}; ratio {out['replay'] / out['frames']:.1f}x; "
          f"writer alone {writer:.3f}")
    return out


def _writer_only(config: RecordingConfig, steps: list[int]) -> float:
    """EpisodeWriter.write_episode alone on synthetic state-only frames of the demos' lengths."""
    names = suite_instances(load_suite("libero_spatial"))
    rng = np.random.default_rng(0)

    def frames(n):
        for _ in range(n):
            yield {"observation.state": rng.random(8, np.float32), "observation.joint_pos": rng.random(7, np.float32),
                   "observation.objects": rng.random(7 * len(names), np.float32),
                   "action": rng.random(7, np.float32), "task": "t"}

    with tempfile.TemporaryDirectory() as tmp:
        ws = Path(tmp)
        with open_manifest(ws) as m, EpisodeWriter(ws, "libero_spatial", "scripted", names, m, config) as w:
            times = []
            for k, n in enumerate([steps[0], *steps]):
                attempt = EpisodeAttempt(
                    episode_uid=f"w-{k}", suite="libero_spatial", task="t", origin="scripted", seed=k,
                    init_state_id=0, success=True, steps=n, step_budget=300, verdict="accepted",
                    code_version=code_version(), run_id="bench",
                )
                t0 = time.perf_counter()
                w.write_episode(attempt, frames(n))
                times.append(time.perf_counter() - t0)
    return statistics.median(times[1:])  # the first creates the dataset


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--state-demos", type=int, default=8, help="staged libero_spatial demos for the state-only part")
    ap.add_argument("--only", choices=("all", "state"), default="all")
    args = ap.parse_args()
    so = state_only(args.state_demos)
    record_metrics(
        {"record_state_only_s_per_episode": (round(so["frames"], 3), "s/episode"),
         "record_state_only_s_per_episode_replay": (round(so["replay"], 3), "s/episode"),
         "record_state_only_writer_s_per_episode": (round(so["writer"], 3), "s/episode")},
        notes=(f"record_staged end to end on {so['demos']} staged scripted libero_spatial demos (mean "
               f"{so['mean_steps']:.0f} steps), medians of 2 alternating runs: from the rollout's staged frames vs "
               f"replaying each trajectory ({so['replay'] / so['frames']:.1f}x); writer alone = write_episode on "
               "synthetic frames of the same lengths. cProfile of write_episode (10 x 100 frames): lerobot save_episode "
               "~90%, ~75% in its embed_images (a per-row datasets.map, run without image features too); journal, "
               "fsyncs, parquet close/reopen and the DuckDB row ~8%, so per-episode transactions are not the cost"),
    )
    if args.only == "state":
        return
    video = RecordingConfig()
    frames, names, instruction = rendered_frames(args.steps, video)
    results = {}
    for label, config in (("video", video), ("image", RecordingConfig(storage="image"))):
        fps, bpf, per_episode = measure(config, frames, names, instruction, args.episodes)
        results[label] = (fps, bpf)
        print(f"{label}: {fps:.1f} frames/s, {bpf:.0f} bytes/frame; seconds per episode "
              + " ".join(f"{t:.2f}" for t in per_episode))
    notes = (f"libero_goal, agentview + wrist 128², {args.episodes} episodes x {args.steps} frames, one "
             f"transaction (journal, encode, close files, manifest row) per episode; PNG-in-parquet for comparison: "
             f"{results['image'][0]:.1f} frames/s, {results['image'][1]:.0f} bytes/frame")
    record_metrics(
        {"record_frames_per_s": (round(results["video"][0], 1), "frames/s"),
         "record_bytes_per_frame": (round(results["video"][1]), "bytes/frame")},
        notes=notes,
    )


if __name__ == "__main__":
    main()
