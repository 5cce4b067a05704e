"""``circle train`` and ``circle evaluate`` (paper 5.1–5.2): the four reaching-motion models and the
Tables 2/3 of the paper, tracked in MLflow.

``circle train --model all`` runs the ``train_models`` flow (the four models in parallel on Dask);
``circle evaluate --track`` runs the ``evaluate_models`` flow (the table logged to MLflow and the
best model of the split registered). Without them the commands call ``circle_core`` directly.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from flows.cli_app import WORKSPACE_HELP, app

MODEL_CHOICES = ("bps", "pointnet2", "no-scene", "goal", "all")
SPLIT_CHOICES = ("random", "task", "scene")

DATASET_HELP = ("Dataset folder (DESIGN.md layout) or studio raw sessions (trains from their truth); "
                "default: <workspace>/dataset if it has a manifest, else <workspace>/raw.")


def resolve_source(workspace: Path, dataset: Path | None) -> Path:
    """The training source: ``dataset`` if given, else the workspace's dataset or studio raw folder."""
    from circle_core.errors import InputError

    if dataset is not None:
        if not Path(dataset).exists():
            raise InputError(dataset, "dataset folder not found", where="--dataset")
        return Path(dataset)
    for candidate in (workspace / "dataset", workspace / "raw"):
        if (candidate / "manifest.parquet").exists() or any(candidate.glob("*/truth/clips.json")):
            return candidate
    raise InputError(workspace, "no dataset (<workspace>/dataset/manifest.parquet) and no studio "
                                "sessions (<workspace>/raw/<session>/truth/clips.json); pass --dataset",
                     where="--workspace")


def load_run_config(config_path: Path | None, epochs: int | None):
    """The paper's RunConfig, overridden by a JSON file of (partial, nested) fields and ``--epochs``."""
    from circle_core.errors import ConfigError
    from circle_core.models.config import RunConfig

    overrides: dict = {}
    if config_path is not None:
        try:
            overrides = json.loads(Path(config_path).read_text())
        except OSError as e:
            raise ConfigError(config_path, f"unreadable config ({e.strerror})", where="--config") from None
        except ValueError as e:
            raise ConfigError(config_path, f"not JSON ({e})", where="--config") from None
        if not isinstance(overrides, dict):
            raise ConfigError(config_path, f"expected a JSON object of RunConfig fields, got "
                                           f"{type(overrides).__name__}", where="--config")
    cfg = RunConfig.from_dict(overrides)
    return cfg.with_epochs(epochs) if epochs is not None else cfg


def _check_choice(value: str, choices: tuple[str, ...], option: str) -> str:
    from circle_core.errors import ConfigError

    if value not in choices:
        raise ConfigError(None, f"unknown value {value!r}; expected one of {list(choices)}", where=option)
    return value


