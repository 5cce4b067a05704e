"""The nine built-in scenes (the paper's rooms), made from boxes and cylinders with trimesh.

Each scene is a room about 3-6 m across (floor at y = 0, walls 2.6 m, metres, Y up) furnished
with at least eight labelled pieces of realistic size (tables 0.75 m, counters 0.9 m, high shelves
1.8-2.1 m, toilets, beds, sofas, wardrobes with open interiors, washer/dryer, ...), plus start
regions on free floor and goal regions near, in and under the furniture. Every start region is
paired with every goal region of its scene: 128 tasks over the nine scenes, spread roughly as the
paper's Table 1 spreads reaching minutes (the media room has the most).

A piece of furniture is built in its own frame (footprint centred on the origin, bottom at y = 0,
front facing +z), its parts unioned into one watertight mesh (manifold3d through trimesh), so an
open shelf or wardrobe is a hollow shell of panels whose interior is outside the geometry while a
closed cabinet is solid. Named local boxes ("anchors") on each piece become goal regions once the
piece is placed. Placement jitters by a few centimetres from the seed, so the same seed gives the
same bytes and another seed a slightly different room.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import trimesh

from circle_core.progress import ProgressFn, report
from circle_core.scenes.regions import GoalRegion, Regions, StartRegion, Task
from circle_core.scenes.scene import Scene, SceneObject, save_scene

SCENE_IDS: tuple[str, ...] = (
    "bathroom", "bedroom", "clothes_closet", "dining_room", "kitchen", "laundry_room",
    "laundry_closet", "living_room", "media_room",
)

WALL_HEIGHT_M = 2.6  # typical residential ceiling
WALL_THICKNESS_M = 0.1
FLOOR_THICKNESS_M = 0.1
JITTER_M = 0.03  # seeded placement variation, along the wall for wall-backed pieces
_EPS = 0.002  # parts overlap by this much so the union fuses them into one solid
_DECIMALS = 4  # region coordinates are rounded to 0.1 mm in regions.json


# ---------------------------------------------------------------------------------------------
# primitives (local frame)


def _box(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(extents=hi - lo,
                                transform=trimesh.transformations.translation_matrix((lo + hi) / 2))


def _cyl(x: float, z: float, radius: float, y0: float, y1: float, sections: int = 24):
    """Vertical cylinder."""
    return trimesh.creation.cylinder(radius=radius, segment=[[x, y0, z], [x, y1, z]],
                                     sections=sections)


def _rod(p0, p1, radius: float, sections: int = 12):
    """Cylinder between two points (rails, bars)."""
    return trimesh.creation.cylinder(radius=radius, segment=[p0, p1], sections=sections)


def _union(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    return parts[0].copy() if len(parts) == 1 else trimesh.boolean.union(parts, engine="manifold")


def _minus(a: trimesh.Trimesh, b: trimesh.Trimesh) -> trimesh.Trimesh:
    return trimesh.boolean.difference([a, b], engine="manifold")


@dataclass
class _Piece:
    """A furniture piece in its own frame: front +z, footprint centred, bottom y = 0.

    anchors: name -> (lo (3,), hi (3,)) local boxes, metres, that goal regions are made from.
    """

    label: str
    mesh: trimesh.Trimesh
    width: float  # along local x
    depth: float  # along local z
    anchors: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)

    def anchor(self, name: str, lo, hi) -> "_Piece":
        self.anchors[name] = (np.asarray(lo, float), np.asarray(hi, float))
        return self


# ---------------------------------------------------------------------------------------------
# furniture (sizes in metres, front +z)


def table(w: float, d: float, h: float = 0.75, label: str = "table", top: float = 0.04,
          leg: float = 0.05) -> _Piece:
    """Four-legged table; anchors: under, on."""
    parts = [_box((-w / 2, h - top, -d / 2), (w / 2, h, d / 2))]
    for sx in (-1, 1):
        for sz in (-1, 1):
            x = sx * (w / 2 - 0.03 - leg / 2)
            z = sz * (d / 2 - 0.03 - leg / 2)
            parts.append(_box((x - leg / 2, 0, z - leg / 2), (x + leg / 2, h - top + _EPS, z + leg / 2)))
    p = _Piece(label, _union(parts), w, d)
    p.anchor("under", (-w / 2 + 0.12, 0.06, -d / 2 + 0.12), (w / 2 - 0.12, h - top - 0.06, d / 2 - 0.12))
    p.anchor("on", (-w / 2 + 0.08, h + 0.04, -d / 2 + 0.08), (w / 2 - 0.08, h + 0.3, d / 2 - 0.08))
    return p


def chair(w: float = 0.45, d: float = 0.45, seat: float = 0.45, back: float = 0.9) -> _Piece:
    """Dining/desk chair, backrest at -z."""
    parts = [_box((-w / 2, seat - 0.04, -d / 2), (w / 2, seat, d / 2)),
             _box((-w / 2, seat - _EPS, -d / 2), (w / 2, back, -d / 2 + 0.04))]
    for sx in (-1, 1):
        for sz in (-1, 1):
            x, z = sx * (w / 2 - 0.03), sz * (d / 2 - 0.03)
            parts.append(_box((x - 0.02, 0, z - 0.02), (x + 0.02, seat - 0.04 + _EPS, z + 0.02)))
    return _Piece("chair", _union(parts), w, d)


def stool(r: float = 0.18, h: float = 0.65) -> _Piece:
    parts = [_cyl(0, 0, r, h - 0.05, h), _cyl(0, 0, 0.03, 0.02, h - 0.05 + _EPS, 12),
             _cyl(0, 0, r * 0.9, 0, 0.02 + _EPS)]
    return _Piece("chair", _union(parts), 2 * r, 2 * r)


def shelf_unit(w: float, d: float, h: float, levels: int, label: str = "shelf",
               t: float = 0.02, plinth: float = 0.06, back: bool = True) -> _Piece:
    """Open-front shelving: two sides, back, top, plinth and ``levels - 1`` boards.

    Anchors: level0 (lowest compartment) ... level{levels-1}, top (on the top panel),
    span{k} (a box straddling board k: goals drawn there are partly inside geometry).
    """
    parts = [_box((-w / 2, 0, -d / 2), (-w / 2 + t, h, d / 2)),
             _box((w / 2 - t, 0, -d / 2), (w / 2, h, d / 2)),
             _box((-w / 2, h - t, -d / 2), (w / 2, h, d / 2)),
             _box((-w / 2, 0, -d / 2), (w / 2, plinth, d / 2))]
    if back:
        parts.append(_box((-w / 2, 0, -d / 2), (w / 2, h, -d / 2 + t)))
    ys = np.linspace(plinth, h - t, levels + 1)  # compartment floors/ceilings (board centres)
    for y in ys[1:-1]:
        parts.append(_box((-w / 2 + t - _EPS, y - t / 2, -d / 2), (w / 2 - t + _EPS, y + t / 2, d / 2)))
    p = _Piece(label, _union(parts), w, d)
    zb = -d / 2 + (t if back else 0.0)
    for k in range(levels):
        y0 = ys[k] + (t / 2 if k > 0 else 0.0)
        y1 = ys[k + 1] - (t / 2 if k < levels - 1 else 0.0)
        p.anchor(f"level{k}", (-w / 2 + t, y0, zb), (w / 2 - t, y1, d / 2))
    for k, y in enumerate(ys[1:-1], start=1):
        p.anchor(f"span{k}", (-w / 2 + t + 0.05, y - 0.12, zb + 0.03), (w / 2 - t - 0.05, y + 0.12, d / 2 - 0.03))
    p.anchor("top", (-w / 2 + 0.05, h + 0.04, -d / 2 + 0.05), (w / 2 - 0.05, h + 0.25, d / 2 - 0.05))
    return p


def cabinet(w: float, d: float, h: float, label: str = "cabinet") -> _Piece:
    """Closed cabinet/dresser: a solid body. Anchor: on."""
    p = _Piece(label, _box((-w / 2, 0, -d / 2), (w / 2, h, d / 2)), w, d)
    p.anchor("on", (-w / 2 + 0.05, h + 0.04, -d / 2 + 0.05), (w / 2 - 0.05, h + 0.3, d / 2 - 0.05))
    return p


def counter(w: float, d: float = 0.6, h: float = 0.9, hole: tuple | None = None,
            open_levels: int = 0) -> _Piece:
    """Kitchen counter: base (solid, or open shelving if ``open_levels``) and a 4 cm top with a
    3 cm front overhang; ``hole`` = (x0, x1, z0, z1) cuts a sink opening and lowers the base under
    it. Anchors: on, back (deep, against the wall), plus the shelf levels of an open base."""
    top_t = 0.04
    top = _box((-w / 2, h - top_t, -d / 2), (w / 2, h, d / 2))
    base_h = h - top_t + _EPS
    if open_levels:
        base = shelf_unit(w, d - 0.03, base_h, open_levels, t=0.02, plinth=0.1).mesh
        base.apply_translation((0, 0, -0.015))
    else:
        base = _box((-w / 2, 0, -d / 2), (w / 2, base_h, d / 2 - 0.03))
    if hole is not None:
        x0, x1, z0, z1 = hole
        top = _minus(top, _box((x0, h - top_t - 0.01, z0), (x1, h + 0.01, z1)))
        base = _box((-w / 2, 0, -d / 2), (w / 2, h - 0.25, d / 2 - 0.03))
    p = _Piece("counter", _union([base, top]), w, d)
    p.anchor("on", (-w / 2 + 0.05, h + 0.04, -d / 2 + 0.05), (w / 2 - 0.05, h + 0.35, d / 2 - 0.05))
    p.anchor("back", (-w / 2 + 0.05, h + 0.04, -d / 2 + 0.03), (w / 2 - 0.05, h + 0.3, -d / 2 + 0.22))
    if open_levels:
        ys = np.linspace(0.1, base_h - 0.02, open_levels + 1)
        for k in range(open_levels):
            p.anchor(f"level{k}", (-w / 2 + 0.02, ys[k] + 0.01, -d / 2 + 0.02),
                     (w / 2 - 0.02, ys[k + 1] - 0.01, d / 2 - 0.03))
    return p


def basin(w: float, d: float, depth: float, label: str = "sink", t: float = 0.015) -> _Piece:
    """Open-top basin (sink, tub): a box with its inside removed. Anchor: inside."""
    outer = _box((-w / 2, 0, -d / 2), (w / 2, depth, d / 2))
    inner = _box((-w / 2 + t, t, -d / 2 + t), (w / 2 - t, depth + 0.05, d / 2 - t))
    p = _Piece(label, _minus(outer, inner), w, d)
    p.anchor("inside", (-w / 2 + t, t, -d / 2 + t), (w / 2 - t, depth - 0.02, d / 2 - t))
    return p


def utility_sink(w: float = 0.6, d: float = 0.5, h: float = 0.9) -> _Piece:
    """Laundry tub on four legs. Anchors: inside, under."""
    b = basin(w, d, 0.3, t=0.02).mesh
    b.apply_translation((0, h - 0.3, 0))
    parts = [b]
    for sx in (-1, 1):
        for sz in (-1, 1):
            x, z = sx * (w / 2 - 0.04), sz * (d / 2 - 0.04)
            parts.append(_box((x - 0.02, 0, z - 0.02), (x + 0.02, h - 0.3 + _EPS, z + 0.02)))
    p = _Piece("sink", _union(parts), w, d)
    p.anchor("inside", (-w / 2 + 0.02, h - 0.28, -d / 2 + 0.02), (w / 2 - 0.02, h - 0.02, d / 2 - 0.02))
    p.anchor("under", (-w / 2 + 0.08, 0.05, -d / 2 + 0.08), (w / 2 - 0.08, h - 0.36, d / 2 - 0.08))
    return p


def bathtub(w: float = 1.7, d: float = 0.75, h: float = 0.55) -> _Piece:
    p = basin(w, d, h, label="bathtub", t=0.07)
    lo, hi = p.anchors["inside"]
    p.anchors["inside"] = (lo + np.array([0, 0.02, 0]), hi)
    return p


def toilet() -> _Piece:
    """Floor-standing toilet, 0.42 m wide, 0.7 m deep, seat 0.42 m, tank to 0.8 m at the back.

    The pedestal is narrower and shorter than the bowl, leaving a cavity under the tank behind
    it. Anchor: behind (that cavity, between pedestal and wall)."""
    parts = [_box((-0.11, 0, -0.05), (0.11, 0.3 + _EPS, 0.2)),  # pedestal
             _box((-0.19, 0.3, -0.2), (0.19, 0.42, 0.35)),  # bowl + seat
             _box((-0.21, 0.4, -0.35), (0.21, 0.8, -0.17))]  # tank
    p = _Piece("toilet", _union(parts), 0.42, 0.7)
    p.anchor("behind", (-0.15, 0.05, -0.33), (0.15, 0.26, -0.08))
    return p


def bed(w: float = 1.6, l: float = 2.0) -> _Piece:
    """Bed on legs (0.15 m clearance under the frame), mattress to 0.55 m, headboard at -z.
    Anchors: under (along the left edge), on (near the left edge)."""
    parts = [_box((-w / 2, 0.15, -l / 2), (w / 2, 0.3, l / 2)),
             _box((-w / 2 + 0.02, 0.3 - _EPS, -l / 2 + 0.06), (w / 2 - 0.02, 0.55, l / 2 - 0.02)),
             _box((-w / 2, 0, -l / 2), (w / 2, 1.05, -l / 2 + 0.06))]
    for sx in (-1, 1):
        for sz in (-1, 1):
            x, z = sx * (w / 2 - 0.06), sz * (l / 2 - 0.06)
            parts.append(_box((x - 0.03, 0, z - 0.03), (x + 0.03, 0.15 + _EPS, z + 0.03)))
    p = _Piece("bed", _union(parts), w, l)
    p.anchor("under", (-w / 2 + 0.12, 0.04, -0.5), (-w / 2 + 0.45, 0.11, 0.6))
    p.anchor("on", (-w / 2 + 0.1, 0.6, -0.6), (-w / 2 + 0.5, 0.8, 0.7))
    return p


def sofa(w: float = 2.2, d: float = 0.9, label: str = "sofa") -> _Piece:
    """Sofa: base 0.1-0.42 m on short legs, back cushion at -z to 0.85 m, arms to 0.62 m.
    Anchors: on (seat), behind_low (just behind the back, near the floor)."""
    arm = 0.15
    parts = [_box((-w / 2, 0.1, -d / 2), (w / 2, 0.42, d / 2)),
             _box((-w / 2, 0.42 - _EPS, -d / 2), (w / 2, 0.85, -d / 2 + 0.2)),
             _box((-w / 2, 0.42 - _EPS, -d / 2), (-w / 2 + arm, 0.62, d / 2)),
             _box((w / 2 - arm, 0.42 - _EPS, -d / 2), (w / 2, 0.62, d / 2))]
    for sx in (-1, 1):
        for sz in (-1, 1):
            x, z = sx * (w / 2 - 0.06), sz * (d / 2 - 0.06)
            parts.append(_box((x - 0.03, 0, z - 0.03), (x + 0.03, 0.1 + _EPS, z + 0.03)))
    p = _Piece(label, _union(parts), w, d)
    p.anchor("on", (-w / 2 + arm + 0.05, 0.46, -d / 2 + 0.25), (w / 2 - arm - 0.05, 0.7, d / 2 - 0.05))
    p.anchor("behind_low", (-w / 2 + 0.2, 0.06, -d / 2 - 0.25), (w / 2 - 0.2, 0.3, -d / 2 - 0.05))
    return p


def wardrobe(w: float = 1.2, d: float = 0.6, h: float = 2.1, label: str = "wardrobe") -> _Piece:
    """Wardrobe with its doors open: panels, a 0.1 m plinth, a hat shelf at 1.75 m and a hanging
    rail at 1.62 m. Anchors: deep_low (back half, near the bottom), hanging, top_shelf."""
    t = 0.02
    shelf_y = 1.75
    parts = [_box((-w / 2, 0, -d / 2), (-w / 2 + t, h, d / 2)),
             _box((w / 2 - t, 0, -d / 2), (w / 2, h, d / 2)),
             _box((-w / 2, h - t, -d / 2), (w / 2, h, d / 2)),
             _box((-w / 2, 0, -d / 2), (w / 2, 0.1, d / 2)),
             _box((-w / 2, 0, -d / 2), (w / 2, h, -d / 2 + t)),
             _box((-w / 2 + t - _EPS, shelf_y - t / 2, -d / 2), (w / 2 - t + _EPS, shelf_y + t / 2, d / 2)),
             _rod((-w / 2 + t - _EPS, 1.62, 0.0), (w / 2 - t + _EPS, 1.62, 0.0), 0.015)]
    p = _Piece(label, _union(parts), w, d)
    p.anchor("deep_low", (-w / 2 + 0.06, 0.14, -d / 2 + 0.05), (w / 2 - 0.06, 0.45, -d / 2 + 0.28))
    p.anchor("hanging", (-w / 2 + 0.08, 0.9, -d / 2 + 0.08), (w / 2 - 0.08, 1.5, d / 2 - 0.05))
    p.anchor("top_shelf", (-w / 2 + 0.06, shelf_y + 0.04, -d / 2 + 0.06), (w / 2 - 0.06, h - 0.05, d / 2 - 0.05))
    return p


def clothes_rack(w: float = 1.1, d: float = 0.45, h: float = 1.7) -> _Piece:
    """Free-standing rail: two posts on feet, a bar at the top and a low shoe shelf.
    Anchors: shoe_shelf (on the low shelf), under_bar."""
    parts = [_box((-w / 2, 0, -d / 2), (-w / 2 + 0.04, 0.03, d / 2)),
             _box((w / 2 - 0.04, 0, -d / 2), (w / 2, 0.03, d / 2)),
             _cyl(-w / 2 + 0.02, 0, 0.015, 0.03 - _EPS, h, 12), _cyl(w / 2 - 0.02, 0, 0.015, 0.03 - _EPS, h, 12),
             _rod((-w / 2 + 0.02, h - 0.02, 0), (w / 2 - 0.02, h - 0.02, 0), 0.015),
             _box((-w / 2 + 0.03, 0.2, -d / 2 + 0.05), (w / 2 - 0.03, 0.22, d / 2 - 0.05))]
    p = _Piece("rack", _union(parts), w, d)
    p.anchor("shoe_shelf", (-w / 2 + 0.1, 0.25, -d / 2 + 0.08), (w / 2 - 0.1, 0.4, d / 2 - 0.08))
    p.anchor("under_bar", (-w / 2 + 0.1, 1.0, -0.12), (w / 2 - 0.1, 1.55, 0.12))
    return p


def wall_rack(w: float = 0.6, d: float = 0.1, y0: float = 0.9, y1: float = 1.3) -> _Piece:
    """Wall-mounted towel/drying rack (two bars on brackets)."""
    parts = [_box((-w / 2, y0, -d / 2), (-w / 2 + 0.03, y1, d / 2)),
             _box((w / 2 - 0.03, y0, -d / 2), (w / 2, y1, d / 2)),
             _rod((-w / 2 + 0.015, y0 + 0.05, 0.02), (w / 2 - 0.015, y0 + 0.05, 0.02), 0.012),
             _rod((-w / 2 + 0.015, y1 - 0.05, 0.02), (w / 2 - 0.015, y1 - 0.05, 0.02), 0.012)]
    return _Piece("rack", _union(parts), w, d)


def wall_shelf(w: float, d: float, y: float, label: str = "shelf") -> _Piece:
    """Floating board on two brackets at height y (board top). Anchor: on."""
    parts = [_box((-w / 2, y - 0.025, -d / 2), (w / 2, y, d / 2)),
             _box((-w / 2 + 0.1, y - 0.2, -d / 2), (-w / 2 + 0.12, y - 0.025 + _EPS, d / 2 - 0.02)),
             _box((w / 2 - 0.12, y - 0.2, -d / 2), (w / 2 - 0.1, y - 0.025 + _EPS, d / 2 - 0.02))]
    p = _Piece(label, _union(parts), w, d)
    p.anchor("on", (-w / 2 + 0.05, y + 0.03, -d / 2 + 0.03), (w / 2 - 0.05, y + 0.2, d / 2 - 0.02))
    return p


def wall_cabinet(w: float, d: float = 0.35, h: float = 0.7, levels: int = 2) -> _Piece:
    """Upper cabinet with its door open (mount it with ``y=``): an open shelf box, label cabinet."""
    return shelf_unit(w, d, h, levels, label="cabinet", t=0.018, plinth=0.018)


def box_appliance(w: float, d: float, h: float, label: str) -> _Piece:
    """Washer, dryer, fridge, stove, microwave: a solid box. Anchor: on."""
    return cabinet(w, d, h, label=label)


def tv(w: float = 1.2, h: float = 0.7, t: float = 0.06) -> _Piece:
    """Flat screen on a foot, panel bottom 0.08 m above its base. Anchor: behind (between the
    panel and the wall it faces away from)."""
    parts = [_box((-w / 2, 0.08, -t / 2), (w / 2, 0.08 + h, t / 2)),
             _box((-0.2, 0, -0.12), (0.2, 0.02, 0.12)), _box((-0.03, 0.02 - _EPS, -0.03), (0.03, 0.08 + _EPS, 0.03))]
    p = _Piece("tv", _union(parts), w, 0.24)
    p.anchor("behind", (-w / 2 + 0.1, 0.15, -0.22), (w / 2 - 0.1, 0.1 + h - 0.05, -t / 2 - 0.04))
    return p


def plant(r: float = 0.22, h: float = 1.2) -> _Piece:
    parts = [_cyl(0, 0, r * 0.7, 0, 0.35, 16), _cyl(0, 0, 0.02, 0.35 - _EPS, h * 0.6, 8),
             _cyl(0, 0, r, h * 0.45, h, 16)]
    return _Piece("plant", _union(parts), 2 * r, 2 * r)


def floor_lamp(h: float = 1.6) -> _Piece:
    parts = [_cyl(0, 0, 0.14, 0, 0.03, 16), _cyl(0, 0, 0.015, 0.03 - _EPS, h - 0.25 + _EPS, 8),
             _cyl(0, 0, 0.2, h - 0.25, h, 16)]
    return _Piece("lamp", _union(parts), 0.4, 0.4)


def basket(r: float = 0.22, h: float = 0.5, t: float = 0.015) -> _Piece:
    """Open-top round basket / hamper / bin. Anchor: inside."""
    m = _minus(_cyl(0, 0, r, 0, h, 24), _cyl(0, 0, r - t, t, h + 0.05, 24))
    p = _Piece("basket", m, 2 * r, 2 * r)
    a = (r - t) * 0.65  # square inscribed in the inner circle, shrunk
    p.anchor("inside", (-a, t + 0.02, -a), (a, h - 0.05, a))
    return p


def rug(w: float, d: float) -> _Piece:
    """1 cm floor rug: stepped over by navigation (below the obstacle band), label other.
    Furniture feet standing on it sink into its 1 cm (the only overlap between objects)."""
    return _Piece("other", _box((-w / 2, 0, -d / 2), (w / 2, 0.01, d / 2)), w, d)


def panel(w: float, d: float, y0: float, y1: float, label: str = "other") -> _Piece:
    """A thin slab (mirror, radiator, wall-mounted heater)."""
    return _Piece(label, _box((-w / 2, y0, -d / 2), (w / 2, y1, d / 2)), w, d)


# ---------------------------------------------------------------------------------------------
# room assembly


_FACING_YAW_DEG = {"+z": 0.0, "+x": 90.0, "-z": 180.0, "-x": -90.0}


@dataclass
class _Placed:
    name: str
    anchors: dict[str, tuple[np.ndarray, np.ndarray]]  # world boxes


class _Room:
    """Builds one scene: floor, four walls, placed pieces, regions.

    Room interior x in [-W/2, W/2], z in [-D/2, D/2]. Walls: n at -z, s at +z, w at -x, e at +x.
    """

    def __init__(self, scene_id: str, width_m: float, depth_m: float, seed: int):
        self.scene_id = scene_id
        self.W, self.D = width_m, depth_m
        self.rng = np.random.default_rng([seed, zlib.crc32(scene_id.encode())])
        self.objects: dict[str, SceneObject] = {}
        self.starts: list[StartRegion] = []
        self.goals: list[GoalRegion] = []
        W, D, T, H = width_m, depth_m, WALL_THICKNESS_M, WALL_HEIGHT_M
        self._add("floor", "floor", _box((-W / 2 - T, -FLOOR_THICKNESS_M, -D / 2 - T), (W / 2 + T, 0, D / 2 + T)))
        self._add("wall_n", "wall", _box((-W / 2 - T, 0, -D / 2 - T), (W / 2 + T, H, -D / 2)))
        self._add("wall_s", "wall", _box((-W / 2 - T, 0, D / 2), (W / 2 + T, H, D / 2 + T)))
        self._add("wall_w", "wall", _box((-W / 2 - T, 0, -D / 2), (-W / 2, H, D / 2)))
        self._add("wall_e", "wall", _box((W / 2, 0, -D / 2), (W / 2 + T, H, D / 2)))

    def _add(self, name: str, label: str, mesh: trimesh.Trimesh) -> None:
        if name in self.objects:
            raise ValueError(f"duplicate object name {name!r} in {self.scene_id}")
        self.objects[name] = SceneObject(mesh, label)

    def put(self, name: str, piece: _Piece, x: float, z: float, facing: str = "+z",
            y: float = 0.0, jitter: str = "xz") -> _Placed:
        """Place ``piece`` with its centre at (x, y, z) and front towards ``facing``; ``jitter``
        names the world axes it may shift along (seeded, +-JITTER_M)."""
        dx, dz = self.rng.uniform(-JITTER_M, JITTER_M, 2)
        x += dx if "x" in jitter else 0.0
        z += dz if "z" in jitter else 0.0
        T = trimesh.transformations.rotation_matrix(np.radians(_FACING_YAW_DEG[facing]), (0, 1, 0))
        T[:3, 3] = (x, y, z)
        mesh = piece.mesh.copy()
        mesh.apply_transform(T)
        # exact 90-degree rotations: remove float noise so bytes are stable across platforms
        mesh.vertices = np.round(mesh.vertices, 9)
        self._add(name, piece.label, mesh)
        anchors = {}
        for key, (lo, hi) in piece.anchors.items():
            corners = np.array([[a, b, c] for a in (lo[0], hi[0]) for b in (lo[1], hi[1])
                                for c in (lo[2], hi[2])])
            wc = trimesh.transform_points(corners, T)
            anchors[key] = (wc.min(axis=0), wc.max(axis=0))
        return _Placed(name, anchors)

    def against(self, name: str, piece: _Piece, wall: str, along: float, gap: float = 0.02,
                y: float = 0.0, jitter: bool = True) -> _Placed:
        """Place ``piece`` with its back to ``wall`` ('n', 's', 'w', 'e'), centred at ``along`` on
        the wall's axis, ``gap`` metres off it, jittered along the wall only (if ``jitter``)."""
        W, D, d = self.W, self.D, piece.depth
        if wall == "n":
            return self.put(name, piece, along, -D / 2 + gap + d / 2, "+z", y, "x" if jitter else "")
        if wall == "s":
            return self.put(name, piece, along, D / 2 - gap - d / 2, "-z", y, "x" if jitter else "")
        if wall == "w":
            return self.put(name, piece, -W / 2 + gap + d / 2, along, "+x", y, "z" if jitter else "")
        if wall == "e":
            return self.put(name, piece, W / 2 - gap - d / 2, along, "-x", y, "z" if jitter else "")
        raise ValueError(f"wall must be n/s/w/e, got {wall!r}")

    def start(self, x: float, z: float, size=(0.5, 0.5), heading=(-180.0, 180.0)) -> None:
        rid = f"s{len(self.starts)}"
        self.starts.append(StartRegion(rid, _r((x, 0.0, z)), _r(size), tuple(map(float, heading))))

    def goal(self, placed: _Placed, anchor: str, kind: str) -> None:
        lo, hi = placed.anchors[anchor]
        rid = f"g{len(self.goals)}"
        self.goals.append(GoalRegion(rid, _r((lo + hi) / 2), _r(hi - lo), kind))

    def build(self) -> Scene:
        tasks = [Task(f"{self.scene_id}.{k}", s.id, g.id)
                 for k, (g, s) in enumerate((g, s) for g in self.goals for s in self.starts)]
        regions = Regions(self.scene_id, {n: o.label for n, o in self.objects.items()},
                          self.starts, self.goals, tasks)
        return Scene(self.scene_id, dict(self.objects), regions)


