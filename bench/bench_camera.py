"""The camera-only VLA's costs, each beside its baseline in one run (issue 43):

- camera_frame_cache_frames_per_s: building the decoded-frame cache of a dataset (both cameras), against
  LeRobotDataset's per-item decoding (what reading video every epoch would cost);
- camera_train_samples_per_s: the camera preset's optimisation steps, against the state model's default
  preset on the same frames (1 torch thread each), and against its own full-sequence forward (text slots per
  row instead of once per distinct instruction);
- camera_record_episodes_per_min: originals recorded with both cameras at the camera model's size, against
  state-only recording of the same attempts;
- camera_rollout_steps_per_s: closed-loop steps of a (steered) camera policy, against bare stepping of the
  same env with both cameras rendered.

    .venv/bin/python bench/bench_camera.py [--episodes 3] [--steps 60]
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run as a script: `bench` is not installed

import numpy as np
import torch

from bench.results import record_metrics

TASK = "put the bowl on the plate"


def record(ws: Path, recording, episodes: int) -> float:
    """Episodes per minute of the originals stage for one recording config."""
    from actvla.originals import run_originals
    from schemas.config import OriginalsConfig

    start = time.perf_counter()
    run_originals(OriginalsConfig(workspace=ws, suite="libero_goal", tasks=(TASK,), episodes=episodes,
                                  recording=recording), progress=False)
    return episodes / ((time.perf_counter() - start) / 60)


def cache_vs_lerobot(root: Path, tmp: Path, size: int) -> tuple[float, float, int]:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from actvla.policy.data import load_camera_frames
    from schemas.policy import CameraModelConfig

    start = time.perf_counter()
    frames = load_camera_frames(root, CameraModelConfig(image_size=size), tmp / "cache")
    cache = len(frames) / (time.perf_counter() - start)
    ds = LeRobotDataset(f"bench/{root.name}", root=root)
    n = min(len(ds), 200)
    start = time.perf_counter()
    for i in range(n):
        ds[i]
    return cache, n / (time.perf_counter() - start), len(frames)


def train_rates(ws: Path, root: Path, steps: int) -> tuple[float, float]:
    from actvla.policy.train import train
    from schemas.policy import get_preset, with_overrides

    rates = []
    for name in ("camera", "default"):
        recipe = with_overrides(get_preset(name), [f"steps={steps}", "warmup_steps=1", f"name=bench-{name}"])
        rates.append(train(ws, [root], recipe, progress=False, num_threads=1).samples_per_s)
    return rates[0], rates[1]


def packed_vs_full(root: Path, tmp: Path, steps: int) -> tuple[float, float]:
    """samples/s of the camera preset's fit with packed text slots and with the full sequence, same frames."""
    import functools

    from actvla.policy.camera_vla.modeling_camera_vla import CameraVlaModel
    from actvla.policy.camera_vla.processing_camera_vla import CameraFeaturizer
    from actvla.policy.camera_vla.training_camera_vla import CameraTrainingTensors, camera_config
    from actvla.policy.data import load_camera_frames
    from actvla.policy.train import fit
    from schemas.policy import get_preset

    preset = get_preset("camera")
    datasets = [load_camera_frames(root, preset.model, tmp / "cache")]
    config = camera_config(preset, datasets)
    data = CameraTrainingTensors(CameraFeaturizer(config), datasets, preset.model.chunk_len, seed=0)
    best = {False: 0.0, True: 0.0}
    for full in (False, True, False, True):  # alternated, the best of two each: shared cores drift
        model = CameraVlaModel(config.model, len(config.vocab))
        model.forward = functools.partial(model.forward, full_sequence=full)
        fit(model, data, preset.model_copy(update={"steps": 3, "warmup_steps": 1}), 0, progress=False)  # warm-up
        start = time.perf_counter()
        fit(model, data, preset.model_copy(update={"steps": steps, "warmup_steps": 1}), 0, progress=False)
        best[full] = max(best[full], steps * preset.batch_size / (time.perf_counter() - start))
    return best[False], best[True]


