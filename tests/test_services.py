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
    for name in ("prefect", "mlflow", "dask-scheduler", "nightly-runner"):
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


def test_status_lists_the_nightly_runner(ws, capsys):
    """The deployment's runner (infra/deploy.py) shows in ``status`` and ``circle services status``:
    running while its PID lives, healthy while the Prefect API it polls answers."""
    import subprocess
    import sys
    import threading
    from dataclasses import asdict
    from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

    from circle_core.atomic import write_json
    from flows.commands.services import status as status_cmd
    from infra.deploy import RUNNER

    assert services.status(ws)[RUNNER] == {"running": False, "healthy": False}

    class Health(BaseHTTPRequestHandler):  # stands in for the Prefect API's /api/health
        def do_GET(self):
            self.send_response(200 if self.path == "/api/health" else 404)
            self.end_headers()

        def log_message(self, *a):
            pass

    api = ThreadingHTTPServer(("127.0.0.1", 0), Health)
    threading.Thread(target=api.serve_forever, daemon=True).start()
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"], start_new_session=True)
    try:
        url = f"http://127.0.0.1:{api.server_address[1]}/api"
        log = services.services_dir(ws) / f"{RUNNER}.log"
        info = services.ServiceInfo(name=RUNNER, pid=proc.pid, port=api.server_address[1], url=url,
                                    cmd=["runner"], log=str(log))
        write_json(services.services_dir(ws) / f"{RUNNER}.json", asdict(info))
        st = services.status(ws)[RUNNER]
        assert st["running"] and st["healthy"] and st["pid"] == proc.pid and st["url"] == url
        status_cmd(workspace=ws)
        line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith(RUNNER))
        assert line.split()[1] == "healthy" and str(proc.pid) in line
        api.shutdown()
        api.server_close()
        st = services.status(ws)[RUNNER]
        assert st["running"] and not st["healthy"]
        assert services.stop(RUNNER, ws)
        assert services.status(ws)[RUNNER]["running"] is False
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