def _r(v) -> tuple:
    return tuple(float(x) for x in np.round(np.asarray(v, dtype=np.float64), _DECIMALS) + 0.0)


# ---------------------------------------------------------------------------------------------
# the nine scenes


def _bathroom(seed: int) -> Scene:
    r = _Room("bathroom", 3.2, 2.6, seed)  # x [-1.6, 1.6], z [-1.3, 1.3]
    tub = r.against("bathtub", bathtub(1.7, 0.75), "n", along=-0.72)
    wc = r.against("toilet", toilet(), "n", along=0.75, gap=0.03)
    r.against("vanity", cabinet(0.8, 0.5, 0.8), "s", along=0.9)
    sink = r.put("sink", basin(0.45, 0.36, 0.16), 0.9, 1.3 - 0.02 - 0.25 + 0.03, "-z", y=0.8, jitter="")
    med = r.against("medicine_cabinet", wall_cabinet(0.6, 0.16, 0.6, levels=3), "s", along=0.9, gap=0.0, y=1.4)
    tall = r.against("linen_shelf", shelf_unit(0.45, 0.32, 1.8, 5), "w", along=0.85)
    r.against("towel_rack", wall_rack(0.6, 0.1), "s", along=-0.25, gap=0.0)
    r.against("hamper", basket(0.2, 0.55), "s", along=-0.95)
    r.put("trash_bin", basket(0.13, 0.3), 1.38, -1.05, jitter="")
    r.against("radiator", panel(0.6, 0.1, 0.15, 0.75, label="appliance"), "w", along=-0.1, gap=0.03)
    r.put("bath_mat", rug(0.8, 0.5), -0.7, -0.2, jitter="")
    r.start(-0.55, 0.15, (0.4, 0.3), (-60, 60))
    r.start(0.45, 0.3, (0.3, 0.3), (90, 270))
    r.goal(tub, "inside", "inside_container")
    r.goal(wc, "behind", "behind")
    r.goal(sink, "inside", "inside_container")
    r.goal(med, "level1", "high_shelf")
    r.goal(tall, "level0", "low_shelf")
    return r.build()


