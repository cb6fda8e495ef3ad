"""Iterated synthesis: steer a checkpoint, retrain its recipe on its data plus the accepted rollouts, steer the new one.

The paper synthesizes once. On our CPU policy one pass from originals yields a handful of
accepted rollouts, and a policy retrained on them composes what they show far more often
(notebook/results.md §14: 2 demos of a composition -> 15 of 24 accepted at the next pass). An
iteration is: latents of its checkpoint, `synthesize` up to parity (the target counts the
chain's accepted episodes: its start's and iterations 1..i's, not another chain's in the same
dataset; the budget counts this checkpoint's attempts, from starts no earlier iteration used),
then the starting checkpoint's recipe and seed retrained on its datasets plus the rollouts accepted
from the checkpoints this chain steered so far (iterations 1..i, nobody else's; with its steering: a
relabel chain and a text-latent chain from one start keep apart). Iterations stop
at parity, after one that accepts nothing, or when they run out. With strategy 'none' the passes roll
out unsteered (self-training through the filter alone: the ablation of steering). A rerun from the same
checkpoint replays the chain: each iteration finds its attempts recorded and its retraining
trained (matched by the episodes it took, since later iterations have grown the synthetic
dataset), so it repeats no rollout and no training, and goes on where the chain stopped.

A LeRobot checkpoint (a `lerobot:` spec, actvla.policy.lerobot_vla) is retrained with LeRobot's own
trainer instead: lerobot-train with its train_config.json, from its weights, on the dataset it was
trained on plus the chain's accepted rollouts (actvla.policy.lerobot_vla.training); the next pass
steers the result under the start spec's options.
"""
from __future__ import annotations

from pathlib import Path
from typing import Sequence

from actvla.latents import composition_base_tasks, extract_latents
from actvla.manifest.checkpoints import list_checkpoints
from actvla.manifest.db import open_manifest
from actvla.manifest.synthesis import accepted_rollouts_of
from actvla.policy.checkpoint import read_record
from actvla.policy.lerobot_vla import parse_spec
from actvla.policy.lerobot_vla.training import recipe_of as lerobot_recipe_of, retrain as lerobot_retrain, spec_like
from actvla.policy.train import train
from actvla.synthesis.lam import steerings
from actvla.synthesis.run import synthesize
from actvla.synthesis.worker import ORIGIN
from actvla.workspace import dataset_root
from schemas.lerobot import LeRobotRetrainConfig
from schemas.policy import CheckpointRecord, TrainPreset
from schemas.synthesis import (
    ChainRetraining, IterationsReport, LatentConfig, SynthesisConfig, SynthesisIteration, SynthesisReport, TargetScope,
)


def synthesize_iterations(
    workspace: Path, checkpoint_dir: Path, ood_suites: Sequence[str], cfg: SynthesisConfig, iterations: int,
    *, tasks: Sequence[str] | None = None, latents: LatentConfig = LatentConfig(), progress: bool = True,
    train_threads: int = 1, allow_imbalance: bool = False, lerobot: LeRobotRetrainConfig = LeRobotRetrainConfig(),
) -> IterationsReport:
    """Up to `iterations` passes of synthesize -> retrain, starting from the checkpoint at `checkpoint_dir` (a
    directory, or a `lerobot:` spec).

    `train_threads`: torch threads of each retraining (`actvla.policy.train.train`'s num_threads);
    `allow_imbalance`: retrain above parity (`actvla.policy.train.check_parity`), which is refused otherwise;
    `lerobot`: a LeRobot checkpoint's departures from its own recipe (none by default)."""
    if iterations < 1:
        raise ValueError(f"iterations is {iterations}: ask for at least 1 (one synthesis, one retraining)")
    workspace = Path(workspace)
    start = read_record(checkpoint_dir)
    spec = parse_spec(checkpoint_dir)
    if spec is None:
        recipe_of(start)  # refuse a start that cannot be retrained before any rollout
    else:
        lerobot_recipe_of(spec.directory, lerobot)  # its train_config.json and training dataset, the overrides
    current, done, steered = Path(checkpoint_dir), [], []
    for i in range(1, iterations + 1):
        record = read_record(current)
        steered.append(record.sha256)
        if progress:
            what = f"rolling out ({', '.join(s.name for s in cfg.strategies)})"
            print(f"iteration {i} of {iterations}: {what} checkpoint {record.checkpoint_id}", flush=True)
        if cfg.uses_latents:
            extract_latents(workspace, current, composition_base_tasks(workspace, ood_suites, tasks), latents)
        scope = chain_scope(workspace, start, ood_suites, steered, steerings(cfg))
        report = synthesize(workspace, current, ood_suites, iteration_config(cfg, i, scope), tasks=tasks,
                            progress=progress)
        if progress:
            print(report.as_table(), flush=True)  # this iteration's yield and failure modes, before the retraining
        if sum(c.accepted for c in report.compositions) == 0:
            done.append(SynthesisIteration(iteration=i, checkpoint_id=record.checkpoint_id, synthesis=report, retrained=None))
            return IterationsReport(iterations=tuple(done), stopped="no_yield", final_checkpoint=str(current))
        retraining = retrain_chain(workspace, start, ood_suites, steered, report, progress=progress,
                                   num_threads=train_threads, allow_imbalance=allow_imbalance, steerings=steerings(cfg),
                                   start_spec=checkpoint_dir, lerobot=lerobot)
        if retraining.recorded and progress:
            print(f"iteration {i}: its retraining is recorded, {retraining.checkpoint.checkpoint_id}", flush=True)
        done.append(SynthesisIteration(iteration=i, checkpoint_id=record.checkpoint_id, synthesis=report,
                                       retrained=retraining.checkpoint.checkpoint_id))
        current = Path(retraining.checkpoint.path if spec is None else spec_like(retraining.checkpoint.path, spec))
        if retraining.at_target:
            return IterationsReport(iterations=tuple(done), stopped="parity", final_checkpoint=str(current))
    return IterationsReport(iterations=tuple(done), stopped="iterations", final_checkpoint=str(current))


