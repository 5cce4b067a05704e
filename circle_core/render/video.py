"""Clip render files: H.264 colour video, depth (release float16 .npy or lossless FFV1 .mkv), camera JSON.

Formats (all written atomically, frame by frame, so memory stays flat over long clips):

- ``<name>_rgb.mp4``: H.264 (libx264 through imageio-ffmpeg's bundled ffmpeg), yuv420p,
  ``+faststart``: plays in browsers and common players. The OpenCV wheel can only write ``mp4v``,
  which browsers do not play (STACK-NOTES).
- ``<name>_d.npy``: the release's depth, float16 metres, (N, H, W); 0 = no surface. ~180 MB per
  10 s clip at 640x480, so it is the release/export format, not the workspace default.
- ``<name>_d.mkv``: the workspace default: FFV1, 16-bit gray (gray16le), lossless, written by
  the bundled ffmpeg and read back with OpenCV. Each pixel holds ``round(depth_m / DEPTH_UNIT_M)``
  as uint16 with ``DEPTH_UNIT_M = 1 mm``: covers 0-65.5 m
  (the far plane is 10 m; 0.1 mm units would clip at 6.5 m, inside the larger rooms' diagonals),
  error <= 0.5 mm (finer than float16 beyond 1 m), and the uint16 values round-trip bit-exactly.
  ~20x smaller than float16 .npy.
- ``<name>_camera.json``: intrinsics (OpenCV K, size, FOV, near/far), frame step and rate, the
  mocap frame indices rendered, the depth format and unit, the backend and the whole render config.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path

import numpy as np

from circle_core.atomic import atomic_path, write_json
from circle_core.errors import DependencyError, InputError

DEPTH_UNIT_M = 0.001  # FFV1 depth: uint16 millimetres
_UINT16_MAX = 65535


def _cv2():
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")  # silence the gray16 'BGR conversion off' note
    try:
        import cv2
    except ImportError as e:  # pragma: no cover - pinned dependency
        raise DependencyError(f"OpenCV is not installed ({e}): pip install opencv-contrib-python-headless") from e
    return cv2


class _AtomicWriter:
    """Base for streaming writers: write to a temporary file, move it over the target on close."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self._stack = contextlib.ExitStack()
        self._tmp = self._stack.enter_context(atomic_path(self.path))
        self.frames = 0

    def _finish(self) -> None:
        """Flush and close the temporary file (subclasses)."""

    def close(self) -> Path:
        """Finish the file and move it into place."""
        self._finish()
        self._stack.close()
        return self.path

    def abort(self) -> None:
        """Drop the partial file (the target is untouched)."""
        with contextlib.suppress(Exception):
            self._finish()
        err = RuntimeError(f"{self.path}: write aborted")
        self._stack.__exit__(type(err), err, None)  # atomic_path removes the temporary file

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            self.abort()


class Mp4Writer(_AtomicWriter):
    """H.264 mp4 writer: ``write(rgb (H, W, 3) uint8)`` per frame.

    Args:
        path: target ``.mp4``.
        width, height: frame size in pixels (even: yuv420p halves chroma).
        fps: frame rate of the video (release: 30).
        crf: x264 constant rate factor (lower = better; 18 is visually lossless).
        preset: x264 speed preset.
    """

    def __init__(self, path: str | Path, width: int, height: int, fps: float, crf: int = 20,
                 preset: str = "veryfast"):
        if width % 2 or height % 2:
            raise InputError(path, f"H.264 yuv420p needs an even frame size, got {width}x{height}")
        super().__init__(path)
        self.size = (int(width), int(height))
        self._gen = _ffmpeg_frames(self, "libx264", "rgb24", "yuv420p",
                                   ["-crf", str(int(crf)), "-preset", preset, "-movflags", "+faststart",
                                    "-f", "mp4"], fps)

    def write(self, rgb: np.ndarray) -> None:
        rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
        if rgb.shape != (self.size[1], self.size[0], 3):
            raise ValueError(f"frame must be ({self.size[1]}, {self.size[0]}, 3), got {rgb.shape}")
        self._gen.send(rgb)
        self.frames += 1

    def _finish(self) -> None:
        if self._gen is not None:
            self._gen.close()
            self._gen = None