def _bedroom(seed: int) -> Scene:
    r = _Room("bedroom", 4.4, 4.0, seed)  # x [-2.2, 2.2], z [-2, 2]
    b = r.against("bed", bed(1.6, 2.0), "n", along=0.0)
    r.against("nightstand_l", cabinet(0.45, 0.4, 0.55, label="nightstand"), "n", along=-1.1)
    r.against("nightstand_r", shelf_unit(0.45, 0.4, 0.55, 2, label="nightstand"), "n", along=1.1)
    wr = r.against("wardrobe", wardrobe(1.2, 0.6, 2.1), "w", along=0.85)
    dk = r.against("desk", table(1.2, 0.6, 0.75, label="desk"), "e", along=0.8)
    r.put("desk_chair", chair(), 1.36, 0.8, "+x", jitter="z")
    r.against("dresser", cabinet(1.0, 0.5, 0.9), "s", along=-0.3)
    sh = r.against("book_shelf", wall_shelf(1.0, 0.25, 1.55), "e", along=0.8, gap=0.0)
    r.put("floor_lamp", floor_lamp(), 1.85, -1.65, jitter="")
    r.against("laundry_basket", basket(0.22, 0.5), "s", along=0.9)
    r.put("rug", rug(1.4, 0.9), 0.0, 0.6, jitter="")
    r.start(0.1, 0.85, (0.6, 0.3), (120, 240))
    r.start(1.45, -0.6, (0.3, 0.5))
    r.start(-1.5, -0.5, (0.3, 0.5))
    r.goal(wr, "deep_low", "inside_wardrobe")
    r.goal(wr, "top_shelf", "high_shelf")
    r.goal(b, "under", "under_furniture")
    r.goal(dk, "under", "under_table")
    r.goal(sh, "on", "high_shelf")
    return r.build()


