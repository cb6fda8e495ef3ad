"""The headline comparison (the paper's Table 2 on our policy): three arms on one backbone.

    .venv/bin/python bench/headline.py WORKSPACE [--train-preset default] [--set KEY=VALUE ...]
        [--mix SUITE ...] [--seed 0] [--iterations 1] [--episodes 5] [--max-attempts 24] [--mode add] [--probe-unsteered]
        [--relabel-backdrop] [--probe-backdrop] [--probe-grasp] [--all-compositions] [--workers 2] [--threads 1] [--out docs]

WORKSPACE must hold scripted originals of libero_goal and libero_spatial and the reference
compositions (`actvla compose --suite libero_goal --suite libero_spatial --from-table
../shared/reference/libero_ood/pairs.csv`). Arms, evaluated on libero_goal (the tasks the
demonstrator covers), libero_spatial and the two reference OOD suites:
(a) `original`: trained on the originals; (b) `inference_tli`: the same checkpoint with
text-latent steering at inference on the OOD suites (in distribution there is nothing to
steer, so (b) = (a) there; with `--mode relabel` also (b') `inference_relabel`: the same
checkpoint relabel-steered at inference; `--probe-backdrop`: synthesis probes relabeling with and
without B's backdrop per composition, `--probe-grasp` with the grasp mapping too); (c) `synthetic`: retrained with the unchanged recipe on
originals + the accepted steered rollouts of (a); with `--iterations N`, `actvla iterate`'s
final checkpoint instead (each pass steers the previous retraining, the recipe unchanged, until
parity; `--probe-unsteered`: each pass probes the plain policy beside λ and keeps the better, so
arm (c) learns from both). Writes OUT/results.json (the format of the
synthesis issue, plus `per_task`: {arm: {suite: {task: success}}}), OUT/headline.md and OUT/headline.png
(bench/headline_plot.py); every stage is the library's own, so a rerun reuses
every checkpoint, latent, synthetic episode and evaluation already recorded. Arm (c) trains on
the rollouts of this chain only (those steered from (a) and its retrainings, `chain_scope`), so
the workspace may hold other experiments' synthetic episodes: they neither train arm (c) nor
count towards its parity. `--all-compositions`: synthesis covers every composition recorded in
the workspace's two OOD suites (e.g. the grammar's extra spatial pairings of `actvla compose
--suite libero_spatial` without `--from-table`), not only the reference tasks; the arms are
still evaluated on the reference tasks alone.

`--mix SUITE` adds that suite's scripted originals to the training data of every arm (a
pretraining mix, e.g. libero_object; it is not evaluated here), `--set` overrides fields of
the training preset (`steps=6000`) for every arm alike, so the recipe stays unchanged between
(a) and (c).
"""
from __future__ import annotations

import argparse
import json
import sys
from datetime import date
from pathlib import Path

import headline_plot
from actvla.benchmarks import LIBERO_OOD
from actvla.evaluation import evaluate
from actvla.evaluation.results import failure_counts
from actvla.files import write_atomic
from actvla.latents import composition_base_tasks, extract_latents, latents_dir
from actvla.policy.checkpoint import read_record
from actvla.policy.train import train
from actvla.sim.suites import load_suite
from actvla.synthesis.iterate import synthesize_iterations
from actvla.workspace import dataset_root
from schemas.evaluation import EvalPreset, SteeringSpec
from schemas.policy import PRESETS, with_overrides
from schemas.recording import STATE_ONLY, RecordingConfig
from schemas.synthesis import SynthesisConfig

REFERENCE = LIBERO_OOD
BASE_SUITES = ("libero_goal", "libero_spatial")
OOD_SUITES = ("libero_goal_ood", "libero_spatial_ood")


def covered_tasks(workspace: Path, suite: str) -> list[str]:
    """The suite's tasks that have originals (the demonstrator covers them)."""
    import pyarrow.parquet as pq

    tasks = pq.read_table(dataset_root(workspace, suite, "scripted") / "meta" / "tasks.parquet").to_pandas()
    return sorted(str(t) for t in tasks.index)


def headline_eval_preset(episodes: int) -> EvalPreset:
    """The arms' evaluation preset: one seed, `episodes` per task; its name keys the evaluations the manifest reuses."""
    return EvalPreset(name=f"headline-{episodes}", seeds=1, episodes=episodes, videos_per_suite=1)


def reference_ood() -> tuple[list[str], list[str]]:
    """(BDDL directories, instructions) of the two reference OOD suites the arms are evaluated on."""
    dirs = [str(REFERENCE / s) for s in OOD_SUITES]
    return dirs, [t.instruction for d in dirs for t in load_suite(d).tasks]


