"""LeRobot's π0, π0.5 and SmolVLA as the policy in the loop (issue 44): `lerobot:/path/to/checkpoint` specs.

- spec.py: the spec resolver and the checkpoint's provenance record (content hash);
- observations.py: our frames -> the observation LeRobot's LIBERO env gives, and the feature check;
- policy.py: LeRobotVlaPolicy, the `Policy` protocol with text-latent hooks;
- backbones.py: per LeRobot type, where those hooks sit (PaliGemma's Gemma, SmolVLM) and the language positions;
- tiny.py: tiny randomly initialised checkpoints of the real classes, for offline tests;
- recording.py: the recording of its synthetic episodes, the format of the data it was trained on;
- training.py, train_main.py: its retraining by lerobot-train with its own train_config.json.

Nothing here imports lerobot until a LeRobot checkpoint is loaded. See docs/lerobot_vla.md.
"""
from actvla.policy.lerobot_vla.spec import (
    LeRobotSpec, checkpoint_sha256, is_lerobot_checkpoint, lerobot_record, load_lerobot_policy, parse_spec,
)

__all__ = ["LeRobotSpec", "checkpoint_sha256", "is_lerobot_checkpoint", "lerobot_record", "load_lerobot_policy",
           "parse_spec"]
