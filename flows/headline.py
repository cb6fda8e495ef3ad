"""Flow `act-headline`: every arm of the headline comparison, per training seed, from one run.

    originals -> compose (reference) -> per seed: train (a) -> evaluate (a)
                                                -> inference-steered (b), (b') on the OOD suites
                                                -> [latents -> synthesize -> retrain] x iterations -> evaluate (c)
                                                -> the same chain with text-latent steering only -> evaluate (c-tli)
                                                -> [teach -> train on originals + camera replays] -> evaluate (c')
              -> results.json, headline.md, headline.png (`<workspace>/headline/`) and Prefect artifacts

Arms are scored on held-out scenes only (actvla.evaluation.scenes refuses anything else). Every stage is
idempotent through the manifest, so a killed run resumes and a finished one repeats nothing.
Without a server: `python -m flows.headline --preset paper` (what `make headline` runs).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from prefect import flow
from prefect.artifacts import create_markdown_artifact

from actvla.headline.results import headline_markdown
from actvla.headline.run import evaluated_tasks, final_checkpoint, originals_stages
from flows._runtime import ephemeral_settings
from flows.compose import compose_flow
from flows.originals import originals
from schemas.headline import PRESETS, HeadlineConfig
from schemas.pipeline import ComposeConfig
from tasks.headline import (
    arm_evaluation, inference_steerings, original_checkpoint, results_files, subsets, synthetic_chain,
    teacher_checkpoint,
)


@flow(name="act-headline")
def act_headline(config: HeadlineConfig = HeadlineConfig(), command: str = "") -> dict:
    """The headline comparison on one workspace; returns results.json's content."""
    cfg = config.model_copy(update={"workspace": config.workspace.resolve()})
    subsets(cfg)
    for stage in originals_stages(cfg):
        originals(stage)
    compose_flow(cfg.workspace, ComposeConfig(suites=cfg.base_suites, from_table="reference"))
    in_dist, ood = evaluated_tasks(cfg)
    command = command or f"act-headline preset {cfg.preset}"
    arms: dict[int, dict[str, list]] = {}
    chains: dict[int, dict] = {}
    for seed in cfg.training_seeds:
        a = original_checkpoint(cfg, seed)
        arms[seed] = {"original": [arm_evaluation(cfg, a, in_dist, cfg.evaluation), arm_evaluation(cfg, a, ood, cfg.evaluation)]}
        results_files(cfg, arms, chains, command)  # after each arm: what ran so far, for a reader of a long run
        for arm, steering in inference_steerings(cfg, a, ood).items():
            arms[seed][arm] = [arm_evaluation(cfg, a, ood, cfg.inference_evaluation, steering)]
            results_files(cfg, arms, chains, command)
        chains[seed] = {}
        for arm, synthesis in (("synthetic", cfg.synthesis), ("synthetic_tli", cfg.tli_synthesis)):
            if synthesis is None:
                continue
            chains[seed][arm] = synthetic_chain(cfg, a, synthesis, ood)
            c = final_checkpoint(chains[seed][arm])
            if c is not None:
                arms[seed][arm] = [arm_evaluation(cfg, c, in_dist, cfg.evaluation), arm_evaluation(cfg, c, ood, cfg.evaluation)]
            results_files(cfg, arms, chains, command)
        teacher = teacher_checkpoint(cfg, seed, ood)
        if teacher is not None:
            arms[seed]["synthetic_teacher"] = [arm_evaluation(cfg, teacher, in_dist, cfg.evaluation),
                                               arm_evaluation(cfg, teacher, ood, cfg.evaluation)]
            results_files(cfg, arms, chains, command)
    results = results_files(cfg, arms, chains, command)
    create_markdown_artifact(key="act-headline", markdown=headline_markdown(results), description=f"preset {cfg.preset}")
    return results


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flows.headline", description="run act-headline without a server")
    p.add_argument("--preset", choices=list(PRESETS), default="paper")
    p.add_argument("--workspace", type=Path, default=Path("workspace"))
    args = p.parse_args(argv)
    config = HeadlineConfig(preset=args.preset, workspace=args.workspace)
    with ephemeral_settings():
        results = act_headline(config, command=f"python -m flows.headline --preset {args.preset}")
    print(headline_markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
