"""Is a task's grasp one grasp? Two views of the scripted demonstrator's choice (notebook/results.md §8).

    .venv/bin/python probes/grasp_spread.py dataset DATASET_ROOT ...        # recorded demos, per task
    .venv/bin/python probes/grasp_spread.py choices SUITE "TEXT" [EVERY]    # approach per shipped init state

`dataset`: the std over a task's demos of the hand's xy offset from the object it closes on
(cm) and of the hand's axis-angle (rad), at the first frame that commands the gripper shut.
Unimodal demos spread ~0.3 cm; two rims a bowl apart spread several cm, and a policy cloned
from them averages the two. `choices`: for every EVERY-th init state (default 3) of the tasks
whose instruction contains TEXT, the approach a choice per state takes and each candidate's
cost; then the scene's choice over every init state, the one the originals use.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd


def dataset_spread(root: Path) -> None:
    frames = pd.concat([pd.read_parquet(f) for f in sorted(root.glob("data/*/*.parquet"))])
    names = {r.task_index: t for t, r in pd.read_parquet(root / "meta" / "tasks.parquet").iterrows()}
    print("| task | demos | xy offset std (cm) | rotation std (rad) |\n|---|---:|---:|---:|")
    for index, task in frames.groupby("task_index"):
        rows = []
        for _, ep in task.groupby("episode_index"):
            state, objects = np.stack(ep["observation.state"]), np.stack(ep["observation.objects"])
            close = int(np.argmax(np.stack(ep["action"])[:, 6] > 0))
            positions = objects[close].reshape(-1, 7)[:, :3]
            nearest = positions[np.argmin(np.linalg.norm(positions - state[close, :3], axis=1))]
            rows.append(np.r_[state[close, :3] - nearest, state[close, 3:6]])
        r = np.array(rows)
        print(f"| {names[index]} | {len(r)} | {np.linalg.norm(r[:, :2].std(0)) * 100:.1f} | {np.linalg.norm(r[:, 3:].std(0)):.2f} |")


def approach_choices(suite: str, text: str, every: int) -> None:
    from actvla.demonstrator.collect import scene_costs
    from actvla.demonstrator.grasps import first_near_best, scene_choice
    from actvla.sim.env import LiberoEnv
    from actvla.sim.suites import load_init_states, load_suite

    for task in (t for t in load_suite(suite).tasks if text in t.instruction):
        with LiberoEnv(task) as env:
            rows = [[c for _, c in row] for row in scene_costs(env, load_init_states(task))]
        chosen = []
        for k in range(0, len(rows), every):
            chosen.append(first_near_best(rows[k]))  # the choice per state (grasps.choose_approach)
            print(f"init {k}: approach {chosen[-1]}, costs {[round(c, 2) for c in rows[k]]}")
        print(f"{task.instruction}: per state {np.bincount(chosen, minlength=len(rows[0])).tolist()}, "
              f"scene {scene_choice(rows)}")


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "dataset":
        for root in sys.argv[2:]:
            dataset_spread(Path(root))
    elif len(sys.argv) in (4, 5) and sys.argv[1] == "choices":
        approach_choices(sys.argv[2], sys.argv[3], int(sys.argv[4]) if len(sys.argv) == 5 else 3)
    else:
        sys.exit(__doc__)
