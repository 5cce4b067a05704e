"""Pinhole cameras for the renderers: intrinsics, view matrices from headset poses, projection.

Conventions, shared by every backend so their pictures agree pixel for pixel:

- **Intrinsics** are an OpenCV ``K``: pixel ``(u, v)`` (column, row from the top) has its centre at
  integer coordinates, so the image spans ``[-0.5, W - 0.5]``; a symmetric frustum has
  ``cx = (W - 1) / 2``. (pyrender's ``IntrinsicsCamera`` puts centres at ``u + 0.5``, so it is
  handed ``cx + 0.5``; see :func:`gl_projection`.)
- **Camera frame** is the headset frame: OpenGL style, x right, y up, looking along **-Z**. A
  headset pose is ``[x, y, z, qx, qy, qz, qw]`` in the Y-up world (metres, quaternion xyzw) and
  gives ``T_world_camera``; the view matrix is its inverse.
- **Depth** is z-depth along the optical axis in metres (not distance along the ray); pixels with
  nothing between ``near`` and ``far`` are 0. Release values: near 0.01 m, far 10 m.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from circle_core.errors import ConfigError

NEAR_M = 0.01  # release near plane
FAR_M = 10.0  # release far plane


@dataclass(frozen=True)
class CameraIntrinsics:
    """A pinhole camera: OpenCV ``K`` plus the image size and clip range.

    Attributes:
        width, height: image size in pixels.
        fx, fy: focal lengths in pixels.
        cx, cy: principal point in pixels, OpenCV convention (pixel centres at integers).
        near_m, far_m: clip range in metres; depth outside it reads 0.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    near_m: float = NEAR_M
    far_m: float = FAR_M

    @property
    def K(self) -> np.ndarray:
        """(3, 3) OpenCV camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def hfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.width / (2.0 * self.fx)))

    @property
    def vfov_deg(self) -> float:
        return math.degrees(2.0 * math.atan(self.height / (2.0 * self.fy)))

    def to_json(self) -> dict:
        """JSON-able description (written into each clip's camera metadata)."""
        d = asdict(self)
        d.update(K=self.K.tolist(), hfov_deg=self.hfov_deg, vfov_deg=self.vfov_deg,
                 convention="opencv K, pixel centres at integers; camera looks along -Z, y up; "
                            "depth = z along the optical axis in metres, 0 = no surface")
        return d


def intrinsics_from_fov(width: int, height: int, hfov_deg: float = 90.0,
                        near_m: float = NEAR_M, far_m: float = FAR_M) -> CameraIntrinsics:
    """Square-pixel, centred intrinsics from a horizontal field of view.

    Args:
        width, height: image size in pixels (> 0).
        hfov_deg: horizontal field of view in degrees, in (0, 180).
        near_m, far_m: clip range in metres, 0 < near < far.
    """
    if int(width) <= 0 or int(height) <= 0:
        raise ConfigError(None, f"image size must be positive, got {width}x{height}",
                          where="render.width/height")
    if not 0.0 < hfov_deg < 180.0:
        raise ConfigError(None, f"hfov_deg must be in (0, 180), got {hfov_deg}", where="render.hfov_deg")
    if not 0.0 < near_m < far_m:
        raise ConfigError(None, f"need 0 < near < far, got near={near_m}, far={far_m}",
                          where="render.near_m/far_m")
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return CameraIntrinsics(int(width), int(height), f, f, (width - 1) / 2.0, (height - 1) / 2.0,
                            float(near_m), float(far_m))


def pose_to_matrix(pose: np.ndarray) -> np.ndarray:
    """Headset poses to ``T_world_camera`` matrices.

    Args:
        pose: (..., 7) ``[x, y, z, qx, qy, qz, qw]``: position in metres, Y-up world, and the
            headset orientation as a quaternion xyzw (normalised here).
    Returns:
        (..., 4, 4) float64 rigid transforms camera -> world.
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape[-1] != 7:
        raise ConfigError(None, f"headset poses must be (..., 7) [x,y,z,qx,qy,qz,qw], got {pose.shape}",
                          where="headset_poses")
    flat = pose.reshape(-1, 7)
    q = flat[:, 3:]
    norm = np.linalg.norm(q, axis=1)
    if not np.all(np.isfinite(flat)) or np.any(norm < 1e-8):
        bad = int(np.flatnonzero(~np.isfinite(flat).all(axis=1) | (norm < 1e-8))[0])
        raise ConfigError(None, f"pose {bad} is not finite or has a zero quaternion: {flat[bad].tolist()}",
                          where=f"headset_poses[{bad}]")
    T = np.zeros((flat.shape[0], 4, 4))
    T[:, :3, :3] = Rotation.from_quat(q / norm[:, None]).as_matrix()  # scipy is xyzw
    T[:, :3, 3] = flat[:, :3]
    T[:, 3, 3] = 1.0
    return T.reshape(pose.shape[:-1] + (4, 4))


def view_matrix(T_world_camera: np.ndarray) -> np.ndarray:
    """World -> camera transform(s) (the OpenGL view matrix) from ``T_world_camera`` (..., 4, 4)."""
    T = np.asarray(T_world_camera, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    V = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    V[..., :3, :3] = Rt
    V[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    V[..., 3, 3] = 1.0
    return V


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 1.0, 0.0)) -> np.ndarray:
    """``T_world_camera`` (4, 4) for a camera at ``eye`` looking at ``target`` (both (3,) metres)."""
    eye = np.asarray(eye, dtype=np.float64)
    fwd = np.asarray(target, dtype=np.float64) - eye
    fwd /= max(np.linalg.norm(fwd), 1e-12)
    up = np.asarray(up, dtype=np.float64)
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-6:  # looking straight along up: pick any right vector
        right = np.cross(fwd, [0.0, 0.0, -1.0])
    right /= np.linalg.norm(right)
    true_up = np.cross(right, fwd)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = right, true_up, -fwd, eye
    return T


def gl_projection(intr: CameraIntrinsics) -> np.ndarray:
    """(4, 4) OpenGL projection matrix matching the OpenCV ``K`` exactly.

    Derivation: pixel centre ``u`` lies at window coordinate ``u + 0.5``, so
    ``x_ndc = 2 (fx X/(-Z) + cx + 0.5) / W - 1``; rows count from the top while NDC y points up.
    """
    W, H, n, f = intr.width, intr.height, intr.near_m, intr.far_m
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * intr.fx / W
    P[0, 2] = 1.0 - 2.0 * (intr.cx + 0.5) / W
    P[1, 1] = 2.0 * intr.fy / H
    P[1, 2] = 2.0 * (intr.cy + 0.5) / H - 1.0
    P[2, 2] = -(f + n) / (f - n)
    P[2, 3] = -2.0 * f * n / (f - n)
    P[3, 2] = -1.0
    return P


def pixel_rays(intr: CameraIntrinsics) -> np.ndarray:
    """(H, W, 3) ray directions through pixel centres in the camera frame, with z = -1.

    Scaled so that the ray parameter t equals z-depth (the ray reaches depth d at t = d).
    """
    u = np.arange(intr.width, dtype=np.float64)
    v = np.arange(intr.height, dtype=np.float64)
    uu, vv = np.meshgrid(u, v)
    return np.stack([(uu - intr.cx) / intr.fx, -(vv - intr.cy) / intr.fy, -np.ones_like(uu)], axis=-1)


def project_points(points_world: np.ndarray, T_world_camera: np.ndarray,
                   intr: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    """Project world points to pixels.

    Args:
        points_world: (P, 3) metres, Y-up world.
        T_world_camera: (4, 4) camera pose.
    Returns:
        uv: (P, 2) pixel coordinates (OpenCV: column, row; centres at integers).
        depth_m: (P,) z-depth in metres (negative: behind the camera).
    """
    p = np.asarray(points_world, dtype=np.float64).reshape(-1, 3)
    V = view_matrix(T_world_camera)
    pc = p @ V[:3, :3].T + V[:3, 3]
    depth = -pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = intr.fx * pc[:, 0] / depth + intr.cx
        v = -intr.fy * pc[:, 1] / depth + intr.cy
    return np.stack([u, v], axis=1), depth
