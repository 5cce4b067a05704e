"""C3D marker files: a checked reader over ezc3d and a minimal writer of our own.

Reading (:func:`read_c3d`) goes through ezc3d, then checks the frame count four ways — the header
(16-bit, saturates at 65,535), ``TRIAL:ACTUAL_START_FIELD``/``ACTUAL_END_FIELD`` (32-bit),
``POINT:FRAMES`` and what the file's size can hold — because a long take whose count one writer
truncated reads back silently short in another library (STACK-NOTES). Then it cleans the labels the
way real Vicon files need: ``Subject:`` prefixes stripped, duplicates renamed deterministically,
``*N`` unlabelled points and model outputs stored as points (angles, forces, moments, powers,
Plug-in Gait segment axes, centre of mass) dropped and reported. Gaps are NaN or residual < 0, never
xyz == 0. Positions come out in metres, Y up (:mod:`circle_core.frames`).

Writing (:func:`write_c3d`) is our own because ezc3d silently writes at most 65,535 frames (a
20-minute take at 120 Hz has 144,000). It writes the float, Intel (PC) flavour of the format with
the header range clamped to 65,535 and the true range in ``TRIAL:ACTUAL_START_FIELD`` /
``ACTUAL_END_FIELD`` (two 16-bit words each, low word first) and ``POINT:LONG_FRAMES`` (float).
c3d.org recommends a float ``POINT:FRAMES`` above 65,535, but ezc3d refuses to open that ("FRAMES
parameter is not an INT"); with the integer saturated at 65,535 ezc3d reads frames to the end of
the file, so long files get no block padding. ezc3d reads such a file back with every frame
(tested with 70,000 frames), and so does :func:`read_c3d`, which trusts TRIAL.
"""

from __future__ import annotations

import json
import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from circle_core.atomic import atomic_path
from circle_core.errors import C3DError, ConfigError

_UNITS = {"mm": "mm", "millimeters": "mm", "millimetres": "mm", "cm": "cm", "m": "m",
          "meters": "m", "metres": "m"}
# Parameter groups (in POINT) that list model outputs stored as points.
MODEL_OUTPUT_GROUPS = ("ANGLES", "FORCES", "MOMENTS", "POWERS", "SCALARS", "REACTIONS")
# Name patterns of model outputs, for files that omit those groups.
_MODEL_OUTPUT_RE = re.compile(
    r"(Angles?|Forces?|Moments?|Powers?|GRF|GroundReaction\w*|Cent(re|er)OfMass\w*|COM|"
    r"COMFloor)$|"
    # Plug-in Gait segment axes: origin/anterior/lateral/proximal points of each bone.
    r"^(HED|TRX|PEL|[LR](CL|HU|RA|HN|FE|TI|FO|TO))[OALP]$")
_UNLABELLED_RE = re.compile(r"^\*\d+$")
# Writer settings: residual resolution (mm per residual step) and header gap word.
WRITE_RESIDUAL_SCALE = 0.1
WRITE_MAX_GAP = 10
HEADER_FRAME_LIMIT = 65535


@dataclass
class MarkerData:
    """Labelled markers of one C3D file, in the project's world frame.

    Attributes:
        labels: (M,) cleaned, unique marker labels.
        markers: (F, M, 3) metres, Y-up world; NaN where the marker is missing.
        residuals: (F, M) the file's residuals (file units), -1 where missing.
        rate_hz: point frame rate.
        first_frame: 1-based number of the first frame in the capture (header / TRIAL).
        units: the file's POINT:UNITS ("mm" | "cm" | "m"); up_axis: "z" | "y" as converted.
        source_index: (M,) index of each kept marker among the file's points.
        duplicates: (original label, new label) for each renamed duplicate.
        unlabelled: labels of the dropped ``*N`` points.
        model_outputs: labels of the dropped model-output points.
        path: the file read.
    """

    labels: list[str]
    markers: np.ndarray
    residuals: np.ndarray
    rate_hz: float
    first_frame: int
    units: str
    up_axis: str
    source_index: np.ndarray
    duplicates: list[tuple[str, str]] = field(default_factory=list)
    unlabelled: list[str] = field(default_factory=list)
    model_outputs: list[str] = field(default_factory=list)
    path: Path | None = None

    @property
    def n_frames(self) -> int:
        return int(self.markers.shape[0])

    @property
    def gap_mask(self) -> np.ndarray:
        """(F, M) bool, True where a marker is missing."""
        return np.isnan(self.markers).any(axis=-1)

    def report(self) -> dict:
        """What cleaning did, JSON-able (for qa.json / the ingest summary)."""
        return {"frames": self.n_frames, "markers": len(self.labels),
                "gap_fraction": float(self.gap_mask.mean()) if self.markers.size else 0.0,
                "duplicates": [list(d) for d in self.duplicates],
                "unlabelled_dropped": len(self.unlabelled),
                "model_outputs_dropped": len(self.model_outputs)}


