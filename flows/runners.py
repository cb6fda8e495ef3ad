"""Task runners by configuration: the same flow on threads, local processes or a Dask cluster.

A flow's task runner is fixed when the flow is called, so a flow that lets its parameters pick
the runner runs its mapped work in a subflow made with `with_runner(subflow, cfg)`.
"""
from __future__ import annotations

from typing import Any

from prefect import Flow
from prefect.task_runners import ProcessPoolTaskRunner, TaskRunner, ThreadPoolTaskRunner

from schemas.runner import RunnerConfig


def task_runner(cfg: RunnerConfig) -> TaskRunner:
    """ThreadPoolTaskRunner, ProcessPoolTaskRunner or prefect_dask.DaskTaskRunner for `cfg`."""
    if cfg.kind == "threads":
        return ThreadPoolTaskRunner(max_workers=cfg.max_workers)
    if cfg.kind == "processes":
        return ProcessPoolTaskRunner(max_workers=cfg.max_workers)
    from prefect_dask import DaskTaskRunner  # imported here: distributed is slow to import

    if cfg.address is not None:
        return DaskTaskRunner(address=cfg.address)
    cluster_kwargs: dict[str, Any] = {"threads_per_worker": 1, "processes": True}
    if cfg.max_workers is not None:
        cluster_kwargs["n_workers"] = cfg.max_workers
    return DaskTaskRunner(cluster_kwargs=cluster_kwargs)


def with_runner(flow: Flow, cfg: RunnerConfig) -> Flow:
    """`flow` with its task runner chosen by `cfg` (flow.with_options(task_runner=...))."""
    return flow.with_options(task_runner=task_runner(cfg))
