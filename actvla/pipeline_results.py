"""The act-pipeline's comparison of its arms: results.json, results.md, results.png and a before/after video.

Arm (a) is the recipe trained on the originals, arm (c) the same recipe retrained on the originals + the
policy's own accepted steered rollouts, both evaluated with one protocol (seeds × episodes per task) on scenes
no training or synthesis episode starts from (`scene_overlap`: 0 on a clean run, else evaluation refuses).
The video replays one scene of a composed task that (a) fails and (c) solves, the two side by side. Every
number names its seeds and episodes, and the results say what the policy and the synthesis read.
"""
from __future__ import annotations

import json
import textwrap
from pathlib import Path

import numpy as np

from actvla.evaluation.run import evaluations_dir, resolve_suite
from actvla.evaluation.videos import replay_frames, write_mp4
from actvla.files import save_figure, write_atomic
from actvla.headline.results import policy_reads
from actvla.steering import strategy_of
from actvla.trajectories import load_trajectory
from schemas.evaluation import EvaluationReport, get_eval_preset
from schemas.pipeline import PipelineConfig
from schemas.policy import CheckpointRecord
from schemas.steering import parse_key
from schemas.synthesis import RELABEL_PARTS, SynthesisReport

ARMS = {"original": "(a) original", "synthetic": "(c) original + synthetic"}
SCRIPTED = ("the scripted demonstrator (driver scripted) made the synthetic episodes: new demonstrations, "
            "plumbing only, not the method")
VIDEO_SIZE = 256


def results_dir(workspace: Path) -> Path:
    return Path(workspace) / "pipeline"


def pipeline_results(
    cfg: PipelineConfig, start: CheckpointRecord, original: EvaluationReport, retrained: EvaluationReport,
    passes: list[SynthesisReport], seconds: dict[str, float],
) -> dict:
    """results.json's content from both arms' evaluations, every synthesis pass and the stages' wall times.

    `start` is arm (a)'s checkpoint, trained by the run or given to it (`policy`): its seed and recipe are the
    training's; what the policy reads comes from the evaluation (the policy's own inputs)."""
    preset = get_eval_preset(cfg.evaluate.preset)
    ood = set(cfg.synthesize.ood_suites)
    arms = {"original": task_scores(original), "synthetic": task_scores(retrained)}
    synthesis = cfg.synthesize.config
    labels = {strategy_label(s.key(synthesis.driver)): strategy_of(s) for s in synthesis.strategies}
    by_reads: dict[str, list[str]] = {}  # the strategies that read the same, named once
    for label, strategy in labels.items():
        by_reads.setdefault(strategy.reads, []).append(label)
    reads = {"policy": policy_reads(original.policy_reads), "policy_privileged": original.policy_reads.privileged,
             "synthesis": SCRIPTED if synthesis.driver == "scripted" else "; ".join(
                 f"{', '.join(names)}: {text}" for text, names in by_reads.items()),
             "privileged_strategies": [label for label, strategy in labels.items() if strategy.privileged]}
    return {
        "preset": cfg.preset, "workspace": str(cfg.workspace),
        "start": {"checkpoint": start.checkpoint_id, "preset": start.preset, "given": cfg.policy},
        "training_seed": start.seed, "recipe": None if start.recipe is None else start.recipe.model_dump(mode="json"),
        "evaluation": {"preset": preset.key(), "seeds": list(range(preset.seeds)),
                       "episodes_per_seed": preset.episodes},
        "arms": arms,
        "composed": sorted(k for k, s in arms["original"].items() if s["suite"] in ood),
        "scene_overlap": max(original.scene_overlap, retrained.scene_overlap),
        "synthesis": [yields(report) for report in passes],
        "privileged": reads,
        "checkpoints": {"original": original.checkpoint_id, "synthetic": retrained.checkpoint_id},
        "stage_seconds": {k: round(v, 1) for k, v in seconds.items()},
    }


