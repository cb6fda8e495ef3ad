"""Synthesis on real LIBERO envs, real originals, a real smoke checkpoint and real latents.

A smoke policy yields nothing, so it exercises the bookkeeping (dual filter rows, λ search,
budgets); the accept path and recording at parity run the scripted demonstrator through
the same workers (driver='scripted'). A SIGKILLed run is resumed without loss or duplicates.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pydantic
import pytest

from actvla.latents import composition_base_tasks, extract_latents, latents_for
from actvla.manifest.compositions import upsert_compositions
from actvla.manifest.db import open_manifest
from actvla.manifest.synthesis import accepted_in_dataset, accepted_rollouts_of, composition_yields
from actvla.originals import run_originals
from actvla.policy.checkpoint import load_policy, read_record
from actvla.policy.controller import PolicyController
from actvla.policy.featurize import PREVIOUS_STATE, object_poses
from actvla.policy.steering import TextSteering
from actvla.policy.train import train
from actvla.sim.env import LiberoEnv
from actvla.sim.rollout import rollout, verify_replay
from actvla.sim.suites import load_suite
from actvla.synthesis import synthesize, worker
from actvla.synthesis.iterate import (
    chain_scope, iteration_data, recorded_retraining, retrainings_of, synthesize_iterations,
)
from actvla.synthesis.lam import best_probe, probe_candidates, searched_source, steerings
from actvla.synthesis.lockstep import ScriptedBatch, Start, SteeredPolicyBatch, lockstep_rollouts
from actvla.synthesis.plan import plan_compositions
from actvla.synthesis.grasp_map import first_frame_grasp, grasp_offset, held_fingers
from actvla.synthesis.relabel import RelabeledPolicyBatch, base_scene, hidden, relabel_names, shown_in, swapped
from actvla.demonstrator import ScriptedDemonstrator
from actvla.recording.features import object_poses as recorded_poses, scene_instances, state_from_obs
from actvla.synthesis.grasp_switch import EMPTY_GAP, GraspSwitchBatch, HandLift
from actvla.synthesis.run import next_round_size
from actvla.synthesis.worker import run_shard, staging_root
from actvla.trajectories import load_trajectory
from schemas.compose import Composition, CompositionSource, CompositionVerdict, TaskRef
from schemas.config import OriginalsConfig
from schemas.recording import STATE_ONLY
from schemas.steering import NoneParams, RelabelParams, TliParams, probe_list, strategy_named
from schemas.synthesis import (
    BaseGrasps, CompositionPlan, LambdaProbe, LatentConfig, RelabelNames, ShardJob, SynthesisConfig,
)
from reference_data import REFERENCE_OOD

REPO = Path(__file__).resolve().parent.parent
OOD_BDDL = REFERENCE_OOD / "libero_goal_ood" / "put_the_cream_cheese_on_the_plate.bddl"
TASK_A = "put the cream cheese in the bowl"
TASK_B = "put the bowl on the plate"
OOD_TASK = "put the cream cheese on the plate"
SCRIPTED = dict(driver="scripted", workers=1, envs_per_worker=2, recording=STATE_ONLY)


def add_composition(ws: Path, ood_suite: str, lam: int | None, base_b: str = TASK_B, cid: str | None = None) -> None:
    directory = ws / "compositions" / ood_suite
    directory.mkdir(parents=True, exist_ok=True)
    bddl = shutil.copy(OOD_BDDL, directory)
    with open_manifest(ws) as m:
        upsert_compositions(m, [Composition(
            composition_id=cid or f"cmp-{ood_suite}", ood_suite=ood_suite,
            base_a=TaskRef(suite="libero_goal", instruction=TASK_A), base_b=TaskRef(suite="libero_goal", instruction=base_b),
            instruction=OOD_TASK, bddl_path=Path(bddl), verdict=CompositionVerdict.VALID, lambda_policy_queries=lam,
            source=CompositionSource.DECLARED,
        )])


def synthesis_workspace(ws: Path) -> Path:
    """A workspace with 1 scripted original per base task, a smoke checkpoint, its latents and one composition."""
    os.environ.setdefault("HF_DATASETS_CACHE", str(ws.parent / ".hf-cache"))
    run_originals(OriginalsConfig(workspace=ws, suite="libero_goal", tasks=(TASK_A, TASK_B), episodes=1,
                                  recording=STATE_ONLY), progress=False)
    record = train(ws, [ws / "datasets" / "libero_goal" / "scripted"], "smoke", seed=0, progress=False)
    extract_latents(ws, Path(record.path), [TaskRef(suite="libero_goal", instruction=t) for t in (TASK_A, TASK_B)],
                    LatentConfig(frames_per_episode=20))
    add_composition(ws, "libero_goal_ood", lam=24)
    return ws


@pytest.fixture(scope="module")
def base(tmp_path_factory) -> Path:
    return synthesis_workspace(tmp_path_factory.mktemp("synthesis_ws") / "ws")


@pytest.fixture()
def ws(base, tmp_path) -> Path:
    """A private copy of the base workspace (tests write to it)."""
    return Path(shutil.copytree(base, tmp_path / "ws"))


def checkpoint_of(ws: Path) -> Path:
    (path,) = (ws / "checkpoints").iterdir()
    return path


def sql(ws: Path, query: str, params=()) -> list[tuple]:
    with open_manifest(ws, read_only=True) as m:
        return m.fetchall(query, list(params))


def test_lockstep_batch_acts_like_one_env_rollouts_and_replays(base):
    checkpoint = checkpoint_of(base)
    policy = load_policy(checkpoint)
    latents = latents_for(base, read_record(checkpoint).sha256, [TASK_A, TASK_B])
    steering = TextSteering(latents[TASK_A][1], latents[TASK_B][1], lam=2, scale=4.0)
    task = load_suite(str(base / "compositions" / "libero_goal_ood")).task(OOD_TASK)
    envs = [LiberoEnv(task), LiberoEnv(task)]
    try:
        batch = SteeredPolicyBatch(policy, OOD_TASK, steering)
        trajs = lockstep_rollouts(envs, batch, [Start(0, None, -1), Start(1, None, -1)], step_budget=7)
        assert batch.queries == 4  # 7 steps, re-planning every n_execute = 2
        single = rollout(envs[0], PolicyController(policy, OOD_TASK, steering=steering), seed=1, init_state=None,
                         init_state_id=-1, step_budget=7)
        plain = lockstep_rollouts(envs[:1], SteeredPolicyBatch(policy, OOD_TASK, None), [Start(1, None, -1)], 7)[0]
        for traj in trajs:
            assert (traj.verdict.value, traj.steps) == ("over_budget", 7)
            assert traj.reason == "no success within 7 steps; not_lifted: cream_cheese_1 never lifted"
            assert verify_replay(envs[1], traj)[1].ok  # blind lockstep steps re-simulate bitwise with env.step
    finally:
        for env in envs:
            env.close()
    np.testing.assert_allclose(trajs[1].actions, single.actions, atol=1e-5)  # batched forward = one-env forward
    np.testing.assert_array_equal(trajs[1].init_state, single.init_state)
    assert not np.allclose(plain.actions, single.actions)  # steering changes the actions


def test_scripted_driver_accepts_and_records_at_parity(ws):
    checkpoint = checkpoint_of(ws)
    assert composition_base_tasks(ws, ["libero_goal_ood"]) == [TaskRef(suite="libero_goal", instruction=t) for t in (TASK_A, TASK_B)]
    assert composition_base_tasks(ws, ["libero_goal_ood"], [OOD_TASK]) == composition_base_tasks(ws, ["libero_goal_ood"])
    report = synthesize(ws, checkpoint, ["libero_goal_ood"], SynthesisConfig(max_attempts=6, **SCRIPTED), progress=False)
    (outcome,) = report.compositions
    # parity target = the base suite's accepted originals per task (1); the first round (2 envs) may overshoot it
    assert (outcome.target, outcome.stopped, outcome.lam, outcome.lam_source) == (1, "target", 24, "declared")
    assert outcome.accepted >= 1 and outcome.attempts == 2

    rows = sql(ws, """SELECT e.episode_uid, e.origin, e.verdict, e.dataset_root, e.dataset_episode_index, s.composition_id,
                             s.base_a, s.base_b, s.latent_a, s.latent_b, s.lam, s.checkpoint_sha256, s.seed, s.attempt, s.worker
                      FROM episodes e JOIN synthetic_episodes s USING (episode_uid) ORDER BY s.attempt""")
    latents = sql(ws, "SELECT instruction, latent_id FROM latents")
    sha = read_record(checkpoint).sha256
    assert [r[13] for r in rows] == [0, 1] and [r[12] for r in rows] == [0, 1]  # attempt k: seed cfg.seed + k
    for r in rows:
        assert r[1:3] == ("synthetic", "accepted") and r[3] == "datasets/libero_goal_ood/synthetic"
        assert r[5:8] == ("cmp-libero_goal_ood", TASK_A, TASK_B) and r[10:12] == (24, sha)
        assert {r[8], r[9]} == {lid for _, lid in latents} and "@" in r[14]
    assert report.parity == {"libero_goal_ood": outcome.accepted / 1}  # per task: 2 originals of 2 tasks in libero_goal
    with open_manifest(ws, read_only=True) as m:
        assert composition_yields(m, sha) == {OOD_TASK: (outcome.accepted, 2)} and composition_yields(m, "other") == {}

    # the synthetic dataset has the originals' features, task = the composed instruction
    root = ws / "datasets" / "libero_goal_ood" / "synthetic"
    info, original = (json.loads((p / "meta" / "info.json").read_text()) for p in (root, ws / "datasets" / "libero_goal" / "scripted"))
    assert info["total_episodes"] == outcome.accepted
    assert {k: v["shape"] for k, v in info["features"].items() if k != "observation.objects"} == \
        {k: v["shape"] for k, v in original["features"].items() if k != "observation.objects"}
    import pyarrow.parquet as pq

    assert list(pq.read_table(root / "meta" / "tasks.parquet").to_pandas().index) == [OOD_TASK]
    assert sql(ws, "SELECT synthetic_accepted FROM parity WHERE suite = 'libero_goal'") == [(outcome.accepted,)]

    again = synthesize(ws, checkpoint, ["libero_goal_ood"], SynthesisConfig(max_attempts=6, **SCRIPTED), progress=False)
    assert again.compositions[0].attempts == 2 and len(sql(ws, "SELECT * FROM episodes WHERE origin = 'synthetic'")) == 2


def test_iterations_retrain_the_recipe_on_the_accepted_rollouts_and_steer_the_new_checkpoint_to_parity(ws):
    # the fixture's checkpoint names the datasets of the workspace ws was copied from: train one on ws's own
    start = train(ws, [ws / "datasets" / "libero_goal" / "scripted"], "smoke", seed=2, progress=False)
    # target 2, one attempt per checkpoint: iteration 1 accepts 1, iteration 2 (the retrained checkpoint) the second;
    # 2 synthetic episodes of the composition beside 1 original per base task is above parity: told to pass the guard
    cfg = SynthesisConfig(target_per_composition=2, max_attempts=1, **{**SCRIPTED, "envs_per_worker": 1})
    report = synthesize_iterations(ws, Path(start.path), ["libero_goal_ood"], cfg, iterations=3, progress=False,
                                   allow_imbalance=True)
    first, second = report.iterations
    assert (first.checkpoint_id, second.checkpoint_id) == (start.checkpoint_id, first.retrained)
    outcomes = [r.synthesis.compositions[0] for r in report.iterations]
    assert [(o.accepted, o.attempts, o.in_dataset, o.stopped) for o in outcomes] == [(1, 1, 1, "budget"), (1, 1, 2, "target")]
    assert report.stopped == "parity" and report.final_checkpoint == str(ws / "checkpoints" / second.retrained)
    assert f"| {OOD_TASK} | 1/1 | 1/1 | 2 | 2 |" in report.as_table() and "every composition is at its target" in report.as_table()
    scripted, synthetic = ws / "datasets" / "libero_goal" / "scripted", ws / "datasets" / "libero_goal_ood" / "synthetic"
    for name, n_synthetic in ((first.retrained, 1), (second.retrained, 2)):
        record = read_record(ws / "checkpoints" / name)  # the unchanged recipe and seed, on the start's data + synthetic
        assert (record.recipe, record.seed) == (start.recipe, start.seed) and start.recipe.name == "smoke"
        assert [(Path(d.root), len(d.episodes)) for d in record.datasets] == [(scripted.resolve(), 2), (synthetic.resolve(), n_synthetic)]
    # what a rerun matches its recorded retrainings against: these two, not the fixture's other checkpoint
    assert sorted(c.checkpoint_id for c in retrainings_of(ws, start, ["libero_goal_ood"])) == sorted([first.retrained, second.retrained])
    steered = sql(ws, """SELECT c.checkpoint_id, s.seed FROM synthetic_episodes s JOIN checkpoints c
                         ON s.checkpoint_sha256 = c.sha256""")  # one attempt each; iteration 2 from the next start
    assert sorted(steered) == sorted([(start.checkpoint_id, 0), (first.retrained, 1)])
    assert sql(ws, "SELECT count(*) FROM latents l JOIN checkpoints c ON l.checkpoint_sha256 = c.sha256 "
                   "WHERE c.checkpoint_id = ?", [first.retrained]) == [(2,)]  # the second iteration steers with its own T
    # a rerun finds every attempt recorded and the composition at parity: no rollout, no new training
    again = synthesize_iterations(ws, Path(start.path), ["libero_goal_ood"], cfg, iterations=3, progress=False)
    assert again.stopped == "parity" and again.final_checkpoint == report.final_checkpoint
    assert sql(ws, "SELECT count(*) FROM synthetic_episodes") == [(2,)] and len(list((ws / "checkpoints").iterdir())) == 4
    # a rerun replays the chain as it ran: iteration 1's retraining is the one on iteration 1's rollout
    # alone, though the synthetic dataset now holds iteration 2's too (its content and id have changed)
    once = synthesize_iterations(ws, Path(start.path), ["libero_goal_ood"], cfg, iterations=1, progress=False)
    assert (once.stopped, once.iterations[0].retrained) == ("iterations", first.retrained)
    # with that checkpoint gone, iteration 1 retrains on its own rollout only: a subset of the grown dataset
    shutil.rmtree(ws / "checkpoints" / first.retrained)
    redo = synthesize_iterations(ws, Path(start.path), ["libero_goal_ood"], cfg, iterations=1, progress=False)
    assert redo.iterations[0].retrained not in (first.retrained, second.retrained)
    record = read_record(ws / "checkpoints" / redo.iterations[0].retrained)
    assert [(Path(d.root), d.episodes) for d in record.datasets] == [(scripted.resolve(), (0, 1)), (synthetic.resolve(), (0,))]
    # a chain from a retrained checkpoint keeps the synthetic episodes that checkpoint took and adds its own
    redone = read_record(ws / "checkpoints" / redo.iterations[0].retrained)  # took episode 0
    roots, episodes = iteration_data(ws, redone, [("cmp-libero_goal_ood", "datasets/libero_goal_ood/synthetic", 1)])
    assert roots == [scripted.resolve(), synthetic.resolve()] and episodes == {synthetic.resolve(): [0, 1]}
    # second's checkpoint took those episodes with the same recipe and seed: by its data, it is that retraining
    assert [c.checkpoint_id for c in retrainings_of(ws, redone, ["libero_goal_ood"])] == [second.retrained]
    assert recorded_retraining(ws, redone, ["libero_goal_ood"], episodes).checkpoint_id == second.retrained
    assert recorded_retraining(ws, redone, ["libero_goal_ood"], {synthetic.resolve(): [0]}) is None
    # its targets count the episode it took (1 of 2), not the dataset's 2
    cid = outcomes[0].composition_id
    with open_manifest(ws, read_only=True) as m:
        assert accepted_in_dataset(m, cid, chain_scope(ws, redone, ["libero_goal_ood"], [])) == 1
        assert accepted_in_dataset(m, cid) == 2
    # another start's chain records into the same dataset, which already holds the target (2): its targets
    # count its own rollouts, so it steers instead of stopping at a target none of its rollouts reached
    other = train(ws, [scripted], "smoke", seed=3, progress=False)
    mine = synthesize_iterations(ws, Path(other.path), ["libero_goal_ood"], cfg, iterations=1, progress=False)
    o = mine.iterations[0].synthesis.compositions[0]
    assert (o.accepted, o.attempts, o.in_dataset, o.stopped, mine.stopped) == (1, 1, 1, "budget", "iterations")
    record = read_record(ws / "checkpoints" / mine.iterations[0].retrained)
    assert [(Path(d.root), d.episodes) for d in record.datasets] == [(scripted.resolve(), (0, 1)), (synthetic.resolve(), (2,))]
    # from second's retraining (2 synthetic of the composition, 1 original per base task) a third rollout takes the
    # mix to 3 per 1 > 1.25: the retraining is refused, and trained when the chain is told to pass the guard
    above = cfg.model_copy(update={"target_per_composition": 3})
    with pytest.raises(ValueError, match=r"3\.00 synthetic episodes per original episode.*allow_imbalance"):
        synthesize_iterations(ws, ws / "checkpoints" / second.retrained, ["libero_goal_ood"], above,
                              iterations=1, progress=False)
    told = synthesize_iterations(ws, ws / "checkpoints" / second.retrained, ["libero_goal_ood"], above,
                                 iterations=1, progress=False, allow_imbalance=True)
    record = read_record(Path(told.final_checkpoint))
    assert [(Path(d.root), len(d.episodes)) for d in record.datasets] == [(scripted.resolve(), 2), (synthetic.resolve(), 3)]
    with pytest.raises(ValueError, match="iterations is 0: ask for at least 1"):
        synthesize_iterations(ws, Path(start.path), ["libero_goal_ood"], cfg, iterations=0, progress=False)


def test_smoke_policy_fills_the_budget_and_searches_lambda(ws):
    add_composition(ws, "search_ood", lam=None)
    cfg = SynthesisConfig(lam_candidates=(2, 4), probe_attempts=2, max_attempts=6, step_budget=6,
                          target_per_composition=1, workers=1, envs_per_worker=2, recording=STATE_ONLY)
    report = synthesize(ws, checkpoint_of(ws), ["search_ood"], cfg, progress=False)
    (outcome,) = report.compositions
    assert (outcome.lam, outcome.lam_source, outcome.stopped, outcome.accepted, outcome.attempts) == (2, "search", "budget", 0, 6)
    assert [(p.lam, p.attempts, p.accepted) for p in outcome.probes] == [(2, 2, 0), (4, 2, 0)]
    assert outcome.failures == {"not_lifted": 6} and report.as_table().endswith("| budget | not_lifted 6 |")
    assert sql(ws, "SELECT lam, attempts, accepted, chosen FROM lambda_probes ORDER BY lam") == [(2, 2, 0, True), (4, 2, 0, False)]
    # dual filter: every attempt is an episodes row with its reason; none reached a dataset
    rows = sql(ws, """SELECT s.lam, s.phase, s.attempt, e.verdict, e.reason, e.dataset_root FROM synthetic_episodes s
                      JOIN episodes e USING (episode_uid) ORDER BY s.lam, s.attempt""")
    assert [(r[0], r[1], r[2]) for r in rows] == [(2, "probe", 0), (2, "probe", 1), (2, "main", 2), (2, "main", 3),
                                                   (4, "probe", 0), (4, "probe", 1)]
    assert {(r[3], r[4], r[5]) for r in rows} == {("over_budget", "no success within 6 steps; not_lifted: cream_cheese_1 never lifted", None)}
    assert not (ws / "datasets" / "search_ood" / "synthetic" / "meta").exists() and report.parity == {"search_ood": None}
    assert not list(staging_root(ws, "search_ood").glob("*/*.npz"))  # every staged attempt was recorded
    assert outcome.new_attempts == 6 and "made no attempt" not in report.as_table()
    # another λ on the same checkpoint finds the budget spent: it counts attempts of every λ, and says so
    again = synthesize(ws, checkpoint_of(ws), ["search_ood"], cfg.model_copy(update={"strategies": (TliParams(lam=4),)}),
                       progress=False)
    assert (again.compositions[0].attempts, again.compositions[0].new_attempts) == (6, 0)
    assert "1 of 1 compositions made no attempt" in again.as_table() and "raise max_attempts" in again.as_table()


def without_latents(ws: Path, name: str) -> tuple[Path, str, SynthesisConfig]:
    """Deletes the workspace's latents (only text-latent steering reads them); its checkpoint, sha256 and a
    2-attempt, 7-step config of strategy `name`, after checking that `name` has no λ to set."""
    with pytest.raises(ValueError, match=f"steering strategy '{name}' has no parameter 'lam'; its parameters: "):
        strategy_named(name, {"lam": 4})
    with open_manifest(ws) as m, m.transaction() as con:
        con.execute("DELETE FROM latents")
    shutil.rmtree(ws / "latents")
    checkpoint = checkpoint_of(ws)
    cfg = SynthesisConfig(strategies=(strategy_named(name),), max_attempts=2, step_budget=7, target_per_composition=1, workers=1,
                          envs_per_worker=2, recording=STATE_ONLY)
    return checkpoint, read_record(checkpoint).sha256, cfg


def test_unsteered_rollouts_read_no_latents_and_are_the_plain_policys(ws):
    """strategy 'none': the checkpoint on the composed instruction alone, through the same workers and filter."""
    checkpoint, sha, cfg = without_latents(ws, "none")
    (plan,) = plan_compositions(ws, sha, ["libero_goal_ood"], cfg, None)
    assert (plan.latent_a, plan.latent_b, plan.declared_lam) == ("", "", 24)
    job = ShardJob(workspace=ws, checkpoint_dir=checkpoint, checkpoint_sha256=sha, plan=plan, lam=0, phase="main",
                   attempts=(1,), worker="unsteered-k1", cfg=cfg, strategy=cfg.strategies[0])
    (staged_file,) = run_shard(job).paths
    _, traj, extra = load_trajectory(staged_file)
    task = load_suite(str(ws / "compositions" / "libero_goal_ood")).task(OOD_TASK)
    policy = load_policy(checkpoint)
    env = LiberoEnv(task)
    try:
        plain = rollout(env, PolicyController(policy, OOD_TASK), seed=1, init_state=None, init_state_id=-1, step_budget=7)
    finally:
        env.close()
    np.testing.assert_allclose(traj.actions, plain.actions, atol=1e-5)  # no delta on any layer
    assert (extra["steering"], extra["lam"], extra["latent_a"]) == ("policy:none", 0, "")

    # synthesize records the staged attempt k = 1, rolls out k = 0, and skips the λ search a composition
    # without a declared λ would get: unsteered rollouts have no schedule
    add_composition(ws, "search_ood", lam=None)
    report = synthesize(ws, checkpoint, ["libero_goal_ood", "search_ood"], cfg, progress=False)
    assert [(c.ood_suite, c.lam, c.lam_source, c.probes, c.attempts, c.new_attempts, c.stopped)
            for c in report.compositions] == [("libero_goal_ood", 0, "unsteered", (), 2, 1, "budget"),
                                             ("search_ood", 0, "unsteered", (), 2, 2, "budget")]
    assert sql(ws, "SELECT count(*) FROM lambda_probes") == [(0,)]
    assert sql(ws, """SELECT s.ood_suite, s.attempt, s.seed, s.lam, s.steering, s.latent_a, s.latent_b, e.verdict
                      FROM synthetic_episodes s JOIN episodes e USING (episode_uid) ORDER BY 1, 2""") == [
        (suite, k, k, 0, "policy:none", "", "", "over_budget") for suite in ("libero_goal_ood", "search_ood") for k in (0, 1)]


class PromptSpy:
    """The real policy, noting the prompt and instance names of every forward."""

    def __init__(self, policy):
        self.policy, self.calls, self.poses = policy, [], []

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def predict_chunk(self, batch):
        self.calls.append((batch["task"], list(batch["instances"])))
        self.poses.append(object_poses(batch)[0])
        return self.policy.predict_chunk(batch)


def lift_cheese_after_one_query(batch: RelabeledPolicyBatch, task, n_execute: int) -> None:
    """One query's worth of actions with the cheese where it settled, then the cheese raised 5 cm
    in the sim and one more query."""
    with LiberoEnv(task) as env:
        obs, _ = env.reset(0)
        batch.begin(1)
        batch.reset(0, env, obs)
        for _ in range(n_execute):
            batch.act([0], lambda i: obs)
        sim = env.inner.sim
        qpos = sim.data.get_joint_qpos("cream_cheese_1_joint0").copy()
        qpos[2] += 0.05
        sim.data.set_joint_qpos("cream_cheese_1_joint0", qpos)
        sim.forward()
        lifted = env.observe()
        batch.act([0], lambda i: lifted)


def test_relabeled_batch_prompts_a_until_the_object_is_lifted_then_b_with_the_object_renamed_or_in_b_scene(base):
    policy = PromptSpy(load_policy(checkpoint_of(base)))
    task = load_suite(str(base / "compositions" / "libero_goal_ood")).task(OOD_TASK)
    names = RelabelNames(obj="cream_cheese_1", a_obj="cream_cheese_1", b_obj="akita_black_bowl_1", target="plate_1")
    scene = sorted(scene_instances(task))
    b_scene = base_scene("libero_goal", TASK_B)
    for backdrop in (None, b_scene):
        policy.calls, policy.poses = [], []
        batch = RelabeledPolicyBatch(policy, names.model_copy(update={"b_scene": backdrop}), TASK_A, TASK_B, lift_m=0.03)
        lift_cheese_after_one_query(batch, task, policy.n_execute)
        assert policy.calls[0] == ([TASK_A], scene)  # the composed object is A's own object here: no rename
        assert batch.in_b == [True]
        if backdrop is None:
            assert policy.calls[1] == ([TASK_B], swapped(scene, "cream_cheese_1", "akita_black_bowl_1"))
            # the composed scene at B's first query (the same again below: same seed, same actions)
            real = dict(zip(swapped(scene, "cream_cheese_1", "akita_black_bowl_1"), policy.poses[1]))
            continue
        # B's own scene, but the held cheese (named as B's bowl, lifted) and the plate where they are
        assert policy.calls[1] == ([TASK_B], list(b_scene.instances))
        shown = dict(zip(b_scene.instances, policy.poses[1]))
        home = dict(zip(b_scene.instances, np.asarray(b_scene.poses)))
        assert real["akita_black_bowl_1"][2] - policy.poses[0][scene.index("cream_cheese_1")][2] >= 0.03
        for name in b_scene.instances:
            expected = real[name] if name in ("akita_black_bowl_1", "plate_1") else home[name]
            np.testing.assert_allclose(shown[name], expected, atol=1e-5, err_msg=name)
        assert np.abs(home["akita_black_bowl_1"][:3] - real["akita_black_bowl_1"][:3]).max() > 0.05  # not B's bowl
    with pytest.raises(ValueError, match="the scene has no 'butter_1'"):
        other = RelabeledPolicyBatch(policy, names.model_copy(update={"obj": "butter_1"}), TASK_A, TASK_B, 0.03)
        other.begin(1)
        with LiberoEnv(task) as env:
            other.reset(0, env, env.reset(0)[0])


def test_grasp_switch_prompts_a_until_the_hand_has_lifted_what_it_grasped_then_b(base):
    """The switch reads only the hand (observation.state); the simulator's object heights check it. The hand here is
    the scripted demonstrator's (real grasp physics) while the batch plans beside it, so its prompts can be read."""
    policy = PromptSpy(load_policy(checkpoint_of(base)))
    task = load_suite(str(base / "compositions" / "libero_goal_ood")).task(OOD_TASK)
    batch = GraspSwitchBatch(policy, TASK_A, TASK_B, lift_m=0.05)
    rises = []  # the cheese's height above its start at each query
    with LiberoEnv(task) as env:
        obs, _ = env.reset(0)
        demo = ScriptedDemonstrator()
        demo.reset(env, obs)
        batch.begin(1)
        batch.reset(0, env, obs)
        start = env.inner.sim.data.get_joint_qpos("cream_cheese_1_joint0")[2]
        for step in range(300):
            if step % policy.n_execute == 0:
                rises.append(env.inner.sim.data.get_joint_qpos("cream_cheese_1_joint0")[2] - start)
            batch.act([0], lambda i: obs)
            result = env.step(demo.act(obs))
            obs = result.obs
            if result.success:
                break
    prompts = [task_list for task_list, _ in policy.calls]
    first_b = prompts.index([TASK_B])
    assert result.success and prompts == [[TASK_A]] * first_b + [[TASK_B]] * (len(prompts) - first_b)
    assert rises[first_b] >= 0.04 and max(rises[:first_b]) < 0.05  # handed over as the cheese rose by the hand's 5 cm


