"""notebook/results-policy.json: the policy issue's numbers, read from a workspace's evaluations.

Per checkpoint and preset (the plain policy, no steering): success per suite and per task, and
whether the in-distribution target holds (every evaluated libero_goal / libero_spatial task at
>= 90%). The headline's docs/results.json is the act-headline flow's own output; this file sits
beside it so that neither overwrites the other.

    .venv/bin/python probes/policy_results.py WORKSPACE:CHECKPOINT_ID:PRESET [...] \
        --evaluated-with "the evaluate commands, verbatim"
"""
from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from datetime import date
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from actvla.evaluation.results import average, suite_results  # noqa: E402
from actvla.files import write_atomic  # noqa: E402
from actvla.manifest.db import open_manifest  # noqa: E402
from actvla.manifest.evaluations import list_evaluations  # noqa: E402
from bench.results import machine, this_command  # noqa: E402

OUT = Path(__file__).resolve().parent.parent / "docs" / "results-policy.json"
IN_DISTRIBUTION = ("libero_goal", "libero_spatial")
TARGET = 0.9


def checkpoint_results(workspace: Path, checkpoint_id: str, preset: str) -> dict:
    """Suites, tasks and the target of one checkpoint's plain evaluations under `preset`."""
    with open_manifest(workspace) as manifest:
        rows = [r for r in list_evaluations(manifest, checkpoint_id=checkpoint_id)
                if r.preset == preset and r.steering is None]
    if not rows:
        raise SystemExit(f"no plain evaluations of {checkpoint_id} with preset {preset} in {workspace}; "
                         f"run `actvla evaluate --checkpoint {workspace}/checkpoints/{checkpoint_id} --preset {preset}` first")
    tasks: dict[str, dict[str, list[int]]] = defaultdict(lambda: defaultdict(lambda: [0, 0]))
    for r in rows:
        tally = tasks[r.suite][r.task]
        tally[0] += r.successes
        tally[1] += r.episodes
    suites = suite_results(rows)
    below = [f"{t} ({s}/{n})" for suite in IN_DISTRIBUTION for t, (s, n) in tasks.get(suite, {}).items() if s < TARGET * n]
    return {
        "preset": preset,
        "suites": {s.suite: round(s.success_rate, 4) for s in suites},
        "average": round(average(suites), 4),
        "tasks": {suite: {t: f"{s}/{n}" for t, (s, n) in sorted(ts.items())} for suite, ts in tasks.items()},
        "in_distribution_target": {"every_task_at_least": TARGET, "met": not below, "below": below}
        if any(s in tasks for s in IN_DISTRIBUTION) else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("evaluations", nargs="+", metavar="WORKSPACE:CHECKPOINT_ID:PRESET")
    parser.add_argument("--evaluated-with", action="append", default=[], help="an evaluate command (repeatable)")
    args = parser.parse_args()
    results: dict[str, list[dict]] = defaultdict(list)
    for spec in args.evaluations:
        parts = spec.rsplit(":", 2)
        if len(parts) != 3:
            raise SystemExit(f"{spec!r}: expected WORKSPACE:CHECKPOINT_ID:PRESET, e.g. ws:dart6k-lc-seed0-e129e7af1b:paper1")
        workspace, checkpoint_id, preset = parts
        results[checkpoint_id].append({"workspace": workspace, **checkpoint_results(Path(workspace), checkpoint_id, preset)})
    doc = {
        "command": this_command(),
        "evaluated_with": args.evaluated_with,
        "date": date.today().isoformat(),
        "machine": machine(),
        "checkpoints": results,
    }
    write_atomic(OUT, json.dumps(doc, indent=2) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
