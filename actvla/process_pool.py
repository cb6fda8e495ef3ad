"""Process pools whose workers do not outlive the process that made them.

A killed parent (SIGTERM, SIGKILL, a cancelled Prefect task process) leaves a
ProcessPoolExecutor's workers running: each finishes its rollout shard and then waits on a
call queue its siblings keep open. Every worker here watches its parent's sentinel (a pipe
that closes when the parent is gone) and exits when it closes.
"""
from __future__ import annotations

import multiprocessing
import os
import threading
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Callable

ORPHAN_EXIT_CODE = 3


def spawn_pool(max_workers: int, initializer: Callable[..., None] | None = None,
               initargs: tuple[Any, ...] = ()) -> ProcessPoolExecutor:
    """A spawn-context pool (a fork would copy the parent's torch threads and GL state)."""
    return ProcessPoolExecutor(max_workers=max_workers, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_init_worker, initargs=(initializer, initargs))


def _init_worker(initializer: Callable[..., None] | None, initargs: tuple[Any, ...]) -> None:
    threading.Thread(target=_exit_with_parent, name="exit-with-parent", daemon=True).start()
    from actvla.console import from_environment

    from_environment()  # an entry point's log file and console (actvla.console), if it made the pool
    if initializer is not None:
        initializer(*initargs)


def _exit_with_parent() -> None:
    parent = multiprocessing.parent_process()
    if parent is None:
        return
    parent.join()  # returns once the parent's end of the sentinel pipe is closed: it has exited
    os._exit(ORPHAN_EXIT_CODE)
