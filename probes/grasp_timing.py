"""How long a hand waits between closing the gripper and lifting: in datasets and in evaluated rollouts.

    .venv/bin/python probes/grasp_timing.py WORKSPACE [--dataset SUITE/ORIGIN ...] [--checkpoint ID ...]
        [--match TEXT]

The wait of an episode is the number of steps from its first closing action until the upward
commands given since then (action dz, summed) pass 1 — the step the hand starts to lift; -1 when
it never closes or never lifts. Per task of each dataset (`--dataset libero_goal/scripted`): the
episodes' median, 10th percentile and minimum wait; per evaluation of each checkpoint (the
evaluation runs under WORKSPACE/evaluations): the waits of its successes and of its failures.
`--match` keeps the tasks whose instruction contains TEXT. A tall object grasped at its neck
(the wine bottle) slips when lifted before the fingers have closed on it (notebook/results.md §33).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from actvla.policy.data import load_frames
from actvla.policy.featurize import FINGERS
from actvla.trajectories import load_trajectory
from schemas.policy import ModelConfig

LIFTED = 1.0  # summed dz commands after the close: the hand has started to lift


def lift_wait(actions: np.ndarray) -> int:
    """Steps from the first closing action until the summed dz since then passes LIFTED (-1: never)."""
    closed = np.flatnonzero(actions[:, -1] > 0)
    if not len(closed):
        return -1
    lifted = np.flatnonzero(np.cumsum(actions[closed[0]:, 2]) > LIFTED)
    return int(lifted[0]) if len(lifted) else -1


def dataset_waits(root: Path) -> dict[str, list[tuple[int, float]]]:
    """{task: (wait, finger gap in metres when the hand starts to lift) of each of its episodes} of a dataset."""
    frames = load_frames(root, ModelConfig(use_joint_pos=False))
    tasks = np.asarray(frames.tasks)
    out: dict[str, list[tuple[int, float]]] = {}
    for e in np.unique(frames.episode_index):
        rows = np.flatnonzero(frames.episode_index == e)
        actions = frames.action[rows]
        wait = lift_wait(actions)
        at = rows[np.flatnonzero(actions[:, -1] > 0)[0] + wait] if wait >= 0 else rows[-1]
        gap = float(frames.state[at, FINGERS.start] - frames.state[at, FINGERS.start + 1])
        out.setdefault(str(tasks[rows[0]]), []).append((wait, gap))
    return out


def evaluation_waits(workspace: Path, checkpoint: str) -> list[tuple[str, str, int, list[int], list[int]]]:
    """(suite, task, seed, waits of successes, waits of failures) of each evaluation of `checkpoint`."""
    rows = []
    for results in sorted((workspace / "evaluations").glob("*/results.json")):
        run = json.loads(results.read_text())
        if not run["checkpoint_id"].endswith(checkpoint):
            continue
        for e in run["evaluations"]:
            won, lost = [], []
            for path in sorted((results.parent / "trajectories").glob(f"{e['evaluation_id']}-*.npz")):
                _, traj, _ = load_trajectory(path)
                (won if traj.success else lost).append(lift_wait(np.asarray(traj.actions)))
            if won or lost:  # a run that kept no trajectories has nothing to time
                rows.append((e["suite"], e["task"], e["seed"], sorted(won), sorted(lost)))
    return rows


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="probes/grasp_timing.py", description=__doc__.split("\n")[0])
    p.add_argument("workspace", type=Path)
    p.add_argument("--dataset", action="append", default=[], metavar="SUITE/ORIGIN")
    p.add_argument("--checkpoint", action="append", default=[], metavar="ID", help="a checkpoint id or its tail")
    p.add_argument("--match", default="", help="only tasks whose instruction contains this")
    args = p.parse_args(argv)
    if not args.dataset and not args.checkpoint:
        raise SystemExit("nothing to measure: name a --dataset SUITE/ORIGIN or a --checkpoint ID")
    if args.dataset:
        print("| dataset | task | episodes | median wait | p10 | min | median finger gap at the lift (cm) |\n"
              "|---|---|---:|---:|---:|---:|---:|")
    for name in args.dataset:
        for task, episodes in sorted(dataset_waits(args.workspace / "datasets" / name).items()):
            if args.match in task:
                w, gap = np.asarray([e[0] for e in episodes]), np.asarray([e[1] for e in episodes])
                print(f"| {name} | {task} | {len(w)} | {np.median(w):.0f} | {np.percentile(w, 10):.0f} | {w.min()} "
                      f"| {100 * np.median(gap):.1f} |")
    if args.checkpoint:
        print("\n| checkpoint | suite | task | seed | waits of successes | waits of failures |\n|---|---|---|---:|---|---|")
    for checkpoint in args.checkpoint:
        for suite, task, seed, won, lost in evaluation_waits(args.workspace, checkpoint):
            if args.match in task:
                print(f"| {checkpoint} | {suite} | {task} | {seed} | {won} | {lost} |")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
