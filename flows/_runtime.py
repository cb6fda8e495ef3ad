"""Prefect settings the flows need when they run without a server (ephemeral mode)."""
from __future__ import annotations

import os
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from prefect.settings import (
    PREFECT_API_URL,
    PREFECT_HOME,
    PREFECT_SERVER_ANALYTICS_ENABLED,
    PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS,
    temporary_settings,
)

EPHEMERAL_SETTINGS = {
    # measured: the temporary server misses Prefect's 20 s default start-up timeout on 2 busy cores
    PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS: 180,
    # its telemetry heartbeat races the start-up writes ("database is locked" tracebacks); offline anyway
    PREFECT_SERVER_ANALYTICS_ENABLED: False,
}


@contextmanager
def ephemeral_settings() -> Iterator[None]:
    """EPHEMERAL_SETTINGS (except those the caller's environment chose), a PREFECT_HOME that exists (the
    temporary server cannot create its SQLite file in a missing directory) and, unless an API is configured,
    one temporary server whose URL is a setting: task processes (ProcessPoolTaskRunner, Dask) inherit it,
    where each would otherwise start a temporary server of its own and report there."""
    with temporary_settings(updates={s: v for s, v in EPHEMERAL_SETTINGS.items() if s.name not in os.environ}):
        Path(PREFECT_HOME.value()).mkdir(parents=True, exist_ok=True)
        if PREFECT_API_URL.value():
            yield
            return
        from prefect.events.worker import EventsWorker
        from prefect.logging.handlers import APILogWorker
        from prefect.server.api.server import SubprocessASGIServer

        server = SubprocessASGIServer()
        server.start()
        try:
            with temporary_settings(updates={PREFECT_API_URL: server.api_url}):
                yield
        finally:
            # deliver queued logs and events while the server is up; the workers' clients are bound to its
            # URL, and a later server in this process must get fresh ones (as prefect_test_harness does)
            APILogWorker.drain_all()
            EventsWorker.drain_all()
            server.stop()
