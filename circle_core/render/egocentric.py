"""First-person RGB-D video of a clip: the scene and the posed body seen from the headset.

The paper's synthetic sensor (3.4): after synchronisation, render what the headset camera saw,
with the fitted body in view. Release settings: 640x480, every 4th 120 FPS mocap frame (30 FPS),
near/far 0.01-10 m, head vertices removed so the camera is not inside the head, depth as float16
metres. The headset pose is the camera pose (camera looks along the headset's -Z, y up).
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from circle_core.errors import ConfigError
from circle_core.progress import ProgressFn, report
from circle_core.render.base import BODY_RGB, MeshData
from circle_core.render.camera import CameraIntrinsics, intrinsics_from_fov, pose_to_matrix
from circle_core.render.video import (DEPTH_UNIT_M, DepthFfv1Writer, DepthNpyWriter, Mp4Writer,
                                      write_camera_json)

logger = logging.getLogger(__name__)

_UNLABELLED_RGB = (150, 150, 150)  # objects whose label has no colour

BACKEND_NAMES = ("auto", "moderngl", "pyrender", "pyrender-egl", "raycast")
DEPTH_FORMATS = ("ffv1", "npy", "both", "none")

# A rendered frame is suspicious when almost nothing is in view or the picture is flat.
MIN_VALID_DEPTH_FRACTION = 0.05  # an indoor headset view sees geometry in nearly every pixel
MIN_RGB_STD = 2.0  # grey levels: below this the frame is one flat colour (black, or background)


@dataclass
class RenderConfig:
    """Egocentric render settings (release values as defaults); logged whole into the camera JSON."""

    backend: str = "auto"  # auto: moderngl-EGL, else pyrender-OSMesa, else ray casting; env CIRCLE_RENDER_BACKEND
    width: int = 640  # release resolution
    height: int = 480
    hfov_deg: float = 90.0  # Habitat's default sensor HFOV (the release does not state one)
    near_m: float = 0.01  # release near plane
    far_m: float = 10.0  # release far plane
    frame_step: int = 4  # every 4th mocap frame: 120 FPS -> 30 FPS, as the release
    mocap_rate_hz: float = 120.0  # mocap clock (DESIGN.md)
    depth_format: str = "ffv1"  # ffv1: lossless uint16 mm .mkv (workspace); npy: release float16; both; none
    video_crf: int = 20  # x264 quality of the colour video
    hide_head: bool = True  # drop the head's faces so the camera does not look out of the skull
    body_rgb: tuple[int, int, int] = BODY_RGB  # body albedo

    def validate(self) -> "RenderConfig":
        if self.backend not in BACKEND_NAMES:
            raise ConfigError(None, f"backend must be one of {BACKEND_NAMES}, got {self.backend!r}",
                              where="render.backend")
        if self.depth_format not in DEPTH_FORMATS:
            raise ConfigError(None, f"depth_format must be one of {DEPTH_FORMATS}, got {self.depth_format!r}",
                              where="render.depth_format")
        if int(self.frame_step) < 1:
            raise ConfigError(None, f"frame_step must be >= 1, got {self.frame_step}", where="render.frame_step")
        if self.width % 2 or self.height % 2:
            raise ConfigError(None, f"width and height must be even (H.264 yuv420p), got "
                                    f"{self.width}x{self.height}", where="render.width/height")
        return self

    @property
    def fps(self) -> float:
        return self.mocap_rate_hz / self.frame_step

    def intrinsics(self) -> CameraIntrinsics:
        return intrinsics_from_fov(self.width, self.height, self.hfov_deg, self.near_m, self.far_m)


@dataclass
class FrameStats:
    """Cheap per-frame pixel statistics, for catching black or empty renders.

    Attributes:
        rgb_mean, rgb_std: (N,) grey-level mean and spread of each frame's colour.
        valid_depth_fraction: (N,) share of pixels with a surface between near and far.
    """

    rgb_mean: np.ndarray
    rgb_std: np.ndarray
    valid_depth_fraction: np.ndarray

    def problems(self) -> list[str]:
        """Human-readable reasons the clip's frames look broken (empty list: fine)."""
        out = []
        empty = np.flatnonzero(self.valid_depth_fraction < MIN_VALID_DEPTH_FRACTION)
        flat = np.flatnonzero(self.rgb_std < MIN_RGB_STD)
        if len(empty):
            out.append(f"{len(empty)} frame(s) see almost no geometry (valid depth < "
                       f"{MIN_VALID_DEPTH_FRACTION:.0%}), first at rendered frame {int(empty[0])}")
        if len(flat):
            out.append(f"{len(flat)} frame(s) are one flat colour (grey std < {MIN_RGB_STD}), "
                       f"first at rendered frame {int(flat[0])}")
        return out

    def to_json(self) -> dict:
        return {"rgb_mean_min": float(self.rgb_mean.min(initial=np.inf)),
                "rgb_std_min": float(self.rgb_std.min(initial=np.inf)),
                "valid_depth_fraction_min": float(self.valid_depth_fraction.min(initial=np.inf)),
                "valid_depth_fraction_mean": float(self.valid_depth_fraction.mean()) if len(self.valid_depth_fraction) else 0.0,
                "problems": self.problems()}


