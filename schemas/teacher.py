"""The teacher stage's records: provenance of each teacher episode and what a `teach` call did.

A teacher episode is an accepted, policy-driven synthetic episode of another workspace (the state-reading
policy's, any strategy: the simulator is the generator) rebuilt from its dataset's actions and its recorded
start, replayed with both cameras and re-judged by the simulator (actvla.teacher). It is training data for
the camera-only policy, recorded with origin `teacher`, never counted as synthetic (the paper's self-steering).
"""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field

POLICY_DRIVER = "policy:"  # steering keys of attempts a policy drove (SynthesisConfig.steering_key)
SCRIPTED_DRIVER = "scripted:"  # ... and of the scripted demonstrator's: new demonstrations, never taught


class TeacherAttempt(BaseModel):
    """One `teacher_episodes` row: where a teacher episode came from and how its replay was judged."""

    episode_uid: str = Field(description="= episodes.episode_uid of the teacher episode (origin teacher)")
    ood_suite: str
    task: str = Field(description="composed instruction")
    source_workspace: str = Field(description="absolute path of the workspace whose synthetic episode was replayed")
    source_episode_uid: str = Field(description="the source workspace's episodes.episode_uid (origin synthetic)")
    source_checkpoint_sha256: str = Field(description="the policy that drove the source rollout (checkpoints.sha256 there)")
    source_steering: str = Field(description="the source rollout's steering key, e.g. policy:relabel:lift=0.05")
    seed: int = Field(description="env seed of the start, the source's")
    init_state_id: int = Field(description="init state row of the start, the source's (-1 = sampled from the seed)")
    verdict: str = Field(description="the replay's verdict (episodes.verdict): accepted, or why it is not training data")
    reason: str = ""


class TeachOutcome(BaseModel):
    """What `teach` did with one accepted synthetic episode of the source workspace."""

    ood_suite: str
    task: str
    source_episode_uid: str
    source_steering: str
    status: Literal["recorded", "failed", "refused", "already"] = Field(
        description="recorded: replayed, re-judged a success, in the teacher dataset; failed: the replay is not "
        "training data (reason); refused: not a policy's rollout (the scripted demonstrator's); already: taught before")
    episode_uid: str | None = Field(default=None, description="the teacher episode's uid (None when refused)")
    verdict: str | None = None
    reason: str = ""
    frames: int | None = Field(default=None, description="frames of the source episode")


class TeachReport(BaseModel):
    source_workspace: str
    run_id: str
    outcomes: tuple[TeachOutcome, ...]

    def count(self, status: str) -> int:
        return sum(o.status == status for o in self.outcomes)

    def as_table(self) -> str:
        """What `actvla teach` prints: one line per source episode, then the counts per suite."""
        lines = [f"teacher replays of {self.source_workspace} (run {self.run_id})",
                 "| suite | task | source episode | steering | status | teacher episode | reason |",
                 "|---|---|---|---|---|---|---|"]
        for o in self.outcomes:
            lines.append(f"| {o.ood_suite} | {o.task} | {o.source_episode_uid} | {o.source_steering} | {o.status} | "
                         f"{o.episode_uid or '-'} | {o.reason or '-'} |")
        for suite in dict.fromkeys(o.ood_suite for o in self.outcomes):
            mine = [o for o in self.outcomes if o.ood_suite == suite]
            counts = ", ".join(f"{n} {s}" for s in ("recorded", "failed", "refused", "already")
                               if (n := sum(o.status == s for o in mine)))
            lines.append(f"{suite}: {counts}")
        if not self.outcomes:
            lines.append("no accepted synthetic episodes in the source for these suites")
        return "\n".join(lines)
