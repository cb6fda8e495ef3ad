"""Arms (b) and (b') of bench/headline.py for any checkpoint: steering at inference on the two OOD suites.

    .venv/bin/python bench/inference_arms.py WORKSPACE CHECKPOINT_ID [--episodes 10] [--workers 2] [--out DIR]

(b): the checkpoint with text-latent steering (its latents of the compositions' base tasks,
extracted when missing); (b'): relabel steering (SynthesisConfig's lift height, no backdrop).
Evaluated like the headline's arms (reference OOD tasks, `--episodes` per task, one seed), so a
headline's own (b) and (b') are found in the manifest. For a backbone trained outside the chain
(bench/recipe_ab.py's variants), whose (b) and (b') the headline did not run. Writes
OUT/results.json ({"command", "date", "checkpoint", "arms": {arm: {suite: success}}, "per_task"}).
"""
from __future__ import annotations

import argparse
import json
import sys
from datetime import date
from pathlib import Path

from actvla.evaluation import evaluate
from actvla.files import write_atomic
from actvla.latents import composition_base_tasks, extract_latents
from actvla.workspace import checkpoints_dir
from bench.headline import OOD_SUITES, headline_eval_preset, inference_steering, per_task, reference_ood, success
from schemas.synthesis import SynthesisConfig


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="bench/inference_arms.py", description=__doc__.split("\n")[0])
    p.add_argument("workspace", type=Path)
    p.add_argument("checkpoint", help="a checkpoint id under WORKSPACE/checkpoints")
    p.add_argument("--episodes", type=int, default=10, help="evaluation episodes per task (one seed)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("docs"))
    args = p.parse_args(argv)
    ws, checkpoint = args.workspace, checkpoints_dir(args.workspace) / args.checkpoint
    if not checkpoint.is_dir():
        raise SystemExit(f"no checkpoint {args.checkpoint!r} under {checkpoints_dir(ws)}: give one of its ids")
    preset = headline_eval_preset(args.episodes)
    ood_dirs, ood_tasks = reference_ood()
    extract_latents(ws, checkpoint, composition_base_tasks(ws, list(OOD_SUITES), ood_tasks))
    steerings = inference_steering(ws, checkpoint.name, SynthesisConfig())
    results = {"command": "python bench/inference_arms.py " + " ".join(argv), "date": date.today().isoformat(),
               "checkpoint": args.checkpoint, "arms": {}, "per_task": {}}
    for arm, steering in steerings.items():
        print(f"== {arm}", flush=True)
        report = evaluate(ws, checkpoint, ood_dirs, ood_tasks, preset, steering, workers=args.workers)
        results["arms"][arm], results["per_task"][arm] = success(report), per_task(report)
        write_atomic(args.out / "results.json", json.dumps(results, indent=2) + "\n")
    print(json.dumps(results["arms"], indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
