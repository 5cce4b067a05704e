"""Tasks of train_models and evaluate_models: paths and plain dicts in, paths and rows out.

The training set is built once (one coarse task), then the four models train as plain Dask tasks
inside one Prefect task (STACK-NOTES: a DaskTaskRunner without a real server starts a temporary
Prefect server per worker). Every Dask future is resolved, so a failing model fails the task.
"""

from __future__ import annotations

from pathlib import Path

from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE


@task(name="prepare-training-set", cache_policy=NO_CACHE)
def prepare_training_set(dataset_dir: str, split: str, models: list[str], config: dict,
                         cache_dir: str) -> str:
    """Build (or load) the cached training set and every scene feature ``models`` need; returns its key."""
    from circle_core.models.config import SCENE_FEATURES
    from circle_core.training import prepare_training_set as prepare

    ts = None
    kinds = {SCENE_FEATURES[m] for m in models}
    # one model per feature kind covers them all (goal's BPS is part of the base set)
    for m in models:
        if SCENE_FEATURES[m] in kinds:
            kinds.discard(SCENE_FEATURES[m])
            ts = prepare(dataset_dir, m, split, config, cache_dir=cache_dir)
    get_run_logger().info("training set %s: %d sequences, %d train / %d test on the %s split",
                          ts.key[:12], len(ts), len(ts.split_indices(split, "train")),
                          len(ts.split_indices(split, "test")), split)
    return ts.key


def train_one(dataset_dir: str, model: str, split: str, config: dict, workspace: str, cache_dir: str,
              device: str = "auto", track: bool = True) -> dict:
    """Train one model (a plain function: runs on a Dask worker). Returns
    {"model", "checkpoint", "best_checkpoint", "metrics"}."""
    import torch

    from circle_core.training import train_model

    torch.set_num_threads(1)  # one model per worker process; the workers already fill the cores
    out_dir = Path(workspace) / "runs" / split / model
    if track:
        from infra.env import configure

        configure(workspace)
        from infra.tracking import MlflowTracker

        with MlflowTracker.for_model(split, model, workspace) as tracker:
            result = train_model(dataset_dir, model, split, config, tracker, out_dir, device,
                                 cache_dir=cache_dir)
    else:
        result = train_model(dataset_dir, model, split, config, None, out_dir, device, cache_dir=cache_dir)
    metrics = {k: float(v) for k, v in result.metrics.items() if isinstance(v, (int, float))}
    return {"model": model, "split": split, "checkpoint": str(result.checkpoint),
            "best_checkpoint": str(result.best_checkpoint), "metrics": metrics}


@task(name="train-models", cache_policy=NO_CACHE)
def train_models(dataset_dir: str, models: list[str], split: str, config: dict, workspace: str,
                 cache_dir: str, dask_address: str, device: str = "auto", track: bool = True) -> list[dict]:
    """Train ``models`` in parallel, one Dask task each; results in the order of ``models``."""
    from distributed import Client, as_completed

    logger = get_run_logger()
    if track:
        # create the store and the split's experiment here, once: four workers creating a fresh
        # SQLite schema at the same time collide ("table ... already exists")
        from infra.tracking import _client, _experiment_id, experiment_name

        _experiment_id(_client(workspace), experiment_name(split), workspace)
    with Client(dask_address, timeout="60s") as client:
        futures = [client.submit(train_one, dataset_dir, m, split, config, workspace, cache_dir, device,
                                 track, key=f"train-{split}-{m}", pure=False) for m in models]
        index = {f.key: i for i, f in enumerate(futures)}
        out: list = [None] * len(models)
        for fut in as_completed(futures):
            r = fut.result()  # re-raises a model's exception here
            out[index[fut.key]] = r
            logger.info("%s trained in %.0f s (test success %.1f %%)", r["model"],
                        r["metrics"].get("train_time_s", 0.0), r["metrics"].get("test_success_rate", float("nan")))
    return out


@task(name="evaluate-checkpoints", cache_policy=NO_CACHE)
def evaluate_checkpoints(dataset_dir: str, split: str, runs_dir: str, cache_dir: str,
                         checkpoint: str = "checkpoint.pt", device: str = "auto") -> list[dict]:
    """Tables 2/3 rows (ground truth first) of the models trained on ``split``."""
    from circle_core.errors import InputError
    from circle_core.training import evaluate_models, find_checkpoints

    found = find_checkpoints(runs_dir, split, checkpoint)
    if not found:
        raise InputError(Path(runs_dir) / split, f"no trained models (expected <model>/{checkpoint})")
    return evaluate_models(dataset_dir, split, {m: str(p) for m, p in found.items()}, device=device,
                           cache_dir=cache_dir)


@task(name="log-table", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=2)
def log_table(rows: list[dict], split: str, workspace: str, out_dir: str) -> str:
    """Write the table (Markdown + JSON) to ``out_dir`` and log it as an MLflow run "evaluation" in
    the split's experiment, metrics named ``<model>.<metric>``; returns the run id."""
    from circle_core.atomic import write_json, write_text
    from circle_core.evaluation.metrics import METRIC_KEYS, format_table
    from infra.tracking import MlflowTracker

    out = Path(out_dir)
    write_json(out / "metrics.json", rows)
    write_text(out / "metrics_table.md", format_table(rows))
    with MlflowTracker.for_model(split, "evaluation", workspace, tags={"split": split, "kind": "table"}) as tr:
        tr.log_metrics({f"{r['model']}.{k}": r[k] for r in rows for k in METRIC_KEYS
                        if isinstance(r.get(k), (int, float))})
        tr.log_artifact(out / "metrics_table.md", "evaluation")
        tr.log_artifact(out / "metrics.json", "evaluation")
        return tr.run_id


@task(name="register-best-model", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=2)
def register_best(split: str, workspace: str) -> dict | None:
    """Register the split's best run (by test success rate) with the alias ``best``."""
    from infra.tracking import register_best_model

    return register_best_model(split, workspace)
