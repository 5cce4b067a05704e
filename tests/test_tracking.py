"""infra/tracking.py: the MLflow adapter of the tracker protocol, against a temporary SQLite store."""

from __future__ import annotations

import math

import pytest

from circle_core.training.tracker import MemoryTracker, NullTracker, Tracker


@pytest.fixture()
def workspace(tmp_path, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    monkeypatch.setenv("MLFLOW_DISABLE_TELEMETRY", "true")
    return tmp_path / "ws"


def test_mlflow_runs_read_back_and_the_best_is_registered_with_an_alias(workspace, tmp_path):
    from mlflow.tracking import MlflowClient

    from infra.tracking import MlflowTracker, artifact_root, register_best_model, tracking_uri

    assert tracking_uri(workspace) == f"sqlite:///{workspace.resolve() / 'mlflow.db'}"
    assert artifact_root(workspace).endswith("/mlartifacts")
    ckpt = tmp_path / "checkpoint.pt"
    ckpt.write_bytes(b"weights")
    table = tmp_path / "metrics_table.md"
    table.write_text("| Test split | Model |\n")
    run_ids = {}
    for model, success in (("goal", 12.0), ("bps", 74.0), ("no-scene", 74.0)):
        with MlflowTracker.for_model("random", model, workspace, flush_every=3) as tracker:
            assert isinstance(tracker, Tracker)
            tracker.set_tags({"model": model, "split": "random"})
            # more than MLflow's 100 params per batch
            tracker.log_params({"optim.lr": 1e-4, "model": model,
                                **{f"data.k{i}": i for i in range(150)}})
            for epoch in range(1, 8):
                tracker.log_metrics({"train_loss": 1.0 / epoch, "val_loss": 2.0 / epoch}, step=epoch)
            tracker.log_metrics({"test_success_rate": success,
                                 "test_dist_to_goal_cm": 8.0 if model == "bps" else 9.0,
                                 "not_a_number": "skip me"})
            tracker.log_artifact(ckpt, "checkpoint")
            tracker.log_artifact(table, "evaluation")
            run_ids[model] = tracker.run_id
    client = MlflowClient(tracking_uri(workspace))
    run = client.get_run(run_ids["bps"])
    assert run.info.status == "FINISHED" and run.info.run_name == "bps"
    assert run.data.params["optim.lr"] == "0.0001" and run.data.params["data.k149"] == "149"
    assert len(run.data.params) == 152
    assert run.data.tags["model"] == "bps"
    assert run.data.metrics["test_success_rate"] == 74.0 and "not_a_number" not in run.data.metrics
    history = client.get_metric_history(run_ids["bps"], "train_loss")
    assert [(m.step, m.value) for m in sorted(history, key=lambda m: m.step)] == \
        [(e, 1.0 / e) for e in range(1, 8)]
    files = {f.path for f in client.list_artifacts(run_ids["bps"], "checkpoint")}
    assert files == {"checkpoint/checkpoint.pt"}
    assert (workspace / "mlartifacts").is_dir()
    exp = client.get_experiment_by_name("circle-random")
    assert exp is not None and len(client.search_runs([exp.experiment_id])) == 3

    best = register_best_model("random", workspace)
    # 74 % twice: the tie goes to the lower distance to goal
    assert best["model"] == "bps" and best["run_id"] == run_ids["bps"] and best["version"] == 1
    version = client.get_model_version_by_alias("circle-reaching-random", "best")
    assert version.run_id == run_ids["bps"] and version.source.endswith("/checkpoint")
    assert register_best_model("task", workspace) is None       # no experiment for that split

    # a failing run ends FAILED, and is not a candidate
    with pytest.raises(RuntimeError):
        with MlflowTracker.for_model("random", "pointnet2", workspace) as tracker:
            tracker.log_metrics({"test_success_rate": 99.0})
            raise RuntimeError("boom")
    failed = client.get_run(tracker.run_id)
    assert failed.info.status == "FAILED" and math.isclose(failed.data.metrics["test_success_rate"], 99.0)
    again = register_best_model("random", workspace)
    assert again["model"] == "bps" and again["version"] == 1      # unchanged best: no new version
    # a better finished run takes the alias, as a new version
    with MlflowTracker.for_model("random", "pointnet2", workspace) as tracker:
        tracker.log_metrics({"test_success_rate": 80.0, "test_dist_to_goal_cm": 7.0})
    newer = register_best_model("random", workspace)
    assert newer["model"] == "pointnet2" and newer["version"] == 2
    assert int(client.get_model_version_by_alias("circle-reaching-random", "best").version) == 2


def test_in_process_trackers_follow_the_protocol(tmp_path):
    for t in (NullTracker(), MemoryTracker()):
        assert isinstance(t, Tracker)
        t.log_params({"a": 1})
        t.log_metrics({"loss": 0.5}, step=1)
        t.log_artifact(tmp_path / "x.png")
        t.set_tags({"model": "bps"})
    m = MemoryTracker()
    m.log_metrics({"loss": 2.0}, step=1)
    m.log_metrics({"loss": 1.0, "lr": 1e-4}, step=2)
    assert m.history("loss") == [2.0, 1.0] and m.history("lr") == [1e-4]
