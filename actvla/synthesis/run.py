"""The synthesis stage: steered rollouts of composed tasks, dual filter, recording at parity.

`synthesize` resolves every composition (refusing bad input first), records what a killed
run left staged, probes the config's strategies (and λ where none is given: `actvla.synthesis.lam`)
where there is more than one candidate, then works in rounds: each round hands
every unfinished composition up to workers × envs_per_worker new attempts (shards of
envs_per_worker lockstep envs) to the workers, then records the round: every attempt's
provenance to `synthetic_episodes`, every attempt to `episodes` (accepted, failed,
over_budget, exception, replay_mismatch, with the reason) and the accepted ones, replayed
with cameras, to `<workspace>/datasets/<ood-suite>/synthetic`. A composition stops at its
target (parity: the base suite's originals per task, unless configured) or its budget; once
it has a yield, a round asks for no more attempts than that yield says reach the target,
so the first round (yield unknown) is the only one that can overshoot it. The budget
counts this checkpoint's attempts; the target counts the composition's accepted episodes
in the dataset, whichever checkpoint made them (or those of `cfg.target_scope`: one iteration
chain's), so a later checkpoint (an iteration of `actvla.synthesis.iterate`) tops a composition
up to parity instead of adding a target's worth (one already at its target is not even probed).
"""
from __future__ import annotations

import math
from collections import Counter
import uuid
from pathlib import Path
from typing import Callable, Iterable, Iterator, Sequence

from tqdm import tqdm

from actvla.manifest.db import open_manifest
from actvla.manifest.synthesis import (
    accepted_in_dataset, attempt_tallies, probe_tally, provenance_of, record_probes, recorded_attempts,
    rejected_reasons, synthetic_share,
)
from actvla.policy.checkpoint import load_policy, read_record
from actvla.policy.lerobot_vla.recording import recording_for
from actvla.process_pool import spawn_pool
from actvla.recording.staged import record_staged
from actvla.sim.outcome import failure_mode_of
from actvla.sim.suites import load_suite
from actvla.steering import strategy_of
from actvla.synthesis.lam import (
    Candidate, LamSource, best_probe, fixed_lambda, probe_candidates, searched_source, steerings,
)
from actvla.synthesis.plan import base_suite_of, plan_compositions
from actvla.synthesis.worker import ORIGIN, ShardResult, close_worker, run_shard, staging_root
from actvla.trajectories import load_trajectory, staged
from actvla.workspace import compositions_dir
from schemas.recording import RecordingConfig
from schemas.synthesis import (
    CompositionOutcome, CompositionPlan, LambdaProbe, ShardJob, SynthesisConfig, SynthesisReport, SyntheticAttempt,
)

ShardMapper = Callable[[list[ShardJob]], Iterable[ShardResult]]
Recorder = Callable[[Path, str, RecordingConfig, str, bool], None]


