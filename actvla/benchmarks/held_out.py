"""Draw the held-out evaluation scenes of a BDDL suite, as LIBERO ships its init files.

Init state k of every task is the pre-settle state LIBERO's own placement sampler draws at env
seed HELD_OUT_DRAW_START + k, a seed in the range no training stage may use
(actvla.sim.scene_id), so no synthetic or original episode samples the same placement.

    python -m actvla.benchmarks.held_out DIR [--states 50] [--check]

writes `<task>.init.npz` (arrays `init_states` (N, state) and `seeds` (N,)) beside each BDDL
file of DIR; `--check` redraws and compares instead of writing (exit 1 on a difference).
"""
from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import numpy as np

from actvla.benchmarks import init_file
from actvla.files import write_atomic
from actvla.sim.env import LiberoEnv
from actvla.sim.scene_id import HELD_OUT_DRAW_START
from schemas.suite import TaskSpec

STATES = 50


def draw(task: TaskSpec, n: int = STATES) -> tuple[np.ndarray, np.ndarray]:
    """(init states (n, state), seeds (n,)) of a task, each from LIBERO's sampler at its seed."""
    seeds = np.arange(HELD_OUT_DRAW_START, HELD_OUT_DRAW_START + n, dtype=np.int64)
    with LiberoEnv(task) as env:
        states = np.stack([env.reset(int(s), None)[1] for s in seeds])
    return states, seeds


def main(argv: list[str]) -> int:
    from actvla.sim.suites import load_suite

    ap = argparse.ArgumentParser(prog="python -m actvla.benchmarks.held_out", description=__doc__.split("\n\n")[0])
    ap.add_argument("directory", type=Path)
    ap.add_argument("--states", type=int, default=STATES)
    ap.add_argument("--check", action="store_true", help="redraw and compare with the files instead of writing")
    args = ap.parse_args(argv)
    suite = load_suite(str(args.directory.resolve()))
    differ = 0
    for task in suite.tasks:
        states, seeds = draw(task, args.states)
        path = init_file(task.bddl_path)
        if args.check:
            with np.load(path) as z:
                same = np.array_equal(z["init_states"], states) and np.array_equal(z["seeds"], seeds)
            differ += not same
            print(f"{'same' if same else 'DIFFERENT'}  {path.name}")
            continue
        buffer = io.BytesIO()
        np.savez_compressed(buffer, init_states=states, seeds=seeds)
        write_atomic(path, buffer.getvalue())
        print(f"{path.name}: {len(states)} states")
    return 1 if differ else 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
