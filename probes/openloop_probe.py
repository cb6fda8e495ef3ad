"""Open-loop probe: a checkpoint's action error along its own training demos, per tenth of the episode.

    .venv/bin/python probes/openloop_probe.py CHECKPOINT_DIR DATASET_ROOT "INSTRUCTION" [EPISODES]

For each frame of the task's first EPISODES demos (default 10) it compares the first action
of the predicted chunk with the recorded one. A phase the policy cannot fit even on its
training frames (the release, in notebook/results.md §1d) shows up as one tenth with a large
error in one channel, which closed-loop success alone cannot tell apart from compounding drift.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from actvla.policy.checkpoint import load_policy
from actvla.policy.data import load_frames

CHANNELS = ("x", "y", "z", "rx", "ry", "rz", "grip")


def main(argv: list[str]) -> None:
    checkpoint, root, instruction = Path(argv[0]), Path(argv[1]), argv[2]
    n_episodes = int(argv[3]) if len(argv) > 3 else 10
    policy = load_policy(checkpoint)
    frames = load_frames(root, policy.config.model)
    episodes = list(dict.fromkeys(frames.episode_index[np.array(frames.tasks) == instruction]))[:n_episodes]
    if not episodes:
        raise SystemExit(f"{root} has no episode of {instruction!r}")
    phase, error, demo_grip, pred_grip = [], [], [], []
    for e in episodes:
        idx = np.flatnonzero(frames.episode_index == e)
        pred = policy.predict_chunk(frames.batch(idx, instruction))[:, 0]
        phase.append(np.arange(len(idx)) / len(idx))
        error.append(np.abs(pred - frames.action[idx]))
        demo_grip.append(frames.action[idx, -1])
        pred_grip.append(pred[:, -1])
    phase, error = np.concatenate(phase), np.concatenate(error)
    demo_grip, pred_grip = np.concatenate(demo_grip), np.concatenate(pred_grip)
    print(f"{checkpoint.name}: {instruction!r}, {len(episodes)} demos, |predicted − recorded| of the first action")
    print("| tenth | " + " | ".join(CHANNELS) + " | recorded grip | predicted grip |")
    print("|---" * (len(CHANNELS) + 3) + "|")
    for d in range(10):
        m = (phase >= d / 10) & (phase < (d + 1) / 10)
        cells = " | ".join(f"{v:.3f}" for v in error[m].mean(0))
        print(f"| {d} | {cells} | {demo_grip[m].mean():+.2f} | {pred_grip[m].mean():+.2f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
