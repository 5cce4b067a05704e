"""``circle scenes build`` and ``circle prepare`` (paper 3.2)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from flows.cli_app import app, scenes_app


@scenes_app.command("build")
def scenes_build(
    out: Path = typer.Option(..., "--out", help="Folder to write <scene_id>/scene.glb + regions.json into."),
    seed: int = typer.Option(0, "--seed", help="Seed for the small placement variations."),
    only: Optional[list[str]] = typer.Option(None, "--scene", help="Build only these scene ids (repeatable)."),
) -> None:
    """Build the nine furnished scenes of the paper."""
    from circle_core.scenes import build_all_scenes
    from flows.console import out as stdout, progress_bar

    with progress_bar("scenes") as progress:
        paths = build_all_scenes(out, seed=seed, scene_ids=only, progress=progress)
    stdout.print(f"wrote {len(paths)} scenes to {out}")


@app.command("prepare")
def prepare(
    scenes: Path = typer.Option(..., "--scenes", help="Folder of scenes (from `circle scenes build`)."),
    out: Path = typer.Option(..., "--out", help="Plan file to write (plan.json)."),
    sequences_per_task: int = typer.Option(4, "--sequences-per-task", min=1,
                                           help="Concrete start/goal pairs sampled per task."),
    seed: int = typer.Option(0, "--seed"),
) -> None:
    """Sample, filter and sort the sequences of a capture session into a plan (paper 3.2)."""
    from circle_core.prepare import PrepareConfig, prepare_plan, write_plan
    from flows.console import out as stdout, progress_bar
    from flows.summaries import print_plan_summary

    config = PrepareConfig(sequences_per_task=sequences_per_task, seed=seed)
    with progress_bar("prepare") as progress:
        plan = prepare_plan(scenes, config, progress=progress)
    write_plan(plan, out)
    print_plan_summary(plan, stdout)
    stdout.print(f"plan written to {out}")
