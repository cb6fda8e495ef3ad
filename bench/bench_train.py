"""Training throughput of the compact VLA: train_samples_per_s, train_wall_s_default.

Also the MiniLM text encoder's throughput beside the default's, and the default's on the full
sequence (`full_sequence=True`, the forward before 2026-12-18: text slots per row instead of once
per distinct instruction, and every object slot, absent and padding ones included), in the same run.

Data: the given LeRobot dataset roots, or (without --datasets) two synthetic state-only
datasets shaped like the pretraining mix of notebook/results.md §3, written with lerobot:
`--instructions` (40) tasks over libero_goal's 7 instances, and a libero_90-kitchen-like one
of 20 instances of which its scenes place 5 (the others absent), 10 tasks. Also compares reading the data with pyarrow (what training does) against
LeRobotDataset's per-item __getitem__, and one vs two torch threads.

    .venv/bin/python bench/bench_train.py [--datasets ROOT ...] [--skip-full]
"""
from __future__ import annotations

import argparse
import functools
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run as a script: `bench` is not installed
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))  # the synthetic dataset writer

import torch

from actvla.policy.actvla_vla.modeling_actvla_vla import ActVlaModel
from actvla.policy.data import load_frames
from actvla.policy.featurize import Featurizer
from actvla.policy.train import TrainingTensors, build_config, fit, train
from bench.results import record_metrics
from schemas.policy import get_preset
from policy_datasets import write_reach_dataset

GOAL_INSTANCES = ("akita_black_bowl_1", "cream_cheese_1", "flat_stove_1", "plate_1", "wine_bottle_1",
                  "wine_rack_1", "wooden_cabinet_1")
WORDS = {"bowl": "akita_black_bowl_1", "cream cheese": "cream_cheese_1", "stove": "flat_stove_1", "plate": "plate_1",
         "wine bottle": "wine_bottle_1", "rack": "wine_rack_1", "cabinet": "wooden_cabinet_1"}
KITCHEN_INSTANCES = GOAL_INSTANCES + (
    "akita_black_bowl_2", "white_bowl_1", "red_coffee_mug_1", "white_yellow_mug_1", "plate_2", "chocolate_pudding_1",
    "ketchup_1", "butter_1", "milk_1", "orange_juice_1", "basket_1", "alphabet_soup_1", "tomato_sauce_1")
KITCHEN_TASKS = {f"put the {word} on the plate": name for word, name in (
    ("white bowl", "white_bowl_1"), ("red mug", "red_coffee_mug_1"), ("white mug", "white_yellow_mug_1"),
    ("chocolate pudding", "chocolate_pudding_1"), ("ketchup", "ketchup_1"), ("butter", "butter_1"), ("milk", "milk_1"),
    ("orange juice", "orange_juice_1"), ("alphabet soup", "alphabet_soup_1"), ("tomato sauce", "tomato_sauce_1"))}
PLACES = ("on the plate", "in the bowl", "on the stove", "on the rack", "on top of the cabinet", "in the cabinet")


def mix_like_tasks(n: int) -> dict[str, str]:
    """n distinct instructions over libero_goal's instances (the mix trains on ~40 tasks: a batch of 128
    frames then holds ~38 distinct instructions, the case packed text slots gain least on)."""
    tasks = {f"put the {word} {place}": name for place in PLACES for word, name in WORDS.items()}
    if not 1 <= n <= len(tasks):
        raise SystemExit(f"--instructions must be 1..{len(tasks)}, got {n}")
    return dict(list(tasks.items())[:n])


MINILM = {"text_encoder": "minilm", "max_text_len": 24}  # the MiniLM option as results §5 trains it


