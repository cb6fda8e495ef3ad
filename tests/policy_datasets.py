"""Small real LeRobot v3 datasets for the policy tests (written with lerobot itself).

Behaviour to learn: the hand moves towards the object the instruction names
(action[:3] = unit direction hand -> named object), so a policy that ignores the text
or the object identities cannot fit it.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

POSE = ("x", "y", "z", "qx", "qy", "qz", "qw")
TASKS = {"reach the black bowl": "akita_black_bowl_1", "reach the plate": "plate_1"}


def features(instances, *, joint_pos=True, objects=True) -> dict:
    f = {"observation.state": {"dtype": "float32", "shape": (8,), "names": None}}
    if joint_pos:
        f["observation.joint_pos"] = {"dtype": "float32", "shape": (7,), "names": None}
    if objects:
        f["observation.objects"] = {
            "dtype": "float32", "shape": (7 * len(instances),), "names": [f"{i}.{p}" for i in instances for p in POSE]
        }
    f["action"] = {"dtype": "float32", "shape": (7,), "names": None}
    return f


def write_reach_dataset(
    root: Path,
    instances=("akita_black_bowl_1", "plate_1", "wooden_cabinet_1"),
    tasks=TASKS,
    episodes_per_task: int = 16,
    steps: int = 10,
    seed: int = 0,
    present: int | None = None,
    fps: int = 20,
    **feature_flags,
) -> Path:
    """`present`: instances placed per episode, the target among them; the others are absent (zeros, as
    the recorder writes an instance a scene lacks). None: every instance."""
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("HF_DATASETS_CACHE", str(Path(root).parent / ".hf-cache"))
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    rng = np.random.default_rng(seed)
    ds = LeRobotDataset.create(
        f"test/{Path(root).name}", fps=fps, features=features(instances, **feature_flags), root=root, use_videos=False
    )
    for task, target in tasks.items():
        for _ in range(episodes_per_task):
            poses = np.zeros((len(instances), 7), np.float32)
            poses[:, :3] = rng.uniform([-0.3, -0.3, 0.8], [0.3, 0.3, 0.95], (len(instances), 3))
            poses[:, 6] = 1.0
            if present is not None:
                others = [j for j, name in enumerate(instances) if name != target]
                poses[rng.choice(others, len(instances) - present, replace=False)] = 0.0
            eef = rng.uniform([-0.3, -0.3, 0.9], [0.3, 0.3, 1.2]).astype(np.float32)
            for _ in range(steps):
                goal = poses[instances.index(target), :3]
                step = goal - eef
                direction = step / max(np.linalg.norm(step), 1e-6)
                action = np.r_[direction, 0, 0, 0, -1].astype(np.float32)
                frame = {
                    "observation.state": np.r_[eef, 0, 0, 0, 0.04, -0.04].astype(np.float32),
                    "action": action,
                    "task": task,
                }
                if feature_flags.get("joint_pos", True):
                    frame["observation.joint_pos"] = rng.normal(size=7).astype(np.float32)
                if feature_flags.get("objects", True):
                    frame["observation.objects"] = poses.reshape(-1).copy()
                ds.add_frame(frame)
                eef = eef + 0.02 * direction
            ds.save_episode()
    ds.finalize()
    return Path(root)


def write_goal_dataset(root: Path, instructions, frames: int, action_at) -> Path:
    """A state-only dataset of real libero_goal episodes recorded through our own features.

    Episode e runs in the scene of "put the cream cheese in the bowl" from shipped init state
    e with `instructions[e]` as its task and `action_at(e, step)` as its actions.
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from actvla.recording.features import dataset_features, frame_from_obs, scene_instances
    from actvla.sim.env import LiberoEnv
    from actvla.sim.suites import load_init_states, load_suite
    from schemas.recording import RecordingConfig

    state_only = RecordingConfig(cameras=())
    task = load_suite("libero_goal").task("put the cream cheese in the bowl")
    names = scene_instances(task)
    init = load_init_states(task)
    ds = LeRobotDataset.create("test/goal", fps=20, features=dataset_features(names, state_only), root=root,
                               use_videos=False)
    with LiberoEnv(task) as env:
        for episode, instruction in enumerate(instructions):
            obs, _ = env.reset(seed=episode, init_state=init[episode])
            for step in range(frames):
                action = action_at(episode, step)
                ds.add_frame(frame_from_obs(env, obs, action, instruction, names, state_only))
                obs = env.step(action).obs
            ds.save_episode()
    ds.finalize()
    return root
