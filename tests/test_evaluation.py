"""The evaluation stage on real LIBERO envs with a real (smoke) checkpoint.

A smoke policy fails the tasks; these tests check the protocol and the bookkeeping:
seeds and init states, manifest rows, reruns, parallel workers, steering keys, outputs,
replay-rendered videos, and refusals before any work.
"""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import av
import numpy as np
import pytest
import torch
from policy_datasets import write_goal_dataset

from actvla.evaluation import evaluate
from actvla.evaluation.protocol import EPISODE_SPAN, env_seed, episode_jobs
from actvla.evaluation.results import failure_table, manifest_table, table1
from actvla.evaluation.run import evaluations_dir
from actvla.manifest.compositions import upsert_compositions
from actvla.manifest.db import open_manifest
from actvla.manifest.evaluations import get_evaluation, list_evaluations
from actvla.policy.checkpoint import load_policy
from actvla.policy.controller import PolicyController
from actvla.policy.train import train
from actvla.sim.env import LiberoEnv
from actvla.sim.scene_id import EVALUATION_SEED_START, published_scenes
from actvla.sim.suites import load_init_states, load_suite
from actvla.trajectories import load_trajectory
from schemas.compose import Composition, CompositionSource, CompositionVerdict, TaskRef
from schemas.evaluation import EpisodeResult, EvalPreset, SteeringSpec, TaskEvaluation, get_eval_preset
from schemas.steering import PromptSwitchParams, RelabelParams, TliParams
from reference_data import REFERENCE_OOD

TASK_A = "put the cream cheese in the bowl"
TASK_B = "put the bowl on the plate"
OOD_DIR = REFERENCE_OOD / "libero_goal_ood"
OOD_TASK = "put the cream cheese on the plate"  # A = cream cheese in the bowl, B = bowl on the plate
# 2 seeds x 2 episodes of 6 steps: enough to see seeds, init states and budgets at work
TINY = EvalPreset(name="tiny", seeds=2, episodes=2, videos_per_suite=1, step_budget=6)
ONE = EvalPreset(name="one", seeds=1, episodes=1, videos_per_suite=0, step_budget=4)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    """A smoke checkpoint trained on a real 2-episode state-only libero_goal dataset."""
    ws = tmp_path_factory.mktemp("eval_train_ws")
    os.environ.setdefault("HF_DATASETS_CACHE", str(ws / ".hf-cache"))
    root = write_goal_dataset(
        ws / "datasets" / "libero_goal" / "scripted", (TASK_A, TASK_B), 8,
        lambda episode, step: np.array([0.3 * (-1) ** episode, 0.2, -0.1, 0, 0, 0, -1.0]),
    )
    return Path(train(ws, [root], "smoke", seed=0, progress=False).path)


@pytest.fixture()
def workspace(tmp_path):
    return tmp_path / "ws"


