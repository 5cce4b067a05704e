"""Flow ``evaluate_models`` (paper 5.2): Tables 2/3 of a split, logged to MLflow, best model registered."""

from __future__ import annotations

from pathlib import Path

from prefect import flow, get_run_logger

from tasks import train as T


@flow(name="evaluate_models")
def evaluate_models(workspace: str, split: str, dataset_dir: str | None = None,
                    checkpoint: str = "checkpoint.pt", device: str = "auto",
                    register_best: bool = True) -> list[dict]:
    """Evaluate the models in ``<workspace>/runs/<split>/`` -> log the table -> register the best.

    Returns:
        the rows (ground truth first) of DESIGN.md's evaluation contract; the table is also written
        to ``<workspace>/runs/<split>/metrics_table.md`` and ``metrics.json``.
    """
    from circle_core.evaluation.metrics import format_table
    from flows.commands.train import resolve_source

    ws = Path(workspace)
    source = str(resolve_source(ws, Path(dataset_dir) if dataset_dir else None))
    runs = ws / "runs"
    rows = T.evaluate_checkpoints(source, split, str(runs), str(ws / "cache" / "training"), checkpoint, device)
    run_id = T.log_table(rows, split, str(ws), str(runs / split))
    logger = get_run_logger()
    logger.info("%s split (MLflow run %s):\n%s", split, run_id, format_table(rows))
    if register_best:
        best = T.register_best(split, str(ws))
        logger.info("best model of the %s split: %s", split, best)
    return rows
