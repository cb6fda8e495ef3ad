"""Results of an evaluation run: per-suite aggregation, markdown tables and a bar plot.

Suite success rate = successes / episodes over its tasks and seeds (every task runs the
same number of episodes, so this is also the mean over tasks); the Average column is
the unweighted mean over suites, as in LIBERO's Table 1.
"""
from __future__ import annotations

import os
from collections import defaultdict
from pathlib import Path

from actvla.files import save_figure
from actvla.manifest.db import open_manifest
from actvla.manifest.evaluations import list_evaluations
from actvla.sim.outcome import failure_mode_of
from schemas.evaluation import EvaluationReport, SuiteResult, TaskEvaluation


def suite_results(rows: list[TaskEvaluation]) -> list[SuiteResult]:
    by_suite: dict[str, list[TaskEvaluation]] = defaultdict(list)
    for r in rows:
        by_suite[r.suite].append(r)
    out = []
    for suite, group in by_suite.items():
        episodes = sum(r.episodes for r in group)
        successes = sum(r.successes for r in group)
        out.append(SuiteResult(
            suite=suite, tasks=len({r.task for r in group}), episodes=episodes, successes=successes,
            success_rate=successes / episodes if episodes else 0.0,
        ))
    return out


def average(suites: list[SuiteResult]) -> float:
    return sum(s.success_rate for s in suites) / len(suites) if suites else 0.0


def _pct(rate: float) -> str:
    return f"{100 * rate:.1f}"


def table1(rows: list[TaskEvaluation]) -> str:
    """LIBERO's Table 1 layout: a row per (checkpoint, steering, preset), a column per suite, then the
    unweighted Average over suites (left empty for a row that lacks a suite). Success rates in %."""
    suites = sorted({r.suite for r in rows})
    groups: dict[tuple, list[TaskEvaluation]] = defaultdict(list)
    for r in rows:
        groups[(r.checkpoint_id, r.steering or "", r.preset)].append(r)
    lines = [
        "| policy | steering | preset | " + " | ".join(suites) + " | Average |",
        "|---|---|---|" + "---:|" * (len(suites) + 1),
    ]
    for (checkpoint, steering, preset), group in groups.items():
        rates = {s.suite: s.success_rate for s in suite_results(group)}
        cells = [_pct(rates[s]) if s in rates else "–" for s in suites]
        avg = _pct(sum(rates.values()) / len(rates)) if len(rates) == len(suites) else "–"
        lines.append(f"| {checkpoint} | {steering or 'none'} | {preset} | " + " | ".join(cells) + f" | {avg} |")
    return "\n".join(lines)


def manifest_table(workspace: Path, checkpoint_id: str | None = None) -> str:
    """Table 1 over every evaluation in the workspace's manifest (optionally of one checkpoint)."""
    with open_manifest(workspace, read_only=True) as manifest:
        return table1(list_evaluations(manifest, checkpoint_id=checkpoint_id))


def failure_counts(rows: list[TaskEvaluation]) -> dict[str, dict[str, int]]:
    """{suite: {failure mode (actvla.sim.outcome): failed episodes}}."""
    counts: dict[str, dict[str, int]] = defaultdict(lambda: defaultdict(int))
    for r in rows:
        for e in r.episode_results:
            if not e.success:
                counts[r.suite][failure_mode_of(e.verdict, e.reason)] += 1
    return {suite: dict(c) for suite, c in counts.items()}


def failure_table(rows: list[TaskEvaluation]) -> str:
    """Failed episodes per suite by failure mode: what a retraining should fix."""
    counts = failure_counts(rows)
    if not counts:
        return "No episode failed."
    modes = sorted({m for c in counts.values() for m in c})
    lines = ["| suite | failed | " + " | ".join(modes) + " |", "|---|" + "---:|" * (len(modes) + 1)]
    for suite in sorted(counts):
        c = counts[suite]
        lines.append(f"| {suite} | {sum(c.values())} | " + " | ".join(str(c.get(m, 0)) for m in modes) + " |")
    return "\n".join(lines)


def markdown(report: EvaluationReport) -> str:
    """The run's Table 1 row (see `table1`), then its rows per task and seed."""
    lines = [
        f"# Evaluation {report.run_id}",
        "",
        f"Checkpoint `{report.checkpoint_id}` (sha256 {report.checkpoint_sha256[:12]}…), preset `{report.preset}`, "
        f"steering: {report.steering or 'none'}. Success rate in %; Average = unweighted mean over suites.",
        "",
        _held_out_line(report.scene_overlap),
        "",
        table1(list(report.evaluations)),
        "",
        "## Per task",
        "",
        "| suite | task | seed | successes | episodes | success % | budget | λ | reused |",
        "|---|---|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in sorted(report.evaluations, key=lambda r: (r.suite, r.task, r.seed)):
        lam = "" if r.steering_lam is None else r.steering_lam
        lines.append(
            f"| {r.suite} | {r.task} | {r.seed} | {r.successes} | {r.episodes} | {_pct(r.success_rate)} | "
            f"{r.step_budget} | {lam} | {'yes' if r.reused else 'no'} |"
        )
    lines += ["", "## Why episodes failed", "",
              "wrong_object: another object was lifted, the goal's never; not_lifted: nothing was; held: the goal "
              "object was still in the gripper at the end; released: it was let go off the goal (actvla.sim.outcome).",
              "", failure_table(list(report.evaluations))]
    if report.videos:
        lines += ["", "## Videos", ""] + [f"- [{Path(v).name}](videos/{Path(v).name})" for v in report.videos]
    if report.replay_mismatches:
        lines += ["", "## Replay mismatches", ""] + [f"- {m}" for m in report.replay_mismatches]
    return "\n".join(lines) + "\n"


def bar_plot(report: EvaluationReport, path: Path) -> Path:
    """Success rate per suite and the average, one bar each."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [s.suite for s in report.suites] + ["Average"]
    rates = [100 * s.success_rate for s in report.suites] + [100 * report.average_success_rate]
    fig, ax = plt.subplots(figsize=(1.6 * len(names) + 2, 3.5))
    bars = ax.bar(names, rates, color=["tab:blue"] * len(report.suites) + ["tab:gray"])
    ax.bar_label(bars, fmt="%.1f")
    ax.set(ylabel="success rate (%)", ylim=(0, 105), title=f"{report.checkpoint_id} ({report.preset})")
    ax.tick_params(axis="x", labelrotation=15)
    fig.tight_layout()
    return save_figure(fig, path)


def write_text(path: Path, text: str) -> Path:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def _held_out_line(overlap: int) -> str:
    if not overlap:
        return "Held out: no training episode of the checkpoint starts from an evaluated scene."
    return (f"**Not held out: {overlap} training episodes of the checkpoint start from evaluated scenes** "
            "(scored with --allow-scene-overlap).")