def inference_steering(workspace: Path, checkpoint: str, cfg: SynthesisConfig) -> dict[str, SteeringSpec]:
    """Arms (b) and (b'): text-latent steering with the checkpoint's latents, relabel steering as `cfg` relabels."""
    return {
        "inference_tli": SteeringSpec(method="latents", latents_file=latents_dir(workspace, checkpoint)),
        "inference_relabel": SteeringSpec(method="relabel", relabel_lift_m=cfg.relabel_lift_m,
                                          relabel_backdrop=cfg.relabel_backdrop),
    }


def mix_root(workspace: Path, suite_or_root: str) -> Path:
    """A `--mix` entry: a LeRobot dataset root as given, else the suite's scripted originals here."""
    root = Path(suite_or_root)
    return root if (root / "meta" / "info.json").exists() else dataset_root(workspace, suite_or_root, "scripted")


def recording_of(root: Path) -> RecordingConfig:
    """Synthetic episodes are recorded like the originals: state-only originals, state-only synthetic."""
    features = json.loads((root / "meta" / "info.json").read_text())["features"]
    return RecordingConfig() if any(k.startswith("observation.images.") for k in features) else STATE_ONLY


def success(report) -> dict[str, float]:
    return {s.suite: s.success_rate for s in report.suites}


def per_task(*reports) -> dict[str, dict[str, float]]:
    """{suite: {task: success}} over the reports' evaluations, a task's seeds pooled."""
    counts: dict[str, dict[str, list[int]]] = {}
    for r in reports:
        for e in r.evaluations:
            c = counts.setdefault(e.suite, {}).setdefault(e.task, [0, 0])
            c[0] += e.successes
            c[1] += e.episodes
    return {suite: {task: k / n if n else 0.0 for task, (k, n) in tasks.items()} for suite, tasks in counts.items()}


def failures(*reports) -> dict[str, dict[str, int]]:
    """{suite: {failure mode: failed episodes}} over the reports' evaluations (actvla.sim.outcome)."""
    return {k: v for r in reports for k, v in failure_counts(list(r.evaluations)).items()}


