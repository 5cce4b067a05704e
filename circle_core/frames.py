"""Coordinate frames: Vicon capture frame <-> the project's world frame.

World (after ingest, everywhere): metres, Y up, -Z forward, right-handed (Habitat / CIRCLE).
Vicon: millimetres (or the session's ``mocap.units``), Z up (or ``mocap.up_axis``), +Y forward.

For Z-up input the change of basis is the Habitat/Blender one, ``(x, y, z) -> (x, z, -y)``:
a proper rotation (det +1), -90 degrees about X, taking Vicon up (+Z) to world up (+Y) and Vicon
forward (+Y) to world forward (-Z). Y-up input only has its units scaled. Points, rotation
matrices and quaternions all go through the same matrix ``C``:
``p_world = s * C @ p_vicon``, ``R_world = C @ R_vicon @ C^T``, ``q_world = (C @ q_vec, q_w)``.

numpy is the primary input type; torch tensors work too and stay torch (same dtype, device).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from circle_core.errors import ConfigError

# Length of one capture unit in metres.
UNIT_SCALE = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}

# C for each supported up axis: world_vector = C @ capture_vector.
_UP_ROTATION = {
    "z": np.array([[1.0, 0.0, 0.0],
                   [0.0, 0.0, 1.0],
                   [0.0, -1.0, 0.0]]),  # (x, y, z) -> (x, z, -y), -90 deg about X
    "y": np.eye(3),
}


@dataclass(frozen=True)
class ViconFrame:
    """A capture frame relative to the world: ``p_world = scale_to_m * rotation @ p_capture``.

    Attributes:
        units: the capture's length unit ("mm", "cm", "m").
        up: the capture's up axis ("z" or "y").
        scale_to_m: metres per capture unit.
        rotation: (3, 3) proper rotation C from capture axes to world axes.
    """

    units: str
    up: str
    scale_to_m: float
    rotation: np.ndarray


def vicon_frame(units: str = "mm", up: str = "z", path: str | Path | None = None) -> ViconFrame:
    """Validate a session's ``mocap.units`` / ``mocap.up_axis`` and return the frame they define.

    Args:
        units: "mm", "cm" or "m".
        up: "z" or "y" (case ignored).
        path: the file the values came from (session.json), named in the error.
    Raises:
        ConfigError: unknown units or up axis.
    """
    if units not in UNIT_SCALE:
        raise ConfigError(path, f"unknown mocap units {units!r}: expected one of "
                                f"{', '.join(UNIT_SCALE)}", where="mocap.units")
    up_key = up.lower() if isinstance(up, str) else up
    if up_key not in _UP_ROTATION:
        raise ConfigError(path, f"unknown mocap up axis {up!r}: expected 'z' or 'y'",
                          where="mocap.up_axis")
    return ViconFrame(units=units, up=up_key, scale_to_m=UNIT_SCALE[units],
                      rotation=_UP_ROTATION[up_key].copy())


def _signed_permutation(rotation: np.ndarray) -> tuple[list[int], np.ndarray]:
    """(perm, sign) with ``rotation @ v == sign * v[perm]`` for a signed permutation matrix."""
    perm = np.argmax(np.abs(rotation), axis=1)
    return [int(i) for i in perm], rotation[np.arange(3), perm]


def _as_float(x):
    """``x`` as a float numpy array or torch tensor (float32 kept, other types -> float64)."""
    if isinstance(x, torch.Tensor):
        return x if x.is_floating_point() else x.to(torch.float64)
    x = np.asarray(x)
    return x if x.dtype in (np.float32, np.float64) else x.astype(np.float64)


def _check_last(x, shape: tuple[int, ...], name: str, layout: str) -> None:
    if x.ndim < len(shape) or tuple(x.shape[x.ndim - len(shape):]) != shape:
        raise ValueError(f"{name} must be {layout}, not {tuple(x.shape)}")


def _rotate_vectors(vectors, rotation: np.ndarray, scale: float = 1.0):
    """``scale * rotation @ v`` over (..., 3) by reindexing, not a matmul: C is a signed
    permutation, so this is exact and a NaN in one coordinate cannot leak into the others."""
    perm, sign = _signed_permutation(rotation)
    factor = sign * scale
    if isinstance(vectors, torch.Tensor):
        factor = torch.as_tensor(factor, dtype=vectors.dtype, device=vectors.device)
    else:
        factor = factor.astype(vectors.dtype)
    return vectors[..., perm] * factor


def _conjugate_matrices(rotmat, rotation: np.ndarray):
    """``rotation @ R @ rotation^T`` over (..., 3, 3), by the same exact reindexing."""
    perm, sign = _signed_permutation(rotation)
    factor = sign[:, None] * sign[None, :]
    if isinstance(rotmat, torch.Tensor):
        factor = torch.as_tensor(factor, dtype=rotmat.dtype, device=rotmat.device)
    else:
        factor = factor.astype(rotmat.dtype)
    return rotmat[..., perm, :][..., :, perm] * factor


def _concat(vec, w):
    if isinstance(vec, torch.Tensor):
        return torch.cat([vec, w], dim=-1)
    return np.concatenate([vec, w], axis=-1)


def vicon_to_world(points, units: str = "mm", up: str = "z"):
    """Capture-frame points to world points (NaN gaps stay NaN, per coordinate).

    Args:
        points: (..., 3) in ``units``, capture frame (Vicon: Z up).
        units: capture length unit ("mm", "cm", "m").
        up: capture up axis ("z" or "y").
    Returns:
        (..., 3) metres, Y-up world; numpy or torch like the input.
    """
    frame = vicon_frame(units, up)
    points = _as_float(points)
    _check_last(points, (3,), "points", "(..., 3)")
    return _rotate_vectors(points, frame.rotation, frame.scale_to_m)


def world_to_vicon(points, units: str = "mm", up: str = "z"):
    """World points to capture-frame points: the inverse of :func:`vicon_to_world`.

    Args:
        points: (..., 3) metres, Y-up world.
        units: capture length unit ("mm", "cm", "m").
        up: capture up axis ("z" or "y").
    Returns:
        (..., 3) in ``units``, capture frame; numpy or torch like the input.
    """
    frame = vicon_frame(units, up)
    points = _as_float(points)
    _check_last(points, (3,), "points", "(..., 3)")
    return _rotate_vectors(points, frame.rotation.T, 1.0 / frame.scale_to_m)


def vicon_rotation_to_world(rotmat, up: str = "z"):
    """Capture-frame orientations to world orientations, ``C @ R @ C^T``.

    Args:
        rotmat: (..., 3, 3) rotation matrices expressed in the capture axes.
        up: capture up axis ("z" or "y").
    Returns:
        (..., 3, 3) rotation matrices in world axes; numpy or torch like the input.
    """
    rotmat = _as_float(rotmat)
    _check_last(rotmat, (3, 3), "rotmat", "(..., 3, 3)")
    return _conjugate_matrices(rotmat, vicon_frame("m", up).rotation)


def world_rotation_to_vicon(rotmat, up: str = "z"):
    """World orientations to capture-frame orientations, ``C^T @ R @ C`` (inverse of the above).

    Args:
        rotmat: (..., 3, 3) rotation matrices in world axes.
        up: capture up axis ("z" or "y").
    Returns:
        (..., 3, 3) rotation matrices in capture axes; numpy or torch like the input.
    """
    rotmat = _as_float(rotmat)
    _check_last(rotmat, (3, 3), "rotmat", "(..., 3, 3)")
    return _conjugate_matrices(rotmat, vicon_frame("m", up).rotation.T)


def vicon_quat_to_world(quat_xyzw, up: str = "z"):
    """Capture-frame quaternions to world quaternions: the vector part rotates by C, w is kept.

    This is ``q_C * q * q_C^-1`` for the quaternion ``q_C`` of C, without the products.

    Args:
        quat_xyzw: (..., 4) xyzw in the capture axes.
        up: capture up axis ("z" or "y").
    Returns:
        (..., 4) xyzw in world axes, same norm and sign as the input.
    """
    quat = _as_float(quat_xyzw)
    _check_last(quat, (4,), "quat_xyzw", "(..., 4) xyzw")
    return _concat(_rotate_vectors(quat[..., :3], vicon_frame("m", up).rotation), quat[..., 3:])


def world_quat_to_vicon(quat_xyzw, up: str = "z"):
    """World quaternions to capture-frame quaternions (inverse of :func:`vicon_quat_to_world`).

    Args:
        quat_xyzw: (..., 4) xyzw in world axes.
        up: capture up axis ("z" or "y").
    Returns:
        (..., 4) xyzw in the capture axes.
    """
    quat = _as_float(quat_xyzw)
    _check_last(quat, (4,), "quat_xyzw", "(..., 4) xyzw")
    return _concat(_rotate_vectors(quat[..., :3], vicon_frame("m", up).rotation.T), quat[..., 3:])


__all__ = [
    "UNIT_SCALE", "ViconFrame", "vicon_frame", "vicon_to_world", "world_to_vicon",
    "vicon_rotation_to_world", "world_rotation_to_vicon", "vicon_quat_to_world",
    "world_quat_to_vicon",
]
