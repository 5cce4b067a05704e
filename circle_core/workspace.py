"""Where things live: the workspace folder and the model cache.

The workspace comes from ``--workspace`` or ``$CIRCLE_HOME`` (default ``./circle-workspace``).
Built body models are cached in ``$CIRCLE_MODEL_CACHE`` (default ``<workspace>/models``) so the
~3 minute anny build happens once per machine; ``make`` points tests and demo at one cache.
"""

from __future__ import annotations

import os
from pathlib import Path

DEFAULT_WORKSPACE = "circle-workspace"


def workspace_dir(workspace: str | Path | None = None) -> Path:
    """Resolve the workspace folder (not created)."""
    if workspace is not None:
        return Path(workspace).expanduser().resolve()
    return Path(os.environ.get("CIRCLE_HOME", DEFAULT_WORKSPACE)).expanduser().resolve()


def model_cache_dir(workspace: str | Path | None = None) -> Path:
    """Folder for built body models (created)."""
    env = os.environ.get("CIRCLE_MODEL_CACHE")
    d = Path(env).expanduser() if env else workspace_dir(workspace) / "models"
    d.mkdir(parents=True, exist_ok=True)
    return d.resolve()