def test_an_empty_hand_lifted_never_switches():
    """Fingers closed on nothing stop below EMPTY_GAP: lifting them is no grasp."""
    hand, fired = HandLift(0.05), []
    with LiberoEnv(load_suite("libero_goal").task(TASK_B)) as env:
        obs, _ = env.reset(0)
        low = obs["robot0_eef_pos"][2]
        for step in range(60):
            obs = env.step(np.array([0, 0, 0.5 if step >= 15 else 0, 0, 0, 0, 1.0])).obs
            if step % 5 == 0:
                fired.append(hand.observe(state_from_obs(obs)))
        gap = obs["robot0_gripper_qpos"][0] - obs["robot0_gripper_qpos"][1]
        rise = obs["robot0_eef_pos"][2] - low
    assert not any(fired) and len(fired) == 12 and gap < EMPTY_GAP and rise > 0.1


def test_relabel_names_are_the_objects_the_bddl_goals_move():
    names = relabel_names(REFERENCE_OOD / "libero_spatial_ood" / "put_the_milk_on_the_plate.bddl",
                          TaskRef(suite="libero_goal", instruction="put the wine bottle on top of the cabinet"),
                          TaskRef(suite="libero_spatial",
                                  instruction="pick up the black bowl on the ramekin and place it on the plate"))
    # the reference scene calls its milk orange_juice_1; the policy knows it by its category (actvla.sim.naming)
    assert names == RelabelNames(obj="milk_1", a_obj="wine_bottle_1", b_obj="akita_black_bowl_1", target="plate_1")
    assert swapped(["a", "b", "c"], "a", "c") == ["c", "b", "a"]
    assert swapped(["a", "b"], "a", "z") == ["z", "b"]
    with pytest.raises(ValueError, match="single pick-and-place goal"):
        relabel_names(load_suite("libero_goal").task("open the middle drawer of the cabinet").bddl_path,
                      TaskRef(suite="libero_goal", instruction=TASK_A), TaskRef(suite="libero_goal", instruction=TASK_B))