def record_details(results: dict, arm: str, *reports) -> None:
    """An arm's failure modes and per-task success, beside its suite scores in `results["arms"]`."""
    results["failures"][arm] = failures(*reports)
    results["per_task"][arm] = per_task(*reports)


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="bench/headline.py", description=__doc__.split("\n")[0])
    p.add_argument("workspace", type=Path)
    p.add_argument("--train-preset", default="default")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="training preset override")
    p.add_argument("--mix", action="append", default=[], metavar="SUITE",
                   help="also train every arm on this suite's scripted originals, or on a dataset root (repeatable)")
    p.add_argument("--iterations", type=int, default=1,
                   help="synthesis passes for arm (c), each steering the previous retraining (actvla iterate)")
    p.add_argument("--seed", type=int, default=0,
                   help="training seed of arm (a); every retraining of the chain keeps it (training variance)")
    p.add_argument("--episodes", type=int, default=5, help="evaluation episodes per task (one seed)")
    p.add_argument("--max-attempts", type=int, default=24, help="synthesis attempt budget per composition")
    p.add_argument("--mode", choices=("add", "replace", "none", "relabel"), default="add",
                   help="how synthesis steers (SynthesisConfig.mode; arm (b) is text-latent steering whatever this is)")
    p.add_argument("--relabel-backdrop", action="store_true",
                   help="with --mode relabel: B's skill sees B's own scene (SynthesisConfig.relabel_backdrop), in (b') too")
    p.add_argument("--probe-backdrop", action="store_true",
                   help="with --mode relabel: synthesis probes with and without the backdrop (SynthesisConfig.probe_backdrop)")
    p.add_argument("--probe-grasp", action="store_true",
                   help="with --mode relabel: synthesis also probes the grasp mapping (SynthesisConfig.probe_grasp)")
    p.add_argument("--probe-unsteered", action="store_true",
                   help="synthesis probes the plain policy beside λ and rolls out the better (SynthesisConfig.probe_unsteered)")
    p.add_argument("--all-compositions", action="store_true",
                   help="synthesize every composition in the workspace's OOD suites, not only the evaluated reference tasks")
    p.add_argument("--allow-imbalance", action="store_true",
                   help="retrain even when the chain's synthetic episodes exceed parity with the base suite's originals")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--threads", type=int, default=1, help="torch threads of arm (a)'s training and every retraining")
    p.add_argument("--out", type=Path, default=Path("docs"))
    args = p.parse_args(argv)
    if args.iterations < 1:
        raise SystemExit(f"--iterations {args.iterations}: arm (c) needs at least 1 synthesis pass")
    ws = args.workspace
    eval_preset = headline_eval_preset(args.episodes)
    if args.train_preset not in PRESETS:
        raise SystemExit(f"unknown training preset {args.train_preset!r}: use one of {', '.join(PRESETS)}")
    train_preset = with_overrides(PRESETS[args.train_preset], args.set)
    originals = [dataset_root(ws, s, "scripted") for s in BASE_SUITES] + [mix_root(ws, m) for m in args.mix]
    missing = [str(r) for r in originals if not (r / "meta" / "info.json").exists()]
    if missing:
        raise SystemExit(f"no scripted originals at {missing}: record them with `actvla originals --suite ...` first")
    ood_dirs, ood_tasks = reference_ood()
    in_dist = [t for s in BASE_SUITES for t in covered_tasks(ws, s)]

    def run_eval(checkpoint, suites, tasks, steering=None):
        return evaluate(ws, checkpoint, suites, tasks, eval_preset, steering, workers=args.workers)

    synth_cfg = SynthesisConfig(mode=args.mode, relabel_backdrop=args.relabel_backdrop, probe_backdrop=args.probe_backdrop,
                                probe_grasp=args.probe_grasp,
                                max_attempts=args.max_attempts, workers=args.workers,
                                recording=recording_of(originals[0]), probe_unsteered=args.probe_unsteered)
    results = {
        "command": "python bench/headline.py " + " ".join(argv),
        "preset": {"train": args.train_preset, "train_overrides": args.set, "seed": args.seed, "mix": args.mix, "evaluate": eval_preset.model_dump(), "synthesis": synth_cfg.model_dump(
            include={"mode", "relabel_backdrop", "probe_backdrop", "probe_grasp", "scale", "max_attempts", "probe_unsteered", "workers", "envs_per_worker"}),
            "iterations": args.iterations, "all_compositions": args.all_compositions, "allow_imbalance": args.allow_imbalance},
        "date": date.today().isoformat(),
        "checkpoints": {},
        "weights_sha256": {},  # the checkpoint id names the recipe and the data, not the weights (results §29)
        "arms": {"original": {}, "inference_tli": {}, "synthetic": {}},
        "yield": {},
        "yield_counts": {},
        "iterations": [],
        "failures": {"original": {}, "inference_tli": {}, "synthetic": {}},
        "per_task": {"original": {}, "inference_tli": {}, "synthetic": {}},  # {arm: {suite: {task: success}}}
    }

    print("== arm (a): original only", flush=True)
    ckpt_a = Path(train(ws, originals, train_preset, args.seed, num_threads=args.threads).path)
    results["checkpoints"]["original"] = ckpt_a.name
    results["weights_sha256"]["original"] = read_record(ckpt_a).sha256
    in_a, ood_a = run_eval(ckpt_a, list(BASE_SUITES), in_dist), run_eval(ckpt_a, ood_dirs, ood_tasks)
    arm_a = {**success(in_a), **success(ood_a)}
    results["arms"]["original"] = arm_a
    record_details(results, "original", in_a, ood_a)
    write_results(args.out, results)

    print(f"== latents + synthesis with (a), then retraining the recipe ({args.iterations} iteration(s))", flush=True)
    passes = synthesize_iterations(ws, ckpt_a, list(OOD_SUITES), synth_cfg, args.iterations,
                                   tasks=None if args.all_compositions else ood_tasks, train_threads=args.threads,
                                   allow_imbalance=args.allow_imbalance)
    print(passes.as_table(), flush=True)
    first = passes.iterations[0].synthesis  # the paper's yield: the original-only policy, steered (and plain, if probed)
    results["yield_counts"] = yield_counts(first.compositions)
    results["yield"] = {k: accepted / attempts if attempts else 0.0 for k, (accepted, attempts) in results["yield_counts"].items()}
    results["iterations"] = [
        {"steered": it.checkpoint_id, "retrained": it.retrained, "yield_counts": yield_counts(it.synthesis.compositions),
         "rolled_out": rolled_out(it.synthesis.compositions), "probes": probe_counts(it.synthesis.compositions)}
        for it in passes.iterations
    ]
    write_results(args.out, results)

    print("== arm (b): original + steering at inference", flush=True)
    if not synth_cfg.uses_latents:  # the synthesis read none; arm (b) needs (a)'s
        extract_latents(ws, ckpt_a, composition_base_tasks(ws, list(OOD_SUITES), ood_tasks))
    steering = inference_steering(ws, ckpt_a.name, synth_cfg)
    ood_b = run_eval(ckpt_a, ood_dirs, ood_tasks, steering["inference_tli"])
    results["arms"]["inference_tli"] = {**{s: arm_a[s] for s in BASE_SUITES}, **success(ood_b)}
    record_details(results, "inference_tli", ood_b)
    write_results(args.out, results)
    if synth_cfg.mode == "relabel":  # (c) > (b) asked of the steering that made (c)'s data, too
        print("== arm (b'): original + relabel steering at inference", flush=True)
        ood_r = run_eval(ckpt_a, ood_dirs, ood_tasks, steering["inference_relabel"])
        results["arms"]["inference_relabel"] = {**{s: arm_a[s] for s in BASE_SUITES}, **success(ood_r)}
        record_details(results, "inference_relabel", ood_r)
        write_results(args.out, results)

    print("== arm (c): original + synthetic, same recipe", flush=True)
    if passes.iterations[0].retrained is None:
        print("no synthetic episode was accepted: arm (c) would be arm (a) retrained on the same data; not run")
        return 0
    ckpt_c = Path(passes.final_checkpoint)
    results["checkpoints"]["synthetic"] = ckpt_c.name
    results["weights_sha256"]["synthetic"] = read_record(ckpt_c).sha256
    in_c, ood_c = run_eval(ckpt_c, list(BASE_SUITES), in_dist), run_eval(ckpt_c, ood_dirs, ood_tasks)
    results["arms"]["synthetic"] = {**success(in_c), **success(ood_c)}
    record_details(results, "synthetic", in_c, ood_c)
    write_results(args.out, results)
    print(headline_markdown(results))
    return 0


