"""The experiment-tracker protocol training talks to, and two trackers that need no service.

``circle_core`` never imports MLflow: ``train_model`` takes any object with these four methods.
The MLflow adapter is ``infra/tracking.py``; ``NullTracker`` drops everything (CLI without
tracking, tests); ``MemoryTracker`` keeps everything in lists (tests, notebooks).
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable


@runtime_checkable
class Tracker(Protocol):
    def log_params(self, params: dict) -> None:
        """Run parameters (a flattened config: ``{"optim.lr": 1e-4, ...}``), logged once."""

    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        """Numeric values at a step (epoch for losses; None for final metrics)."""

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        """A file produced by the run (checkpoint, metrics table, preview picture)."""

    def set_tags(self, tags: dict[str, str]) -> None:
        """Searchable labels (model, split, data hash, device)."""


class NullTracker:
    """Tracks nothing."""

    def log_params(self, params: dict) -> None:
        pass

    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        pass

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        pass

    def set_tags(self, tags: dict[str, str]) -> None:
        pass


class MemoryTracker:
    """Keeps every call: ``params`` dict, ``metrics`` list of (step, dict), ``artifacts``, ``tags``."""

    def __init__(self):
        self.params: dict = {}
        self.metrics: list[tuple[int | None, dict[str, float]]] = []
        self.artifacts: list[tuple[Path, str | None]] = []
        self.tags: dict[str, str] = {}

    def log_params(self, params: dict) -> None:
        self.params.update(params)

    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        self.metrics.append((step, dict(metrics)))

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        self.artifacts.append((Path(path), artifact_path))

    def set_tags(self, tags: dict[str, str]) -> None:
        self.tags.update({k: str(v) for k, v in tags.items()})

    def history(self, key: str) -> list[float]:
        """Values of one metric in logging order."""
        return [m[key] for _, m in self.metrics if key in m]


__all__ = ["Tracker", "NullTracker", "MemoryTracker"]