def test_a_backdrop_shows_b_scene_but_the_held_object_and_the_target():
    b = TaskRef(suite="libero_goal", instruction=TASK_B)
    names = relabel_names(REFERENCE_OOD / "libero_goal_ood" / "put_the_cream_cheese_in_the_basket.bddl",
                          TaskRef(suite="libero_goal", instruction=TASK_A), b, backdrop=True)
    assert (names.target, names.b_scene) == ("basket_1", base_scene(b.suite, b.instruction))
    assert names.b_scene.instances == scene_instances(load_suite("libero_goal").task(TASK_B))
    # the composed target need not be in B's scene (B puts the bowl on the plate): it is shown anyway
    home = dict(zip(names.b_scene.instances, np.asarray(names.b_scene.poses, dtype=np.float32)))
    composed = ["akita_black_bowl_1", "basket_1", "cookies_1"]
    real = np.arange(21, dtype=np.float32).reshape(3, 7) + np.array([0, 0, 0, 0, 0, 0, 100], dtype=np.float32)
    frame = {"task": TASK_B, "instances": composed, "observation.objects": real.reshape(1, -1)}
    shown = shown_in(frame, names.b_scene, ("akita_black_bowl_1", "basket_1"))
    assert shown["instances"] == [*names.b_scene.instances, "basket_1"]
    by_name = dict(zip(shown["instances"], object_poses(shown)[0]))
    np.testing.assert_allclose(by_name["akita_black_bowl_1"], real[0])
    np.testing.assert_allclose(by_name["basket_1"], real[1])
    for other in set(names.b_scene.instances) - {"akita_black_bowl_1"}:
        np.testing.assert_allclose(by_name[other][:3], home[other][:3], err_msg=other)
    cfg = SynthesisConfig(strategies=(RelabelParams(backdrop=True), NoneParams()))
    assert cfg.steering_key() == "policy:relabel:lift=0.05:backdrop=b" != SynthesisConfig(
        strategies=(RelabelParams(),)).steering_key()
    assert SynthesisConfig.model_validate(cfg.model_dump()).steering_key(cfg.strategies[1]) == "policy:none"
    with pytest.raises(ValueError, match="strategy 'tli' has no parameter 'backdrop'; its parameters: scale, layers, lam"):
        strategy_named("tli", {"backdrop": True})


