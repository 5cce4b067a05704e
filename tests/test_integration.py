"""Integration tests against real services on 127.0.0.1, each started and stopped (by PID) here.

A real ``prefect server`` (every flow run below reports to it), a ``dask scheduler`` + ``dask
worker``, an ``mlflow server``, the nightly deployment's runner, and ``circle`` subprocesses that
are ``kill -9``-ed halfway. Run with ``pytest -m integration tests/test_integration.py``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.integration
REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def _post(url: str, body: dict) -> object:
    req = urllib.request.Request(url, data=json.dumps(body).encode(), method="POST",
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read())


def _get(url: str) -> object:
    with urllib.request.urlopen(url, timeout=30) as r:
        return json.loads(r.read())


def _stop_group(proc: subprocess.Popen, sig=signal.SIGTERM, wait_s: float = 20.0) -> None:
    """Stop a process we started (its own session) and its children, by PID."""
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, sig)
            proc.wait(wait_s)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(10)


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("integration-ws")


@pytest.fixture(scope="module")
def raw_session(ws) -> Path:
    from circle_core.studio import StudioConfig, run_studio

    (path,) = run_studio(ws / "studio" / "raw", ws / "studio" / "scenes",
                         StudioConfig(sessions=1, sequences=2, seed=5))
    return path


@pytest.fixture(scope="module")
def prefect_server(ws):
    from infra import services

    # the test-wide settings switch the task-run recorder off (conftest); a real server records them
    saved = {k: os.environ.pop(k) for k in list(os.environ) if k.startswith("PREFECT_SERVER_SERVICES")}
    try:
        info = services.start("prefect", ws, port=services.free_port())
    finally:
        os.environ.update(saved)
    yield info
    services.stop("prefect", ws)
    assert not services.pid_alive(info.pid)


@pytest.fixture(scope="module")
def env(ws, prefect_server) -> dict:
    """Environment of every subprocess: the real Prefect server, this workspace, the repo on the path."""
    e = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_SERVER_SERVICES")}
    e.update(PREFECT_API_URL=prefect_server.url, PREFECT_HOME=str(ws / "prefect"), CIRCLE_HOME=str(ws),
             MLFLOW_TRACKING_URI=f"sqlite:///{ws / 'mlflow.db'}",
             PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    return e


@pytest.fixture(scope="module")
def dask_cluster(env, ws):
    """``dask scheduler`` + one ``dask worker`` with 2 single-thread processes, on 127.0.0.1."""
    from distributed import Client

    from infra.services import free_port

    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    logs = ws / "dask-logs"
    logs.mkdir(exist_ok=True)
    procs = []
    with open(logs / "scheduler.log", "ab") as lf:
        procs.append(subprocess.Popen([str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(port),
                                       "--dashboard-address", "127.0.0.1:0"], stdout=lf, stderr=subprocess.STDOUT,
                                      env=env, start_new_session=True))
    with open(logs / "worker.log", "ab") as lf:
        procs.append(subprocess.Popen([str(BIN / "dask"), "worker", address, "--nworkers", "2", "--nthreads", "1",
                                       "--host", "127.0.0.1", "--no-dashboard", "--memory-limit", "4GiB"],
                                      stdout=lf, stderr=subprocess.STDOUT, env=env, cwd=str(REPO),
                                      start_new_session=True))
    try:
        with Client(address, timeout="60s") as c:
            c.wait_for_workers(2, timeout=90)
        yield address
    finally:
        for p in reversed(procs):
            _stop_group(p)


def _flow_runs(api: str, flow_name: str) -> list[dict]:
    return _post(f"{api}/flow_runs/filter", {"flows": {"name": {"any_": [flow_name]}}})


def _circle(args: list[str], env: dict, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(BIN / "circle"), *args], env=env, capture_output=True, text=True, timeout=400, **kw)


def test_failing_clip_task_fails_its_flow(env, dask_cluster, prefect_server, tmp_path):
    script = tmp_path / "failing_flow.py"
    script.write_text(
        "import sys\n"
        "from prefect import flow, task\n"
        "from prefect.cache_policies import NO_CACHE\n"
        "from tasks.process import _map\n"
        "def boom(clip):\n"
        "    if clip == 'c1':\n"
        "        raise RuntimeError('clip task exploded')\n"
        "    return clip\n"
        "@task(name='fan-out', cache_policy=NO_CACHE)\n"
        "def fan(address):\n"
        "    return _map(address, boom, ['c0', 'c1', 'c2'], label='boom')\n"
        "@flow(name='failing-flow')\n"
        "def failing(address):\n"
        "    return fan(address)\n"
        "if __name__ == '__main__':\n"
        "    print('STATE', failing(sys.argv[1], return_state=True).type.value)\n")
    r = subprocess.run([sys.executable, str(script), dask_cluster], env=env, capture_output=True, text=True,
                       timeout=180, cwd=str(REPO))
    assert "STATE FAILED" in r.stdout, r.stdout[-2000:] + r.stderr[-3000:]
    (run,) = _flow_runs(prefect_server.url, "failing-flow")
    assert run["state_type"] == "FAILED"
    tasks: list = []
    deadline = time.monotonic() + 20  # task runs reach the server as events, a moment later
    while time.monotonic() < deadline and not any(t["state_type"] == "FAILED" for t in tasks):
        tasks = _post(f"{prefect_server.url}/task_runs/filter", {"flow_runs": {"id": {"any_": [run["id"]]}}})
        time.sleep(0.5)
    assert tasks and all(t["state_type"] in ("FAILED", "COMPLETED") for t in tasks)  # nothing left running
    assert any(t["state_type"] == "FAILED" for t in tasks)


def _wait_for(pred, timeout_s: float, what: str, proc: subprocess.Popen | None = None) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"process exited ({proc.returncode}) before {what}")
        time.sleep(0.2)
    pytest.fail(f"timed out waiting for {what}")


def _check_outputs_whole(root: Path) -> None:
    """No temp files left behind; every .npz and .json under ``root`` reads back."""
    leftovers = [p for p in root.rglob(".*") if p.is_file() and p.name not in (".gitignore",)]
    assert leftovers == [], leftovers
    for p in root.rglob("*.npz"):
        with np.load(p, allow_pickle=False) as z:
            for k in z.files:
                z[k]
    for p in root.rglob("*.json"):
        json.loads(p.read_text())


def test_process_on_dask_killed_halfway_then_nightly_completes(raw_session, env, prefect_server, tmp_path,
                                                               dask_cluster):
    """``circle process --dask-address`` is kill -9-ed halfway; ``circle nightly`` (same cluster) finishes it."""
    from distributed import Client

    from circle_core.dataset import read_manifest

    ws2 = tmp_path / "ws"
    inbox = ws2 / "inbox"
    shutil.copytree(raw_session, inbox / raw_session.name, ignore=shutil.ignore_patterns("truth"))
    e = {**env, "CIRCLE_HOME": str(ws2)}
    out = ws2 / "processed" / raw_session.name
    args = [str(BIN / "circle"), "nightly", "--workspace", str(ws2), "--no-train", "--dask-address", dask_cluster]
    first = [str(BIN / "circle"), "process", str(inbox / raw_session.name), "--workspace", str(ws2),
             "--dask-address", dask_cluster]
    log = tmp_path / "killed.log"
    with open(log, "wb") as lf:
        proc = subprocess.Popen(first, env=e, stdout=lf, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        # halfway: the subject fit is done, the per-clip fits are not all done
        _wait_for(lambda: (out / "subject.json").exists(), 240, "the subject fit", proc)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        _stop_group(proc, signal.SIGKILL)
    assert proc.returncode == -signal.SIGKILL
    clips = [p for p in out.iterdir() if p.is_dir()]
    assert not all((c / "qa.json").exists() for c in clips), "the run finished before it was killed"
    time.sleep(3)  # let the cluster drop the dead client's tasks
    r = subprocess.run(args, env=e, capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
    assert all((c / "qa.json").exists() and (c / "body.npz").exists() for c in clips)
    _check_outputs_whole(ws2 / "processed")
    _check_outputs_whole(ws2 / "dataset")
    with Client(dask_cluster) as c:  # the clip tasks ran on the external cluster's workers
        prefixes = c.run_on_scheduler(lambda dask_scheduler: sorted(dask_scheduler.task_prefixes))
    assert {"sync", "fit", "qa"} <= set(prefixes)
    states = [x["state_type"] for x in _flow_runs(prefect_server.url, "process_session")]
    assert states.count("COMPLETED") == 1 and len(states) == 2  # the killed run and the rerun
    assert [x["state_type"] for x in _flow_runs(prefect_server.url, "nightly")] == ["COMPLETED"]
    rows = read_manifest(ws2 / "dataset")
    keys = [(x["session_id"], x["clip_id"]) for x in rows]
    assert len(keys) == len(set(keys)) == len(clips)
    # and once more: nothing to do, nothing changes
    before = (ws2 / "dataset" / "manifest.parquet").read_bytes()
    r = subprocess.run(args, env=e, capture_output=True, text=True, timeout=400)
    assert r.returncode == 0 and "nothing new or changed" in r.stdout, r.stdout[-2000:]
    assert "added 0, updated 0" in r.stdout
    assert (ws2 / "dataset" / "manifest.parquet").read_bytes() == before


def test_second_nightly_exits_while_the_first_holds_the_lock(env, tmp_path):
    from circle_core.locking import workspace_lock

    ws3 = tmp_path / "ws"
    with workspace_lock(ws3, "pipeline"):
        r = _circle(["nightly", "--workspace", str(ws3), "--no-train"], {**env, "CIRCLE_HOME": str(ws3)})
    assert r.returncode == 3
    assert "another circle run holds" in r.stderr and "--wait" in r.stderr


def test_mlflow_server_lists_runs_and_metrics(ws, env, tmp_path):
    from circle_core.training.synthetic import write_synthetic_studio
    from infra import services

    info = services.start("mlflow", ws, port=services.free_port())
    try:
        raw = write_synthetic_studio(tmp_path / "train", clips_per_scene=4)
        r = _circle(["train", "--workspace", str(ws), "--model", "no-scene", "--split", "random", "--epochs", "1",
                     "--dataset", str(raw), "--device", "cpu"], {**env, "MLFLOW_TRACKING_URI": info.url})
        assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-4000:]
        exps = _post(f"{info.url}/api/2.0/mlflow/experiments/search", {"max_results": 100})["experiments"]
        ids = [x["experiment_id"] for x in exps]
        runs = _post(f"{info.url}/api/2.0/mlflow/runs/search", {"experiment_ids": ids}).get("runs", [])
        assert runs, "no runs on the server"
        metrics = {m["key"] for run in runs for m in run["data"].get("metrics", [])}
        assert metrics, "runs carry no metrics"
        assert all(run["info"]["status"] == "FINISHED" for run in runs)
    finally:
        services.stop("mlflow", ws)
    assert not services.pid_alive(info.pid)


def test_deployment_cron_registered_and_triggered_run_completes(ws, env, prefect_server, tmp_path, monkeypatch):
    from infra import deploy

    for k in ("PREFECT_API_URL", "PREFECT_HOME", "MLFLOW_TRACKING_URI", "PYTHONPATH"):
        monkeypatch.setenv(k, env[k])
    empty_inbox = tmp_path / "inbox"
    empty_inbox.mkdir()
    info = deploy.register_nightly(ws, cron="0 2 * * *", inbox=str(empty_inbox), train=False, poll_s=2)
    try:
        assert info.api_url == prefect_server.url  # the real server, not a temporary one
        dep = _post(f"{info.api_url}/deployments/filter", {"deployments": {"id": {"any_": [info.deployment_id]}}})
        (dep,) = dep
        crons = [s["schedule"].get("cron") for s in dep["schedules"] if s.get("active", True)]
        assert crons == ["0 2 * * *"]
        run = _post(f"{info.api_url}/deployments/{info.deployment_id}/create_flow_run", {})
        deadline = time.monotonic() + 180
        state = None
        while time.monotonic() < deadline:
            state = _get(f"{info.api_url}/flow_runs/{run['id']}")["state_type"]
            if state in ("COMPLETED", "FAILED", "CRASHED", "CANCELLED"):
                break
            time.sleep(1)
        assert state == "COMPLETED", Path(info.runner_log).read_text()[-4000:]
        assert (ws / "nightly").is_dir() or (ws / "dataset").is_dir()
    finally:
        assert deploy.stop_nightly(ws)
