"""Evaluation throughput against bare stepping, in one run: env steps/s of full-budget blind episodes.

Three configurations on the same workers: evaluation one env at a time (`--envs-per-worker 1`), in
lockstep batches (`--envs-per-worker 8`, one batched policy forward per query), and bare stepping:
the lockstep evaluation's own episodes re-run blind from their recorded actions (reset, the same
actions, no policy), so the physics is the same and the ratio is what the evaluation loop costs
above it. The checkpoint has the default preset's architecture trained for a few steps, so its
forward costs what the headline's does; it fails every episode, so each runs the whole libero_goal
budget (300 steps), the worst case. Throughput includes worker start-up (spawn, checkpoint load,
env builds), as a user's run pays it; a replay-rendered video is timed separately.

    .venv/bin/python bench/bench_evaluation.py [--episodes 16] [--workers 2] [--checkpoint DIR]
"""
from __future__ import annotations

import argparse
import multiprocessing
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from actvla.evaluation import evaluate  # noqa: E402
from bench.results import record_metrics  # noqa: E402
from schemas.evaluation import EvalPreset  # noqa: E402

TASK = "put the cream cheese in the bowl"
BUDGET = 300
LOCKSTEP = 8


def checkpoint_of_default_size(workspace: Path) -> Path:
    """The default recipe's model, trained 20 steps on one scripted demonstration."""
    from actvla.originals import run_originals
    from actvla.policy.train import train
    from actvla.workspace import dataset_root
    from schemas.config import OriginalsConfig
    from schemas.policy import get_preset, with_overrides
    from schemas.recording import STATE_ONLY

    run_originals(OriginalsConfig(workspace=workspace, suite="libero_goal", tasks=(TASK,), episodes=1,
                                  recording=STATE_ONLY), progress=False)
    recipe = with_overrides(get_preset("default"), ["steps=20", "warmup_steps=1"])
    return Path(train(workspace, [dataset_root(workspace, "libero_goal", "scripted")], recipe, progress=False).path)


def bare_steps(paths: list[Path]) -> int:
    """Re-run evaluated episodes blind from their staged trajectories (start state + actions); returns steps."""
    from actvla.sim.env import LiberoEnv
    from actvla.sim.suites import load_suite
    from actvla.trajectories import load_trajectory

    steps = 0
    with LiberoEnv(load_suite("libero_goal").task(TASK)) as env:
        for path in paths:
            traj = load_trajectory(path)[1]
            env.reset(traj.seed, traj.init_state)
            for action in traj.actions:
                env.step(action)
            steps += traj.steps
    return steps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=16)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--checkpoint", type=Path)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        ws = Path(tmp)
        checkpoint = args.checkpoint or checkpoint_of_default_size(ws)
        rates, runs = {}, {}
        for envs in (1, LOCKSTEP):
            preset = EvalPreset(name=f"bench-e{envs}", seeds=1, episodes=args.episodes, videos_per_suite=0,
                                step_budget=BUDGET)
            start = time.perf_counter()
            runs[envs] = evaluate(ws, checkpoint, ["libero_goal"], [TASK], preset, workers=args.workers,
                                  progress=False, envs_per_worker=envs)
            wall = time.perf_counter() - start
            rates[envs] = sum(e.steps for r in runs[envs].evaluations for e in r.episode_results) / wall
        paths = sorted((runs[LOCKSTEP].run_dir / "trajectories").glob("*.npz"))
        start = time.perf_counter()
        with ProcessPoolExecutor(args.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            steps = sum(pool.map(bare_steps, [paths[i::args.workers] for i in range(args.workers)]))
        bare = steps / (time.perf_counter() - start)
        metrics = {f"bare_env_steps_per_s_{args.workers}w": (round(bare, 1), "steps/s")}
        for envs, rate in rates.items():
            metrics[f"eval_env_steps_per_s_{args.workers}w_{envs}env"] = (round(rate, 1), "steps/s")
            metrics[f"eval_vs_bare_{args.workers}w_{envs}env"] = (round(rate / bare, 2), "ratio")
        total = steps
        start = time.perf_counter()
        video = evaluate(ws, checkpoint, ["libero_goal"], [TASK],
                         EvalPreset(name="bench-video", seeds=1, episodes=1, videos_per_suite=1), workers=1,
                         progress=False)
        metrics["eval_one_episode_plus_video_s"] = (round(time.perf_counter() - start, 1), "s")
        frames = video.evaluations[0].episode_results[0].steps + 1
        print(metrics, f"({total} steps per config; video {frames} frames)")
        record_metrics(metrics, notes=f"libero_goal '{TASK}', default-size checkpoint (20 steps), {args.episodes} "
                                      f"full-budget episodes per config, bare stepping and both evaluations in one run")


if __name__ == "__main__":
    main()
