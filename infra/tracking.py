"""The MLflow adapter behind circle_core's tracker protocol (``circle_core.training.tracker``).

Where runs go: ``MLFLOW_TRACKING_URI`` if set (e.g. the server ``circle services up`` starts),
else ``sqlite:///<workspace>/mlflow.db`` with artifacts under ``<workspace>/mlartifacts``
(DESIGN.md "Tracking"; MLflow 3's file store is in maintenance mode, so SQLite it is).

Layout: one experiment per split (``circle-<split>``), one run per trained model (run name = the
model, tags model / split / data hash / device), the flattened run config as params, per-epoch
losses (buffered and sent with ``log_batch``: one ``log_metric`` call costs ~20 ms), final
metrics, the checkpoint, the metrics table and preview pictures as artifacts.
:func:`register_best_model` registers the split's best run's checkpoint as a version of the
model ``circle-reaching-<split>`` and points the alias ``best`` at it.

MLflow is imported inside the adapter only (its import costs ~1.5 s, and circle_core must not
know it).
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path

from circle_core.workspace import workspace_dir

MAX_PARAMS_PER_BATCH = 100      # MLflow's log_batch limit
MAX_METRICS_PER_BATCH = 1000    # MLflow's log_batch limit
MAX_PARAM_VALUE = 6000          # MLflow 3's param value length limit
REGISTERED_PREFIX = "circle-reaching-"


def tracking_uri(workspace: str | Path | None = None) -> str:
    """``$MLFLOW_TRACKING_URI`` or ``sqlite:///<workspace>/mlflow.db``."""
    env = os.environ.get("MLFLOW_TRACKING_URI")
    if env:
        return env
    ws = workspace_dir(workspace)
    ws.mkdir(parents=True, exist_ok=True)
    return f"sqlite:///{ws / 'mlflow.db'}"


def artifact_root(workspace: str | Path | None = None) -> str | None:
    """Artifact location for new experiments: ``<workspace>/mlartifacts`` with a local store;
    None when a tracking server decides (it has its own ``--artifacts-destination``)."""
    uri = tracking_uri(workspace)
    if uri.startswith("http://") or uri.startswith("https://"):
        return None
    return (workspace_dir(workspace) / "mlartifacts").resolve().as_uri()


def experiment_name(split: str) -> str:
    return f"circle-{split}"


def _client(workspace=None):
    os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
    from mlflow.tracking import MlflowClient

    return MlflowClient(tracking_uri=tracking_uri(workspace))


def _experiment_id(client, name: str, workspace=None) -> str:
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    root = artifact_root(workspace)
    try:
        return client.create_experiment(name, artifact_location=None if root is None else f"{root}/{name}")
    except Exception:  # created meanwhile by a parallel run (Dask workers share the store)
        exp = client.get_experiment_by_name(name)
        if exp is None:
            raise
        return exp.experiment_id


