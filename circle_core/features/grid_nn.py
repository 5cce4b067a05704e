"""Exact k-nearest-neighbour search for far queries against a static surface cloud: a voxel grid
whose every cell holds the only cloud points that can be the k nearest of a query inside it.

Why not plain ``cKDTree``: BPS queries are body vertices and cylinder points standing in free
space, 0.3-0.5 m (median) from the scene's surfaces. For those a KD-tree visits many leaves whose
split rectangles reach into the empty room; ``benchmarks/bench_training.py`` measured 25k-110k
queries per CPU-second on the studio's 50k-point scene clouds, i.e. about an hour of CPU for the
~230M queries of 1,000 sequences. Scenes are static and every sequence queries the same cloud, so
the work that depends only on the cloud is done once per scene here.

Build, per cell C (an axis-aligned box of side ``cell_m``):

1. competitors p'_1..p'_k: the k nearest cloud points of C's centre (cKDTree, once per cell);
2. R = max_j max_{q in C} |q - p'_j|: every query in C has its k nearest within R;
3. candidates = points p with min_{q in C} |q - p| <= R (the shell search runs over a bucket
   grid of the cloud) that are *not* excluded by every competitor, where p'_j excludes p when the
   whole box lies on p'_j's side of their bisector: min_{q in C} (|q - p|^2 - |q - p'_j|^2) > 0
   (a linear function of q, so its minimum over the box is at a corner). If all k competitors
   are closer than p everywhere in C, p is never among the k nearest of a query in C.

For a cell 0.5 m from a wall, step 3 keeps only the wall points under the cell (the bisector
planes of points further along the wall cut beside the box): tens of candidates instead of the
hundreds a 0.5 m shell holds. A query then scans its cell's list (float64, like cKDTree).
Queries outside the grid (which covers the cloud's bounds plus a margin) are flagged for the
caller's fallback. The result is exact: the same neighbours as brute force, ties aside
(``tests/test_features.py``).
"""

from __future__ import annotations

import numpy as np

# Slack in squared metres for the two pruning tests, so float64 rounding can only keep extra
# candidates (never drop a true neighbour); coordinates are metres of magnitude < 100.
_TOL_M2 = 1e-9

_KERNELS = None


def _kernels():
    """The jitted build and query kernels (compiled once per machine; numba caches them)."""
    global _KERNELS
    if _KERNELS is None:
        import numba

        jit = numba.njit(cache=True, nogil=True)
        _KERNELS = (jit(_build_cells), jit(_query_cells))
    return _KERNELS


def _build_cells(pts, order, bstart, origin, h, dims, comp, offsets, cap):
    """Candidate lists of every cell, one pass: returns the flat lists (int32); cell c's are
    ``[offsets[c], offsets[c + 1])`` (offsets (ncells + 1,) written here). ``cap``: first buffer size."""
    nx, ny, nz = dims[0], dims[1], dims[2]
    k = comp.shape[1]
    cand = np.empty(max(cap, 16), np.int32)
    total = 0
    offsets[0] = 0
    lo = np.empty(3)
    hi = np.empty(3)
    b0 = np.empty(3, np.int64)
    b1 = np.empty(3, np.int64)
    for ix in range(nx):
        for iy in range(ny):
            for iz in range(nz):
                c = (ix * ny + iy) * nz + iz
                lo[0] = origin[0] + ix * h
                lo[1] = origin[1] + iy * h
                lo[2] = origin[2] + iz * h
                for a in range(3):
                    hi[a] = lo[a] + h
                # R^2: the farthest any competitor gets from the box
                r2 = 0.0
                for j in range(k):
                    s = 0.0
                    for a in range(3):
                        d = max(abs(pts[comp[c, j], a] - lo[a]), abs(pts[comp[c, j], a] - hi[a]))
                        s += d * d
                    r2 = max(r2, s)
                r = np.sqrt(r2)
                for a in range(3):
                    b0[a] = max(0, int(np.floor((lo[a] - r - origin[a]) / h)))
                    b1[a] = min(dims[a] - 1, int(np.floor((hi[a] + r - origin[a]) / h)))
                for bx in range(b0[0], b1[0] + 1):
                    gx = max(0.0, origin[0] + bx * h - hi[0], lo[0] - (origin[0] + (bx + 1) * h))
                    for by in range(b0[1], b1[1] + 1):
                        gy = max(0.0, origin[1] + by * h - hi[1], lo[1] - (origin[1] + (by + 1) * h))
                        for bz in range(b0[2], b1[2] + 1):
                            gz = max(0.0, origin[2] + bz * h - hi[2], lo[2] - (origin[2] + (bz + 1) * h))
                            if gx * gx + gy * gy + gz * gz > r2 + _TOL_M2:
                                continue
                            b = (bx * ny + by) * nz + bz
                            for t in range(bstart[b], bstart[b + 1]):
                                p = order[t]
                                s = 0.0
                                for a in range(3):
                                    g = max(0.0, lo[a] - pts[p, a], pts[p, a] - hi[a])
                                    s += g * g
                                if s > r2 + _TOL_M2:
                                    continue
                                keep = False
                                for j in range(k):
                                    q = comp[c, j]
                                    # min over the box of |x - p|^2 - |x - q|^2, x = lo + u
                                    f = 0.0
                                    for a in range(3):
                                        dp = pts[p, a] - lo[a]
                                        dq = pts[q, a] - lo[a]
                                        f += dp * dp - dq * dq
                                        w = 2.0 * (dq - dp)
                                        if w < 0.0:
                                            f += w * h
                                    if f <= _TOL_M2:
                                        keep = True
                                        break
                                if keep:
                                    if total == cand.shape[0]:
                                        grown = np.empty(2 * cand.shape[0], np.int32)
                                        grown[:total] = cand[:total]
                                        cand = grown
                                    cand[total] = p
                                    total += 1
                offsets[c + 1] = total
    return cand[:total].copy()


