"""The train_models and evaluate_models flows on the temporary Prefect backend (2 epochs, a tiny
synthetic studio), MLflow in the workspace, and ``circle train`` / ``circle evaluate --format json``."""

from __future__ import annotations

import json
import math

import pytest

from circle_core.evaluation.metrics import METRIC_KEYS

MODELS = ["no-scene", "goal", "bps", "pointnet2"]
# Paper-shaped but tiny networks, so four models train in seconds on one core each.
TINY = {
    "data": {"scene_points": 3000,
             "pointnet2": {"sa_centroids": [64, 32, 16, 8], "sa_neighbours": 8, "points_per_block": 128,
                           "batch_size": 2, "iterations": 3, "train_points_per_scene": 4000}},
    "transformer": {"d_model": 32, "n_heads": 4, "n_layers": 4, "ff_dim": 64, "dropout": 0.0, "bps_hidden": 32},
    "goal": {"num_vertices": 24, "hidden": [64, 32, 32, 64], "resblock_hidden": 16, "dropout": 0.0,
             "windows_per_sequence": 2},
    "optim": {"batch_size": 4, "lr": 1e-3, "val_fraction": 0.2},
    "preview_sequences": 0,
}
CONTRACT_KEYS = {"model", "split", *METRIC_KEYS}


@pytest.fixture(scope="module")
def trained(tmp_path_factory, prefect_harness):
    """A workspace with the synthetic studio, the four models trained on the random split by the flow."""
    import os

    from circle_core.training.synthetic import write_synthetic_studio
    from flows.train_models import train_models

    os.environ.pop("MLFLOW_TRACKING_URI", None)  # the workspace's own SQLite store
    ws = tmp_path_factory.mktemp("train-flows-ws")
    write_synthetic_studio(ws, scene_ids=("kitchen", "bedroom"), clips_per_scene=5, seed=2)
    results = train_models(str(ws), "random", models=MODELS, config=TINY, epochs=2, track=True)
    return ws, results


@pytest.mark.slow  # shares the module's flow run: four models trained through Dask
def test_train_models_flow_trains_the_four_and_tracks_them_in_mlflow(trained):
    from mlflow.tracking import MlflowClient

    from circle_core.training import load_checkpoint

    ws, results = trained
    assert [r["model"] for r in results] == MODELS
    for r in results:
        run_dir = ws / "runs" / "random" / r["model"]
        assert r["checkpoint"] == str(run_dir / "checkpoint.pt")
        history = json.loads((run_dir / "history.json").read_text())
        assert len(history) == 2 and all(math.isfinite(h["train_loss"]) for h in history)
        assert r["metrics"]["epochs"] == 2
        assert 0.0 <= r["metrics"]["test_success_rate"] <= 100.0
        loaded = load_checkpoint(r["checkpoint"])
        assert loaded.name == r["model"] and loaded.meta["epoch"] == 2
        assert loaded.config.transformer.d_model == 32  # the flow's config reached the worker
    client = MlflowClient(tracking_uri=f"sqlite:///{ws / 'mlflow.db'}")
    exp = client.get_experiment_by_name("circle-random")
    runs = client.search_runs([exp.experiment_id], "attributes.status = 'FINISHED'")
    assert sorted(r.info.run_name for r in runs) == sorted(MODELS)
    for run in runs:
        assert run.data.params["optim.epochs"] == "2"
        assert "test_success_rate" in run.data.metrics
        assert len(client.get_metric_history(run.info.run_id, "train_loss")) == 2


@pytest.mark.slow  # shares the module's flow run: four models trained through Dask
def test_evaluate_models_flow_fills_the_table_logs_it_and_registers_the_best(trained):
    from mlflow.tracking import MlflowClient

    from flows.evaluate_models import evaluate_models

    ws, results = trained
    rows = evaluate_models(str(ws), "random")
    assert [r["model"] for r in rows] == ["ground_truth", *MODELS]
    gt = rows[0]
    assert gt["success_rate"] == 100.0 and gt["dist_to_goal_cm"] < 1e-6   # synthetic goal = final wrist
    assert gt["mvpe_cm"] < 1e-6 and gt["mjpe_cm"] < 1e-6 and gt["root_trans_err_cm"] < 1e-6
    assert all(CONTRACT_KEYS <= set(r) and r["split"] == "random" for r in rows)
    assert len({r["n_sequences"] for r in rows}) == 1
    # the table of the flow is the table of each run's own evaluation (same checkpoints, same code)
    for r in rows[1:]:
        own = next(x for x in results if x["model"] == r["model"])["metrics"]
        assert r["success_rate"] == pytest.approx(own["test_success_rate"])
        assert r["mjpe_cm"] == pytest.approx(own["test_mjpe_cm"], rel=1e-5)
    table = (ws / "runs" / "random" / "metrics_table.md").read_text()
    assert "| Random | Ground truth |" in table and "Ours (PN2)" in table
    client = MlflowClient(tracking_uri=f"sqlite:///{ws / 'mlflow.db'}")
    exp = client.get_experiment_by_name("circle-random")
    ev = client.search_runs([exp.experiment_id], "attributes.run_name = 'evaluation'")
    assert len(ev) == 1 and ev[0].data.metrics["ground_truth.success_rate"] == 100.0
    version = client.get_model_version_by_alias("circle-reaching-random", "best")
    best = max(results, key=lambda r: (r["metrics"]["test_success_rate"], -r["metrics"]["test_dist_to_goal_cm"]))
    assert version.tags["model"] == best["model"]


@pytest.mark.slow  # shares the module's flow run: four models trained through Dask
def test_cli_evaluate_json_follows_the_contract_and_train_writes_a_checkpoint(trained, tmp_path, capsys):
    from flows.cli import main

    ws, _ = trained
    capsys.readouterr()
    assert main(["evaluate", "--workspace", str(ws), "--split", "random", "--format", "json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["model"] for r in rows] == ["ground_truth", *MODELS]
    assert all(CONTRACT_KEYS <= set(r) for r in rows) and rows[0]["success_rate"] == 100.0
    assert main(["evaluate", "--workspace", str(ws), "--split", "random"]) == 0
    out = capsys.readouterr().out
    assert "| Random | Ground truth | 100.00 |" in out and "NO-SCENE" in out

    cfg = tmp_path / "tiny.json"
    cfg.write_text(json.dumps(TINY))
    history = ws / "runs" / "task" / "no-scene" / "history.json"
    assert main(["train", "--workspace", str(ws), "--model", "no-scene", "--split", "task", "--epochs", "1",
                 "--config", str(cfg), "--no-track"]) == 0
    assert len(json.loads(history.read_text())) == 1
    assert "no-scene on the task split: 1 epochs" in capsys.readouterr().out


def test_cli_bad_input_exits_2_with_one_line(tmp_path, capsys):
    from flows.cli import main

    assert main(["train", "--workspace", str(tmp_path), "--model", "transformer", "--split", "random"]) == 2
    assert "--model" in capsys.readouterr().err
    assert main(["train", "--workspace", str(tmp_path), "--model", "bps", "--split", "random"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and str(tmp_path) in err and "dataset" in err
    bad = tmp_path / "bad.json"
    bad.write_text('{"optim": {"learning_rate": 1}}')
    (tmp_path / "raw").mkdir()
    assert main(["evaluate", "--workspace", str(tmp_path), "--split", "random", "--format", "json"]) == 2
    assert main(["train", "--workspace", str(tmp_path), "--model", "bps", "--split", "random",
                 "--dataset", str(tmp_path), "--config", str(bad)]) == 2
    assert "learning_rate" in capsys.readouterr().err