class MlflowTracker:
    """One MLflow run implementing ``log_params`` / ``log_metrics`` / ``log_artifact`` / ``set_tags``.

    Use as a context manager (the run ends FINISHED, or FAILED on an exception)::

        with MlflowTracker.for_model("random", "bps", workspace) as tracker:
            train_model(dataset, "bps", "random", config, tracker, out_dir)

    Args:
        experiment: experiment name (created if missing).
        run_name: the run's name.
        workspace: the workspace (for the default SQLite store and artifact folder).
        tags: tags set at the start.
        flush_every: buffered metric values sent per ``log_batch``.
    """

    def __init__(self, experiment: str, run_name: str, workspace: str | Path | None = None,
                 tags: dict | None = None, flush_every: int = 200):
        self.workspace = workspace
        self.client = _client(workspace)
        self.experiment_id = _experiment_id(self.client, experiment, workspace)
        run = self.client.create_run(self.experiment_id, run_name=run_name,
                                     tags={k: str(v) for k, v in (tags or {}).items()})
        self.run_id = run.info.run_id
        self.flush_every = max(1, min(flush_every, MAX_METRICS_PER_BATCH))
        self._pending: list = []
        self._closed = False

    @classmethod
    def for_model(cls, split: str, model: str, workspace: str | Path | None = None, **kw) -> "MlflowTracker":
        """The run of ``model`` in the experiment of ``split``."""
        return cls(experiment_name(split), model, workspace, **kw)

    # -- the protocol --

    def log_params(self, params: dict) -> None:
        from mlflow.entities import Param

        items = [Param(str(k)[:250], str(v)[:MAX_PARAM_VALUE]) for k, v in params.items()]
        for s in range(0, len(items), MAX_PARAMS_PER_BATCH):
            self.client.log_batch(self.run_id, params=items[s:s + MAX_PARAMS_PER_BATCH])

    def log_metrics(self, metrics: dict[str, float], step: int | None = None) -> None:
        from mlflow.entities import Metric

        now = int(time.time() * 1000)
        for k, v in metrics.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                continue
            self._pending.append(Metric(str(k), float(v), now, int(step or 0)))
        if len(self._pending) >= self.flush_every:
            self.flush()

    def log_artifact(self, path: str | Path, artifact_path: str | None = None) -> None:
        self.client.log_artifact(self.run_id, str(path), artifact_path)

    def set_tags(self, tags: dict[str, str]) -> None:
        from mlflow.entities import RunTag

        self.client.log_batch(self.run_id, tags=[RunTag(str(k), str(v)) for k, v in tags.items()])

    # -- run lifecycle --

    def flush(self) -> None:
        """Send the buffered metric values."""
        while self._pending:
            batch, self._pending = self._pending[:MAX_METRICS_PER_BATCH], self._pending[MAX_METRICS_PER_BATCH:]
            self.client.log_batch(self.run_id, metrics=batch)

    def close(self, status: str = "FINISHED") -> None:
        if self._closed:
            return
        self.flush()
        self.client.set_terminated(self.run_id, status=status)
        self._closed = True

    def __enter__(self) -> "MlflowTracker":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close("FAILED" if exc_type is not None else "FINISHED")


def register_best_model(split: str, workspace: str | Path | None = None,
                        metric: str = "test_success_rate", higher_is_better: bool = True,
                        alias: str = "best", artifact_path: str = "checkpoint") -> dict | None:
    """Register the best finished run of the split's experiment and alias it.

    Ties on ``metric`` go to the lower ``test_dist_to_goal_cm``. The version's source is the run's
    ``checkpoint`` artifact folder (the self-describing ``checkpoint.pt``).

    Returns:
        {"name", "version", "run_id", "model", metric} of the aliased version, or None when the
        experiment has no finished run with that metric.
    """
    client = _client(workspace)
    exp = client.get_experiment_by_name(experiment_name(split))
    if exp is None:
        return None
    runs = [r for r in client.search_runs([exp.experiment_id], "attributes.status = 'FINISHED'",
                                          max_results=1000)
            if metric in r.data.metrics and math.isfinite(r.data.metrics[metric])]
    if not runs:
        return None
    sign = -1.0 if higher_is_better else 1.0

    def key(r):
        return (sign * r.data.metrics[metric], r.data.metrics.get("test_dist_to_goal_cm", math.inf))

    best = min(runs, key=key)
    name = f"{REGISTERED_PREFIX}{split}"
    try:
        client.get_registered_model(name)
    except Exception:
        client.create_registered_model(name, description=f"Best reaching-motion model on the "
                                                         f"{split} split (by {metric})")
    try:  # already the aliased version (a rerun of the nightly flow): nothing to add
        current = client.get_model_version_by_alias(name, alias)
        if current.run_id == best.info.run_id:
            return {"name": name, "version": int(current.version), "run_id": best.info.run_id,
                    "model": best.data.tags.get("model", best.info.run_name),
                    metric: best.data.metrics[metric]}
    except Exception:
        pass
    source = f"{best.info.artifact_uri.rstrip('/')}/{artifact_path}"
    version = client.create_model_version(
        name, source, run_id=best.info.run_id,
        tags={"model": best.data.tags.get("model", best.info.run_name or ""), metric:
              str(best.data.metrics[metric])})
    client.set_registered_model_alias(name, alias, version.version)
    return {"name": name, "version": int(version.version), "run_id": best.info.run_id,
            "model": best.data.tags.get("model", best.info.run_name), metric: best.data.metrics[metric]}


__all__ = ["MlflowTracker", "register_best_model", "tracking_uri", "artifact_root", "experiment_name"]
