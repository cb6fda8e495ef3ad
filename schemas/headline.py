"""Parameters of the `act-headline` flow: the headline comparison, every arm from one run, and its presets.

Arms (per training seed): (a) original only; (b) (a) + the paper's text-latent steering at inference;
(b') (a) + at inference the steering the synthesis uses; (c) original + synthetic, the chain of
`iterations` passes steered by `synthesis`, retrained with the unchanged recipe; (c-tli) the same chain
with the paper's text-latent steering as its only strategy. Every number is on the packaged suites'
held-out scenes and LIBERO's shipped ones, which no training episode starts from.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from schemas.config import OriginalsConfig
from schemas.evaluation import EvalPreset
from schemas.pipeline import DEMO_COMPOSITION, DEMO_TASKS, NO_CAMERAS, layered
from schemas.policy import PRESETS as TRAIN_PRESETS
from schemas.policy import CameraModelConfig, TrainPreset, with_overrides
from schemas.synthesis import SynthesisConfig

HeadlinePresetName = Literal["smoke", "paper", "camera"]


class SubsetSpec(BaseModel):
    """A suite of some tasks of another (`actvla subset`), written to `<workspace>/suites/<name>`."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    source: str = Field(description="the LIBERO suite the tasks come from, e.g. libero_90")
    tasks: tuple[str, ...] = Field(min_length=1, description="BDDL names of the source's tasks")


DART = {"translation_std": 0.15, "hold_steps": 5}
KITCHEN = (
    "KITCHEN_SCENE1_put_the_black_bowl_on_the_plate", "KITCHEN_SCENE1_put_the_black_bowl_on_top_of_the_cabinet",
    "KITCHEN_SCENE2_put_the_middle_black_bowl_on_the_plate", "KITCHEN_SCENE4_put_the_wine_bottle_on_the_wine_rack",
    "KITCHEN_SCENE7_put_the_white_bowl_on_the_plate", "KITCHEN_SCENE9_put_the_white_bowl_on_top_of_the_cabinet",
    "LIVING_ROOM_SCENE5_put_the_red_mug_on_the_left_plate", "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate",
    "LIVING_ROOM_SCENE6_put_the_red_mug_on_the_plate", "LIVING_ROOM_SCENE6_put_the_white_mug_on_the_plate",
)
# relabel probed beside its backdrop, its grasp map (with A's own object hidden) and the plain policy
RELABEL_PROBES = {"strategies": [{"name": "relabel"}, {"name": "relabel", "backdrop": True},
                                 {"name": "relabel", "grasp_map": "ab", "hide_a_object": True}, {"name": "none"}]}
CAMERAS_64 = {"image_size": 64}  # both cameras, at the camera recipe's size
TLI_24 = {"strategies": [{"name": "tli", "lam": 24}]}

PRESETS: dict[str, dict[str, Any]] = {
    # CI, minutes: every arm on the first composition, two training seeds, the scripted driver (plumbing only)
    "smoke": {
        "originals": [{"suite": "libero_goal", "tasks": DEMO_TASKS, "episodes": 1, "recording": NO_CAMERAS}],
        "base_suites": ["libero_goal"],
        "ood_suites": ["libero_goal_ood"],
        "ood_tasks": [DEMO_COMPOSITION],
        "recipe": "smoke",
        "training_seeds": [0, 1],
        "synthesis": {**TLI_24, "driver": "scripted", "workers": 1, "envs_per_worker": 2, "max_attempts": 2,
                      "recording": NO_CAMERAS},
        "tli_synthesis": {**TLI_24, "driver": "scripted", "workers": 1, "envs_per_worker": 2, "max_attempts": 2,
                          "recording": NO_CAMERAS},
        "evaluation": {"name": "headline-smoke", "seeds": 1, "episodes": 1, "videos_per_suite": 0, "step_budget": 10},
        "inference_evaluation": {"name": "headline-smoke", "seeds": 1, "episodes": 1, "videos_per_suite": 0,
                                 "step_budget": 10},
        "workers": 1,
    },
    # the clean headline: held-out scenes, 50 per task for (a) and (c), 20 for the inference arms, two seeds
    "paper": {
        "subsets": [{"name": "libero_90_kitchen", "source": "libero_90", "tasks": KITCHEN}],
        "originals": [
            {"suite": "libero_goal", "episodes": 40, "recording": NO_CAMERAS, "noise": DART},
            {"suite": "libero_spatial", "episodes": 40, "recording": NO_CAMERAS, "noise": DART},
            {"suite": "libero_object", "episodes": 30, "recording": NO_CAMERAS, "noise": DART},
            {"suite": "libero_90_kitchen", "episodes": 20, "recording": NO_CAMERAS, "noise": DART},  # a subset
        ],
        "mix": ["libero_object", "libero_90_kitchen"],
        "recipe": "default",
        "recipe_overrides": ["steps=6000", "warmup_steps=300", "name=headline", "distractors=3",
                             "model.finger_motion=true"],
        "training_seeds": [0, 1],
        "synthesis": {**RELABEL_PROBES, "max_attempts": 48, "workers": 2, "recording": NO_CAMERAS},
        "tli_synthesis": {"strategies": [{"name": "tli"}], "max_attempts": 48, "workers": 2, "recording": NO_CAMERAS},
        "iterations": 3,
        "evaluation": {"name": "headline-50", "seeds": 1, "episodes": 50, "videos_per_suite": 1},
        "inference_evaluation": {"name": "headline-20", "seeds": 1, "episodes": 20, "videos_per_suite": 1},
        "threads": 2,
    },
    # the same comparison for the camera-only VLA (issue 43): originals with both cameras at 64², the camera
    # recipe, and only the strategies a policy that sees through cameras can take (docs/strategies.md)
    "camera": {
        "originals": [
            {"suite": "libero_goal", "episodes": 25, "recording": CAMERAS_64, "noise": DART},
            {"suite": "libero_spatial", "episodes": 25, "recording": CAMERAS_64, "noise": DART},
        ],
        "recipe": "camera",
        "training_seeds": [0, 1],
        # grasp-switch: the one camera-compatible strategy that has yielded on the camera policy (docs/results.md)
        "synthesis": {"strategies": [{"name": "tli"}, {"name": "prompt-switch"}, {"name": "grasp-switch"},
                                     {"name": "none"}],
                      "max_attempts": 48, "workers": 2, "recording": CAMERAS_64},
        "tli_synthesis": {"strategies": [{"name": "tli"}], "max_attempts": 48, "workers": 2, "recording": CAMERAS_64},
        "iterations": 3,
        "evaluation": {"name": "headline-50", "seeds": 1, "episodes": 50, "videos_per_suite": 1},
        "inference_evaluation": {"name": "headline-20", "seeds": 1, "episodes": 20, "videos_per_suite": 1},
        "threads": 1,
    },
}


