"""A π0.5-sized LeRobot checkpoint in the loop, on a GPU (issue 44): steered forward latency and rollout speed.

The checkpoint is LeRobot's own PI05Policy at its real sizes (gemma_2b VLM, gemma_300m action expert,
SigLIP so400m/14 at 224², 10 denoising steps, chunks of 50 of which 10 run, prompts of 200 tokens;
`actvla.policy.lerobot_vla.tiny.PI05_SIZED`), randomly initialised (no weights can be downloaded), loaded
through the adapter from a `lerobot:` spec as every stage loads it. Measured, each beside its baseline:

- lerobot_pi05_chunk_ms_b{B}: one `predict_chunk` of a batch of B frames, unsteered and under text-latent
  steering (the paper's (1-2α)(T_A - T_B) at every layer >= 1 of the Gemma; T_A, T_B captured from it);
- lerobot_pi05_rollout_steps_per_s: closed-loop LIBERO steps of the evaluation worker (stock renderer at
  256², E envs in lockstep, one batched forward per query), unsteered; a random policy's episodes run to
  the step budget, so steps = E × budget.

    .venv/bin/python bench/bench_lerobot_vla.py [--device cuda] [--dtype bfloat16] [--envs 8] [--budget 100]
    .venv/bin/python bench/bench_lerobot_vla.py --size tiny --device cpu --dtype float32   # the script's own check

The metrics are written (docs/benchmarks.json) only for the π0.5 size; the card is named in their notes.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run as a script: `bench` is not installed

import numpy as np
import torch

from bench.results import record_metrics

TASK_A, TASK_B = "put the cream cheese in the bowl", "put the bowl on top of the cabinet"
IMAGE_SIZE = 256  # the public LeRobot LIBERO datasets' camera size


def checkpoint(root: Path, size: str) -> str:
    from actvla.policy.lerobot_vla.tiny import PI05_SIZED, TinyDims, write_tiny_checkpoint

    dims, extra = (PI05_SIZED, dict(chunk_size=50, n_action_steps=10, tokenizer_max_length=200, denoising_steps=10)) \
        if size == "pi05" else (TinyDims(), {})
    texts = (TASK_A, TASK_B, "put the cream cheese on top of the cabinet")
    return str(write_tiny_checkpoint(root / size, "pi05", texts=texts, image_size=IMAGE_SIZE, dims=dims, **extra))


def frames(b: int, task: str, rng: np.random.Generator) -> dict:
    """A batch as the rollout controller hands it: channel-first float images in [0, 1], the 8-d state."""
    images = {k: rng.random((b, 3, IMAGE_SIZE, IMAGE_SIZE), dtype=np.float32)
              for k in ("observation.images.image", "observation.images.wrist_image")}
    return {**images, "observation.state": rng.normal(0, 0.3, (b, 8)).astype(np.float32), "task": task}


def chunk_ms(policy, batch: dict, device: str, reps: int, deltas=None) -> float:
    """Median wall time of one predict_chunk (after two warm-ups), steered when `deltas` are given."""
    def once() -> float:
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        start = time.perf_counter()
        if deltas is None:
            policy.predict_chunk(batch)
        else:
            with policy.steer(deltas):
                policy.predict_chunk(batch)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        return (time.perf_counter() - start) * 1000

    for _ in range(2):
        once()
    return statistics.median(once() for _ in range(reps))


def latencies(spec: str, device: str, batches: list[int], reps: int) -> dict[str, tuple[float, str]]:
    from actvla.policy.checkpoint import load_policy
    from actvla.policy.steering import TextSteering

    policy = load_policy(spec)
    rng = np.random.default_rng(0)
    t_a, t_b = (policy.capture_text_latents(frames(2, t, rng)).float().mean(0) for t in (TASK_A, TASK_B))
    deltas = TextSteering(t_a, t_b, lam=10).deltas(0)
    metrics = {}
    for b in batches:
        batch = frames(b, "put the cream cheese on top of the cabinet", rng)
        plain, steered = chunk_ms(policy, batch, device, reps), chunk_ms(policy, batch, device, reps, deltas)
        metrics[f"lerobot_pi05_chunk_ms_b{b}"] = ({"unsteered": round(plain, 1), "steered": round(steered, 1)}, "ms")
        print(f"batch {b}: predict_chunk {plain:.1f} ms unsteered, {steered:.1f} ms steered", flush=True)
    if device.startswith("cuda"):
        metrics["lerobot_pi05_peak_gpu_memory_gib"] = (round(torch.cuda.max_memory_allocated() / 2**30, 2), "GiB")
    return metrics


def rollout_steps_per_s(spec: str, envs: int, budget: int) -> tuple[float, str]:
    """Steps/s of the evaluation worker's lockstep rollouts of `envs` episodes, timed on its second batch (the
    first builds the envs); the policy is loaded before the clock starts."""
    from actvla.evaluation.protocol import episode_jobs
    from actvla.evaluation.workers import EpisodeRunner, WorkerSetup
    from actvla.sim.suites import load_suite
    from schemas.evaluation import EvalPreset

    preset = EvalPreset(name="bench-lerobot", seeds=1, episodes=envs, videos_per_suite=0, step_budget=budget)
    jobs = episode_jobs(load_suite("libero_goal").task(TASK_A), 0, preset)
    runner = EpisodeRunner(WorkerSetup(Path(spec), envs_per_worker=envs))
    try:
        runner.run(jobs)
        start = time.perf_counter()
        steps = sum(t.steps for t in runner.run(jobs))
        wall = time.perf_counter() - start
    finally:
        runner.close()
    print(f"rollout: {steps} steps of {envs} lockstep envs in {wall:.1f} s", flush=True)
    return round(steps / wall, 2), "steps/s"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--size", choices=["pi05", "tiny"], default="pi05")
    p.add_argument("--device", default="cuda")
    p.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float32"])
    p.add_argument("--batches", default="1,8", help="comma-separated batch sizes of the latency measurement")
    p.add_argument("--reps", type=int, default=5)
    p.add_argument("--envs", type=int, default=8, help="lockstep envs of the rollout measurement")
    p.add_argument("--budget", type=int, default=100, help="steps per rollout episode")
    args = p.parse_args()
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("--device cuda but torch sees no GPU: run this on a GPU machine, or --size tiny --device cpu")
    from actvla.console import console

    with tempfile.TemporaryDirectory() as root, console(Path(root), "bench-lerobot-vla"):  # library lines: off
        start = time.perf_counter()
        spec = f"lerobot:{checkpoint(Path(root), args.size)}?device={args.device}&dtype={args.dtype}"
        print(f"checkpoint written in {time.perf_counter() - start:.0f} s", flush=True)
        metrics = latencies(spec, args.device, [int(b) for b in args.batches.split(",")], args.reps)
        metrics["lerobot_pi05_rollout_steps_per_s"] = rollout_steps_per_s(spec, args.envs, args.budget)
    if args.size != "pi05":
        print("tiny size: nothing recorded")
        return
    card = torch.cuda.get_device_name() if args.device.startswith("cuda") else "CPU"
    record_metrics(metrics, notes=f"{card}, {args.dtype}; π0.5-sized, randomly initialised (PI05_SIZED); rollout: "
                   f"{args.envs} lockstep envs, budget {args.budget}, stock render {IMAGE_SIZE}²")


if __name__ == "__main__":
    main()