def task_scores(report: EvaluationReport) -> dict[str, dict]:
    """{"suite: task": its successes and episodes over the evaluated seeds} of one arm."""
    out: dict[str, dict] = {}
    for e in sorted(report.evaluations, key=lambda e: (e.suite, e.task, e.seed)):
        s = out.setdefault(f"{e.suite}: {e.task}", {"suite": e.suite, "task": e.task, "successes": 0, "episodes": 0,
                                                   "seeds": []})
        s["successes"] += e.successes
        s["episodes"] += e.episodes
        s["seeds"].append(e.seed)
    return out


def yields(report: SynthesisReport) -> list[dict]:
    """One pass's accepted/attempts per composition: each probed strategy's, then the rolled-out one's."""
    out = []
    for c in report.compositions:
        probes = [{"steering": strategy_label(p.steering, p.lam), "accepted": p.accepted, "attempts": p.attempts}
                  for p in c.probes]
        out.append({"suite": c.ood_suite, "composition": c.instruction, "accepted": c.accepted, "attempts": c.attempts,
                    "target": c.target, "stopped": c.stopped, "probes": probes,
                    "rolled_out": {"steering": c.lam_label, "accepted": c.accepted - sum(p["accepted"] for p in probes),
                                   "attempts": c.attempts - sum(p["attempts"] for p in probes)}})
    return out


def strategy_label(key: str, lam: int | None = None) -> str:
    """A steering key in words: 'relabel + grasp map ab', 'unsteered', 'tli λ=24'; 'scripted' prefixed when the
    scripted driver ran it."""
    driver, strategy = parse_key(key)
    if strategy.name == "none":
        label = "unsteered"
    elif strategy.name == "relabel":
        label = " + ".join(["relabel", *(RELABEL_PARTS[p] for p in key.split(":") if p in RELABEL_PARTS)])
    else:
        label = strategy.name + ("" if lam is None or not strategy.schedule else f" λ={lam}")
    return label if driver == "policy" else f"{driver} {label}"


def _rate(score: dict) -> str:
    return f"{score['successes'] / score['episodes']:.0%} ({score['successes']}/{score['episodes']})"


def results_markdown(results: dict) -> str:
    """Arm × task, accepted/attempts per composition and pass, what reads privileged state, the files."""
    ev = results["evaluation"]
    seeds = f"seed{'s' * (len(ev['seeds']) > 1)} {', '.join(map(str, ev['seeds']))}"
    start = results["start"]
    arms = (f"Arm (a): the given policy {start['checkpoint']}; arm (c): it retrained with its own recipe on its data + "
            if start["given"] else "Arm (a): the recipe on the originals; arm (c): the same recipe retrained on the "
            "originals + ")
    lines = [
        f"{arms}the policy's accepted steered rollouts. Training seed {results['training_seed']}; evaluation {seeds}, "
        f"{ev['episodes_per_seed']} episodes per task, seed and arm; training episodes that start from an "
        f"evaluated scene: {results['scene_overlap']}.", "",
        f"| task | suite | {ARMS['original']} | {ARMS['synthetic']} |", "|---|---|---:|---:|",
    ]
    for key, a in results["arms"]["original"].items():
        c = results["arms"]["synthetic"].get(key)
        name = f"**{a['task']}** (composed)" if key in results["composed"] else a["task"]
        lines.append(f"| {name} | {a['suite']} | {_rate(a)} | {_rate(c) if c else '—'} |")
    lines += ["", "| composition | pass | accepted / attempts | per strategy |", "|---|---:|---:|---|"]
    for i, rows in enumerate(results["synthesis"], 1):
        for y in rows:
            parts = [f"{p['steering']} {p['accepted']}/{p['attempts']}" for p in y["probes"]]
            r = y["rolled_out"]
            parts.append(f"rolled out: {r['steering']} {r['accepted']}/{r['attempts']}")
            what = ("probes " if y["probes"] else "") + "; ".join(parts)
            lines.append(f"| {y['composition']} | {i} | {y['accepted']}/{y['attempts']} | {what} |")
    p = results["privileged"]
    lines += ["", f"Privileged state: the policy {p['policy']}. Synthesis: {p['synthesis']}."]
    video = results.get("video")
    if video:
        lines.append(f"Before/after, {video['task']} (env seed {video['env_seed']}, a scene no training or synthesis "
                     f"episode starts from): (a) fails, (c) succeeds: {video['path']}")
    else:
        lines.append("Before/after video: none (no evaluated scene of a composed task that (a) fails and (c) solves).")
    if results.get("files"):
        lines.append(f"Table, plot: {', '.join(results['files'])}")
    return "\n".join(lines) + "\n"


