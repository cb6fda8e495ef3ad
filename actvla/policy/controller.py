"""Closed-loop adapter: (policy, instruction [, steering]) -> the rollout Controller protocol.

Observation features come from the recorder's `frame_from_obs`, so the policy sees at
test time exactly the numbers it was trained on. The adapter re-plans every `n_execute`
steps and counts policy queries i (0-based) for the steering schedule α(i). A policy that
reads the fingers' motion (ModelConfig.finger_motion) also gets the state of the step before
each query, as its training frames did.
"""
from __future__ import annotations

import numpy as np

from actvla.policy.featurize import PREVIOUS_STATE
from actvla.policy.steering import TextSteering
from actvla.recording.features import frame_from_obs, scene_instances, state_from_obs
from schemas.recording import STATE_ONLY, RecordingConfig

_NO_ACTION = np.zeros(7, dtype=np.float32)


def env_options(policy) -> dict:
    """LiberoEnv keywords the policy's inputs need: both cameras at its image size in its render profile;
    rollouts of a policy that reads no camera run blind."""
    inputs = policy.inputs
    if inputs.image_size is None:
        return {}
    return {"render": True, "image_size": inputs.image_size, "render_profile": inputs.render_profile}


def checked_n_execute(policy, n_execute: int | None, steering: TextSteering | None) -> int:
    """Actions executed per query (default: the policy's), after checking it and the steering fit the policy."""
    n = n_execute or policy.n_execute
    if not 1 <= n <= policy.chunk_len:
        raise ValueError(f"n_execute={n} must be in 1..chunk_len={policy.chunk_len}")
    if steering is not None and steering.t_a.shape[0] != policy.n_layers:
        raise ValueError(f"steering latents have {steering.t_a.shape[0]} layers, the policy {policy.n_layers}")
    return n


class PolicyController:
    """Drives a LiberoEnv with a Policy; optional text-latent steering or a prompt switch.

    `switch=(q, instruction)` gives the prompt-switching baseline: from query q on the
    policy is prompted with `instruction` instead.
    """

    def __init__(
        self,
        policy,
        instruction: str,
        *,
        n_execute: int | None = None,
        steering: TextSteering | None = None,
        switch: tuple[int, str] | None = None,
    ):
        self.policy = policy
        self.instruction = instruction
        self.n_execute = checked_n_execute(policy, n_execute, steering)
        self.steering = steering
        self.switch = switch
        self.gave_up = ""
        self._env = None
        self._plan: list[np.ndarray] = []
        self.queries = 0
        inputs = policy.inputs
        self.reads_previous = inputs.previous_state
        self._previous: np.ndarray | None = None
        self._recording = STATE_ONLY if inputs.image_size is None else RecordingConfig(image_size=inputs.image_size)

    def reset(self, env, obs: dict) -> None:
        self._env = env
        self._instances = scene_instances(env.task)
        self._plan = []
        self.queries = 0
        self.gave_up = ""
        self._previous = None

    def prompt(self, query: int) -> str:
        if self.switch is not None and query >= self.switch[0]:
            return self.switch[1]
        return self.instruction

    def act(self, obs: dict) -> np.ndarray:
        if self._env is None:
            raise RuntimeError("PolicyController.act called before reset(env, obs)")
        if not self._plan:
            chunk = self._query(obs)
            self._plan = list(chunk[: self.n_execute])
            self.queries += 1
        action = self._plan.pop(0)
        if not self._plan:
            self.remember(obs)
        return np.clip(action, -1.0, 1.0)

    def remember(self, obs: dict) -> None:
        """Keep the state of the step before a query (`obs`: the observation the last planned action is taken from)."""
        if self.reads_previous:
            self._previous = state_from_obs(obs)

    def _query(self, obs: dict) -> np.ndarray:
        batch = self.frame_batch(obs)
        if self.steering is None:
            return self.policy.predict_chunk(batch)[0]
        with self.policy.steer(self.steering.deltas(self.queries), mode=self.steering.mode):
            return self.policy.predict_chunk(batch)[0]

    def frame_batch(self, obs: dict) -> dict:
        """The current observation as a batch of one, in the recorder's feature format."""
        frame = frame_from_obs(self._env, obs, _NO_ACTION, self.prompt(self.queries), self._instances, self._recording)
        batch = {k: np.asarray(v)[None] for k, v in frame.items() if k not in ("task", "action")}
        for key in [k for k in batch if k.startswith("observation.images.")]:
            batch[key] = batch[key].transpose(0, 3, 1, 2).astype(np.float32) / 255.0
        batch["task"] = frame["task"]
        batch["instances"] = list(self._instances)
        if self.reads_previous:  # an episode's first query has no step before it: no motion yet, as in training
            previous = frame["observation.state"] if self._previous is None else self._previous
            batch[PREVIOUS_STATE] = np.asarray(previous, dtype=np.float32)[None]
        return batch
