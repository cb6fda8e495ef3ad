"""Parameters of the `act-pipeline` flow and its stage flows, and the presets smoke/default/paper.

A preset is a set of values layered under whatever the caller spells out:
`PipelineConfig(preset="smoke")` is the smoke run, `PipelineConfig(preset="smoke",
workspace="/tmp/ws")` the same run elsewhere. Deployments pass `{"preset": ...}` only, so the
presets live here once and the UI still shows (and validates) every field.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from schemas.config import EvaluateConfig, OriginalsConfig, TrainConfig
from schemas.lerobot import LEROBOT_PREFIX, LeRobotRetrainConfig
from schemas.recording import STATE_ONLY
from schemas.runner import RunnerConfig
from schemas.synthesis import LatentConfig, SynthesizeStage

PresetName = Literal["smoke", "default", "paper"]


class ComposeConfig(BaseModel):
    """Which base suites the compose stage re-pairs, and which declared compositions it adds."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    suites: tuple[str, ...] = Field(
        default=("libero_goal", "libero_spatial"),
        description="base LIBERO suites (or BDDL directories) whose tasks are re-paired",
    )
    from_table: Literal["reference"] | Path | None = Field(
        default="reference",
        description="declared compositions in the format of pairs.csv; 'reference' = the paper's 20 OOD tasks "
        "(the packaged actvla/benchmarks/libero_ood/pairs.csv); null = enumerated compositions only",
    )

    @model_validator(mode="after")
    def _something_to_compose(self) -> ComposeConfig:
        if not self.suites and self.from_table is None:
            raise ValueError("compose has nothing to do: give at least one suite (e.g. libero_goal) or a from_table")
        return self


DEMO_TASKS = ["put the cream cheese in the bowl", "put the bowl on the plate"]  # base tasks A and B of the first composition
DEMO_COMPOSITION = "put the cream cheese on the plate"
# `make demo`'s composition: A's object (the cream cheese) on B's target (the top of the cabinet). The default
# preset on DEMO_COMPOSITION (B: the bowl on the plate) accepts 0 of 48 steered rollouts (README, "Set-up")
SHOWN_TASKS = ["put the cream cheese in the bowl", "put the bowl on top of the cabinet"]
SHOWN_COMPOSITION = "put the cream cheese on top of the cabinet"
ORIGINAL_ORIGINS = ["scripted", "ingested"]
WITH_SYNTHETIC = [*ORIGINAL_ORIGINS, "synthetic"]  # the ACT-VLA arm: the same recipe on originals + synthetic
NO_CAMERAS = {"cameras": list(STATE_ONLY.cameras)}  # STATE_ONLY as preset data (presets merge as dicts)
DEMO_RECIPE = ["name=demo", "steps=1500", "warmup_steps=100"]  # the default model, trained 1500 steps

