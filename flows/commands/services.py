"""``circle services up|down|status``: local Prefect and MLflow servers on 127.0.0.1."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from flows.cli_app import WORKSPACE_HELP, app

services_app = typer.Typer(help="Local Prefect and MLflow servers on 127.0.0.1 (PIDs and logs in "
                                "<workspace>/services).", no_args_is_help=True)
app.add_typer(services_app, name="services")
NAMES = ("prefect", "mlflow")


@services_app.command("up")
def up(
    workspace: Optional[Path] = typer.Option(None, "--workspace", help=WORKSPACE_HELP),
    prefect_port: int = typer.Option(4200, "--prefect-port"),
    mlflow_port: int = typer.Option(5000, "--mlflow-port"),
    only: Optional[list[str]] = typer.Option(None, "--only", help="prefect and/or mlflow"),
) -> None:
    """Start the servers (or reuse running ones) and wait until they answer their health checks."""
    from circle_core.workspace import workspace_dir
    from flows.console import out
    from infra import services

    ws = workspace_dir(workspace)
    ports = {"prefect": prefect_port, "mlflow": mlflow_port}
    for name in only or NAMES:
        with out.status(f"starting {name} …"):
            info = services.start(name, ws, port=ports[name])
        ui = info.url.removesuffix("/api")
        out.print(f"{name:8s} up   pid {info.pid:<7d} UI {ui}   log {info.log}")


@services_app.command("down")
def down(workspace: Optional[Path] = typer.Option(None, "--workspace", help=WORKSPACE_HELP)) -> None:
    """Stop the servers this workspace started (by PID)."""
    from circle_core.workspace import workspace_dir
    from flows.console import out
    from infra import services

    from infra.deploy import stop_nightly

    ws = workspace_dir(workspace)
    if stop_nightly(ws):  # the nightly runner first: it talks to the Prefect server
        out.print("nightly-runner stopped")
    for name in NAMES + ("dask-scheduler",):
        if services.stop(name, ws):
            out.print(f"{name:8s} stopped")


@services_app.command("status")
def status(workspace: Optional[Path] = typer.Option(None, "--workspace", help=WORKSPACE_HELP)) -> None:
    """Show which servers run, their URLs, PIDs and logs."""
    from circle_core.workspace import workspace_dir
    from flows.console import out
    from infra import services

    for name, st in services.status(workspace_dir(workspace)).items():
        if st["running"]:
            state = "healthy" if st["healthy"] else "starting/unhealthy"
            out.print(f"{name:15s} {state:18s} {st['url']}  pid {st['pid']}  log {st['log']}")
        else:
            out.print(f"{name:15s} down")
