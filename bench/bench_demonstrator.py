"""Scripted demonstrator: success per task, episode length, throughput, and the physics ceiling.

    .venv/bin/python bench/bench_demonstrator.py --episodes 10            # every supported task
    .venv/bin/python bench/bench_demonstrator.py --episodes 3 --task "put the bowl on the plate"

Blind (render-free) rollouts over each task's first N shipped init states (seed = index).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from actvla.demonstrator import UnsupportedTaskError, collect, parse_goal  # noqa: E402
from actvla.sim.env import NOOP_ACTION, LiberoEnv  # noqa: E402
from actvla.sim.suites import BASE_SUITES, load_init_states, load_suite  # noqa: E402
from bench.results import record_metrics  # noqa: E402

SUBSTEPS = 25  # 500 Hz physics / 20 Hz control


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=10, help="init states per task (default 10)")
    ap.add_argument("--suite", action="append", help="suite(s) to run (default: libero_goal, libero_spatial)")
    ap.add_argument("--task", action="append", help="only these instructions (default: every supported task)")
    ap.add_argument("--no-record", action="store_true", help="print only; do not write docs/benchmarks.*")
    args = ap.parse_args()

    success, steps, unsupported = {}, {}, []
    rollout_s, episodes, accepted, all_actions = 0.0, 0, 0, []
    for suite_name in args.suite or BASE_SUITES:
        for task in load_suite(suite_name).tasks:
            if args.task and task.instruction not in args.task:
                continue
            with LiberoEnv(task) as env:
                try:
                    parse_goal(env.inner, task.instruction)
                except UnsupportedTaskError:
                    unsupported.append(task.instruction)
                    continue
                t0 = time.perf_counter()
                trajs = list(collect(task, args.episodes, env=env))
                rollout_s += time.perf_counter() - t0
            episodes += len(trajs)
            ok = [t for t in trajs if t.success]
            accepted += len(ok)
            success[task.instruction] = round(len(ok) / len(trajs), 3)
            steps[task.instruction] = round(float(np.mean([t.steps for t in ok])), 1) if ok else None
            all_actions += [t.actions for t in ok]
            failures = [(t.init_state_id, t.verdict.value, t.reason[:70]) for t in trajs if not t.success]
            print(f"{suite_name:15s} {task.instruction[:70]:70s} {len(ok)}/{len(trajs)} "
                  f"steps {steps[task.instruction]} {failures}", flush=True)

    if not episodes:
        raise SystemExit(f"no supported task selected (unsupported: {'; '.join(unsupported) or 'none'})")
    actions = np.concatenate(all_actions) if all_actions else np.zeros((0, 7))
    slow = float(np.mean(np.linalg.norm(actions[:, :3], axis=1) < 0.1)) if len(actions) else float("nan")
    env_rate, physics_rate = step_rates(load_suite("libero_goal").task("put the bowl on the plate"))
    metrics = {
        "scripted_success_rate": (success, f"fraction of {args.episodes} shipped init states"),
        "scripted_steps_per_episode": (steps, "mean env steps of accepted episodes, after 10 settle steps"),
        "scripted_success_rate_overall": (round(accepted / max(episodes, 1), 3), f"fraction of {episodes} episodes"),
        "scripted_demos_per_min": (round(accepted / (rollout_s / 60), 1), "accepted blind rollouts per minute, 1 process"),
        "scripted_slow_step_fraction": (round(slow, 3), "share of accepted-episode steps with |translation action| < 0.1"),
        # issue-6 stepping keys (env_steps_per_s_norender, physics_limit_...) belong to bench/bench_render.py
        "demonstrator_env_steps_per_s": (
            round(env_rate, 1), "LiberoEnv.step/s (stock step, no cameras), no-op actions, libero_goal, this bench's run"
        ),
        "demonstrator_physics_env_steps_per_s": (
            round(physics_rate, 1), f"raw free-running mujoco.mj_step loop / {SUBSTEPS} substeps, this bench's run"
        ),
    }
    for name, (value, unit) in metrics.items():
        print(f"{name}: {value} ({unit})")
    if unsupported:
        print("unsupported (no scripted demos):", "; ".join(unsupported))
    if not args.no_record:
        record_metrics(metrics, notes="unsupported tasks: " + "; ".join(unsupported) if unsupported else "")


def step_rates(task, n: int = 300) -> tuple[float, float]:
    """env.step/s without cameras, and the raw mj_step ceiling on the same model."""
    import mujoco

    with LiberoEnv(task) as env:
        init = load_init_states(task)
        env.reset(0, None if init is None else init[0])
        t0 = time.perf_counter()
        for _ in range(n):
            env.step(NOOP_ACTION)
        env_rate = n / (time.perf_counter() - t0)
        model = env.inner.sim.model._model
        data = mujoco.MjData(model)
        mujoco.mj_copyData(data, model, env.inner.sim.data._data)
        t0 = time.perf_counter()
        for _ in range(n * SUBSTEPS):
            mujoco.mj_step(model, data)
        physics_rate = n / (time.perf_counter() - t0)
    return env_rate, physics_rate


if __name__ == "__main__":
    main()