# Values each preset puts under the caller's (compose's field defaults are the `default` preset's).
# `originals` entries name no workspace: they get the pipeline's.
PRESETS: dict[str, dict[str, Any]] = {
    # CI, minutes: every stage on the first composition, state-only, 1 demonstration per base task,
    # 1 ten-step evaluation episode per task, synthesis by the scripted driver (the accept path) with
    # λ fixed (no search) and a 4-attempt budget, shards in the flow's process.
    "smoke": {
        "originals": [{"suite": "libero_goal", "tasks": DEMO_TASKS, "episodes": 1, "recording": NO_CAMERAS}],
        "compose": {"suites": ["libero_goal"], "from_table": None},
        "train": {"preset": "smoke", "origins": ORIGINAL_ORIGINS},
        "evaluate": {
            "suites": ["libero_goal", "libero_goal_ood"],
            "tasks": [*DEMO_TASKS, DEMO_COMPOSITION],
            "preset": {"name": "pipeline-smoke", "seeds": 1, "episodes": 1, "videos_per_suite": 0, "step_budget": 10},
            "workers": 1,
        },
        "latents": {},
        "synthesize": {
            "ood_suites": ["libero_goal_ood"],
            "tasks": [DEMO_COMPOSITION],
            "config": {"strategies": [{"name": "tli", "lam": 24}], "driver": "scripted", "workers": 1,
                       "envs_per_worker": 2, "max_attempts": 4, "recording": NO_CAMERAS},
        },
        "retrain": {"preset": "smoke", "origins": WITH_SYNTHETIC},
        "runner": {"kind": "threads"},
    },
    # the embedded default behind `make demo`: the method at small scale (~10 min on 2 cores, docs/benchmarks.md).
    # 20 state-only DART demonstrations of each base task from sampled placements; the default model, 1500 steps;
    # both arms on 20 scenes per task that no training or synthesis episode starts from; the policy's own
    # rollouts of the composition, steered by relabel (privileged: it rewrites object names and poses), with and
    # without its grasp map, and unsteered, 8 probe attempts each, the best rolled out up to parity.
    "default": {
        "originals": [{"suite": "libero_goal", "tasks": SHOWN_TASKS, "episodes": 20, "recording": NO_CAMERAS,
                       "noise": {"translation_std": 0.15, "hold_steps": 5}}],
        "train": {"preset": "default", "overrides": DEMO_RECIPE, "origins": ORIGINAL_ORIGINS},
        "evaluate": {
            "suites": ["libero_goal", "libero_goal_ood"],
            "tasks": [*SHOWN_TASKS, SHOWN_COMPOSITION],
            "preset": {"name": "demo", "seeds": 1, "episodes": 20, "videos_per_suite": 0},
        },
        "latents": {},
        "synthesize": {"ood_suites": ["libero_goal_ood"], "tasks": [SHOWN_COMPOSITION],
                       "config": {"strategies": [{"name": "relabel"}, {"name": "relabel", "grasp_map": "ab"},
                                                 {"name": "none"}],
                                  "max_attempts": 48, "recording": NO_CAMERAS}},
        "retrain": {"preset": "default", "overrides": DEMO_RECIPE, "origins": WITH_SYNTHETIC},
        "runner": {"kind": "processes", "max_workers": 2},
    },
    # the paper's scale and protocol: 50 demonstrations of every supported task of both suites
    # (as LIBERO ships), plus libero_object, the standard LIBERO mix's grocery suite (the OOD
    # suites' objects: a policy that never grasped them cannot compose them; notebook/results.md §3)
    # — trained on, not composed; latents over 20 episodes x 120 frames, synthesis of every composition of
    # both OOD suites up to parity (400 attempts each at most), retraining with the unchanged recipe.
    "paper": {
        "originals": [
            {"suite": "libero_goal", "episodes": 50},
            {"suite": "libero_spatial", "episodes": 50},
            {"suite": "libero_object", "episodes": 50},
        ],
        "train": {"preset": "paper", "origins": ORIGINAL_ORIGINS},
        "evaluate": {
            "suites": ["libero_goal", "libero_spatial", "libero_goal_ood", "libero_spatial_ood"],
            "preset": "paper",
        },
        "latents": {},
        "synthesize": {"ood_suites": ["libero_goal_ood", "libero_spatial_ood"], "config": {"strategies": [{"name": "tli"}]}},
        "retrain": {"preset": "paper", "origins": WITH_SYNTHETIC},
        "runner": {"kind": "processes"},
    },
}


