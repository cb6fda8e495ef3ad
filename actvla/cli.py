"""`actvla` command line: one subcommand per stage, each working inside `--workspace DIR`."""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from actvla.console import LOGS_DIR, console
from actvla.manifest.db import MANIFEST_FILE, ManifestBusy, open_manifest


THREADS_HELP = ("torch threads {what}: 1 (default) leaves a core to other work; 2 trains ~1.5x faster on an "
                "otherwise idle 2-core machine and far slower beside other work (docs/benchmarks.md, train_samples_per_s)")
STRICT_HELP = ("refuse a BDDL directory that holds a file LIBERO cannot load; by default such files are "
               "reported and left out, and the valid ones are used")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="actvla", description=__doc__)
    p.add_argument("--workspace", type=Path, default=Path("workspace"), help="where datasets, manifest and runs live")
    p.add_argument("--verbose", "-v", action="store_true",
                   help="library output on the console too (encoder statistics, LIBERO's prints, Python warnings); "
                   "it always goes to <workspace>/logs/<command>.log")
    sub = p.add_subparsers(dest="command", required=True)

    o = sub.add_parser("originals", help="record scripted demonstrations of base tasks")
    o.add_argument("--suite", required=True, help="LIBERO suite (libero_goal, libero_spatial) or a BDDL directory")
    o.add_argument("--task", action="append", default=[], help="instruction (repeatable); default: every supported task")
    o.add_argument("--episodes", type=int, default=10, help="accepted episodes wanted per task")
    o.add_argument("--seed", type=int, default=0)
    o.add_argument("--tries-per-init", type=int, default=3,
                   help="attempts in a row at one shipped init state before the next (1: move on at once)")
    o.add_argument("--placements", choices=["auto", "sampled", "perturbed", "shipped"], default="auto",
                   help="where demonstrations start: auto (default) = perturbed shipped scenes for libero_spatial, "
                   "sampled placements elsewhere; shipped = the evaluation's own init states (not held out)")
    o.add_argument("--image-size", type=int, default=128)
    o.add_argument("--no-cameras", action="store_true", help="state-only dataset (fast CPU experiments)")
    o.add_argument("--stock-render", action="store_true", help="render with robosuite's renderer, not the fast profile")
    o.add_argument("--noise-std", type=float, default=None,
                   help="DART: execute the demonstrator's actions with this xyz noise std (action units), record the clean ones")
    o.add_argument("--noise-hold", type=int, default=5, help="steps each noise offset is held (with --noise-std)")
    o.add_argument("--noise-grasp-miss", type=float, default=0.0,
                   help="with --noise-std: probability that an episode's first closing is executed as a miss, "
                   "which the demonstrator recovers from (the recovery becomes labels)")
    o.add_argument("--strict", action="store_true", help=STRICT_HELP)

    co = sub.add_parser("copy-originals", help="seed this workspace with another one's original datasets")
    co.add_argument("--from", dest="source", type=Path, required=True, help="workspace to copy the originals from")

    ig = sub.add_parser("ingest", help="enter your own LeRobot v3 LIBERO dataset as a suite's original demos")
    ig.add_argument("--from", dest="source", type=Path, required=True, help="dataset root (holds meta/ and data/)")
    ig.add_argument("--repo-id", required=True, help="the dataset's name, e.g. someone/libero_goal_demos")
    ig.add_argument("--suite", required=True, help="suite whose tasks the episodes show, e.g. libero_goal")
    ig.add_argument("--reingest", action="store_true",
                    help="replace a different dataset ingested into this suite before (and its episode rows)")
    ig.add_argument("--register-unknown-tasks", action="store_true",
                    help="enter instructions the suite lacks as new tasks (without a BDDL file) instead of refusing")

    ss = sub.add_parser("subset", help="a suite of chosen tasks of a LIBERO suite, as a BDDL directory")
    ss.add_argument("--from", dest="source", required=True, help="LIBERO suite, e.g. libero_90")
    ss.add_argument("--task", action="append", required=True, help="BDDL name or instruction (repeatable)")
    ss.add_argument("--out", type=Path, required=True, help="directory to write; its name is the suite's name")

    c = sub.add_parser("compose", help="compose new tasks by re-pairing base objects and targets")
    c.add_argument("--suite", action="append", default=[], help="base suite (repeatable), e.g. libero_goal")
    c.add_argument("--from-table", help="declared compositions in the format of pairs.csv, or 'reference': the "
                   "reference OOD tasks (libero_goal_ood, libero_spatial_ood) the package ships")
    c.add_argument("--strict", action="store_true", help=STRICT_HELP)

    t = sub.add_parser("train", help="behaviour cloning on the workspace's datasets")
    t.add_argument("--preset", default="default", help="smoke | default | paper")
    t.add_argument("--dataset", action="append", type=Path, default=[],
                   help="LeRobot dataset root (repeatable); default: the workspace's originals (scripted, ingested)")
    t.add_argument("--with-synthetic", action="store_true",
                   help="also train on the workspace's synthetic datasets (arm (c); kept at parity with their originals)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a preset field (repeatable), e.g. steps=5000, model.position_bands=0, name=wide")
    t.add_argument("--allow-imbalance", action="store_true",
                   help="mix in synthetic data above parity with (or without) its base suite's originals")
    t.add_argument("--threads", type=int, default=1, help=THREADS_HELP.format(what="while training"))

    e = sub.add_parser("evaluate", help="LIBERO-protocol evaluation of a checkpoint")
    e.add_argument("--suite", action="append", required=True, help="suite name or BDDL directory (repeatable)")
    e.add_argument("--task", action="append", default=None, help="instruction (repeatable); default: all tasks")
    e.add_argument("--preset", default="default", help="smoke | default | paper1 | paper (schemas.evaluation)")
    e.add_argument("--checkpoint", type=Path, help="checkpoint directory; default: the newest in the manifest")
    e.add_argument("--workers", type=int, default=2)
    e.add_argument("--envs-per-worker", type=int, default=1,
                   help="episodes of a task each worker steps in lockstep, one batched policy forward per query "
                   "(pays off for a policy whose forward costs more than the physics)")
    e.add_argument("--n-execute", type=int, default=None,
                   help="actions executed before re-planning (1..chunk_len); default: the checkpoint's")
    _strategy_arguments(e, "steer the composed tasks at inference (arm b) with one strategy; default: none "
                        "(the plain policy). Strategies that read text latents use the checkpoint's (`actvla latents`)")
    e.add_argument("--allow-scene-overlap", action="store_true",
                   help="score a checkpoint trained on episodes that start from evaluated scenes (the report counts them)")

    lt = sub.add_parser("latents", help="mean text latents of the base tasks the compositions use")
    lt.add_argument("--ood-suite", action="append", default=None, help="composed suite by name, e.g. libero_goal_ood (repeatable); default: all")
    lt.add_argument("--task", action="append", default=None, help="composed instruction (repeatable); default: all")
    lt.add_argument("--checkpoint", type=Path, help="checkpoint directory; default: the newest in the manifest")

    _synthesis_arguments(sub.add_parser("synthesize", help="steered rollouts on composed tasks, filtered and recorded at parity"))
    it = sub.add_parser("iterate", help="synthesize, retrain the checkpoint's recipe on the accepted rollouts, "
                        "synthesize with the retrained one, ... until parity")
    _synthesis_arguments(it)
    it.add_argument("--iterations", type=int, default=3, help="passes at most (each: latents, synthesize, retrain)")
    it.add_argument("--threads", type=int, default=1, help=THREADS_HELP.format(what="of each retraining"))
    it.add_argument("--allow-imbalance", action="store_true",
                    help="retrain even when the chain's synthetic episodes exceed parity with the base suite's originals")
    it.add_argument("--lerobot-train", action="append", default=[], metavar="KEY=VALUE",
                    help="a LeRobot checkpoint's retraining (lerobot-train with its own train_config.json): depart "
                    "from that recipe in one field (repeatable), e.g. steps=2000, batch_size=4, policy.optimizer_lr=1e-5")

    tc = sub.add_parser("teach", help="teacher data: another workspace's accepted policy rollouts of composed tasks, "
                        "replayed with both cameras (origin teacher, never counted as synthetic)")
    tc.add_argument("--from", dest="source", type=Path, required=True,
                    help="workspace whose accepted synthetic episodes (driven by a policy) are replayed")
    tc.add_argument("--ood-suite", action="append", required=True, help="composed suite by name (repeatable)")
    tc.add_argument("--image-size", type=int, default=64, help="camera images, pixels per side (both cameras)")
    tc.add_argument("--stock-render", action="store_true", help="render with robosuite's renderer, not the fast profile")

    a = sub.add_parser("audit", help="parity and per-task episode counts from the manifest")
    a.add_argument("--json", action="store_true", help="machine-readable output")
    a.add_argument("--checkpoint", type=Path, action="append", default=None,
                   help="a published checkpoint (actvla publish), repeatable: its listed training scenes against the "
                   "evaluation scenes of --suite, instead of the workspace's manifest")
    a.add_argument("--suite", action="append", default=None,
                   help="with --checkpoint: a packaged suite to hold it against (repeatable; default: the headline's "
                   "libero_goal, libero_spatial, libero_goal_ood, libero_spatial_ood)")

    pu = sub.add_parser("publish", help="a checkpoint for another machine: its files and its training episodes' scenes, "
                        "so evaluate's held-out check works without this workspace")
    pu.add_argument("--checkpoint", type=Path, required=True, help="checkpoint directory (trained in this workspace)")
    pu.add_argument("--out", type=Path, required=True, help="directory to copy it into, as OUT/<checkpoint id>/")

    return p


