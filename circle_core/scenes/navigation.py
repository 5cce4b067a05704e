"""Floor navigation: an occupancy grid of a scene's floor and shortest collision-free paths on it.

The grid covers the scene's x-z extent in square cells (default 5 cm). A cell is

- ``floor`` when an upward-facing surface at floor height (|y| <= ``floor_tol_m``) lies under its
  centre, eroded by the body radius (a body centred there stays on the floor);
- ``occupied`` when geometry between ``min_obstacle_height_m`` (things lower are stepped over:
  rugs, thresholds) and ``max_obstacle_height_m`` (things higher clear the head) overlaps it;
- ``navigable`` when it is floor and its centre is farther than ``body_radius_m`` plus half a cell
  diagonal from any such geometry, so every point of a navigable cell keeps a body radius of
  clearance (a walker following a path through navigable cells never touches furniture).

Footprints are computed exactly from the triangles (clipped to the height band, projected onto the
floor and unioned with shapely), so thin vertical panels and open shelves count. Paths come from
Dijkstra on the 8-connected navigable cells (scipy.sparse.csgraph), with no corner cutting, then
shortened by line-of-sight shortcuts checked cell-exactly.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
import shapely
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree
from trimesh.intersections import slice_faces_plane

from circle_core.errors import NavigationError

if TYPE_CHECKING:
    from circle_core.scenes.scene import Scene


@dataclass(frozen=True)
class GridConfig:
    """How the floor is rasterised. Heights in metres above the floor (y = 0)."""

    resolution_m: float = 0.05  # cell size
    body_radius_m: float = 0.25  # half shoulder breadth of a ~1.75 m adult (0.45 m) + margin
    min_obstacle_height_m: float = 0.05  # lower geometry (rugs, floor) is stepped over
    max_obstacle_height_m: float = 1.8  # higher geometry (upper cabinets' tops) clears the head
    floor_tol_m: float = 0.05  # upward faces within this of y = 0 are floor
    margin_m: float = 0.1  # grid extends this far beyond the scene bounds


@dataclass
class OccupancyGrid:
    """A floor grid. Cell (i, j) covers x in [x0 + i*res, x0 + (i+1)*res), z likewise with j.

    origin_xz: (2,) metres, world x/z of the grid corner; occupied/floor/navigable: (nx, nz) bool.
    """

    origin_xz: np.ndarray
    resolution_m: float
    occupied: np.ndarray
    floor: np.ndarray
    navigable: np.ndarray
    config: GridConfig = field(default_factory=GridConfig)
    scene_id: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        return self.navigable.shape

    def cell_of(self, xz: np.ndarray) -> np.ndarray:
        """(N, 2) int cell indices of world points xz (N, 2) metres (may be out of bounds)."""
        xz = np.asarray(xz, dtype=np.float64).reshape(-1, 2)
        return np.floor((xz - self.origin_xz) / self.resolution_m).astype(np.int64)

    def center_of(self, ij: np.ndarray) -> np.ndarray:
        """(N, 2) world x/z metres of cell centres for indices ij (N, 2)."""
        return self.origin_xz + (np.asarray(ij, dtype=np.float64) + 0.5) * self.resolution_m

    def in_bounds(self, ij: np.ndarray) -> np.ndarray:
        ij = np.asarray(ij).reshape(-1, 2)
        return (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < self.shape[0]) & (ij[:, 1] < self.shape[1])

    def is_navigable(self, xz: np.ndarray) -> np.ndarray:
        """(N,) bool: the points xz (N, 2) metres lie in navigable cells."""
        ij = self.cell_of(xz)
        ok = self.in_bounds(ij)
        out = np.zeros(len(ij), dtype=bool)
        out[ok] = self.navigable[ij[ok, 0], ij[ok, 1]]
        return out

    @cached_property
    def navigable_cells(self) -> np.ndarray:
        """(M, 2) int indices of navigable cells (row-major order)."""
        return np.argwhere(self.navigable)

    @cached_property
    def _tree(self) -> cKDTree:
        return cKDTree(self.center_of(self.navigable_cells))

    @cached_property
    def components(self) -> np.ndarray:
        """(nx, nz) int: 8-connected component id of each navigable cell (0 = not navigable)."""
        labels, _ = ndimage.label(self.navigable, structure=np.ones((3, 3), dtype=bool))
        return labels

    def component_of(self, xz: np.ndarray) -> np.ndarray:
        """(N,) component ids of points xz (N, 2); 0 where not navigable."""
        ij = self.cell_of(xz)
        ok = self.in_bounds(ij)
        out = np.zeros(len(ij), dtype=np.int64)
        out[ok] = self.components[ij[ok, 0], ij[ok, 1]]
        return out

    def distance_to_navigable(self, xz: np.ndarray) -> np.ndarray:
        """(N,) metres from points xz (N, 2) to the nearest navigable cell centre (inf if none)."""
        xz = np.asarray(xz, dtype=np.float64).reshape(-1, 2)
        if len(self.navigable_cells) == 0:
            return np.full(len(xz), np.inf)
        d, _ = self._tree.query(xz)
        return d

    def navigable_within(self, xz: np.ndarray, radius_m: float) -> np.ndarray:
        """(K, 2) int indices of navigable cells whose centres are within radius_m of xz (2,)."""
        if len(self.navigable_cells) == 0:
            return np.zeros((0, 2), dtype=np.int64)
        idx = self._tree.query_ball_point(np.asarray(xz, dtype=np.float64).reshape(2), radius_m)
        return self.navigable_cells[np.asarray(sorted(idx), dtype=np.int64)].reshape(-1, 2)

    @cached_property
    def _graph(self) -> tuple[csr_matrix, np.ndarray]:
        """8-connected graph over navigable cells (edge weights in metres) and the cell -> node
        index map; a diagonal step needs both orthogonal neighbours free (no corner cutting)."""
        nav = self.navigable
        nx, nz = nav.shape
        node = np.full(nav.shape, -1, dtype=np.int64)
        ii, jj = np.nonzero(nav)
        node[ii, jj] = np.arange(len(ii))
        rows, cols, wts = [], [], []
        for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
            ti, tj = ii + di, jj + dj
            inb = (ti < nx) & (tj >= 0) & (tj < nz)
            a_i, a_j, b_i, b_j = ii[inb], jj[inb], ti[inb], tj[inb]
            ok = nav[b_i, b_j]
            if di and dj:
                ok &= nav[b_i, a_j] & nav[a_i, b_j]
            rows.append(node[a_i[ok], a_j[ok]])
            cols.append(node[b_i[ok], b_j[ok]])
            wts.append(np.full(int(ok.sum()), np.hypot(di, dj) * self.resolution_m))
        r, c, w = np.concatenate(rows), np.concatenate(cols), np.concatenate(wts)
        n = len(ii)
        g = csr_matrix((np.concatenate([w, w]), (np.concatenate([r, c]), np.concatenate([c, r]))),
                       shape=(n, n))
        return g, node


def build_occupancy_grid(scene: "Scene", config: GridConfig = GridConfig()) -> OccupancyGrid:
    """Rasterise the scene's floor and obstacles (see module docstring) into an OccupancyGrid."""
    res = config.resolution_m
    lo, hi = scene.mesh.bounds
    origin = np.array([lo[0], lo[2]]) - config.margin_m
    extent = np.array([hi[0], hi[2]]) + config.margin_m - origin
    nx, nz = np.maximum(1, np.ceil(extent / res).astype(int))
    ii, jj = np.meshgrid(np.arange(nx), np.arange(nz), indexing="ij")
    cx = origin[0] + (ii + 0.5) * res
    cz = origin[1] + (jj + 0.5) * res

    obstacle = _obstacle_footprint(scene, config)
    floor_geom = _floor_footprint(scene, config)
    r = config.body_radius_m
    half_diag = res * np.sqrt(0.5)
    if obstacle.is_empty:
        occupied = np.zeros((nx, nz), dtype=bool)
        blocked = occupied
    else:
        # a cell overlaps the footprint iff its centre lies in the footprint grown by a half cell
        # (mitred: a square's Minkowski sum for axis-aligned edges)
        occ_geom = shapely.buffer(obstacle, res / 2, join_style="mitre")
        shapely.prepare(occ_geom)
        occupied = shapely.contains_xy(occ_geom, cx, cz)
        blk_geom = shapely.buffer(obstacle, r + half_diag, quad_segs=8)
        shapely.prepare(blk_geom)
        blocked = shapely.contains_xy(blk_geom, cx, cz)
    if floor_geom.is_empty:
        floor = np.zeros((nx, nz), dtype=bool)
    else:
        fl = shapely.buffer(floor_geom, -r)
        shapely.prepare(fl)
        floor = shapely.contains_xy(fl, cx, cz)
    navigable = floor & ~blocked
    return OccupancyGrid(origin, res, occupied, floor, navigable, config, scene.scene_id)