def frame_stats(rgb: np.ndarray, depth_m: np.ndarray, stride: int = 4) -> tuple[float, float, float]:
    """(grey mean, grey std, valid depth fraction) of one frame, on every ``stride``-th pixel.

    rgb: (H, W, 3) uint8; depth_m: (H, W) metres, 0 = no surface.
    """
    g = rgb[::stride, ::stride].astype(np.float32).mean(axis=-1)
    return float(g.mean()), float(g.std()), float((depth_m[::stride, ::stride] > 0).mean())


@dataclass
class RenderResult:
    """What ``render_clip`` wrote.

    Attributes:
        paths: {"rgb": mp4, "depth_ffv1": mkv, "depth_npy": npy, "camera": json} (those written).
        frames: (N,) int mocap frame indices that were rendered, in order.
        intrinsics: the camera used.
        backend: the backend that rendered.
        stats: per-frame pixel statistics.
        seconds: wall time of the whole render (rendering + encoding).
    """

    paths: dict[str, Path]
    frames: np.ndarray
    intrinsics: CameraIntrinsics
    backend: str = ""
    stats: FrameStats | None = None
    seconds: float = 0.0
    backend_notes: list[str] = field(default_factory=list)


def scene_mesh_data(scene) -> MeshData:
    """The static mesh to render from a Scene, a trimesh mesh/scene, MeshData, or None (empty).

    A ``circle_core.scenes.Scene`` is coloured by its objects' semantic labels; a trimesh keeps
    its vertex colours when it has them.
    """
    import trimesh

    if scene is None:
        return MeshData.empty()
    if isinstance(scene, MeshData):
        return scene
    objects = getattr(scene, "objects", None)
    if isinstance(objects, dict):  # circle_core.scenes.Scene
        from circle_core.scenes.scene import LABEL_COLORS

        verts, faces, cols, off = [], [], [], 0
        for obj in objects.values():
            m = obj.mesh
            verts.append(np.asarray(m.vertices))
            faces.append(np.asarray(m.faces) + off)
            cols.append(np.tile(LABEL_COLORS.get(obj.label, _UNLABELLED_RGB)[:3], (len(m.vertices), 1)))
            off += len(m.vertices)
        if not verts:
            return MeshData.empty()
        return MeshData.make(np.concatenate(verts), np.concatenate(faces), np.concatenate(cols),
                             name="scene")
    if isinstance(scene, trimesh.Scene):
        scene = scene.to_geometry() if hasattr(scene, "to_geometry") else scene.dump(concatenate=True)
    if isinstance(scene, trimesh.Trimesh):
        colors = None
        if scene.visual.kind == "vertex":
            colors = np.asarray(scene.visual.vertex_colors)[:, :3]
        elif scene.visual.kind == "face":  # unshare vertices so each face keeps its colour
            fc = np.asarray(scene.visual.face_colors)[:, :3]
            return MeshData.make(scene.vertices[scene.faces].reshape(-1, 3),
                                 np.arange(3 * len(scene.faces)).reshape(-1, 3),
                                 np.repeat(fc, 3, axis=0), name="scene")
        return MeshData.make(scene.vertices, scene.faces, colors, name="scene")
    raise ConfigError(None, f"cannot render a scene of type {type(scene).__name__}: expected a "
                            "circle_core.scenes.Scene, trimesh.Trimesh/Scene or MeshData", where="scene")


