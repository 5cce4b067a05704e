"""The nightly deployment: ``nightly`` on a cron schedule (default 02:00) on the real Prefect server.

A cron schedule never fires on Prefect's temporary server (STACK-NOTES), so ``register_nightly``
first starts (or reuses) the workspace's ``prefect server`` (infra/services.py), then launches a
detached runner process — ``python -m infra.deploy serve ...`` — that registers the deployment
``nightly-scheduled/nightly`` with its cron schedule and executes its runs (``prefect.serve``). The
runner's PID, log and URL sit under ``<ws>/services/nightly-runner.{pid,json,log}``; ``stop_nightly``
stops it by PID. Each scheduled run holds the workspace lock, so it queues behind a manual run.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from circle_core.atomic import write_json
from circle_core.errors import CircleError

RUNNER = "nightly-runner"
FLOW_NAME = "nightly-scheduled"
DEPLOYMENT_NAME = "nightly"
DEFAULT_CRON = "0 2 * * *"  # 02:00 every night, server time zone
REPO = Path(__file__).resolve().parents[1]


class DeployError(CircleError):
    """The deployment could not be registered or its runner did not start."""


@dataclass
class DeployInfo:
    deployment: str          # "<flow>/<deployment>" as `prefect deployment run` takes it
    deployment_id: str
    cron: str
    api_url: str
    runner_pid: int
    runner_log: str


def _check_cron(cron: str) -> None:
    from prefect.client.schemas.schedules import CronSchedule

    try:
        CronSchedule(cron=cron)
    except ValueError:
        raise DeployError(f"--cron {cron!r} is not a valid 5-field cron expression (e.g. '0 2 * * *')") from None


def _read_deployment(api_url: str, name: str) -> dict | None:
    """The deployment (JSON) named ``<flow>/<deployment>`` on the server at ``api_url``, or None.

    Plain HTTP on purpose: Prefect's client takes its URL from the active settings context, which
    in a process that already entered another context (a test harness, a flow) is not ``api_url``.
    """
    import json
    import urllib.error
    import urllib.parse
    import urllib.request

    flow, dep = name.split("/", 1)
    url = f"{api_url.rstrip('/')}/deployments/name/{urllib.parse.quote(flow)}/{urllib.parse.quote(dep)}"
    try:
        with urllib.request.urlopen(url, timeout=30) as r:
            return json.loads(r.read())
    except urllib.error.HTTPError as e:
        if e.code == 404:  # until the runner has registered it
            return None
        raise
    except (urllib.error.URLError, TimeoutError):  # server busy: try again
        return None


def _log_tail(log: Path, n: int = 2000) -> str:
    try:
        return log.read_text(errors="replace")[-n:]
    except OSError:
        return "(no log)"


def register_nightly(workspace: Path, cron: str = DEFAULT_CRON, inbox: str | None = None, epochs: int = 2,
                     dask_address: str | None = None, prefect_port: int | None = None, train: bool = True,
                     poll_s: float = 5.0, wait_s: float = 300.0) -> DeployInfo:
    """Start the Prefect server (or reuse it) and a runner serving the nightly deployment with ``cron``.

    Replaces a runner this workspace started earlier (so a new cron takes effect). Returns once the
    deployment and its schedule are on the server.
    """
    from infra import services

    _check_cron(cron)
    ws = Path(workspace).resolve()
    server = services.start("prefect", ws, port=prefect_port)
    services.stop(RUNNER, ws)
    cmd = [sys.executable, "-m", "infra.deploy", "serve", "--workspace", str(ws), "--cron", cron,
           "--epochs", str(epochs)]
    if inbox:
        cmd += ["--inbox", str(Path(inbox).resolve())]
    if dask_address:
        cmd += ["--dask-address", dask_address]
    if not train:
        cmd += ["--no-train"]
    log = services.services_dir(ws) / f"{RUNNER}.log"
    env = {**os.environ, "PREFECT_API_URL": server.url, "PREFECT_HOME": str(ws / "prefect"),
           "CIRCLE_HOME": str(ws), "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO),
                                                                                os.environ.get("PYTHONPATH")]))}
    env.setdefault("PREFECT_RUNNER_POLL_FREQUENCY", str(int(poll_s)))
    mlflow = services.read_info(ws, "mlflow")
    if mlflow is not None and services.pid_alive(mlflow.pid):
        env.setdefault("MLFLOW_TRACKING_URI", mlflow.url)
    with open(log, "ab") as logf:
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                env=env, cwd=str(REPO), start_new_session=True)
    info = services.ServiceInfo(name=RUNNER, pid=proc.pid, port=server.port, url=server.url, cmd=cmd,
                                log=str(log))
    write_json(services.services_dir(ws) / f"{RUNNER}.json", asdict(info))
    (services.services_dir(ws) / f"{RUNNER}.pid").write_text(f"{proc.pid}\n")
    name = f"{FLOW_NAME}/{DEPLOYMENT_NAME}"
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise DeployError(f"the nightly runner exited with code {proc.returncode}; see {log}:\n"
                              f"{_log_tail(log)}")
        dep = _read_deployment(server.url, name)
        if dep is not None and _has_cron(dep, cron):
            return DeployInfo(name, str(dep["id"]), cron, server.url, proc.pid, str(log))
        time.sleep(1.0)
    services.stop(RUNNER, ws)
    raise DeployError(f"the nightly deployment did not appear on {server.url} within {wait_s:.0f} s; see {log}:\n"
                      f"{_log_tail(log)}")


def _has_cron(dep: dict, cron: str) -> bool:
    return any((s.get("schedule") or {}).get("cron") == cron and s.get("active", True)
               for s in dep.get("schedules") or [])


def stop_nightly(workspace: Path) -> bool:
    """Stop the runner this workspace started (the deployment stays registered, unscheduled runs wait)."""
    from infra import services

    return services.stop(RUNNER, Path(workspace).resolve())


def serve_nightly(workspace: str, cron: str, inbox: str | None, epochs: int, dask_address: str | None,
                  train: bool = True) -> None:
    """Body of the runner process: register the deployment with its schedule and execute its runs."""
    from infra.env import configure

    configure(workspace)
    from prefect import serve

    from flows.nightly import nightly_locked

    params = {"workspace": str(workspace), "inbox": inbox, "epochs": epochs, "dask_address": dask_address,
              "train": train}
    dep = nightly_locked.to_deployment(name=DEPLOYMENT_NAME, cron=cron, parameters=params,
                                       description="Process the inbox, rebuild the dataset, retrain, "
                                                   "evaluate and register the best model.",
                                       tags=["circle", "nightly"])
    serve(dep, print_starting_message=True)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m infra.deploy")
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("serve", help="run the nightly deployment's runner in the foreground")
    s.add_argument("--workspace", required=True)
    s.add_argument("--cron", default=DEFAULT_CRON)
    s.add_argument("--inbox", default=None)
    s.add_argument("--epochs", type=int, default=2)
    s.add_argument("--dask-address", default=None)
    s.add_argument("--no-train", action="store_true", help="process and assemble only")
    a = p.parse_args(argv)
    serve_nightly(a.workspace, a.cron, a.inbox, a.epochs, a.dask_address, train=not a.no_train)
    return 0


if __name__ == "__main__":
    sys.exit(main())