def occupancy_grid(scene: "Scene", config: GridConfig = GridConfig()) -> OccupancyGrid:
    """``build_occupancy_grid`` cached on the scene (per config)."""
    key = ("occupancy_grid", config)
    if key not in scene.cache:
        scene.cache[key] = build_occupancy_grid(scene, config)
    return scene.cache[key]


def _obstacle_footprint(scene: "Scene", config: GridConfig):
    """Union of all triangles' parts within the obstacle height band, projected onto x-z."""
    pieces = []
    for obj in scene.objects.values():
        v, f = obj.mesh.vertices, obj.mesh.faces
        if v[:, 1].max() < config.min_obstacle_height_m or v[:, 1].min() > config.max_obstacle_height_m:
            continue
        v, f = slice_faces_plane(v, f, np.array([0.0, 1.0, 0.0]),
                                 np.array([0.0, config.min_obstacle_height_m, 0.0]))[:2]
        if len(f):
            v, f = slice_faces_plane(v, f, np.array([0.0, -1.0, 0.0]),
                                     np.array([0.0, config.max_obstacle_height_m, 0.0]))[:2]
        if len(f):
            pieces.append(_project_union(v[f][:, :, [0, 2]]))
    return shapely.union_all(pieces) if pieces else shapely.Polygon()