def test_relabeled_rollouts_read_no_latents_and_keep_apart_from_other_chains(ws):
    """strategy 'relabel': no latents, no λ; the attempts record the composed instruction and their steering key,
    and a chain scoped to another steering does not count them."""
    checkpoint, sha, cfg = without_latents(ws, "relabel")
    (plan,) = plan_compositions(ws, sha, ["libero_goal_ood"], cfg, None)
    assert (plan.latent_a, plan.relabel) == ("", RelabelNames(obj="cream_cheese_1", a_obj="cream_cheese_1",
                                                              b_obj="akita_black_bowl_1", target="plate_1"))
    job = ShardJob(workspace=ws, checkpoint_dir=checkpoint, checkpoint_sha256=sha, plan=plan, lam=0, phase="main",
                   attempts=(1,), worker="relabel-k1", cfg=cfg, strategy=cfg.strategies[0])
    (staged_file,) = run_shard(job).paths
    _, traj, extra = load_trajectory(staged_file)
    env = LiberoEnv(load_suite(str(ws / "compositions" / "libero_goal_ood")).task(OOD_TASK))
    try:  # nothing is lifted in 7 steps: the attempt is the plain policy prompted with A's instruction
        plain_a = rollout(env, PolicyController(load_policy(checkpoint), TASK_A), seed=1, init_state=None,
                          init_state_id=-1, step_budget=7)
    finally:
        env.close()
    np.testing.assert_allclose(traj.actions, plain_a.actions, atol=1e-5)
    assert (traj.task, extra["steering"], extra["lam"], extra["latent_a"]) == (OOD_TASK, "policy:relabel:lift=0.05",
                                                                               0, "")
    report = synthesize(ws, checkpoint, ["libero_goal_ood"], cfg, progress=False)  # records k = 1, rolls out k = 0
    (c,) = report.compositions
    assert (c.lam, c.lam_source, c.lam_label, c.steering, c.attempts, c.new_attempts) == (
        0, "relabel", "relabel", "policy:relabel:lift=0.05", 2, 1)

    # scripted episodes of the same checkpoint are accepted; a relabel chain's scope does not count them
    synthesize(ws, checkpoint, ["libero_goal_ood"], SynthesisConfig(strategies=(NoneParams(),), max_attempts=2,
                                                                    target_per_composition=1, **SCRIPTED), progress=False)
    with open_manifest(ws, read_only=True) as m:
        counts = [accepted_in_dataset(m, "cmp-libero_goal_ood", chain_scope(ws, read_record(checkpoint),
                                                                             ["libero_goal_ood"], [sha], how))
                  for how in ((), ("policy:relabel:lift=0.05",), ("scripted:none",))]
        chains = [len(accepted_rollouts_of(m, ["libero_goal_ood"], [sha], how)) for how in ((), (cfg.steering_key(),))]
    assert counts[0] == counts[2] >= 1 and counts[1] == 0
    assert chains == [counts[0], 0]


