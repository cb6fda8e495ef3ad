"""Shared fixtures of the flow tests."""
from __future__ import annotations

import pytest
from prefect.settings import PREFECT_HOME, PREFECT_SERVER_ANALYTICS_ENABLED, temporary_settings
from prefect.testing.utilities import prefect_test_harness


@pytest.fixture(scope="module")
def prefect_harness(tmp_path_factory):
    """One temporary Prefect server per test module (~20-30 s to start on 2 cores), so a module reads
    back only its own runs and artifacts."""
    home = tmp_path_factory.mktemp("prefect-home")
    with temporary_settings({PREFECT_HOME: home, PREFECT_SERVER_ANALYTICS_ENABLED: False}):
        with prefect_test_harness(server_startup_timeout=180):
            yield