def _clothes_closet(seed: int) -> Scene:
    r = _Room("clothes_closet", 3.4, 2.8, seed)  # x [-1.7, 1.7], z [-1.4, 1.4]
    a = r.against("closet_left", wardrobe(1.2, 0.6, 2.2), "n", along=-0.9)
    b = r.against("closet_right", wardrobe(1.2, 0.6, 2.2), "n", along=0.4)
    shoes = r.against("shoe_shelf", shelf_unit(0.9, 0.35, 1.1, 4), "w", along=0.45)
    tower = r.against("shelf_tower", shelf_unit(0.8, 0.4, 2.1, 6), "e", along=0.4)
    r.against("dresser", cabinet(1.0, 0.5, 0.9), "s", along=-0.75)
    top = r.against("high_shelf", wall_shelf(1.0, 0.3, 1.9), "e", along=-0.75, gap=0.0)
    r.put("clothes_rail", clothes_rack(1.0, 0.45, 1.7), 0.7, 1.4 - 0.3, "-z", jitter="x")
    r.put("ottoman", cabinet(0.6, 0.4, 0.45, label="bench"), -0.05, 0.35, jitter="xz")
    r.against("mirror", panel(0.5, 0.03, 0.3, 1.7), "e", along=-0.75, gap=0.0)
    r.put("hamper", basket(0.17, 0.55), 1.47, 1.18, jitter="")
    r.start(0.79, 0.1, (0.2, 0.3))
    r.start(-0.75, -0.3, (0.3, 0.2))
    r.goal(a, "deep_low", "inside_wardrobe")
    r.goal(b, "top_shelf", "high_shelf")
    r.goal(b, "hanging", "inside_wardrobe")
    r.goal(shoes, "level0", "low_shelf")
    r.goal(tower, "level5", "high_shelf")
    r.goal(top, "on", "high_shelf")
    return r.build()