def _floor_footprint(scene: "Scene", config: GridConfig):
    """Union of upward-facing triangles at floor height, projected onto x-z."""
    pieces = []
    for obj in scene.objects.values():
        m = obj.mesh
        tri = m.triangles
        up = (m.face_normals[:, 1] > 0.9) & np.all(np.abs(tri[:, :, 1]) <= config.floor_tol_m, axis=1)
        if up.any():
            pieces.append(_project_union(tri[up][:, :, [0, 2]]))
    return shapely.union_all(pieces) if pieces else shapely.Polygon()


def _project_union(tri2d: np.ndarray):
    """Union of 2-D triangles (M, 3, 2); degenerate ones (vertical faces) stay as segments."""
    hulls = shapely.convex_hull(shapely.multipoints(tri2d))
    return shapely.union_all(hulls)


def nearest_free(grid: OccupancyGrid, xz: np.ndarray) -> np.ndarray:
    """The nearest navigable point to xz (2,) metres: xz itself if navigable, else the nearest
    navigable cell centre. Raises NavigationError when the grid has no navigable cell."""
    xz = np.asarray(xz, dtype=np.float64).reshape(2)
    if grid.is_navigable(xz[None])[0]:
        return xz.copy()
    if len(grid.navigable_cells) == 0:
        raise NavigationError(None, f"scene {grid.scene_id!r} has no navigable floor")
    _, k = grid._tree.query(xz)
    return grid.center_of(grid.navigable_cells[k][None])[0]


