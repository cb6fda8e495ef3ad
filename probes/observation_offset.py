"""How far robosuite's `env.step` observation lies from the scene at the step's end.

robosuite samples its observables in one substep per control step (actvla.sim.fast_step.ObservableClock
plans which); `LiberoEnv.observe()` builds the observation at the step's end. This replays wandering
actions on one task and prints the sampling substep and the per-step gap in hand position and joints.

    .venv/bin/python probes/observation_offset.py [--suite libero_goal] [--task-index 0] [--steps 150]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from actvla.sim.env import LiberoEnv  # noqa: E402
from actvla.sim.fast_step import ObservableClock  # noqa: E402
from actvla.sim.suites import load_init_states, load_suite  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--suite", default="libero_goal")
    parser.add_argument("--task-index", type=int, default=0)
    parser.add_argument("--steps", type=int, default=150)
    args = parser.parse_args()
    task = load_suite(args.suite).tasks[args.task_index]
    rng = np.random.default_rng(0)
    actions = np.concatenate([rng.uniform(-1, 1, (args.steps, 6)), np.ones((args.steps, 1))], axis=1)
    hand, joints = [], []
    with LiberoEnv(task) as env:
        env.reset(0, load_init_states(task)[0])
        substeps = int(env.inner.control_timestep / env.inner.model_timestep)
        sampled = sorted(ObservableClock(env.inner).plan(substeps)._samples)
        for a in actions:
            obs = env.step(a).obs
            end = env.observe()
            hand.append(np.abs(obs["robot0_eef_pos"] - end["robot0_eef_pos"]).max())
            joints.append(np.abs(obs["robot0_joint_pos"] - end["robot0_joint_pos"]).max())
    hand_mm = np.array(hand) * 1e3
    print(f"{task.instruction!r}: observables sampled in substep(s) {[k + 1 for k in sampled]} of {substeps}")
    print(f"gap to the step's end over {args.steps} wandering steps: hand {np.percentile(hand_mm, 5):.2f}-"
          f"{np.percentile(hand_mm, 95):.2f} mm (5th-95th pct), joints {np.percentile(joints, 5):.4f}-"
          f"{np.percentile(joints, 95):.4f} rad")


if __name__ == "__main__":
    main()
