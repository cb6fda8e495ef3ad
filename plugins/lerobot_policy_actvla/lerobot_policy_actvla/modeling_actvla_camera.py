"""ActvlaCameraPolicy: LeRobot's policy interface over actvla's CameraVlaModel (imported, not copied).

Batches are LeRobot's: `observation.images.image` and `observation.images.wrist_image` as float
(B, 3, H, W) images in [0, 1] at whatever resolution the dataset or env gives (resized here to the
model's image_size, by area averaging as actvla's frame cache resizes), `observation.state`, the
`task` strings, and in training the `action` chunk with its `action_is_pad` mask. Everything after
the resize is actvla's own code: CameraFeaturizer (tokeniser, state/action normalisation with the
stats in the config), CameraVlaModel, chunk_loss and random_shift, so a batch gives the same actions
here as through actvla's CameraVlaPolicy (`as_actvla()`).
"""
from __future__ import annotations

from collections import deque

import numpy as np
import torch
import torch.nn.functional as F
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION
from torch import Tensor

from actvla.policy.camera_vla.configuration_camera_vla import CAMERA_KEYS, STATE_KEY, TASK_KEY
from actvla.policy.camera_vla.modeling_camera_vla import CameraVlaModel, CameraVlaPolicy, random_shift
from actvla.policy.camera_vla.processing_camera_vla import CameraFeaturizer
from actvla.policy.train import chunk_loss
from lerobot_policy_actvla.configuration_actvla_camera import POLICY_TYPE, ActvlaCameraConfig


def resize_images(images: Tensor, size: int) -> Tensor:
    """(B, 3, H, W) -> (B, 3, size, size); unchanged when already that size."""
    if tuple(images.shape[-2:]) == (size, size):
        return images
    return F.interpolate(images.float(), size=(size, size), mode="area")


class ActvlaCameraPolicy(PreTrainedPolicy):
    config_class = ActvlaCameraConfig
    name = POLICY_TYPE

    def __init__(self, config: ActvlaCameraConfig, dataset_stats: dict | None = None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        if not config.has_data:  # a fresh policy: vocabulary and stats from the training data
            if dataset_meta is None:
                raise ValueError("a new actvla_camera policy needs the dataset (its tasks and stats); load a trained "
                                 "one with --policy.path or from_pretrained")
            config.fill_from_dataset(dataset_meta.tasks.index, dataset_stats if dataset_stats is not None
                                     else dataset_meta.stats)
        self.actvla_config = config.policy_config()
        self.featurizer = CameraFeaturizer(self.actvla_config)
        self.model = CameraVlaModel(self.actvla_config.model, len(self.actvla_config.vocab))
        self.recipe = config.training_recipe()
        self._shift_generator: torch.Generator | None = None
        self.reset()

    def as_actvla(self) -> CameraVlaPolicy:
        """actvla's `Policy` (predict_chunk, text-latent capture, steering) over this policy's network."""
        return CameraVlaPolicy(self.actvla_config, self.model)

    def get_optim_params(self):
        return self.parameters()

    def reset(self):
        self._action_queue: deque[Tensor] = deque([], maxlen=self.config.n_action_steps)

    def _inputs(self, batch: dict) -> dict[str, Tensor]:
        size = self.config.image_size
        frame = {k: resize_images(batch[k], size) for k in CAMERA_KEYS if k in batch}
        frame.update({k: batch[k] for k in (STATE_KEY, TASK_KEY) if k in batch})
        return self.featurizer(frame)  # names what is missing

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Unnormalised actions (B, chunk_size, action_dim); the gripper channel as -1 / +1 when classified."""
        out = self.model(self._inputs(batch)).numpy()
        return torch.from_numpy(self.featurizer.unnormalize_actions(out))

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One action per call: a new chunk every n_action_steps calls, its first n_action_steps actions
        executed in order, clipped to [-1, 1] as actvla's controller clips them."""
        self.eval()
        if not self._action_queue:
            chunk = self.predict_action_chunk(batch)[:, : self.config.n_action_steps]
            self._action_queue.extend(chunk.clamp(-1.0, 1.0).transpose(0, 1))
        return self._action_queue.popleft()

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        """actvla's training loss on the batch's action chunks (padded steps masked)."""
        inputs = self._inputs(batch)
        if self.training and self.config.random_shift_px:
            if self._shift_generator is None:  # seeded from the global RNG, so lerobot-train's seed fixes it
                self._shift_generator = torch.Generator().manual_seed(int(torch.randint(2**62, (1,))))
            inputs["images"] = random_shift(inputs["images"], self.config.random_shift_px, self._shift_generator)
        actions = batch[ACTION]
        if actions.dim() == 2:
            actions = actions[:, None]
        target = torch.from_numpy(self.featurizer.normalize_actions(actions.detach().cpu().numpy().astype(np.float32)))
        pad = batch.get(f"{ACTION}_is_pad")
        valid = torch.ones(target.shape[:2], dtype=torch.bool) if pad is None else ~pad.bool().cpu()
        pred = self.model(inputs)[:, : target.shape[1]]
        loss = chunk_loss(pred, target, valid, self.recipe)
        return loss, {"loss": float(loss.detach())}