def _dining_room(seed: int) -> Scene:
    r = _Room("dining_room", 4.8, 4.4, seed)  # x [-2.4, 2.4], z [-2.2, 2.2]
    zc = 0.1
    t = r.put("dining_table", table(2.0, 1.0, 0.75), 0.0, zc, jitter="")
    for k, x in enumerate((-0.62, 0.62)):
        # chairs pushed in 10 cm: the seat (0.45 m) slides under the top (0.71 m)
        r.put(f"chair_n{k}", chair(), x, zc - 0.5 - 0.225 + 0.1, "+z", jitter="x")
        r.put(f"chair_s{k}", chair(), x, zc + 0.5 + 0.225 - 0.1, "-z", jitter="x")
    r.put("chair_w", chair(), -1.0 - 0.225 + 0.1, zc, "+x", jitter="z")
    r.put("chair_e", chair(), 1.0 + 0.225 - 0.1, zc, "-x", jitter="z")
    sb = r.against("sideboard", shelf_unit(1.6, 0.45, 0.85, 2, label="cabinet"), "n", along=0.0)
    hutch = r.against("china_cabinet", shelf_unit(1.0, 0.45, 2.0, 5), "w", along=-0.6)
    r.against("bar_cart", table(0.8, 0.45, 0.85), "e", along=-1.0)
    r.put("plant", plant(), 2.12, 1.92, jitter="")
    r.put("floor_lamp", floor_lamp(), -2.15, 1.95, jitter="")
    r.against("wall_shelf", wall_shelf(1.2, 0.25, 1.6), "s", along=0.3, gap=0.0)
    r.put("rug", rug(2.8, 2.0), 0.0, zc, jitter="")
    r.start(0.0, -1.2, (0.8, 0.2))
    r.start(1.5, 1.3, (0.4, 0.4))
    r.start(-1.3, 1.4, (0.4, 0.3))
    r.goal(t, "under", "under_table")
    r.goal(t, "on", "on_table")
    r.goal(sb, "level0", "inside_cabinet")
    r.goal(hutch, "level4", "high_shelf")
    r.goal(hutch, "span1", "low_shelf")
    return r.build()


