"""``session.json`` (``circle.session/1``): one raw capture session's description.

Schema (every field checked on read; SchemaError names the field)::

    {"format": "circle.session/1",
     "session_id": "s001", "date": "2026-12-14",
     "subject": {"id": "p01", "height_m": 1.75, "gender": "female" | "male" | "neutral"},
     "mocap": {"rate_hz": 120, "units": "mm" | "cm" | "m", "up_axis": "z" | "y"},
     "calibration": {"samples": [{"eye_mid": [x, y, z], "head_top": [x, y, z],
                                  "head_forward": [x, y, z]}, ...]},
     "clips": ["clip_0001", ...]}

Calibration samples (supplement A.1, solved by :mod:`circle_core.calibration`) are simultaneous
measurements taken while the actor stands in the volume turning the head, all in the project's
world axes (metres, Y up, -Z forward):

- ``eye_mid``: the midpoint of the eyes as the headset reports it, in the headset's frame;
- ``head_top``: the midpoint of the head bone's top face from mocap, converted to world axes
  (mocap frame: it differs from the headset frame by the unknown planar offset);
- ``head_forward``: the head bone's forward direction from mocap (normalised on read).

The two frames share orientation and floor height, so ``eye_mid = head_top + λ head_forward + o``
with ``o = (o_x, 0, o_z)``. At least 2 samples with different ``head_forward`` are needed; the
studio writes a few dozen. Unknown fields are kept and written back.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from circle_core.atomic import load_json, write_json
from circle_core.errors import SchemaError

FORMAT = "circle.session/1"
GENDERS = ("female", "male", "neutral")
UNITS = ("mm", "cm", "m")
UP_AXES = ("z", "y")


@dataclass
class Subject:
    """The actor: id, height in metres, gender (for the body model)."""

    id: str
    height_m: float
    gender: str = "neutral"


@dataclass
class MocapSettings:
    """How the mocap files of the session are written."""

    rate_hz: float = 120.0  # paper 3.1: Vicon at 120 FPS
    units: str = "mm"  # Vicon's default length unit
    up_axis: str = "z"  # Vicon's default up axis


@dataclass
class CalibrationSamples:
    """A.1 calibration measurements, world axes, metres (see the module docstring).

    Attributes:
        eye_mid: (K, 3) headset eye midpoint, headset frame.
        head_top: (K, 3) head bone top-face midpoint, mocap frame.
        head_forward: (K, 3) unit head-bone forward vectors.
    """

    eye_mid: np.ndarray
    head_top: np.ndarray
    head_forward: np.ndarray

    def __len__(self) -> int:
        return int(self.eye_mid.shape[0])

    def to_json(self) -> dict:
        return {"samples": [{"eye_mid": e, "head_top": h, "head_forward": f} for e, h, f in
                            zip(np.round(self.eye_mid, 6).tolist(),
                                np.round(self.head_top, 6).tolist(),
                                np.round(self.head_forward, 7).tolist())]}


@dataclass
class Session:
    """A parsed session.json."""

    session_id: str
    date: str
    subject: Subject
    mocap: MocapSettings
    calibration: CalibrationSamples | None
    clips: list[str]
    extra: dict = field(default_factory=dict)
    path: Path | None = None

    def to_json(self) -> dict:
        obj = {"format": FORMAT, "session_id": self.session_id, "date": self.date,
               "subject": {"id": self.subject.id, "height_m": self.subject.height_m,
                           "gender": self.subject.gender},
               "mocap": {"rate_hz": self.mocap.rate_hz, "units": self.mocap.units,
                         "up_axis": self.mocap.up_axis},
               "calibration": None if self.calibration is None else self.calibration.to_json(),
               "clips": list(self.clips)}
        obj.update(self.extra)
        return obj


def _need(obj: dict, key: str, types, path, where: str):
    if key not in obj:
        raise SchemaError(path, f"missing field {key!r}", where=f"field {where}")
    v = obj[key]
    if not isinstance(v, types) or isinstance(v, bool):  # JSON true is not a number or id
        tn = types.__name__ if isinstance(types, type) else "/".join(t.__name__ for t in types)
        raise SchemaError(path, f"expected {tn}, got {json.dumps(v)[:60]}", where=f"field {where}")
    return v


def _vec3(v, path, where: str) -> list[float]:
    if not (isinstance(v, list) and len(v) == 3 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)
            for x in v)):
        raise SchemaError(path, f"expected [x, y, z] of finite numbers, got {json.dumps(v)[:60]}",
                          where=f"field {where}")
    return [float(x) for x in v]


def parse_calibration(obj, path=None) -> CalibrationSamples | None:
    """The ``calibration`` block -> :class:`CalibrationSamples` (None when absent/null)."""
    if obj is None:
        return None
    if not isinstance(obj, dict) or not isinstance(obj.get("samples"), list):
        raise SchemaError(path, "calibration must be {\"samples\": [...]}",
                          where="field calibration")
    eyes, tops, fwds = [], [], []
    for i, s in enumerate(obj["samples"]):
        w = f"calibration.samples[{i}]"
        if not isinstance(s, dict):
            raise SchemaError(path, "expected {eye_mid, head_top, head_forward}",
                              where=f"field {w}")
        for key in ("eye_mid", "head_top", "head_forward"):
            if key not in s:
                raise SchemaError(path, f"missing field {key!r}", where=f"field {w}")
        eyes.append(_vec3(s["eye_mid"], path, f"{w}.eye_mid"))
        tops.append(_vec3(s["head_top"], path, f"{w}.head_top"))
        f = np.asarray(_vec3(s["head_forward"], path, f"{w}.head_forward"))
        n = float(np.linalg.norm(f))
        if n < 1e-6:
            raise SchemaError(path, "head_forward must be a non-zero direction",
                              where=f"field {w}.head_forward")
        fwds.append(f / n)
    return CalibrationSamples(np.asarray(eyes).reshape(-1, 3), np.asarray(tops).reshape(-1, 3),
                              np.asarray(fwds).reshape(-1, 3))


def parse_session(obj, path=None) -> Session:
    """Validate a session.json object (SchemaError naming the field on any problem)."""
    if not isinstance(obj, dict):
        raise SchemaError(path, "expected a JSON object", where="file")
    if obj.get("format") != FORMAT:
        raise SchemaError(path, f"format must be {FORMAT!r}, got {obj.get('format')!r}",
                          where="field format")
    sid = _need(obj, "session_id", str, path, "session_id")
    date = _need(obj, "date", str, path, "date")
    subj = _need(obj, "subject", dict, path, "subject")
    subject = Subject(id=str(_need(subj, "id", (str, int), path, "subject.id")),
                      height_m=float(_need(subj, "height_m", (int, float), path,
                                           "subject.height_m")),
                      gender=subj.get("gender", "neutral"))
    if not 0.5 <= subject.height_m <= 2.6:
        raise SchemaError(path, f"height_m must be 0.5..2.6, got {subject.height_m}",
                          where="field subject.height_m")
    if subject.gender not in GENDERS:
        raise SchemaError(path, f"gender must be one of {', '.join(GENDERS)}, got "
                                f"{subject.gender!r}", where="field subject.gender")
    mc = _need(obj, "mocap", dict, path, "mocap")
    mocap = MocapSettings(rate_hz=float(mc.get("rate_hz", 120.0)), units=mc.get("units", "mm"),
                          up_axis=str(mc.get("up_axis", "z")).lower())
    if not mocap.rate_hz > 0:
        raise SchemaError(path, f"rate_hz must be > 0, got {mocap.rate_hz}",
                          where="field mocap.rate_hz")
    if mocap.units not in UNITS:
        raise SchemaError(path, f"units must be one of {', '.join(UNITS)}, got {mocap.units!r}",
                          where="field mocap.units")
    if mocap.up_axis not in UP_AXES:
        raise SchemaError(path, f"up_axis must be 'z' or 'y', got {mocap.up_axis!r}",
                          where="field mocap.up_axis")
    calibration = parse_calibration(obj.get("calibration"), path)
    clips = _need(obj, "clips", list, path, "clips")
    for i, c in enumerate(clips):
        if not isinstance(c, str) or not c:
            raise SchemaError(path, f"clip ids must be non-empty strings, got {c!r}",
                              where=f"field clips[{i}]")
    if len(set(clips)) != len(clips):
        dup = next(c for c in clips if clips.count(c) > 1)
        raise SchemaError(path, f"clip id {dup!r} listed twice", where="field clips")
    known = {"format", "session_id", "date", "subject", "mocap", "calibration", "clips"}
    return Session(sid, date, subject, mocap, calibration, list(clips),
                   extra={k: v for k, v in obj.items() if k not in known},
                   path=None if path is None else Path(path))


def read_session(path: str | Path) -> Session:
    """Read and validate ``session.json``."""
    path = Path(path)
    obj = load_json(path)
    return parse_session(obj, path)


def write_session(path: str | Path, session: Session) -> Path:
    """Atomically write ``session.json`` (validated first, so a bad one is never written)."""
    obj = session.to_json()
    parse_session(obj, path)
    return write_json(path, obj)


__all__ = ["FORMAT", "Session", "Subject", "MocapSettings", "CalibrationSamples",
           "read_session", "write_session", "parse_session", "parse_calibration"]
