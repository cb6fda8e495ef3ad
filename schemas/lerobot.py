"""How a LeRobot checkpoint is retrained on its data plus accepted rollouts (actvla.policy.lerobot_vla.training)."""
from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field, field_validator

LEROBOT_PREFIX = "lerobot:"  # how a policy spec names a LeRobot checkpoint (actvla.policy.lerobot_vla.spec)
# what the retraining sets itself: the merged dataset, where lerobot-train writes, the checkpoint it starts from
SET_BY_RETRAINING = ("dataset.repo_id", "dataset.root", "dataset.episodes", "dataset.revision", "dataset.streaming",
                     "output_dir", "resume", "policy.path", "policy.device", "policy.push_to_hub")


class LeRobotRetrainConfig(BaseModel):
    """lerobot-train with the checkpoint's own train_config.json; `overrides` depart from that recipe on purpose."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    overrides: tuple[tuple[str, str], ...] = Field(
        (), description="(dotted TrainPipelineConfig field, value as lerobot-train's --KEY=VALUE takes it), e.g. "
        "('steps', '2000'), ('batch_size', '4'), ('policy.optimizer_lr', '1e-5'); none = the checkpoint's recipe")

    @classmethod
    def from_arguments(cls, texts: list[str], option: str = "--lerobot-train") -> LeRobotRetrainConfig:
        """From command-line KEY=VALUE texts, as `option` takes them."""
        pairs = []
        for text in texts:
            key, sep, value = text.partition("=")
            if not sep or not key.strip():
                raise ValueError(f"{option} {text!r}: give KEY=VALUE, e.g. {option} steps=2000")
            pairs.append((key.strip(), value.strip()))
        return cls(overrides=tuple(pairs))

    @field_validator("overrides")
    @classmethod
    def _not_ours(cls, overrides: tuple[tuple[str, str], ...]) -> tuple[tuple[str, str], ...]:
        keys = [k for k, _ in overrides]
        taken = sorted({k for k in keys if k in SET_BY_RETRAINING or k.split(".")[0] in ("output_dir", "resume")})
        if taken:
            raise ValueError(f"lerobot-train override(s) {taken} are set by the retraining itself (the merged dataset, "
                             "its output directory, the checkpoint it starts from, the spec's device): leave them out")
        if len(set(keys)) != len(keys):
            raise ValueError(f"lerobot-train overrides name a field twice: {keys}")
        return overrides
