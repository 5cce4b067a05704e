"""``circle demo``: the main job on the embedded default. It grows with every stage."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from flows.cli_app import WORKSPACE_HELP, app


@app.command("demo")
def demo(
    workspace: Optional[Path] = typer.Option(None, "--workspace", help=WORKSPACE_HELP),
    seed: int = typer.Option(0, "--seed"),
    sequences_per_task: int = typer.Option(2, "--sequences-per-task", min=1),
) -> None:
    """Run the pipeline end to end on the embedded default (synthetic studio) and print a summary."""
    import time

    from circle_core.prepare import PrepareConfig, prepare_plan, write_plan
    from circle_core.scenes import build_all_scenes
    from circle_core.workspace import workspace_dir
    from flows.console import out as stdout, progress_bar
    from flows.summaries import print_plan_summary

    ws = workspace_dir(workspace)
    t0 = time.perf_counter()
    stdout.rule("[bold]circle demo")
    stdout.print(f"workspace: {ws}")

    scenes_dir = ws / "scenes"
    with progress_bar("1/2 scenes") as progress:
        build_all_scenes(scenes_dir, seed=seed, progress=progress)

    plan_path = ws / "plans" / "demo-plan.json"
    with progress_bar("2/2 prepare") as progress:
        plan = prepare_plan(scenes_dir, PrepareConfig(sequences_per_task=sequences_per_task, seed=seed),
                            progress=progress)
    write_plan(plan, plan_path)
    print_plan_summary(plan, stdout)
    stdout.print(f"scenes: {scenes_dir}\nplan:   {plan_path}")
    stdout.print(f"demo finished in {time.perf_counter() - t0:.1f} s")
