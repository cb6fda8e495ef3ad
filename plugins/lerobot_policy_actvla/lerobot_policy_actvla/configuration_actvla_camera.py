"""The LeRobot config of actvla's camera-only VLA (policy type `actvla_camera`).

It holds three things:
- the network's shape, field for field schemas.policy.CameraModelConfig (defaults taken from it),
  with LeRobot's names for the chunk: `chunk_size` = chunk_len, `n_action_steps` = n_execute;
- what the data gave a trained policy, as actvla's checkpoints hold it (schemas.policy.PolicyConfig):
  the instruction vocabulary and the observation.state / action mean and std. Empty in a fresh
  config; filled from the dataset when lerobot-train makes the policy, or by the converter;
- the training recipe of actvla's trainer (L1 on normalised chunks, gripper cross-entropy,
  AdamW, linear warm-up then cosine to 0 over the run), as LeRobot optimizer/scheduler presets.

Normalisation is the policy's own (actvla's featurizer, stats in this config, the gripper as a
0/1 target), so LeRobot's normaliser steps are identity: a checkpoint needs only its config.json
and model.safetensors to act, and converts to and from actvla's checkpoints exactly.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import FeatureType, NormalizationMode, PolicyFeature, PreTrainedConfig
from lerobot.optim import AdamWConfig
from lerobot.optim.schedulers import LRSchedulerConfig
from lerobot.utils.constants import ACTION
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR

from actvla.policy.camera_vla.configuration_camera_vla import CAMERA_KEYS, STATE_KEY
from actvla.policy.featurize import _STD_FLOOR
from schemas.policy import CameraModelConfig, FeatureStats, PolicyConfig, TrainPreset, get_preset

_M = CameraModelConfig()
_RECIPE = get_preset("camera")
POLICY_TYPE = "actvla_camera"


@LRSchedulerConfig.register_subclass("actvla_warmup_cosine")
@dataclass
class ActvlaWarmupCosineSchedulerConfig(LRSchedulerConfig):
    """actvla's schedule (actvla.policy.train._lr_at): lr·(k+1)/warmup for the first `num_warmup_steps`
    steps, then a cosine from lr to 0 over the rest of the run."""

    num_warmup_steps: int | None = _RECIPE.warmup_steps

    def build(self, optimizer: Optimizer, num_training_steps: int) -> LambdaLR:
        from actvla.policy.train import _lr_at

        recipe = _RECIPE.model_copy(update={"steps": max(1, num_training_steps), "lr": 1.0,
                                            "warmup_steps": self.num_warmup_steps or 0})
        return LambdaLR(optimizer, lambda step: _lr_at(step, recipe), -1)


@PreTrainedConfig.register_subclass(POLICY_TYPE)
@dataclass
class ActvlaCameraConfig(PreTrainedConfig):
    n_obs_steps: int = 1
    chunk_size: int = _M.chunk_len
    n_action_steps: int = _M.n_execute
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.IDENTITY,
            "ACTION": NormalizationMode.IDENTITY,
        }
    )
    # the policy's inputs (text ids, normalised state) are built on the CPU and no CUDA run has checked a move
    device: str | None = "cpu"

    # the network (schemas.policy.CameraModelConfig)
    d_model: int = _M.d_model
    n_layers: int = _M.n_layers
    n_heads: int = _M.n_heads
    ff_mult: int = _M.ff_mult
    dropout: float = _M.dropout
    max_text_len: int = _M.max_text_len
    text_attends_to: str = _M.text_attends_to
    text_encoder: str = _M.text_encoder
    image_size: int = _M.image_size
    cnn_channels: list[int] = field(default_factory=lambda: list(_M.cnn_channels))
    keypoints: int = _M.keypoints
    image_patch_grid: int = _M.image_patch_grid
    random_shift_px: int = _M.random_shift_px
    gripper: str = _M.gripper
    state_dim: int = _M.state_dim
    action_dim: int = _M.action_dim

    # from the training data (empty until the policy is made from a dataset or converted)
    vocab: list[str] = field(default_factory=list)
    state_mean: list[float] = field(default_factory=list)
    state_std: list[float] = field(default_factory=list)
    action_mean: list[float] = field(default_factory=list)
    action_std: list[float] = field(default_factory=list)

    # training (actvla's camera preset)
    loss: str = _RECIPE.loss
    gripper_loss_weight: float = _RECIPE.gripper_loss_weight
    optimizer_lr: float = _RECIPE.lr
    optimizer_weight_decay: float = _RECIPE.weight_decay
    optimizer_grad_clip_norm: float = _RECIPE.grad_clip
    scheduler_warmup_steps: int = _RECIPE.warmup_steps

    def __post_init__(self):
        super().__post_init__()
        if self.device != "cpu":
            raise ValueError(f"policy.device={self.device!r}: actvla_camera runs on the CPU only (its inputs "
                             "are built there and no CUDA run has checked it); pass --policy.device=cpu")
        if self.n_obs_steps != 1:
            raise ValueError(f"n_obs_steps={self.n_obs_steps}: actvla_camera reads the current frame only")
        self.model_config()  # the shape's own checks (heads divide d_model, n_action_steps <= chunk_size, ...)
        self.training_recipe()

    def model_config(self) -> CameraModelConfig:
        return CameraModelConfig(
            d_model=self.d_model, n_layers=self.n_layers, n_heads=self.n_heads, ff_mult=self.ff_mult,
            dropout=self.dropout, max_text_len=self.max_text_len, text_attends_to=self.text_attends_to,
            text_encoder=self.text_encoder, image_size=self.image_size, cnn_channels=tuple(self.cnn_channels),
            keypoints=self.keypoints, image_patch_grid=self.image_patch_grid, random_shift_px=self.random_shift_px,
            gripper=self.gripper, chunk_len=self.chunk_size, n_execute=self.n_action_steps,
            action_dim=self.action_dim, state_dim=self.state_dim,
        )

    def training_recipe(self) -> TrainPreset:
        """The loss settings as actvla's trainer reads them (chunk_loss takes a TrainPreset)."""
        return TrainPreset.model_validate(_RECIPE.model_dump() | {
            "name": POLICY_TYPE, "loss": self.loss, "gripper_loss_weight": self.gripper_loss_weight,
            "lr": self.optimizer_lr, "weight_decay": self.optimizer_weight_decay,
            "grad_clip": self.optimizer_grad_clip_norm, "warmup_steps": self.scheduler_warmup_steps,
            "model": self.model_config().model_dump(),
        })

    @property
    def has_data(self) -> bool:
        return bool(self.vocab) and bool(self.state_mean) and bool(self.action_mean)

    def policy_config(self) -> PolicyConfig:
        """actvla's PolicyConfig (the config.json of its checkpoints) of this policy."""
        if not self.has_data:
            raise ValueError("this actvla_camera config has no vocabulary or normalisation stats yet: make the policy "
                             "from a dataset (lerobot-train), or load a trained checkpoint")
        stats = FeatureStats(proprio_mean=tuple(self.state_mean), proprio_std=tuple(self.state_std),
                             action_mean=tuple(self.action_mean), action_std=tuple(self.action_std))
        return PolicyConfig(model=self.model_config(), vocab=tuple(self.vocab), instances=(), stats=stats)

    def set_data(self, vocab, stats: FeatureStats) -> None:
        self.vocab = list(vocab)
        self.state_mean, self.state_std = list(stats.proprio_mean), list(stats.proprio_std)
        self.action_mean, self.action_std = list(stats.action_mean), list(stats.action_std)

    def fill_from_dataset(self, tasks, dataset_stats) -> None:
        """Vocabulary from the dataset's instructions, mean/std of observation.state and action from its stats
        (std floored as actvla's trainer floors it)."""
        import numpy as np

        from actvla.policy.text import text_inputs_for
        from actvla.policy.tokenizer import WordTokenizer

        tasks = sorted({str(t) for t in tasks})
        if not tasks:
            raise ValueError("the dataset lists no tasks: actvla_camera needs the instructions to build its vocabulary")
        missing = [k for k in (STATE_KEY, ACTION) if not dataset_stats or k not in dataset_stats]
        if missing:
            raise ValueError(f"the dataset has no stats for {missing}: actvla_camera normalises them with those")

        def mean_std(key):
            s = dataset_stats[key]
            mean = np.asarray(s["mean"], dtype=np.float64).reshape(-1)
            std = np.maximum(np.asarray(s["std"], dtype=np.float64).reshape(-1), _STD_FLOOR)
            return tuple(mean.tolist()), tuple(std.tolist())

        (sm, ss), (am, as_) = mean_std(STATE_KEY), mean_std(ACTION)
        vocab = WordTokenizer.build(tasks, [], self.max_text_len).vocab
        self.set_data(vocab, FeatureStats(proprio_mean=sm, proprio_std=ss, action_mean=am, action_std=as_))
        text = text_inputs_for(self.policy_config())
        for t in tasks:
            text.check(t)  # an instruction longer than the text slots is an error, not a silent cut

    def validate_features(self) -> None:
        """Needs both cameras, observation.state and action; keeps only those as input features (they are all
        the policy reads) and takes the state and action widths from them."""
        inputs = self.input_features or {}
        need = {CAMERA_KEYS[0]: FeatureType.VISUAL, CAMERA_KEYS[1]: FeatureType.VISUAL, STATE_KEY: FeatureType.STATE}
        missing = [k for k, kind in need.items() if k not in inputs or inputs[k].type is not kind]
        if missing:
            raise ValueError(f"actvla_camera reads {list(need)} (and the task); the features lack {missing}. "
                             "Rename a dataset's or env's keys with --rename_map, e.g. "
                             "'{\"observation.images.image2\": \"observation.images.wrist_image\"}'")
        if not self.output_features or ACTION not in self.output_features:
            raise ValueError("actvla_camera predicts 'action'; the output features lack it")
        self.input_features = {k: inputs[k] for k in need}
        self.state_dim = int(inputs[STATE_KEY].shape[-1])
        self.action_dim = int(self.output_features[ACTION].shape[-1])
        self.model_config()

    @staticmethod
    def features_for(model: CameraModelConfig) -> tuple[dict[str, PolicyFeature], dict[str, PolicyFeature]]:
        """(input_features, output_features) of a policy fed at the model's own image size."""
        image = PolicyFeature(type=FeatureType.VISUAL, shape=(3, model.image_size, model.image_size))
        inputs = {CAMERA_KEYS[0]: image, CAMERA_KEYS[1]: image,
                  STATE_KEY: PolicyFeature(type=FeatureType.STATE, shape=(model.state_dim,))}
        return inputs, {ACTION: PolicyFeature(type=FeatureType.ACTION, shape=(model.action_dim,))}

    @property
    def observation_delta_indices(self) -> None:
        return None

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(self.chunk_size))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(lr=self.optimizer_lr, weight_decay=self.optimizer_weight_decay,
                           grad_clip_norm=self.optimizer_grad_clip_norm)

    def get_scheduler_preset(self) -> ActvlaWarmupCosineSchedulerConfig:
        return ActvlaWarmupCosineSchedulerConfig(num_warmup_steps=self.scheduler_warmup_steps)
