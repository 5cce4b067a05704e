"""Preparation (paper Sec. 3.2): sample concrete sequences from each scene's tasks, reject
unreachable goals, and order the sequences to minimise transition overhead.

A sequence spec is one clip to capture: a start on the floor (with an initial heading), a wrist
goal and the hand to reach with. For every task (start region x goal region) we draw
``sequences_per_task`` of them, in rounds over all tasks (so a session cut short still covers every
task evenly; this round-robin order is the "unsorted" order). A goal is rejected when

- it is inside an object's volume (``Scene.contains``: watertight ray parity, winding number for
  open user meshes) -> ``inside_geometry``; or closer than ``min_clearance_m`` to a surface (the
  wrist centre sits half a hand's thickness off whatever it touches) -> ``too_close_to_geometry``;
- no posture of the reach model reaches it from navigable floor -> ``too_high`` /
  ``below_floor`` / ``too_far_from_floor``; or the floor it is reached from is not connected to
  the sampled start -> ``no_path``.

The reach model is explicit and simple: a body stands (or crouches, or kneels) centred on a
navigable floor cell (``navigation.OccupancyGrid``: free floor eroded by the body radius). In a
posture, the shoulder can be anywhere on a vertical segment (``shoulder_height_m`` range: upright
to bent), shifted horizontally towards the goal by up to ``forward_lean_m`` (trunk lean); the
wrist reaches anything within ``arm_length_m`` of that segment. No line-of-sight test.

Sorting groups sequences by scene (one scene load each), then by task (one marker change each),
ordering tasks and the sequences inside them nearest-neighbour from the previous goal to the next
start. Overhead uses named costs (``TransitionCosts``) and is reported for both orders.

plan.json (``circle.plan/1``)::

    {"format": "circle.plan/1", "seed": 0, "config": {...PrepareConfig...},
     "sequences": [{"sequence_id": "kitchen.3.1", "task_id": "kitchen.3", "scene": "kitchen",
                    "start": [x, 0, z], "start_heading_deg": h, "goal": [x, y, z],
                    "hand": "right", "goal_kind": "high_shelf", "posture": "standing"}, ...],
     "summary": {"sequences", "tasks", "scenes", "per_scene", "hands", "rejected", "unfilled",
                 "overhead": {"sorted": {...}, "unsorted": {...}}}}

Headings are degrees about +Y, 0 facing -Z (see ``scenes.regions``). Coordinates: metres, Y up.
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from circle_core.atomic import write_json
from circle_core.errors import ConfigError, SceneError, SchemaError
from circle_core.progress import ProgressFn, report
from circle_core.scenes.navigation import GridConfig, OccupancyGrid, occupancy_grid
from circle_core.scenes.scene import REGIONS_NAME, Scene, load_scene

PLAN_FORMAT = "circle.plan/1"
HANDS = ("right", "left")


# ---------------------------------------------------------------------------------------------
# configuration


@dataclass(frozen=True)
class Posture:
    """One way of reaching: the shoulder's possible heights and how far the trunk can lean.

    Heights in metres above the floor; anthropometry for a ~1.75 m adult (Drillis & Contini
    segment ratios: shoulder height 0.818 H, knee height 0.285 H).
    """

    name: str
    shoulder_height_m: tuple[float, float]  # (lowest: bent over, highest: upright/on tiptoe)
    forward_lean_m: float  # horizontal shoulder shift towards the goal


STANDING = Posture("standing", (1.0, 1.47), 0.3)  # 0.818 H = 1.43 m, +4 cm on tiptoe; hip bend
CROUCHING = Posture("crouching", (0.55, 0.95), 0.2)  # squat; shoulders ~0.5 m lower
KNEELING = Posture("kneeling", (0.35, 0.95), 0.4)  # upright kneel 1.43 - 0.285 H; leaning on a hand


@dataclass(frozen=True)
class ReachModel:
    """Who reaches, and from where. All lengths metres.

    A goal g is reachable in posture P from a navigable cell centre c when
    ``hypot(max(0, |g_xz - c| - P.forward_lean_m), dist(g_y, P.shoulder_height_m)) <= arm_length_m``
    (dist to the interval; 0 inside it).
    """

    arm_length_m: float = 0.58  # shoulder to wrist: (0.186 + 0.146) H, H = 1.75 m
    body_radius_m: float = 0.25  # half shoulder breadth (0.259 H / 2 = 0.23) + margin
    postures: tuple[Posture, ...] = (STANDING, CROUCHING, KNEELING)
    min_clearance_m: float = 0.03  # wrist centre to any surface: about half a hand's thickness
    grid_resolution_m: float = 0.05  # navigation grid cell
    min_obstacle_height_m: float = 0.05  # lower things (rugs) are stepped over
    max_obstacle_height_m: float = 1.8  # higher things clear the head

    @property
    def max_floor_distance_m(self) -> float:
        """Farthest horizontal distance from navigable floor at which any goal is reachable."""
        return self.arm_length_m + max(p.forward_lean_m for p in self.postures)

    @property
    def max_height_m(self) -> float:
        return self.arm_length_m + max(p.shoulder_height_m[1] for p in self.postures)

    def grid_config(self) -> GridConfig:
        return GridConfig(resolution_m=self.grid_resolution_m, body_radius_m=self.body_radius_m,
                          min_obstacle_height_m=self.min_obstacle_height_m,
                          max_obstacle_height_m=self.max_obstacle_height_m)


@dataclass(frozen=True)
class TransitionCosts:
    """Seconds of session time lost between sequences (the paper sorts to minimise these)."""

    scene_reset_s: float = 60.0  # reset the VR app into another scene and import its assets
    task_change_s: float = 5.0  # import/move the start and goal markers of another task
    per_sequence_s: float = 1.0  # show the next goal, confirm ready
    walk_speed_mps: float = 1.0  # walk from the last goal to the next start within a scene


@dataclass(frozen=True)
class PrepareConfig:
    """Preparation settings (logged whole into plan.json)."""

    sequences_per_task: int = 4  # CIRCLE: ~3,000 reaching clips / 128 tasks / 5 subjects ~ 4.7
    seed: int = 0
    hands: tuple[str, ...] = HANDS  # the paper captures right- and left-hand reaches
    hand_weights: tuple[float, ...] = (1.0, 1.0)  # ratio between ``hands`` (per task, exact)
    reach: ReachModel = field(default_factory=ReachModel)
    costs: TransitionCosts = field(default_factory=TransitionCosts)
    max_tries: int = 100  # start+goal draws per sequence before the task is reported unfilled
    scene_ids: tuple[str, ...] | None = None  # subset of the scenes folder (default: all)

    def __post_init__(self):
        if not isinstance(self.sequences_per_task, int) or self.sequences_per_task < 1:
            raise ConfigError(None, f"sequences_per_task must be an integer >= 1, got "
                                    f"{self.sequences_per_task!r}", where="sequences_per_task")
        if not self.hands or any(h not in HANDS for h in self.hands):
            raise ConfigError(None, f"hands must be a non-empty subset of {HANDS}, got "
                                    f"{self.hands!r}", where="hands")
        if len(self.hand_weights) != len(self.hands) or any(
                not (w >= 0 and math.isfinite(w)) for w in self.hand_weights) \
                or sum(self.hand_weights) <= 0:
            raise ConfigError(None, f"hand_weights must be {len(self.hands)} finite weights >= 0 "
                                    f"with a positive sum, got {self.hand_weights!r}",
                              where="hand_weights")
        if self.max_tries < 1:
            raise ConfigError(None, f"max_tries must be >= 1, got {self.max_tries}", where="max_tries")

    def to_json(self) -> dict:
        d = asdict(self)
        d["scene_ids"] = None if self.scene_ids is None else list(self.scene_ids)
        return d

    @classmethod
    def from_json(cls, obj: Any, path: str | Path | None = None) -> "PrepareConfig":
        """Rebuild from ``to_json`` output (SchemaError naming the field when malformed)."""
        try:
            reach = dict(obj.get("reach", {}))
            if "postures" in reach:
                reach["postures"] = tuple(Posture(p["name"], tuple(p["shoulder_height_m"]),
                                                  float(p["forward_lean_m"]))
                                          for p in reach["postures"])
            kw = dict(obj)
            kw["reach"] = ReachModel(**reach)
            kw["costs"] = TransitionCosts(**obj.get("costs", {}))
            kw["hands"] = tuple(obj.get("hands", HANDS))
            kw["hand_weights"] = tuple(obj.get("hand_weights", (1.0, 1.0)))
            if obj.get("scene_ids") is not None:
                kw["scene_ids"] = tuple(obj["scene_ids"])
            return cls(**kw)
        except ConfigError as e:
            raise SchemaError(path, e.message, where=f"field config.{e.where}") from None
        except (TypeError, KeyError, AttributeError, ValueError) as e:
            raise SchemaError(path, f"expected a PrepareConfig object, got an unusable one ({e})",
                              where="field config") from None


# ---------------------------------------------------------------------------------------------
# reachability


@dataclass(frozen=True, eq=False)
class Reach:
    """Verdict on one goal: ``ok``; ``reason`` is the posture that reaches it when ok, else why not."""

    ok: bool
    reason: str
    cells: np.ndarray | None = None  # (K, 2) navigable cells it is reachable from (when ok)

    def __iter__(self):  # ``ok, reason = is_goal_reachable(...)``
        return iter((self.ok, self.reason))


def is_goal_reachable(goal: np.ndarray, scene: Scene, reach: ReachModel = ReachModel(),
                      grid: OccupancyGrid | None = None) -> Reach:
    """Check one wrist goal (3,) metres, Y-up world, against the scene and the reach model.

    Reasons when not ok: ``not_finite``, ``below_floor``, ``too_high``, ``inside_geometry``,
    ``too_close_to_geometry``, ``too_far_from_floor``. ``grid`` defaults to the scene's cached grid
    for ``reach.grid_config()``.
    """
    g = np.asarray(goal, dtype=np.float64).reshape(3)
    if not np.all(np.isfinite(g)):
        return Reach(False, "not_finite")
    if g[1] < 0.0:
        return Reach(False, "below_floor")
    if g[1] > reach.max_height_m:
        return Reach(False, "too_high")
    if scene.contains(g[None])[0]:
        return Reach(False, "inside_geometry")
    if scene.surface_distance(g[None])[0] < reach.min_clearance_m:
        return Reach(False, "too_close_to_geometry")
    grid = grid if grid is not None else occupancy_grid(scene, reach.grid_config())
    cells = grid.navigable_within(g[[0, 2]], reach.max_floor_distance_m)
    if len(cells) == 0:
        return Reach(False, "too_far_from_floor")
    dh = np.linalg.norm(grid.center_of(cells) - g[[0, 2]], axis=1)
    for p in reach.postures:
        lo, hi = p.shoulder_height_m
        dv = max(0.0, lo - g[1], g[1] - hi)
        ok = np.hypot(np.maximum(0.0, dh - p.forward_lean_m), dv) <= reach.arm_length_m
        if ok.any():
            return Reach(True, p.name, cells[ok])
    if all(g[1] > p.shoulder_height_m[1] + reach.arm_length_m for p in reach.postures):
        return Reach(False, "too_high")
    return Reach(False, "too_far_from_floor")


# ---------------------------------------------------------------------------------------------
# plan


@dataclass(frozen=True)
class SequenceSpec:
    """One clip to capture. start: (3,) metres on the floor; goal: (3,) metres, Y-up world."""

    sequence_id: str
    task_id: str
    scene: str
    start: tuple[float, float, float]
    start_heading_deg: float
    goal: tuple[float, float, float]
    hand: str
    goal_kind: str = "other"
    posture: str = ""  # the reach-model posture that reaches the goal (a hint for actors)

    def to_json(self) -> dict:
        return {"sequence_id": self.sequence_id, "task_id": self.task_id, "scene": self.scene,
                "start": list(self.start), "start_heading_deg": self.start_heading_deg,
                "goal": list(self.goal), "hand": self.hand, "goal_kind": self.goal_kind,
                "posture": self.posture}


@dataclass(frozen=True)
class Overhead:
    """Transition overhead of one ordering under ``TransitionCosts``."""

    total_s: float
    scene_resets: int
    task_changes: int
    walk_m: float
    sequences: int

    def to_json(self) -> dict:
        return {"total_s": round(self.total_s, 3), "scene_resets": self.scene_resets,
                "task_changes": self.task_changes, "walk_m": round(self.walk_m, 3),
                "sequences": self.sequences}


@dataclass
class Plan:
    """The preparation result: sorted sequences plus what was rejected and what sorting saved."""

    sequences: list[SequenceSpec]
    config: PrepareConfig
    rejected: dict[str, int]  # reason -> rejected draws
    overhead_sorted: Overhead
    overhead_unsorted: Overhead
    unfilled: dict[str, int] = field(default_factory=dict)  # task_id -> sequences not sampled

    def summary(self) -> dict:
        per_scene: dict[str, int] = {}
        hands: dict[str, int] = {}
        for s in self.sequences:
            per_scene[s.scene] = per_scene.get(s.scene, 0) + 1
            hands[s.hand] = hands.get(s.hand, 0) + 1
        return {
            "sequences": len(self.sequences),
            "tasks": len({s.task_id for s in self.sequences}),
            "scenes": len(per_scene),
            "per_scene": per_scene,
            "hands": hands,
            "rejected": dict(sorted(self.rejected.items())),
            "unfilled": dict(self.unfilled),
            "overhead": {"sorted": self.overhead_sorted.to_json(),
                         "unsorted": self.overhead_unsorted.to_json(),
                         "saved_s": round(self.overhead_unsorted.total_s - self.overhead_sorted.total_s, 3)},
        }

    def to_json(self) -> dict:
        return {"format": PLAN_FORMAT, "seed": self.config.seed, "config": self.config.to_json(),
                "sequences": [s.to_json() for s in self.sequences], "summary": self.summary()}

    def write_plan(self, path: str | Path) -> Path:
        """Atomically write this plan as plan.json."""
        return write_plan(self, path)

    @classmethod
    def read_plan(cls, path: str | Path) -> "Plan":
        return read_plan(path)


def write_plan(plan: Plan, path: str | Path) -> Path:
    """Atomically write plan.json."""
    return write_json(path, plan.to_json())


def read_plan(path: str | Path) -> Plan:
    """Read and validate plan.json (SchemaError naming the field on any problem)."""
    path = Path(path)
    try:
        obj = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SchemaError(path, "file not found (expected a plan.json from `circle prepare`)")
    except json.JSONDecodeError as e:
        raise SchemaError(path, f"not valid JSON: {e.msg}", where=f"line {e.lineno} column {e.colno}")
    if not isinstance(obj, dict):
        raise SchemaError(path, f"expected an object, got {type(obj).__name__}", where="top level")
    if obj.get("format") != PLAN_FORMAT:
        raise SchemaError(path, f"expected {PLAN_FORMAT!r}, got {obj.get('format')!r}", where="field format")
    if not isinstance(obj.get("config"), dict):
        raise SchemaError(path, "missing or not an object", where="field config")
    config = PrepareConfig.from_json(obj["config"], path)
    seqs_obj = obj.get("sequences")
    if not isinstance(seqs_obj, list):
        raise SchemaError(path, f"expected a list, got {type(seqs_obj).__name__}", where="field sequences")
    seqs = [_parse_sequence(s, i, path) for i, s in enumerate(seqs_obj)]
    ids = [s.sequence_id for s in seqs]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise SchemaError(path, f"expected unique sequence ids, got {dup!r} twice", where="field sequences")
    summary = obj.get("summary") if isinstance(obj.get("summary"), dict) else {}
    over = summary.get("overhead", {}) if isinstance(summary.get("overhead"), dict) else {}

    def _over(key: str, order: list[SequenceSpec]) -> Overhead:
        o = over.get(key)
        if isinstance(o, dict):
            try:
                return Overhead(float(o["total_s"]), int(o["scene_resets"]), int(o["task_changes"]),
                                float(o["walk_m"]), int(o["sequences"]))
            except (KeyError, TypeError, ValueError):
                pass
        return transition_overhead(order, config.costs)

    return Plan(seqs, config, dict(summary.get("rejected", {}) or {}), _over("sorted", seqs),
                _over("unsorted", seqs), dict(summary.get("unfilled", {}) or {}))


def _parse_sequence(s: Any, i: int, path: Path) -> SequenceSpec:
    w = f"sequences[{i}]"
    if not isinstance(s, dict):
        raise SchemaError(path, f"expected an object, got {type(s).__name__}", where=f"field {w}")

    def need(key: str, check, expected: str):
        if key not in s:
            raise SchemaError(path, "missing (required field)", where=f"field {w}.{key}")
        v = s[key]
        if not check(v):
            raise SchemaError(path, f"expected {expected}, got {v!r:.80}", where=f"field {w}.{key}")
        return v

    def is_vec3(v):
        return (isinstance(v, list) and len(v) == 3 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v))

    def is_num(v):
        return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)

    nonempty = lambda v: isinstance(v, str) and bool(v)  # noqa: E731
    return SequenceSpec(
        sequence_id=need("sequence_id", nonempty, "a non-empty string"),
        task_id=need("task_id", nonempty, "a non-empty string"),
        scene=need("scene", nonempty, "a non-empty string"),
        start=tuple(float(x) for x in need("start", is_vec3, "3 finite numbers [x, y, z] (m)")),
        start_heading_deg=float(need("start_heading_deg", is_num, "a finite number (degrees)")),
        goal=tuple(float(x) for x in need("goal", is_vec3, "3 finite numbers [x, y, z] (m)")),
        hand=need("hand", lambda v: v in HANDS, f"one of {HANDS}"),
        goal_kind=str(s.get("goal_kind", "other")),
        posture=str(s.get("posture", "")),
    )


# ---------------------------------------------------------------------------------------------
# sampling


def find_scene_dirs(scenes_dir: str | Path, scene_ids=None) -> list[Path]:
    """Scene folders under ``scenes_dir`` (or ``scenes_dir`` itself if it is one), sorted by name."""
    scenes_dir = Path(scenes_dir)
    if (scenes_dir / REGIONS_NAME).is_file():
        dirs = [scenes_dir]
    elif scenes_dir.is_dir():
        dirs = sorted(p for p in scenes_dir.iterdir() if (p / REGIONS_NAME).is_file())
    else:
        raise SceneError(scenes_dir, "not a folder (expected a scenes folder from `circle scenes build`)")
    if scene_ids is not None:
        by_name = {p.name: p for p in dirs}
        missing = [s for s in scene_ids if s not in by_name]
        if missing:
            raise SceneError(scenes_dir, f"expected scene folders {missing} (have {sorted(by_name)})")
        dirs = [by_name[s] for s in scene_ids]
    if not dirs:
        raise SceneError(scenes_dir, "holds no scene folders (expected <scene_id>/regions.json)")
    return dirs


def _hand_list(n: int, config: PrepareConfig, rng: np.random.Generator) -> list[str]:
    """``n`` hands in the configured ratio (largest remainder), shuffled."""
    w = np.asarray(config.hand_weights, dtype=np.float64)
    share = n * w / w.sum()
    counts = np.floor(share).astype(int)
    counts[np.argsort(-(share - counts), kind="stable")[: n - counts.sum()]] += 1
    hands = [h for h, c in zip(config.hands, counts) for _ in range(c)]
    return [hands[i] for i in rng.permutation(n)]


def _wrap_deg(a: float) -> float:
    return float((a + 180.0) % 360.0 - 180.0)


def prepare_plan(scenes_dir: str | Path, config: PrepareConfig = PrepareConfig(),
                 progress: ProgressFn | None = None) -> Plan:
    """Sample, check and sort the sequences for all tasks of the scenes in ``scenes_dir``."""
    reach = config.reach
    scenes: list[Scene] = []
    grids: dict[str, OccupancyGrid] = {}
    dirs = find_scene_dirs(scenes_dir, config.scene_ids)
    for k, d in enumerate(dirs):
        report(progress, k, len(dirs) * 2, f"load {d.name}")
        sc = load_scene(d)
        scenes.append(sc)
        grids[sc.scene_id] = occupancy_grid(sc, reach.grid_config())

    # per task: its own random stream (stable when other scenes/tasks are added) and hand list
    entries = []
    owner: dict[str, str] = {}
    for sc in scenes:
        for i, task in enumerate(sc.regions.tasks):
            if task.task_id in owner:  # sequence ids derive from task ids: they must be unique
                raise SchemaError(Path(sc.path or ".") / REGIONS_NAME,
                                  f"expected task ids unique across scenes, got {task.task_id!r} "
                                  f"also in scene {owner[task.task_id]!r}",
                                  where=f"field tasks[{i}].task_id")
            owner[task.task_id] = sc.scene_id
            rng = np.random.default_rng([config.seed, zlib.crc32(f"{sc.scene_id}/{task.task_id}".encode())])
            entries.append((sc, task, rng, _hand_list(config.sequences_per_task, config, rng)))

    rejected: dict[str, int] = {}
    unfilled: dict[str, int] = {}
    sampled: list[SequenceSpec] = []
    for k in range(config.sequences_per_task):  # rounds over all tasks: the unsorted order
        report(progress, len(dirs) + k * len(dirs) // config.sequences_per_task, len(dirs) * 2,
               f"sample round {k + 1}/{config.sequences_per_task}")
        for sc, task, rng, hands in entries:
            spec = _sample_sequence(sc, grids[sc.scene_id], task, rng, k, hands[k], config, rejected)
            if spec is None:
                unfilled[task.task_id] = unfilled.get(task.task_id, 0) + 1
            else:
                sampled.append(spec)

    ordered = sort_sequences(sampled, config.costs)
    plan = Plan(ordered, config, rejected, transition_overhead(ordered, config.costs),
                transition_overhead(sampled, config.costs), unfilled)
    report(progress, len(dirs) * 2, len(dirs) * 2, "plan")
    return plan


def _sample_sequence(scene: Scene, grid: OccupancyGrid, task, rng: np.random.Generator, k: int,
                     hand: str, config: PrepareConfig, rejected: dict[str, int]) -> SequenceSpec | None:
    sr = scene.regions.start(task.start)
    gr = scene.regions.goal(task.goal)
    for _ in range(config.max_tries):
        # rounded before checking: the checks hold for the values plan.json stores
        start = np.asarray(_round3(rng.uniform(sr.lo, sr.hi)))
        heading = _wrap_deg(round(_wrap_deg(rng.uniform(*sr.heading_deg)), 2))
        goal = np.asarray(_round3(rng.uniform(gr.lo, gr.hi)))
        if not grid.is_navigable(start[None, [0, 2]])[0]:
            rejected["start_not_navigable"] = rejected.get("start_not_navigable", 0) + 1
            continue
        verdict = is_goal_reachable(goal, scene, config.reach, grid)
        if verdict.ok:
            comp = grid.component_of(start[None, [0, 2]])[0]
            if not np.any(grid.components[verdict.cells[:, 0], verdict.cells[:, 1]] == comp):
                verdict = Reach(False, "no_path")
        if not verdict.ok:
            rejected[verdict.reason] = rejected.get(verdict.reason, 0) + 1
            continue
        return SequenceSpec(f"{task.task_id}.{k}", task.task_id, scene.scene_id,
                            _round3(start), heading, _round3(goal), hand, gr.kind,
                            verdict.reason)
    return None


def _round3(v) -> tuple[float, float, float]:
    # millimetres: finer than any capture can use, and it keeps plan.json stable and readable
    return tuple(float(x) for x in np.round(np.asarray(v, dtype=np.float64), 3) + 0.0)


# ---------------------------------------------------------------------------------------------
# sorting and overhead


def transition_overhead(order: list[SequenceSpec], costs: TransitionCosts = TransitionCosts()) -> Overhead:
    """Overhead of capturing ``order`` as listed: a scene reset whenever the scene differs from
    the previous sequence's (and for the first), else a task change when the task differs; a
    per-sequence cost; and, within a scene, the walk from the previous goal to the next start."""
    resets = changes = 0
    walk = 0.0
    prev: SequenceSpec | None = None
    for s in order:
        if prev is None or s.scene != prev.scene:
            resets += 1
        else:
            if s.task_id != prev.task_id:
                changes += 1
            walk += math.dist((prev.goal[0], prev.goal[2]), (s.start[0], s.start[2]))
        prev = s
    total = (resets * costs.scene_reset_s + changes * costs.task_change_s
             + len(order) * costs.per_sequence_s + walk / costs.walk_speed_mps)
    return Overhead(total, resets, changes, walk, len(order))


def sort_sequences(seqs: list[SequenceSpec], costs: TransitionCosts = TransitionCosts()) -> list[SequenceSpec]:
    """Order sequences to minimise transition overhead: grouped by scene (in first-seen order),
    then by task, tasks and sequences chained nearest-neighbour from the previous goal to the
    next start. Of this and the stable grouping of the given order, returns the cheaper; either
    way each scene is loaded once and each task's sequences are contiguous."""
    scenes: dict[str, dict[str, list[SequenceSpec]]] = {}
    for s in seqs:
        scenes.setdefault(s.scene, {}).setdefault(s.task_id, []).append(s)
    stable = [s for tasks in scenes.values() for group in tasks.values() for s in group]
    nn: list[SequenceSpec] = []
    for tasks in scenes.values():
        pending = {tid: list(group) for tid, group in tasks.items()}
        pos = None
        while pending:
            if pos is None:
                tid = next(iter(pending))
            else:
                tid = min(pending, key=lambda t: min(_xz_dist(pos, s.start) for s in pending[t]))
            group = pending.pop(tid)
            while group:
                j = 0 if pos is None else min(range(len(group)), key=lambda i: _xz_dist(pos, group[i].start))
                s = group.pop(j)
                nn.append(s)
                pos = s.goal
    if transition_overhead(stable, costs).total_s < transition_overhead(nn, costs).total_s:
        return stable
    return nn


def _xz_dist(a, b) -> float:
    return math.hypot(a[0] - b[0], a[2] - b[2])
