"""Tasks of the preparation stage: build scenes, write a plan. Paths in, paths out."""

from __future__ import annotations

from pathlib import Path

from prefect import task
from prefect.cache_policies import NO_CACHE


@task(name="build-scenes", cache_policy=NO_CACHE)
def build_scenes(out_dir: str, seed: int = 0) -> str:
    """Build the nine scenes into ``out_dir``; returns ``out_dir``."""
    from circle_core.scenes import build_all_scenes

    build_all_scenes(out_dir, seed=seed)
    return str(Path(out_dir))


@task(name="prepare-plan", cache_policy=NO_CACHE)
def prepare_plan(scenes_dir: str, out_path: str, sequences_per_task: int = 2, seed: int = 0) -> str:
    """Sample, filter and sort sequences over ``scenes_dir``; writes plan.json at ``out_path``."""
    from circle_core.prepare import PrepareConfig, prepare_plan as _prepare, write_plan

    plan = _prepare(scenes_dir, PrepareConfig(sequences_per_task=sequences_per_task, seed=seed))
    write_plan(plan, out_path)
    return str(Path(out_path))
