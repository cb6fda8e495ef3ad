"""Which Prefect task runner executes a flow's mapped tasks (the steered shards of synthesis).

Chosen by configuration so the same flow runs on a laptop (threads, processes) or fans out
over an existing Dask cluster; `flows.runners` turns this into a task runner.
"""
from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class RunnerConfig(BaseModel):
    """threads: in the flow's process, one steered shard at a time (shards cache envs per process);
    processes: a local pool of spawned processes; dask: a Dask cluster (its scheduler address, or a
    temporary local cluster when address is null)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    kind: Literal["threads", "processes", "dask"] = Field(
        "processes", description="threads | processes (local) | dask (prefect_dask.DaskTaskRunner)"
    )
    max_workers: int | None = Field(
        None, ge=1, description="threads/processes: pool size (null = the CPU count); dask without address: workers"
    )
    address: str | None = Field(
        None, description="dask only: scheduler address, e.g. tcp://10.0.0.5:8786; null = a temporary local cluster"
    )

    @model_validator(mode="after")
    def _address_is_for_dask(self) -> RunnerConfig:
        if self.address is not None and self.kind != "dask":
            raise ValueError(f"address is a Dask scheduler address; it needs kind 'dask', not {self.kind!r}")
        return self
