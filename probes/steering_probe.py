"""Steering probe: in-distribution competence and steered yield on one composition.

The first scientific check of the project (does text-latent steering of our CPU policy yield
accepted composed demonstrations at all?), kept so its numbers in notebook/results.md can be
reproduced:

    .venv/bin/python probes/steering_probe.py WORKSPACE CHECKPOINT_DIR EPISODES COND[,COND...]

WORKSPACE holds `datasets/libero_goal/scripted` (the checkpoint's training data, for the
latents). Conditions: `A`, `B` (base tasks in distribution), `plain` (composed instruction),
`add:λ[xSCALE]`, `replace:λ` (text-latent steering), `switch:q` (prompt A until query q,
then B; a huge q = prompt A throughout). Besides success it reports which object was lifted
(> 5 cm), the quickest way to see what the steering made the policy do.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from actvla.benchmarks import LIBERO_OOD
from actvla.policy.checkpoint import load_policy
from actvla.policy.controller import PolicyController
from actvla.policy.data import load_frames
from actvla.policy.steering import TextSteering, mean_text_latents
from actvla.sim.env import LiberoEnv
from actvla.sim.suites import load_init_states, load_suite

A, B = "put the cream cheese in the bowl", "put the bowl on the plate"
REFERENCE = LIBERO_OOD / "libero_goal_ood"
TRACKED = {"cheese": "cream_cheese_1", "bowl": "akita_black_bowl_1"}


def task_latents(policy, frames, task: str, episodes: int = 20, per_episode: int = 120):
    """Mean text latents over the first frames of the task's first episodes (the published K, N)."""
    rows = np.flatnonzero(np.array(frames.tasks) == task)
    idx = np.concatenate(
        [np.flatnonzero(frames.episode_index == e)[:per_episode] for e in list(dict.fromkeys(frames.episode_index[rows]))[:episodes]]
    )
    batch = {"observation.state": frames.state[idx], "observation.objects": frames.objects[idx],
             "instances": frames.instances, "task": [task] * len(idx)}
    if frames.joint_pos is not None:
        batch["observation.joint_pos"] = frames.joint_pos[idx]
    return mean_text_latents(policy, [batch])


def episode(env: LiberoEnv, controller, seed: int, init) -> tuple[bool, int, dict[str, float]]:
    obs, _ = env.reset(seed, init)
    controller.reset(env, obs)
    data, body = env.inner.sim.data, env.inner.obj_body_id
    z0 = {k: data.body_xpos[body[v]][2] for k, v in TRACKED.items()}
    lift = dict.fromkeys(TRACKED, 0.0)
    for step in range(env.task.step_budget):
        result = env.step(controller.act(obs))
        obs = result.obs
        for k, v in TRACKED.items():
            lift[k] = max(lift[k], data.body_xpos[body[v]][2] - z0[k])
        if result.success:
            return True, step + 1, lift
    return False, env.task.step_budget, lift


def main(argv: list[str]) -> None:
    workspace, checkpoint, n, conds = Path(argv[0]), Path(argv[1]), int(argv[2]), argv[3].split(",")
    policy = load_policy(checkpoint)
    frames = load_frames(workspace / "datasets/libero_goal/scripted", policy.config.model)
    goal, composed = load_suite("libero_goal"), load_suite(str(REFERENCE)).task("put the cream cheese on the plate")
    t_a, t_b = task_latents(policy, frames, A), task_latents(policy, frames, B)
    envs: dict[str, LiberoEnv] = {}

    def run(label, task, make):
        env = envs.setdefault(task.name, LiberoEnv(task))
        init, t0, results = load_init_states(task), time.time(), []
        for k in range(n):
            results.append(episode(env, make(), 1000 + k, None if init is None else init[k % len(init)]))
        lifted = {k: sum(r[2][k] > 0.05 for r in results) for k in TRACKED}
        print(f"{label:36s} success {sum(r[0] for r in results)}/{n}  cheese lifted {lifted['cheese']}/{n}  "
              f"bowl lifted {lifted['bowl']}/{n}  steps {[r[1] for r in results]}  {time.time() - t0:.0f}s", flush=True)

    for cond in conds:
        kind, _, arg = cond.partition(":")
        if kind in ("A", "B"):
            instruction = A if kind == "A" else B
            run(f"in-dist {kind}: {instruction}", goal.task(instruction), lambda: PolicyController(policy, instruction))
        elif kind == "plain":
            run("composed, plain", composed, lambda: PolicyController(policy, composed.instruction))
        elif kind == "add":
            lam, scale = (arg.split("x") + ["1"])[:2]
            steer = TextSteering(t_a, t_b, int(lam), scale=float(scale))
            run(f"composed, add λ={lam} ×{scale}", composed, lambda: PolicyController(policy, composed.instruction, steering=steer))
        elif kind == "replace":
            steer = TextSteering(t_a, t_b, int(arg), mode="replace")
            run(f"composed, replace λ={arg}", composed, lambda: PolicyController(policy, composed.instruction, steering=steer))
        elif kind == "switch":
            run(f"composed, prompt A→B at query {arg}", composed, lambda: PolicyController(policy, A, switch=(int(arg), B)))
        else:
            raise SystemExit(f"unknown condition {cond!r}; see the module docstring")


if __name__ == "__main__":
    main(sys.argv[1:])