def iteration_config(cfg: SynthesisConfig, iteration: int, scope: TargetScope | None) -> SynthesisConfig:
    """Iteration i's attempts start where iteration i-1's budget ended (seed + (i-1) * max_attempts),
    and its targets count the chain's rollouts only (`scope`, from `chain_scope`; None: the whole dataset).

    A checkpoint's attempts k < max_attempts, so no two iterations roll out from the same env seed
    and init state: a policy retrained on iteration 1's accepted rollouts is not steered again from
    the very starts it was trained on, and the dataset gains new starts rather than near-copies."""
    return cfg.model_copy(update={"seed": cfg.seed + (iteration - 1) * cfg.max_attempts, "target_scope": scope})


def chain_scope(
    workspace: Path, start: CheckpointRecord, ood_suites: Sequence[str], steered: Sequence[str],
    how: Sequence[str] = (),
) -> TargetScope:
    """What a chain's targets count: the rollouts accepted from the checkpoints it steered (`steered`,
    sha256s of iterations 1..i) with its steering keys (`how`, `actvla.synthesis.lam.steerings`; () = any)
    and the synthetic episodes of `ood_suites` its start was trained on.

    Not the whole synthetic dataset: another chain in the workspace (another start, another recipe)
    records into it too, and its rollouts neither train this chain's retraining nor stop its synthesis;
    nor later iterations' rollouts, which a rerun finds recorded when it replays iteration i."""
    workspace = Path(workspace).resolve()
    synthetic = {dataset_root(workspace, s, ORIGIN).resolve() for s in ood_suites}
    held = tuple(
        (Path(d.root).resolve().relative_to(workspace).as_posix(), index)
        for d in start.datasets if Path(d.root).resolve() in synthetic for index in d.episodes
    )
    return TargetScope(checkpoints=tuple(steered), steerings=tuple(how), episodes=held)


def retrain_chain(
    workspace: Path, start: CheckpointRecord, ood_suites: Sequence[str], steered: Sequence[str],
    synthesis: SynthesisReport, *, progress: bool = True, num_threads: int = 1, allow_imbalance: bool = False,
    steerings: Sequence[str] = (), start_spec: Path | str | None = None,
    lerobot: LeRobotRetrainConfig = LeRobotRetrainConfig(),
) -> ChainRetraining:
    """`start`'s recipe and seed on its datasets plus the OOD suites' rollouts accepted from the `steered`
    checkpoints under the chain's `steerings` (sha256s and keys: this chain's, nobody else's; () = any
    steering), or that retraining found when a rerun trained it.

    `synthesis`: the pass just run, with the chain's scope (`iteration_config`), so its `at_target`
    says whether the chain is at parity; the retraining takes at most each composition's target of the
    chain's rollouts (`within_targets`).

    A LeRobot `start` (`start_spec`: its spec, whose options the retraining keeps; default its directory)
    is retrained by lerobot-train with its own train_config.json and `lerobot`'s overrides, from its
    weights, on its training dataset plus those rollouts (actvla.policy.lerobot_vla.training); the
    parity guard of our trainer does not apply, the rollouts are still capped at the targets."""
    with open_manifest(workspace) as m:
        chain = within_targets(accepted_rollouts_of(m, ood_suites, steered, steerings),
                               {o.composition_id: o.target for o in synthesis.compositions})
    spec = parse_spec(start_spec if start_spec is not None else start.path)
    if spec is not None:
        synthetic: dict[Path, list[int]] = {}
        for _, root, index in chain:
            synthetic.setdefault((Path(workspace) / root).resolve(), []).append(index)
        result = lerobot_retrain(workspace, spec, synthetic, lerobot, progress=progress, num_threads=num_threads)
        return ChainRetraining(checkpoint=result.record, recorded=result.recorded, at_target=synthesis.at_target)
    data, episodes = iteration_data(workspace, start, chain)
    found = recorded_retraining(workspace, start, ood_suites, episodes)
    checkpoint = found or train(workspace, data, recipe_of(start), start.seed, progress=progress,
                                num_threads=num_threads, allow_imbalance=allow_imbalance, episodes=episodes)
    return ChainRetraining(checkpoint=checkpoint, recorded=found is not None, at_target=synthesis.at_target)