# ------------------------------------------------------------------------------------------------
# Reading
# ------------------------------------------------------------------------------------------------

def _param(params: dict, group: str, name: str):
    """A parameter's value, or None."""
    g = params.get(group)
    if not isinstance(g, dict) or name not in g:
        return None
    return g[name].get("value")


def _first_int(value) -> int | None:
    if value is None:
        return None
    arr = np.asarray(value).ravel()
    return int(round(float(arr[0]))) if arr.size else None


def _word_pair(value) -> int | None:
    """A TRIAL field: two 16-bit words (low, high) as one unsigned 32-bit number."""
    if value is None:
        return None
    arr = np.asarray(value).ravel()
    if arr.size == 0:
        return None
    low = int(arr[0]) & 0xFFFF
    high = (int(arr[1]) & 0xFFFF) if arr.size > 1 else 0
    return low + (high << 16)


def _raw_header(path: Path) -> dict:
    """The 16-bit fields of the header we cross-check (ezc3d exposes them 0-based and partially)."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(1024)
    if len(head) < 516:
        raise C3DError(path, f"too short for a C3D file ({size} bytes; a header and a parameter "
                             f"block need 1024)", where="header")
    if head[1] != 0x50:
        raise C3DError(path, f"not a C3D file: header byte 2 is {head[1]}, expected 80 (0x50)",
                       where="header")
    param_block = head[0]
    proc = head[(param_block - 1) * 512 + 3] if len(head) >= (param_block - 1) * 512 + 4 else 84
    endian = ">" if proc == 86 else "<"  # 84 Intel, 85 DEC (little-endian ints), 86 MIPS
    words = struct.unpack(endian + "12H", head[:24])
    return {"size": size, "points": words[1], "analog_per_frame": words[2],
            "first": words[3], "last": words[4], "data_start": words[8], "processor": proc}


def read_c3d(path: str | Path, up: str | None = None) -> MarkerData:
    """Read a C3D file's labelled markers, checked and cleaned (see the module docstring).

    Args:
        path: the .c3d file.
        up: the capture's up axis ("z" | "y"); None for session.json's ``mocap.up_axis``, else
            the file's ``POINT:Y_SCREEN`` (``+Y`` means Y up), else "z" (Vicon).
    Returns:
        :class:`MarkerData` in metres, Y-up world.
    Raises:
        C3DError: unreadable, no frames, or a frame count that disagrees with the file.
    """
    import ezc3d  # compiled library, imported on use

    from circle_core.frames import vicon_to_world

    path = Path(path)
    if not path.is_file():
        raise C3DError(path, "no such file")
    raw = _raw_header(path)
    try:
        c = ezc3d.c3d(str(path))
    except Exception as e:  # ezc3d raises plain RuntimeError/IOError for malformed files
        raise C3DError(path, f"ezc3d cannot read it: {e}") from None
    params = c["parameters"]
    points = c["data"]["points"]  # (4, P, F)
    residuals = np.asarray(c["data"]["meta_points"]["residuals"])  # (1, P, F)
    n_read = int(points.shape[2]) if points.ndim == 3 else 0
    n_points = int(points.shape[1]) if points.ndim == 3 else 0
    n_frames, first_frame = _check_frame_count(path, raw, params, n_read, n_points)
    points = points[..., :n_frames]  # ezc3d may read block padding of a long file as frames
    residuals = residuals[..., :n_frames]

    units_raw = _param(params, "POINT", "UNITS")
    unit_txt = (units_raw[0] if units_raw else "mm").strip().lower()
    if unit_txt not in _UNITS:
        raise C3DError(path, f"unknown POINT:UNITS {unit_txt!r}: expected mm, cm or m",
                       where="POINT:UNITS")
    units = _UNITS[unit_txt]
    rate = _param(params, "POINT", "RATE")
    rate_hz = float(np.asarray(rate).ravel()[0]) if rate is not None else float(
        c["header"]["points"]["frame_rate"])
    if not rate_hz > 0:
        raise C3DError(path, f"POINT:RATE must be > 0, got {rate_hz}", where="POINT:RATE")
    up = _resolve_up(path, up, params)

    labels_all = _labels(params, n_points)
    keep, labels, dups, unlabelled, outputs = clean_labels(labels_all, _model_output_names(params))
    keep = np.asarray(keep, dtype=np.int64)
    if np.array_equal(keep, np.arange(n_points)):
        xyz = points[:3]  # every point kept: a view, no second copy while ezc3d's is alive
    else:
        xyz = np.asarray(points[:3][:, keep, :], dtype=np.float64)  # (3, M, F)
    res = np.ascontiguousarray(residuals[0][keep, :], dtype=np.float64).T  # (F, M)
    # Free ezc3d's copy (C++ points + numpy, ~1.6 GB for a 20-minute take) before ours exist:
    # the read's peak memory is then ezc3d's alone.
    del c, points, residuals
    xyz = xyz.transpose(2, 1, 0)  # (F, M, 3) view
    gaps = np.isnan(xyz).any(axis=-1) | (res < 0)
    markers = vicon_to_world(xyz, units, up)
    del xyz
    markers[gaps] = np.nan
    res[gaps] = -1.0
    markers = np.ascontiguousarray(markers)
    return MarkerData(labels=labels, markers=markers, residuals=res, rate_hz=rate_hz,
                      first_frame=first_frame, units=units, up_axis=up, source_index=keep,
                      duplicates=dups, unlabelled=unlabelled, model_outputs=outputs, path=path)


def _check_frame_count(path: Path, raw: dict, params: dict, n_read: int,
                       n_points: int) -> tuple[int, int]:
    """The file's frame count, agreed by every source, and its first frame number."""
    header_n = raw["last"] - raw["first"] + 1 if raw["last"] >= raw["first"] else 0
    header_saturated = raw["last"] == HEADER_FRAME_LIMIT
    t_start = _word_pair(_param(params, "TRIAL", "ACTUAL_START_FIELD"))
    t_end = _word_pair(_param(params, "TRIAL", "ACTUAL_END_FIELD"))
    trial_n = t_end - t_start + 1 if t_start is not None and t_end is not None else None
    # ezc3d rewrites POINT:FRAMES to the count it read, so it is no independent source; it only
    # stands in for a saturated header without TRIAL (ezc3d then read to the end of the file).
    point_frames = _first_int(_param(params, "POINT", "FRAMES"))
    long_frames = _first_int(_param(params, "POINT", "LONG_FRAMES"))

    if trial_n is not None:
        expected, source = trial_n, "TRIAL:ACTUAL_START_FIELD/ACTUAL_END_FIELD"
    elif long_frames is not None:
        expected, source = long_frames, "POINT:LONG_FRAMES"
    elif not header_saturated:
        expected, source = header_n, "the header"
    else:
        expected, source = point_frames or 0, "POINT:FRAMES (header saturated at 65535)"
    first = t_start if trial_n is not None else raw["first"]
    if expected <= 0 or n_read == 0:
        raise C3DError(path, f"no frames ({source} gives {max(expected, 0)}, ezc3d read "
                             f"{n_read})", where="frame 1")
    checks = [("the header", header_n, not header_saturated),
              ("TRIAL:ACTUAL_START_FIELD/ACTUAL_END_FIELD", trial_n, trial_n is not None),
              ("POINT:LONG_FRAMES", long_frames, long_frames is not None)]
    for name, n, applies in checks:
        if applies and n != expected:
            raise C3DError(path, f"frame count disagrees: {source} says {expected} frames, "
                                 f"{name} says {n}", where=f"frame {min(n, expected) + 1}")
    # What the bytes after DATA_START can hold.
    is_float = _first_float(_param(params, "POINT", "SCALE"), -1.0) < 0
    word = 4 if is_float else 2
    analog_per_frame = raw["analog_per_frame"]
    frame_bytes = (n_points * 4 + analog_per_frame) * word
    data_start = _first_int(_param(params, "POINT", "DATA_START")) or raw["data_start"]
    if frame_bytes > 0:
        capacity = (raw["size"] - (data_start - 1) * 512) // frame_bytes
        if capacity < expected:
            raise C3DError(path, f"truncated: {source} says {expected} frames but the file holds "
                                 f"{max(capacity, 0)} ({raw['size']} bytes, {frame_bytes} per "
                                 f"frame from block {data_start})",
                           where=f"frame {max(capacity, 0) + 1}")
        spare = raw["size"] - (data_start - 1) * 512 - expected * frame_bytes
        if spare >= 512 + frame_bytes:  # more than block padding: frames the count leaves out
            raise C3DError(path, f"frame count disagrees with the file size: {source} says "
                                 f"{expected} frames but the data holds {capacity}",
                           where=f"frame {expected + 1}")
    padding_frames = (511 // frame_bytes) if frame_bytes > 0 else 0
    if not expected <= n_read <= expected + padding_frames:
        raise C3DError(path, f"ezc3d read {n_read} frames but {source} says {expected}",
                       where=f"frame {min(n_read, expected) + 1}")
    return expected, int(first)


def _first_float(value, default: float) -> float:
    if value is None or np.asarray(value).size == 0:
        return default
    return float(np.asarray(value).ravel()[0])


def _labels(params: dict, n_points: int) -> list[str]:
    """POINT:LABELS, LABELS2, ... up to the point count (files over 255 points split them)."""
    labels: list[str] = []
    for name in ["LABELS"] + [f"LABELS{i}" for i in range(2, 100)]:
        v = _param(params, "POINT", name)
        if v is None:
            break
        labels.extend(str(x).strip() for x in v)
    labels = labels[:n_points]
    labels += [""] * (n_points - len(labels))
    return labels


def _model_output_names(params: dict) -> set[str]:
    """Labels listed in POINT's model-output groups (ANGLES, FORCES, ... and TYPE_GROUPS)."""
    groups = set(MODEL_OUTPUT_GROUPS)
    tg = _param(params, "POINT", "TYPE_GROUPS")
    if tg:
        groups |= {str(g).strip().upper() for g in tg}
    names: set[str] = set()
    for g in groups:
        v = _param(params, "POINT", g)
        if isinstance(v, list):
            names |= {str(x).strip() for x in v if str(x).strip()}
    return names


def clean_labels(labels: list[str], model_outputs: set[str] = frozenset()):
    """Decide which points are markers and give them unique clean labels.

    Args:
        labels: (P,) the file's point labels.
        model_outputs: labels the file declares as model outputs.
    Returns:
        (keep, clean, duplicates, unlabelled, outputs): indices of kept points, their labels
        (``Subject:`` prefix stripped, duplicates renamed ``<label>_2``, ``_3``, ... in file order),
        the (old, new) renames, and the dropped unlabelled / model-output labels.
    """
    keep: list[int] = []
    clean: list[str] = []
    dups: list[tuple[str, str]] = []
    unlabelled: list[str] = []
    outputs: list[str] = []
    stripped = [lab.rsplit(":", 1)[-1].strip() for lab in labels]
    used = set()
    for i, (lab, s) in enumerate(zip(labels, stripped)):
        if not s or _UNLABELLED_RE.match(s):
            unlabelled.append(lab)
            continue
        if lab in model_outputs or s in model_outputs or _MODEL_OUTPUT_RE.search(s):
            outputs.append(lab)
            continue
        name = s
        if name in used:
            k = 2
            while f"{s}_{k}" in used or f"{s}_{k}" in stripped:
                k += 1
            name = f"{s}_{k}"
            dups.append((lab, name))
        used.add(name)
        keep.append(i)
        clean.append(name)
    return keep, clean, dups, unlabelled, outputs


def _resolve_up(path: Path, up: str | None, params: dict) -> str:
    if up is None:
        session = path.parent.parent / "session.json"
        if session.is_file():
            try:
                up = (json.loads(session.read_text()).get("mocap") or {}).get("up_axis")
            except (OSError, ValueError, AttributeError):
                up = None
    if up is None:
        ys = _param(params, "POINT", "Y_SCREEN")
        up = "y" if ys and str(ys[0]).strip().upper() in ("+Y", "Y") else "z"
    up = str(up).lower()
    if up not in ("y", "z"):
        raise ConfigError(path, f"unknown up axis {up!r}: expected 'z' or 'y'", where="up")
    return up


# ------------------------------------------------------------------------------------------------
# Writing
# ------------------------------------------------------------------------------------------------

def _group(gid: int, name: str, desc: str = "") -> bytes:
    n = name.upper().encode("ascii")
    d = desc.encode("ascii")
    return struct.pack("<bb", len(n), -gid) + n + struct.pack("<h", 3 + len(d)) + \
        struct.pack("<B", len(d)) + d


def _param_rec(gid: int, name: str, type_code: int, dims: tuple[int, ...], data: bytes,
               desc: str = "") -> bytes:
    """One parameter record; type_code -1 char, 1 byte, 2 int16, 4 float32."""
    n = name.upper().encode("ascii")
    d = desc.encode("ascii")
    body = struct.pack("<bB", type_code, len(dims)) + bytes(dims) + data + \
        struct.pack("<B", len(d)) + d
    return struct.pack("<bb", len(n), gid) + n + struct.pack("<h", 2 + len(body)) + body


def _chars(gid: int, name: str, strings: list[str], desc: str = "") -> bytes:
    width = max([1] + [len(s) for s in strings])
    if len(strings) == 1:
        return _param_rec(gid, name, -1, (width,), strings[0].ljust(width).encode("ascii"), desc)
    data = b"".join(s.ljust(width).encode("ascii") for s in strings)
    return _param_rec(gid, name, -1, (width, len(strings)), data, desc)


def _int16(gid: int, name: str, values: list[int], desc: str = "") -> bytes:
    data = struct.pack(f"<{len(values)}H", *[v & 0xFFFF for v in values])
    return _param_rec(gid, name, 2, () if len(values) == 1 else (len(values),), data, desc)


def _float(gid: int, name: str, values: list[float], desc: str = "") -> bytes:
    data = struct.pack(f"<{len(values)}f", *values)
    return _param_rec(gid, name, 4, () if len(values) == 1 else (len(values),), data, desc)


def write_c3d(path: str | Path, labels: list[str], markers_mm: np.ndarray, rate_hz: float,
              residuals: np.ndarray | None = None, first_frame: int = 1,
              units: str = "mm") -> Path:
    """Atomically write markers as a float, Intel-format C3D that long takes survive.

    Args:
        path: output .c3d.
        labels: (M,) marker labels (ASCII, M <= 255).
        markers_mm: (F, M, 3) capture frame (Vicon: Z up), in ``units``; NaN marks a gap.
        rate_hz: point frame rate.
        residuals: (F, M) residuals in ``units``, < 0 marks a gap; None for 0 everywhere.
        first_frame: 1-based number of the first frame.
        units: "mm" | "cm" | "m", written to POINT:UNITS.
    Returns:
        the path written.
    """
    markers = np.asarray(markers_mm, dtype=np.float64)
    if markers.ndim != 3 or markers.shape[2] != 3:
        raise ValueError(f"markers_mm must be (F, M, 3), not {markers.shape}")
    n_frames, n_markers, _ = markers.shape
    if len(labels) != n_markers:
        raise ValueError(f"{len(labels)} labels for {n_markers} markers")
    if not 0 < n_markers <= 255:
        raise ValueError(f"1..255 markers supported (one LABELS parameter), got {n_markers}")
    if n_frames == 0:
        raise ValueError("no frames to write")
    if units not in ("mm", "cm", "m"):
        raise ValueError(f"units must be mm, cm or m, not {units!r}")
    res = np.zeros((n_frames, n_markers)) if residuals is None else np.asarray(
        residuals, dtype=np.float64)
    if res.shape != (n_frames, n_markers):
        raise ValueError(f"residuals must be {(n_frames, n_markers)}, not {res.shape}")
    last_frame = first_frame + n_frames - 1
    scale = -WRITE_RESIDUAL_SCALE  # negative: float data; |scale| is the residual step

    # 1. Parameter section (groups then parameters), sized in whole 512-byte blocks.
    P, A, T = 1, 2, 3
    # ezc3d rejects a float POINT:FRAMES ("not an INT"), so long files store 65,535 there, and
    # the true count in TRIAL (and LONG_FRAMES); ezc3d then reads frames up to the end of file.
    frames_rec = _int16(P, "FRAMES", [min(n_frames, HEADER_FRAME_LIMIT)], "number of frames")

    def records(data_start: int) -> bytes:
        recs = [
            _group(P, "POINT", "3-D point parameters"),
            _group(A, "ANALOG", "analog data parameters"),
            _group(T, "TRIAL", "trial range"),
            _int16(P, "USED", [n_markers], "number of points"),
            frames_rec,
            _float(P, "LONG_FRAMES", [float(n_frames)], "number of frames (float)"),
            _int16(P, "DATA_START", [data_start], "first data block"),
            _float(P, "SCALE", [scale], "negative: float data"),
            _float(P, "RATE", [float(rate_hz)], "frames per second"),
            _chars(P, "UNITS", [units], "length unit"),
            _chars(P, "LABELS", [str(s) for s in labels], "point labels"),
            _chars(P, "DESCRIPTIONS", [""] * n_markers, "point descriptions"),
            _chars(P, "X_SCREEN", ["+X"]),
            _chars(P, "Y_SCREEN", ["+Z"]),
            _int16(A, "USED", [0], "number of analog channels"),
            _float(A, "RATE", [float(rate_hz)], "analog rate"),
            _float(A, "GEN_SCALE", [1.0]),
            _int16(T, "ACTUAL_START_FIELD", [first_frame & 0xFFFF, first_frame >> 16],
                   "first frame (low word, high word)"),
            _int16(T, "ACTUAL_END_FIELD", [last_frame & 0xFFFF, last_frame >> 16],
                   "last frame (low word, high word)"),
        ]
        # The last record's next-offset 0 ends the section.
        last = bytearray(recs[-1])
        name_len = abs(struct.unpack("<b", last[:1])[0])
        last[2 + name_len: 4 + name_len] = struct.pack("<h", 0)
        recs[-1] = bytes(last)
        return b"".join(recs)

    body = records(0)
    n_blocks = (4 + len(body) + 511) // 512
    data_start = 2 + n_blocks
    body = records(data_start)
    param_section = (struct.pack("<BBBB", 1, 0x50, n_blocks, 84) + body).ljust(n_blocks * 512,
                                                                               b"\0")

    # 2. Header block.
    header = bytearray(512)
    struct.pack_into("<BB", header, 0, 2, 0x50)
    struct.pack_into("<HHHHH", header, 2, n_markers, 0, min(first_frame, HEADER_FRAME_LIMIT),
                     min(last_frame, HEADER_FRAME_LIMIT), WRITE_MAX_GAP)
    struct.pack_into("<f", header, 12, scale)
    struct.pack_into("<HH", header, 16, data_start, 0)
    struct.pack_into("<f", header, 20, float(rate_hz))

    # 3. Frames: x, y, z, residual word per point; a gap is residual -1 with xyz 0.
    gaps = np.isnan(markers).any(axis=-1) | (res < 0)
    frame = np.empty((n_frames, n_markers, 4), dtype="<f4")
    frame[..., :3] = np.where(gaps[..., None], 0.0, markers)
    # ezc3d's layout of the residual word (it reads back what it writes): residual steps of
    # |scale| in bits 8-15, camera mask bits 0-7 (left 0). Vicon and py-c3d differ here.
    steps = np.clip(np.rint(res / WRITE_RESIDUAL_SCALE), 0, 255)
    frame[..., 3] = np.where(gaps, -1.0, steps * 256.0)
    data = frame.tobytes()
    # Pad to whole blocks, except for long files: ezc3d reads those to the end of the file, so
    # padding would come back as extra all-zero frames.
    pad = (-len(data)) % 512 if n_frames <= HEADER_FRAME_LIMIT else 0

    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header)
            f.write(param_section)
            f.write(data)
            f.write(b"\0" * pad)
            f.flush()
            os.fsync(f.fileno())
    return Path(path)


__all__ = ["MarkerData", "read_c3d", "write_c3d", "clean_labels", "MODEL_OUTPUT_GROUPS"]