def _kitchen(seed: int) -> Scene:
    r = _Room("kitchen", 4.4, 3.6, seed)  # x [-2.2, 2.2], z [-1.8, 1.8]
    # one run along the north wall, 1 cm apart: fridge, counter, stove, sink counter, open base
    r.against("fridge", box_appliance(0.8, 0.7, 1.8, "fridge"), "n", along=-1.77, gap=0.03, jitter=False)
    ca = r.put("counter_left", counter(1.0), -0.86, -1.8 + 0.3, jitter="")
    r.put("stove", box_appliance(0.76, 0.6, 0.9, "stove"), 0.03, -1.8 + 0.3, jitter="")
    r.put("counter_sink", counter(1.0, hole=(-0.3, 0.3, -0.2, 0.2)), 0.92, -1.8 + 0.3, jitter="")
    r.put("sink", basin(0.6, 0.4, 0.22), 0.92, -1.8 + 0.3, y=0.9 - 0.22, jitter="")
    ob = r.put("counter_open", counter(0.7, open_levels=2), 1.78, -1.8 + 0.3, jitter="")
    r.put("microwave", box_appliance(0.5, 0.38, 0.3, "appliance"), 1.78, -1.8 + 0.22, y=0.9, jitter="x")
    uc = r.against("upper_cabinet_l", wall_cabinet(1.0), "n", along=-0.86, gap=0.0, y=1.45, jitter=False)
    r.against("upper_cabinet_r", wall_cabinet(1.0), "n", along=0.92, gap=0.0, y=1.45, jitter=False)
    isl = r.put("island", counter(1.6, 0.8, open_levels=2), 0.0, 0.35, "-z", jitter="x")
    pantry = r.against("pantry", shelf_unit(0.8, 0.45, 2.1, 6), "w", along=0.9)
    r.against("bin", basket(0.18, 0.45), "e", along=0.9)
    r.put("stool_0", stool(), -0.35, 1.05, jitter="x")
    r.put("stool_1", stool(), 0.35, 1.05, jitter="x")
    r.start(0.3, -0.55, (0.8, 0.3))
    r.start(1.3, 0.3, (0.2, 0.5))
    r.start(-1.1, 1.35, (0.3, 0.2))
    r.goal(ca, "back", "on_counter")
    r.goal(uc, "level0", "inside_cabinet")
    r.goal(ob, "level0", "inside_cabinet")
    r.goal(isl, "level0", "low_shelf")
    r.goal(pantry, "level5", "high_shelf")
    return r.build()