def _query_cells(queries, pts, origin, h, dims, offsets, cand, k, out_d2, out_i, miss):
    """k nearest of each query from its cell's list; out_d2 squared metres, ascending."""
    ny, nz = dims[1], dims[2]
    cell = np.empty(3, np.int64)
    for m in range(queries.shape[0]):
        inside = True
        for a in range(3):
            v = np.floor((queries[m, a] - origin[a]) / h)
            if v < 0 or v >= dims[a]:
                inside = False
                break
            cell[a] = int(v)
        if not inside:
            miss[m] = True
            continue
        c = (cell[0] * ny + cell[1]) * nz + cell[2]
        for j in range(k):
            out_d2[m, j] = np.inf
            out_i[m, j] = -1
        for t in range(offsets[c], offsets[c + 1]):
            p = cand[t]
            d0 = pts[p, 0] - queries[m, 0]
            d1 = pts[p, 1] - queries[m, 1]
            d2 = pts[p, 2] - queries[m, 2]
            d = d0 * d0 + d1 * d1 + d2 * d2
            if d < out_d2[m, k - 1]:
                j = k - 1
                while j > 0 and out_d2[m, j - 1] > d:
                    out_d2[m, j] = out_d2[m, j - 1]
                    out_i[m, j] = out_i[m, j - 1]
                    j -= 1
                out_d2[m, j] = d
                out_i[m, j] = p


class CellCandidates:
    """The per-cell candidate lists of one cloud for k-nearest queries (k fixed at build).

    Args:
        points: (N, 3) float64 metres.
        tree: a ``scipy.spatial.cKDTree`` of ``points`` (for the cells' competitors).
        k: neighbours the lists answer (any k' <= k too, but smaller lists answer faster).
        cell_m: cell side, metres.
        margin_m: the grid covers the cloud's bounds grown by this much on every side.
        workers: cKDTree threads for the competitors.
    """

    def __init__(self, points: np.ndarray, tree, k: int, cell_m: float = 0.1, margin_m: float = 0.5,
                 workers: int = 1):
        build, _ = _kernels()
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        self.k = int(k)
        self.h = float(cell_m)
        lo = self.points.min(0) - margin_m
        hi = self.points.max(0) + margin_m
        self.dims = np.maximum(1, np.ceil((hi - lo) / self.h)).astype(np.int64)
        self.origin = lo
        nx, ny, nz = (int(v) for v in self.dims)
        ncells = nx * ny * nz
        # buckets: the cloud's points sorted by the cell they fall in (same grid)
        ijk = np.clip(np.floor((self.points - lo) / self.h).astype(np.int64), 0, self.dims - 1)
        bucket = (ijk[:, 0] * ny + ijk[:, 1]) * nz + ijk[:, 2]
        order = np.argsort(bucket, kind="stable").astype(np.int64)
        bstart = np.searchsorted(bucket[order], np.arange(ncells + 1)).astype(np.int64)
        gx, gy, gz = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
        centres = lo + (np.stack([gx.ravel(), gy.ravel(), gz.ravel()], 1) + 0.5) * self.h
        _, comp = tree.query(centres, k=self.k, workers=workers)
        comp = np.ascontiguousarray(np.asarray(comp, dtype=np.int64).reshape(ncells, self.k))
        self.offsets = np.zeros(ncells + 1, np.int64)
        self.cand = build(self.points, order, bstart, self.origin, self.h, self.dims, comp,
                          self.offsets, 48 * ncells)

    @property
    def mean_candidates(self) -> float:
        return float(len(self.cand)) / max(1, len(self.offsets) - 1)

    def query(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """k (<= the build's k) nearest of each query.

        Args:
            queries: (M, 3) metres.
        Returns:
            distances (M, k) float64 metres ascending, indices (M, k) int64, and miss (M,) bool:
            queries outside the grid, whose rows are left unset for the caller to fill.
        """
        _, query = _kernels()
        q = np.ascontiguousarray(queries, dtype=np.float64)
        d2 = np.zeros((len(q), k))
        idx = np.empty((len(q), k), np.int64)
        miss = np.zeros(len(q), bool)
        query(q, self.points, self.origin, self.h, self.dims, self.offsets, self.cand, int(k),
              d2, idx, miss)
        return np.sqrt(d2), idx, miss


__all__ = ["CellCandidates"]
