"""``circle nightly`` (one run of the nightly flow, now) and ``circle deploy`` (schedule it on the server)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from flows.cli_app import WORKSPACE_HELP, app
from flows.commands.process import DASK_HELP


def print_nightly_summary(result: dict, console) -> None:
    from flows.commands.dataset import print_dataset_summary
    from flows.commands.process import print_session_table

    if result["processed"]:
        print_session_table(result["processed"], console, title="sessions processed tonight")
    else:
        console.print(f"inbox {result['inbox']}: nothing new or changed")
    print_dataset_summary(result["dataset"], console)
    tr = result["training"]
    console.print(f"training: {tr['status']}" + (f" ({tr['reason']})" if tr.get("reason") else ""))


@app.command("nightly")
def nightly_cmd(
    workspace: Optional[Path] = typer.Option(None, "--workspace", help=WORKSPACE_HELP),
    inbox: Optional[Path] = typer.Option(None, "--inbox", help="Folder of raw sessions (default <workspace>/inbox)."),
    wait: bool = typer.Option(False, "--wait", help="Queue behind a running pipeline instead of exiting (code 3)."),
    dask_address: Optional[str] = typer.Option(None, "--dask-address", help=DASK_HELP),
    epochs: int = typer.Option(2, "--epochs", min=1, help="Training epochs per model (short by default)."),
    train: bool = typer.Option(True, "--train/--no-train", help="Retrain and evaluate when the dataset changed."),
) -> None:
    """Process new or changed inbox sessions, rebuild the dataset, retrain, evaluate, register the best."""
    from infra.env import configure

    ws = configure(workspace)
    from circle_core.locking import workspace_lock
    from flows.console import out as stdout
    from flows.nightly import nightly

    with workspace_lock(ws, "pipeline", wait_s=float("inf") if wait else 0.0):
        result = nightly(str(ws), inbox=str(inbox.resolve()) if inbox else None, dask_address=dask_address,
                         epochs=epochs, train=train)
    print_nightly_summary(result, stdout)


@app.command("deploy")
def deploy_cmd(
    workspace: Optional[Path] = typer.Option(None, "--workspace", help=WORKSPACE_HELP),
    cron: str = typer.Option("0 2 * * *", "--cron", help="When the nightly run fires (server time zone)."),
    inbox: Optional[Path] = typer.Option(None, "--inbox", help="Folder of raw sessions (default <workspace>/inbox)."),
    epochs: int = typer.Option(2, "--epochs", min=1),
    dask_address: Optional[str] = typer.Option(None, "--dask-address", help=DASK_HELP),
    prefect_port: int = typer.Option(4200, "--prefect-port"),
    stop: bool = typer.Option(False, "--stop", help="Stop this workspace's nightly runner instead."),
) -> None:
    """Register the nightly deployment with a cron schedule on the workspace's Prefect server."""
    from circle_core.workspace import workspace_dir
    from flows.console import out as stdout
    from infra import deploy

    ws = workspace_dir(workspace)
    if stop:
        stdout.print("nightly runner " + ("stopped" if deploy.stop_nightly(ws) else "was not running"))
        return
    with stdout.status("starting the Prefect server and the nightly runner …"):
        info = deploy.register_nightly(ws, cron=cron, inbox=str(inbox) if inbox else None, epochs=epochs,
                                       dask_address=dask_address, prefect_port=prefect_port)
    ui = info.api_url.removesuffix("/api")
    stdout.print(f"deployment {info.deployment} ({info.deployment_id}) scheduled '{info.cron}'\n"
                 f"runner pid {info.runner_pid}, log {info.runner_log}\n"
                 f"Prefect UI {ui}/deployments   run now: PREFECT_API_URL={info.api_url} "
                 f"prefect deployment run '{info.deployment}'")
