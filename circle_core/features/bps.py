"""Basis Point Set scene encoding (paper Sec. 4, "Scene Encoding"; Prokudin et al. 2019).

Per frame t of the initialized motion, with scene point cloud S:

- interaction features d(M_t, S): for each of the K = 699 sampled body vertices, the vector from
  the vertex to its nearest scene point, (K, 3);
- geometry features d(B_t, S): the same for 1024 fixed points B_t filling a cylinder of radius
  0.6 m and height 2 m standing on the floor (y from 0 to 2 m: our world is Y up) under the root's
  horizontal position, (1024, 3).

Concatenated they are (1723, 3) a frame; the model's BPS MLP maps them to F_t in R^256. The
cylinder basis is drawn once from a fixed seed (r = R sqrt(U), theta ~ U(0, 2 pi), y ~ U(0, h),
uniform in the volume) and lives in the sequence's canonical frame, so cell i always sits at the
same place relative to the start heading. GOAL's "BPS of the goal's surroundings" uses a ball
basis (Gaussian direction, radius R U^(1/3)) centred on the goal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from circle_core.features.nn import PointIndex

NUM_CYLINDER_POINTS = 1024  # paper: 1024 points sampled from the cylinder's volume
CYLINDER_RADIUS_M = 0.6     # paper: r = 0.6 m
CYLINDER_HEIGHT_M = 2.0     # paper: h = 2 m


@dataclass(frozen=True)
class BPSConfig:
    num_cylinder_points: int = NUM_CYLINDER_POINTS  # paper: 1024
    cylinder_radius_m: float = CYLINDER_RADIUS_M    # paper: 0.6 m
    cylinder_height_m: float = CYLINDER_HEIGHT_M    # paper: 2 m
    basis_seed: int = 0                             # the basis is fixed for a whole dataset
    goal_ball_points: int = 1024                    # GOAL baseline: basis around the goal
    goal_ball_radius_m: float = 1.0                 # GOAL baseline: its "surroundings"


def cylinder_basis(n: int = NUM_CYLINDER_POINTS, radius_m: float = CYLINDER_RADIUS_M,
                   height_m: float = CYLINDER_HEIGHT_M, seed: int = 0) -> np.ndarray:
    """Points uniform in the volume of an upright cylinder on the floor.

    Returns:
        (n, 3) float32 metres, relative to the centre of the cylinder's base: x, z within
        ``radius_m`` of 0, y in [0, height_m].
    """
    rng = np.random.default_rng(seed)
    r = radius_m * np.sqrt(rng.random(n))
    theta = rng.random(n) * 2.0 * np.pi
    y = rng.random(n) * height_m
    return np.stack([r * np.cos(theta), y, r * np.sin(theta)], axis=1).astype(np.float32)


def ball_basis(n: int = 1024, radius_m: float = 1.0, seed: int = 0) -> np.ndarray:
    """Points uniform in a ball (the BPS reference basis): (n, 3) float32 metres about the centre."""
    rng = np.random.default_rng(seed)
    d = rng.standard_normal((n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return (d * radius_m * rng.random((n, 1)) ** (1.0 / 3.0)).astype(np.float32)


def cylinder_points(root_xz: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """The cylinder basis placed under each frame's root.

    Args:
        root_xz: (T, 2) metres, the root's horizontal position (x, z) per frame.
        basis: (P, 3) from :func:`cylinder_basis`, same frame orientation as root_xz.
    Returns:
        (T, P, 3) metres; the cylinder stands on y = 0.
    """
    centre = np.zeros((len(root_xz), 1, 3), dtype=np.float32)
    centre[:, 0, 0] = root_xz[:, 0]
    centre[:, 0, 2] = root_xz[:, 1]
    return centre + basis[None].astype(np.float32)


def nearest_deltas(queries: np.ndarray, index: PointIndex) -> tuple[np.ndarray, np.ndarray]:
    """d(Q, S): nearest scene point minus query, for any batch of queries.

    Args:
        queries: (..., 3) metres, the index's frame.
        index: the scene cloud S.
    Returns:
        deltas (..., 3) float32 metres and nearest indices (...) into S.
    """
    flat = queries.reshape(-1, 3)
    nearest, idx = index.nearest_points(flat)
    return (nearest - flat).astype(np.float32).reshape(queries.shape), idx.reshape(queries.shape[:-1])


def bps_frame_features(body_vertices: np.ndarray, cylinder: np.ndarray, index: PointIndex
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The paper's BPS features of every frame.

    Args:
        body_vertices: (T, K, 3) metres, the K sampled vertices of the initialized bodies M_t.
        cylinder: (T, P, 3) metres, the cylinder points B_t (:func:`cylinder_points`).
        index: the scene cloud S, same frame.
    Returns:
        features (T, K + P, 3) float32 metres (vertex deltas first, then cylinder deltas), and
        (T, P) int64 indices of the cylinder points' nearest scene points N_t (for PointNet++).
    """
    queries = np.concatenate([body_vertices, cylinder], axis=1).astype(np.float32)
    deltas, idx = nearest_deltas(queries, index)
    return deltas, idx[:, body_vertices.shape[1]:]


__all__ = ["BPSConfig", "NUM_CYLINDER_POINTS", "CYLINDER_RADIUS_M", "CYLINDER_HEIGHT_M",
           "cylinder_basis", "ball_basis", "cylinder_points", "nearest_deltas",
           "bps_frame_features"]
