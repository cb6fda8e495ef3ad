"""Evaluation stage: protocol presets, inference-time steering, and the records it hands back."""
from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, model_validator

from schemas.policy import PolicyInputs
from schemas.steering import Strategy
from schemas.synthesis import RelabelNames


class EvalPreset(BaseModel):
    """How many seeds × episodes per task, and how many replay videos per suite."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    seeds: int = Field(gt=0, description="seed s of a task runs episodes with env seeds s·EPISODE_SPAN + e")
    episodes: int = Field(gt=0, description="episodes per seed; episode e of seed s starts from init state (s·episodes + e) mod N")
    videos_per_suite: int = Field(2, ge=0, description="replay-rendered mp4s per suite (agentview)")
    step_budget: int | None = Field(
        None, gt=0, description="override of the suites' budgets (goal 300, spatial 220); for tests only"
    )
    n_execute: int | None = Field(
        None, ge=1, description="actions executed before re-planning, instead of the checkpoint's own "
        "(1..chunk_len; LIBERO's 'replan steps'); None = the checkpoint's"
    )

    def key(self) -> str:
        """The preset as evaluation ids and the `preset` column name it: its name, plus an n_execute override."""
        return self.name if self.n_execute is None else f"{self.name}@execute{self.n_execute}"


EVAL_PRESETS: dict[str, EvalPreset] = {
    "smoke": EvalPreset(name="smoke", seeds=1, episodes=2, videos_per_suite=1),
    "default": EvalPreset(name="default", seeds=2, episodes=10, videos_per_suite=2),
    "paper": EvalPreset(name="paper", seeds=3, episodes=50, videos_per_suite=3),  # the LIBERO protocol
    "paper1": EvalPreset(name="paper1", seeds=1, episodes=50, videos_per_suite=2),  # every init state once: a third of it
}


def get_eval_preset(preset: str | EvalPreset) -> EvalPreset:
    if isinstance(preset, EvalPreset):
        return preset
    if preset not in EVAL_PRESETS:
        raise ValueError(f"unknown evaluation preset {preset!r}; choose one of {', '.join(EVAL_PRESETS)}")
    return EVAL_PRESETS[preset]


class SteeringSpec(BaseModel):
    """How composed tasks are steered during evaluation (None = the plain policy): a steering strategy
    (schemas.steering) at inference, as synthesis applies it.

    Each evaluated task must be a composition with known base tasks A (object) and B (target): from the
    workspace's compositions table, else from a `pairs.csv` next to the suite's BDDL directory (the
    reference layout). Strategies that read text latents take them from `latents_file` (a latents
    directory of `actvla latents`, or a torch file {instruction: (n_layers, text_len, d)}); relabel
    reads the base tasks' suites for their BDDL goals.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    strategy: Strategy
    latents_file: Path | None = None

    @model_validator(mode="after")
    def _check(self) -> "SteeringSpec":
        name = self.strategy.name
        if name == "none":
            raise ValueError("strategy 'none' is the plain policy: evaluate without a SteeringSpec (steering=None)")
        if self.strategy.uses_latents and self.latents_file is None:
            raise ValueError(f"strategy {name!r} needs latents_file (the checkpoint's `actvla latents` directory)")
        if not self.strategy.uses_latents and self.latents_file is not None:
            raise ValueError(f"strategy {name!r} reads no latents: drop latents_file")
        return self

    def describe(self) -> str:
        """Canonical one-line description (λ = each task's own): the steering column of `evaluations`."""
        return self.strategy.describe(Path(self.latents_file).name if self.latents_file else "")


class TaskSteering(BaseModel):
    """A SteeringSpec resolved for one task: its base tasks and λ."""

    model_config = ConfigDict(frozen=True)

    task: str
    base_a: str
    base_b: str
    lam: int
    relabel: RelabelNames | None = Field(None, description="strategy relabel: the names it swaps (and B's scene)")


class EpisodeResult(BaseModel):
    """One evaluated episode (a row of `evaluation_episodes`)."""

    episode: int
    env_seed: int
    init_state_id: int = Field(description="-1 = placements sampled at reset from env_seed")
    success: bool
    steps: int
    verdict: str
    reason: str = ""
    scene: str | None = Field(default=None, description="fingerprint of its start scene (actvla.sim.scene_id)")


class TaskEvaluation(BaseModel):
    """Results of one (checkpoint, suite, task, seed, preset, steering): a row of `evaluations`."""

    evaluation_id: str
    checkpoint_id: str
    checkpoint_sha256: str
    suite: str
    task: str
    seed: int
    episodes: int
    successes: int
    success_rate: float
    step_budget: int
    steering: str | None = Field(None, description="SteeringSpec.describe(); None = the plain policy")
    steering_lam: int | None = Field(None, description="λ this task was steered with (its composition's, or the spec's)")
    preset: str
    run_id: str
    code_version: str
    created_at: datetime = Field(default_factory=lambda: datetime.now(timezone.utc))
    reused: bool = Field(False, description="found in the manifest, not run again")
    episode_results: tuple[EpisodeResult, ...] = ()


class SuiteResult(BaseModel):
    suite: str
    tasks: int
    episodes: int
    successes: int
    success_rate: float


class EvaluationReport(BaseModel):
    """What one `evaluate` call produced; also written as results.json in its run directory."""

    run_id: str
    run_dir: Path
    checkpoint_id: str
    checkpoint_sha256: str
    policy_reads: PolicyInputs = Field(
        description="what the evaluated policy reads (Policy.inputs): results say from it whether it reads privileged "
        "simulator state"
    )
    preset: str
    steering: str | None
    evaluations: tuple[TaskEvaluation, ...]
    suites: tuple[SuiteResult, ...]
    average_success_rate: float = Field(description="unweighted mean over suites (LIBERO's Table 1 'Average')")
    videos: tuple[Path, ...] = ()
    replay_mismatches: tuple[str, ...] = Field((), description="videos whose replay did not reproduce the rollout")
    scene_overlap: int = Field(0, description="training episodes that start from an evaluated scene (0: held out)")

    def suite_result(self, suite: str) -> SuiteResult:
        for s in self.suites:
            if s.suite == suite:
                return s
        raise KeyError(f"suite {suite!r} not in this report; have {[s.suite for s in self.suites]}")