def _laundry_room(seed: int) -> Scene:
    r = _Room("laundry_room", 3.4, 3.0, seed)  # x [-1.7, 1.7], z [-1.5, 1.5]
    r.against("washer", box_appliance(0.6, 0.65, 0.85, "washer"), "n", along=-0.95, gap=0.05)
    r.against("dryer", box_appliance(0.6, 0.65, 0.85, "dryer"), "n", along=-0.3, gap=0.05)
    sh = r.against("wall_shelf", wall_shelf(1.3, 0.4, 1.5), "n", along=-0.62, gap=0.0)
    us = r.against("utility_sink", utility_sink(), "n", along=0.55)
    tc = r.against("tall_cabinet", shelf_unit(0.6, 0.5, 2.0, 4, label="cabinet"), "e", along=-0.45)
    ft = r.against("folding_table", table(1.2, 0.6, 0.9), "s", along=0.4)
    bk = r.put("basket_0", basket(0.22, 0.45), -1.35, 1.1, jitter="")
    r.put("basket_1", basket(0.2, 0.4), -0.55, 1.2, jitter="")
    r.against("drying_rack", clothes_rack(1.0, 0.45, 1.3), "w", along=-0.05)
    r.put("water_heater", _Piece("appliance", _cyl(0, 0, 0.27, 0, 1.5), 0.54, 0.54), 1.35, 1.15, jitter="")
    r.start(0.2, 0.2, (0.5, 0.4))
    r.start(-0.75, 0.35, (0.3, 0.3))
    r.goal(sh, "on", "high_shelf")
    r.goal(us, "inside", "inside_container")
    r.goal(bk, "inside", "inside_container")
    r.goal(tc, "level0", "inside_cabinet")
    r.goal(ft, "under", "under_table")
    return r.build()


def _laundry_closet(seed: int) -> Scene:
    r = _Room("laundry_closet", 3.0, 2.4, seed)  # x [-1.5, 1.5], z [-1.2, 1.2]
    r.against("washer", box_appliance(0.6, 0.65, 0.85, "washer"), "n", along=-1.0, gap=0.05)
    r.against("dryer", box_appliance(0.6, 0.65, 0.85, "dryer"), "n", along=-1.0, gap=0.05, y=0.86)
    hs = r.against("high_shelf", wall_shelf(0.8, 0.3, 1.8), "w", along=0.05, gap=0.0)
    lc = r.against("linen_cabinet", shelf_unit(0.8, 0.45, 2.0, 5, label="cabinet"), "n", along=-0.1)
    r.against("broom_cabinet", cabinet(0.5, 0.5, 2.0), "n", along=0.65)
    fc = r.against("folding_counter", counter(1.2, 0.55, 0.9), "s", along=-0.6)
    hp = r.put("hamper", basket(0.22, 0.55), 1.2, 0.9, jitter="")
    r.put("step_stool", cabinet(0.4, 0.3, 0.25, label="bench"), 0.4, 1.0, "-z", jitter="x")
    r.against("drying_rack", wall_rack(0.7, 0.1, 1.1, 1.5), "e", along=-0.6, gap=0.0)
    r.start(0.1, 0.1, (0.6, 0.2))
    r.start(-0.6, 0.15, (0.3, 0.2))
    r.goal(hs, "on", "high_shelf")
    r.goal(lc, "level0", "low_shelf")
    r.goal(lc, "level4", "high_shelf")
    r.goal(fc, "back", "on_counter")
    r.goal(hp, "inside", "inside_container")
    return r.build()


