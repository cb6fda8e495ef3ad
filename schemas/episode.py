"""Records of attempted episodes: what the rollout stages hand to recording and to the manifest."""
from __future__ import annotations

from datetime import datetime, timezone
from enum import StrEnum

import numpy as np
from pydantic import BaseModel, ConfigDict, Field


class Origin(StrEnum):
    SCRIPTED = "scripted"  # our waypoint demonstrator, standing in for human teleoperation
    INGESTED = "ingested"  # a user's existing LeRobot LIBERO dataset
    SYNTHETIC = "synthetic"  # steered policy rollouts that passed the filter
    # another policy's accepted composed-task rollouts replayed with both cameras (actvla.teacher): training data
    # for the camera-only policy from a MimicGen-like generator, never counted as synthetic (self-steering)
    TEACHER = "teacher"


class Verdict(StrEnum):
    ACCEPTED = "accepted"
    FAILED = "failed"  # the episode ended (e.g. controller gave up) without success
    OVER_BUDGET = "over_budget"  # success predicate never held within the step budget
    REPLAY_MISMATCH = "replay_mismatch"  # re-simulation with cameras did not reproduce it
    EXCEPTION = "exception"


class Trajectory(BaseModel):
    """A blind (render-free) rollout: enough to re-simulate it exactly with cameras on."""

    model_config = ConfigDict(arbitrary_types_allowed=True)

    suite: str
    task: str = Field(description="instruction")
    seed: int
    init_state_id: int = Field(description="row of the task's init-state file; -1 = sampled at reset")
    init_state: np.ndarray = Field(description="flattened MuJoCo state after reset, before settling")
    actions: np.ndarray = Field(description="(T, 7) actions after the settle steps, as executed")
    labels: np.ndarray | None = Field(
        default=None, description="(T, 7) actions to learn from where they differ from the executed ones (noise injection)"
    )
    execution_noise: str = Field(default="", description="ActionNoise.key of the perturbation executed; empty = none")
    final_state: np.ndarray = Field(description="flattened MuJoCo state after the last action")
    success: bool
    step_budget: int
    verdict: Verdict
    reason: str = ""

    @property
    def steps(self) -> int:
        return int(len(self.actions))

    @property
    def targets(self) -> np.ndarray:
        """What a dataset records as `action`: the labels where noise was injected, else the executed actions."""
        return self.actions if self.labels is None else self.labels


class EpisodeAttempt(BaseModel):
    """One manifest row: every attempt, accepted or not, with its provenance."""

    episode_uid: str
    suite: str
    task: str
    origin: Origin
    seed: int
    init_state_id: int
    success: bool
    steps: int
    step_budget: int
    verdict: Verdict
    reason: str = ""
    dataset_root: str | None = None
    dataset_episode_index: int | None = None
    code_version: str
    run_id: str
    created_at: datetime = Field(default_factory=lambda: datetime.now(timezone.utc))
    # last, as migration 3 appended it: the table's columns keep this model's order
    execution_noise: str = Field(default="", description="how executed actions were perturbed (ActionNoise.key); empty = none")
    scene: str | None = Field(
        default=None, description="fingerprint of the scene it started from (actvla.sim.scene_id); None = unknown (ingested)"
    )
