"""Farthest-point sampling: a fixed, well-spread subset of a point cloud.

Used for the body's K=699 skin vertices (the paper's sampled body vertices fed to the motion
models) and reusable for any point set (scene clouds, marker candidates). Deterministic: the same
points, count and seed always give the same indices.

No well-kept library in our stack ships it (trimesh/scipy do not; torch_cluster and open3d are heavy
native installs), and the greedy algorithm is a dozen lines of numpy, so it lives here.
"""

from __future__ import annotations

import numpy as np

from circle_core.errors import ConfigError


def farthest_point_sampling(points: np.ndarray, count: int, seed: int = 0,
                            candidates: np.ndarray | None = None) -> np.ndarray:
    """Greedy farthest-point sampling.

    Starts from one point drawn with ``seed``, then repeatedly adds the point farthest from
    the ones already chosen (Euclidean distance), so the subset covers the cloud evenly.

    Args:
        points: (N, 3) any units and frame (distances are taken as given).
        count: how many to pick, 1 <= count <= number of candidates.
        seed: seed of the first pick (``numpy.random.default_rng``).
        candidates: optional (M,) int indices into ``points`` to sample from (e.g. skin vertices
            only); default all of them.

    Returns:
        (count,) int64 indices into ``points`` (not into ``candidates``), in pick order, unique.
    """
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ConfigError(None, f"points must be (N, 3), not {points.shape}",
                          where="farthest_point_sampling")
    pool = (np.arange(len(points), dtype=np.int64) if candidates is None
            else np.asarray(candidates, dtype=np.int64).reshape(-1))
    if not 1 <= count <= len(pool):
        raise ConfigError(None, f"count must be in [1, {len(pool)}], not {count}",
                          where="farthest_point_sampling")
    cloud = points[pool]                                   # (M, 3)
    rng = np.random.default_rng(seed)
    chosen = np.empty(count, dtype=np.int64)               # positions in pool
    chosen[0] = rng.integers(len(pool))
    min_d2 = np.sum((cloud - cloud[chosen[0]]) ** 2, axis=1)  # (M,) squared distance to the subset
    for i in range(1, count):
        chosen[i] = int(np.argmax(min_d2))
        np.minimum(min_d2, np.sum((cloud - cloud[chosen[i]]) ** 2, axis=1), out=min_d2)
    return pool[chosen]


def coverage_distances(points: np.ndarray, sample_ids: np.ndarray) -> np.ndarray:
    """Distance from every point to its nearest sampled point.

    Args:
        points: (N, 3) same units as the result.
        sample_ids: (K,) int indices into ``points``.

    Returns:
        (N,) float64 distances (0 at the samples themselves).
    """
    from scipy.spatial import cKDTree

    points = np.asarray(points, dtype=np.float64)
    d, _ = cKDTree(points[np.asarray(sample_ids)]).query(points, k=1)
    return d
