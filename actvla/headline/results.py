"""The headline's results: results.json (the shape of docs/results.json), headline.md and headline.png.

`arms.<arm>` is the mean over training seeds; `per_seed` holds each seed's arms, `spread` the
largest minus the smallest seed per suite, `episodes_per_task` the evaluated episodes per task
and seed of each arm, `scene_overlap` the training episodes that start from an evaluated scene
(the manifest's `scene_overlap` view: 0 on a clean run).
"""
from __future__ import annotations

import json
from datetime import date
from pathlib import Path

from actvla.files import write_atomic
from actvla.headline.plot import plot
from actvla.steering import strategy_of
from schemas.evaluation import EvaluationReport
from schemas.headline import HeadlineConfig
from schemas.policy import PolicyInputs
from schemas.steering import TliParams
from schemas.synthesis import IterationsReport

INFERENCE_ARMS = ("inference_tli", "inference_strategy")
# a strategy's own line is `reads` of its class (actvla.steering); a policy's comes from its inputs (policy_reads)
TEACHER_READS = ("a teacher, not self-steering: the state-reading policy's accepted rollouts (privileged inputs, any "
                 "strategy) replayed with both cameras; the trained policy reads none of that state")


def suite_scores(*reports: EvaluationReport) -> dict[str, float]:
    return {s.suite: s.success_rate for r in reports for s in r.suites}


def per_task(*reports: EvaluationReport) -> dict[str, dict[str, float]]:
    """{suite: {task: success}} over the reports, a task's seeds pooled."""
    counts: dict[str, dict[str, list[int]]] = {}
    for r in reports:
        for e in r.evaluations:
            c = counts.setdefault(e.suite, {}).setdefault(e.task, [0, 0])
            c[0] += e.successes
            c[1] += e.episodes
    return {suite: {task: k / n if n else 0.0 for task, (k, n) in tasks.items()} for suite, tasks in counts.items()}


def yield_counts(chain: IterationsReport, index: int = 0) -> dict[str, list[int]]:
    """{composed instruction: [accepted, attempts]} of one pass (a composition's rows summed)."""
    out: dict[str, list[int]] = {}
    for c in chain.iterations[index].synthesis.compositions:
        counts = out.setdefault(c.instruction, [0, 0])
        counts[0] += c.accepted
        counts[1] += c.attempts
    return out


def strategy_counts(chain: IterationsReport) -> dict[str, dict[str, list[int]]]:
    """{composed instruction: {steering and λ: [accepted, attempts]}} over the chain's probes and rollouts."""
    out: dict[str, dict[str, list[int]]] = {}
    for it in chain.iterations:
        for c in it.synthesis.compositions:
            rows = [(f"{p.steering} λ={p.lam}", p.accepted, p.attempts) for p in c.probes]
            rows.append((f"rolled out: {c.lam_label}", c.accepted, c.attempts))
            for key, accepted, attempts in rows:
                counts = out.setdefault(c.instruction, {}).setdefault(key, [0, 0])
                counts[0] += accepted
                counts[1] += attempts
    return out


def chain_summary(chain: IterationsReport) -> dict:
    return {
        "stopped": chain.stopped, "final_checkpoint": Path(chain.final_checkpoint).name,
        "passes": [{"steered": it.checkpoint_id, "retrained": it.retrained, "yield_counts": yield_counts(chain, i)}
                   for i, it in enumerate(chain.iterations)],
        "strategies": strategy_counts(chain),
    }