def test_protocol_rows_outputs_videos_and_rerun(workspace, checkpoint):
    report = evaluate(workspace, checkpoint, ["libero_goal"], [TASK_A], TINY, workers=1, progress=False)

    assert [(r.task, r.seed, r.episodes, r.reused) for r in report.evaluations] == [(TASK_A, 0, 2, False), (TASK_A, 1, 2, False)]
    with open_manifest(workspace) as m:
        rows = list_evaluations(m)
        stored = [get_evaluation(m, r.evaluation_id) for r in rows]
    assert len(rows) == 2 and {r.preset for r in rows} == {"tiny"} and rows[0].steering is None
    episodes = [e for s in stored for e in s.episode_results]
    # seed s episode e -> env seed START + s*SPAN+e, init state s*episodes+e (mod 50): each seed its own
    # scenes, each episode its published scene; the smoke policy runs out of budget
    assert [e.env_seed for e in episodes] == [EVALUATION_SEED_START + k for k in (0, 1, EPISODE_SPAN, EPISODE_SPAN + 1)]
    assert [e.init_state_id for e in episodes] == [0, 1, 2, 3]
    published = published_scenes(load_suite("libero_goal").task(TASK_A))
    assert [e.scene for e in episodes] == [published[i] for i in range(4)]
    assert all(e.steps == 6 and e.verdict == "over_budget" and not e.success for e in episodes)
    assert report.suite_result("libero_goal").episodes == 4 and report.average_success_rate == 0.0

    run = report.run_dir
    assert json.loads((run / "results.json").read_text())["run_id"] == report.run_id
    md = (run / "results.md").read_text()
    assert "| policy | steering | preset | libero_goal | Average |" in md
    assert f"| {report.checkpoint_id} | none | tiny | 0.0 | 0.0 |" in md and f"| {TASK_A} | 1 | 0 | 2 |" in md
    assert "| suite | failed | not_lifted |\n|---|---:|---:|\n| libero_goal | 4 | 4 |" in md  # why they failed
    assert (run / "success.png").read_bytes()[:4] == b"\x89PNG"
    # blind trajectories are kept; same seed + init state -> episode 0 of seed 0 and 1 start alike
    trajs = sorted((run / "trajectories").glob("*.npz"))
    assert len(trajs) == 4
    starts = {load_trajectory(p)[1].seed: load_trajectory(p)[1].init_state for p in trajs}
    assert not np.array_equal(starts[EVALUATION_SEED_START], starts[EVALUATION_SEED_START + 1])  # different init states
    # one video, rendered by replay: steps + 1 upright agentview frames
    assert len(report.videos) == 1 and report.replay_mismatches == ()
    with av.open(str(report.videos[0])) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(frames) == 7 and frames[0].shape == (256, 256, 3) and frames[0].std() > 5

    again = evaluate(workspace, checkpoint, ["libero_goal"], [TASK_A], TINY, workers=1, progress=False)
    assert all(r.reused for r in again.evaluations) and again.videos == ()
    assert [r.evaluation_id for r in again.evaluations] == [r.evaluation_id for r in report.evaluations]
    assert not (again.run_dir / "trajectories").exists()
    with open_manifest(workspace) as m:
        assert len(list_evaluations(m)) == 2


def test_n_execute_override_replans_and_is_an_evaluation_of_its_own(workspace, checkpoint):
    """The preset's n_execute re-plans more often than the checkpoint does: other actions, other ids."""
    base = evaluate(workspace, checkpoint, ["libero_goal"], [TASK_A], TINY, workers=1, progress=False)
    every_step = EvalPreset.model_validate({**TINY.model_dump(), "n_execute": 1})
    replanned = evaluate(workspace, checkpoint, ["libero_goal"], [TASK_A], every_step, workers=1, progress=False)
    assert not any(r.reused for r in replanned.evaluations)
    assert {r.preset for r in replanned.evaluations} == {"tiny@execute1"}

    def actions(report) -> list[np.ndarray]:  # in (seed, episode) order
        by_id = {r.evaluation_id: r.seed for r in report.evaluations}
        paths = sorted((report.run_dir / "trajectories").glob("*.npz"),
                       key=lambda p: (by_id[p.name.rsplit("-", 1)[0]], p.name))
        return [load_trajectory(p)[1].actions for p in paths]

    # the same start: the first query agrees; the smoke checkpoint executes 2 of 4, the override 1
    for a, b in zip(actions(base), actions(replanned), strict=True):
        assert np.array_equal(a[0], b[0]) and not np.array_equal(a, b)
    with pytest.raises(ValueError, match="n_execute=5 must be in 1..chunk_len=4"):
        evaluate(workspace, checkpoint, ["libero_goal"], [TASK_A],
                 EvalPreset.model_validate({**TINY.model_dump(), "n_execute": 5}), workers=1, progress=False)
    with pytest.raises(ValueError, match="greater than or equal to 1"):
        EvalPreset.model_validate({**TINY.model_dump(), "n_execute": 0})


