"""VR headset logs (``circle.vr-log/1``): validated reader and writer.

One JSON file per clip, written by the VR app (or the studio), on the headset's own clock::

    {"format": "circle.vr-log/1", "clip_id": "...", "kind": "reaching" | "transition",
     "sequence_id": ..., "scene": ..., "task": ..., "hand": "right" | "left" | null,
     "start": [x, y, z] | {...} | null, "goal": [x, y, z] | null,
     "samples": [[t_ms, [x, y, z], [qx, qy, qz, qw]], ...],
     "mocap_request_ms": t_ms | null, "completed": bool | null,
     "completion_distance_m": float | null}

Samples: headset (eye-midpoint) pose in the headset's world frame — metres, Y up, -Z forward —
at irregular times (~72-120 Hz). ``mocap_request_ms`` is the headset time at which the app asked
the mocap system to start recording: the prior for the clock offset (sync adds the latency).

Validation: time must not go backwards (VRLogError naming the sample); repeated timestamps are
dropped (reported); quaternions are normalised when within QUAT_NORM_TOL of unit length and
rejected beyond; gaps longer than GAP_FACTOR x the median interval are reported, not fatal.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from circle_core.atomic import write_json
from circle_core.errors import VRLogError

FORMAT = "circle.vr-log/1"
KINDS = ("reaching", "transition")
HANDS = ("right", "left")
# |‖q‖ - 1| up to this is rounding in the log (normalised); beyond it the sample is corrupt.
QUAT_NORM_TOL = 1e-2
# An interval longer than this many median intervals is reported as a gap.
GAP_FACTOR = 3.0
MIN_SAMPLES = 2


@dataclass
class VRLogMeta:
    """The log's fields other than ``samples`` (positions in the headset world frame, metres)."""

    clip_id: str
    kind: str = "reaching"
    sequence_id: str | None = None
    scene: str | None = None
    task: str | None = None
    hand: str | None = None
    start: Any = None
    goal: list[float] | None = None
    mocap_request_ms: float | None = None
    completed: bool | None = None
    completion_distance_m: float | None = None
    extra: dict = field(default_factory=dict)  # unknown fields, kept on rewrite


@dataclass
class VRLogReport:
    """What validation found that was not fatal.

    Attributes:
        median_dt_ms: median sampling interval.
        gaps: (index, dt_ms) for each interval > GAP_FACTOR x median, index of the later sample.
        duplicates_dropped: sample indices dropped for repeating the previous timestamp.
        max_quat_norm_error: largest |‖q‖ - 1| before normalisation.
    """

    median_dt_ms: float
    gaps: list[tuple[int, float]]
    duplicates_dropped: list[int]
    max_quat_norm_error: float

    def as_dict(self) -> dict:
        return {"median_dt_ms": self.median_dt_ms, "gaps": [list(g) for g in self.gaps],
                "duplicates_dropped": self.duplicates_dropped,
                "max_quat_norm_error": self.max_quat_norm_error}


@dataclass
class VRLog:
    """A validated headset log.

    Attributes:
        meta: the clip's metadata.
        t_ms: (N,) strictly increasing headset-clock times, milliseconds.
        position: (N, 3) headset position, metres, headset world frame (Y up).
        quat_xyzw: (N, 4) unit quaternions, headset orientation in that frame.
        report: non-fatal findings.
        path: the file read (None when built in memory).
    """

    meta: VRLogMeta
    t_ms: np.ndarray
    position: np.ndarray
    quat_xyzw: np.ndarray
    report: VRLogReport | None = None
    path: Path | None = None


def _err(path, msg: str, where: str) -> VRLogError:
    return VRLogError(path, msg, where=where)


