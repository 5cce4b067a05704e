"""Local services: a Prefect server and an MLflow server on 127.0.0.1, plus Dask scheduler/workers.

Each service runs detached (its own process group) with its PID, log and URL under
``<workspace>/services/``: ``<name>.pid``, ``<name>.log``, ``<name>.json``. ``up`` waits for the
health endpoint; ``down`` stops by PID (SIGTERM to the group, SIGKILL after a grace period).
``infra.env.configure`` reads the JSON files so every later ``circle`` command talks to the running
servers without the user exporting anything.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import asdict, dataclass, field
from pathlib import Path

from circle_core.atomic import write_json
from circle_core.errors import CircleError

HOST = "127.0.0.1"  # never bind anything else
DEFAULT_PORTS = {"prefect": 4200, "mlflow": 5000, "dask-scheduler": 8786}


class ServiceError(CircleError):
    """A service failed to start or stop."""


@dataclass
class ServiceInfo:
    name: str
    pid: int
    port: int
    url: str
    cmd: list[str]
    log: str
    started_at: float = field(default_factory=time.time)


def services_dir(workspace: Path) -> Path:
    d = Path(workspace) / "services"
    d.mkdir(parents=True, exist_ok=True)
    return d


def _bin(name: str) -> str:
    """An executable of this venv (services must run the same environment as the CLI)."""
    cand = Path(sys.executable).parent / name
    return str(cand) if cand.exists() else name


def port_free(port: int, host: str = HOST) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port() -> int:
    """A free TCP port on 127.0.0.1 (for tests)."""
    with socket.socket() as s:
        s.bind((HOST, 0))
        return s.getsockname()[1]


def _spec(name: str, workspace: Path, port: int) -> tuple[list[str], dict, str, str]:
    """(command, extra env, base url, health url) of a service."""
    ws = Path(workspace)
    if name == "prefect":
        env = {"PREFECT_HOME": str(ws / "prefect"), "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
               "DO_NOT_TRACK": "true", "PREFECT_API_URL": ""}
        url = f"http://{HOST}:{port}/api"
        return ([_bin("prefect"), "server", "start", "--host", HOST, "--port", str(port),
                 "--analytics-off"], env, url, url + "/health")
    if name == "mlflow":
        # Without MLFLOW_SERVER_ENABLE_JOB_EXECUTION=false it forks 11 processes / 2.3 GB (STACK-NOTES).
        env = {"MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false", "MLFLOW_DISABLE_TELEMETRY": "true",
               "DO_NOT_TRACK": "true"}
        (ws / "mlartifacts").mkdir(parents=True, exist_ok=True)
        url = f"http://{HOST}:{port}"
        return ([_bin("mlflow"), "server", "--backend-store-uri", f"sqlite:///{ws / 'mlflow.db'}",
                 "--artifacts-destination", str(ws / "mlartifacts"), "--host", HOST, "--port",
                 str(port), "--workers", "1"], env, url, url + "/health")
    if name == "dask-scheduler":
        url = f"tcp://{HOST}:{port}"
        return ([_bin("dask"), "scheduler", "--host", HOST, "--port", str(port),
                 "--dashboard-address", f"{HOST}:0"], {}, url, "")
    raise ServiceError(f"unknown service {name!r} (known: {', '.join(DEFAULT_PORTS)})")


def read_info(workspace: Path, name: str) -> ServiceInfo | None:
    p = services_dir(workspace) / f"{name}.json"
    if not p.exists():
        return None
    try:
        return ServiceInfo(**json.loads(p.read_text()))
    except (ValueError, TypeError):
        return None


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie child of ours counts as dead
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[-1][0] != "Z"
    except OSError:
        return True


def healthy(name: str, info: ServiceInfo, timeout: float = 2.0) -> bool:
    if not pid_alive(info.pid):
        return False
    if name == "dask-scheduler":
        with socket.socket() as s:
            s.settimeout(timeout)
            return s.connect_ex((HOST, info.port)) == 0
    if name == _runner_name():
        health = info.url + "/health"  # the runner is healthy while the Prefect API it polls answers
    else:
        health = _spec(name, Path(info.log).parents[1], info.port)[3]
    try:
        with urllib.request.urlopen(health, timeout=timeout) as r:
            return r.status == 200
    except OSError:
        return False


def start(name: str, workspace: Path, port: int | None = None, wait_s: float = 90.0) -> ServiceInfo:
    """Start ``name`` (or return the running one) and wait until it is healthy."""
    workspace = Path(workspace).resolve()
    info = read_info(workspace, name)
    if info is not None and healthy(name, info):
        return info
    port = port or DEFAULT_PORTS[name]
    if not port_free(port):
        raise ServiceError(f"{name}: port {HOST}:{port} is in use by another process; "
                           f"choose another with --{name.split('-')[0]}-port")
    cmd, extra_env, url, _ = _spec(name, workspace, port)
    log = services_dir(workspace) / f"{name}.log"
    env = {**os.environ, **extra_env}
    env = {k: v for k, v in env.items() if v != ""}
    with open(log, "ab") as logf:
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=env, cwd=str(workspace), start_new_session=True)
    info = ServiceInfo(name=name, pid=proc.pid, port=port, url=url, cmd=cmd, log=str(log))
    write_json(services_dir(workspace) / f"{name}.json", asdict(info))
    (services_dir(workspace) / f"{name}.pid").write_text(f"{proc.pid}\n")
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise ServiceError(f"{name} exited with code {proc.returncode} while starting; see {log}")
        if healthy(name, info):
            return info
        time.sleep(0.5)
    stop(name, workspace)
    raise ServiceError(f"{name} did not become healthy within {wait_s:.0f} s; see {log}")


def stop(name: str, workspace: Path, grace_s: float = 15.0) -> bool:
    """Stop ``name`` by its recorded PID (its whole process group). True if something was stopped."""
    workspace = Path(workspace).resolve()
    info = read_info(workspace, name)
    stopped = False
    if info is not None and pid_alive(info.pid):
        for sig, wait in ((signal.SIGTERM, grace_s), (signal.SIGTERM, 5.0), (signal.SIGKILL, 5.0)):
            try:
                os.killpg(info.pid, sig)
            except ProcessLookupError:
                break
            deadline = time.monotonic() + wait
            while time.monotonic() < deadline and pid_alive(info.pid):
                time.sleep(0.2)
            if not pid_alive(info.pid):
                break
        try:  # reap if it was our child (tests)
            os.waitpid(info.pid, os.WNOHANG)
        except ChildProcessError:
            pass
        stopped = True
    for suffix in (".json", ".pid"):
        (services_dir(workspace) / f"{name}{suffix}").unlink(missing_ok=True)
    return stopped


def _runner_name() -> str:
    # infra.deploy imports this module: import its name lazily (no import cycle)
    from infra.deploy import RUNNER

    return RUNNER


def status(workspace: Path) -> dict[str, dict]:
    """{name: {"running": bool, "healthy": bool, "url", "pid", "log"}} for every known service, and
    the nightly deployment's runner (infra/deploy.py; its url is the Prefect API it serves on)."""
    out = {}
    for name in (*DEFAULT_PORTS, _runner_name()):
        info = read_info(workspace, name)
        if info is None:
            out[name] = {"running": False, "healthy": False}
            continue
        out[name] = {"running": pid_alive(info.pid), "healthy": healthy(name, info), "url": info.url,
                     "pid": info.pid, "log": info.log}
    return out