def _living_room(seed: int) -> Scene:
    r = _Room("living_room", 5.2, 4.4, seed)  # x [-2.6, 2.6], z [-2.2, 2.2]
    so = r.put("sofa", sofa(2.2, 0.9), 0.0, 0.85, "-z", jitter="x")
    ct = r.put("coffee_table", table(1.1, 0.55, 0.42), 0.0, -0.15, jitter="x")
    st = r.against("tv_stand", shelf_unit(1.6, 0.45, 0.5, 2, label="tv_stand"), "n", along=0.0)
    tvp = r.put("tv", tv(1.2, 0.7), 0.0, -2.2 + 0.02 + 0.3, y=0.5, jitter="")
    r.put("armchair", sofa(0.85, 0.85, label="chair"), -1.9, -0.25, "+x", jitter="z")
    bs = r.against("bookshelf", shelf_unit(1.0, 0.35, 2.0, 5), "e", along=-1.0)
    sd = r.put("side_table", table(0.5, 0.5, 0.55), 1.45, 0.85, jitter="")
    r.put("floor_lamp", floor_lamp(), -2.35, 1.95, jitter="")
    r.put("plant", plant(), 2.3, -1.9, jitter="")
    r.against("console", cabinet(1.2, 0.35, 0.8), "n", along=-1.75)
    r.put("rug", rug(2.4, 1.6), 0.0, 0.0, jitter="")
    r.start(-0.9, 1.75, (0.6, 0.2), (-45, 45))
    r.start(1.6, -0.5, (0.4, 0.5))
    r.goal(ct, "under", "under_table")
    r.goal(so, "behind_low", "behind")
    r.goal(tvp, "behind", "behind")
    r.goal(st, "level0", "inside_cabinet")
    r.goal(bs, "level4", "high_shelf")
    r.goal(bs, "level0", "low_shelf")
    r.goal(sd, "under", "under_table")
    return r.build()


def _media_room(seed: int) -> Scene:
    r = _Room("media_room", 6.4, 5.2, seed)  # x [-3.2, 3.2], z [-2.6, 2.6]
    so = r.put("sofa", sofa(2.6, 1.0), 0.0, 0.6, "-z", jitter="x")
    r.put("loveseat", sofa(1.8, 0.9), -2.7, -0.3, "+x", jitter="z")
    ct = r.put("coffee_table", table(1.2, 0.6, 0.42), 0.0, -0.4, jitter="x")
    st = r.against("tv_stand", shelf_unit(2.0, 0.5, 0.5, 2, label="tv_stand"), "n", along=0.0)
    tvp = r.put("tv", tv(1.8, 1.0), 0.0, -2.6 + 0.02 + 0.3, y=0.5, jitter="")
    r.against("speaker_l", cabinet(0.3, 0.3, 1.1, label="speaker"), "n", along=-1.4, gap=0.1)
    r.against("speaker_r", cabinet(0.3, 0.3, 1.1, label="speaker"), "n", along=1.4, gap=0.1)
    ba = r.against("bookshelf_a", shelf_unit(1.0, 0.38, 2.0, 5), "e", along=-1.7)
    bb = r.against("bookshelf_b", shelf_unit(1.0, 0.38, 2.0, 5), "e", along=-0.6)
    bar = r.against("bar_counter", counter(1.8, 0.55, 1.0), "s", along=1.9)
    r.against("bar_cabinet", wall_cabinet(1.2, 0.3, 0.7), "s", along=1.9, gap=0.0, y=1.5)
    gc = r.against("game_cabinet", shelf_unit(0.8, 0.45, 0.6, 2, label="cabinet"), "s", along=-1.9)
    sd = r.put("side_table", table(0.5, 0.5, 0.55), 1.75, 0.6, jitter="")
    r.put("floor_lamp", floor_lamp(), -2.9, 1.2, jitter="")
    r.put("plant", plant(), -2.9, -2.3, jitter="")
    r.put("ottoman", cabinet(0.6, 0.6, 0.42, label="bench"), 1.3, -0.7, jitter="xz")
    r.put("rug", rug(3.0, 2.0), 0.0, 0.0, jitter="")
    r.start(-0.5, 1.55, (0.8, 0.2), (-45, 45))
    r.start(2.25, -1.0, (0.3, 0.5))
    r.start(-1.5, -1.3, (0.5, 0.4))
    r.goal(tvp, "behind", "behind")
    r.goal(st, "level0", "inside_cabinet")
    r.goal(ct, "under", "under_table")
    r.goal(so, "behind_low", "behind")
    r.goal(ba, "level4", "high_shelf")
    r.goal(bb, "level0", "low_shelf")
    r.goal(bar, "back", "on_counter")
    r.goal(gc, "level1", "inside_cabinet")
    r.goal(sd, "under", "under_table")
    return r.build()


_BUILDERS: dict[str, Callable[[int], Scene]] = {
    "bathroom": _bathroom, "bedroom": _bedroom, "clothes_closet": _clothes_closet,
    "dining_room": _dining_room, "kitchen": _kitchen, "laundry_room": _laundry_room,
    "laundry_closet": _laundry_closet, "living_room": _living_room, "media_room": _media_room,
}


def build_scene(scene_id: str, seed: int = 0) -> Scene:
    """Build one of ``SCENE_IDS`` in memory (deterministic given ``seed``)."""
    if scene_id not in _BUILDERS:
        raise KeyError(f"unknown scene {scene_id!r}; expected one of {', '.join(SCENE_IDS)}")
    return _BUILDERS[scene_id](seed)


def build_all_scenes(out_dir: str | Path, seed: int = 0, scene_ids=None,
                     progress: ProgressFn | None = None) -> list[Path]:
    """Build scenes and write ``<out_dir>/<scene_id>/scene.glb`` + ``regions.json`` for each.

    scene_ids: subset of ``SCENE_IDS`` (default all, in that order). Returns the scene folders.
    """
    ids = list(SCENE_IDS if scene_ids is None else scene_ids)
    unknown = [s for s in ids if s not in _BUILDERS]
    if unknown:
        raise KeyError(f"unknown scene(s) {unknown}; expected some of {', '.join(SCENE_IDS)}")
    out_dir = Path(out_dir)
    dirs = []
    for k, sid in enumerate(ids):
        report(progress, k, len(ids), sid)
        dirs.append(save_scene(build_scene(sid, seed), out_dir / sid))
    report(progress, len(ids), len(ids), "scenes")
    return dirs