def _noise(args: argparse.Namespace):
    from schemas.config import ActionNoise

    if args.noise_std is None:
        if args.noise_grasp_miss:
            raise ValueError("--noise-grasp-miss perturbs DART-noised demonstrations: add --noise-std (e.g. 0.15)")
        return None
    return ActionNoise(translation_std=args.noise_std, hold_steps=args.noise_hold, grasp_miss=args.noise_grasp_miss)


def _audit_published(checkpoints: list[Path], suites, as_json: bool) -> int:
    """Each checkpoint on its own: a bad one is reported on stderr, the others are still audited."""
    from actvla.audit import audit_published

    reports, failed = [], 0
    for c in checkpoints:
        try:
            reports.append(audit_published(c, suites))
        except (ValueError, FileNotFoundError) as exc:
            print(f"actvla audit: error: {c}: {exc}", file=sys.stderr)
            failed += 1
    if as_json:
        print(json.dumps([r.model_dump() for r in reports], indent=2))
    else:
        print("\n".join(r.as_text() for r in reports), end="")
    return 2 if failed else 0


def _synthesis_arguments(sy: argparse.ArgumentParser) -> None:
    sy.add_argument("--ood-suite", action="append", required=True, help="composed suite by name, e.g. libero_goal_ood (repeatable)")
    sy.add_argument("--task", action="append", default=None, help="composed instruction (repeatable); default: all")
    sy.add_argument("--checkpoint", type=Path, help="checkpoint directory; default: the newest in the manifest")
    pick = _strategy_arguments(sy, "the steering strategy every attempt uses (default: tli)")
    pick.add_argument("--probe", metavar="NAME[:KEY=VALUE...],NAME...",
                      help="probe these strategies per composition on the same starts and roll out the better yield "
                      "(a tie: the first listed), e.g. tli,relabel,none or relabel,relabel:backdrop=true,none; "
                      "--set applies to each probed strategy that has the parameter")
    sy.add_argument("--max-attempts", type=int, default=400, help="attempt budget per composition and checkpoint")
    sy.add_argument("--seed", type=int, default=0,
                    help="env seed of attempt 0 (attempt k: seed + k); another seed rolls out from other starts")
    sy.add_argument("--workers", type=int, default=2)
    frames = sy.add_mutually_exclusive_group()
    frames.add_argument("--no-cameras", action="store_true", help="record state-only episodes (for state-only originals)")
    frames.add_argument("--image-size", type=int, default=None,
                        help="record both cameras at this size, the originals' (e.g. 64 for the camera recipe's); "
                        "default 128")


