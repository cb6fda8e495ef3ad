"""The feature contract of our LeRobot datasets and the frame built from one LIBERO step.

Names follow the public LeRobot LIBERO datasets (``observation.images.image``,
``observation.images.wrist_image``, ``observation.state`` (8), ``action`` (7)), plus the
joint positions and the pose of every object and fixture for state-reading policies; a
recording config may name the cameras otherwise (a LeRobot checkpoint's training data).

One dataset holds one suite, so its object list is fixed: the sorted union of the scene
instances over the suite's tasks (OOD suites mix scenes). An instance absent from an
episode's scene is written as all zeros; its quaternion is then (0, 0, 0, 0), which no
real pose has, so readers can tell "absent" from "at the origin".
"""
from __future__ import annotations

import numpy as np

from actvla.sim.naming import canonical_names
from schemas.recording import IMAGE_KEYS, RecordingConfig
from schemas.suite import SuiteSpec, TaskSpec

STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_ax", "eef_ay", "eef_az", "gripper_left", "gripper_right"]
ACTION_NAMES = ["dx", "dy", "dz", "drx", "dry", "drz", "gripper"]
JOINT_NAMES = [f"joint_{i}" for i in range(7)]
POSE_FIELDS = ("x", "y", "z", "qx", "qy", "qz", "qw")
TABLE_CATEGORIES = {"table"}  # the arena's table is a BDDL fixture but not a body with a pose


def scene_instances(task: TaskSpec) -> tuple[str, ...]:
    """Objects and fixtures of one task's scene (from the BDDL file), by the names they go by:
    `<category>_<k>`, LIBERO's own instance names wherever they follow it (actvla.sim.naming)."""
    from libero.libero.envs.bddl_utils import robosuite_parse_problem

    problem = robosuite_parse_problem(str(task.bddl_path))
    categories = {
        name: category
        for section in ("fixtures", "objects")
        for category, instances in problem[section].items()
        if category not in TABLE_CATEGORIES
        for name in instances
    }
    return tuple(sorted(canonical_names(categories).values()))


def suite_instances(suite: SuiteSpec) -> tuple[str, ...]:
    """The fixed object list of a suite's dataset: the union over its tasks' scenes."""
    return tuple(sorted({name for task in suite.tasks for name in scene_instances(task)}))


def dataset_features(object_names: tuple[str, ...] | list[str], config: RecordingConfig) -> dict:
    """LeRobot feature spec (without lerobot's default index features)."""
    size = config.image_size
    features: dict[str, dict] = {}
    for camera in config.cameras:
        features[config.image_key(camera)] = {
            "dtype": config.storage,
            "shape": (size, size, 3),
            "names": ["height", "width", "channel"],
        }
    features["observation.state"] = {"dtype": "float32", "shape": (8,), "names": STATE_NAMES}
    features["observation.joint_pos"] = {"dtype": "float32", "shape": (7,), "names": JOINT_NAMES}
    features["observation.objects"] = {
        "dtype": "float32",
        "shape": (7 * len(object_names),),
        "names": [f"{name}.{field}" for name in object_names for field in POSE_FIELDS],
    }
    features["action"] = {"dtype": "float32", "shape": (7,), "names": ACTION_NAMES}
    return features


def object_names_of(features: dict) -> tuple[str, ...]:
    """Inverse of `dataset_features` for the object list (e.g. when reopening a dataset)."""
    names = features["observation.objects"]["names"]
    return tuple(n.rsplit(".", 1)[0] for n in names[:: len(POSE_FIELDS)])


def frame_from_obs(
    env, obs: dict, action: np.ndarray, task: str, object_names: tuple[str, ...], config: RecordingConfig
) -> dict:
    """One dataset frame: the observation BEFORE `action`, and the action taken from it.

    `env` is the LiberoEnv (object and fixture poses are read from its simulator, since
    LIBERO's obs holds movable objects only).
    """
    frame: dict = {}
    for camera in config.cameras:
        key = f"{camera}_image"
        if key not in obs:
            raise ValueError(
                f"observation has no {key!r}: build the env with render=True to record camera "
                f"{camera!r}, or record a state-only dataset with RecordingConfig(cameras=())"
            )
        image = np.asarray(obs[key])
        if image.shape != (config.image_size, config.image_size, 3):
            raise ValueError(
                f"camera {camera!r} gives {image.shape} images but the dataset expects "
                f"{config.image_size}x{config.image_size}x3; build LiberoEnv with image_size={config.image_size}"
            )
        frame[config.image_key(camera)] = np.ascontiguousarray(image[::-1, ::-1])  # upright, as the public datasets
    frame["observation.state"] = state_from_obs(obs)
    frame["observation.joint_pos"] = np.asarray(obs["robot0_joint_pos"], dtype=np.float32)
    frame["observation.objects"] = object_poses(env, object_names)
    frame["action"] = np.asarray(action, dtype=np.float32).reshape(7)
    frame["task"] = task
    return frame


def state_from_obs(obs: dict) -> np.ndarray:
    """(8,) float32 observation.state: hand position, hand axis-angle, the two finger joints."""
    return np.concatenate(
        [obs["robot0_eef_pos"], quat_to_axis_angle(obs["robot0_eef_quat"]), obs["robot0_gripper_qpos"]]
    ).astype(np.float32)


def object_poses(env, object_names: tuple[str, ...]) -> np.ndarray:
    """(7·N,) float32 poses (pos xyz, quat xyzw) from the simulator; zeros for absent instances."""
    bodies = env.object_bodies
    data = env.inner.sim.data
    out = np.zeros((len(object_names), 7), dtype=np.float32)
    for i, name in enumerate(object_names):
        body = bodies.get(name)
        if body is None:
            continue
        w, x, y, z = data.body_xquat[body]  # MuJoCo stores quaternions w-first
        out[i] = (*data.body_xpos[body], x, y, z, w)
    return out.reshape(-1)


def quat_to_axis_angle(quat_xyzw: np.ndarray) -> np.ndarray:
    """Axis-angle (3,) of a unit quaternion in robosuite's xyzw order."""
    q = np.asarray(quat_xyzw, dtype=np.float64)
    w = float(np.clip(q[3], -1.0, 1.0))
    sin_half = np.sqrt(1.0 - w * w)
    if sin_half < 1e-8:
        return np.zeros(3)
    return q[:3] * (2.0 * np.arccos(w) / sin_half)
