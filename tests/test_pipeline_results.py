"""act-pipeline's comparison of its arms (actvla.pipeline_results) on real rollouts of the composed task it shows.

The arms' evaluations are laid out as `evaluate` leaves them (rows, one trajectory file per episode); the
trajectories are real: the scripted demonstrator solving a held-out scene of the composition stands in for
arm (c)'s policy, a still arm for a failing (a). The smoke pipeline (tests/test_flows.py) runs the stage itself.
"""
from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest

from actvla.demonstrator import collect
from actvla.evaluation.run import evaluations_dir
from actvla.pipeline_results import VIDEO_SIZE, before_after, pipeline_results, results_markdown
from actvla.sim.env import LiberoEnv
from actvla.sim.rollout import rollout
from actvla.sim.suites import load_init_states, load_suite
from actvla.trajectories import save_trajectory
from schemas.episode import Trajectory
from schemas.evaluation import EpisodeResult, EvaluationReport, TaskEvaluation
from schemas.pipeline import SHOWN_COMPOSITION, PipelineConfig
from schemas.policy import CheckpointRecord, PolicyInputs
from schemas.synthesis import CompositionOutcome, LambdaProbe, SynthesisReport

OOD = "libero_goal_ood"
COMPOSED = f"{OOD}: {SHOWN_COMPOSITION}"
START = CheckpointRecord(checkpoint_id="ckA", path="ckA", sha256="ckA", preset="demo", seed=0, steps=1500,
                         final_loss=0.0, train_wall_s=1.0, samples_per_s=1.0, datasets=(), code_version="test")
STATE_READER = PolicyInputs(features=("observation.state", "observation.objects", "instances", "task"), privileged=True)
CAMERA_ONLY = PolicyInputs(features=("observation.images.image", "observation.images.image2", "observation.state", "task"),
                           privileged=False, image_size=64, render_profile="stock")


class Still:
    """Sends no motion: never solves anything."""

    def reset(self, env, obs) -> None:
        pass

    def act(self, obs) -> np.ndarray:
        return np.zeros(7)


@pytest.fixture(scope="module")
def rollouts() -> dict[str, Trajectory]:
    """The composition's held-out scene 0 solved by the scripted demonstrator, and a still arm's 20 steps there."""
    task = load_suite(OOD).task(SHOWN_COMPOSITION)
    with LiberoEnv(task) as env:
        solved = next(collect(task, 1, env=env))
        still = rollout(env, Still(), seed=7, init_state=load_init_states(task)[0], init_state_id=0, step_budget=20)
    assert solved.success and not still.success
    return {"solved": solved, "still": still}


def arm(workspace: Path, checkpoint: str, episodes: list[Trajectory], reads: PolicyInputs = STATE_READER,
        ) -> EvaluationReport:
    """One arm's evaluation of the composed task (evaluation seed 0) as `evaluate` writes it."""
    run, eid = f"run-{checkpoint}", f"eval-{checkpoint}"
    for i, traj in enumerate(episodes):
        save_trajectory(evaluations_dir(workspace) / run / "trajectories", f"{eid}-{i:04d}", traj)
    results = tuple(EpisodeResult(episode=i, env_seed=t.seed, init_state_id=t.init_state_id, success=t.success,
                                  steps=t.steps, verdict=t.verdict.value) for i, t in enumerate(episodes))
    wins = sum(t.success for t in episodes)
    row = TaskEvaluation(evaluation_id=eid, checkpoint_id=checkpoint, checkpoint_sha256=checkpoint, suite=OOD,
                         task=SHOWN_COMPOSITION, seed=0, episodes=len(episodes), successes=wins,
                         success_rate=wins / len(episodes), step_budget=300, preset="demo", run_id=run,
                         code_version="test", episode_results=results)
    return EvaluationReport(run_id=run, run_dir=evaluations_dir(workspace) / run, checkpoint_id=checkpoint,
                            checkpoint_sha256=checkpoint, policy_reads=reads, preset="demo", steering=None,
                            evaluations=(row,), suites=(),
                            average_success_rate=wins / len(episodes))


def test_the_video_replays_a_scene_a_fails_and_c_solves_side_by_side(tmp_path, rollouts):
    solved, still = rollouts["solved"], rollouts["still"]
    original = arm(tmp_path, "ckA", [solved, still])  # (a) solves episode 0, fails episode 1
    retrained = arm(tmp_path, "ckC", [still, solved])  # (c) the other way round
    video = before_after(tmp_path, original, retrained, [COMPOSED], tmp_path / "out")

    assert (video["episode"], video["env_seed"], video["replay"]) == (1, 7, "bitwise the rollouts")
    path = Path(video["path"])
    assert path.name == "before_after__put_the_cream_cheese_on_top_of_the_cabinet__ckA__ckC__envseed7.mp4"
    with av.open(str(path)) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    # the longer replay's frames (its start and one per action), (a) left, a divider, (c) right
    assert len(frames) == solved.steps + 1 and frames[0].shape == (VIDEO_SIZE, 2 * VIDEO_SIZE + 4, 3)
    left, right = frames[-1][:, :VIDEO_SIZE], frames[-1][:, VIDEO_SIZE + 4:]
    assert np.abs(left.astype(int) - right.astype(int)).mean() > 1  # the still arm and the solved scene differ
    written = path.stat().st_mtime_ns
    assert before_after(tmp_path, original, retrained, [COMPOSED], tmp_path / "out") == video
    assert path.stat().st_mtime_ns == written  # kept, not rendered again

    # no scene that (a) fails and (c) solves, or a task that is not composed: no video
    assert before_after(tmp_path, original, arm(tmp_path, "ckD", [solved, still]), [COMPOSED], tmp_path / "o2") is None
    assert before_after(tmp_path, original, retrained, [], tmp_path / "o3") is None


