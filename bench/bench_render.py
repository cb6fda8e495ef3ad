"""Stock vs fast rendering and stepping on the same LIBERO episodes, in one run.

Rendering: both profiles replay the same actions from the same reset; the time spent in the
two camera observables is timed per step, and the images are compared pixel by pixel
(the states are checked bitwise equal first). Stepping: stock ``env.step`` without cameras and
``LiberoEnv.step``'s fast path (the same observations) back to back, ``LiberoEnv.step_blind``, and the raw ``mj_step`` loop (25 substeps per env step) replaying
the blind episode's controls — the same states, so the physics limit of that very episode —
plus a free-running ``mj_step`` loop for reference. Blind and raw-replay runs alternate
back to back (PAIRS pairs per repeat, after one recording run that also builds the stepper),
and the fraction is the median of the per-pair ratios; other rates are medians over repeats.
The machine is shared, so compare ratios. This script owns the issue-6 keys in
docs/benchmarks.json.

    .venv/bin/python bench/bench_render.py [--steps 20] [--repeats 3]
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from actvla.sim.env import CAMERAS, SETTLE_STEPS, LiberoEnv  # noqa: E402
from actvla.sim.suites import load_init_states, load_suite  # noqa: E402
from bench.results import DOCS, record_metrics  # noqa: E402

import mujoco  # noqa: E402

DEMO_STEPS = 120  # a typical scripted demonstration (115–160 steps) before success
PAIRS = 3  # back-to-back blind / raw-replay timings per repeat (the cores are shared: load comes and goes)


def wandering_actions(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    arm = np.clip(np.cumsum(rng.normal(0.0, 0.25, (n, 6)), axis=0) * 0.3, -1.0, 1.0)
    gripper = np.where((np.arange(n) // 40) % 2 == 0, -1.0, 1.0)[:, None]
    return np.concatenate([arm, gripper], axis=1)


def timed_cameras(env: LiberoEnv) -> list[float]:
    """Wrap the camera observables' sensors (robosuite's or ours) with a timer."""
    spent: list[float] = []
    for cam in CAMERAS:
        observable = env.inner._observables[f"{cam}_image"]
        inner_sensor = observable._sensor

        def timed(obs_cache, _sensor=inner_sensor):
            t0 = time.perf_counter()
            out = _sensor(obs_cache)
            spent.append(time.perf_counter() - t0)
            return out

        timed.__modality__ = inner_sensor.__modality__  # robosuite reads the modality off the sensor
        observable._sensor = timed
    return spent


def render_episode(task, init, actions, profile: str) -> dict:
    t0 = time.perf_counter()
    env = LiberoEnv(task, render=True, render_profile=profile)
    build_s = time.perf_counter() - t0
    try:
        spent = timed_cameras(env)
        obs, _ = env.reset(0, init)
        frames, render_ms, step_ms, states = [obs], [], [], []
        for a in actions:
            spent.clear()
            t0 = time.perf_counter()
            frames.append(env.step(a).obs)
            step_ms.append((time.perf_counter() - t0) * 1e3)
            render_ms.append(sum(spent) * 1e3)
            states.append(env.sim_state())
    finally:
        env.close()
    return {"build_s": build_s, "render_ms": render_ms, "step_ms": step_ms, "frames": frames, "states": np.array(states)}


def stepping_rates(task, init, actions) -> dict[str, float]:
    """Env steps/s on the same episode: stock env.step (no cameras), step_blind, and the raw
    mj_step loop replaying the blind run's per-substep controls (the same trajectory, checked
    bitwise) — the physics limit of this episode. Also a free-running mj_step loop from the same
    reset (the controller never acts), a cheaper trajectory: fewer solver iterations per step."""
    with LiberoEnv(task) as env:
        model, data = env.inner.sim.model._model, env.inner.sim.data._data
        substeps = int(env.inner.control_timestep / env.inner.model_timestep)
        observed_rates, stock_rates = [], []
        for pair in range(PAIRS):  # the stock step and step()'s fast path (same observations), back to back
            for stock in (True, False) if pair % 2 == 0 else (False, True):
                env.reset(0, init, stock=stock)
                t0 = time.perf_counter()
                for a in actions:
                    env.step(a, stock=stock)
                (stock_rates if stock else observed_rates).append(len(actions) / (time.perf_counter() - t0))
        ends: dict[str, np.ndarray] = {}
        ctrls, physics_share = recorded_controls(env, init, actions)
        blind_rates, physics_rates = [], []
        for pair in range(PAIRS):  # blind and raw replay back to back, so both see the same load
            for kind in ("blind", "physics") if pair % 2 == 0 else ("physics", "blind"):
                env.reset(0, init)
                t0 = time.perf_counter()
                if kind == "blind":
                    for a in actions:
                        env.step_blind(a)
                else:
                    for ctrl in ctrls:
                        data.ctrl[:] = ctrl
                        mujoco.mj_step(model, data)
                (blind_rates if kind == "blind" else physics_rates).append(len(actions) / (time.perf_counter() - t0))
                if pair == 0:
                    ends[kind] = env.sim_state()
        if not np.array_equal(ends["physics"], ends["blind"]):
            raise SystemExit("replaying the controls did not reproduce the blind episode; the physics limit is void")
        env.reset(0, init)
        t0 = time.perf_counter()
        for _ in range(len(actions) * substeps):
            mujoco.mj_step(model, data)
        free = len(actions) / (time.perf_counter() - t0)
    return {
        "stock": float(np.median(stock_rates)),
        "observed": float(np.median(observed_rates)),
        "observed_speedups": [o / s for o, s in zip(observed_rates, stock_rates)],  # per back-to-back pair
        "blind": float(np.median(blind_rates)),
        "physics": float(np.median(physics_rates)),
        "free": free,
        "physics_share": physics_share,
        "fractions": [b / p for b, p in zip(blind_rates, physics_rates)],  # per back-to-back pair
    }


def recorded_controls(env: LiberoEnv, init, actions) -> tuple[np.ndarray, float]:
    """The actuator controls in force at every physics substep of a blind episode, and the
    share of that episode's time spent inside mj_step1/mj_step2 (the physics proper)."""
    ctrls, step1, step2, inside = [], mujoco.mj_step1, mujoco.mj_step2, [0.0]

    def timed_step1(model, data):
        t0 = time.perf_counter()
        step1(model, data)
        inside[0] += time.perf_counter() - t0

    def recording_step2(model, data):
        ctrls.append(data.ctrl.copy())
        t0 = time.perf_counter()
        step2(model, data)
        inside[0] += time.perf_counter() - t0

    env.reset(0, init)
    mujoco.mj_step1, mujoco.mj_step2 = timed_step1, recording_step2
    try:
        t0 = time.perf_counter()
        for a in actions:
            env.step_blind(a)
        total = time.perf_counter() - t0
    finally:
        mujoco.mj_step1, mujoco.mj_step2 = step1, step2
    return np.array(ctrls), inside[0] / total


