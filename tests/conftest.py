"""Test-wide settings, applied before prefect or mlflow can be imported."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO.parent / "shared" / "samples"

_tmp_home = tempfile.mkdtemp(prefix="circle-test-prefect-")
os.environ.setdefault("CIRCLE_MODEL_CACHE", str(REPO / "circle-workspace" / "models"))
os.environ["PREFECT_HOME"] = _tmp_home
os.environ.pop("PREFECT_API_URL", None)
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("DO_NOT_TRACK", "true")
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
os.environ.setdefault("PREFECT_LOGGING_TO_API_WHEN_MISSING_FLOW", "ignore")
# Remove intermittent 2 s "database is locked" stalls of the temporary server (STACK-NOTES).
os.environ.setdefault("PREFECT_SERVER_SERVICES_EVENT_PERSISTER_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_SERVICES_TASK_RUN_RECORDER_ENABLED", "false")


@pytest.fixture(scope="session")
def samples_dir() -> Path:
    if not SAMPLES.is_dir():
        pytest.skip(f"shared samples not found at {SAMPLES}")
    return SAMPLES


@pytest.fixture(scope="session")
def prefect_harness():
    """One temporary Prefect backend for all flow tests (9–15 s once)."""
    from prefect.testing.utilities import prefect_test_harness

    # the default 30 s start-up timeout fails on a loaded 2-core machine
    with prefect_test_harness(server_startup_timeout=240):
        yield