def _strategy_arguments(p: argparse.ArgumentParser, what: str):
    """--strategy NAME and --set strategy.KEY=VALUE (schemas.steering); returns their exclusive group."""
    from schemas.steering import PARAMS  # the names actvla.steering registers (its import is heavy: not for --help)

    lines = "; ".join(f"{name}: {model.__doc__.strip().splitlines()[0].rstrip('.')}" for name, model in PARAMS.items())
    pick = p.add_mutually_exclusive_group()
    pick.add_argument("--strategy", choices=list(PARAMS), help=f"{what}. Strategies (docs/strategies.md): {lines}")
    p.add_argument("--set", dest="settings", action="append", default=[], metavar="strategy.KEY=VALUE",
                   help="a strategy parameter (repeatable), e.g. strategy.lam=24, strategy.scale=2, "
                   "strategy.layers=1,2, strategy.backdrop=true, strategy.grasp_map=ab")
    return pick


def _strategies(args: argparse.Namespace, default: str) -> tuple:
    """The strategies that --strategy or --probe and --set name."""
    from schemas.steering import parse_settings, probe_list, strategy_named

    settings = parse_settings(args.settings)
    if getattr(args, "probe", None):
        return probe_list(args.probe, settings)
    return (strategy_named(args.strategy or default, settings),)


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    had_workspace, had_manifest = args.workspace.exists(), (args.workspace / MANIFEST_FILE).exists()
    status = 1  # what an unexpected exception leaves
    try:
        with console(args.workspace, args.command, verbose=args.verbose):
            status = _dispatch(args)
    except (ValueError, FileNotFoundError, PermissionError, ManifestBusy) as exc:
        print(f"actvla {args.command}: error: {exc}", file=sys.stderr)
        status = 2
    except KeyboardInterrupt:  # Ctrl-C is how a researcher stops a stage: a sentence, not a traceback
        print(f"actvla {args.command}: interrupted; what it wrote before is consistent and kept, and the same "
              "command run again continues from it", file=sys.stderr)
        status = 130
    finally:
        if status != 0 and not had_manifest:
            _undo_empty_workspace(args.workspace, had_workspace)
    return status