@app.command("train")
def train(
    workspace: Optional[Path] = typer.Option(None, "--workspace", help=WORKSPACE_HELP),
    model: str = typer.Option(..., "--model", help="bps | pointnet2 | no-scene | goal | all "
                                                   "(all: the train_models flow, four in parallel)."),
    split: str = typer.Option(..., "--split", help="random | task | scene."),
    epochs: Optional[int] = typer.Option(None, "--epochs", min=1, help="Epochs (default: the paper's 1800)."),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help=DATASET_HELP),
    config: Optional[Path] = typer.Option(None, "--config", help="JSON file of RunConfig fields to override "
                                                                 "(nested, partial), e.g. "
                                                                 '{"data": {"pointnet2": {"iterations": 60}}}.'),
    device: str = typer.Option("auto", "--device", help="auto (CUDA if present) | cpu | cuda | cuda:N."),
    track: bool = typer.Option(True, "--track/--no-track", help="Log the run(s) to MLflow."),
    dask_address: Optional[str] = typer.Option(None, "--dask-address",
                                               help="Dask scheduler for --model all (default: a local cluster)."),
) -> None:
    """Train a reaching-motion model on a split; checkpoints in <workspace>/runs/<split>/<model>/."""
    from circle_core.workspace import workspace_dir
    from flows.console import out as stdout

    _check_choice(model, MODEL_CHOICES, "--model")
    _check_choice(split, SPLIT_CHOICES, "--split")
    ws = workspace_dir(workspace)
    source = resolve_source(ws, dataset)
    cfg = load_run_config(config, epochs)
    if model == "all":
        from infra.env import configure

        configure(ws)
        from flows.train_models import train_models

        results = train_models(str(ws), split, dataset_dir=str(source), config=cfg.to_dict(),
                               dask_address=dask_address, device=device, track=track)
        for r in results:
            stdout.print(f"{r['model']}: {r['checkpoint']} ({r['metrics'].get('train_time_s', 0):.0f} s, "
                         f"test success {r['metrics'].get('test_success_rate', float('nan')):.1f} %)")
        return
    from contextlib import nullcontext

    from circle_core.training import train_model
    from flows.console import progress_bar

    if track:
        from infra.env import configure

        configure(ws)
        from infra.tracking import MlflowTracker

        tracker_cm = MlflowTracker.for_model(split, model, ws)
    else:
        tracker_cm = nullcontext(None)
    with tracker_cm as tracker, progress_bar(f"train {model}") as progress:
        result = train_model(source, model, split, cfg, tracker, out_dir=ws / "runs" / split / model,
                             device=device, progress=progress, cache_dir=ws / "cache" / "training")
    m = result.metrics
    stdout.print(f"{model} on the {split} split: {m.get('epochs')} epochs in {m.get('train_time_s', 0):.0f} s, "
                 f"train loss {m.get('train_loss', float('nan')):.4f}; checkpoint {result.checkpoint}")
    if "test_success_rate" in m:
        stdout.print(f"test: success {m['test_success_rate']:.1f} %, distance to goal "
                     f"{m.get('test_dist_to_goal_cm', float('nan')):.1f} cm")


@app.command("evaluate")
def evaluate(
    workspace: Optional[Path] = typer.Option(None, "--workspace", help=WORKSPACE_HELP),
    split: str = typer.Option(..., "--split", help="random | task | scene."),
    fmt: str = typer.Option("table", "--format", help="table (the paper's Tables 2/3) | json."),
    dataset: Optional[Path] = typer.Option(None, "--dataset", help=DATASET_HELP),
    which: str = typer.Option("final", "--checkpoint", help="final (checkpoint.pt) | best (lowest val loss)."),
    device: str = typer.Option("auto", "--device"),
    track: bool = typer.Option(False, "--track/--no-track",
                               help="Run the evaluate_models flow: log the table to MLflow, register the "
                                    "best model of the split."),
) -> None:
    """Evaluate the models trained on a split (ground truth + each model, the paper's eight metrics)."""
    from circle_core.errors import InputError
    from circle_core.evaluation.metrics import format_table
    from circle_core.workspace import workspace_dir
    from flows.console import out as stdout

    _check_choice(split, SPLIT_CHOICES, "--split")
    _check_choice(fmt, ("table", "json"), "--format")
    _check_choice(which, ("final", "best"), "--checkpoint")
    ws = workspace_dir(workspace)
    source = resolve_source(ws, dataset)
    filename = "checkpoint.pt" if which == "final" else "best.pt"
    if track:
        from infra.env import configure

        configure(ws)
        from flows.evaluate_models import evaluate_models as evaluate_flow

        rows = evaluate_flow(str(ws), split, dataset_dir=str(source), checkpoint=filename, device=device)
    else:
        from circle_core.training import evaluate_models, find_checkpoints

        checkpoints = find_checkpoints(ws / "runs", split, filename)
        if not checkpoints:
            raise InputError(ws / "runs" / split, f"no trained models (expected <model>/{filename}); "
                                                  f"run `circle train --split {split}` first")
        rows = evaluate_models(source, split, checkpoints, device=device,
                               cache_dir=ws / "cache" / "training")
    if fmt == "json":
        print(json.dumps(rows, indent=1))  # plain print: machine-readable, no rich markup
    else:
        stdout.print(format_table(rows), markup=False, highlight=False)
