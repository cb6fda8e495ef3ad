"""Pool workers die with the process that made them (a killed run leaves no rollout workers behind)."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from actvla.process_pool import spawn_pool

REPO = Path(__file__).resolve().parents[1]

# a parent whose two workers are busy for ten minutes; it prints their pids, then waits
BUSY_POOL = textwrap.dedent("""
    import multiprocessing, sys, time
    from actvla.process_pool import spawn_pool

    if __name__ == "__main__":
        pool = spawn_pool(2)
        for _ in range(2):
            pool.submit(time.sleep, 600)
        while len(multiprocessing.active_children()) < 2:
            time.sleep(0.05)
        print(" ".join(str(p.pid) for p in multiprocessing.active_children()), flush=True)
        time.sleep(600)
""")


def alive(pid: int) -> bool:
    """Running or sleeping: not gone and not a zombie waiting to be reaped."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state not in {"Z", "X"}


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["SIGTERM", "SIGKILL"])
def test_busy_workers_exit_when_their_parent_is_killed(sig):
    parent = subprocess.Popen([sys.executable, "-c", BUSY_POOL], cwd=REPO, stdout=subprocess.PIPE, text=True)
    workers = [int(pid) for pid in parent.stdout.readline().split()]
    try:
        assert len(workers) == 2 and all(alive(pid) for pid in workers)
        parent.send_signal(sig)
        parent.wait()
        deadline = time.monotonic() + 60  # a generous bound on "promptly": they would sleep for 600 s
        while any(alive(pid) for pid in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(alive(pid) for pid in workers), f"workers {workers} outlived their killed parent"
    finally:
        for pid in workers:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def test_the_initializer_runs_in_every_worker(tmp_path):
    with spawn_pool(2, os.chdir, (str(tmp_path),)) as pool:
        cwds = [pool.submit(os.getcwd) for _ in range(4)]
        assert [f.result() for f in cwds] == [str(tmp_path)] * 4