def hide_vertices(faces: np.ndarray, num_vertices: int,
                  hidden_vertex_ids: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """Drop the faces touching hidden vertices and compact the vertex list.

    Args:
        faces: (F, 3) int vertex indices.
        num_vertices: V.
        hidden_vertex_ids: (H,) int ids to hide (e.g. ``body.head_vertex_ids``), or None.
    Returns:
        keep: (V',) int ids of the vertices still used, to slice ``vertices[:, keep]``.
        faces: (F', 3) int32 indices into the kept vertices.
    """
    faces = np.asarray(faces, dtype=np.int64)
    if hidden_vertex_ids is None or len(hidden_vertex_ids) == 0:
        return np.arange(num_vertices), faces.astype(np.int32)
    hidden = np.zeros(num_vertices, bool)
    hidden[np.asarray(hidden_vertex_ids, dtype=np.int64)] = True
    kept_faces = faces[~hidden[faces].any(axis=1)]
    keep = np.unique(kept_faces)
    remap = np.full(num_vertices, -1, np.int64)
    remap[keep] = np.arange(len(keep))
    return keep, remap[kept_faces].astype(np.int32)


def _shape(x) -> tuple:
    """Shape without materialising lazy arrays (memory maps, torch tensors, array-likes)."""
    shape = getattr(x, "shape", None)
    return tuple(shape) if shape is not None else np.shape(x)


def _check_inputs(body_vertices, faces, headset_poses) -> int:
    bv = _shape(body_vertices)
    if len(bv) != 3 or bv[2] != 3:
        raise ConfigError(None, f"body_vertices must be (N, V, 3) metres, got {bv}", where="body_vertices")
    hp = _shape(headset_poses)
    if len(hp) != 2 or hp[1] != 7:
        raise ConfigError(None, f"headset_poses must be (N, 7) [x,y,z,qx,qy,qz,qw], got {hp}",
                          where="headset_poses")
    if hp[0] != bv[0]:
        raise ConfigError(None, f"body_vertices has {bv[0]} frames but headset_poses has {hp[0]}: "
                                "both must be at the mocap rate over the same span", where="headset_poses")
    if bv[0] == 0:
        raise ConfigError(None, "clip has no frames", where="body_vertices")
    f = np.shape(faces)
    if len(f) != 2 or f[1] != 3:
        raise ConfigError(None, f"faces must be (F, 3), got {f}", where="faces")
    return int(bv[0])


def render_clip(scene, body_vertices: np.ndarray, faces: np.ndarray, headset_poses: np.ndarray,
                config: RenderConfig | None = None, out_dir: str | Path = ".", name: str = "clip",
                head_vertex_ids: np.ndarray | None = None, progress: ProgressFn | None = None,
                mocap_frames: np.ndarray | None = None) -> RenderResult:
    """Render a clip's first-person RGB-D video into ``out_dir``.

    Args:
        scene: a ``circle_core.scenes.Scene`` (or trimesh / MeshData; see ``scene_mesh_data``).
        body_vertices: (N, V, 3) metres, Y-up world, the posed body at the mocap rate (only every
            ``frame_step``-th frame is read, so a memory map works).
        faces: (F, 3) int body triangles.
        headset_poses: (N, 7) ``[x, y, z, qx, qy, qz, qw]``, metres, Y-up world, quaternion xyzw,
            synchronised to the mocap frames; the camera looks along the headset's -Z.
        config: render settings (default: release settings).
        out_dir: folder for ``<name>_rgb.mp4``, ``<name>_d.mkv`` / ``<name>_d.npy``,
            ``<name>_camera.json`` (created).
        name: file stem, the sequence name.
        head_vertex_ids: (H,) body vertices to hide when ``config.hide_head`` (the body model's
            ``head_vertex_ids``).
        progress: ``progress(done, total, label)`` per rendered frame.
        mocap_frames: (N,) when the inputs are already subsampled: the mocap frame index of
            each row; every row is then rendered (``frame_step`` only names the rate).
    Returns:
        a :class:`RenderResult`.
    """
    from circle_core.render import make_backend  # the package's backend choice

    t0 = time.perf_counter()
    config = (config or RenderConfig()).validate()
    n_rows = _check_inputs(body_vertices, faces, headset_poses)
    if mocap_frames is None:
        rows = frames = np.arange(0, n_rows, int(config.frame_step))
    else:
        frames = np.asarray(mocap_frames, dtype=np.int64).reshape(-1)
        if len(frames) != n_rows:
            raise ConfigError(None, f"mocap_frames has {len(frames)} entries for {n_rows} rows",
                              where="mocap_frames")
        rows = np.arange(n_rows)
    intr = config.intrinsics()
    T_all = pose_to_matrix(np.asarray(headset_poses)[rows])
    V = _shape(body_vertices)[1]
    keep, body_faces = hide_vertices(faces, V, head_vertex_ids if config.hide_head else None)
    static = scene_mesh_data(scene)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {"rgb": out_dir / f"{name}_rgb.mp4"}
    if config.depth_format in ("ffv1", "both"):
        paths["depth_ffv1"] = out_dir / f"{name}_d.mkv"
    if config.depth_format in ("npy", "both"):
        paths["depth_npy"] = out_dir / f"{name}_d.npy"
    paths["camera"] = out_dir / f"{name}_camera.json"

    backend, notes = make_backend(intr, config.backend, return_notes=True)
    writers = []
    try:
        backend.set_static(static)
        backend.set_dynamic(body_faces, np.tile(np.asarray(config.body_rgb, np.uint8), (len(keep), 1)))
        rgb_w = Mp4Writer(paths["rgb"], intr.width, intr.height, config.fps, crf=config.video_crf)
        writers.append(rgb_w)
        depth_ws = []
        if "depth_ffv1" in paths:
            depth_ws.append(DepthFfv1Writer(paths["depth_ffv1"], intr.width, intr.height, config.fps))
        if "depth_npy" in paths:
            depth_ws.append(DepthNpyWriter(paths["depth_npy"], len(frames), intr.height, intr.width))
        writers.extend(depth_ws)
        stats = np.zeros((len(frames), 3))
        for k, (i, T) in enumerate(zip(rows, T_all)):
            verts = np.asarray(body_vertices[i])[keep]
            fr = backend.render(T, verts)
            rgb_w.write(fr.rgb)
            for w in depth_ws:
                w.write(fr.depth_m)
            stats[k] = frame_stats(fr.rgb, fr.depth_m)
            report(progress, k + 1, len(frames), f"render {name}")
        for w in writers:
            w.close()
        writers = []
    except BaseException:
        for w in writers:
            w.abort()
        raise
    finally:
        used = backend.name
        backend.close()
    fstats = FrameStats(stats[:, 0], stats[:, 1], stats[:, 2])
    for p in fstats.problems():
        logger.warning("%s: %s", name, p)
    seconds = time.perf_counter() - t0
    meta = {
        "format": "circle.render-camera/1",
        "name": name,
        "intrinsics": intr.to_json(),
        "camera": "headset pose; looks along -Z, y up (OpenGL); world metres, Y up, -Z forward",
        "fps": config.fps,
        "frame_step": int(config.frame_step),
        "mocap_rate_hz": config.mocap_rate_hz,
        "mocap_frames": frames.tolist(),  # rows of the clip's body fit / vr_data.json (trimmed span)
        "num_frames": int(len(frames)),
        "files": {k: p.name for k, p in paths.items() if k != "camera"},
        "depth": {"npy": "float16 metres (N, H, W), 0 = no surface",
                  "ffv1": f"uint16 gray16le FFV1, value * {DEPTH_UNIT_M} = metres, 0 = no surface",
                  "unit_m": DEPTH_UNIT_M, "kind": "z-depth along the optical axis"},
        "backend": used,
        "backend_notes": notes,
        "head_hidden": bool(config.hide_head and head_vertex_ids is not None and len(head_vertex_ids)),
        "stats": fstats.to_json(),
        "seconds": seconds,
        "config": asdict(config),
    }
    write_camera_json(paths["camera"], meta)
    return RenderResult(paths, frames, intr, used, fstats, seconds, notes)


def posed_vertices(body, body_npz: dict, frames: np.ndarray, batch: int = 120) -> np.ndarray:
    """Skin the fitted body at the given frames.

    Args:
        body: a ``circle_core.body.BodyModel``.
        body_npz: the clip's body ``.npz`` arrays (``trans`` (N, 3), ``root_orient`` (N, 3),
            ``pose_body`` (N, 63), ``betas`` (S,)).
        frames: (K,) frame indices into the N fitted frames.
    Returns:
        (K, V, 3) float32 metres, Y-up world.
    """
    import torch

    shape = torch.as_tensor(np.asarray(body_npz["betas"], np.float32).reshape(1, -1), dtype=body.dtype)
    out = []
    with torch.no_grad():
        for s in range(0, len(frames), batch):
            f = frames[s:s + batch]
            res = body(shape, torch.as_tensor(np.asarray(body_npz["root_orient"])[f], dtype=body.dtype),
                       torch.as_tensor(np.asarray(body_npz["pose_body"])[f].reshape(len(f), -1), dtype=body.dtype),
                       torch.as_tensor(np.asarray(body_npz["trans"])[f], dtype=body.dtype))
            out.append(res.vertices.detach().cpu().numpy().astype(np.float32))
    return np.concatenate(out) if out else np.zeros((0, body.num_vertices, 3), np.float32)


def render_fitted_clip(scene, body, body_npz_path: str | Path, vr_data_path: str | Path,
                       out_dir: str | Path, name: str, config: RenderConfig | None = None,
                       preview: bool = True, progress: ProgressFn | None = None):
    """Render a processed clip from its files: ``<name>_rgb.mp4``, depth, camera JSON, preview PNG.

    Reads the body fit ``.npz`` and ``vr_data.json`` (both over the trimmed span, one row per
    mocap frame), skins only the frames that are rendered, and calls :func:`render_clip` and
    ``render_preview`` (``<name>_preview.png``, goal marked). For a Prefect task: paths in, paths out.

    Args:
        scene: the clip's ``circle_core.scenes.Scene``.
        body: the body model the fit used (``circle_core.body.load_body_model(npz["body_model"])``).
        body_npz_path, vr_data_path: the processed clip's files.
        out_dir, name: where and under which stem to write.
        config: render settings.
        preview: also write the preview strip.
    Returns:
        (RenderResult, PreviewResult or None).
    Raises:
        InputError: the two files disagree on the number of frames.
    """
    from circle_core.atomic import load_npz
    from circle_core.errors import InputError
    from circle_core.io.vr_data import read_vr_data
    from circle_core.render.preview import PreviewConfig, render_preview

    config = (config or RenderConfig()).validate()
    fit = load_npz(body_npz_path)
    vr = read_vr_data(vr_data_path)
    n = len(fit["trans"])
    if n != vr.n_frames:
        raise InputError(body_npz_path, f"body fit has {n} frames but {Path(vr_data_path).name} has "
                                        f"{vr.n_frames}: both must cover bvh_trim_indices", where="trans")
    frames = np.arange(0, n, int(config.frame_step))
    verts = posed_vertices(body, fit, frames)
    poses = np.concatenate([vr.position, vr.quat_xyzw], axis=1)[frames]
    res = render_clip(scene, verts, body.faces, poses, config, out_dir, name,
                      head_vertex_ids=getattr(body, "head_vertex_ids", None), progress=progress,
                      mocap_frames=frames)
    prev = None
    if preview:
        prev = render_preview(scene, verts, body.faces, vr.goal, Path(out_dir) / f"{name}_preview.png",
                              PreviewConfig(backend=config.backend), title=name)
        res.paths["preview"] = prev.path
    return res, prev
