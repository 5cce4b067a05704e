"""Flow ``prepare_session`` (paper 3.2): scenes -> sampled, filtered, sorted plan."""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from tasks.prepare import build_scenes, prepare_plan


@flow(name="prepare_session")
def prepare_session(scenes_dir: str, plan_path: str, sequences_per_task: int = 2, seed: int = 0,
                    build: bool = True) -> str:
    """Build the scenes (unless ``build`` is False and they exist), then write the plan."""
    if build or not any(Path(scenes_dir).glob("*/regions.json")):
        scenes_dir = build_scenes(scenes_dir, seed)
    return prepare_plan(scenes_dir, plan_path, sequences_per_task, seed)
