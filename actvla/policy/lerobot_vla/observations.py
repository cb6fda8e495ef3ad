"""Our frames -> the observation LeRobot's LIBERO environment gives a policy, and the feature check.

`lerobot-eval --env.type=libero` builds a policy's input in three steps: `LiberoEnv` returns
`pixels` {image: agentview, image2: eye-in-hand} (HWC uint8, as MuJoCo renders them: upside
down) and `robot_state`; `preprocess_observation` makes the images (B, 3, H, W) float32 in
[0, 1]; `LiberoProcessorStep` rotates the images by 180° (flips H and W) and builds the 8-d
`observation.state` = eef position (3), eef axis-angle (3), the two finger joints (2). The
policy's own preprocessor (the checkpoint's saved one) then renames keys (`rename_map`),
normalises, tokenises and moves to the device.

Our recorded frames (actvla.recording.features.frame_from_obs) already hold the same numbers
under other names: `observation.images.image` (agentview) and `observation.images.wrist_image`
(eye-in-hand), both rotated by 180° (`img[::-1, ::-1]`), and the same 8-d state. So the only
mapping left is the wrist camera's name; `env_observation` gives exactly the dict
`LiberoProcessorStep` outputs, and the policy's saved preprocessor runs on it unchanged
(tests/test_lerobot_vla.py checks equality with LeRobot's own path on one simulator state).
"""
from __future__ import annotations

from typing import Mapping

import numpy as np
import torch

OBS_STATE = "observation.state"
OUR_AGENTVIEW, OUR_WRIST = "observation.images.image", "observation.images.wrist_image"
# our frame key -> the key LeRobot's LIBERO env (default camera_name_mapping) gives it after preprocessing
ENV_KEYS = {OUR_AGENTVIEW: "observation.images.image", OUR_WRIST: "observation.images.image2"}
EMPTY_CAMERA = "observation.images.empty_camera_"
# robosuite's stock renderer: the checkpoints learnt from LIBERO's own renders, which the fast profile does not match
RENDER_PROFILE = "stock"
STATE_LAYOUT = "eef position (3), eef axis-angle (3), the two finger joints (2)"


def _images(value) -> torch.Tensor:
    """(B, 3, H, W) float32 in [0, 1] from (B, H, W, 3) uint8 (cached frames) or (B, 3, H, W) float (controller)."""
    x = np.asarray(value)
    if x.ndim != 4:
        raise ValueError(f"camera batch must be 4-d (B, H, W, 3) or (B, 3, H, W); got shape {x.shape}")
    if x.dtype == np.uint8:
        if x.shape[-1] != 3:
            raise ValueError(f"uint8 camera batch must be channel-last (B, H, W, 3); got shape {x.shape}")
        t = torch.from_numpy(np.ascontiguousarray(x)).permute(0, 3, 1, 2).contiguous().type(torch.float32)
        return t / 255  # as lerobot.envs.utils.preprocess_observation
    if x.shape[1] != 3:
        raise ValueError(f"float camera batch must be channel-first (B, 3, H, W) in [0, 1]; got shape {x.shape}")
    return torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))


def env_observation(batch: Mapping) -> dict:
    """A frame batch (images, `observation.state`, `task`) as LeRobot's LIBERO env hands it to a policy's
    preprocessor: {observation.images.image, observation.images.image2, observation.state, task: [str]}."""
    state = np.asarray(batch[OBS_STATE], dtype=np.float32)
    if state.ndim == 1:
        state = state[None]
    if state.shape[-1] != 8:
        raise ValueError(f"observation.state must be 8-d ({STATE_LAYOUT}); got shape {state.shape}")
    out: dict = {}
    for ours, theirs in ENV_KEYS.items():
        if ours in batch:
            out[theirs] = _images(batch[ours])
    out[OBS_STATE] = torch.from_numpy(np.ascontiguousarray(state))
    n = state.shape[0]
    task = batch["task"]
    tasks = [task] * n if isinstance(task, str) else [str(t) for t in task]
    if len(tasks) != n:
        raise ValueError(f"{len(tasks)} task strings for a batch of {n} frames")
    out["task"] = tasks
    return out


def check_features(input_features: Mapping, rename_map: Mapping[str, str], policy_type: str) -> int:
    """Refuse a checkpoint whose inputs the environment cannot give; returns the image size it reads.

    The environment gives (after `rename_map`, as lerobot-eval's --rename_map applies it) the agentview
    and wrist cameras and the 8-d state. Every VISUAL input the checkpoint declares must be one of them
    (pi0/pi05 would otherwise silently feed a blank image: the classic 0 % success), except the
    `empty_camera_*` slots the config adds itself; every other input must be the 8-d state."""
    given = {rename_map.get(k, k): k for k in [*ENV_KEYS.values(), OBS_STATE]}
    missing, sizes = [], set()
    for key, feature in input_features.items():
        kind = getattr(getattr(feature, "type", None), "name", str(getattr(feature, "type", "")))
        shape = tuple(getattr(feature, "shape", ()))
        if key.startswith(EMPTY_CAMERA):
            continue
        if key not in given:
            missing.append(f"{key} ({kind} {list(shape)})")
            continue
        if kind == "VISUAL":
            if given[key] == OBS_STATE or len(shape) != 3 or shape[0] != 3 or shape[1] != shape[2]:
                raise ValueError(f"{policy_type} checkpoint input {key!r} has shape {list(shape)}: the environment "
                                 "gives square RGB camera images (3, S, S)")
            sizes.add(shape[1])
        elif given[key] != OBS_STATE or shape != (8,):
            raise ValueError(f"{policy_type} checkpoint input {key!r} ({kind} {list(shape)}) is not what the "
                             f"environment gives there: observation.state is 8-d ({STATE_LAYOUT})")
    if missing:
        offered = ", ".join(f"{v} (from {k})" if k != v else k for v, k in given.items())
        raise ValueError(
            f"the {policy_type} checkpoint needs input feature(s) {', '.join(missing)} that the LIBERO environment "
            f"does not give; it gives {offered}. If a name differs only (e.g. the wrist camera as "
            "observation.images.wrist_image or left_wrist_0_rgb), map it as lerobot-eval's --rename_map does: "
            "lerobot:/path/to/checkpoint?rename=observation.images.image2:observation.images.wrist_image"
        )
    if not sizes:
        raise ValueError(f"the {policy_type} checkpoint declares no camera input the environment gives")
    if len(sizes) > 1:
        raise ValueError(f"the {policy_type} checkpoint reads cameras at different sizes {sorted(sizes)}; "
                         "the environment renders both cameras at one size")
    return sizes.pop()