def test_the_unsteered_candidate_wins_the_search_where_the_plain_policy_yields_more(ws, monkeypatch):
    """A probe of tli and none: the plain policy is probed beside the declared λ on the same starts and the
    better yield rolls out; the budget and tallies count both. The plain policy is played by the
    scripted demonstrator (the smoke policy accepts nothing), so the search has a winner to find."""
    with pytest.raises(pydantic.ValidationError, match=r"lists the same strategy twice \(none\)"):
        SynthesisConfig(strategies=(NoneParams(), NoneParams()))
    steered_controller = worker._controller

    def plain_is_scripted(job, task):
        return steered_controller(job, task) if job.strategy.name != "none" else ScriptedBatch()

    monkeypatch.setattr(worker, "_controller", plain_is_scripted)
    cfg = SynthesisConfig(strategies=probe_list("tli,none"), probe_attempts=2, max_attempts=6, target_per_composition=2,
                          workers=1, envs_per_worker=2, recording=STATE_ONLY)
    add_composition(ws, "search_ood", lam=None)
    with pytest.raises(ValueError, match="probe needs 2 × 5 attempts per composition but max_attempts is 6"):
        synthesize(ws, checkpoint_of(ws), ["search_ood"], cfg.model_copy(update={"lam_candidates": (1, 2, 3, 4)}),
                   progress=False)
    report = synthesize(ws, checkpoint_of(ws), ["libero_goal_ood"], cfg, progress=False)
    (o,) = report.compositions
    assert (o.lam, o.lam_source, o.steering, o.lam_label) == (0, "search", "policy:none", "unsteered (search)")
    assert [(p.steering, p.lam, p.attempts, p.accepted) for p in o.probes] == [
        ("policy:add:scale=1:layers=1..", 24, 2, 0), ("policy:none", 0, 2, 2)]
    # the probes reached the target: no main attempt; the budget counts the steered probes too
    assert (o.accepted, o.attempts, o.in_dataset, o.stopped) == (2, 4, 2, "target")
    assert sum(o.failures.values()) == 2  # the two steered probes (how the smoke policy fails is its own business)
    assert sql(ws, "SELECT steering, lam, attempts, accepted, chosen FROM lambda_probes ORDER BY lam DESC") == [
        ("policy:add:scale=1:layers=1..", 24, 2, 0, False), ("policy:none", 0, 2, 2, True)]
    assert sql(ws, """SELECT s.steering, s.attempt, s.seed, e.verdict FROM synthetic_episodes s JOIN episodes e
                      USING (episode_uid) ORDER BY s.lam, s.attempt""") == [
        ("policy:none", 0, 0, "accepted"), ("policy:none", 1, 1, "accepted"),
        ("policy:add:scale=1:layers=1..", 0, 0, "over_budget"), ("policy:add:scale=1:layers=1..", 1, 1, "over_budget")]
    # a larger target goes on with the winner from its next start; steered attempts are not re-run
    more = synthesize(ws, checkpoint_of(ws), ["libero_goal_ood"], cfg.model_copy(update={"target_per_composition": 3}),
                      progress=False)
    (o,) = more.compositions
    assert (o.steering, o.accepted, o.attempts, o.new_attempts, o.in_dataset) == ("policy:none", 3, 5, 1, 3)
    assert sql(ws, "SELECT s.attempt, s.phase FROM synthetic_episodes s WHERE s.lam = 0 ORDER BY 1") == [
        (0, "probe"), (1, "probe"), (2, "main")]
    # a new checkpoint finds the composition at its target: no λ search, no attempt, nothing recorded
    record = train(ws, [ws / "datasets" / "libero_goal" / "scripted"], "smoke", seed=1, progress=False)
    extract_latents(ws, Path(record.path), [TaskRef(suite="libero_goal", instruction=t) for t in (TASK_A, TASK_B)],
                    LatentConfig(frames_per_episode=20))
    (o,) = synthesize(ws, Path(record.path), ["libero_goal_ood"], cfg.model_copy(update={"target_per_composition": 3}),
                      progress=False).compositions
    assert (o.probes, o.attempts, o.in_dataset, o.stopped, o.lam_source) == ((), 0, 3, "target", "declared")
    assert sql(ws, "SELECT count(*) FROM lambda_probes WHERE checkpoint_sha256 = ?", [record.sha256]) == [(0,)]
    assert sql(ws, "SELECT count(*) FROM synthetic_episodes") == [(5,)]