def test_two_worker_processes_reproduce_one_worker(workspace, checkpoint):
    """Spawned workers roll out the same episodes as the parent process, bit for bit."""
    kwargs = dict(checkpoint_dir=checkpoint, suites=["libero_goal", str(OOD_DIR)], tasks=[TASK_A, OOD_TASK],
                  preset=EvalPreset(name="pair", seeds=1, episodes=2, videos_per_suite=0, step_budget=5), progress=False)
    serial = evaluate(workspace / "serial", workers=1, **kwargs)
    parallel = evaluate(workspace / "parallel", workers=2, **kwargs)
    assert not any(r.reused for r in parallel.evaluations)
    assert [s.suite for s in parallel.suites] == ["libero_goal", "libero_goal_ood"]

    def actions(run: Path) -> dict:
        return {p.name: load_trajectory(p)[1].actions for p in (run / "trajectories").glob("*.npz")}

    a, b = actions(serial.run_dir), actions(parallel.run_dir)
    assert sorted(a) == sorted(b) and len(a) == 4
    for name in a:
        np.testing.assert_array_equal(a[name], b[name])
    ood = next(r for r in parallel.evaluations if r.suite == "libero_goal_ood")
    with open_manifest(workspace / "parallel") as m:
        # the packaged suite's held-out scenes
        assert [e.init_state_id for e in get_evaluation(m, ood.evaluation_id).episode_results] == [0, 1]


def test_steering_is_part_of_the_key(workspace, checkpoint, tmp_path):
    policy = load_policy(checkpoint)
    task = load_suite("libero_goal").task(TASK_A)
    with LiberoEnv(task) as env:
        obs, _ = env.reset(seed=0, init_state=load_init_states(task)[0])
        probe = PolicyController(policy, TASK_A)
        probe.reset(env, obs)
        batch = probe.frame_batch(obs)
    latents = {t: policy.capture_text_latents({**batch, "task": t})[0] for t in (TASK_A, TASK_B)}
    torch.save(latents, tmp_path / "latents.pt")

    args = (workspace, checkpoint, [str(OOD_DIR)], [OOD_TASK], ONE)
    plain = evaluate(*args, workers=1, progress=False)
    switch = evaluate(*args, SteeringSpec(strategy=PromptSwitchParams(lam=1)), workers=1, progress=False)
    steered = evaluate(*args, SteeringSpec(strategy=TliParams(scale=4.0), latents_file=tmp_path / "latents.pt"),
                       workers=1, progress=False)
    relabeled = evaluate(*args, SteeringSpec(strategy=RelabelParams()), workers=1, progress=False)
    backdropped = evaluate(*args, SteeringSpec(strategy=RelabelParams(backdrop=True)), workers=1, progress=False)
    rows = [r.evaluations[0] for r in (plain, switch, steered, relabeled, backdropped)]
    assert [r.steering for r in rows] == [None, "prompt_switch(q=1)", "latents(add, scale=4, layers=1.., lam=λ, file=latents.pt)",
                                          "relabel(lift=0.05)", "relabel(lift=0.05, backdrop=b)"]
    # the switch query set, else the reference pairs.csv's λ next to the BDDL directory
    assert [r.steering_lam for r in rows] == [None, 1, 24, 0, 0]
    assert len({r.evaluation_id for r in rows}) == 5 and not any(r.reused for r in rows)
    assert len(manifest_table(workspace).splitlines()) == 2 + 5  # header, rule, one row per steering
    plain_actions, steered_actions, relabeled_actions, backdropped_actions = (
        load_trajectory(next((r.run_dir / "trajectories").glob("*.npz")))[1].actions
        for r in (plain, steered, relabeled, backdropped)
    )
    assert not np.allclose(plain_actions, steered_actions)
    np.testing.assert_allclose(backdropped_actions, relabeled_actions)  # a backdrop is B's: nothing lifts, all is A
    task = load_suite(str(OOD_DIR)).task(OOD_TASK)
    with LiberoEnv(task) as env:  # nothing lifts in 4 steps: relabeled = the policy prompted with A's instruction
        episode, init = rows[3].episode_results[0], load_init_states(task)
        obs, _ = env.reset(seed=episode.env_seed, init_state=None if episode.init_state_id < 0 else init[episode.init_state_id])
        prompted_a = PolicyController(policy, TASK_A)
        prompted_a.reset(env, obs)
        first = prompted_a.act(obs)
    np.testing.assert_allclose(relabeled_actions[0], first, atol=1e-5)


