"""The headline comparison's stages, as plain functions the `act-headline` flow runs as tasks.

Every stage is the library's own (train, evaluate, latents, iterate), so a rerun reuses every
checkpoint, latent, synthetic episode and evaluation the manifest already holds.
"""
from __future__ import annotations

import math
from pathlib import Path

from actvla.evaluation import evaluate
from actvla.latents import composition_base_tasks, extract_latents, latents_dir
from actvla.policy.checkpoint import read_record
from actvla.manifest.db import open_manifest
from actvla.policy.train import PARITY_LIMIT, train
from actvla.sim.suites import load_suite, write_subset
from actvla.synthesis.iterate import synthesize_iterations
from actvla.synthesis.plan import base_suite_of
from actvla.teacher import teach
from actvla.workspace import dataset_root
from schemas.config import OriginalsConfig
from schemas.evaluation import EvalPreset, EvaluationReport, SteeringSpec
from schemas.headline import HeadlineConfig
from schemas.policy import CheckpointRecord
from schemas.recording import RecordingConfig
from schemas.steering import TliParams
from schemas.synthesis import IterationsReport, SynthesisConfig


def subset_dir(workspace: Path, name: str) -> Path:
    return Path(workspace) / "suites" / name


def prepare_subsets(cfg: HeadlineConfig) -> list[Path]:
    """Write the config's subsets (`actvla subset`) into the workspace; a rerun finds them in place."""
    return [Path(write_subset(s.source, list(s.tasks), subset_dir(cfg.workspace, s.name)).source) for s in cfg.subsets]


def originals_stages(cfg: HeadlineConfig) -> list[OriginalsConfig]:
    """The originals to record; an entry naming a subset records that subset's directory."""
    subsets = {s.name for s in cfg.subsets}
    return [o.model_copy(update={"suite": str(subset_dir(cfg.workspace, o.suite))}) if o.suite in subsets else o
            for o in cfg.originals]


def training_roots(cfg: HeadlineConfig) -> list[Path]:
    """The scripted originals every arm trains on: the base suites', then the mix's."""
    roots = [dataset_root(cfg.workspace, s, "scripted") for s in (*cfg.base_suites, *cfg.mix)]
    missing = [str(r) for r in roots if not (r / "meta" / "info.json").exists()]
    if missing:
        raise ValueError(f"no scripted originals at {missing}: add them to the headline's originals")
    return roots


def covered_tasks(workspace: Path, suite: str) -> list[str]:
    """The suite's tasks that have originals (the demonstrator covers them), as the dataset names them."""
    import pyarrow.parquet as pq

    tasks = pq.read_table(dataset_root(workspace, suite, "scripted") / "meta" / "tasks.parquet").to_pandas()
    return sorted(str(t) for t in tasks.index)


def evaluated_tasks(cfg: HeadlineConfig) -> tuple[dict[str, list[str]], dict[str, list[str]]]:
    """({base suite: covered tasks}, {OOD suite: its evaluated composed tasks})."""
    in_dist = {s: covered_tasks(cfg.workspace, s) for s in cfg.base_suites}
    ood = {s: [t.instruction for t in load_suite(s).tasks if cfg.ood_tasks is None or t.instruction in cfg.ood_tasks]
           for s in cfg.ood_suites}
    return in_dist, {s: ts for s, ts in ood.items() if ts}


def original_arm(cfg: HeadlineConfig, seed: int) -> CheckpointRecord:
    """Arm (a): the recipe on the originals, one training seed."""
    return train(cfg.workspace, training_roots(cfg), cfg.train_preset, seed, progress=False, num_threads=cfg.threads)


def arm_evaluation(
    cfg: HeadlineConfig, checkpoint: CheckpointRecord, tasks: dict[str, list[str]], preset: EvalPreset,
    steering: SteeringSpec | None = None,
) -> EvaluationReport:
    """One arm on some suites' tasks; refused if the checkpoint was trained on an evaluated scene."""
    names = [t for ts in tasks.values() for t in ts]
    return evaluate(cfg.workspace, Path(checkpoint.path), list(tasks), names, preset, steering, workers=cfg.workers,
                    progress=False)