def _samples_to_arrays(samples: list, path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """[[t, [x,y,z], [qx,qy,qz,qw]], ...] -> (N,), (N, 3), (N, 4); VRLogError names the sample."""
    try:
        t = np.array([s[0] for s in samples], dtype=np.float64)
        pos = np.array([s[1] for s in samples], dtype=np.float64)
        quat = np.array([s[2] for s in samples], dtype=np.float64)
        ok = (t.ndim == 1 and pos.shape == (len(samples), 3) and quat.shape == (len(samples), 4)
              and all(len(s) == 3 for s in samples))
    except (TypeError, ValueError, IndexError, KeyError):
        ok = False
    if not ok:  # find the first bad sample (slow path, errors only)
        for i, s in enumerate(samples):
            good = (isinstance(s, (list, tuple)) and len(s) == 3
                    and isinstance(s[0], (int, float)) and not isinstance(s[0], bool)
                    and isinstance(s[1], (list, tuple)) and len(s[1]) == 3
                    and isinstance(s[2], (list, tuple)) and len(s[2]) == 4
                    and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                            for v in (*s[1], *s[2])))
            if not good:
                raise _err(path, f"expected [t_ms, [x, y, z], [qx, qy, qz, qw]], got "
                                 f"{json.dumps(s)[:80]}", f"sample {i}")
        raise _err(path, "samples are not [t_ms, [x, y, z], [qx, qy, qz, qw]] lists", "samples")
    return t, pos, quat


def validate_samples(t_ms, position, quat_xyzw, path=None):
    """Check and clean headset samples (see the module docstring).

    Args:
        t_ms: (N,) headset times, ms. position: (N, 3) metres. quat_xyzw: (N, 4).
        path: the file they came from, named in errors.
    Returns:
        (t_ms, position, quat_xyzw, report) with duplicates dropped and quaternions normalised.
    Raises:
        VRLogError: non-finite values, time going backwards, non-unit quaternions, < 2 samples.
    """
    t = np.asarray(t_ms, dtype=np.float64)
    pos = np.asarray(position, dtype=np.float64)
    quat = np.asarray(quat_xyzw, dtype=np.float64)
    n = len(t)
    if n < MIN_SAMPLES:
        raise _err(path, f"needs at least {MIN_SAMPLES} samples, got {n}", "samples")
    for name, arr in (("t_ms", t[:, None]), ("position", pos), ("quaternion", quat)):
        bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
        if bad.size:
            raise _err(path, f"non-finite {name} {arr[bad[0]].tolist()}", f"sample {bad[0]}")
    dt = np.diff(t)
    back = np.flatnonzero(dt < 0)
    if back.size:
        i = int(back[0]) + 1
        raise _err(path, f"time goes backwards: t_ms {t[i]:.3f} after {t[i - 1]:.3f}",
                   f"sample {i}")
    norms = np.linalg.norm(quat, axis=1)
    err = np.abs(norms - 1.0)
    bad = np.flatnonzero(err > QUAT_NORM_TOL)
    if bad.size:
        i = int(bad[0])
        raise _err(path, f"quaternion {quat[i].tolist()} has norm {norms[i]:.4f}; expected 1 "
                         f"within {QUAT_NORM_TOL}", f"sample {i}")
    dup = np.flatnonzero(dt == 0) + 1
    keep = np.ones(n, dtype=bool)
    keep[dup] = False
    t, pos, quat, norms = t[keep], pos[keep], quat[keep], norms[keep]
    if len(t) < MIN_SAMPLES:
        raise _err(path, f"needs at least {MIN_SAMPLES} distinct timestamps", "samples")
    quat = quat / norms[:, None]
    dt = np.diff(t)
    median = float(np.median(dt))
    kept_index = np.flatnonzero(keep)
    gap_at = np.flatnonzero(dt > GAP_FACTOR * median)
    gaps = [(int(kept_index[g + 1]), float(dt[g])) for g in gap_at]
    report = VRLogReport(median_dt_ms=median, gaps=gaps, duplicates_dropped=dup.tolist(),
                         max_quat_norm_error=float(err.max()))
    return t, pos, quat, report