def test_the_table_names_seeds_episodes_yields_and_what_reads_privileged_state(tmp_path, rollouts):
    solved, still = rollouts["solved"], rollouts["still"]
    cfg = PipelineConfig(workspace=tmp_path, evaluate={"preset": {"episodes": 2}})  # the default preset, 2 episodes
    probes = tuple(LambdaProbe(composition_id="c1", checkpoint_sha256="ckA", steering=key, lam=0, attempts=8,
                               accepted=n)
                   for key, n in [("policy:relabel:lift=0.05", 1), ("policy:relabel:lift=0.05:grasp=ab", 8),
                                  ("policy:none", 0)])
    synthesis = SynthesisReport(run_id="r", checkpoint_sha256="ckA", parity={OOD: 1.0}, compositions=(
        CompositionOutcome(composition_id="c1", ood_suite=OOD, instruction=SHOWN_COMPOSITION, lam=0,
                           lam_source="relabel", steering="policy:relabel:lift=0.05:grasp=ab", probes=probes,
                           target=20, accepted=21, in_dataset=21, attempts=36, stopped="target"),))
    original, retrained = arm(tmp_path, "ckA", [still, still]), arm(tmp_path, "ckC", [solved, still])
    results = pipeline_results(cfg, START, original, retrained, [synthesis], {"train": 200.0})
    assert results["composed"] == [COMPOSED] and results["training_seed"] == 0
    assert results["evaluation"] == {"preset": "demo", "seeds": [0], "episodes_per_seed": 2}
    assert results["arms"]["synthetic"][COMPOSED] == {"suite": OOD, "task": SHOWN_COMPOSITION, "successes": 1,
                                                    "episodes": 2, "seeds": [0]}
    assert results["privileged"]["policy_privileged"]
    assert results["privileged"]["privileged_strategies"] == ["relabel", "relabel + grasp map ab"]

    text = results_markdown({**results, "video": None})
    assert "Training seed 0; evaluation seed 0, 2 episodes per task, seed and arm" in text
    assert f"| **{SHOWN_COMPOSITION}** (composed) | {OOD} | 0% (0/2) | 50% (1/2) |" in text
    assert (f"| {SHOWN_COMPOSITION} | 1 | 21/36 | probes relabel 1/8; relabel + grasp map ab 8/8; unsteered 0/8; "
            "rolled out: relabel + grasp map ab 12/12 |") in text
    assert ("the policy reads every object's simulator pose and identity (observation.state, observation.objects, "
            "instances, task): privileged state") in text
    assert "relabel + grasp map ab: rewrites the policy's object names and (backdrop, grasp map, hide) poses: " \
           "privileged state" in text
    assert "Before/after video: none" in text


def test_a_run_from_a_given_camera_only_policy_reports_its_own_seed_and_what_it_reads(tmp_path, rollouts):
    """Started from a LeRobot spec (train null): the seed is the given checkpoint's, and the policy's inputs, not a
    train config, say that it reads no privileged state."""
    solved, still = rollouts["solved"], rollouts["still"]
    given = START.model_copy(update={"checkpoint_id": "lerobot-pi05-abc", "preset": "lerobot:pi05", "seed": 3})
    cfg = PipelineConfig(workspace=tmp_path, train=None, policy="lerobot:/somewhere/pretrained_model",
                         evaluate={"preset": {"episodes": 2}}, synthesize={"config": {"strategies": [{"name": "tli"}]}})
    original = arm(tmp_path, "ckA", [still, still], CAMERA_ONLY)
    results = pipeline_results(cfg, given, original, arm(tmp_path, "ckC", [solved, still], CAMERA_ONLY), [], {})
    assert (results["training_seed"], results["recipe"]) == (3, None)
    assert results["start"] == {"checkpoint": "lerobot-pi05-abc", "preset": "lerobot:pi05",
                                "given": "lerobot:/somewhere/pretrained_model"}
    assert not results["privileged"]["policy_privileged"] and results["privileged"]["privileged_strategies"] == []
    text = results_markdown({**results, "video": None})
    assert "Arm (a): the given policy lerobot-pi05-abc; arm (c): it retrained with its own recipe" in text
    assert "Training seed 3" in text
    assert ("the policy reads the cameras, the robot's own state and the instruction only (observation.images.image, "
            "observation.images.image2, observation.state, task): no privileged state") in text