def inference_steerings(cfg: HeadlineConfig, checkpoint: CheckpointRecord, ood: dict[str, list[str]]) -> dict[str, SteeringSpec]:
    """Arms (b) and (b'): the paper's text-latent steering with (a)'s own latents, and the synthesis's first
    strategy (at each composition's own λ; no arm (b') when it steers nothing)."""
    extract_latents(cfg.workspace, Path(checkpoint.path),
                    composition_base_tasks(cfg.workspace, list(ood), [t for ts in ood.values() for t in ts]))
    latents = latents_dir(cfg.workspace, checkpoint.checkpoint_id)
    out = {"inference_tli": SteeringSpec(strategy=TliParams(), latents_file=latents)}
    first = cfg.synthesis.strategies[0]
    if first.name != "none":
        strategy = first.model_copy(update={"lam": None}) if first.schedule else first
        out["inference_strategy"] = SteeringSpec(strategy=strategy, latents_file=latents if first.uses_latents else None)
    return out


def synthetic_chain(
    cfg: HeadlineConfig, start: CheckpointRecord, synthesis: SynthesisConfig, ood: dict[str, list[str]]
) -> IterationsReport:
    """Arm (c)'s data and checkpoint: `iterations` passes of steer -> filter -> record -> retrain from (a)."""
    return synthesize_iterations(cfg.workspace, Path(start.path), list(ood), synthesis, cfg.iterations,
                                 tasks=[t for ts in ood.values() for t in ts], progress=False,
                                 train_threads=cfg.threads)


def final_checkpoint(chain: IterationsReport) -> CheckpointRecord | None:
    """The chain's last retraining; None when no pass accepted anything (arm (c) would be arm (a))."""
    if chain.iterations[0].retrained is None:
        return None
    return read_record(Path(chain.final_checkpoint))


def teacher_arm(cfg: HeadlineConfig, seed: int, ood: dict[str, list[str]]) -> CheckpointRecord | None:
    """Arm (c'): the recipe on the originals + the camera replays of `cfg.teacher_from`'s accepted synthetic
    episodes of the evaluated composed tasks (actvla.teacher), at most parity per composed task; None without
    a teacher or without a replay."""
    if cfg.teacher_from is None:
        return None
    recording = RecordingConfig(image_size=cfg.train_preset.model.image_size)
    teach(cfg.workspace, cfg.teacher_from, list(ood), recording, progress=False)  # a rerun replays nothing twice
    episodes = teacher_within_parity(cfg.workspace, ood)
    if not episodes:
        return None
    return train(cfg.workspace, [*training_roots(cfg), *episodes], cfg.train_preset, seed, progress=False,
                 num_threads=cfg.threads, episodes=episodes)


def teacher_within_parity(workspace: Path, ood: dict[str, list[str]]) -> dict[Path, list[int]]:
    """{teacher dataset: its first episodes of each evaluated composed task, at most PARITY_LIMIT × the base
    suite's originals per task}: what the parity guard admits, taken in recording order."""
    out = {}
    with open_manifest(workspace, read_only=True) as manifest:
        for suite, tasks in ood.items():
            base = base_suite_of(manifest, suite)
            found = manifest.fetchone(
                "SELECT count(*), count(DISTINCT task) FROM episodes WHERE verdict = 'accepted' AND suite = ? "
                "AND origin IN ('scripted', 'ingested')", [base])
            if not base or not found[0]:
                continue
            cap = math.floor(PARITY_LIMIT * found[0] / found[1])
            rows = manifest.fetchall(
                """SELECT task, dataset_episode_index FROM episodes WHERE origin = 'teacher' AND verdict = 'accepted'
                   AND suite = ? AND list_contains(?, task) ORDER BY task, dataset_episode_index""", [suite, tasks])
            taken: dict[str, list[int]] = {}
            for task, index in rows:
                if len(taken.setdefault(task, [])) < cap:
                    taken[task].append(int(index))
            if taken:
                out[dataset_root(workspace, suite, "teacher")] = sorted(i for t in taken.values() for i in t)
    return out
