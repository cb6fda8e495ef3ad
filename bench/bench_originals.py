"""Demos per minute end to end: the originals stage (scripted rollout, replay with cameras,
encoding, manifest), before and after the throughput work, on the same attempts in one run.

"Before" is the stock robosuite renderer; "after" the default fast render profile; both with
agentview + wrist at 128². A state-only run (frames staged with the rollout, no replay) is
the CPU experiments' path. Each configuration records the same `--episodes` attempts of one
libero_goal task into its own fresh workspace; configurations alternate over `--repeats`,
and the medians are recorded: demos_per_min_end_to_end_{stock,fast,state_only}.

    .venv/bin/python bench/bench_originals.py [--episodes 3] [--repeats 1]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run as a script: `bench` is not installed

from actvla.originals import run_originals  # noqa: E402
from bench.results import record_metrics  # noqa: E402
from schemas.config import OriginalsConfig  # noqa: E402
from schemas.recording import RecordingConfig  # noqa: E402

CONFIGS = {
    "stock": RecordingConfig(render_profile="stock"),
    "fast": RecordingConfig(),
    "state_only": RecordingConfig(cameras=()),
}


def demos_per_min(task: str, episodes: int, recording: RecordingConfig) -> float:
    with tempfile.TemporaryDirectory(prefix="bench-originals-") as tmp:
        cfg = OriginalsConfig(workspace=Path(tmp), suite="libero_goal", tasks=(task,), episodes=episodes,
                              recording=recording)
        t0 = time.perf_counter()
        report = run_originals(cfg, progress=False)
        wall = time.perf_counter() - t0
    accepted = sum(t.accepted for t in report.tasks)
    if accepted == 0:
        raise SystemExit(f"no accepted demo of {task!r}; pick a task the demonstrator covers")
    return 60.0 * accepted / wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="put the bowl on the plate")
    parser.add_argument("--episodes", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=1)
    args = parser.parse_args()
    rates: dict[str, list[float]] = {name: [] for name in CONFIGS}
    for rep in range(args.repeats):
        order = list(CONFIGS) if rep % 2 == 0 else list(reversed(CONFIGS))
        for name in order:
            rates[name].append(demos_per_min(args.task, args.episodes, CONFIGS[name]))
            print(f"repeat {rep + 1}: {name} {rates[name][-1]:.2f} demos/min", flush=True)
    med = {name: statistics.median(v) for name, v in rates.items()}
    setting = (f"libero_goal '{args.task}', {args.episodes} demos per configuration x {args.repeats} repeats, "
               "fresh workspace each (env builds and render-model cache load included), 2 shared cores")
    record_metrics(
        {
            "demos_per_min_end_to_end_stock": (round(med["stock"], 2), "demos/min, originals stage, 2 cameras, stock renderer"),
            "demos_per_min_end_to_end_fast": (round(med["fast"], 2), "demos/min, originals stage, 2 cameras, fast render profile"),
            "demos_per_min_end_to_end_state_only": (round(med["state_only"], 2), "demos/min, originals stage, state-only"),
            "end_to_end_speedup_fast_vs_stock": (round(med["fast"] / med["stock"], 2), "x, same attempts, same run"),
        },
        notes=setting,
    )
    print({k: round(v, 2) for k, v in med.items()}, f"fast/stock {med['fast'] / med['stock']:.2f}x")


if __name__ == "__main__":
    main()
