"""Environment defaults for Prefect, Dask and MLflow, applied before any of them is imported.

Prefect reads its settings at import time, so ``configure(workspace)`` must run first. Everything
lands in the workspace unless the user points elsewhere (``PREFECT_API_URL``, ``MLFLOW_TRACKING_URI``).
"""

from __future__ import annotations

import os
from pathlib import Path

from circle_core.workspace import workspace_dir

_QUIET = {
    "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
    "DO_NOT_TRACK": "true",
    "MLFLOW_DISABLE_TELEMETRY": "true",
    "PREFECT_LOGGING_TO_API_WHEN_MISSING_FLOW": "ignore",
    "PREFECT_UI_ENABLED": "true",
}


def configure(workspace: str | Path | None = None) -> Path:
    """Set Prefect/MLflow environment defaults under ``workspace``; return the workspace path.

    Never overrides a value the user already set.
    """
    ws = workspace_dir(workspace)
    ws.mkdir(parents=True, exist_ok=True)
    os.environ.setdefault("CIRCLE_HOME", str(ws))
    os.environ.setdefault("PREFECT_HOME", str(ws / "prefect"))
    for k, v in _QUIET.items():
        os.environ.setdefault(k, v)
    _use_running_services(ws)
    os.environ.setdefault("MLFLOW_TRACKING_URI", f"sqlite:///{ws / 'mlflow.db'}")
    return ws


def _use_running_services(ws: Path) -> None:
    """Point Prefect and MLflow at servers that ``circle services up`` started for this workspace."""
    import json

    for name, var, suffix in (("prefect", "PREFECT_API_URL", ""), ("mlflow", "MLFLOW_TRACKING_URI", "")):
        if os.environ.get(var):
            continue
        f = ws / "services" / f"{name}.json"
        try:
            info = json.loads(f.read_text())
            os.kill(int(info["pid"]), 0)
        except (OSError, ValueError, KeyError):
            continue
        os.environ[var] = info["url"] + suffix