class HeadlineConfig(BaseModel):
    """Everything one `act-headline` run needs; fields left out come from the named preset."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    preset: HeadlinePresetName = "paper"
    workspace: Path = Path("workspace")
    subsets: tuple[SubsetSpec, ...] = Field((), description="suites of some tasks of another, for originals and mix")
    originals: tuple[OriginalsConfig, ...] = Field((), description="scripted originals to record (in the workspace)")
    base_suites: tuple[str, ...] = Field(("libero_goal", "libero_spatial"),
                                         description="in-distribution suites: trained on and evaluated (covered tasks)")
    ood_suites: tuple[str, ...] = Field(("libero_goal_ood", "libero_spatial_ood"),
                                        description="packaged OOD suites: composed from the reference table, evaluated")
    ood_tasks: tuple[str, ...] | None = Field(None, description="composed instructions; None = every task of ood_suites")
    mix: tuple[str, ...] = Field((), description="suites whose scripted originals every arm also trains on (not evaluated)")
    recipe: str = Field("default", description="training preset (schemas.policy.PRESETS), the same for every arm")
    recipe_overrides: tuple[str, ...] = Field((), description="KEY=VALUE fields of the recipe (schemas.policy.with_overrides)")
    training_seeds: tuple[int, ...] = Field((0, 1), min_length=1, description="one whole chain per training seed")
    synthesis: SynthesisConfig = Field(default_factory=SynthesisConfig, description="arm (c)'s steering and budget")
    tli_synthesis: SynthesisConfig | None = Field(
        None, description="arm (c-tli): the same chain steered by the paper's text-latent steering only; None = skip")
    iterations: int = Field(1, ge=1, description="synthesis passes of each chain (actvla iterate)")
    evaluation: EvalPreset = Field(description="arms (a), (c), (c-tli): seeds × episodes per task")
    inference_evaluation: EvalPreset = Field(description="arms (b), (b'): steered at inference, on the OOD suites")
    teacher_from: Path | None = Field(
        None, description="arm (c'): a workspace whose state-reading policy accepted synthetic episodes of the OOD "
        "suites (e.g. a `paper` headline run's); they are replayed with both cameras (actvla teach) and the camera "
        "recipe retrained on the originals + those replays, at most parity per composed task. A teacher, not the "
        "method's self-steering: reported as its own arm, synthetic_teacher. None = no arm (c')")
    workers: int = Field(2, ge=1, description="evaluation processes")
    threads: int = Field(1, ge=1, description="torch threads of every training")

    @model_validator(mode="before")
    @classmethod
    def _layer_preset(cls, data: Any) -> Any:
        return layered(data, PRESETS, "paper", cls.model_fields["workspace"].default, "headline ")

    @model_validator(mode="after")
    def _checked(self) -> "HeadlineConfig":
        recipe = self.train_preset  # a bad recipe or override fails here, before anything runs
        if self.teacher_from is not None and not isinstance(recipe.model, CameraModelConfig):
            raise ValueError(f"teacher_from trains a camera-only policy on camera replays; the recipe {self.recipe!r} "
                             "is the state-reading model: use a camera recipe (recipe: camera) or drop teacher_from")
        other = [s.name for s in self.tli_synthesis.strategies if not s.uses_latents] if self.tli_synthesis else []
        if other:
            raise ValueError(f"tli_synthesis steers text latents only (strategies tli, replace), not {', '.join(other)}")
        return self

    @property
    def train_preset(self) -> TrainPreset:
        if self.recipe not in TRAIN_PRESETS:
            raise ValueError(f"unknown training preset {self.recipe!r}; choose one of {', '.join(TRAIN_PRESETS)}")
        return with_overrides(TRAIN_PRESETS[self.recipe], self.recipe_overrides)
