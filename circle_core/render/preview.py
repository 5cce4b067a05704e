"""Pictures for people: a third-person preview strip of a clip (body in the scene, goal marked).

One PNG: ``stills`` views side by side from one fixed camera above and to the side of the action,
at evenly spaced frames, with the goal drawn as a red ball plus a ring (visible even when the ball
is hidden), the body's path as a yellow line, and the frame number. Geometry above
``cut_height_m`` is sliced off so the camera looks into the room over the walls. Used by the QA
report and logged to MLflow for generated motions; rendered with the same backends as the
egocentric video (``circle_core.render.make_backend``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from circle_core.atomic import write_bytes
from circle_core.errors import ConfigError
from circle_core.render.base import BODY_RGB, MeshData
from circle_core.render.camera import intrinsics_from_fov, look_at, project_points

GOAL_RGB = (230, 40, 40)
PATH_BGR = (0, 215, 255)  # OpenCV draws in BGR: yellow
RING_BGR = (40, 40, 230)  # red


@dataclass
class PreviewConfig:
    """Preview settings."""

    backend: str = "auto"  # as RenderConfig.backend
    width: int = 320  # one still, pixels
    height: int = 240
    hfov_deg: float = 60.0  # a moderate lens: little distortion for a viewer
    stills: int = 4  # views in the strip, evenly spaced over the clip
    elevation_deg: float = 55.0  # camera height angle above the horizontal
    cut_height_m: float = 2.0  # scene geometry above this is removed (walls, ceiling)
    goal_radius_m: float = 0.06  # the goal ball
    margin: float = 1.3  # framing: >1 leaves room around the action


@dataclass
class PreviewResult:
    """path: the PNG; frames: (stills,) frame indices shown; image: (H, W * stills, 3) uint8 RGB."""

    path: Path
    frames: np.ndarray
    image: np.ndarray


def slice_below(mesh: MeshData, height_m: float) -> MeshData:
    """The part of ``mesh`` at or below ``y = height_m``; new cut vertices take the nearest colour."""
    import trimesh.intersections as ti
    from scipy.spatial import cKDTree

    if not len(mesh.faces) or mesh.vertices[:, 1].max() <= height_m:
        return mesh
    v, f, _ = ti.slice_faces_plane(mesh.vertices.astype(np.float64), mesh.faces.astype(np.int64),
                                   plane_normal=np.array([0.0, -1.0, 0.0]),
                                   plane_origin=np.array([0.0, height_m, 0.0]))
    if not len(f):
        return MeshData.empty()
    _, nearest = cKDTree(mesh.vertices).query(v)
    return MeshData.make(v, f, mesh.colors[nearest], name="scene")


def _merge(a: MeshData, b: MeshData) -> MeshData:
    return MeshData(np.concatenate([a.vertices, b.vertices]),
                    np.concatenate([a.faces, b.faces + len(a.vertices)]).astype(np.int32),
                    np.concatenate([a.colors, b.colors]))


def preview_camera(points_m: np.ndarray, scene_center_m: np.ndarray, config: PreviewConfig) -> np.ndarray:
    """``T_world_camera`` (4, 4) framing ``points_m`` (P, 3) from above and to the side.

    The camera looks across the points' longest horizontal extent, from the side facing the
    scene's centre (there is more room there than against a wall).
    """
    p = np.asarray(points_m, dtype=np.float64)
    center = 0.5 * (p.min(axis=0) + p.max(axis=0))
    xz = p[:, [0, 2]] - center[[0, 2]]
    if len(p) > 2 and np.ptp(xz, axis=0).max() > 1e-6:
        _, _, vt = np.linalg.svd(xz, full_matrices=False)
        long_axis = vt[0]
    else:
        long_axis = np.array([1.0, 0.0])
    side = np.array([-long_axis[1], long_axis[0]])  # horizontal, perpendicular to the action
    to_center = np.asarray(scene_center_m, dtype=np.float64)[[0, 2]] - center[[0, 2]]
    if side @ to_center < 0:
        side = -side
    el = math.radians(config.elevation_deg)
    direction = np.array([side[0] * math.cos(el), math.sin(el), side[1] * math.cos(el)])
    radius = max(np.linalg.norm(p - center, axis=1).max(), 0.5)
    vfov = 2 * math.atan(math.tan(math.radians(config.hfov_deg) / 2) * config.height / config.width)
    dist = radius * config.margin / math.sin(min(math.radians(config.hfov_deg), vfov) / 2)
    return look_at(center + dist * direction, center)


def render_preview(scene, body_vertices: np.ndarray, faces: np.ndarray, goal_m: np.ndarray | None,
                   out_path: str | Path, config: PreviewConfig | None = None,
                   title: str | None = None) -> PreviewResult:
    """Write a PNG strip of the body in the scene with the goal marked.

    Args:
        scene: a ``circle_core.scenes.Scene`` (or trimesh / MeshData).
        body_vertices: (N, V, 3) metres, Y-up world (any frame rate; all frames feed the path).
        faces: (F, 3) int body triangles.
        goal_m: (3,) goal position in metres, Y-up world, or None.
        out_path: the ``.png`` to write (atomically).
        config: preview settings.
        title: text drawn on the first still (e.g. the clip id).
    Returns:
        a :class:`PreviewResult`.
    """
    import cv2
    import trimesh

    from circle_core.render import make_backend
    from circle_core.render.egocentric import scene_mesh_data

    config = config or PreviewConfig()
    bv = np.asarray(body_vertices)
    if bv.ndim != 3 or bv.shape[2] != 3 or bv.shape[0] == 0:
        raise ConfigError(None, f"body_vertices must be (N, V, 3) with N >= 1, got {bv.shape}",
                          where="body_vertices")
    if config.stills < 1:
        raise ConfigError(None, f"stills must be >= 1, got {config.stills}", where="preview.stills")
    n = bv.shape[0]
    frames = np.unique(np.linspace(0, n - 1, config.stills).round().astype(int))
    static = scene_mesh_data(scene)
    scene_center = (static.vertices.min(axis=0) + static.vertices.max(axis=0)) / 2 if len(static.vertices) \
        else bv[0].mean(axis=0)
    static = slice_below(static, config.cut_height_m)
    goal = None if goal_m is None else np.asarray(goal_m, dtype=np.float64).reshape(3)
    if goal is not None:
        ball = trimesh.creation.icosphere(subdivisions=2, radius=config.goal_radius_m)
        static = _merge(static, MeshData.make(ball.vertices + goal, ball.faces, GOAL_RGB, name="goal"))
    step = max(1, n // 50)  # a subsample of frames is enough to frame the action
    pts = bv[::step].reshape(-1, 3)[:: max(1, bv.shape[1] // 200)]
    if goal is not None:
        pts = np.concatenate([pts, goal[None]])
    T = preview_camera(pts, scene_center, config)
    intr = intrinsics_from_fov(config.width, config.height, config.hfov_deg)
    path_uv, path_d = project_points(bv.mean(axis=1), T, intr)  # body centroid path
    goal_uv = None if goal is None else project_points(goal[None], T, intr)[0][0]
    stills = []
    with make_backend(intr, config.backend) as r:
        r.set_static(static)
        r.set_dynamic(np.asarray(faces, dtype=np.int32), np.tile(np.asarray(BODY_RGB, np.uint8), (bv.shape[1], 1)))
        for k, i in enumerate(frames):
            img = np.ascontiguousarray(r.render(T, bv[i]).rgb[..., ::-1])  # BGR for OpenCV drawing
            ok = path_d > 0
            pl = np.round(path_uv[ok]).astype(np.int32).reshape(-1, 1, 2)
            if len(pl) > 1:
                cv2.polylines(img, [pl], False, PATH_BGR, 1, cv2.LINE_AA)
            if goal_uv is not None and np.all(np.isfinite(goal_uv)):
                cv2.circle(img, tuple(int(round(c)) for c in goal_uv), 9, RING_BGR, 2, cv2.LINE_AA)
            label = f"frame {int(i)}/{n - 1}"
            if title and k == 0:
                label = f"{title}  {label}"
            cv2.putText(img, label, (6, config.height - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (255, 255, 255), 1, cv2.LINE_AA)
            stills.append(img)
    strip_bgr = np.concatenate(stills, axis=1)
    ok, png = cv2.imencode(".png", strip_bgr)
    if not ok:  # pragma: no cover - OpenCV always encodes uint8 BGR
        raise RuntimeError("PNG encoding failed")
    out_path = write_bytes(out_path, png.tobytes())
    return PreviewResult(Path(out_path), frames, np.ascontiguousarray(strip_bgr[..., ::-1]))