def test_the_backdrop_is_probed_against_plain_relabeling_and_the_better_rolls_out(ws, monkeypatch):
    """A probe of relabel and relabel:backdrop=true: relabeling without and with B's backdrop are probed on the same starts and the
    better yield rolls out. The backdrop variant is played by the scripted demonstrator (the smoke
    policy accepts nothing), so the search has a winner; the plain variant is the real relabeled
    policy and must not see B's scene, though the plan carries it for the other."""
    with pytest.raises(ValueError, match="steering strategy 'tli' has no parameter 'backdrop'"):
        probe_list("tli:backdrop=true,none")
    checkpoint, _, _ = without_latents(ws, "relabel")
    relabeling, seen = worker._controller, []

    def backdrop_is_scripted(job, task):
        if job.strategy.backdrop:
            return ScriptedBatch()
        controller = relabeling(job, task)
        seen.append((job.plan.relabel.b_scene is not None, controller.names.b_scene))
        return controller

    monkeypatch.setattr(worker, "_controller", backdrop_is_scripted)
    cfg = SynthesisConfig(strategies=probe_list("relabel,relabel:backdrop=true"), probe_attempts=2, max_attempts=6,
                          target_per_composition=2, workers=1, envs_per_worker=2, recording=STATE_ONLY)
    plain, backdrop = "policy:relabel:lift=0.05", "policy:relabel:lift=0.05:backdrop=b"
    (o,) = synthesize(ws, checkpoint, ["libero_goal_ood"], cfg, progress=False).compositions
    assert seen and set(seen) == {(True, None)}
    assert (o.lam, o.lam_source, o.steering, o.lam_label) == (0, "relabel", backdrop, "relabel + backdrop")
    assert [(p.steering, p.attempts, p.accepted) for p in o.probes] == [(plain, 2, 0), (backdrop, 2, 2)]
    assert (o.accepted, o.attempts, o.in_dataset, o.stopped) == (2, 4, 2, "target")
    assert sql(ws, "SELECT steering, accepted, chosen FROM lambda_probes ORDER BY steering") == [
        (plain, 0, False), (backdrop, 2, True)]
    assert sql(ws, "SELECT steering, attempt, seed FROM synthetic_episodes ORDER BY steering, attempt") == [
        (plain, 0, 0), (plain, 1, 1), (backdrop, 0, 0), (backdrop, 1, 1)]  # paired starts
    assert sql(ws, "SELECT DISTINCT steering, split_part(worker, '@', 1) FROM synthetic_episodes ORDER BY steering") == [
        (plain, f"{o.composition_id[-8:]}-relabel-k0"), (backdrop, f"{o.composition_id[-8:]}-relabel-backdrop-k0")]


MILK_A = TaskRef(suite="libero_goal", instruction="put the wine bottle on top of the cabinet")
MILK_B = TaskRef(suite="libero_spatial", instruction="pick up the black bowl on the ramekin and place it on the plate")


def test_grasp_map_shows_a_grasp_on_the_composed_object_and_the_originals_held_fingers_once_they_stop(base):
    """The milk (taken near its top) is shown as A's wine bottle (taken by the neck, 16 cm above its origin) at
    the bottle's orientation, shifted so that the bottle's grasp point is the milk's; the fingers are shown as
    the originals held theirs only once they close and stop, B's in B's phase with 'ab' alone."""
    task = load_suite(str(REFERENCE_OOD / "libero_spatial_ood")).task("put the milk on the plate")
    names = relabel_names(task.bddl_path, MILK_A, MILK_B)
    category, offset, quat = first_frame_grasp(MILK_A.suite, MILK_A.instruction)
    assert category == "wine_bottle" and offset[2] > 0.1
    grasps = BaseGrasps(a_category=category, a_offset=offset, a_quat=quat, a_held=(0.01, -0.01), b_held=(0.02, -0.02))
    policy = PromptSpy(load_policy(checkpoint_of(base)))
    batch = RelabeledPolicyBatch(policy, names.model_copy(update={"grasp": grasps}), MILK_A.instruction,
                                 MILK_B.instruction, lift_m=0.05, grasp_map="ab", hide_a_object=True)
    with LiberoEnv(task) as env:
        obs, _ = env.reset(0)
        batch.begin(1)
        batch.reset(0, env, obs)
        batch.act([0], lambda i: obs)
        view = batch._grasps[0]
        assert view.align  # a milk carton is not a wine bottle: the two grasps differ
        milk = recorded_poses(env, ("milk_1",))
        (prompt,), instances = policy.calls[0]
        shown = dict(zip(instances, policy.poses[0]))["wine_bottle_1"]  # the milk under A's object's name
        expected = milk[:3] + grasp_offset(view.scene, view.instance) - np.asarray(offset)
        assert prompt == MILK_A.instruction and shown[2] < milk[2] - 0.08  # the bottle's neck is where the milk's top is
        np.testing.assert_allclose(shown[:3], expected, atol=1e-5)
        np.testing.assert_allclose(np.abs(shown[3:]), np.abs(quat), atol=1e-5)

    state = np.array([0.5, 0.0, 1.0, 3.1, 0.0, 0.0, 0.03, -0.03], dtype=np.float32)
    frame = {"observation.state": state[None], "observation.objects": np.zeros((1, 7), np.float32), "instances": ["x"]}
    moving = state.copy()
    moving[6:] = (0.035, -0.035)
    # held: the last action closed the gripper and the gap moved less than half a millimetre since the last query
    for finger_state, closing, held in ((moving, False, False), (state, True, False), (state, True, True),
                                        (state, True, True), (state, False, False), (moving, True, False)):
        view.observe(finger_state, closing)
        assert view.held is held
    view.observe(moving, True)
    assert view.held
    for in_b, fingers, want in ((False, "ab", (0.01, -0.01)), (True, "ab", (0.02, -0.02)), (True, "a", (0.03, -0.03))):
        view.fingers = fingers
        np.testing.assert_allclose(view.with_fingers(frame, in_b)["observation.state"][0, 6:], want)
    previous = {**frame, PREVIOUS_STATE: moving[None]}  # a policy reading finger motion: held fingers do not move
    view.fingers = "ab"
    mapped = view.with_fingers(previous, False)
    np.testing.assert_allclose(mapped[PREVIOUS_STATE][0, 6:], (0.01, -0.01))
    np.testing.assert_array_equal(mapped[PREVIOUS_STATE][0, :6], moving[:6])
    two = {"instances": ["a", "b"], "observation.objects": np.ones((1, 14), np.float32)}
    np.testing.assert_array_equal(object_poses(hidden(two, "b"))[0], [[1] * 7, [0] * 7])
    assert hidden(two, "c") is two