def synthesize(
    workspace: Path, checkpoint_dir: Path, ood_suites: Sequence[str], cfg: SynthesisConfig = SynthesisConfig(),
    *, progress: bool = True, map_shards: ShardMapper | None = None, tasks: Sequence[str] | None = None,
    recorder: Recorder | None = None,
) -> SynthesisReport:
    """Generate, filter and record synthetic demonstrations for every valid composition of `ood_suites`
    (only those whose instruction is in `tasks`, when given).

    Shards run through `map_shards(jobs) -> results` when given (e.g. a Prefect flow mapping a task
    over `run_shard` on its process or Dask task runner); by default over `cfg.workers` spawned
    local processes (a calling script then needs the `if __name__ == "__main__":` guard; daemonic
    callers such as Dask workers must pass workers=1) or, with workers=1, in this process.
    """
    workspace = Path(workspace)
    checkpoint_dir = Path(checkpoint_dir).resolve()
    record = read_record(checkpoint_dir)
    policy = load_policy(checkpoint_dir)  # refuses altered weights or a config the code does not know
    cfg = recording_for(checkpoint_dir, cfg)  # a LeRobot checkpoint's episodes record in its training data's format
    plans = plan_compositions(workspace, record.sha256, ood_suites, cfg, _shape(policy), tasks)
    _check_policy_fits(policy, plans, cfg)
    candidates = {p.composition_id: probe_candidates(p, cfg) for p in plans}
    widest = max(map(len, candidates.values()), default=0)
    if cfg.probe_attempts * widest > cfg.max_attempts:
        raise ValueError(
            f"the probe needs {cfg.probe_attempts} × {widest} attempts per composition but max_attempts is "
            f"{cfg.max_attempts}: raise max_attempts, lower probe_attempts, or probe fewer strategies and λ values "
            "(strategy.lam=...)"
        )
    del policy
    run = _Run(workspace, checkpoint_dir, record.sha256, cfg, uuid.uuid4().hex[:12], progress, map_shards,
               recorder or record_synthetic)
    try:
        for suite in {p.ood_suite for p in plans}:
            run.record(suite)  # what a killed run staged but never recorded
        before = {p.composition_id: run.tally(p)[0] for p in plans}
        searched = run.search([(p, candidates[p.composition_id]) for p in plans if candidates[p.composition_id]])
        choices = {p.composition_id: _choice(p, cfg, searched.get(p.composition_id)) for p in plans}
        outcomes = run.until_target(plans, choices, {cid: probes for cid, (_, probes) in searched.items()}, before)
    finally:
        run.close()
    with open_manifest(workspace) as m:
        shares = {s: synthetic_share(m, s, base_suite_of(m, s) or s) for s in dict.fromkeys(p.ood_suite for p in plans)}
    parity = {s: None if share is None else share[0] for s, share in shares.items()}
    return SynthesisReport(run_id=run.run_id, checkpoint_sha256=record.sha256, compositions=tuple(outcomes), parity=parity)


def _choice(plan: CompositionPlan, cfg: SynthesisConfig, searched: tuple | None) -> tuple[Candidate, LamSource]:
    """What a composition rolls out with after the probes: the search's winner (`searched` = its
    (candidate, probes)), else its one strategy at its fixed λ."""
    if searched is not None:
        return searched[0], searched_source(plan, searched[0])
    strategy = cfg.strategies[0]
    lam, source = fixed_lambda(plan, strategy)
    return Candidate(cfg, strategy, lam), source


def _shape(policy) -> tuple[int, int, int]:
    return policy.n_layers, policy.text_len, policy.d_model


def _check_policy_fits(policy, plans: list[CompositionPlan], cfg: SynthesisConfig) -> None:
    if cfg.driver == "policy" and not policy.inputs.privileged:
        privileged = [s.name for s in cfg.strategies if strategy_of(s).privileged]
        if privileged:
            raise ValueError(
                f"strategy {', '.join(privileged)} rewrites object poses or identities, which a camera-only policy "
                "does not read: steer it with tli, replace, prompt-switch or none (docs/strategies.md)"
            )
    bad = [l for s in cfg.strategies for l in getattr(s, "layers", None) or () if not 0 <= l < policy.n_layers]
    if bad:
        raise ValueError(f"steered layers {bad} out of range: the policy has layers 0..{policy.n_layers - 1}")
    for plan in plans:
        policy.featurizer.text.check(plan.instruction)  # raises when the instruction is longer than the text slots


