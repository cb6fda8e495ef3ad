"""Same data, one recipe change: retrain checkpoints on exactly their data with preset overrides, evaluate both.

    .venv/bin/python bench/recipe_ab.py WORKSPACE CHECKPOINT_ID ... --set KEY=VALUE [...] [--episodes 10]
        [--workers 2] [--threads 2] [--out DIR]

For each checkpoint: its recorded recipe with the overrides, its seed, its datasets and their
episodes (the checkpoint record) -> a variant checkpoint (found, when a rerun trained it). Both are
evaluated like bench/headline.py's arms (libero_goal's covered tasks, libero_spatial, the two
reference OOD suites; `--episodes` per task, one seed, the same evaluation preset), so a
headline arm's evaluations are reused from the manifest. The question it answers: does a recipe
change alone remove a cost or a gain that the data made, with no synthesis rerun? Writes
OUT/results.json ({"command", "date", "overrides", "pairs": [{"checkpoint", "variant", "suites",
"variant_suites", "per_task", "variant_per_task"}]}) and OUT/recipe_ab.md.
"""
from __future__ import annotations

import argparse
import json
import sys
from datetime import date
from pathlib import Path

from actvla.evaluation import evaluate
from actvla.files import write_atomic
from actvla.policy.checkpoint import read_record
from actvla.policy.train import train
from actvla.workspace import checkpoints_dir
from bench.headline import (BASE_SUITES, OOD_SUITES, covered_tasks, headline_eval_preset, per_task, per_task_markdown,
                            reference_ood, success)
from schemas.policy import with_overrides


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="bench/recipe_ab.py", description=__doc__.split("\n")[0])
    p.add_argument("workspace", type=Path)
    p.add_argument("checkpoints", nargs="+", help="checkpoint ids under WORKSPACE/checkpoints")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", required=True,
                   help="recipe override of the variant (e.g. model.finger_motion=true), repeatable")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes per task (one seed)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=2, help="torch threads of each retraining")
    p.add_argument("--out", type=Path, default=Path("docs"))
    args = p.parse_args(argv)
    ws = args.workspace
    records = [read_record(checkpoints_dir(ws) / c) for c in args.checkpoints]
    if missing := [r.checkpoint_id for r in records if r.recipe is None]:
        raise SystemExit(f"checkpoints {missing} do not record their recipe: nothing to repeat with an override")
    preset = headline_eval_preset(args.episodes)
    ood_dirs, ood_tasks = reference_ood()
    in_dist = [t for s in BASE_SUITES for t in covered_tasks(ws, s)]

    def scores(checkpoint: Path) -> tuple[dict, dict]:
        reports = [evaluate(ws, checkpoint, list(BASE_SUITES), in_dist, preset, None, workers=args.workers),
                   evaluate(ws, checkpoint, ood_dirs, ood_tasks, preset, None, workers=args.workers)]
        return {k: v for r in reports for k, v in success(r).items()}, per_task(*reports)

    results = {"command": "python bench/recipe_ab.py " + " ".join(argv), "date": date.today().isoformat(),
               "overrides": args.set, "pairs": []}
    for record in records:
        print(f"== {record.checkpoint_id}: its data, its recipe with {' '.join(args.set)}", flush=True)
        variant = train(ws, [Path(d.root) for d in record.datasets], with_overrides(record.recipe, args.set),
                        record.seed, num_threads=args.threads, episodes={Path(d.root): d.episodes for d in record.datasets})
        base_scores, base_tasks = scores(Path(record.path))
        variant_scores, variant_tasks = scores(Path(variant.path))
        results["pairs"].append({"checkpoint": record.checkpoint_id, "variant": variant.checkpoint_id,
                                 "suites": base_scores, "variant_suites": variant_scores,
                                 "per_task": base_tasks, "variant_per_task": variant_tasks})
        write_atomic(args.out / "results.json", json.dumps(results, indent=2) + "\n")
        write_atomic(args.out / "recipe_ab.md", markdown(results))
    print(markdown(results))
    return 0


def markdown(results: dict) -> str:
    suites = [*BASE_SUITES, *OOD_SUITES]
    lines = [f"Overrides: `{' '.join(results['overrides'])}`", "",
             "| checkpoint | " + " | ".join(suites) + " |", "|---" + "|---:" * len(suites) + "|"]
    for pair in results["pairs"]:
        for name, key in ((pair["checkpoint"], "suites"), (pair["variant"] + " (variant)", "variant_suites")):
            lines.append(f"| {name} | " + " | ".join(f"{pair[key][s]:.0%}" for s in suites) + " |")
    for pair in results["pairs"]:
        lines += per_task_markdown({pair["checkpoint"]: pair["per_task"], "variant": pair["variant_per_task"]})
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