def test_held_fingers_are_the_median_closed_hand_of_the_originals(base):
    cheese, bowl = (held_fingers(base, TaskRef(suite="libero_goal", instruction=t)) for t in (TASK_A, TASK_B))
    for left, right in (cheese, bowl):
        assert 0 < left < 0.04 and -0.04 < right < 0  # the Panda's fingers open to 0.04 each
    assert cheese[0] - cheese[1] > bowl[0] - bowl[1]  # the cheese block holds them wider than the bowl's rim
    with pytest.raises(ValueError, match="no originals .* close the gripper on it: record them first"):
        held_fingers(base, TaskRef(suite="libero_goal", instruction="put the wine bottle on top of the cabinet"))


def test_the_grasp_map_is_probed_beside_relabeling_and_the_better_rolls_out(ws, monkeypatch):
    """Relabeling with the grasp map 'ab' and the scene's own A object hidden is one more probed candidate
    (played by the scripted demonstrator, so it wins); its plan carries the base tasks' grasps."""
    with pytest.raises(ValueError, match="a probe compares strategies: list two or more"):
        probe_list("relabel")
    checkpoint, _, _ = without_latents(ws, "relabel")
    relabeling, seen = worker._controller, []

    def grasp_is_scripted(job, task):
        if job.strategy.grasp_map != "off":
            seen.append(job.plan.relabel.grasp)
            return ScriptedBatch()
        return relabeling(job, task)

    monkeypatch.setattr(worker, "_controller", grasp_is_scripted)
    cfg = SynthesisConfig(strategies=probe_list("relabel,relabel:backdrop=true,relabel:grasp_map=ab:hide_a_object=true"),
                          probe_attempts=2, max_attempts=8,
                          target_per_composition=2, workers=1, envs_per_worker=2, recording=STATE_ONLY)
    plain, backdrop = "policy:relabel:lift=0.05", "policy:relabel:lift=0.05:backdrop=b"
    grasp = "policy:relabel:lift=0.05:grasp=ab:hide=a"
    assert steerings(cfg) == (plain, backdrop, grasp)
    (o,) = synthesize(ws, checkpoint, ["libero_goal_ood"], cfg, progress=False).compositions
    (grasps,) = set(seen)
    assert grasps.a_category == "cream_cheese" and grasps.a_held == held_fingers(ws, TaskRef(suite="libero_goal",
                                                                                            instruction=TASK_A))
    assert (o.steering, o.lam_label) == (grasp, "relabel + grasp map ab + A object hidden")
    assert [(p.steering, p.accepted) for p in o.probes] == [(plain, 0), (backdrop, 0), (grasp, 2)]
    assert sql(ws, "SELECT DISTINCT split_part(worker, '@', 1) FROM synthetic_episodes WHERE steering = ?", [grasp]) == [
        (f"{o.composition_id[-8:]}-relabel-grasp-ab-hide-k0",)]


def test_bad_input_is_refused_before_any_rollout(ws, tmp_path):
    checkpoint = checkpoint_of(ws)
    with pytest.raises(pydantic.ValidationError, match="greater than 0"):
        SynthesisConfig(strategies=[{"name": "tli", "lam": 0}])
    with pytest.raises(pydantic.ValidationError, match="λ > 0"):
        SynthesisConfig(lam_candidates=(8, -1))
    cfg = SynthesisConfig(target_per_composition=1, **SCRIPTED)
    add_composition(ws, "zero_ood", lam=0)
    with pytest.raises(ValueError, match="declares λ = 0.*must be > 0"):
        synthesize(ws, checkpoint, ["zero_ood"], cfg, progress=False)
    with pytest.raises(ValueError, match="base suite 'zero' of 'zero_ood' has no accepted original episodes"):
        synthesize(ws, checkpoint, ["zero_ood"], SynthesisConfig(**SCRIPTED), progress=False)  # no parity target
    with pytest.raises(ValueError, match="camera features none .*would record \\['observation.images.image'.*"
                       "record as they were: `actvla synthesize --no-cameras`"):
        synthesize(ws, checkpoint, ["libero_goal_ood"], SynthesisConfig(driver="scripted", workers=1), progress=False)
    add_composition(ws, "stove_ood", lam=24, base_b="put the bowl on the stove")
    with pytest.raises(ValueError, match="original demonstrations of its base task 'put the bowl on the stove'"):
        synthesize(ws, checkpoint, ["stove_ood"], cfg, progress=False)
    add_composition(ws, "search_ood", lam=None)
    with pytest.raises(ValueError, match="probe needs 8 × 4 attempts"):
        synthesize(ws, checkpoint, ["search_ood"], SynthesisConfig(target_per_composition=1, max_attempts=10,
                                                                   **SCRIPTED), progress=False)
    with pytest.raises(ValueError, match=r"no valid composition has the instruction\(s\) \['juggle'\]; valid ones: \["):
        synthesize(ws, checkpoint, ["libero_goal_ood"], cfg, tasks=["juggle"], progress=False)
    with pytest.raises(ValueError, match="no composed suite 'nowhere_ood'.*actvla compose"):
        synthesize(ws, checkpoint, ["nowhere_ood"], SynthesisConfig(**SCRIPTED), progress=False)
    other = train(ws, [ws / "datasets" / "libero_goal" / "scripted"], "smoke", seed=1, progress=False)
    with pytest.raises(ValueError, match="no latents of checkpoint .*actvla latents"):
        synthesize(ws, Path(other.path), ["libero_goal_ood"], SynthesisConfig(**SCRIPTED), progress=False)
    assert sql(ws, "SELECT count(*) FROM synthetic_episodes") == [(0,)]


KILLED_RUN = textwrap.dedent("""
    import sys
    from pathlib import Path
    from actvla.synthesis import synthesize
    from schemas.recording import RecordingConfig
    from schemas.synthesis import SynthesisConfig
    ws, checkpoint = Path(sys.argv[1]), Path(sys.argv[2])
    cfg = SynthesisConfig(driver="scripted", workers=1, envs_per_worker=1, target_per_composition=3,
                          max_attempts=8, recording=RecordingConfig(cameras=()))
    synthesize(ws, checkpoint, ["libero_goal_ood"], cfg, progress=False)
""")