class _Run:
    """One synthesize call: its workers, rounds and recording."""

    def __init__(self, workspace, checkpoint_dir, sha, cfg: SynthesisConfig, run_id: str, progress: bool,
                 map_shards: ShardMapper | None, recorder: Recorder):
        self.workspace, self.checkpoint_dir, self.sha, self.cfg = workspace, checkpoint_dir, sha, cfg
        self.run_id, self.progress = run_id, progress
        self.steerings = steerings(cfg)
        self._mapper = map_shards
        self._recorder = recorder
        self._pool = None
        if map_shards is None and cfg.workers > 1:
            self._pool = spawn_pool(cfg.workers)

    # -- λ search -----------------------------------------------------------------------
    def search(
        self, plans: list[tuple[CompositionPlan, list[Candidate]]]
    ) -> dict[str, tuple[Candidate, tuple[LambdaProbe, ...]]]:
        """{composition_id: (chosen candidate, every probe)} after running the probes not yet in the manifest.

        A composition already at its target is not probed (its λ would choose rollouts that never run,
        and its probes' accepted episodes would overshoot the target); it is left out unless an earlier
        call probed it on this checkpoint."""
        if not plans:
            return {}
        n = self.cfg.probe_attempts
        short = [(p, cands) for p, cands in plans if self.in_dataset(p) < p.target]
        self.round([job for p, cands in short for c in cands for job in self._jobs(p, c, "probe", n, limit=n)])
        out = {}
        with open_manifest(self.workspace) as m:
            for p, cands in plans:
                probes = []
                for c in cands:
                    attempts, accepted = probe_tally(m, p.composition_id, self.sha, c.steering, c.lam, n)
                    probes.append(LambdaProbe(composition_id=p.composition_id, checkpoint_sha256=self.sha,
                                              steering=c.steering, lam=c.lam, attempts=attempts, accepted=accepted))
                if not any(probe.attempts for probe in probes):
                    continue  # at its target and never probed on this checkpoint
                best = best_probe(probes)
                record_probes(m, probes, probes[best])
                out[p.composition_id] = (cands[best], tuple(probes))
        return out

    # -- rounds until parity or budget ----------------------------------------------------
    def until_target(
        self, plans: list[CompositionPlan], choices: dict[str, tuple[Candidate, LamSource]],
        probes: dict[str, tuple[LambdaProbe, ...]], before: dict[str, int],
    ) -> list[CompositionOutcome]:
        """`before`: each composition's attempts in the manifest when the call began."""
        done: dict[str, CompositionOutcome] = {}
        per_round = self.cfg.workers * self.cfg.envs_per_worker
        while True:
            jobs = []
            for p in plans:
                if p.composition_id in done:
                    continue
                attempts, accepted = self.tally(p)
                in_dataset = self.in_dataset(p)
                left = self.cfg.max_attempts - attempts
                chosen, source = choices[p.composition_id]
                if in_dataset >= p.target or left <= 0:
                    done[p.composition_id] = CompositionOutcome(
                        composition_id=p.composition_id, ood_suite=p.ood_suite, instruction=p.instruction,
                        lam=chosen.lam, lam_source=source, steering=chosen.steering,
                        probes=probes.get(p.composition_id, ()), target=p.target, accepted=accepted,
                        in_dataset=in_dataset, attempts=attempts, new_attempts=attempts - before[p.composition_id],
                        stopped="target" if in_dataset >= p.target else "budget",
                        failures=self._failures(p),
                    )
                    continue
                n = next_round_size(p.target - in_dataset, *self.yield_of(p, chosen), left, per_round)
                jobs += self._jobs(p, chosen, "main", n)
            if not jobs:
                return [done[p.composition_id] for p in plans]
            self.round(jobs)

    def tally(self, plan: CompositionPlan) -> tuple[int, int]:
        """(attempts, accepted) of a composition on this checkpoint, every λ and steering of the run together."""
        with open_manifest(self.workspace) as m:
            tallies = attempt_tallies(m, plan.composition_id, self.sha, self.steerings)
        return sum(n for n, _ in tallies.values()), sum(ok for _, ok in tallies.values())

    def yield_of(self, plan: CompositionPlan, c: Candidate) -> tuple[int, int]:
        """(attempts, accepted) of the candidate that rolls out: the yield the next round is sized by."""
        with open_manifest(self.workspace) as m:
            return attempt_tallies(m, plan.composition_id, self.sha, (c.steering,)).get(c.lam, (0, 0))

    def in_dataset(self, plan: CompositionPlan) -> int:
        """Accepted episodes of the composition in its dataset, this checkpoint's and earlier ones' (within the
        config's target_scope, if set): the target counts these, so a later checkpoint tops a composition up
        to parity instead of adding to it."""
        with open_manifest(self.workspace) as m:
            return accepted_in_dataset(m, plan.composition_id, self.cfg.target_scope)

    def _failures(self, plan: CompositionPlan) -> dict[str, int]:
        """{failure mode: rejected attempts} (actvla.sim.outcome), most frequent first."""
        with open_manifest(self.workspace) as m:
            rejected = rejected_reasons(m, plan.composition_id, self.sha, self.steerings)
        return dict(Counter(failure_mode_of(v, r) for v, r in rejected).most_common())

    def _jobs(self, plan: CompositionPlan, c: Candidate, phase: str, n: int, limit: int | None = None) -> list[ShardJob]:
        """Shards of the next `n` attempts of (plan, candidate) not yet recorded (below `limit` if given)."""
        with open_manifest(self.workspace) as m:
            have = recorded_attempts(m, plan.composition_id, self.sha, c.steering, c.lam)
        ks = list(_missing(have, n, limit))
        size = self.cfg.envs_per_worker
        name = shard_name(c.strategy, c.lam)
        return [
            ShardJob(workspace=self.workspace, checkpoint_dir=self.checkpoint_dir, checkpoint_sha256=self.sha, plan=plan,
                     strategy=c.strategy, lam=c.lam, phase=phase, attempts=tuple(ks[i:i + size]), cfg=c.cfg,
                     worker=f"{plan.composition_id[-8:]}-{name}-k{ks[i]}")
            for i in range(0, len(ks), size)
        ]

    def round(self, jobs: list[ShardJob]) -> list[ShardResult]:
        results = []
        bar = tqdm(total=len(jobs), desc="rollout shards", unit="shard", disable=not self.progress)
        try:
            for result in self._map(jobs):
                results.append(result)
                bar.update(1)
        finally:
            bar.close()
        for suite in dict.fromkeys(j.plan.ood_suite for j in jobs):
            self.record(suite)
        return results

    def _map(self, jobs: list[ShardJob]) -> Iterable[ShardResult]:
        if self._mapper is not None:
            return self._mapper(jobs)
        if self._pool is None:
            return map(run_shard, jobs)
        return self._pool.map(run_shard, jobs)

    def record(self, ood_suite: str) -> None:
        self._recorder(self.workspace, ood_suite, self.cfg.recording, self.run_id, self.progress)

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
        close_worker()