def test_composed_suite_of_the_workspace_steers_with_its_compositions_table(workspace, checkpoint):
    composed = workspace / "compositions" / "my_goal_ood"
    composed.mkdir(parents=True)
    bddl = shutil.copy(OOD_DIR / "put_the_cream_cheese_on_the_plate.bddl", composed)
    with open_manifest(workspace) as m:
        upsert_compositions(m, [Composition(
            composition_id="c1", ood_suite="my_goal_ood", base_a=TaskRef(suite="libero_goal", instruction=TASK_A),
            base_b=TaskRef(suite="libero_goal", instruction=TASK_B), instruction=OOD_TASK, bddl_path=Path(bddl),
            verdict=CompositionVerdict.VALID, lambda_policy_queries=7, source=CompositionSource.ENUMERATED,
        )])
    report = evaluate(workspace, checkpoint, ["my_goal_ood"], None, ONE, SteeringSpec(strategy=PromptSwitchParams()),
                      workers=1, progress=False)
    (row,) = report.evaluations
    assert (row.suite, row.task, row.steering, row.steering_lam) == ("my_goal_ood", OOD_TASK, "prompt_switch(q=λ)", 7)


def test_bad_input_is_refused_before_any_work(workspace, checkpoint, tmp_path):
    with pytest.raises(ValueError, match="unknown task 'put the banana in the sink'"):
        evaluate(workspace, checkpoint, ["libero_goal"], ["put the banana in the sink"], ONE, workers=1)
    with pytest.raises(ValueError, match="unknown suite 'libero_nowhere'.*actvla compose"):
        evaluate(workspace, checkpoint, ["libero_nowhere"], None, ONE, workers=1)
    with pytest.raises(ValueError, match="unknown evaluation preset"):
        evaluate(workspace, checkpoint, ["libero_goal"], [TASK_A], "huge", workers=1)

    broken = tmp_path / "broken-checkpoint"
    shutil.copytree(checkpoint, broken)
    config = json.loads((broken / "config.json").read_text())
    config["model"]["n_experts"] = 8  # a field this code does not know
    (broken / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="does not match"):
        evaluate(workspace, broken, ["libero_goal"], [TASK_A], ONE, workers=1)

    with pytest.raises(ValueError, match="base tasks"):  # a base task is no composition
        evaluate(workspace, checkpoint, ["libero_goal"], [TASK_A], ONE, SteeringSpec(strategy=PromptSwitchParams()), workers=1)
    with pytest.raises(FileNotFoundError, match="latents file"):
        evaluate(workspace, checkpoint, [str(OOD_DIR)], [OOD_TASK], ONE,
                 SteeringSpec(strategy=TliParams(), latents_file=tmp_path / "none.pt"), workers=1)
    unsuited = tmp_path / "unsuited" / "libero_goal_ood"  # a pairs.csv without the base tasks' suites
    unsuited.mkdir(parents=True)
    shutil.copy(OOD_DIR / "put_the_cream_cheese_on_the_plate.bddl", unsuited)
    (unsuited.parent / "pairs.csv").write_text(
        f"suite,instruction,task_a_instruction,task_b_instruction,lambda_policy_queries\n"
        f"libero_goal_ood,{OOD_TASK},{TASK_A},{TASK_B},24\n")
    with pytest.raises(ValueError, match="add task_a_suite and task_b_suite columns"):
        evaluate(workspace, checkpoint, [str(unsuited)], [OOD_TASK], ONE, SteeringSpec(strategy=RelabelParams()), workers=1)
    assert not evaluations_dir(workspace).exists()
    if (workspace / "manifest.duckdb").exists():
        with open_manifest(workspace) as m:
            assert list_evaluations(m) == []


def test_the_paper_preset_runs_every_init_state_once_per_seed_and_smaller_presets_spread_them():
    task = load_suite("libero_goal").task(TASK_A)
    paper, default = get_eval_preset("paper"), get_eval_preset("default")
    for seed in range(paper.seeds):
        assert [j.init_state_id for j in episode_jobs(task, seed, paper)] == list(range(50))  # LIBERO's protocol
    assert [j.init_state_id for s in range(2) for j in episode_jobs(task, s, default)] == list(range(20))


