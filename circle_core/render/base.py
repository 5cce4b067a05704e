"""What every render backend shares: mesh and frame containers, the backend interface, shading.

A backend draws one **static** mesh (the scene, uploaded once) and one **dynamic** mesh (the body:
fixed faces and colours, new vertex positions every frame) from a camera pose, and returns colour
and z-depth. All backends use the same camera conventions (``camera.py``) and, except pyrender
(the reference, which keeps its own lighting), the same shading, so their images can be compared:
Lambert shading lit from the camera, ``albedo * (AMBIENT + DIFFUSE * |n . v|)``, two-sided, no
culling, with ``n`` the triangle's normal and ``v`` the unit direction to the eye. The body is
shaded per pixel; the static scene per vertex of each (unshared) face and interpolated, which
looks the same on flat furniture and is cheaper for the many pixels the scene covers."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from circle_core.errors import ConfigError
from circle_core.render.camera import CameraIntrinsics

AMBIENT = 0.35  # light that reaches faces seen edge-on
DIFFUSE = 0.65  # headlight: faces seen head-on get AMBIENT + DIFFUSE = 1
BACKGROUND_RGB = (32, 36, 44)  # where nothing is hit (dark blue-grey, not black: black means broken)
BODY_RGB = (205, 150, 125)  # default skin colour of the rendered body


@dataclass
class MeshData:
    """A triangle mesh ready for upload.

    Attributes:
        vertices: (V, 3) float32 metres, Y-up world.
        faces: (F, 3) int32 vertex indices.
        colors: (V, 3) uint8 RGB albedo per vertex.
    """

    vertices: np.ndarray
    faces: np.ndarray
    colors: np.ndarray

    @staticmethod
    def make(vertices: np.ndarray, faces: np.ndarray, colors=None, default_rgb=(180, 180, 180),
             name: str = "mesh") -> "MeshData":
        """Validate and convert; ``colors`` may be None, one (3,) RGB, or (V, 3)/(V, 4) uint8."""
        v = np.ascontiguousarray(np.asarray(vertices, dtype=np.float32))
        f = np.ascontiguousarray(np.asarray(faces, dtype=np.int32))
        if v.ndim != 2 or v.shape[1] != 3:
            raise ConfigError(None, f"{name} vertices must be (V, 3), got {v.shape}", where=name)
        if f.ndim != 2 or f.shape[1] != 3:
            raise ConfigError(None, f"{name} faces must be (F, 3), got {f.shape}", where=name)
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise ConfigError(None, f"{name} faces index vertices 0..{len(v) - 1}, "
                                    f"got range {f.min()}..{f.max()}", where=name)
        c = np.asarray(default_rgb if colors is None else colors)
        if c.ndim == 1:
            c = np.broadcast_to(c[:3], (len(v), 3))
        if c.shape[0] != len(v) or c.shape[1] < 3:
            raise ConfigError(None, f"{name} colors must be (3,) or ({len(v)}, 3), got {c.shape}",
                              where=name)
        c = np.ascontiguousarray(c[:, :3].astype(np.uint8))
        return MeshData(v, f, c)

    @staticmethod
    def empty() -> "MeshData":
        return MeshData(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32),
                        np.zeros((0, 3), np.uint8))


@dataclass
class RGBDFrame:
    """One rendered view.

    Attributes:
        rgb: (H, W, 3) uint8, row 0 at the top.
        depth_m: (H, W) float32 z-depth in metres along the optical axis; 0 where nothing lies
            between near and far.
    """

    rgb: np.ndarray
    depth_m: np.ndarray


class RenderBackend(ABC):
    """An offscreen renderer for one camera (fixed intrinsics).

    Use: ``set_static(scene)``, ``set_dynamic(faces, colors)``, then ``render(T, vertices)`` per
    frame; ``close()`` (or ``with``) frees the GL context.
    """

    name: str = "?"

    def __init__(self, intrinsics: CameraIntrinsics):
        self.intrinsics = intrinsics

    @abstractmethod
    def set_static(self, mesh: MeshData) -> None:
        """Upload the static scene (replaces any previous one)."""

    @abstractmethod
    def set_dynamic(self, faces: np.ndarray, colors: np.ndarray) -> None:
        """Fix the dynamic mesh's topology: faces (F, 3) int, colors (V, 3) uint8."""

    @abstractmethod
    def render(self, T_world_camera: np.ndarray, dynamic_vertices: np.ndarray | None = None) -> RGBDFrame:
        """Render one frame.

        Args:
            T_world_camera: (4, 4) camera -> world, camera looking along -Z, y up.
            dynamic_vertices: (V, 3) metres, Y-up world, for the mesh of ``set_dynamic``; None
                draws no dynamic mesh this frame.
        Returns:
            The frame. Its arrays may be reused by the next call: copy to keep them.
        """

    def close(self) -> None:
        """Free resources (idempotent)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def shade(albedo_rgb: np.ndarray, cos_view: np.ndarray) -> np.ndarray:
    """Headlight Lambert shading, the same formula as the GL shaders.

    Args:
        albedo_rgb: (..., 3) float in [0, 255].
        cos_view: (...,) cosine between the face normal and the direction to the camera.
    Returns:
        (..., 3) uint8.
    """
    k = AMBIENT + DIFFUSE * np.abs(cos_view)
    return np.clip(albedo_rgb * k[..., None] + 0.5, 0, 255).astype(np.uint8)
