"""regions.json: a scene's semantic labels, start regions, goal regions and task list.

This is the annotation the paper's Blender tool produces (Sec. 3.2): start regions on free floor,
goal regions near/in/under furniture, and tasks (one start region paired with one goal region).
The file sits beside ``scene.glb`` in ``<scenes>/<scene_id>/`` and is the only place object labels
live (the mesh carries object names; this file maps names to labels).

Format ``circle.regions/1`` (field order as written; all coordinates in the scene's world frame:
metres, Y up, -Z forward, floor at y = 0)::

    {
      "format": "circle.regions/1",
      "scene_id": "kitchen",
      "units": "m",                       # only "m" is accepted
      "up": "y",                          # only "y" is accepted
      "objects": [{"name": "counter_1", "label": "counter"}, ...],
      "start_regions": [
        {"id": "s0", "center": [x, y, z], "size": [sx, sz], "heading_deg": [lo, hi]}, ...],
      "goal_regions": [
        {"id": "g0", "center": [x, y, z], "size": [sx, sy, sz], "kind": "on_counter"}, ...],
      "tasks": [{"task_id": "kitchen.0", "start": "s0", "goal": "g0"}, ...]
    }

- ``objects``: optional; a mesh object not listed gets label ``"other"``; labels come from
  ``SEMANTIC_LABELS``; a listed name must exist in the mesh (checked by ``load_scene``).
- A start region is an axis-aligned rectangle on the floor: ``center`` (y = floor height), ``size``
  its extent along x and z (>= 0). ``heading_deg`` is the range the initial facing direction is
  sampled from: heading h faces ``(-sin h, 0, -cos h)``, i.e. 0 deg faces -Z and positive angles
  turn counter-clockwise seen from above (right-handed about +Y). Default ``[-180, 180]``.
- A goal region is an axis-aligned box (``size`` along x, y, z, each >= 0) from which wrist goal
  positions are sampled; ``kind`` is one of ``GOAL_KINDS``.
- Region ids are unique among start regions and among goal regions; task ids are unique; a task's
  ``start`` / ``goal`` must name existing regions. Numbers must be finite (no NaN / Infinity).

Malformed input raises ``SchemaError(path, "expected ..., got ...", where="field tasks[3].goal")``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from circle_core.atomic import write_json
from circle_core.errors import SchemaError

REGIONS_FORMAT = "circle.regions/1"

# Fixed semantic vocabulary; the integer id of a label is its index here and never changes
# (PointNet++ checkpoints trained on labelled scene points depend on it). Append only.
SEMANTIC_LABELS: tuple[str, ...] = (
    "other", "floor", "wall", "table", "chair", "shelf", "cabinet", "bed", "sofa", "toilet",
    "sink", "counter", "wardrobe", "washer", "dryer", "tv", "tv_stand", "bathtub", "nightstand",
    "desk", "fridge", "stove", "rack", "basket", "plant", "lamp", "bench", "speaker", "appliance",
)
LABEL_IDS: dict[str, int] = {name: i for i, name in enumerate(SEMANTIC_LABELS)}
STRUCTURE_LABELS = frozenset({"floor", "wall"})  # not furniture

# Where a goal sits relative to the furniture (used for reporting and per-kind statistics).
GOAL_KINDS: tuple[str, ...] = (
    "high_shelf", "low_shelf", "shelf", "under_table", "under_furniture", "on_table",
    "on_counter", "on_furniture", "inside_cabinet", "inside_wardrobe", "inside_container",
    "behind", "between", "floor", "other",
)

DEFAULT_HEADING_DEG = (-180.0, 180.0)


@dataclass(frozen=True)
class StartRegion:
    """A floor rectangle the actor starts in.

    center: (3,) metres, Y-up world (y = floor height); size: (sx, sz) metres along x and z;
    heading_deg: (lo, hi) degrees about +Y, 0 faces -Z.
    """

    id: str
    center: tuple[float, float, float]
    size: tuple[float, float]
    heading_deg: tuple[float, float] = DEFAULT_HEADING_DEG

    @property
    def lo(self) -> np.ndarray:
        """(3,) lowest corner, metres (y = floor height)."""
        c = np.asarray(self.center)
        return c - np.array([self.size[0] / 2, 0.0, self.size[1] / 2])

    @property
    def hi(self) -> np.ndarray:
        c = np.asarray(self.center)
        return c + np.array([self.size[0] / 2, 0.0, self.size[1] / 2])

    def to_json(self) -> dict:
        return {"id": self.id, "center": list(self.center), "size": list(self.size),
                "heading_deg": list(self.heading_deg)}


@dataclass(frozen=True)
class GoalRegion:
    """An axis-aligned box wrist goals are sampled from.

    center: (3,) metres, Y-up world; size: (sx, sy, sz) metres; kind: one of GOAL_KINDS.
    """

    id: str
    center: tuple[float, float, float]
    size: tuple[float, float, float]
    kind: str

    @property
    def lo(self) -> np.ndarray:
        """(3,) lowest corner, metres."""
        return np.asarray(self.center) - np.asarray(self.size) / 2

    @property
    def hi(self) -> np.ndarray:
        return np.asarray(self.center) + np.asarray(self.size) / 2

    def to_json(self) -> dict:
        return {"id": self.id, "center": list(self.center), "size": list(self.size),
                "kind": self.kind}


@dataclass(frozen=True)
class Task:
    """One start-region / goal-region pair (the paper's task)."""

    task_id: str
    start: str
    goal: str

    def to_json(self) -> dict:
        return {"task_id": self.task_id, "start": self.start, "goal": self.goal}


@dataclass
class Regions:
    """The parsed contents of one regions.json."""

    scene_id: str
    objects: dict[str, str] = field(default_factory=dict)  # object name -> semantic label
    start_regions: list[StartRegion] = field(default_factory=list)
    goal_regions: list[GoalRegion] = field(default_factory=list)
    tasks: list[Task] = field(default_factory=list)

    def start(self, region_id: str) -> StartRegion:
        for r in self.start_regions:
            if r.id == region_id:
                return r
        raise KeyError(region_id)

    def goal(self, region_id: str) -> GoalRegion:
        for r in self.goal_regions:
            if r.id == region_id:
                return r
        raise KeyError(region_id)

    def to_json(self) -> dict:
        return {
            "format": REGIONS_FORMAT,
            "scene_id": self.scene_id,
            "units": "m",
            "up": "y",
            "objects": [{"name": n, "label": l} for n, l in self.objects.items()],
            "start_regions": [r.to_json() for r in self.start_regions],
            "goal_regions": [r.to_json() for r in self.goal_regions],
            "tasks": [t.to_json() for t in self.tasks],
        }


def write_regions(path: str | Path, regions: Regions) -> Path:
    """Atomically write ``regions`` as regions.json (parsed back first, so a bad one never lands)."""
    obj = regions.to_json()
    parse_regions(obj, path)
    return write_json(path, obj)


def load_regions(path: str | Path) -> Regions:
    """Read and validate a regions.json (SchemaError naming the field on any problem)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SchemaError(path, "file not found (expected regions.json beside the scene mesh)")
    except (OSError, UnicodeDecodeError) as e:
        raise SchemaError(path, f"cannot read file: {e}")
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as e:
        raise SchemaError(path, f"not valid JSON: {e.msg}", where=f"line {e.lineno} column {e.colno}")
    return parse_regions(obj, path)


def parse_regions(obj: Any, path: str | Path | None = None) -> Regions:
    """Validate a decoded regions.json object and build ``Regions``."""
    r = _Reader(path)
    r.require_dict(obj, "")
    fmt = r.get(obj, "format", str, "")
    if fmt != REGIONS_FORMAT:
        r.fail("field format", f"expected {REGIONS_FORMAT!r}, got {fmt!r}")
    scene_id = r.get(obj, "scene_id", str, "")
    if not scene_id:
        r.fail("field scene_id", "expected a non-empty string, got ''")
    for key, allowed in (("units", "m"), ("up", "y")):
        if key in obj:
            val = r.get(obj, key, str, "")
            if val != allowed:
                r.fail(f"field {key}", f"expected {allowed!r} (metres, Y up), got {val!r}")

    objects: dict[str, str] = {}
    for i, o in enumerate(r.get_list(obj, "objects", "", required=False)):
        w = f"objects[{i}]"
        r.require_dict(o, w)
        name = r.get(o, "name", str, w)
        label = r.get(o, "label", str, w)
        if label not in LABEL_IDS:
            r.fail(f"field {w}.label", f"expected one of {', '.join(SEMANTIC_LABELS)}; got {label!r}")
        if name in objects:
            r.fail(f"field {w}.name", f"expected unique object names, got {name!r} twice")
        objects[name] = label

    starts: list[StartRegion] = []
    for i, s in enumerate(r.get_list(obj, "start_regions", "", nonempty=True)):
        w = f"start_regions[{i}]"
        r.require_dict(s, w)
        rid = r.get_id(s, "id", w)
        center = r.get_vec(s, "center", w, 3)
        size = r.get_vec(s, "size", w, 2, nonneg=True)
        heading = DEFAULT_HEADING_DEG
        if "heading_deg" in s:
            heading = r.get_vec(s, "heading_deg", w, 2)
            if heading[0] > heading[1]:
                r.fail(f"field {w}.heading_deg", f"expected [lo, hi] with lo <= hi, got {list(heading)}")
        if any(x.id == rid for x in starts):
            r.fail(f"field {w}.id", f"expected unique start region ids, got {rid!r} twice")
        starts.append(StartRegion(rid, center, size, heading))

    goals: list[GoalRegion] = []
    for i, g in enumerate(r.get_list(obj, "goal_regions", "", nonempty=True)):
        w = f"goal_regions[{i}]"
        r.require_dict(g, w)
        rid = r.get_id(g, "id", w)
        center = r.get_vec(g, "center", w, 3)
        size = r.get_vec(g, "size", w, 3, nonneg=True)
        kind = r.get(g, "kind", str, w)
        if kind not in GOAL_KINDS:
            r.fail(f"field {w}.kind", f"expected one of {', '.join(GOAL_KINDS)}; got {kind!r}")
        if any(x.id == rid for x in goals):
            r.fail(f"field {w}.id", f"expected unique goal region ids, got {rid!r} twice")
        goals.append(GoalRegion(rid, center, size, kind))

    start_ids = {s.id for s in starts}
    goal_ids = {g.id for g in goals}
    tasks: list[Task] = []
    seen: set[str] = set()
    for i, t in enumerate(r.get_list(obj, "tasks", "", nonempty=True)):
        w = f"tasks[{i}]"
        r.require_dict(t, w)
        tid = r.get_id(t, "task_id", w)
        start = r.get(t, "start", str, w)
        goal = r.get(t, "goal", str, w)
        if start not in start_ids:
            r.fail(f"field {w}.start", f"expected a start region id ({_few(start_ids)}), got {start!r}")
        if goal not in goal_ids:
            r.fail(f"field {w}.goal", f"expected a goal region id ({_few(goal_ids)}), got {goal!r}")
        if tid in seen:
            r.fail(f"field {w}.task_id", f"expected unique task ids, got {tid!r} twice")
        seen.add(tid)
        tasks.append(Task(tid, start, goal))
    return Regions(scene_id, objects, starts, goals, tasks)


def _few(ids: set[str], n: int = 6) -> str:
    s = sorted(ids)
    return ", ".join(s[:n]) + (", ..." if len(s) > n else "")


def _type_name(v: Any) -> str:
    if v is None:
        return "null"
    return {bool: "a boolean", int: "a number", float: "a number", str: "a string",
            list: "a list", dict: "an object"}.get(type(v), type(v).__name__)


class _Reader:
    """Field access that raises SchemaError naming the file and the field."""

    def __init__(self, path: str | Path | None):
        self.path = path

    def fail(self, where: str, message: str):
        raise SchemaError(self.path, message, where=where or None)

    def require_dict(self, v: Any, where: str) -> None:
        if not isinstance(v, dict):
            self.fail(f"field {where}" if where else "top level",
                      f"expected an object, got {_type_name(v)}")

    def _missing(self, obj: dict, key: str, where: str) -> str:
        full = f"{where}.{key}" if where else key
        if key not in obj:
            self.fail(f"field {full}", "missing (required field)")
        return full

    def get(self, obj: dict, key: str, typ: type, where: str) -> Any:
        full = self._missing(obj, key, where)
        v = obj[key]
        if not isinstance(v, typ) or isinstance(v, bool) and typ is not bool:
            self.fail(f"field {full}", f"expected {_type_name(typ())}, got {_type_name(v)} {v!r:.60}")
        return v

    def get_id(self, obj: dict, key: str, where: str) -> str:
        v = self.get(obj, key, str, where)
        if not v.strip():
            self.fail(f"field {where}.{key}", "expected a non-empty string, got ''")
        return v

    def get_list(self, obj: dict, key: str, where: str, required: bool = True,
                 nonempty: bool = False) -> list:
        if not required and key not in obj:
            return []
        v = self.get(obj, key, list, where)
        if nonempty and not v:
            self.fail(f"field {key}", "expected a non-empty list, got []")
        return v

    def get_vec(self, obj: dict, key: str, where: str, n: int, nonneg: bool = False) -> tuple:
        full = self._missing(obj, key, where)
        v = obj[key]
        ok = (isinstance(v, list) and len(v) == n
              and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in v))
        if not ok:
            self.fail(f"field {full}", f"expected a list of {n} numbers, got {v!r:.80}")
        if not all(math.isfinite(x) for x in v):
            self.fail(f"field {full}", f"expected {n} finite numbers, got {v!r:.80}")
        if nonneg and any(x < 0 for x in v):
            self.fail(f"field {full}", f"expected sizes >= 0, got {v!r:.80}")
        return tuple(float(x) for x in v)