def test_env_seeds_are_distinct_per_seed_and_episode():
    seeds = {env_seed(s, e) for s in range(3) for e in range(50)}
    assert len(seeds) == 150 and min(seeds) >= EVALUATION_SEED_START  # none a training stage may draw
    with pytest.raises(ValueError, match="episode"):
        env_seed(0, EPISODE_SPAN)


def test_table1_averages_suites_unweighted():
    def row(suite, seed, successes, episodes, checkpoint="ck", steering=None):
        return TaskEvaluation(
            evaluation_id=f"{checkpoint}{suite}{seed}", checkpoint_id=checkpoint, checkpoint_sha256="0" * 64,
            suite=suite, task="t", seed=seed, episodes=episodes, successes=successes,
            success_rate=successes / episodes, step_budget=300, steering=steering, preset="p", run_id="r",
            code_version="c",
        )

    rows = [row("goal", 0, 9, 10), row("spatial", 0, 0, 10), row("spatial", 1, 10, 10),  # goal 90, spatial 50
            row("goal", 0, 1, 10, steering="prompt_switch(q=λ)")]
    lines = table1(rows).splitlines()
    assert lines[0] == "| policy | steering | preset | goal | spatial | Average |"
    assert lines[2] == "| ck | none | p | 90.0 | 50.0 | 70.0 |"  # not the episode-weighted 63.3
    assert lines[3] == "| ck | prompt_switch(q=λ) | p | 10.0 | – | – |"


def test_failure_table_counts_modes_per_suite_and_falls_back_to_the_verdict():
    def episode(i, verdict, reason, success=False):
        return EpisodeResult(episode=i, env_seed=i, init_state_id=0, success=success, steps=9, verdict=verdict, reason=reason)

    episodes = (episode(0, "accepted", "", success=True),
                episode(1, "over_budget", "no success within 9 steps; held: cream_cheese_1 still in the gripper, 9 cm from plate_1"),
                episode(2, "over_budget", "no success within 9 steps; held: cream_cheese_1 still in the gripper, 4 cm from plate_1"),
                episode(3, "over_budget", "no success within 9 steps"),  # recorded before failure modes existed
                episode(4, "exception", "RuntimeError: boom"))
    row = TaskEvaluation(evaluation_id="e", checkpoint_id="ck", checkpoint_sha256="0" * 64, suite="goal", task="t", seed=0,
                         episodes=5, successes=1, success_rate=0.2, step_budget=9, preset="p", run_id="r", code_version="c",
                         episode_results=episodes)
    assert failure_table([row]).splitlines() == [
        "| suite | failed | exception | held | over_budget |", "|---|---:|---:|---:|---:|", "| goal | 4 | 1 | 2 | 1 |"]


def test_lockstep_batches_run_the_same_episodes_as_one_env_at_a_time(workspace, checkpoint):
    """Envs of a task stepped together, one batched forward per query: the same starts, steps and outcomes;
    actions equal up to the batched matmul's rounding (a batch of 4 vs 1 differs below 1e-6)."""
    preset = EvalPreset(name="lock", seeds=1, episodes=4, videos_per_suite=0, step_budget=12)
    runs = {e: evaluate(workspace / f"e{e}", checkpoint, ["libero_goal"], [TASK_A], preset, workers=1,
                        progress=False, envs_per_worker=e) for e in (1, 4)}

    def episodes(report):
        with open_manifest(report.run_dir.parent.parent) as m:
            return get_evaluation(m, report.evaluations[0].evaluation_id).episode_results

    one, four = episodes(runs[1]), episodes(runs[4])
    assert [(e.env_seed, e.init_state_id, e.scene, e.steps, e.verdict) for e in one] == \
           [(e.env_seed, e.init_state_id, e.scene, e.steps, e.verdict) for e in four]
    for name in sorted(p.name for p in (runs[1].run_dir / "trajectories").glob("*.npz")):
        a, b = (load_trajectory(runs[e].run_dir / "trajectories" / name)[1].actions for e in (1, 4))
        np.testing.assert_allclose(a, b, atol=1e-6)
    with pytest.raises(ValueError, match="envs_per_worker must be >= 1"):
        evaluate(workspace, checkpoint, ["libero_goal"], [TASK_A], preset, workers=1, progress=False, envs_per_worker=0)
