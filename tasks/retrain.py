"""Prefect task of the retraining stage (thin wrapper over actvla.synthesis.iterate.retrain_chain)."""
from __future__ import annotations

from pathlib import Path

from prefect import task
from prefect.cache_policies import NO_CACHE

from actvla.console import progress_bars
from actvla.policy.lerobot_vla.spec import parse_spec
from actvla.synthesis.iterate import retrain_chain
from schemas.config import TrainConfig
from schemas.lerobot import LeRobotRetrainConfig
from schemas.policy import CheckpointRecord
from schemas.synthesis import ChainRetraining, SynthesisReport


@task(name="retrained-checkpoint", cache_policy=NO_CACHE)  # the checkpoints and the manifest are the cache
def retrained_checkpoint(
    workspace: Path, start: CheckpointRecord, synthesis: SynthesisReport, ood_suites: list[str], steered: list[str],
    cfg: TrainConfig | LeRobotRetrainConfig, steerings: list[str], start_spec: str | None = None,
) -> ChainRetraining:
    """Retrain `start` on its datasets plus the rollouts the `steered` checkpoints accepted under `steerings`
    (every steering when empty), or find it trained. A LeRobot start (`start_spec`: its `lerobot:` spec, default
    its directory) is retrained by lerobot-train with its own train config and `cfg`'s overrides."""
    if isinstance(cfg, LeRobotRetrainConfig):
        return retrain_chain(workspace, start, ood_suites, steered, synthesis, progress=progress_bars(),
                             steerings=steerings, start_spec=start_spec, lerobot=cfg)
    if parse_spec(start_spec if start_spec is not None else start.path) is not None:
        raise ValueError(f"{start_spec or start.path} is a LeRobot checkpoint: it retrains with lerobot-train, so give "
                         f"the policy as 'lerobot:{start.path}' and retrain as lerobot-train overrides")
    return retrain_chain(workspace, start, ood_suites, steered, synthesis, progress=progress_bars(),
                         allow_imbalance=cfg.allow_imbalance, steerings=steerings, start_spec=start_spec)