def _undo_empty_workspace(workspace: Path, had_workspace: bool) -> None:
    """After a failed command: remove the manifest it created if it holds no rows, and the workspace
    directory if the command created it and nothing else is in it (a stage that recorded rows before
    failing keeps them)."""
    if (workspace / MANIFEST_FILE).exists():
        open_manifest(workspace).discard_if_empty()
    if not had_workspace and workspace.is_dir() and all(p.name == LOGS_DIR for p in workspace.iterdir()):
        shutil.rmtree(workspace / LOGS_DIR, ignore_errors=True)  # the failed command's log
        workspace.rmdir()


def _dispatch(args: argparse.Namespace) -> int:
    if args.command == "originals":
        from actvla.originals import run_originals
        from actvla.sim.suites import report_bddl_files
        from schemas.config import OriginalsConfig
        from schemas.recording import RecordingConfig

        report_bddl_files([args.suite], strict=args.strict)
        recording = RecordingConfig(
            image_size=args.image_size,
            cameras=() if args.no_cameras else RecordingConfig().cameras,
            render_profile="stock" if args.stock_render else "fast",
        )
        report = run_originals(
            OriginalsConfig(
                workspace=args.workspace, suite=args.suite, tasks=args.task, episodes=args.episodes,
                seed=args.seed, tries_per_init=args.tries_per_init, recording=recording,
                placements=args.placements,
                noise=_noise(args),
            )
        )
        print(report.as_table())
        return 0
    if args.command == "copy-originals":
        from actvla.copy_originals import copy_originals

        print(copy_originals(args.source, args.workspace).as_table())
        return 0
    if args.command == "ingest":
        from actvla.recording.ingest import ingest_lerobot_dataset

        result = ingest_lerobot_dataset(args.source, args.repo_id, args.workspace, args.suite, reingest=args.reingest,
                                        register_unknown_tasks=args.register_unknown_tasks)
        print(result.summary())
        return 0
    if args.command == "subset":
        from actvla.sim.suites import write_subset

        suite = write_subset(args.source, args.task, args.out)
        print(f"suite {suite.name} ({len(suite.tasks)} tasks) at {args.out}: record it with --suite {args.out}")
        return 0
    if args.command == "compose":
        from actvla.compose import compose
        from actvla.sim.suites import report_bddl_files

        if not args.suite and args.from_table is None:
            raise ValueError("give at least one --suite (e.g. --suite libero_goal) or --from-table FILE")
        report_bddl_files(args.suite, strict=args.strict)
        report = compose(args.workspace, args.suite, args.from_table)
        print(report.as_text())
        return 0
    if args.command == "train":
        from actvla.policy.train import train
        from actvla.workspace import dataset_roots
        from schemas.pipeline import ORIGINAL_ORIGINS, WITH_SYNTHETIC
        from schemas.policy import get_preset, with_overrides

        if args.dataset and args.with_synthetic:
            raise ValueError("--with-synthetic adds the workspace's synthetic datasets to its originals; "
                             "with --dataset, list the synthetic roots you want as --dataset too")
        preset = with_overrides(get_preset(args.preset), args.set) if args.set else args.preset
        roots = args.dataset or dataset_roots(args.workspace, WITH_SYNTHETIC if args.with_synthetic else ORIGINAL_ORIGINS)
        print("training on " + ", ".join(str(r) for r in roots), flush=True)
        record = train(args.workspace, roots, preset, args.seed, allow_imbalance=args.allow_imbalance,
                       num_threads=args.threads)
        print(f"checkpoint {record.checkpoint_id} at {record.path} (sha256 {record.sha256[:12]}, loss {record.final_loss:.4f})")
        return 0
    if args.command == "evaluate":
        from actvla.evaluation import evaluate
        from actvla.latents import latents_dir
        from actvla.manifest.checkpoints import newest_checkpoint
        from actvla.policy.checkpoint import read_record
        from schemas.evaluation import EvalPreset, SteeringSpec, get_eval_preset

        if args.settings and not args.strategy:
            raise ValueError("--set strategy.KEY=VALUE sets a strategy's parameters: name the strategy with --strategy")
        strategy, = _strategies(args, "none")
        checkpoint = args.checkpoint or newest_checkpoint(args.workspace)
        preset = get_eval_preset(args.preset)
        if args.n_execute is not None:
            preset = EvalPreset.model_validate({**preset.model_dump(), "n_execute": args.n_execute})
        steering = None
        if strategy.name != "none":
            latents = latents_dir(args.workspace, read_record(checkpoint).checkpoint_id) if strategy.uses_latents else None
            steering = SteeringSpec(strategy=strategy, latents_file=latents)
        report = evaluate(args.workspace, checkpoint, args.suite, args.task, preset, steering, workers=args.workers,
                          allow_scene_overlap=args.allow_scene_overlap, envs_per_worker=args.envs_per_worker)
        print((report.run_dir / "results.md").read_text())
        return 0
    if args.command == "latents":
        from actvla.latents import composition_base_tasks, extract_latents
        from actvla.manifest.checkpoints import newest_checkpoint
        from actvla.workspace import composed_suite_name

        suites = None if args.ood_suite is None else [composed_suite_name(args.workspace, s) for s in args.ood_suite]
        checkpoint = args.checkpoint or newest_checkpoint(args.workspace)
        bases = composition_base_tasks(args.workspace, suites, args.task)
        for r in extract_latents(args.workspace, checkpoint, bases):
            print(f"{r.latent_id}  {r.suite}: {r.instruction}  ({len(r.episodes)} episodes, {r.frames} frames) → {r.path}")
        return 0
    if args.command in ("synthesize", "iterate"):
        from actvla.manifest.checkpoints import newest_checkpoint
        from actvla.synthesis import synthesize
        from actvla.synthesis.iterate import synthesize_iterations
        from actvla.workspace import composed_suite_name
        from schemas.lerobot import LeRobotRetrainConfig
        from schemas.recording import STATE_ONLY, RecordingConfig
        from schemas.synthesis import SynthesisConfig

        # neither --no-cameras nor --image-size: the recording is left unset, so a LeRobot checkpoint's is derived
        recording = ({"recording": STATE_ONLY} if args.no_cameras else
                     {"recording": RecordingConfig(image_size=args.image_size)} if args.image_size else {})
        cfg = SynthesisConfig(strategies=_strategies(args, "tli"), max_attempts=args.max_attempts, seed=args.seed,
                              workers=args.workers, **recording)
        suites = [composed_suite_name(args.workspace, s) for s in args.ood_suite]
        checkpoint = args.checkpoint or newest_checkpoint(args.workspace)
        if args.command == "synthesize":
            report = synthesize(args.workspace, checkpoint, suites, cfg, tasks=args.task)
        else:
            lerobot = LeRobotRetrainConfig.from_arguments(args.lerobot_train)
            report = synthesize_iterations(args.workspace, checkpoint, suites, cfg, args.iterations, tasks=args.task,
                                           train_threads=args.threads, allow_imbalance=args.allow_imbalance,
                                           lerobot=lerobot)
        print(report.as_table())
        return 0
    if args.command == "teach":
        from actvla.teacher import teach
        from schemas.recording import RecordingConfig

        recording = RecordingConfig(image_size=args.image_size, render_profile="stock" if args.stock_render else "fast")
        report = teach(args.workspace, args.source, args.ood_suite, recording)
        print(report.as_table())
        return 0
    if args.command == "audit":
        from actvla.audit import HEADLINE_SUITES, audit

        if args.suite and not args.checkpoint:
            raise ValueError("--suite chooses what a published --checkpoint is held against; the workspace audit "
                             "covers every suite its manifest evaluated: add --checkpoint DIR or drop --suite")
        if args.checkpoint:
            return _audit_published(args.checkpoint, args.suite or HEADLINE_SUITES, args.json)
        result = audit(args.workspace)
        print(result.model_dump_json(indent=2) if args.json else result.as_text())
        return 0
    if args.command == "publish":
        from actvla.publish import TRAINING_SCENES_FILE, publish_checkpoint

        target = publish_checkpoint(args.workspace, args.checkpoint, args.out)
        print(f"published {target} (weights, config, record and {TRAINING_SCENES_FILE}): score it anywhere with "
              f"`actvla evaluate --checkpoint {target} --suite ...`")
        return 0
    raise AssertionError(args.command)


if __name__ == "__main__":
    sys.exit(main())
