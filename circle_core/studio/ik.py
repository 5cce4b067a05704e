"""Analytic inverse kinematics and small rotation helpers for the studio's actor (numpy).

Everything is batched over frames and expressed in the project's world frame (metres, Y up,
-Z forward, body right = +X at rest). Rotation matrices act on column vectors.

- :func:`rot_x` / :func:`rot_y` / :func:`rot_z`: elementary rotations for (N,) angles;
- :func:`yaw_matrix`: rotation about +Y for a heading angle (heading 0 faces -Z);
- :func:`frame_from_two_vectors` / :func:`align_two_vectors`: the rotation taking one
  (direction, pole) pair onto another, which fixes a bone's swing and twist together;
- :func:`two_bone_ik`: the law-of-cosines solve of a hip-knee-ankle or shoulder-elbow-wrist chain,
  returning the two bones' global rotations;
- :func:`local_from_global`: parent-relative rotations of a joint tree from global ones.

The chains here have two segments and a hinge in the middle, which has a closed form; a generic
iterative solver would be slower and less exact, and the final wrist error is refined on the real
body model anyway (``actor.refine_reach``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

# Below this a vector is treated as zero (metres or unit-free).
EPS = 1e-9


def _angles(theta) -> np.ndarray:
    return np.atleast_1d(np.asarray(theta, dtype=np.float64))


def rot_x(theta) -> np.ndarray:
    """Rotations about +X.

    Args:
        theta: (N,) radians (a scalar gives N = 1).
    Returns:
        (N, 3, 3) rotation matrices.
    """
    t = _angles(theta)
    c, s = np.cos(t), np.sin(t)
    m = np.zeros(t.shape + (3, 3))
    m[..., 0, 0] = 1.0
    m[..., 1, 1], m[..., 1, 2] = c, -s
    m[..., 2, 1], m[..., 2, 2] = s, c
    return m


def rot_y(theta) -> np.ndarray:
    """Rotations about +Y (up): (N,) radians -> (N, 3, 3)."""
    t = _angles(theta)
    c, s = np.cos(t), np.sin(t)
    m = np.zeros(t.shape + (3, 3))
    m[..., 1, 1] = 1.0
    m[..., 0, 0], m[..., 0, 2] = c, s
    m[..., 2, 0], m[..., 2, 2] = -s, c
    return m


def rot_z(theta) -> np.ndarray:
    """Rotations about +Z: (N,) radians -> (N, 3, 3)."""
    t = _angles(theta)
    c, s = np.cos(t), np.sin(t)
    m = np.zeros(t.shape + (3, 3))
    m[..., 2, 2] = 1.0
    m[..., 0, 0], m[..., 0, 1] = c, -s
    m[..., 1, 0], m[..., 1, 1] = s, c
    return m


def yaw_matrix(heading_rad) -> np.ndarray:
    """Rotation about +Y by the heading: heading 0 faces -Z, +pi/2 faces -X (turning left).

    Args:
        heading_rad: (N,) radians, counter-clockwise seen from above.
    Returns:
        (N, 3, 3).
    """
    return rot_y(heading_rad)


def heading_forward(heading_rad) -> np.ndarray:
    """Unit forward vectors of headings: (N,) radians -> (N, 3), ``(-sin h, 0, -cos h)``."""
    h = _angles(heading_rad)
    return np.stack([-np.sin(h), np.zeros_like(h), -np.cos(h)], axis=-1)


def heading_right(heading_rad) -> np.ndarray:
    """Unit right-hand vectors of headings: (N,) radians -> (N, 3), ``(cos h, 0, -sin h)``."""
    h = _angles(heading_rad)
    return np.stack([np.cos(h), np.zeros_like(h), -np.sin(h)], axis=-1)


def heading_of(direction: np.ndarray) -> np.ndarray:
    """Heading angle (radians) of horizontal directions: (..., 3) -> (...), inverse of heading_forward."""
    d = np.asarray(direction, dtype=np.float64)
    return np.arctan2(-d[..., 0], -d[..., 2])


def normalize(v: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    """Unit vectors along the last axis; near-zero rows become ``fallback`` (default +X)."""
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    out = v / np.maximum(n, EPS)
    if fallback is None:
        fallback = np.array([1.0, 0.0, 0.0])
    return np.where(n > EPS, out, np.broadcast_to(fallback, v.shape))


def frame_from_two_vectors(direction: np.ndarray, pole: np.ndarray) -> np.ndarray:
    """Orthonormal frames whose first column is ``direction`` and second lies toward ``pole``.

    Args:
        direction: (..., 3) any length (normalised here).
        pole: (..., 3) a second direction, not parallel to ``direction``; its component
            orthogonal to ``direction`` becomes the second axis.
    Returns:
        (..., 3, 3) rotation matrices with columns [d, p_perp, d x p_perp].
    """
    d = normalize(direction)
    p = pole - np.sum(pole * d, axis=-1, keepdims=True) * d
    # A pole parallel to the bone leaves the twist free: pick any perpendicular.
    alt = np.cross(d, np.array([0.0, 0.0, 1.0]))
    alt = np.where(np.linalg.norm(alt, axis=-1, keepdims=True) > 1e-6, alt,
                   np.cross(d, np.array([1.0, 0.0, 0.0])))
    p = normalize(np.where(np.linalg.norm(p, axis=-1, keepdims=True) > 1e-6, p, alt))
    return np.stack([d, p, np.cross(d, p)], axis=-1)


def align_two_vectors(dir_from: np.ndarray, pole_from: np.ndarray,
                      dir_to: np.ndarray, pole_to: np.ndarray) -> np.ndarray:
    """The rotation R with ``R @ dir_from ∥ dir_to`` and the pole planes matched.

    Args:
        dir_from, pole_from: (..., 3) the pair in the source pose (e.g. a rest bone and its bend
            direction).
        dir_to, pole_to: (..., 3) the pair to map onto.
    Returns:
        (..., 3, 3) ``F_to @ F_from^T``.
    """
    f0 = frame_from_two_vectors(dir_from, pole_from)
    f1 = frame_from_two_vectors(dir_to, pole_to)
    return f1 @ np.swapaxes(f0, -1, -2)


@dataclass
class TwoBoneSolution:
    """Result of :func:`two_bone_ik` (N frames).

    Attributes:
        upper_global: (N, 3, 3) global rotation of the upper bone's joint (hip / shoulder).
        lower_global: (N, 3, 3) global rotation of the middle joint (knee / elbow).
        mid: (N, 3) metres, world: the middle joint's position.
        end: (N, 3) metres, world: where the end joint lands (the target when reachable).
        reach_error: (N,) metres, |end - target| (0 when reachable).
    """

    upper_global: np.ndarray
    lower_global: np.ndarray
    mid: np.ndarray
    end: np.ndarray
    reach_error: np.ndarray


def two_bone_ik(root: np.ndarray, target: np.ndarray, rest_root: np.ndarray,
                rest_mid: np.ndarray, rest_end: np.ndarray, rest_pole: np.ndarray,
                pole: np.ndarray, max_extension: float = 0.999) -> TwoBoneSolution:
    """Solve a two-segment chain (hip-knee-ankle, shoulder-elbow-wrist) analytically.

    The chain's global rotations are those of a body whose joints' local rotations live in
    world-aligned rest frames (SMPL semantics): at rest both are identity. The middle joint bends
    toward ``pole``; each bone is aligned by matching (rest bone, rest pole) onto (new bone, pole),
    so the twist follows the pole and the middle joint acts as a hinge.

    Args:
        root: (N, 3) metres, world: the upper joint's position (given by its parents).
        target: (N, 3) metres, world: where the end joint should be.
        rest_root, rest_mid, rest_end: (3,) metres, the three joints in the rest pose.
        rest_pole: (3,) the direction the middle joint bends toward at rest (knee: forward -Z,
            elbow: backward +Z); need not be unit.
        pole: (N, 3) or (3,) world direction the middle joint should bend toward.
        max_extension: the chain never straightens past this fraction of its length (a locked
            knee flips its bend direction under noise).
    Returns:
        TwoBoneSolution.
    """
    root = np.asarray(root, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    n = len(root)
    pole = np.broadcast_to(np.asarray(pole, dtype=np.float64), (n, 3))
    u1 = np.asarray(rest_mid, float) - np.asarray(rest_root, float)
    u2 = np.asarray(rest_end, float) - np.asarray(rest_mid, float)
    l1, l2 = float(np.linalg.norm(u1)), float(np.linalg.norm(u2))
    # 1. Distance to the target, clamped into the chain's reachable annulus.  # (N,)
    to_target = target - root
    dist = np.linalg.norm(to_target, axis=-1)
    d = np.clip(dist, abs(l1 - l2) + 1e-6, (l1 + l2) * max_extension)
    u = normalize(to_target, fallback=normalize(u1 + u2))
    # 2. Bend plane: the pole made orthogonal to the root->target line.  # (N, 3)
    p = pole - np.sum(pole * u, axis=-1, keepdims=True) * u
    p = normalize(p, fallback=normalize(np.cross(u, np.array([1.0, 0.0, 0.0]))))
    # 3. Law of cosines for the angle at the root.
    cos_a = np.clip((l1 * l1 + d * d - l2 * l2) / (2.0 * l1 * d), -1.0, 1.0)
    sin_a = np.sqrt(1.0 - cos_a * cos_a)
    mid = root + l1 * (cos_a[:, None] * u + sin_a[:, None] * p)
    end = root + d[:, None] * u
    # 4. Bone rotations: rest (bone, pole) pairs onto the posed ones.  # (N, 3, 3)
    rest_pole = np.asarray(rest_pole, dtype=np.float64)
    upper = align_two_vectors(np.broadcast_to(u1, (n, 3)), np.broadcast_to(rest_pole, (n, 3)),
                              mid - root, p)
    lower = align_two_vectors(np.broadcast_to(u2, (n, 3)), np.broadcast_to(rest_pole, (n, 3)),
                              end - mid, p)
    return TwoBoneSolution(upper_global=upper, lower_global=lower, mid=mid, end=end,
                           reach_error=np.linalg.norm(end - target, axis=-1))


def local_from_global(global_rotmats: np.ndarray, parents: Sequence[int]) -> np.ndarray:
    """Parent-relative rotations ``R_local[j] = R_g[parent]^T @ R_g[j]`` (root keeps its own).

    Args:
        global_rotmats: (N, J, 3, 3) global joint rotations.
        parents: (J,) parent per joint, -1 for the root.
    Returns:
        (N, J, 3, 3) local rotations.
    """
    g = np.asarray(global_rotmats, dtype=np.float64)
    out = np.empty_like(g)
    for j, p in enumerate(parents):
        out[:, j] = g[:, j] if p < 0 else np.swapaxes(g[:, p], -1, -2) @ g[:, j]
    return out


def smoothstep5(x) -> np.ndarray:
    """Minimum-jerk ease ``10x^3 - 15x^4 + 6x^5`` on x clipped to [0, 1] (zero velocity and
    acceleration at both ends)."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return x * x * x * (10.0 + x * (-15.0 + 6.0 * x))


__all__ = [
    "EPS", "rot_x", "rot_y", "rot_z", "yaw_matrix", "heading_forward", "heading_right",
    "heading_of", "normalize", "frame_from_two_vectors", "align_two_vectors", "TwoBoneSolution",
    "two_bone_ik", "local_from_global", "smoothstep5",
]
