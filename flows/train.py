"""Flows `train` and `evaluate`: one stage each (deployments `train/default`, `evaluate/default`), and
`retrain`, act-pipeline's retraining of its own chain (no deployment: it takes the run's records)."""
from __future__ import annotations

from pathlib import Path

from prefect import flow

from actvla.manifest.checkpoints import newest_checkpoint
from schemas.config import EvaluateConfig, TrainConfig
from schemas.evaluation import EvaluationReport
from schemas.lerobot import LeRobotRetrainConfig
from schemas.policy import CheckpointRecord
from schemas.synthesis import ChainRetraining, SynthesisReport
from tasks.evaluate import evaluation
from tasks.retrain import retrained_checkpoint
from tasks.train import trained_checkpoint


@flow(name="train")
def train_flow(workspace: Path = Path("workspace"), cfg: TrainConfig = TrainConfig()) -> CheckpointRecord:
    return trained_checkpoint(workspace, cfg)


@flow(name="retrain")
def retrain_flow(
    workspace: Path, start: CheckpointRecord, synthesis: SynthesisReport, ood_suites: list[str], steered: list[str],
    cfg: TrainConfig | LeRobotRetrainConfig, steerings: list[str] | None = None, start_spec: str | None = None,
) -> ChainRetraining:
    """`start`'s recipe and seed on its datasets plus the rollouts accepted from the `steered` checkpoints
    (sha256s of this run's passes so far) under the run's `steerings` (None: any); `synthesis` is the pass
    just run, whose targets decide parity. A LeRobot start (`start_spec`: its `lerobot:` spec) is retrained by
    lerobot-train with its own recipe and `cfg`'s overrides."""
    return retrained_checkpoint(workspace, start, synthesis, ood_suites, steered, cfg, steerings or [],
                                start_spec=start_spec)


@flow(name="evaluate")
def evaluate_flow(workspace: Path, cfg: EvaluateConfig, checkpoint_dir: Path | None = None) -> EvaluationReport:
    """Evaluate `checkpoint_dir`, or the workspace's newest checkpoint."""
    return evaluation(workspace, checkpoint_dir or newest_checkpoint(workspace), cfg)
