"""Integration: real Prefect and MLflow servers on 127.0.0.1, started and stopped by the test."""

from __future__ import annotations

import json
import urllib.request

import pytest

from infra import services

pytestmark = pytest.mark.integration


@pytest.fixture()
def ws(tmp_path):
    yield tmp_path
    for name in ("prefect", "mlflow", "dask-scheduler"):
        services.stop(name, tmp_path)


def test_mlflow_server_up_status_down(ws):
    info = services.start("mlflow", ws, port=services.free_port())
    assert info.url.startswith("http://127.0.0.1:")
    with urllib.request.urlopen(info.url + "/api/2.0/mlflow/experiments/search?max_results=10",
                                timeout=10) as r:
        body = json.loads(r.read())
    assert any(e["name"] == "Default" for e in body["experiments"])
    st = services.status(ws)["mlflow"]
    assert st["running"] and st["healthy"] and st["pid"] == info.pid
    # a second `up` reuses the running server instead of starting another
    assert services.start("mlflow", ws).pid == info.pid
    assert services.stop("mlflow", ws)
    assert not services.pid_alive(info.pid)
    assert services.status(ws)["mlflow"]["running"] is False


def test_port_in_use_is_a_clear_error(ws):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(services.ServiceError, match="in use"):
            services.start("mlflow", ws, port=port)
