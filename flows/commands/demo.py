"""``circle demo``: the main job on the embedded default — studio sessions into the inbox, the
nightly flow once (process -> dataset -> short training of the four models -> evaluation), then the
results table and where to open the Prefect and MLflow UIs."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import typer

from flows.cli_app import WORKSPACE_HELP, app
from flows.demo import DEMO_SEED


@app.command("demo")
def demo(
    workspace: Optional[Path] = typer.Option(None, "--workspace", help=WORKSPACE_HELP),
    sessions: int = typer.Option(2, "--sessions", min=1, help="Studio sessions to capture."),
    sequences: int = typer.Option(4, "--sequences", min=1, help="Reaching sequences per session."),
    subjects: int = typer.Option(2, "--subjects", min=1),
    epochs: int = typer.Option(2, "--epochs", min=1, help="Training epochs per model (a smoke run)."),
    seed: int = typer.Option(DEMO_SEED, "--seed", help="Studio seed (the default puts 2 of the 8 "
                                                          "reaches in the random split's test part)."),
    services: bool = typer.Option(True, "--services/--no-services",
                                  help="Start (or reuse) the Prefect and MLflow servers so runs show in their UIs."),
    render: bool = typer.Option(False, "--render/--no-render",
                                help="Also render the egocentric RGB-D videos (several minutes more on 2 cores)."),
) -> None:
    """Run the pipeline end to end on the embedded default (synthetic studio) and print the results."""
    from circle_core.workspace import workspace_dir
    from flows.console import out as stdout, progress_bar
    from flows.demo import run_demo
    from flows.summaries import print_demo_summary

    ws = workspace_dir(workspace)
    stdout.rule("[bold]circle demo")
    stdout.print(f"workspace: {ws}")
    with progress_bar("studio") as progress:
        result = run_demo(ws, sessions=sessions, sequences=sequences, subjects=subjects, seed=seed,
                          epochs=epochs, services=services, progress=progress, render=render)
    print_demo_summary(result, stdout)
    stages = result.nightly.get("timings_s") or {}
    if stages:
        stdout.print("stage wall time: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in stages.items())
                     + "   load average %.1f / %.1f / %.1f" % os.getloadavg())