# Keyed by composed instruction, summing the compositions of one instruction: a workspace composed
# before compose kept one base pair per scene holds several (§24), and no count may overwrite another.
def yield_counts(compositions) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    for c in compositions:
        counts = out.setdefault(c.instruction, [0, 0])
        counts[0] += c.accepted
        counts[1] += c.attempts
    return out


def rolled_out(compositions) -> dict[str, str]:
    labels: dict[str, list[str]] = {}
    for c in compositions:
        labels.setdefault(c.instruction, []).append(c.lam_label)
    return {k: " / ".join(v) for k, v in labels.items()}


def probe_counts(compositions) -> dict[str, dict[str, list[int]]]:
    out: dict[str, dict[str, list[int]]] = {}
    for c in compositions:
        for p in c.probes:
            counts = out.setdefault(c.instruction, {}).setdefault(f"{p.steering} λ={p.lam}", [0, 0])
            counts[0] += p.accepted
            counts[1] += p.attempts
    return out


def write_results(out: Path, results: dict) -> None:
    """OUT/results.json, OUT/headline.md and OUT/headline.png with the arms finished so far (a stopped run keeps them)."""
    write_atomic(out / "results.json", json.dumps(results, indent=2) + "\n")
    write_atomic(out / "headline.md", headline_markdown(results))
    headline_plot.plot(results, out / "headline.png")


def headline_markdown(results: dict) -> str:
    arms = results["arms"]
    suites = [*BASE_SUITES, *OOD_SUITES]
    lines = ["| arm | " + " | ".join(suites) + " | average |", "|---" * (len(suites) + 2) + "|"]
    for arm, scores in arms.items():
        if not scores:
            lines.append(f"| {arm} | " + " | ".join("—" for _ in suites) + " | — (not run) |")
            continue
        cells = [f"{scores[s]:.0%}" for s in suites]
        lines.append(f"| {arm} | " + " | ".join(cells) + f" | {sum(scores[s] for s in suites) / len(suites):.0%} |")
    modes = sorted({m for arm in results.get("failures", {}).values() for c in arm.values() for m in c})
    if modes:
        lines += ["", "Failed episodes by failure mode (actvla.sim.outcome):", "",
                  "| arm | suite | " + " | ".join(modes) + " |", "|---|---" + "|---:" * len(modes) + "|"]
        lines += [f"| {arm} | {suite} | " + " | ".join(str(c.get(m, 0)) for m in modes) + " |"
                  for arm, per_suite in results["failures"].items() for suite, c in sorted(per_suite.items())]
    lines += per_task_markdown(results.get("per_task", {}))
    passes = results.get("iterations") or [{"yield_counts": results["yield_counts"]}]
    lines += ["", "| composition | " + " | ".join(f"accepted / attempts, pass {i}" for i in range(1, len(passes) + 1)) + " |",
              "|---" + "|---:" * len(passes) + "|"]
    for k in results["yield_counts"]:
        cells = ["{}/{}".format(*p["yield_counts"][k]) if k in p["yield_counts"] else "—" for p in passes]
        lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def per_task_markdown(per_task_arms: dict) -> list[str]:
    """Success per task (rows) and arm (columns); an arm not evaluated on a suite shows —."""
    arms = [a for a, suites in per_task_arms.items() if suites]
    if not arms:
        return []
    rows = sorted({(s, t) for a in arms for s, tasks in per_task_arms[a].items() for t in tasks})
    lines = ["", "| suite | task | " + " | ".join(arms) + " |", "|---|---" + "|---:" * len(arms) + "|"]
    for suite, task in rows:
        cells = [f"{per_task_arms[a][suite][task]:.0%}" if task in per_task_arms[a].get(suite, {}) else "—" for a in arms]
        lines.append(f"| {suite} | {task} | " + " | ".join(cells) + " |")
    return lines


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
