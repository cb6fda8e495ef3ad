"""What the camera-only VLA reads: the observation features of a frame, and nothing else.

Its shape (schemas.policy.CameraModelConfig) is stored in the checkpoint's config.json like
the other model's (actvla.policy.actvla_vla.configuration_actvla_vla reads and writes it).
The keys below are the whole of its input: two cameras, the 8-d robot state (hand
position, axis-angle, the two finger joints) and the instruction — no object pose or
identity, no other simulator state.
"""
from __future__ import annotations

from schemas.policy import CameraModelConfig

CAMERA_KEYS = ("observation.images.image", "observation.images.wrist_image")
STATE_KEY = "observation.state"
TASK_KEY = "task"
OBSERVATION_KEYS = (*CAMERA_KEYS, STATE_KEY, TASK_KEY)


def input_features(model: CameraModelConfig) -> dict[str, tuple[int, ...]]:
    """Feature name -> the shape one frame gives it (images as the dataset stores them, H×W×3)."""
    image = (model.image_size, model.image_size, 3)
    return {CAMERA_KEYS[0]: image, CAMERA_KEYS[1]: image, STATE_KEY: (model.state_dim,)}