def segment_is_clear(grid: OccupancyGrid, a_xz: np.ndarray, b_xz: np.ndarray) -> bool:
    """Whether every cell the segment a->b (metres) passes through is navigable (cell-exact)."""
    cells = _segment_cells(grid, np.asarray(a_xz, float), np.asarray(b_xz, float))
    if not grid.in_bounds(cells).all():
        return False
    return bool(grid.navigable[cells[:, 0], cells[:, 1]].all())


def _segment_cells(grid: OccupancyGrid, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K, 2) indices of all cells the segment a->b crosses.

    The segment's crossings with grid lines split it into pieces, each inside one cell; the
    midpoint of each piece names that cell (exact except for passing precisely through corners).
    """
    pa = (a - grid.origin_xz) / grid.resolution_m
    pb = (b - grid.origin_xz) / grid.resolution_m
    d = pb - pa
    ts = [np.array([0.0, 1.0])]
    for k in range(2):
        if abs(d[k]) > 1e-12:
            lo, hi = sorted((pa[k], pb[k]))
            lines = np.arange(np.ceil(lo), np.floor(hi) + 1)
            ts.append((lines - pa[k]) / d[k])
    t = np.unique(np.clip(np.concatenate(ts), 0.0, 1.0))
    mids = (t[:-1] + t[1:]) / 2 if len(t) > 1 else t
    pts = pa[None] + mids[:, None] * d[None]
    return np.unique(np.floor(pts).astype(np.int64), axis=0)


def shortest_path(grid: OccupancyGrid, start_xz: np.ndarray, goal_xz: np.ndarray) -> np.ndarray:
    """A short collision-free floor path from start_xz to goal_xz.

    start_xz, goal_xz: (2,) metres, world x/z; both must lie in navigable cells (use
    ``nearest_free`` to snap). Returns (N, 2) waypoints in metres, first = start, last = goal;
    every segment passes through navigable cells only, so a body of ``body_radius_m`` centred on
    the path clears all furniture. Raises NavigationError when either end is not navigable or no
    path connects them.
    """
    start = np.asarray(start_xz, dtype=np.float64).reshape(2)
    goal = np.asarray(goal_xz, dtype=np.float64).reshape(2)
    for name, p in (("start", start), ("goal", goal)):
        if not grid.is_navigable(p[None])[0]:
            raise NavigationError(None, f"{name} {p.round(3).tolist()} is not on navigable floor "
                                        f"of scene {grid.scene_id!r} (snap it with nearest_free)")
    if segment_is_clear(grid, start, goal):
        return np.stack([start, goal])
    graph, node = grid._graph
    si, sj = grid.cell_of(start[None])[0]
    gi, gj = grid.cell_of(goal[None])[0]
    s, g = node[si, sj], node[gi, gj]
    dist, pred = dijkstra(graph, indices=s, return_predecessors=True)
    if not np.isfinite(dist[g]):
        raise NavigationError(None, f"no floor path from {start.round(3).tolist()} to "
                                    f"{goal.round(3).tolist()} in scene {grid.scene_id!r}")
    chain = [g]
    while chain[-1] != s:
        chain.append(pred[chain[-1]])
    cells = grid.navigable_cells[np.asarray(chain[::-1])]
    pts = np.concatenate([start[None], grid.center_of(cells[1:-1]), goal[None]])
    return _shortcut(grid, pts)


def _shortcut(grid: OccupancyGrid, pts: np.ndarray) -> np.ndarray:
    """Greedy line-of-sight string pulling: from each kept waypoint jump to the farthest visible."""
    out = [pts[0]]
    i = 0
    n = len(pts)
    while i < n - 1:
        j = i + 1
        while j + 1 < n and segment_is_clear(grid, pts[i], pts[j + 1]):
            j += 1
        out.append(pts[j])
        i = j
    return np.stack(out)


def path_length_m(path_xz: np.ndarray) -> float:
    """Length in metres of a polyline (N, 2)."""
    return float(np.linalg.norm(np.diff(path_xz, axis=0), axis=1).sum())
