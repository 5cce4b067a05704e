"""Flow ``train_models`` (paper 5.1): the training set once, then the four models in parallel on Dask."""

from __future__ import annotations

import os
from pathlib import Path

from prefect import flow, get_run_logger

from circle_core.models.config import MODELS, RunConfig
from tasks import train as T


@flow(name="train_models")
def train_models(workspace: str, split: str, models: list[str] | None = None, dataset_dir: str | None = None,
                 config: dict | None = None, epochs: int | None = None, dask_address: str | None = None,
                 device: str = "auto", track: bool = True, n_workers: int | None = None) -> list[dict]:
    """Prepare the training set (+ BPS / PointNet++ features) -> train each model (one Dask task each).

    Args:
        workspace: the workspace (runs in ``<workspace>/runs/<split>/<model>``, cache in
            ``<workspace>/cache/training``, MLflow per ``infra.tracking``).
        split: "random" | "task" | "scene".
        models: default all four ("no-scene", "goal", "bps", "pointnet2").
        dataset_dir: dataset or studio raw folder (default: ``<workspace>/dataset`` or ``/raw``).
        config: RunConfig fields (nested, partial) over the paper's defaults; ``epochs`` overrides.
        dask_address: an existing Dask scheduler (default: a local cluster of ``n_workers``
            processes, default one per model up to the CPU count: more would only share the cores).
    Returns:
        one {"model", "split", "checkpoint", "best_checkpoint", "metrics"} per model.
    """
    from circle_core.models.config import check_model_name
    from flows.commands.train import resolve_source
    from infra.dask import dask_client

    ws = Path(workspace)
    models = [check_model_name(m) for m in (models or ["no-scene", "goal", "bps", "pointnet2"])]
    cfg = RunConfig.from_dict(config or {})
    if epochs is not None:
        cfg = cfg.with_epochs(epochs)
    source = str(resolve_source(ws, Path(dataset_dir) if dataset_dir else None))
    cache_dir = str(ws / "cache" / "training")
    logger = get_run_logger()
    logger.info("training %s on the %s split of %s, %d epochs", models, split, source, cfg.optim.epochs)
    key = T.prepare_training_set(source, split, models, cfg.to_dict(), cache_dir)
    logger.info("training set %s ready", key[:12])
    n_workers = n_workers or max(1, min(len(models), os.cpu_count() or 1))
    with dask_client(dask_address, n_workers=n_workers) as client:
        results = T.train_models(source, models, split, cfg.to_dict(), str(ws), cache_dir,
                                 client.scheduler.address, device, track)
    return results


__all__ = ["train_models", "MODELS"]
