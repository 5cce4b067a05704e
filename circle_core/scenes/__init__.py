"""Scenes: the nine built-in furnished rooms, their regions, storage and floor navigation.

- ``catalog``: ``build_scene`` / ``build_all_scenes`` for the paper's nine scenes.
- ``regions``: the regions.json schema (labels, start/goal regions, tasks) and its validation.
- ``scene``: the ``Scene`` dataclass, ``load_scene`` / ``save_scene`` (GLB + regions.json),
  inside tests and labelled point sampling.
- ``navigation``: the floor occupancy grid and shortest collision-free floor paths.
"""

from circle_core.scenes.catalog import SCENE_IDS, build_all_scenes, build_scene
from circle_core.scenes.navigation import (GridConfig, OccupancyGrid, build_occupancy_grid,
                                           nearest_free, occupancy_grid, shortest_path)
from circle_core.scenes.regions import (GOAL_KINDS, LABEL_IDS, SEMANTIC_LABELS, GoalRegion,
                                        Regions, StartRegion, Task, load_regions, parse_regions,
                                        write_regions)
from circle_core.scenes.scene import (Scene, SceneObject, load_scene, sample_labelled_points,
                                      save_scene)

__all__ = [
    "SCENE_IDS", "build_all_scenes", "build_scene",
    "GridConfig", "OccupancyGrid", "build_occupancy_grid", "nearest_free", "occupancy_grid",
    "shortest_path",
    "GOAL_KINDS", "LABEL_IDS", "SEMANTIC_LABELS", "GoalRegion", "Regions", "StartRegion", "Task",
    "load_regions", "parse_regions", "write_regions",
    "Scene", "SceneObject", "load_scene", "sample_labelled_points", "save_scene",
]
