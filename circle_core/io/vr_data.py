"""``vr_data.json``: the CIRCLE release's synchronized headset track, plus our ``sync`` block.

Layout (the release's, so its viewer and users' scripts read ours)::

    {"bvh_trim_indices": [start, end],   # raw mocap frames [start, end): end - start == len(data)
     "target_bone": "RightHand",          # the hand that reaches
     "goal": [x, y, z] | null,            # metres, world (Habitat) frame
     "data": [[dt_ms, [x, y, z], [qx, qy, qz, qw]], ...],   # one entry per kept mocap frame
     "sync": {"offset_ms": ..., "confidence": ..., "method": ..., "low_confidence": bool,
              "reason": str | null}}

``data[0][0] == 0`` and timestamps are the cumulative sum of ``dt_ms`` (1000 / 120 ms each at the
mocap rate). Headset poses: metres, Y up, xyzw. ``sync.offset_ms`` follows DESIGN.md's contract:
``t_headset_ms = t_mocap_ms + offset_ms`` with ``t_mocap_ms = frame * 1000 / rate_hz`` from the raw
clip's first mocap frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from circle_core.atomic import load_json, write_json
from circle_core.errors import SchemaError


@dataclass
class SyncInfo:
    """The ``sync`` block: the clock offset and how much to trust it."""

    offset_ms: float
    confidence: float
    method: str
    low_confidence: bool = False
    reason: str | None = None

    def to_json(self) -> dict:
        return {"offset_ms": float(self.offset_ms), "confidence": float(self.confidence),
                "method": self.method, "low_confidence": bool(self.low_confidence),
                "reason": self.reason}


@dataclass
class VRData:
    """One synchronized clip's headset track at the mocap rate.

    Attributes:
        bvh_trim_indices: (start, end) raw mocap frames kept, end exclusive.
        target_bone: the reaching hand's bone name ("RightHand" / "LeftHand").
        goal: (3,) metres, world frame, or None (transition clips).
        dt_ms: (n,) time since the previous kept frame; dt_ms[0] == 0.
        position: (n, 3) headset position at each kept mocap frame, metres.
        quat_xyzw: (n, 4) headset orientation at each kept mocap frame.
        sync: the clock offset used.
        extra: other top-level fields, kept on rewrite.
    """

    bvh_trim_indices: tuple[int, int]
    target_bone: str
    goal: np.ndarray | None
    dt_ms: np.ndarray
    position: np.ndarray
    quat_xyzw: np.ndarray
    sync: SyncInfo | None = None
    extra: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(len(self.dt_ms))

    @property
    def t_ms(self) -> np.ndarray:
        """(n,) ms since the first kept frame (cumulative dt_ms)."""
        return np.cumsum(self.dt_ms)

    def to_json(self) -> dict:
        n = self.n_frames
        start, end = (int(x) for x in self.bvh_trim_indices)
        if end - start != n:
            raise ValueError(f"bvh_trim_indices {start, end} keep {end - start} frames but data "
                             f"has {n}")
        # Round the cumulative clock, not each step, so the sum of dt_ms never drifts.
        t = np.round(np.cumsum(np.asarray(self.dt_ms, dtype=np.float64)), 6)
        dt = np.diff(t, prepend=t[:1]).round(6).tolist()
        pos = np.round(np.asarray(self.position, dtype=np.float64), 6).tolist()
        quat = np.round(np.asarray(self.quat_xyzw, dtype=np.float64), 7).tolist()
        obj = {"bvh_trim_indices": [start, end], "target_bone": self.target_bone,
               "goal": None if self.goal is None else np.asarray(self.goal, float).tolist(),
               "data": [[a, b, c] for a, b, c in zip(dt, pos, quat)]}
        if self.sync is not None:
            obj["sync"] = self.sync.to_json()
        obj.update(self.extra)
        return obj


def write_vr_data(path: str | Path, vr: VRData) -> Path:
    """Atomically write ``vr_data.json`` in the release layout."""
    return write_json(path, vr.to_json(), indent=None)


def read_vr_data(path: str | Path) -> VRData:
    """Read ``vr_data.json`` (ours or the release's; ``sync`` is optional).

    Raises:
        SchemaError: naming the field or data entry that is malformed.
    """
    path = Path(path)
    obj = load_json(path)
    if not isinstance(obj, dict):
        raise SchemaError(path, "expected a JSON object", where="file")
    for key in ("bvh_trim_indices", "target_bone", "data"):
        if key not in obj:
            raise SchemaError(path, f"missing field {key!r}", where=f"field {key}")
    trim = obj["bvh_trim_indices"]
    if not (isinstance(trim, list) and len(trim) == 2 and all(isinstance(x, int) for x in trim)):
        raise SchemaError(path, f"expected [start, end] integers, got {json.dumps(trim)[:40]}",
                          where="field bvh_trim_indices")
    data = obj["data"]
    if not isinstance(data, list) or not data:
        raise SchemaError(path, "data must be a non-empty list", where="field data")
    try:
        dt = np.array([d[0] for d in data], dtype=np.float64)
        pos = np.array([d[1] for d in data], dtype=np.float64).reshape(len(data), 3)
        quat = np.array([d[2] for d in data], dtype=np.float64).reshape(len(data), 4)
    except (TypeError, ValueError, IndexError, KeyError):
        for i, d in enumerate(data):
            if not (isinstance(d, list) and len(d) == 3 and isinstance(d[1], list)
                    and len(d[1]) == 3 and isinstance(d[2], list) and len(d[2]) == 4):
                raise SchemaError(path, f"expected [dt_ms, [x, y, z], [qx, qy, qz, qw]], got "
                                        f"{json.dumps(d)[:60]}", where=f"field data[{i}]") from None
        raise SchemaError(path, "malformed data entries", where="field data") from None
    if dt[0] != 0:
        raise SchemaError(path, f"data[0][0] must be 0, got {dt[0]}", where="field data[0]")
    if trim[1] - trim[0] != len(data):
        raise SchemaError(path, f"bvh_trim_indices {trim} keep {trim[1] - trim[0]} frames but "
                                f"data has {len(data)}", where="field bvh_trim_indices")
    goal = obj.get("goal")
    sync = obj.get("sync")
    info = None
    if isinstance(sync, dict):
        info = SyncInfo(offset_ms=float(sync.get("offset_ms", np.nan)),
                        confidence=float(sync.get("confidence", np.nan)),
                        method=str(sync.get("method", "")),
                        low_confidence=bool(sync.get("low_confidence", False)),
                        reason=sync.get("reason"))
    known = {"bvh_trim_indices", "target_bone", "goal", "data", "sync"}
    return VRData(bvh_trim_indices=(trim[0], trim[1]), target_bone=str(obj["target_bone"]),
                  goal=None if goal is None else np.asarray(goal, dtype=np.float64),
                  dt_ms=dt, position=pos, quat_xyzw=quat, sync=info,
                  extra={k: v for k, v in obj.items() if k not in known})


__all__ = ["VRData", "SyncInfo", "write_vr_data", "read_vr_data"]