class PipelineConfig(BaseModel):
    """Everything one `act-pipeline` run needs: a workspace and one section per stage."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    preset: PresetName = Field(default="default", description="smoke (CI, minutes), default, or paper")
    workspace: Path = Field(
        default=Path("workspace"),
        description="where datasets, compositions and manifest.duckdb live; relative to the run's working directory",
    )
    originals: tuple[OriginalsConfig, ...] = Field(
        default=(),
        description="one scripted-demonstration run per suite, in the pipeline's workspace; empty = record none "
        "(the stages after it use what the workspace holds)",
    )
    compose: ComposeConfig = Field(default_factory=ComposeConfig)
    train: TrainConfig | None = Field(default=None, description="behaviour cloning on the originals; null = skip")
    policy: str | None = Field(
        default=None,
        description="the checkpoint the later stages start from instead of one train makes: a checkpoint directory "
        "or a policy spec such as 'lerobot:/path/pretrained_model?device=cuda' (docs/lerobot_vla.md); needs "
        "train null, and retrain retrains it with its own recipe (a LeRobot checkpoint: lerobot-train)",
    )
    evaluate: EvaluateConfig | None = Field(
        default=None,
        description="evaluation of the trained checkpoint, and with the same protocol of the retrained one; "
        "null = skip (needs train)",
    )
    latents: LatentConfig | None = Field(
        default=None,
        description="mean text latents of the trained checkpoint for the base tasks of the compositions synthesize "
        "uses (all valid ones without synthesize); null = skip (needs train)",
    )
    synthesize: SynthesizeStage | None = Field(
        default=None, description="steered rollouts of composed tasks up to parity; null = skip (needs latents)"
    )
    retrain: TrainConfig | LeRobotRetrainConfig | None = Field(
        default=None,
        description="the same recipe on originals + synthetic: train's preset, seed and origins plus 'synthetic' "
        "(it trains on train's datasets plus the rollouts this run's passes accepted); from a LeRobot `policy`, "
        "lerobot-train with the checkpoint's own train config and these overrides ({'overrides': [['steps', "
        "'2000']]}); null = skip (needs synthesize)",
    )
    iterations: int = Field(
        default=1, ge=1,
        description="latents -> synthesize -> retrain passes: each pass after the first steers the previous pass's "
        "retrained checkpoint (with its own latents) and tops the compositions up to parity; they stop early at "
        "parity or when a retraining adds no episode (> 1 needs retrain)",
    )
    runner: RunnerConfig = Field(
        default_factory=RunnerConfig, description="task runner of the mapped stages (the steered shards)"
    )

    @model_validator(mode="before")
    @classmethod
    def _layer_preset(cls, data: Any) -> Any:
        """Fill what the caller left out from the named preset (nested sections merge key by key). A run from a
        LeRobot `policy` records its synthetic episodes in that checkpoint's format (actvla synthesize derives
        it) and retrains it with lerobot-train, so the preset's recording and retrain (our trainer's recipe) are
        left out unless the caller set them; the caller's retrain is then lerobot-train's overrides."""
        out = layered(data, PRESETS, "default", cls.model_fields["workspace"].default)
        if isinstance(data, dict) and isinstance(data.get("retrain"), LeRobotRetrainConfig):
            out["retrain"] = data["retrain"]  # as given: not merged into the preset's recipe
        if not isinstance(data, dict) or not str(data.get("policy") or "").startswith(LEROBOT_PREFIX):
            return out
        stage = out.get("synthesize")
        if isinstance(stage, dict) and isinstance(stage.get("config"), dict) and not _sets_recording(data.get("synthesize")):
            out["synthesize"] = {**stage, "config": {k: v for k, v in stage["config"].items() if k != "recording"}}
        if "retrain" not in data:  # the preset's retraining, with the checkpoint's own recipe
            out["retrain"] = LeRobotRetrainConfig() if out.get("retrain") is not None else None
        else:  # the caller's alone, not merged into the preset's recipe
            given = data["retrain"]
            out["retrain"] = _lerobot_retrain(given) if isinstance(given, dict) else given
        return out

    @model_validator(mode="after")
    def _one_workspace_one_run_per_suite(self) -> PipelineConfig:
        suites = [stage.suite for stage in self.originals]
        if len(set(suites)) != len(suites):
            raise ValueError(f"originals lists a suite twice ({suites}): give each suite one entry with all its tasks")
        for i, stage in enumerate(self.originals):
            if Path(stage.workspace) != Path(self.workspace):
                raise ValueError(
                    f"originals[{i}].workspace is {stage.workspace}, the pipeline's is {self.workspace}: "
                    "leave the stage's workspace out (it takes the pipeline's)"
                )
        return self

    @model_validator(mode="after")
    def _each_stage_has_its_input(self) -> PipelineConfig:
        if self.policy is not None and self.train is not None:
            raise ValueError(f"policy is {self.policy!r} and train is set: the stages start from one checkpoint, so "
                             "set train to null to start from policy, or leave policy out to train one")
        needs = [("evaluate", "train"), ("latents", "train"), ("synthesize", "latents"), ("retrain", "synthesize")]
        for stage, before in needs:
            if before == "train" and self.policy is not None:
                continue
            if getattr(self, stage) is not None and getattr(self, before) is None:
                raise ValueError(f"{stage} needs {before}: set {before}, or set {stage} to null")
        if self.iterations > 1 and self.retrain is None:
            raise ValueError(f"iterations is {self.iterations}: a pass after the first steers the retrained checkpoint, "
                             "so set retrain (or iterations=1)")
        lerobot = str(self.policy or "").startswith(LEROBOT_PREFIX)
        if lerobot and isinstance(self.retrain, TrainConfig):
            raise ValueError(f"retrain is our trainer's recipe, but policy {self.policy!r} is a LeRobot checkpoint, "
                             "which retrains with lerobot-train and its own train config: give retrain as "
                             "lerobot-train overrides, e.g. {'overrides': [['steps', '2000']]}, or leave it out")
        if not lerobot and isinstance(self.retrain, LeRobotRetrainConfig):
            raise ValueError("retrain holds lerobot-train overrides, which retrain a LeRobot `policy` only: give "
                             "retrain our trainer's recipe (preset, seed, origins) or start from a 'lerobot:' policy")
        if isinstance(self.retrain, TrainConfig) and "synthetic" not in self.retrain.origins:
            raise ValueError(
                f"retrain.origins is {list(self.retrain.origins)}: it must name 'synthetic' (else it is train again)"
            )
        return self

    @model_validator(mode="after")
    def _retrain_repeats_train(self) -> PipelineConfig:
        """The method's unchanged recipe: retrain is train's preset and seed on train's origins + 'synthetic'."""
        if not isinstance(self.retrain, TrainConfig) or self.train is None:
            return self
        r, t = self.retrain, self.train
        if (r.recipe, r.seed) != (t.recipe, t.seed) or set(r.origins) != {*t.origins, "synthetic"}:
            raise ValueError(
                f"retrain is preset {r.preset!r} {list(r.overrides)}, seed {r.seed} on {list(r.origins)}; train is "
                f"preset {t.preset!r} {list(t.overrides)}, seed {t.seed} on {list(t.origins)}: the retraining repeats "
                f"train's recipe on its data plus the synthetic rollouts, so give retrain preset {t.preset!r}, "
                f"overrides {list(t.overrides)}, seed {t.seed} and origins {[*t.origins, 'synthetic']}"
            )
        return self


