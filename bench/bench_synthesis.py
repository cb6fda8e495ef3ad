"""Synthesis throughput: policy-in-the-loop vs bare stepping, 1 vs 2 workers, accepted demos per CPU hour.

- `rollout_vs_bare_ratio`: control steps/s of one worker process (1 torch thread) stepping
  `--envs` lockstep envs with the steered policy (default-preset model shape), over the
  steps/s of the same lockstep loop (same envs, seeds, resets, blind steps) replaying the
  actions that policy run chose, without a policy: the same physics, checked by bitwise-equal
  final states, so the ratio is the policy's cost alone. `rollout_vs_noop_ratio` divides by a
  loop that sends one constant action instead (until 2026-12-18 the bare baseline): a still
  arm makes fewer contacts and steps ~25% faster, so that ratio also counts the physics of motion.
- `worker_speedup_1_to_2`: wall time of the same synthesize call (policy driver, fixed λ,
  every attempt runs its full budget) with 1 worker over 2 workers, process start-up included.
- `accepted_demos_per_cpu_hour`: the scripted demonstrator through the same workers, dual
  filter and state-only recording (a smoke/briefly trained policy accepts nothing, so this is
  the pipeline's ceiling, not the steered policy's yield); CPU hours = wall × worker processes.
- `synthetic_record_cameras_demos_per_min`: the same run recording both cameras at 64² (what the
  camera-only policy's synthetic data is), beside the state-only run.

    .venv/bin/python bench/bench_synthesis.py [--envs 4] [--budget 300] [--attempts 24]
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from actvla.benchmarks import LIBERO_OOD  # noqa: E402
from bench.results import record_metrics  # noqa: E402

REFERENCE = LIBERO_OOD / "libero_goal_ood"
TASK_A, TASK_B = "put the cream cheese in the bowl", "put the bowl on the plate"
OOD_TASK = "put the cream cheese on the plate"


def prepare(ws: Path, recording=None) -> Path:
    """Originals of A and B (state-only unless `recording`), a briefly trained default-shape policy, its latents,
    one composition."""
    from actvla.latents import extract_latents
    from actvla.manifest.compositions import upsert_compositions
    from actvla.manifest.db import open_manifest
    from actvla.originals import run_originals
    from actvla.policy.train import train
    from schemas.compose import Composition, CompositionSource, CompositionVerdict, TaskRef
    from schemas.config import OriginalsConfig
    from schemas.policy import TrainPreset
    from schemas.recording import RecordingConfig

    os.environ.setdefault("HF_DATASETS_CACHE", str(ws / ".hf-cache"))
    run_originals(OriginalsConfig(workspace=ws, suite="libero_goal", tasks=(TASK_A, TASK_B), episodes=1,
                                  recording=recording or RecordingConfig(cameras=())), progress=False)
    preset = TrainPreset(name="bench", steps=20, batch_size=32, lr=1e-3, warmup_steps=2)  # default model shape
    checkpoint = Path(train(ws, [ws / "datasets" / "libero_goal" / "scripted"], preset, progress=False).path)
    extract_latents(ws, checkpoint, [TaskRef(suite="libero_goal", instruction=t) for t in (TASK_A, TASK_B)])
    directory = ws / "compositions" / "libero_goal_ood"
    directory.mkdir(parents=True)
    bddl = shutil.copy(REFERENCE / "put_the_cream_cheese_on_the_plate.bddl", directory)
    with open_manifest(ws) as m:
        upsert_compositions(m, [Composition(
            composition_id="cmp-bench", ood_suite="libero_goal_ood", base_a=TaskRef(suite="libero_goal", instruction=TASK_A),
            base_b=TaskRef(suite="libero_goal", instruction=TASK_B), instruction=OOD_TASK, bddl_path=Path(bddl),
            verdict=CompositionVerdict.VALID, lambda_policy_queries=24, source=CompositionSource.DECLARED,
        )])
    return checkpoint


class NoPolicy:
    """The lockstep loop with the policy taken out: a constant action, no observation, no forward."""

    def begin(self, n: int) -> None:
        pass

    def reset(self, i, env, obs) -> None:
        pass

    def act(self, active, observe):
        return np.tile(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]), (len(active), 1))

    def gave_up(self, i: int) -> str:
        return ""


class ReplayActions:
    """The lockstep loop with the policy taken out: each env replays the actions a policy run chose."""

    def __init__(self, trajectories):
        self.actions = [t.actions for t in trajectories]

    def begin(self, n: int) -> None:
        self.t = [0] * n

    def reset(self, i, env, obs) -> None:
        pass

    def act(self, active, observe):
        out = np.stack([self.actions[i][self.t[i]] for i in active])
        for i in active:
            self.t[i] += 1
        return out

    def gave_up(self, i: int) -> str:
        return ""


def steps_per_s(ws: Path, checkpoint: Path, n_envs: int, budget: int, repeats: int = 3) -> dict[str, float]:
    """{noop, replay, steered: steps/s} of the same lockstep loop (resets included), one thread.

    The runs alternate and the fastest of each counts, so load from other processes on the
    shared cores biases none of them."""
    from actvla.latents import latents_for
    from actvla.policy.checkpoint import load_policy, read_record
    from actvla.policy.steering import TextSteering
    from actvla.sim.env import LiberoEnv
    from actvla.sim.suites import load_suite
    from actvla.synthesis.lockstep import Start, SteeredPolicyBatch, lockstep_rollouts

    torch.set_num_threads(1)
    task = load_suite(str(ws / "compositions" / "libero_goal_ood")).task(OOD_TASK)
    latents = latents_for(ws, read_record(checkpoint).sha256, [TASK_A, TASK_B])
    steering = TextSteering(latents[TASK_A][1], latents[TASK_B][1], lam=24)
    policy = load_policy(checkpoint)
    starts = [Start(100 + i, None, -1) for i in range(n_envs)]
    envs = [LiberoEnv(task) for _ in range(n_envs)]
    best = {"steered": 0.0, "replay": 0.0, "noop": 0.0}
    steered_run = None
    try:
        for _ in range(repeats):
            for name in best:
                controller = {"steered": lambda: SteeredPolicyBatch(policy, OOD_TASK, steering),
                              "replay": lambda: ReplayActions(steered_run), "noop": NoPolicy}[name]()
                start = time.perf_counter()
                trajectories = lockstep_rollouts(envs, controller, starts, budget)
                best[name] = max(best[name], sum(t.steps for t in trajectories) / (time.perf_counter() - start))
                if name == "steered":
                    steered_run = trajectories
                elif name == "replay" and not all(
                        np.array_equal(r.final_state, s.final_state) for r, s in zip(trajectories, steered_run)):
                    raise RuntimeError("the replayed actions did not reproduce the policy run: the baseline is not "
                                       "the same physics")
    finally:
        for env in envs:
            env.close()
    return best


def timed_synthesize(ws: Path, checkpoint: Path, recording=None, **cfg) -> tuple[float, object]:
    """Wall seconds and report of one synthesize call; `recording`: state-only unless given."""
    from actvla.synthesis import synthesize
    from schemas.recording import RecordingConfig
    from schemas.synthesis import SynthesisConfig

    start = time.perf_counter()
    report = synthesize(ws, checkpoint, ["libero_goal_ood"],
                        SynthesisConfig(recording=recording or RecordingConfig(cameras=()), **cfg), progress=False)
    return time.perf_counter() - start, report


def main() -> None:
    from schemas.recording import RecordingConfig

    ap = argparse.ArgumentParser()
    ap.add_argument("--envs", type=int, default=4, help="lockstep envs per worker")
    ap.add_argument("--budget", type=int, default=300, help="control steps per policy attempt")
    ap.add_argument("--attempts", type=int, default=24, help="policy attempts in the 1-vs-2-worker runs")
    ap.add_argument("--demos", type=int, default=4, help="accepted scripted demos to time")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp) / "base"
        checkpoint_name = prepare(base).name
        rates = steps_per_s(base, base / "checkpoints" / checkpoint_name, args.envs, args.budget)
        steered, bare = rates["steered"], rates["replay"]

        walls = {}
        for workers in (1, 2):
            ws = Path(shutil.copytree(base, Path(tmp) / f"w{workers}"))
            walls[workers], _ = timed_synthesize(
                ws, ws / "checkpoints" / checkpoint_name, workers=workers, envs_per_worker=args.envs,
                strategies=[{"name": "tli", "lam": 24}],
                step_budget=args.budget, max_attempts=args.attempts, target_per_composition=args.attempts)
        scripted = {}
        cameras = RecordingConfig(image_size=64)
        bases = {"state": (base, checkpoint_name, None)}
        camera_base = Path(tmp) / "camera-base"  # synthetic data is recorded like its originals: camera ones here
        bases["cameras"] = (camera_base, prepare(camera_base, cameras).name, cameras)
        for name, (source, checkpoint, recording) in bases.items():
            ws = Path(shutil.copytree(source, Path(tmp) / f"scripted-{name}"))
            wall, report = timed_synthesize(ws, ws / "checkpoints" / checkpoint, recording, driver="scripted",
                                            workers=1, envs_per_worker=args.envs, target_per_composition=args.demos,
                                            max_attempts=4 * args.demos)
            scripted[name] = (report.compositions[0].accepted, wall)
        accepted, wall = scripted["state"]
        per_min = {k: n / (w / 60) for k, (n, w) in scripted.items()}
    record_metrics({
        "rollout_vs_bare_ratio": (round(steered / bare, 3),
                                  f"policy-in-the-loop steps/s ({steered:.1f}, {args.envs} lockstep envs, 1 thread) over "
                                  f"the same loop replaying its actions without a policy ({bare:.1f}; same final "
                                  "states), one core each, best of 3"),
        "rollout_vs_noop_ratio": (round(steered / rates["noop"], 3),
                                  f"policy-in-the-loop steps/s ({steered:.1f}) over the same loop sending one constant "
                                  f"action ({rates['noop']:.1f}: a still arm, cheaper physics), best of 3"),
        "worker_speedup_1_to_2": (round(walls[1] / walls[2], 3),
                                  f"wall of 1 worker ({walls[1]:.1f} s) over 2 workers ({walls[2]:.1f} s), {args.attempts} "
                                  f"policy attempts x {args.budget} steps, start-up included, 2 shared cores"),
        "accepted_demos_per_cpu_hour": (round(accepted / (wall / 3600), 1),
                                        f"accepted demos per CPU hour: scripted driver through the synthesis workers, "
                                        f"dual filter and state-only recording ({accepted} in {wall:.1f} s, 1 worker)"),
        "synthetic_record_cameras_demos_per_min": (round(per_min["cameras"], 2),
                                                   "accepted synthetic demos per minute recorded with both cameras at "
                                                   f"64² (the camera policy's recording; scripted driver, 1 worker, "
                                                   f"{scripted['cameras'][0]} in {scripted['cameras'][1]:.1f} s)"),
        "synthetic_record_cameras_vs_state_only": (round(per_min["cameras"] / per_min["state"], 3),
                                                   "ratio to the same run recorded state-only, same bench run"),
    })
    print(f"replay {bare:.1f} steps/s, noop {rates['noop']:.1f}, steered {steered:.1f} steps/s, ratio {steered / bare:.3f}; "
          f"1 worker {walls[1]:.1f} s, 2 workers {walls[2]:.1f} s; scripted {accepted} accepted in {wall:.1f} s")


if __name__ == "__main__":
    main()