def _meta_from_json(obj: dict, path) -> VRLogMeta:
    known = {f.name for f in fields(VRLogMeta)} - {"extra"}
    clip_id = obj.get("clip_id")
    if not isinstance(clip_id, str) or not clip_id:
        raise _err(path, f"clip_id must be a non-empty string, got {clip_id!r}", "field clip_id")
    kind = obj.get("kind", "reaching")
    if kind not in KINDS:
        raise _err(path, f"kind must be one of {', '.join(KINDS)}, got {kind!r}", "field kind")
    hand = obj.get("hand")
    if hand is not None and hand not in HANDS:
        raise _err(path, f"hand must be right, left or null, got {hand!r}", "field hand")
    goal = obj.get("goal")
    if goal is not None:
        if not (isinstance(goal, list) and len(goal) == 3
                and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in goal)):
            raise _err(path, f"goal must be [x, y, z] or null, got {json.dumps(goal)[:60]}",
                       "field goal")
        goal = [float(v) for v in goal]
    for name in ("mocap_request_ms", "completion_distance_m"):
        v = obj.get(name)
        if v is not None and (not isinstance(v, (int, float)) or isinstance(v, bool)):
            raise _err(path, f"{name} must be a number or null, got {v!r}", f"field {name}")
    completed = obj.get("completed")
    if completed is not None and not isinstance(completed, bool):
        raise _err(path, f"completed must be true, false or null, got {completed!r}",
                   "field completed")
    vals = {k: obj.get(k) for k in known}
    vals.update(clip_id=clip_id, kind=kind, hand=hand, goal=goal)
    extra = {k: v for k, v in obj.items() if k not in known and k not in ("format", "samples")}
    return VRLogMeta(**vals, extra=extra)


def read_vr_log(path: str | Path) -> VRLog:
    """Read and validate a ``circle.vr-log/1`` file.

    Returns:
        :class:`VRLog` with t_ms (N,), position (N, 3) metres, quat_xyzw (N, 4) unit, report.
    Raises:
        VRLogError: not JSON, wrong format, bad fields or samples (naming field / sample).
    """
    path = Path(path)
    try:
        obj = json.loads(path.read_text())
    except OSError as e:
        raise _err(path, f"cannot read: {e.strerror or e}", "file") from None
    except ValueError as e:
        raise _err(path, f"not valid JSON: {e}", "file") from None
    if not isinstance(obj, dict):
        raise _err(path, "expected a JSON object", "file")
    if obj.get("format") != FORMAT:
        raise _err(path, f"format must be {FORMAT!r}, got {obj.get('format')!r}", "field format")
    meta = _meta_from_json(obj, path)
    samples = obj.get("samples")
    if not isinstance(samples, list):
        raise _err(path, "samples must be a list", "field samples")
    t, pos, quat = _samples_to_arrays(samples, path)
    t, pos, quat, report = validate_samples(t, pos, quat, path)
    return VRLog(meta=meta, t_ms=t, position=pos, quat_xyzw=quat, report=report, path=path)


def vr_log_to_json(meta: VRLogMeta, t_ms, position, quat_xyzw) -> dict:
    """The JSON object of a log (values rounded: 1 µs, 1 µm, 1e-7 of a quaternion)."""
    t = np.round(np.asarray(t_ms, dtype=np.float64), 3).tolist()
    pos = np.round(np.asarray(position, dtype=np.float64), 6).tolist()
    quat = np.round(np.asarray(quat_xyzw, dtype=np.float64), 7).tolist()
    if not (len(t) == len(pos) == len(quat)):
        raise ValueError(f"t_ms, position and quat_xyzw lengths differ: {len(t)}, {len(pos)}, "
                         f"{len(quat)}")
    obj = {"format": FORMAT, "clip_id": meta.clip_id, "kind": meta.kind,
           "sequence_id": meta.sequence_id, "scene": meta.scene, "task": meta.task,
           "hand": meta.hand, "start": meta.start, "goal": meta.goal,
           "samples": [[a, b, c] for a, b, c in zip(t, pos, quat)],
           "mocap_request_ms": meta.mocap_request_ms, "completed": meta.completed,
           "completion_distance_m": meta.completion_distance_m}
    obj.update(meta.extra)
    return obj


def write_vr_log(path: str | Path, meta: VRLogMeta, t_ms, position, quat_xyzw) -> Path:
    """Atomically write a ``circle.vr-log/1`` file.

    Args:
        meta: clip metadata. t_ms: (N,) headset clock, ms. position: (N, 3) metres, headset world
            frame. quat_xyzw: (N, 4).
    """
    return write_json(path, vr_log_to_json(meta, t_ms, position, quat_xyzw), indent=None)


__all__ = ["FORMAT", "VRLog", "VRLogMeta", "VRLogReport", "read_vr_log", "write_vr_log",
           "validate_samples", "vr_log_to_json", "QUAT_NORM_TOL", "GAP_FACTOR"]