class DepthNpyWriter(_AtomicWriter):
    """The release's ``_d.npy``: float16 metres (N, H, W), streamed (header first, then frames).

    Args:
        path: target ``.npy``.
        n_frames, height, width: the array shape, fixed up front so nothing is buffered.
    """

    def __init__(self, path: str | Path, n_frames: int, height: int, width: int):
        super().__init__(path)
        self.shape = (int(n_frames), int(height), int(width))
        self._f = open(self._tmp, "wb")
        np.lib.format.write_array_header_1_0(
            self._f, {"descr": np.lib.format.dtype_to_descr(np.dtype("<f2")), "fortran_order": False,
                      "shape": self.shape})

    def write(self, depth_m: np.ndarray) -> None:
        """depth_m: (H, W) metres, 0 = no surface."""
        if self.frames >= self.shape[0]:
            raise ValueError(f"{self.path}: already wrote all {self.shape[0]} frames")
        d = np.asarray(depth_m)
        if d.shape != self.shape[1:]:
            raise ValueError(f"depth frame must be {self.shape[1:]}, got {d.shape}")
        self._f.write(d.astype("<f2").tobytes())
        self.frames += 1

    def _finish(self) -> None:
        if self._f is None:
            return
        f, self._f = self._f, None
        if self.frames != self.shape[0]:
            f.close()
            raise ValueError(f"{self.path}: wrote {self.frames} of {self.shape[0]} frames")
        f.flush()
        os.fsync(f.fileno())
        f.close()


def depth_to_uint16(depth_m: np.ndarray, unit_m: float = DEPTH_UNIT_M) -> np.ndarray:
    """Quantise depth (metres, 0 = none) to uint16 ``unit_m`` steps, clipped at 65535."""
    q = np.asarray(depth_m, dtype=np.float32) * np.float32(1.0 / unit_m)
    np.rint(q, out=q)
    np.clip(q, 0, _UINT16_MAX, out=q)
    return q.astype(np.uint16)


class DepthFfv1Writer(_AtomicWriter):
    """Lossless 16-bit depth video (FFV1 gray16le in .mkv), encoded by a bundled-ffmpeg subprocess.

    Not ``cv2.VideoWriter`` (which also writes it bit-exactly): that encodes on the calling thread,
    ~10 ms CPU per 640x480 frame measured here, while the ffmpeg subprocess encodes in parallel
    with the rendering and leaves the caller ~1.5 ms (quantise + pipe). Read back with OpenCV.

    Args:
        path: target ``.mkv``.
        width, height: frame size in pixels.
        fps: frame rate stored in the container.
        unit_m: metres per uint16 step (default 1 mm).
    """

    def __init__(self, path: str | Path, width: int, height: int, fps: float,
                 unit_m: float = DEPTH_UNIT_M):
        super().__init__(path)
        self.size = (int(width), int(height))
        self.unit_m = unit_m
        # FFV1 version 3 with 4 slices: multithreaded encode, per-slice CRCs
        self._gen = _ffmpeg_frames(self, "ffv1", "gray16le", "gray16le",
                                   ["-level", "3", "-slices", "4", "-threads", "2", "-f", "matroska"], fps)

    def write(self, depth_m: np.ndarray) -> None:
        """depth_m: (H, W) metres, 0 = no surface."""
        if np.shape(depth_m) != (self.size[1], self.size[0]):
            raise ValueError(f"depth frame must be ({self.size[1]}, {self.size[0]}), got {np.shape(depth_m)}")
        self._gen.send(depth_to_uint16(depth_m, self.unit_m))
        self.frames += 1

    def _finish(self) -> None:
        if self._gen is not None:
            self._gen.close()
            self._gen = None


def _ffmpeg_frames(writer: _AtomicWriter, codec: str, pix_fmt_in: str, pix_fmt_out: str,
                   output_params: list[str], fps: float):
    """A started imageio-ffmpeg frame generator writing ``writer``'s temporary file."""
    try:
        import imageio_ffmpeg
    except ImportError as e:  # pragma: no cover - pinned dependency
        writer.abort()
        raise DependencyError(f"imageio-ffmpeg is not installed ({e}): pip install imageio-ffmpeg") from e
    gen = imageio_ffmpeg.write_frames(str(writer._tmp), writer.size, fps=fps, codec=codec,
                                      pix_fmt_in=pix_fmt_in, pix_fmt_out=pix_fmt_out, quality=None,
                                      macro_block_size=1, output_params=output_params)
    gen.send(None)  # start ffmpeg
    return gen