def results_summary(results: dict) -> str:
    """The composed tasks' success in both arms, in one line."""
    a, c = results["arms"]["original"], results["arms"]["synthetic"]
    parts = [f"{a[k]['task']} (a) {a[k]['successes']}/{a[k]['episodes']} -> (c) {c[k]['successes']}/{c[k]['episodes']}"
             for k in results["composed"] if k in c]
    return "; ".join(parts or ["no composed task evaluated"]) + f"; files in {Path(results['files'][0]).parent}"


def plot(results: dict, path: Path) -> Path:
    """Left: success per task and arm (k/n on each bar). Right: accepted / attempts per composition and pass."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = list(results["arms"]["original"])
    fig, (left, right) = plt.subplots(1, 2, figsize=(13, 5), gridspec_kw={"width_ratios": [1.6, 1]})
    for i, (arm, label) in enumerate(ARMS.items()):
        scores = [results["arms"][arm].get(k) for k in keys]
        xs = [j + (i - 0.5) * 0.38 for j in range(len(keys))]
        bars = left.bar(xs, [100 * s["successes"] / s["episodes"] if s else 0 for s in scores], 0.38, label=label)
        left.bar_label(bars, labels=[f"{s['successes']}/{s['episodes']}" if s else "" for s in scores], fontsize=8)
    names = [results["arms"]["original"][k]["task"] + (" (composed)" if k in results["composed"] else "") for k in keys]
    left.set_xticks(range(len(keys)), [textwrap.fill(n, 24) for n in names], fontsize=8)
    ev = results["evaluation"]
    left.set(ylabel="success rate (%)", ylim=(0, 115), title=f"{ev['episodes_per_seed']} episodes per task, seed and "
             f"arm; evaluation seed{'s' * (len(ev['seeds']) > 1)} {', '.join(map(str, ev['seeds']))}; training seed "
             f"{results['training_seed']}")
    left.title.set_fontsize(9)
    left.legend(fontsize=8, loc="upper right")
    rows = [(f"{textwrap.fill(y['composition'], 28)}, pass {i}:\n{kind} {part['steering']}", part["accepted"],
             part["attempts"])
            for i, ys in enumerate(results["synthesis"], 1) for y in ys
            for kind, part in [*(("probe", p) for p in y["probes"]), ("rolled out", y["rolled_out"])]][::-1]
    right.barh([r[0] for r in rows], [r[2] for r in rows], 0.6, color="lightgray", label="attempts")
    right.barh([r[0] for r in rows], [r[1] for r in rows], 0.6, label="accepted (recorded)")
    for y, (_, accepted, attempts) in enumerate(rows):
        right.text(attempts, y, f" {accepted}/{attempts}", va="center", fontsize=8)
    right.set_xlim(0, 1.2 * max([r[2] for r in rows] or [1]))
    right.set(xlabel="attempts per strategy", title="synthetic demos: the policy's own accepted rollouts")
    right.title.set_fontsize(9)
    right.tick_params(axis="y", labelsize=8)
    right.legend(fontsize=8, loc="lower right")
    p = results["privileged"]
    privileged = [*(["the policy reads object poses and identities"] if p["policy_privileged"] else []),
                  *([f"{', '.join(p['privileged_strategies'])} rewrite them in synthesis"] if p["privileged_strategies"]
                    else [])]
    fig.suptitle(f"act-pipeline preset {results['preset']}, held-out scenes (training episodes on an evaluated scene: "
                 f"{results['scene_overlap']}). Privileged simulator state: {'; '.join(privileged) or 'none'}",
                 fontsize=8, wrap=True)
    fig.tight_layout()
    return save_figure(fig, Path(path))


def before_after(workspace: Path, original: EvaluationReport, retrained: EvaluationReport, composed: list[str],
                 out: Path) -> dict | None:
    """Replay, side by side, the first evaluated scene of a composed task ("suite: task") that (a) failed and (c)
    solved; None when there is none. A video already written for the same checkpoints and scene is kept."""
    by_key = {(e.suite, e.task, e.seed): e for e in retrained.evaluations}
    for a in sorted(original.evaluations, key=lambda e: (e.suite, e.task, e.seed)):
        c = by_key.get((a.suite, a.task, a.seed))
        if c is None or f"{a.suite}: {a.task}" not in composed:
            continue
        solved = {r.episode for r in c.episode_results if r.success}
        for r in a.episode_results:
            if r.success or r.episode not in solved:
                continue
            paths = [evaluations_dir(workspace) / e.run_id / "trajectories" / f"{e.evaluation_id}-{r.episode:04d}.npz"
                     for e in (a, c)]
            if not all(p.is_file() for p in paths):
                continue
            task = resolve_suite(workspace, a.suite).task(a.task)
            name = f"before_after__{task.name}__{a.checkpoint_id}__{c.checkpoint_id}__envseed{r.env_seed}.mp4"
            path = Path(out) / name
            problems = "" if path.is_file() else _render_pair(task, [load_trajectory(p)[1] for p in paths], path)
            return {"task": a.task, "suite": a.suite, "env_seed": r.env_seed, "episode": r.episode,
                    "path": str(path), "replay": problems or "bitwise the rollouts"}
    return None


def _render_pair(task, trajectories, path: Path) -> str:
    """(a)'s replay left, (c)'s right, labelled; the shorter holds its last frame. '' or why a replay differed."""
    from PIL import Image, ImageDraw

    rendered = [replay_frames(task, t, image_size=VIDEO_SIZE) for t in trajectories]
    n = max(len(frames) for frames, _ in rendered)
    labels = ["(a) original: fails", "(c) + synthetic: succeeds"]
    frames = []
    for k in range(n):
        halves = []
        for (own, _), label in zip(rendered, labels):
            image = Image.fromarray(own[min(k, len(own) - 1)])
            ImageDraw.Draw(image).text((6, 6), label, fill=(255, 255, 255))
            halves.append(np.asarray(image))
        frames.append(np.concatenate([halves[0], np.zeros((VIDEO_SIZE, 4, 3), np.uint8), halves[1]], axis=1))
    path.parent.mkdir(parents=True, exist_ok=True)
    write_mp4(frames, path)
    return "; ".join(f"{label}: {problem}" for label, (_, problem) in zip(labels, rendered) if problem)


def write_results(workspace: Path, results: dict, original: EvaluationReport, retrained: EvaluationReport) -> dict:
    """<workspace>/pipeline/: the before/after video first (the results name it), then results.json, results.md
    and results.png; returns the results with the video and the files."""
    out = results_dir(workspace)
    video = before_after(workspace, original, retrained, results["composed"], out)
    results = {**results, "video": video,
               "files": [str(out / n) for n in ("results.json", "results.md", "results.png")]}
    write_atomic(out / "results.json", json.dumps(results, indent=2) + "\n")
    write_atomic(out / "results.md", results_markdown(results))
    plot(results, out / "results.png")
    return results