def side_by_side(stock_frames, fast_frames, path: Path) -> None:
    """Rows: first and last frame; columns: stock/fast agentview, stock/fast wrist (upright, 2×)."""
    from PIL import Image, ImageDraw

    rows = []
    for i in (0, len(stock_frames) - 1):
        tiles = []
        for cam in CAMERAS:
            tiles += [stock_frames[i][f"{cam}_image"][::-1], fast_frames[i][f"{cam}_image"][::-1]]
        rows.append(np.concatenate(tiles, axis=1))
    grid = np.concatenate(rows, axis=0)
    img = Image.fromarray(grid).resize((grid.shape[1] * 2, grid.shape[0] * 2), Image.NEAREST)
    draw = ImageDraw.Draw(img)
    for k, label in enumerate(("stock agentview", "fast agentview", "stock wrist", "fast wrist")):
        draw.text((k * 256 + 6, 4), label, fill=(255, 255, 0))
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.png")
    img.save(tmp)
    os.replace(tmp, path)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="libero_goal")
    parser.add_argument("--task", default="put the bowl on the plate")
    parser.add_argument("--steps", type=int, default=20, help="steps per rendered episode")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--png", type=Path, default=DOCS / "img" / "render_fast_vs_stock.png")
    args = parser.parse_args()

    task = load_suite(args.suite).task(args.task)
    init = load_init_states(task)[0]
    actions = wandering_actions(args.steps, seed=0)
    runs: dict[str, list[dict]] = {"stock": [], "fast": []}
    rates: list[dict[str, float]] = []
    for rep in range(args.repeats):
        for profile in ("stock", "fast") if rep % 2 == 0 else ("fast", "stock"):
            runs[profile].append(render_episode(task, init, actions, profile))
        rates.append(stepping_rates(task, init, wandering_actions(200, seed=1)))
        print(f"repeat {rep + 1}/{args.repeats} done", flush=True)

    stock, fast = runs["stock"][0], runs["fast"][0]
    if not np.array_equal(stock["states"], fast["states"]):
        raise SystemExit("fast rendering changed the simulated states; the comparison is void")
    mae = float(
        np.mean(
            [
                np.abs(f[f"{cam}_image"].astype(np.float64) - s[f"{cam}_image"]).mean()
                for s, f in zip(stock["frames"], fast["frames"])
                for cam in CAMERAS
            ]
        )
    )
    side_by_side(stock["frames"], fast["frames"], args.png)

    def median_of(profile: str, key: str) -> float:
        return float(np.median([v for run in runs[profile] for v in run[key]]))

    render_fast, render_stock = median_of("fast", "render_ms"), median_of("stock", "render_ms")
    step_fast, step_stock = median_of("fast", "step_ms"), median_of("stock", "step_ms")
    rate = {k: float(np.median([r[k] for r in rates])) for k in rates[0] if k not in ("fractions", "observed_speedups")}
    observed_speedup = float(np.median([s for r in rates for s in r["observed_speedups"]]))
    fraction = float(np.median([f for r in rates for f in r["fractions"]]))  # ratio per back-to-back pair, then median
    fraction_free = float(np.median([r["blind"] / r["free"] for r in rates]))
    demo_steps = SETTLE_STEPS + DEMO_STEPS
    build = {p: np.median([r["build_s"] for r in runs[p]]) for p in runs}
    notes = (
        f"{args.suite} '{args.task}', 2 cameras at 128x128, {args.steps} rendered steps x {args.repeats} repeats; "
        f"env build s: stock {build['stock']:.1f}, fast {build['fast']:.1f}; side-by-side image docs/img/{args.png.name}. "
        "Fast frame: ~80% llvmpipe vertex/setup work on the calling thread; defaults 5 mm cells / 600 faces per mesh, "
        "no skybox, 12x6 primitives, per-camera frustum culling (see actvla/sim/render.py)"
    )
    step_notes = (
        f"{args.suite} '{args.task}', 200 unrendered wandering steps x {args.repeats} repeats; inside a blind step "
        f"{rate['physics_share']:.0%} of the time is mj_step1/mj_step2; the rest is robosuite's OSC per substep "
        "(robosuite's numba kernels ~19 us, gathers/BLAS/fused glue ~9 us per substep) and its set_goal (~21 us per step); "
        f"fraction = median of {PAIRS} back-to-back blind/replay pairs per repeat; see actvla/sim/fast_step.py"
    )
    record_metrics(
        {
            "render_ms_per_step": (round(render_fast, 2), "ms per env step, both cameras, fast profile (default)"),
            "render_ms_per_step_stock": (round(render_stock, 2), "ms per env step, both cameras, stock robosuite renderer"),
            "render_speedup": (round(render_stock / render_fast, 2), "x (stock / fast render time, same run)"),
            "render_image_mae": (round(mae, 2), "mean |fast - stock| per pixel and channel, 0-255 scale"),
            "demos_per_min_sim_render_stock": (
                round(60e3 / (demo_steps * step_stock), 2),
                f"demos/min, simulation + 2 cameras only, {demo_steps}-step demo, stock",
            ),
            "demos_per_min_sim_render_fast": (
                round(60e3 / (demo_steps * step_fast), 2),
                f"demos/min, simulation + 2 cameras only, {demo_steps}-step demo, fast",
            ),
        },
        notes=notes,
    )
    record_metrics(
        {
            "env_steps_per_s_norender": (round(rate["blind"], 1), "env steps/s, step_blind (no cameras, no observables)"),
            "env_steps_per_s_norender_stock": (round(rate["stock"], 1), "env steps/s, stock env.step without cameras"),
            "env_steps_per_s_norender_observed": (
                round(rate["observed"], 1),
                "env steps/s, LiberoEnv.step's fast path without cameras (the stock step's observations, bit for bit)",
            ),
            "observed_step_speedup_over_stock": (
                round(observed_speedup, 2),
                "x, LiberoEnv.step fast path / stock env.step, median of back-to-back pairs",
            ),
            "physics_limit_env_steps_per_s": (
                round(rate["physics"], 1),
                "env steps/s, raw mj_step loop (25 substeps each) replaying the blind episode's controls (same states)",
            ),
            "physics_free_run_env_steps_per_s": (
                round(rate["free"], 1),
                "env steps/s, raw mj_step loop from the same reset without control (a cheaper trajectory)",
            ),
            "norender_fraction_of_physics_limit": (round(fraction, 3), "step_blind rate / same-episode raw physics rate"),
            "norender_fraction_of_free_run_physics": (round(fraction_free, 3), "step_blind rate / free-running raw physics rate"),
        },
        notes=step_notes,
    )
    print(
        f"render ms/step: fast {render_fast:.1f}  stock {render_stock:.1f}  ({render_stock / render_fast:.1f}x), MAE {mae:.2f}\n"
        f"steps/s without cameras: blind {rate['blind']:.0f}  observed {rate['observed']:.0f} ({observed_speedup:.2f}x stock)  "
        f"stock {rate['stock']:.0f}  physics limit {rate['physics']:.0f} "
        f"({fraction:.2f} of it; free-running physics {rate['free']:.0f}, {fraction_free:.2f} of it)\n"
        f"step ms with cameras: fast {step_fast:.1f}  stock {step_stock:.1f}"
    )


if __name__ == "__main__":
    main()
