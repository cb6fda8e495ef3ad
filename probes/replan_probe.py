"""In-distribution success of one checkpoint when it re-plans every N actions (notebook/results.md §4).

    .venv/bin/python probes/replan_probe.py WORKSPACE CHECKPOINT_DIR WORKERS N [N ...]

Arm (a)'s protocol of the former bench/headline.py (the covered libero_goal and libero_spatial tasks,
1 seed × 5 episodes), with `EvalPreset.n_execute = N`; rows land in the manifest as
`headline-5@execute<N>`.
"""
from __future__ import annotations

import sys
from pathlib import Path

from actvla.evaluation import evaluate
from actvla.headline.run import covered_tasks
from schemas.evaluation import EvalPreset

BASE_SUITES = ("libero_goal", "libero_spatial")


def main(argv: list[str]) -> None:
    ws, ckpt, workers = Path(argv[0]), Path(argv[1]), int(argv[2])
    tasks = [t for s in BASE_SUITES for t in covered_tasks(ws, s)]
    for n in map(int, argv[3:]):
        preset = EvalPreset(name="headline-5", seeds=1, episodes=5, videos_per_suite=1, n_execute=n)
        report = evaluate(ws, ckpt, list(BASE_SUITES), tasks, preset, workers=workers)
        print(f"n_execute={n}:", [(r.suite, r.successes, r.episodes) for r in report.suites], flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