class PipelineReport(BaseModel):
    """What a pipeline run did, one line per stage in the order they ran."""

    preset: PresetName
    workspace: Path
    stages: dict[str, str] = Field(description="stage name -> its one-line summary")
    seconds: dict[str, float] = Field(default_factory=dict, description="stage name -> its wall time")
    comparison: str = Field("", description="the arms compared (actvla.pipeline_results), when both were evaluated")

    def as_markdown(self) -> str:
        lines = [f"**act-pipeline** preset `{self.preset}`, workspace `{self.workspace}`", "",
                 "| stage | result | wall |", "|---|---|---:|"]
        lines += [f"| {stage} | {summary} | {_wall(self.seconds.get(stage))} |"
                  for stage, summary in self.stages.items()]
        if self.seconds:
            lines.append(f"| all | | {_wall(sum(self.seconds.values()))} |")
        return "\n".join(lines + (["", self.comparison.rstrip("\n")] if self.comparison else []))


def _wall(seconds: float | None) -> str:
    if seconds is None:
        return ""
    return f"{seconds:.0f} s" if seconds < 120 else f"{seconds / 60:.1f} min"


def _lerobot_retrain(given: dict) -> LeRobotRetrainConfig:
    try:
        return LeRobotRetrainConfig.model_validate(given)
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(map(str, e['loc'])) or 'retrain'}: {e['msg']}" for e in exc.errors())
        raise ValueError(f"retrain from a LeRobot policy is lerobot-train's overrides of the checkpoint's own recipe, "
                         f"e.g. {{'overrides': [['steps', '2000']]}}; this one is not ({problems})") from None


def _sets_recording(stage: Any) -> bool:
    """Whether a caller's synthesize section (a model or a dict) names a recording itself."""
    config = stage.config if isinstance(stage, BaseModel) and "config" in stage.model_fields_set else (
        stage.get("config") if isinstance(stage, dict) else None)
    if isinstance(config, BaseModel):
        return "recording" in config.model_fields_set
    return isinstance(config, dict) and "recording" in config


def layered(data: Any, presets: dict[str, dict[str, Any]], default: str, workspace: Path, what: str = "") -> Any:
    """`data` over its named preset (nested sections merge key by key), its originals in its workspace."""
    if not isinstance(data, dict):
        return data
    name = data.get("preset", default)
    if name not in presets:
        raise ValueError(f"unknown {what}preset {name!r}; choose one of {', '.join(presets)}")
    data = merge_preset(presets[name], data)
    workspace = data.get("workspace", workspace)
    if isinstance(data.get("originals"), (list, tuple)):
        data["originals"] = [in_workspace(entry, workspace) for entry in data["originals"]]
    return data


def in_workspace(entry: Any, workspace: Any) -> Any:
    """A stage entry that names no workspace of its own gets the pipeline's."""
    if isinstance(entry, BaseModel):
        explicit = "workspace" in entry.model_fields_set
        entry = entry.model_dump(exclude_unset=True)
        return entry if explicit else {**entry, "workspace": workspace}
    return {"workspace": workspace, **entry} if isinstance(entry, dict) else entry


def merge_preset(base: dict[str, Any], override: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in override.items():
        if isinstance(value, BaseModel):
            value = value.model_dump()
        out[key] = merge_preset(out[key], value) if isinstance(out.get(key), dict) and isinstance(value, dict) else value
    return out