def shard_name(strategy, lam: int) -> str:
    """A shard's directory name part (as the mode flags named them): 'lam24', 'relabel-backdrop-grasp-ab-hide', 'none'."""
    if strategy.uses_latents:
        return f"lam{lam}"
    if strategy.name == "relabel":
        parts = ["relabel", "backdrop" if strategy.backdrop else "",
                 f"grasp-{strategy.grasp_map}" if strategy.grasp_map != "off" else "", "hide" if strategy.hide_a_object else ""]
        return "-".join(p for p in parts if p)
    return f"{strategy.name}-lam{lam}" if strategy.schedule else strategy.name


def record_synthetic(workspace: Path, ood_suite: str, recording: RecordingConfig, run_id: str, progress: bool) -> None:
    """Record what the shards staged for `ood_suite` with `record_staged` (replayed with cameras, accepted
    ones into the synthetic dataset, each staged file deleted once it is in the manifest), each attempt's
    provenance row in the transaction of its `episodes` row. Idempotent, so it also recovers what a killed
    run staged."""
    root = staging_root(workspace, ood_suite)
    paths = [p for shard in sorted(root.glob("*")) if shard.is_dir() for p in staged(shard)]
    if not paths:
        return
    rows = [SyntheticAttempt.model_validate(load_trajectory(p)[2]) for p in paths]
    suite = load_suite(str(compositions_dir(workspace, ood_suite).resolve()))
    record_staged(workspace, suite, ORIGIN, paths, recording, run_id, progress=progress, companions=provenance_of(rows))


def next_round_size(need: int, attempts: int, accepted: int, left: int, per_round: int) -> int:
    """Attempts for the next round: no more than the yield so far says will reach the target."""
    expected = math.ceil(need * attempts / accepted) if accepted else per_round
    return max(1, min(left, per_round, expected))


def _missing(have: set[int], n: int, limit: int | None) -> Iterator[int]:
    k = found = 0
    while found < n and (limit is None or k < limit):
        if k not in have:
            yield k
            found += 1
        k += 1
