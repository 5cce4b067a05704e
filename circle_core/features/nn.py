"""Nearest-neighbour queries against a scene point cloud: a KD-tree on CPU, chunked cdist on GPU.

Both scene encodings are nearest-neighbour work: BPS needs the nearest scene point of every body
vertex and cylinder point per frame (1,723 queries a frame), PointNet++ interpolation the 3 nearest.
``PointIndex`` builds its structure once per scene and answers any number of queries:

- CPU, many queries: per-cell candidate lists on a voxel grid (``grid_nn.CellCandidates``, built
  once per scene and k, a few seconds), then a scan of a few tens of points per query. Plain
  cKDTree is slow on BPS's far-from-surface queries (25k-110k a CPU-second on studio scenes);
- CPU, few queries (or k > 4, or outside the grid): ``scipy.spatial.cKDTree`` (the BPS reference
  implementation's tool);
- CUDA: blocks of ``torch.cdist`` + ``topk`` (brute force, but a GPU does ~1e10 distance terms a
  second, and a block of queries never materialises more than ``max_block_terms`` distances).

All return exactly the same neighbours (ties aside); ``tests/test_features.py`` checks it and
``benchmarks/bench_training.py`` measures the query rate of each.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
import torch

from circle_core.errors import ConfigError

GRID_MAX_K = 4                 # larger k: candidate lists grow, the KD-tree answers instead
GRID_AFTER_QUERIES = 150_000  # "auto": build the grid once this many queries were asked (about
                              # when the KD-tree's time on far queries, 25k-110k/s, passes the
                              # grid's ~1-3 s build)

@dataclass
class Neighbours:
    """k nearest cloud points of each query.

    Attributes:
        distances: (M, k) float32 metres, ascending per row.
        indices: (M, k) int64 indices into the cloud.
    """

    distances: np.ndarray
    indices: np.ndarray


class PointIndex:
    """A point cloud ready for k-nearest-neighbour queries.

    Args:
        points: (N, 3) metres, any frame (queries must use the same one).
        device: "cpu" or a CUDA device.
        method: "auto" (on CPU: cKDTree, then the cell grid once ``GRID_AFTER_QUERIES`` queries
            were asked; on CUDA: chunked cdist), "grid" (always the cell grid for k <= 4),
            "kdtree" or "cdist".
        workers: CPU query threads (1 keeps to one core on a shared machine; -1 all).
        max_block_terms: cdist only, distances held at once per query block.
        cell_m: grid only, the cell side in metres (0.1: ~25-55 candidates a cell on the studio
            scenes; 0.05 has 5 a cell but 10x the cells and a 60x longer build).
    """

    def __init__(self, points: np.ndarray, device: str | torch.device = "cpu", method: str = "auto",
                 workers: int = 1, max_block_terms: int = 1 << 27, cell_m: float = 0.1):
        points = np.asarray(points, dtype=np.float32)
        if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
            raise ConfigError(None, f"a point cloud must be (N >= 1, 3), not {points.shape}",
                              where="PointIndex")
        self.points = points
        self.device = torch.device(device)
        self.workers = workers
        self.max_block_terms = max_block_terms
        if method not in ("auto", "grid", "kdtree", "cdist"):
            raise ConfigError(None, f"method must be 'auto', 'grid', 'kdtree' or 'cdist', not {method!r}",
                              where="PointIndex")
        if method == "auto":
            method = "auto-grid" if self.device.type == "cpu" else "cdist"
        self.method = method
        self.cell_m = float(cell_m)
        self._cells: dict = {}     # k -> grid_nn.CellCandidates, built on demand
        self._asked = 0            # queries asked so far ("auto" switches to the grid)
        if self.method != "cdist":
            from scipy.spatial import cKDTree

            self._tree = cKDTree(points.astype(np.float64))
        else:
            self._cloud = torch.as_tensor(points, device=self.device)

    def __len__(self) -> int:
        return len(self.points)

    def query(self, queries: np.ndarray, k: int = 1) -> Neighbours:
        """k nearest cloud points of each query.

        Args:
            queries: (M, 3) metres, the cloud's frame.
            k: neighbours per query, 1 <= k <= N.
        Returns:
            Neighbours with (M, k) distances and indices.
        """
        queries = np.asarray(queries, dtype=np.float32).reshape(-1, 3)
        if not 1 <= k <= len(self.points):
            raise ConfigError(None, f"k must be in [1, {len(self.points)}], not {k}", where="k")
        if len(queries) == 0:
            return Neighbours(np.zeros((0, k), np.float32), np.zeros((0, k), np.int64))
        if self.method == "cdist":
            return self._query_cdist(queries, k)
        self._asked += len(queries)
        use_grid = k <= GRID_MAX_K and (self.method == "grid" or (
            self.method == "auto-grid" and (k in self._cells or self._asked >= GRID_AFTER_QUERIES)))
        if not use_grid:
            return self._query_kdtree(queries, k)
        return self._query_grid(queries, k)

    def _query_kdtree(self, queries: np.ndarray, k: int) -> Neighbours:
        dist, idx = self._tree.query(queries.astype(np.float64), k=k, workers=self.workers)
        dist, idx = np.asarray(dist).reshape(len(queries), k), np.asarray(idx).reshape(len(queries), k)
        return Neighbours(dist.astype(np.float32), idx.astype(np.int64))

    def _query_grid(self, queries: np.ndarray, k: int) -> Neighbours:
        from circle_core.features.grid_nn import CellCandidates

        cells = self._cells.get(k)
        if cells is None:
            cells = self._cells[k] = CellCandidates(self.points, self._tree, k, cell_m=self.cell_m,
                                                    workers=self.workers)
        n_threads = (os.cpu_count() or 1) if self.workers == -1 else max(1, self.workers)
        if n_threads == 1 or len(queries) < 20_000:
            dist, idx, miss = cells.query(queries, k)
        else:  # the kernel releases the GIL: one chunk per thread
            parts = np.array_split(queries, n_threads)
            with ThreadPoolExecutor(n_threads) as pool:
                out = list(pool.map(lambda q: cells.query(q, k), parts))
            dist, idx, miss = (np.concatenate([o[j] for o in out]) for j in range(3))
        if miss.any():  # outside the grid (beyond the cloud's bounds + margin)
            far = self._query_kdtree(queries[miss], k)
            dist[miss], idx[miss] = far.distances, far.indices
        return Neighbours(dist.astype(np.float32), idx.astype(np.int64))

    def _query_cdist(self, queries: np.ndarray, k: int) -> Neighbours:
        q_all = torch.as_tensor(queries, device=self.device)
        step = max(1, self.max_block_terms // len(self._cloud))
        dists, idxs = [], []
        for s in range(0, len(q_all), step):
            q = q_all[s:s + step]
            d = torch.cdist(q, self._cloud)                                   # (m, N)
            _, ind = torch.topk(d, k, dim=1, largest=False, sorted=True)
            # cdist's matrix-product form loses float32 digits: recompute the k distances exactly
            val = torch.linalg.norm(self._cloud[ind] - q[:, None, :], dim=-1)
            val, order = torch.sort(val, dim=1)
            dists.append(val)
            idxs.append(torch.gather(ind, 1, order))
        return Neighbours(torch.cat(dists).cpu().numpy().astype(np.float32),
                          torch.cat(idxs).cpu().numpy().astype(np.int64))

    def nearest_points(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The nearest cloud point of each query: (M, 3) positions and (M,) indices."""
        nb = self.query(queries, k=1)
        idx = nb.indices[:, 0]
        return self.points[idx], idx


def brute_force_neighbours(points: np.ndarray, queries: np.ndarray, k: int = 1) -> Neighbours:
    """Reference k-NN by full distance matrix (numpy), for tests and the benchmark's anchor."""
    points = np.asarray(points, dtype=np.float64)
    queries = np.asarray(queries, dtype=np.float64)
    d = np.sqrt(((queries[:, None, :] - points[None, :, :]) ** 2).sum(-1))   # (M, N)
    part = np.argpartition(d, k - 1, axis=1)[:, :k] if k < d.shape[1] else np.tile(np.arange(d.shape[1]), (len(d), 1))
    order = np.argsort(np.take_along_axis(d, part, 1), axis=1, kind="stable")
    idx = np.take_along_axis(part, order, 1)
    return Neighbours(np.take_along_axis(d, idx, 1).astype(np.float32), idx.astype(np.int64))


__all__ = ["Neighbours", "PointIndex", "brute_force_neighbours"]
