"""actvla's camera-only VLA as the LeRobot policy type `actvla_camera`.

Importing the package registers the config (and its LR schedule) with LeRobot; LeRobot finds the
policy class in `modeling_actvla_camera` and the processors in `processor_actvla_camera` by naming
convention. The network is actvla's CameraVlaModel, imported, not copied.
"""
from lerobot_policy_actvla.configuration_actvla_camera import ActvlaCameraConfig, ActvlaWarmupCosineSchedulerConfig

__all__ = ["ActvlaCameraConfig", "ActvlaWarmupCosineSchedulerConfig"]
