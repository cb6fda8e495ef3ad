"""The policy in a real LIBERO env: recorder features -> dataset -> training -> controller."""
from __future__ import annotations

import math
import os

import numpy as np
import pytest

from actvla.policy.checkpoint import load_policy
from actvla.policy.controller import PolicyController
from actvla.policy.featurize import PREVIOUS_STATE
from actvla.policy.steering import TextSteering
from actvla.policy.train import train
from actvla.recording.features import dataset_features, frame_from_obs, scene_instances, state_from_obs
from actvla.sim.env import LiberoEnv
from actvla.sim.rollout import rollout
from actvla.sim.suites import load_init_states, load_suite
from actvla.synthesis.lockstep import SteeredPolicyBatch, Start, lockstep_rollouts
from schemas.policy import get_preset
from schemas.recording import STATE_ONLY

TASK_A = "put the cream cheese in the bowl"
TASK_B = "put the bowl on the plate"


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    """A real 2-episode state-only dataset of libero_goal, recorded with the recorder's features."""
    ws = tmp_path_factory.mktemp("closed_loop_ws")
    os.environ.setdefault("HF_DATASETS_CACHE", str(ws / ".hf-cache"))
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    suite = load_suite("libero_goal")
    task = suite.task(TASK_A)
    names = scene_instances(task)
    init = load_init_states(task)
    root = ws / "datasets" / "libero_goal" / "scripted"
    ds = LeRobotDataset.create("test/goal", fps=20, features=dataset_features(names, STATE_ONLY), root=root,
                               use_videos=False)
    env = LiberoEnv(task)
    first_frames = []
    for episode, instruction in enumerate((TASK_A, TASK_B)):
        obs, _ = env.reset(seed=episode, init_state=init[episode])
        for step in range(12):
            action = np.array([0.3 * (-1) ** episode, 0.2, -0.1, 0, 0, 0, -1.0])
            frame = frame_from_obs(env, obs, action, instruction, names, STATE_ONLY)
            if step == 0:
                first_frames.append(frame)
            ds.add_frame(frame)
            obs = env.step(action).obs
        ds.save_episode()
    ds.finalize()
    record = train(ws, [root], "smoke", seed=0, progress=False)
    yield env, task, init, load_policy(record.path), first_frames, (ws, root)
    env.close()


def test_controller_sees_exactly_the_recorded_features(scene):
    env, task, init, policy, first_frames, _ = scene
    controller = PolicyController(policy, TASK_A)
    obs, _ = env.reset(seed=0, init_state=init[0])
    controller.reset(env, obs)
    batch = controller.frame_batch(obs)
    for key in ("observation.state", "observation.joint_pos", "observation.objects"):
        np.testing.assert_array_equal(batch[key][0], first_frames[0][key])
    assert batch["task"] == TASK_A


def test_rollout_replans_every_n_execute_steps_with_and_without_steering(scene):
    env, task, init, policy, _, _ = scene
    budget = 9
    plain = PolicyController(policy, TASK_A)
    traj = rollout(env, plain, seed=0, init_state=init[0], init_state_id=0, step_budget=budget)
    assert traj.verdict == "over_budget" and traj.steps == budget
    assert plain.queries == math.ceil(budget / policy.n_execute)
    assert np.abs(traj.actions).max() <= 1.0

    obs, _ = env.reset(seed=0, init_state=init[0])
    probe = PolicyController(policy, TASK_A)
    probe.reset(env, obs)
    batch = probe.frame_batch(obs)
    t_a = policy.capture_text_latents({**batch, "task": TASK_A})[0]
    t_b = policy.capture_text_latents({**batch, "task": TASK_B})[0]
    steered = PolicyController(policy, TASK_A, steering=TextSteering(t_a, t_b, lam=2, scale=4.0))
    steered_traj = rollout(env, steered, seed=0, init_state=init[0], init_state_id=0, step_budget=budget)
    assert steered_traj.steps == budget and steered.queries == plain.queries, steered_traj.reason
    assert not np.allclose(steered_traj.actions, traj.actions)

    again = rollout(env, PolicyController(policy, TASK_A), seed=0, init_state=init[0], init_state_id=0,
                    step_budget=budget)
    np.testing.assert_array_equal(again.actions, traj.actions)  # steering left no hooks behind


def test_prompt_switch_changes_the_instruction_from_query_q(scene):
    env, task, init, policy, _, _ = scene
    controller = PolicyController(policy, TASK_A, switch=(2, TASK_B))
    assert [controller.prompt(q) for q in range(4)] == [TASK_A, TASK_A, TASK_B, TASK_B]
    with pytest.raises(ValueError, match="n_execute"):
        PolicyController(policy, TASK_A, n_execute=policy.chunk_len + 1)
    with pytest.raises(RuntimeError, match="before reset"):
        PolicyController(policy, TASK_A).act({})


class StateLog:
    """A controller wrapper that logs the state of every observation it acts on, and the policy's batches."""

    def __init__(self, inner, policy):
        self.inner, self.states, self.batches = inner, [], []
        predict = policy.predict_chunk
        policy.predict_chunk = lambda batch: (self.batches.append(batch), predict(batch))[1]

    def reset(self, env, obs):
        self.inner.reset(env, obs)

    def act(self, obs):
        self.states.append(state_from_obs(obs))
        return self.inner.act(obs)


def test_a_finger_motion_policy_is_given_the_state_of_the_step_before_each_query(scene):
    """As its training frames were: the state one step before (at the first query, its own)."""
    env, task, init, plain, _, (ws, root) = scene
    smoke = get_preset("smoke")
    preset = smoke.model_copy(update={"model": smoke.model.model_copy(update={"finger_motion": True})})
    policy = load_policy(train(ws, [root], preset, seed=0, progress=False).path)
    assert len(policy.config.stats.proprio_mean) == len(plain.config.stats.proprio_mean) + 2  # two finger motions
    budget = 3 * policy.n_execute + 1
    log = StateLog(PolicyController(policy, TASK_A), policy)
    rollout(env, log, seed=0, init_state=init[0], init_state_id=0, step_budget=budget)
    assert len(log.batches) == 4
    queried_at = [q * policy.n_execute for q in range(4)]
    for step, batch in zip(queried_at, log.batches):
        np.testing.assert_array_equal(batch["observation.state"][0], log.states[step])
        np.testing.assert_array_equal(batch[PREVIOUS_STATE][0], log.states[max(step - 1, 0)])
    obs, _ = env.reset(seed=0, init_state=init[0])
    without = PolicyController(plain, TASK_A)
    without.reset(env, obs)
    assert PREVIOUS_STATE not in without.frame_batch(obs)  # a policy that does not read it is not given it

    lockstep = SteeredPolicyBatch(policy, TASK_A, None)
    seen = []
    act = lockstep.act
    lockstep.act = lambda active, observe: (seen.append(state_from_obs(observe(0))), act(active, observe))[1]
    log.batches.clear()
    (traj,) = lockstep_rollouts([env], lockstep, [Start(seed=0, init_state=init[0], init_state_id=0)], budget)
    assert traj.steps == budget and len(log.batches) == 4
    for step, batch in zip(queried_at, log.batches):
        np.testing.assert_array_equal(batch[PREVIOUS_STATE][0], seen[max(step - 1, 0)])
