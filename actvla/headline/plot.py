"""Plot a headline run (its results.json): success per suite and arm, demos per pass.

Left: one bar group per suite (in distribution, then OOD), one bar per arm that ran (the mean over
training seeds). Right: the accepted steered rollouts of every reference composition, stacked by
synthesis pass, so a reader sees which compositions the chain learned from and when. The
`act-headline` flow writes headline.png beside results.json; this command redraws it from any
saved results file:

    .venv/bin/python -m actvla.headline.plot docs/results.json docs/img/headline.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from actvla.files import save_figure

ARM_LABELS = {
    "original": "(a) original",
    "inference_tli": "(b) + text-latent steering at inference",
    "inference_strategy": "(b') + the synthesis's steering at inference",
    "inference_relabel": "(b') + relabel steering at inference",
    "synthetic": "(c) original + synthetic",
    "synthetic_tli": "(c-tli) original + text-latent-steered synthetic",
    "synthetic_teacher": "(c') original + teacher demos (state policy's, replayed with cameras)",
}


def accepted_per_pass(results: dict) -> dict[str, list[int]]:
    """{composed instruction: accepted rollouts in pass 1, 2, …}; a run of one pass has only `yield_counts`."""
    passes = results.get("iterations") or [{"yield_counts": results["yield_counts"]}]
    return {task: [p["yield_counts"].get(task, [0, 0])[0] for p in passes] for task in results["yield_counts"]}


def plot(results: dict, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    order = [*ARM_LABELS, *(a for a in results["arms"] if a not in ARM_LABELS)]
    arms = {a: results["arms"][a] for a in order if results["arms"].get(a)}
    suites = list(next(iter(arms.values()))) if arms else []
    demos = accepted_per_pass(results)
    fig, (left, right) = plt.subplots(1, 2, figsize=(15, 6), gridspec_kw={"width_ratios": [1, 1.3]})
    width = 0.8 / max(len(arms), 1)
    for i, (arm, scores) in enumerate(arms.items()):
        xs = [j + (i - (len(arms) - 1) / 2) * width for j in range(len(suites))]
        bars = left.bar(xs, [100 * scores[s] for s in suites], width, label=ARM_LABELS.get(arm, arm))
        left.bar_label(bars, fmt="%.0f", fontsize=7)
    left.set_xticks(range(len(suites)), [s.removeprefix("libero_") for s in suites])
    left.set(ylabel="success rate (%)", ylim=(0, 110), title="success per suite")
    left.legend(fontsize=8, loc="upper right")
    names = list(demos)[::-1]
    starts = [0] * len(names)
    for k in range(max((len(v) for v in demos.values()), default=0)):
        counts = [demos[n][k] for n in names]
        right.barh(names, counts, left=starts, label=f"pass {k + 1}")
        starts = [s + c for s, c in zip(starts, counts)]
    right.set(xlabel="accepted steered rollouts (synthetic demos)", title="synthetic demos per composition")
    right.tick_params(axis="y", labelsize=7)
    if demos:  # a run before its first synthesis pass has no demos to stack
        right.legend(fontsize=8, loc="lower right")
    fig.suptitle(results.get("command", ""), fontsize=6, wrap=True)
    fig.tight_layout()
    return save_figure(fig, path)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m actvla.headline.plot", description=__doc__.split("\n")[0])
    p.add_argument("results", type=Path, help="a results.json of a headline run")
    p.add_argument("png", type=Path)
    args = p.parse_args(argv)
    if not args.results.exists():
        raise SystemExit(f"no results file at {args.results}: pass the results.json a headline run wrote")
    print(plot(json.loads(args.results.read_text()), args.png))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