def samples_per_s(roots: list[Path], threads: int, steps: int, model_overrides: dict | None = None,
                  full_sequence: bool = False) -> float:
    preset = get_preset("default")
    preset = preset.model_copy(update={"model": preset.model.model_copy(update=model_overrides or {})})
    datasets = [load_frames(r, preset.model) for r in roots]
    config = build_config(preset, datasets)
    data = TrainingTensors(Featurizer(config), datasets, preset.model.chunk_len)
    model = ActVlaModel(config.model, len(config.vocab), len(config.instances))
    if full_sequence:
        model.forward = functools.partial(model.forward, full_sequence=True)  # the reference path
    torch.set_num_threads(threads)
    fit(model, data, preset.model_copy(update={"steps": 3}), 0, progress=False)  # warm-up
    timed = preset.model_copy(update={"steps": steps})
    start = time.perf_counter()
    fit(model, data, timed, 0, progress=False)
    return steps * preset.batch_size / (time.perf_counter() - start)


def read_speeds(root: Path, items: int = 300) -> tuple[float, float]:
    """frames/s: pyarrow whole-dataset read vs LeRobotDataset per-item access."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    start = time.perf_counter()
    frames = load_frames(root, get_preset("default").model)
    arrow = len(frames) / (time.perf_counter() - start)
    ds = LeRobotDataset(f"bench/{root.name}", root=root)
    start = time.perf_counter()
    for i in range(items):
        ds[i]
    return arrow, items / (time.perf_counter() - start)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--datasets", nargs="*", type=Path, help="LeRobot dataset roots (default: synthetic)")
    ap.add_argument("--steps", type=int, default=60, help="timed optimisation steps per thread setting")
    ap.add_argument("--skip-full", action="store_true", help="skip the full default-preset run (~10 min)")
    ap.add_argument("--instructions", type=int, default=40, help="distinct instructions of the synthetic dataset")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_train_") as tmp:
        tmp = Path(tmp)
        os.environ.setdefault("HF_DATASETS_CACHE", str(tmp / ".hf-cache"))
        roots = args.datasets or [
            write_reach_dataset(tmp / "datasets" / "synthetic" / "scripted", GOAL_INSTANCES,
                                tasks=mix_like_tasks(args.instructions), episodes_per_task=-(-50 // args.instructions),
                                steps=120),
            write_reach_dataset(tmp / "datasets" / "kitchen" / "scripted", KITCHEN_INSTANCES, tasks=KITCHEN_TASKS,
                                episodes_per_task=5, steps=120, present=5),
        ]
        arrow, getitem = read_speeds(roots[0])
        one, two = samples_per_s(roots, 1, args.steps), samples_per_s(roots, 2, args.steps)
        unpacked = samples_per_s(roots, 1, args.steps, full_sequence=True)
        minilm = samples_per_s(roots, 1, args.steps, MINILM)
        frames = sum(len(load_frames(r, get_preset("default").model)) for r in roots)
        where = f"{frames} frames from " + ("the given datasets" if args.datasets else
                                              f"synthetic datasets: {args.instructions} instructions over libero_goal's 7 "
                                              "instances, 10 over 20 instances with 5 placed")
        metrics = {
            "train_samples_per_s": (round(one, 1), "samples/s"),
            "train_samples_per_s_2_threads": (round(two, 1), "samples/s"),
            "train_samples_per_s_full_sequence": (round(unpacked, 1), "samples/s (full_sequence=True: text slots per "
                                                  "row, every object slot)"),
            "train_packed_speedup": (round(one / unpacked, 3), "x (text slots once per distinct instruction and empty "
                                     "object slots dropped, over the full sequence; 1 thread, same run)"),
            "train_samples_per_s_minilm": (round(minilm, 1), "samples/s (text_encoder=minilm, 24 text slots)"),
            "train_read_pyarrow_frames_per_s": (round(arrow), "frames/s"),
            "train_read_lerobot_getitem_frames_per_s": (round(getitem), "frames/s"),
        }
        notes = f"default preset model, batch 128, {where}; 1 torch thread unless named"
        if not args.skip_full:
            start = time.perf_counter()
            record = train(tmp / "ws", roots, "default", seed=0, progress=True)
            metrics["train_wall_s_default"] = (round(time.perf_counter() - start, 1), "s")
            metrics["train_final_loss_default"] = (round(record.final_loss, 4), "chunk loss: L1 on normalised actions, gripper by cross-entropy")
        record_metrics(metrics, notes=notes)
        for name, (value, unit) in metrics.items():
            print(f"{name}: {value} {unit}")


if __name__ == "__main__":
    main()