def iter_depth_uint16(path: str | Path):
    """Yield the raw uint16 frames (H, W) of an FFV1 depth ``.mkv`` one at a time."""
    cv2 = _cv2()
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "depth video not found")
    cap = cv2.VideoCapture(str(path), cv2.CAP_FFMPEG, [cv2.CAP_PROP_CONVERT_RGB, 0])
    if not cap.isOpened():
        raise InputError(path, "not a readable video (expected FFV1 gray16le .mkv)")
    n = 0
    try:
        while True:
            ok, f = cap.read()
            if not ok:
                break
            if f.dtype != np.uint16 or f.ndim != 2:
                raise InputError(path, f"expected 16-bit gray frames, got {f.dtype} {f.shape}",
                                 where=f"frame {n}")
            n += 1
            yield f
    finally:
        cap.release()
    if n == 0:
        raise InputError(path, "depth video has no frames")


def read_depth_uint16(path: str | Path) -> np.ndarray:
    """The raw uint16 frames (N, H, W) of an FFV1 depth ``.mkv``."""
    return np.stack(list(iter_depth_uint16(path)))


def read_depth(path: str | Path, unit_m: float = DEPTH_UNIT_M) -> np.ndarray:
    """Depth of a clip as float32 metres (N, H, W), from ``_d.npy`` or ``_d.mkv``; 0 = no surface."""
    path = Path(path)
    if path.suffix == ".npy":
        if not path.is_file():
            raise InputError(path, "depth file not found")
        d = np.load(path, allow_pickle=False)
        if d.ndim != 3:
            raise InputError(path, f"depth must be (N, H, W), got shape {d.shape}")
        return d.astype(np.float32)
    if path.suffix == ".mkv":
        return read_depth_uint16(path).astype(np.float32) * np.float32(unit_m)
    raise InputError(path, "unknown depth format: expected _d.npy or _d.mkv")


def depth_mkv_to_npy(mkv_path: str | Path, npy_path: str | Path, unit_m: float = DEPTH_UNIT_M) -> Path:
    """Convert the workspace FFV1 depth to the release's float16 ``_d.npy`` (dataset export).

    Two decoding passes (count, then convert) so only one frame is in memory at a time.
    """
    first = None
    n = 0
    for f in iter_depth_uint16(mkv_path):
        first = f if first is None else first
        n += 1
    with DepthNpyWriter(npy_path, n, *first.shape) as w:
        for f in iter_depth_uint16(mkv_path):
            w.write(f.astype(np.float32) * np.float32(unit_m))
    return Path(npy_path)


def read_video_info(path: str | Path) -> dict:
    """Frame count, size and rate of a video as OpenCV sees it (what tests and QA check)."""
    cv2 = _cv2()
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(path, "OpenCV cannot open this video")
    try:
        n = 0
        while cap.grab():
            n += 1
        return {"frames": n, "width": int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)),
                "height": int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT)), "fps": cap.get(cv2.CAP_PROP_FPS),
                "fourcc": int(cap.get(cv2.CAP_PROP_FOURCC)).to_bytes(4, "little").decode("ascii", "replace")}
    finally:
        cap.release()


def read_rgb_frames(path: str | Path) -> np.ndarray:
    """All frames of a colour video as (N, H, W, 3) uint8 RGB (for tests and previews)."""
    cv2 = _cv2()
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise InputError(path, "OpenCV cannot open this video")
    frames = []
    try:
        while True:
            ok, f = cap.read()
            if not ok:
                break
            frames.append(f[..., ::-1])
    finally:
        cap.release()
    if not frames:
        raise InputError(path, "video has no frames")
    return np.stack(frames)


def write_camera_json(path: str | Path, meta: dict) -> Path:
    """Write the clip's camera metadata JSON atomically."""
    return write_json(path, meta)
