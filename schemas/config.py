"""Stage configs: what a user (CLI, flow parameters, presets) asks a stage to do."""
from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from schemas.evaluation import EvalPreset
from schemas.policy import TrainPreset, get_preset, with_overrides
from schemas.recording import RecordingConfig


class ActionNoise(BaseModel):
    """Noise injected into executed demonstrator actions while the clean ones become the labels (DART).

    A cloned policy drifts off the demonstrations' narrow state distribution and was never shown
    how to come back; executing perturbed actions makes the demonstrator correct from states
    near its path, and its corrections are what the dataset records. The offset is held for
    `hold_steps` steps (a chunked policy's errors persist over an executed chunk, too).
    """

    model_config = ConfigDict(frozen=True)

    translation_std: float = Field(gt=0.0, le=1.0, description="std of the xyz offset, in action units (1 = 5 cm per step)")
    rotation_std: float = Field(default=0.0, ge=0.0, le=1.0, description="std of the rotation offset (1 = 0.5 rad per step)")
    hold_steps: int = Field(default=5, ge=1, description="steps each drawn offset is held")
    grasp_miss: float = Field(
        default=0.0, ge=0.0, le=1.0,
        description="probability that an episode's first closing is executed as a miss: the hand is lifted off "
        "the grasp point as the fingers close, and the demonstrator labels the recovery (it opens, rises and "
        "grasps again, actvla.demonstrator.controller Motion.regrasps). Cloned policies that miss a grasp hover "
        "(notebook/results.md §35): no demonstration ever showed them a second try. 0 = off")

    @property
    def key(self) -> str:
        """Stable text form: part of the episode uid and of the manifest row."""
        miss = f",miss={self.grasp_miss:g}" if self.grasp_miss else ""
        return f"dart(t={self.translation_std:g},r={self.rotation_std:g},hold={self.hold_steps}{miss})"


Placements = Literal["auto", "shipped", "sampled", "perturbed"]  # where demonstrations start (actvla.sim.placements)


class OriginalsConfig(BaseModel):
    """Scripted demonstrations of base tasks, recorded at `<workspace>/datasets/<suite>/scripted`."""

    model_config = ConfigDict(frozen=True)

    workspace: Path = Path("workspace")
    suite: str = Field(description="LIBERO suite name (libero_goal, libero_spatial) or a directory of BDDL files")
    tasks: tuple[str, ...] = Field(
        default=(), description="instructions (or BDDL stems); empty = every task the demonstrator supports"
    )
    episodes: int = Field(default=10, gt=0, description="accepted episodes wanted per task")
    max_attempts_factor: float = Field(
        default=2.0, ge=1.0, description="give up on a task after episodes × this many attempts"
    )
    seed: int = Field(default=0, ge=0, description="attempt k of a task uses seed + k")
    tries_per_init: int = Field(
        default=3, ge=1, description="attempts in a row at one shipped init state (fresh seeds) before the next state"
    )
    placements: Placements = Field(
        default="auto", description="where attempts start (actvla.sim.placements): sampled from the BDDL's regions "
        "at the attempt's seed; perturbed: shipped state k mod N with every object shifted 1-3 cm; shipped: the "
        "evaluation's own init states (not held out); auto: perturbed for libero_spatial, sampled elsewhere",
    )
    recording: RecordingConfig = RecordingConfig()
    noise: ActionNoise | None = Field(
        default=None, description="inject noise into the executed actions, record the clean ones (DART); None = none"
    )

    @property
    def max_attempts(self) -> int:
        return int(round(self.episodes * self.max_attempts_factor))


class CopiedDataset(BaseModel):
    root: str = Field(description="relative to the workspace: datasets/<suite>/<origin>")
    episodes: int = Field(description="accepted episodes the manifest records in it")
    copied: bool = Field(description="False: an identical copy was already in place (a rerun)")


class OriginalsCopy(BaseModel):
    """What `copy_originals` put into a workspace (see actvla.copy_originals)."""

    source: Path
    workspace: Path
    datasets: tuple[CopiedDataset, ...]
    rows_inserted: dict[str, int] = Field(description="table -> rows new in the workspace's manifest")

    def as_table(self) -> str:
        lines = [f"originals of {self.source} in {self.workspace}", "", "| dataset | episodes | copied |", "|---|---:|---|"]
        lines += [f"| {d.root} | {d.episodes} | {'yes' if d.copied else 'already there'} |" for d in self.datasets]
        rows = ", ".join(f"{t} {n}" for t, n in self.rows_inserted.items())
        return "\n".join(lines + ["", f"manifest rows added: {rows}"])


class AttemptOutcome(BaseModel):
    """What is already known about one attempt (from the manifest), handed to rollout workers."""

    episode_uid: str
    accepted: bool


class TrainConfig(BaseModel):
    """Behaviour cloning with one unchanged recipe, whatever datasets it is given."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    preset: str = Field(default="default", description="training preset: smoke | default | paper (schemas.policy)")
    overrides: tuple[str, ...] = Field(
        default=(), description="KEY=VALUE fields of the preset, as `actvla train --set` takes them "
        "(schemas.policy.with_overrides), e.g. steps=1500; a variant's checkpoint id hashes the whole recipe",
    )
    seed: int = Field(default=0, ge=0)
    origins: tuple[str, ...] = Field(
        default=("scripted", "ingested"),
        description="which of the workspace's datasets to train on (add 'synthetic' for the ACT-VLA arm)",
    )
    allow_imbalance: bool = Field(
        default=False,
        description="train on synthetic data above parity with (or without) its base suite's originals",
    )

    @model_validator(mode="after")
    def _known_recipe(self) -> TrainConfig:
        self.recipe  # an unknown preset or a bad override fails here, before anything runs
        return self

    @property
    def recipe(self) -> TrainPreset:
        """The preset with the overrides applied: what `train` fits."""
        return with_overrides(get_preset(self.preset), self.overrides)


class EvaluateConfig(BaseModel):
    """LIBERO-protocol evaluation of the newest checkpoint on some suites."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    suites: tuple[str, ...] = Field(description="suite names, composed suite names or BDDL directories")
    tasks: tuple[str, ...] | None = Field(default=None, description="instructions; None = every task of the suites")
    preset: str | EvalPreset = Field(
        default="default", description="evaluation preset: smoke | default | paper1 | paper (seeds × episodes), or a custom one"
    )
    workers: int = Field(default=2, ge=1, description="parallel episode processes")