def headline_results(
    cfg: HeadlineConfig, arms: dict[int, dict[str, list[EvaluationReport]]], chains: dict[int, dict[str, IterationsReport]],
    scene_overlap: int, command: str,
) -> dict:
    """results.json from each seed's arm evaluations ({seed: {arm: reports}}) and chains ({seed: {arm: chain}})."""
    per_seed = {str(seed): {arm: suite_scores(*reports) for arm, reports in by_arm.items()} for seed, by_arm in arms.items()}
    for scores in per_seed.values():  # in distribution there is nothing to steer: (b), (b') are (a) there
        for arm in INFERENCE_ARMS:
            if arm in scores:
                scores[arm] = {**{s: scores["original"][s] for s in cfg.base_suites if s in scores["original"]},
                               **scores[arm]}
    names = list(dict.fromkeys(a for scores in per_seed.values() for a in scores))
    mean = {a: _mean([s[a] for s in per_seed.values() if a in s]) for a in names}
    spread = {a: _spread([s[a] for s in per_seed.values() if a in s]) for a in names}
    episodes = {a: (cfg.inference_evaluation if a in INFERENCE_ARMS else cfg.evaluation) for a in names}
    first = next(iter(chains.values()), {}).get("synthetic")
    strategy = strategy_of(cfg.synthesis.strategies[0]).reads
    tli = strategy_of(TliParams()).reads
    return {
        "command": command,
        "date": date.today().isoformat(),
        "preset": cfg.model_dump(mode="json", exclude={"workspace"}),
        "training_seeds": list(cfg.training_seeds),
        "arms": mean,
        "per_seed": per_seed,
        "spread": spread,
        "episodes_per_task": {a: p.seeds * p.episodes for a, p in episodes.items()},
        "scene_overlap": scene_overlap,
        "privileged": {"policy": policy_reads(_original(arms).policy_reads), "synthetic": strategy,
                       "synthetic_tli": tli, "inference_tli": tli, "inference_strategy": strategy,
                       "synthetic_teacher": TEACHER_READS},
        "per_task": {a: per_task(*(r for by_arm in arms.values() for r in by_arm.get(a, []))) for a in names},
        "chains": {str(seed): {arm: chain_summary(c) for arm, c in by_arm.items()} for seed, by_arm in chains.items()},
        # the first seed's arm (c) chain, as the plot reads it
        "yield_counts": yield_counts(first) if first else {},
        "iterations": chain_summary(first)["passes"] if first else [],
    }


def policy_reads(inputs: PolicyInputs) -> str:
    """What a policy reads, in the results' words, from its observation contract (Policy.inputs)."""
    keys = ", ".join(dict.fromkeys(inputs.features))
    if inputs.privileged:
        return f"reads every object's simulator pose and identity ({keys}): privileged state"
    return f"reads the cameras, the robot's own state and the instruction only ({keys}): no privileged state"


def _original(arms: dict[int, dict[str, list[EvaluationReport]]]) -> EvaluationReport:
    """The first seed's arm (a) evaluation: its policy is the one every arm starts from."""
    return next(r for by_arm in arms.values() for r in by_arm.get("original", []))


def _mean(runs: list[dict[str, float]]) -> dict[str, float]:
    suites = list(dict.fromkeys(s for r in runs for s in r))
    return {s: sum(r[s] for r in runs if s in r) / sum(1 for r in runs if s in r) for s in suites}


def _spread(runs: list[dict[str, float]]) -> dict[str, float]:
    suites = list(dict.fromkeys(s for r in runs for s in r))
    return {s: max(r[s] for r in runs if s in r) - min(r[s] for r in runs if s in r) for s in suites}


def headline_markdown(results: dict) -> str:
    """Arm × suite (mean over seeds, each seed in brackets), then accepted/attempts per composition and pass."""
    arms = {a: s for a, s in results["arms"].items() if s}
    suites = list(dict.fromkeys(s for scores in arms.values() for s in scores))
    seeds = results["per_seed"]
    lines = [f"Training seeds {', '.join(seeds)}; episodes per task and seed: "
             + ", ".join(f"{a} {n}" for a, n in results["episodes_per_task"].items())
             + f"; training episodes that start from an evaluated scene: {results['scene_overlap']}.", "",
             "| arm | " + " | ".join(suites) + " |", "|---" + "|---:" * len(suites) + "|"]
    for arm, scores in arms.items():
        cells = []
        for s in suites:
            runs = "/".join(f"{seeds[k][arm][s]:.0%}" for k in seeds if s in seeds[k].get(arm, {}))
            cells.append(f"{scores[s]:.0%} ({runs})" if s in scores else "—")
        lines.append(f"| {arm} | " + " | ".join(cells) + " |")
    passes = results.get("iterations", [])
    if passes:
        lines += ["", "| composition | " + " | ".join(f"pass {i}" for i in range(1, len(passes) + 1)) + " |",
                  "|---" + "|---:" * len(passes) + "|"]
        for k in results["yield_counts"]:
            cells = ["{}/{}".format(*p["yield_counts"][k]) if k in p["yield_counts"] else "—" for p in passes]
            lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_headline(out: Path, results: dict) -> list[Path]:
    """OUT/results.json, OUT/headline.md, OUT/headline.png with what has run so far (a stopped run keeps them)."""
    out = Path(out)
    write_atomic(out / "results.json", json.dumps(results, indent=2) + "\n")
    write_atomic(out / "headline.md", headline_markdown(results))
    return [out / "results.json", out / "headline.md", plot(results, out / "headline.png")]
