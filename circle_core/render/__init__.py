"""Synthetic sensors: first-person RGB-D video of each clip and third-person previews for people.

    from circle_core.render import RenderConfig, render_clip, render_preview
    res = render_clip(scene, body_vertices, body.faces, headset_poses, RenderConfig(), out_dir, name,
                      head_vertex_ids=body.head_vertex_ids)

Modules: ``camera`` (intrinsics, poses, projection), ``base`` (backend interface, shading),
``moderngl_backend`` / ``pyrender_backend`` / ``raycast_backend`` (the three renderers),
``video`` (mp4, depth .npy/.mkv, camera JSON), ``egocentric`` (``render_clip``), ``preview``
(``render_preview``).

Backend choice (:func:`make_backend`): a config value other than ``"auto"`` forces that backend
(and fails if it cannot start); with ``"auto"`` the environment variable ``CIRCLE_RENDER_BACKEND``
forces one; otherwise the first that starts of moderngl on EGL (fast; GPU or Mesa llvmpipe),
pyrender on OSMesa (the design card's renderer, patched), embree ray casting (no GL at all).
pyrender binds PyOpenGL's platform process-wide, so one process can use only one of
``pyrender`` (OSMesa) and ``pyrender-egl``.
"""

from __future__ import annotations

import logging
import os

from circle_core.errors import ConfigError, DependencyError
from circle_core.render.base import MeshData, RenderBackend, RGBDFrame
from circle_core.render.camera import (CameraIntrinsics, gl_projection, intrinsics_from_fov, look_at,
                                       pose_to_matrix, project_points, view_matrix)

logger = logging.getLogger(__name__)

BACKENDS = ("moderngl", "pyrender", "pyrender-egl", "raycast")  # concrete backends
AUTO_ORDER = ("moderngl", "pyrender", "raycast")  # tried in this order by "auto"
ENV_BACKEND = "CIRCLE_RENDER_BACKEND"

_unavailable: dict[str, str] = {}  # backend -> why it failed to start in this process


def _construct(name: str, intrinsics: CameraIntrinsics) -> RenderBackend:
    if name == "moderngl":
        from circle_core.render.moderngl_backend import ModernglBackend

        return ModernglBackend(intrinsics)
    if name in ("pyrender", "pyrender-egl"):
        from circle_core.render.pyrender_backend import PyrenderBackend

        return PyrenderBackend(intrinsics, platform="egl" if name == "pyrender-egl" else "osmesa")
    if name == "raycast":
        from circle_core.render.raycast_backend import RaycastBackend

        return RaycastBackend(intrinsics)
    raise ConfigError(None, f"unknown render backend {name!r}, expected 'auto' or one of {BACKENDS}",
                      where="render.backend")


def resolve_backend_name(backend: str = "auto") -> str:
    """The requested backend after the environment override: a name from BACKENDS, or 'auto'."""
    if backend != "auto":
        return backend
    env = os.environ.get(ENV_BACKEND, "").strip()
    if env and env != "auto":
        if env not in BACKENDS:
            raise ConfigError(None, f"{ENV_BACKEND}={env!r} is not one of {BACKENDS}", where=ENV_BACKEND)
        return env
    return "auto"


def make_backend(intrinsics: CameraIntrinsics, backend: str = "auto", return_notes: bool = False):
    """Start a renderer for ``intrinsics``.

    Args:
        intrinsics: the camera.
        backend: 'auto' or one of BACKENDS (see the module docstring for the rules).
        return_notes: also return the list of backends skipped by 'auto' and why.
    Returns:
        a started :class:`RenderBackend` (and the notes).
    Raises:
        DependencyError: a forced backend cannot start, or (auto) none can.
    """
    name = resolve_backend_name(backend)
    notes: list[str] = []
    if name != "auto":
        r = _construct(name, intrinsics)
        return (r, notes) if return_notes else r
    for cand in AUTO_ORDER:
        if cand in _unavailable:
            notes.append(f"{cand}: {_unavailable[cand]}")
            continue
        try:
            r = _construct(cand, intrinsics)
        except Exception as e:  # a probe: any failure to start means "try the next one"
            _unavailable[cand] = f"{type(e).__name__}: {e}"
            notes.append(f"{cand}: {_unavailable[cand]}")
            logger.info("render backend %s unavailable: %s", cand, e)
            continue
        return (r, notes) if return_notes else r
    raise DependencyError("no render backend could start: " + "; ".join(notes))


def available_backends() -> dict[str, str]:
    """Probe each backend in this process: {name: "ok" or why not}. Binds PyOpenGL to OSMesa."""
    intr = intrinsics_from_fov(16, 16, 90.0)
    out = {}
    for name in ("moderngl", "pyrender", "raycast"):
        try:
            _construct(name, intr).close()
            out[name] = "ok"
        except Exception as e:  # a probe: report, never fail
            out[name] = f"{type(e).__name__}: {e}"
    return out


# Public API of the egocentric renderer and the previews (imported last: they use the above).
from circle_core.render.egocentric import (RenderConfig, RenderResult, FrameStats,  # noqa: E402
                                           frame_stats, hide_vertices, render_clip, scene_mesh_data)
from circle_core.render.preview import PreviewConfig, render_preview  # noqa: E402
from circle_core.render.video import (DEPTH_UNIT_M, depth_mkv_to_npy, read_depth,  # noqa: E402
                                      read_rgb_frames, read_video_info)

__all__ = [
    "BACKENDS", "AUTO_ORDER", "ENV_BACKEND", "make_backend", "resolve_backend_name", "available_backends",
    "CameraIntrinsics", "intrinsics_from_fov", "pose_to_matrix", "view_matrix", "look_at",
    "gl_projection", "project_points", "MeshData", "RGBDFrame", "RenderBackend",
    "RenderConfig", "RenderResult", "FrameStats", "frame_stats", "hide_vertices", "render_clip",
    "scene_mesh_data", "PreviewConfig", "render_preview",
    "DEPTH_UNIT_M", "depth_mkv_to_npy", "read_depth", "read_rgb_frames", "read_video_info",
]