def rollout_rates(ws: Path, steps: int) -> tuple[float, float]:
    from actvla.policy.checkpoint import load_policy
    from actvla.policy.controller import PolicyController, env_options
    from actvla.policy.steering import TextSteering
    from actvla.sim.env import LiberoEnv
    from actvla.sim.suites import load_suite

    checkpoint = sorted((ws / "checkpoints").glob("bench-camera-*"))[0]
    policy = load_policy(checkpoint)
    task = load_suite("libero_goal").task(TASK)
    m = policy.config.model
    latents = torch.randn(2, m.n_layers, m.max_text_len, m.d_model)
    steering = TextSteering(t_a=latents[0], t_b=latents[1], lam=8)
    with LiberoEnv(task, **env_options(policy)) as env:
        obs, _ = env.reset(seed=0)
        start = time.perf_counter()
        for _ in range(steps):
            obs = env.step(np.zeros(7)).obs
        bare = steps / (time.perf_counter() - start)
        controller = PolicyController(policy, TASK, steering=steering)
        obs, _ = env.reset(seed=0)
        controller.reset(env, obs)
        start = time.perf_counter()
        for _ in range(steps):
            obs = env.step(controller.act(obs)).obs
        steered = steps / (time.perf_counter() - start)
    return steered, bare


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=3, help="originals recorded per configuration")
    ap.add_argument("--steps", type=int, default=60, help="training steps per preset")
    ap.add_argument("--rollout-steps", type=int, default=200)
    args = ap.parse_args()
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    torch.set_num_threads(1)
    from schemas.recording import STATE_ONLY, RecordingConfig

    with tempfile.TemporaryDirectory() as tmp:
        ws = Path(tmp) / "ws"
        cameras = record(ws, RecordingConfig(image_size=64), args.episodes)
        state_only = record(Path(tmp) / "state", STATE_ONLY, args.episodes)
        root = ws / "datasets" / "libero_goal" / "scripted"
        cache, lerobot, frames = cache_vs_lerobot(root, Path(tmp), 64)
        camera_train, state_train = train_rates(ws, root, args.steps)
        packed, full = packed_vs_full(root, Path(tmp), args.steps)
        steered, bare = rollout_rates(ws, args.rollout_steps)
    metrics = {
        "camera_record_episodes_per_min": (round(cameras, 2), "episodes/min, originals with both cameras at 64²"),
        "camera_record_vs_state_only": (round(cameras / state_only, 2), "ratio to state-only recording, same run"),
        "camera_frame_cache_frames_per_s": (round(cache, 1), "frames/s (both cameras) into the frame cache"),
        "camera_frame_cache_vs_lerobot_getitem": (round(cache / lerobot, 1), "ratio to LeRobotDataset[i], same run"),
        "camera_train_samples_per_s": (round(camera_train, 1), "samples/s, camera preset at 64², 1 thread"),
        "camera_train_vs_state_default": (round(camera_train / state_train, 3),
                                          "ratio to the state model's default preset on the same frames"),
        "camera_train_packed_speedup": (round(packed / full, 3), "x, fit with the text slots once per distinct "
                                        "instruction over the full sequence per row (1 thread, same run)"),
        "camera_rollout_steps_per_s": (round(steered, 1), "env steps/s, steered camera policy, both cameras"),
        "camera_rollout_vs_bare_rendered": (round(steered / bare, 2), "ratio to bare stepping with both cameras"),
    }
    print(metrics)
    record_metrics(metrics, notes=f"libero_goal '{TASK}': {args.episodes} originals per recording config, "
                                  f"{frames} frames, {args.steps} training steps per preset (untrained-size checkpoint "
                                  f"steered with random latents), {args.rollout_steps} rollout steps; 2 shared cores")


if __name__ == "__main__":
    main()