def episodes_written(info: Path) -> int:
    """total_episodes of a dataset being written; 0 while lerobot rewrites meta/info.json in place (empty mid-write)."""
    try:
        return json.loads(info.read_text())["total_episodes"]
    except (FileNotFoundError, json.JSONDecodeError):
        return 0


def test_killed_run_loses_no_accepted_episode_and_rerun_does_not_duplicate(ws):
    checkpoint = checkpoint_of(ws)
    info = ws / "datasets" / "libero_goal_ood" / "synthetic" / "meta" / "info.json"
    proc = subprocess.Popen([sys.executable, "-c", KILLED_RUN, str(ws), str(checkpoint)], cwd=REPO,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            if episodes_written(info) >= 1:
                break
            time.sleep(0.2)
        assert proc.poll() is None, f"the run ended before it could be killed: {proc.stderr.read().decode()[-2000:]}"
        time.sleep(1.5)  # into the next round: rolling out, staging or recording
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    first = sql(ws, "SELECT episode_uid FROM episodes WHERE origin = 'synthetic' AND dataset_episode_index = 0")
    assert len(first) == 1

    cfg = SynthesisConfig(driver="scripted", workers=1, envs_per_worker=1, target_per_composition=3, max_attempts=8,
                          recording=STATE_ONLY)
    (outcome,) = synthesize(ws, checkpoint, ["libero_goal_ood"], cfg, progress=False).compositions
    assert outcome.stopped == "target" and outcome.accepted == 3
    rows = sql(ws, "SELECT episode_uid, dataset_episode_index FROM episodes WHERE origin = 'synthetic' AND verdict = 'accepted' ORDER BY 2")
    assert [r[1] for r in rows] == [0, 1, 2] and rows[0][0] == first[0][0]
    assert json.loads(info.read_text())["total_episodes"] == 3
    assert sql(ws, "SELECT count(*) FROM synthetic_episodes s ANTI JOIN episodes e USING (episode_uid)") == [(0,)]
    attempts = sql(ws, "SELECT attempt FROM synthetic_episodes ORDER BY attempt")
    assert len(attempts) == len(set(attempts)) == outcome.attempts


def test_two_worker_processes_share_a_round_and_agree_with_one(ws, tmp_path):
    other = Path(shutil.copytree(ws, tmp_path / "other"))
    cfg = dict(strategies=[{"name": "tli", "lam": 3}], max_attempts=4, step_budget=5, target_per_composition=1, envs_per_worker=2, recording=STATE_ONLY)
    synthesize(ws, checkpoint_of(ws), ["libero_goal_ood"], SynthesisConfig(workers=1, **cfg), progress=False)
    synthesize(other, checkpoint_of(other), ["libero_goal_ood"], SynthesisConfig(workers=2, **cfg), progress=False)
    query = """SELECT e.episode_uid, e.seed, e.verdict, e.steps, s.attempt, s.worker FROM episodes e
               JOIN synthetic_episodes s USING (episode_uid) ORDER BY s.attempt"""
    serial, parallel = sql(ws, query), sql(other, query)
    assert [r[:5] for r in serial] == [r[:5] for r in parallel] and [r[4] for r in serial] == [0, 1, 2, 3]
    assert len({r[5].split("@")[1] for r in parallel}) == 2  # two shards, two processes
    assert len({r[5].split("@")[1] for r in serial}) == 1


def test_a_searched_choice_names_where_its_lambda_came_from():
    def plan(declared):
        return CompositionPlan(composition_id="c", ood_suite="o", instruction=OOD_TASK, base_a_suite="g", base_a=TASK_A,
                               base_b_suite="g", base_b=TASK_B, declared_lam=declared, target=1)

    cfg = SynthesisConfig(strategies=probe_list("tli,none"), lam_candidates=(8, 16))
    declared_steered, declared_plain = probe_candidates(plan(24), cfg)
    assert (declared_steered.lam, declared_plain.steering) == (24, "policy:none")
    assert searched_source(plan(24), declared_steered) == "declared"  # the declared λ beat the plain policy
    assert searched_source(plan(24), declared_plain) == "search"
    configured = cfg.model_copy(update={"strategies": (TliParams(lam=16), NoneParams())})
    configured_steered = probe_candidates(plan(24), configured)[0]
    assert configured_steered.lam == 16 and searched_source(plan(24), configured_steered) == "config"
    searched = probe_candidates(plan(None), cfg)
    assert [(c.strategy.name, c.lam) for c in searched] == [("tli", 8), ("tli", 16), ("none", 0)]
    assert {searched_source(plan(None), c) for c in searched} == {"search"}
    # candidates in the listed order (the first wins a tie), each strategy once
    relabel = SynthesisConfig(strategies=probe_list("relabel:backdrop=true,relabel,none"))
    keys = ["policy:relabel:lift=0.05:backdrop=b", "policy:relabel:lift=0.05", "policy:none"]
    both = probe_candidates(plan(24), relabel)
    assert [c.steering for c in both] == keys == list(steerings(relabel)) and {c.lam for c in both} == {0}
    assert [searched_source(plan(24), c) for c in both] == ["relabel", "relabel", "search"]
    assert probe_candidates(plan(24), relabel.model_copy(update={"strategies": (RelabelParams(),)})) == []
    # a prompt switch at the declared query, and one searched over the λ candidates, beside text latents at λ 16
    switch = SynthesisConfig(strategies=probe_list("prompt-switch,tli:lam=16"), lam_candidates=(8, 16))
    assert [(c.steering, c.lam) for c in probe_candidates(plan(24), switch)] == [
        ("policy:prompt-switch", 24), ("policy:add:scale=1:layers=1..", 16)]
    assert [c.lam for c in probe_candidates(plan(None), switch)] == [8, 16, 16]


def test_lambda_choice_and_round_size():
    def probe(lam, accepted, attempts=4):
        return LambdaProbe(composition_id="c", checkpoint_sha256="s", steering="k", lam=lam, attempts=attempts, accepted=accepted)

    assert best_probe([probe(8, 1), probe(16, 3), probe(24, 3)]) == 1  # best yield; a tie goes to the first listed
    assert best_probe([probe(8, 0), probe(16, 0)]) == 0
    assert next_round_size(need=3, attempts=4, accepted=2, left=100, per_round=8) == 6  # yield 1/2: 6 attempts for 3 more
    assert next_round_size(need=3, attempts=0, accepted=0, left=100, per_round=8) == 8  # yield unknown: a full round
    assert next_round_size(need=3, attempts=10, accepted=0, left=5, per_round=8) == 5  # nothing accepted yet: the budget caps


def test_a_recording_unlike_the_originals_is_refused_naming_the_flag_that_matches_them(tmp_path):
    from actvla.recording.features import dataset_features
    from actvla.synthesis.plan import check_same_recording
    from schemas.recording import RecordingConfig

    info = tmp_path / "datasets" / "libero_goal" / "scripted" / "meta" / "info.json"
    info.parent.mkdir(parents=True)
    info.write_text(json.dumps({"features": dataset_features((), RecordingConfig(image_size=64))}))
    check_same_recording(tmp_path, "libero_goal", RecordingConfig(image_size=64))  # the same: accepted
    with pytest.raises(ValueError, match=r"\(64, 64, 3\).*would record.*\(128, 128, 3\).*"
                       r"`actvla synthesize --image-size 64`"):
        check_same_recording(tmp_path, "libero_goal", RecordingConfig())