def within_targets(chain: Sequence[tuple[str, str, int]], targets: dict[str, int]) -> list[tuple[str, str, int]]:
    """The chain's rollouts (composition, root, index), at most a composition's target of them, the first
    recorded: a round of lockstep envs or a probe overshoots a target, and a retraining takes the method's
    parity (≈ a base task's originals per composition), not what a round happened to accept."""
    kept: list[tuple[str, str, int]] = []
    taken: dict[str, int] = {}
    for row in chain:
        taken[row[0]] = taken.get(row[0], 0) + 1
        if taken[row[0]] <= targets.get(row[0], taken[row[0]]):
            kept.append(row)
    return kept


def recipe_of(record: CheckpointRecord) -> TrainPreset:
    """The recipe a checkpoint was trained with, which every iteration repeats unchanged."""
    if record.recipe is None:
        raise ValueError(
            f"checkpoint {record.checkpoint_id} does not record its recipe (written before checkpoints did): "
            f"retrain it with `actvla train` (preset {record.preset!r}, the same --set overrides) and start from that one"
        )
    return record.recipe


def iteration_data(
    workspace: Path, start: CheckpointRecord, chain: Sequence[tuple[str, str, int]]
) -> tuple[list[Path], dict[Path, list[int]]]:
    """(dataset roots, their synthetic episodes) of a retraining: the starting checkpoint's datasets plus
    the chain's accepted rollouts so far (`accepted_rollouts_of` of the checkpoints it steered).

    A start that is itself a retraining already took episodes of a synthetic dataset the chain
    records into: the retraining takes those and the chain's, not the chain's alone."""
    own = {Path(d.root): d.episodes for d in start.datasets}
    added: dict[Path, set[int]] = {}
    for _, root, index in chain:
        added.setdefault((Path(workspace) / root).resolve(), set()).add(index)
    episodes = {root: sorted(set(own.get(root, ())) | indices) for root, indices in added.items()}
    return list(dict.fromkeys(list(own) + sorted(episodes))), episodes


def recorded_retraining(
    workspace: Path, start: CheckpointRecord, ood_suites: Sequence[str], episodes: dict[Path, list[int]]
) -> CheckpointRecord | None:
    """The retraining of `start` on its datasets plus exactly these synthetic episodes, if one was trained.

    Matched by episode indices, not by id: the id hashes the synthetic dataset's content, which
    grows as later iterations record (its episodes are appended, never rewritten)."""
    own = {Path(d.root): d for d in start.datasets}
    for row in retrainings_of(workspace, start, ood_suites):
        slices = {Path(d.root): d for d in row.datasets}
        if set(slices) != set(own) | set(episodes) or any(slices[r] != d for r, d in own.items() if r not in episodes):
            continue
        if all(sorted(slices[r].episodes) == sorted(e) for r, e in episodes.items()):
            return row
    return None


def retrainings_of(workspace: Path, start: CheckpointRecord, ood_suites: Sequence[str]) -> list[CheckpointRecord]:
    """Checkpoints here that iterations from `start` trained: its recipe and seed on its datasets plus
    synthetic ones of `ood_suites` (the candidates `recorded_retraining` matches a rerun against).

    A start that is itself a retraining holds a synthetic dataset already, so a retraining of it
    may add episodes to one of its roots rather than a root: it takes at least the start's episodes
    of every root, and more only of those synthetic datasets."""
    own = {Path(d.root): set(d.episodes) for d in start.datasets}
    synthetic = {dataset_root(workspace, s, ORIGIN).resolve() for s in ood_suites}
    with open_manifest(workspace) as m:
        rows = list_checkpoints(m)
    found = []
    for row in rows:
        taken = {Path(d.root): set(d.episodes) for d in row.datasets}
        grown = {root for root, episodes in taken.items() if episodes != own.get(root)}
        if row.checkpoint_id == start.checkpoint_id or row.seed != start.seed or not grown or not grown <= synthetic:
            continue
        if any(not episodes <= taken.get(root, set()) for root, episodes in own.items()):
            continue
        if not Path(row.path).is_dir() or read_record(Path(row.path)).recipe != start.recipe:
            continue
        found.append(row)
    return found
