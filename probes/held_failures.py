"""Where a policy takes an object it carried and never let go: the `held` failures of a checkpoint, replayed.

    .venv/bin/python probes/held_failures.py WORKSPACE --checkpoint ID [--match TEXT]

`held` (actvla.sim.outcome) says the goal object was still in the gripper at the end, some
distance from its target; it does not say where the hand was going. For every such failure of
the checkpoint's evaluations (their saved trajectories, under WORKSPACE/evaluations) this
replays the episode blind and reports, at its last step: the bodies the gripper touches besides
the held object, the body nearest to the held object, and the hand's travel over its last 50
commands (summed action x / y / z). A hand that carries the cream cheese past the bowl and
pushes on against the cabinet is heading for another task's target (notebook/results.md §34).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from actvla.evaluation.run import resolve_suite
from actvla.sim.env import LiberoEnv
from actvla.sim.goal import parse_goal
from actvla.sim.outcome import FailureMode, failure_mode_of
from actvla.sim.scene import Scene
from actvla.trajectories import load_trajectory
from actvla.benchmarks import LIBERO_OOD as REFERENCE

TAIL = 50  # last commands whose summed direction is reported


def suite_of(workspace: Path, name: str):
    """An evaluated suite by the name its results carry: the workspace's, LIBERO's, or a reference OOD suite."""
    reference = REFERENCE / name
    return resolve_suite(workspace, str(reference) if reference.is_dir() else name)


def held_episodes(workspace: Path, checkpoint: str, match: str):
    """(suite, task, seed, episode, steering, reason, trajectory path) of each `held` failure of `checkpoint`'s
    evaluations, once each: a policy is deterministic, so two presets' runs of one episode replay the same."""
    seen = set()
    for results in sorted((workspace / "evaluations").glob("*/results.json")):
        run = json.loads(results.read_text())
        if not run["checkpoint_id"].endswith(checkpoint):
            continue
        for e in run["evaluations"]:
            if match not in e["task"]:
                continue
            for ep in e["episode_results"]:
                key = (e["suite"], e["task"], e["seed"], ep["episode"], run["steering"])
                if failure_mode_of(ep["verdict"], ep["reason"]) != FailureMode.HELD or key in seen:
                    continue
                seen.add(key)
                path = results.parent / "trajectories" / f"{e['evaluation_id']}-{ep['episode']:04d}.npz"
                if path.exists():  # a run that kept no trajectories has nothing to replay
                    yield *key, ep["reason"], path


def where_it_ends(env: LiberoEnv, path: Path) -> dict:
    """Replay one staged trajectory; what the gripper touches and what the goal object is nearest at its end."""
    _, traj, _ = load_trajectory(path)
    env.reset(traj.seed, traj.init_state)
    for action in traj.actions:
        env.step_blind(action)
    scene, inner = Scene(env.inner), env.inner
    goal = parse_goal(inner, traj.task)
    gripper = inner.robots[0].gripper
    others = [n for n in scene.bodies() if n != goal.obj]
    touched = [n for n in others if inner.check_contact(gripper, inner.get_object(n))]
    held_at = scene.pos(goal.obj)[:2]
    nearest = min(others, key=lambda n: np.linalg.norm(scene.box(n).center[:2] - held_at))
    travel = np.asarray(traj.actions)[-TAIL:, :3].sum(axis=0)
    name = scene.names  # what the bodies go by outside the simulator
    return {"touches": [name.get(n, n) for n in touched], "nearest": name.get(nearest, nearest), "travel": travel}


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="probes/held_failures.py", description=__doc__.split("\n")[0])
    p.add_argument("workspace", type=Path)
    p.add_argument("--checkpoint", required=True, metavar="ID", help="a checkpoint id or its tail")
    p.add_argument("--match", default="", help="only tasks whose instruction contains this")
    args = p.parse_args(argv)
    episodes = list(held_episodes(args.workspace, args.checkpoint, args.match))
    if not episodes:
        raise SystemExit(f"no `held` failure with a saved trajectory among {args.checkpoint}'s evaluations "
                         f"(match {args.match!r}): evaluate it first, or widen --match")
    print(f"| task | seed | episode | steering | outcome | gripper touches | held object nearest to | last {TAIL} commands x / y / z |\n"
          "|---|---:|---:|---|---|---|---|---|")
    envs: dict[tuple[str, str], LiberoEnv] = {}
    for suite, task, seed, episode, steering, reason, path in episodes:
        key = (suite, task)
        if key not in envs:
            spec = next(t for t in suite_of(args.workspace, suite).tasks if t.instruction == task)
            envs[key] = LiberoEnv(spec)
        end = where_it_ends(envs[key], path)
        travel = " / ".join(f"{v:+.1f}" for v in end["travel"])
        print(f"| {task} | {seed} | {episode} | {steering or 'none'} | {reason.split('; ', 1)[-1]} | {', '.join(end['touches']) or '—'} "
              f"| {end['nearest']} | {travel} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
