"""File formats of a capture session: BVH, C3D, VR logs, session.json, vr_data.json.

:func:`ingest_file` is the body of ``circle ingest FILE --out OUT.npz``: one file in, canonical
arrays out (metres, Y up, DESIGN.md's ingest contract), written with no object arrays so the npz
loads with ``allow_pickle=False``:

- BVH: ``joint_names`` (J,), ``parents`` (J,), ``positions`` (F, J, 3), ``rate_hz``;
- C3D: ``labels`` (M,), ``markers`` (F, M, 3) with NaN gaps, ``rate_hz`` (+ ``residuals``);
- VR log: ``t_ms`` (N,), ``position`` (N, 3), ``quat_xyzw`` (N, 4).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from circle_core.atomic import write_npz
from circle_core.errors import InputError


def _strings(values) -> np.ndarray:
    """Fixed-width unicode array (never dtype=object)."""
    values = [str(v) for v in values]
    width = max([1] + [len(v) for v in values])
    return np.array(values, dtype=f"<U{width}")


def ingest_file(path: str | Path, out: str | Path, units: str | None = None,
                up: str | None = None) -> dict:
    """Read one capture file and write its canonical arrays to ``out`` (.npz).

    Args:
        path: a .bvh, .c3d or VR log (.json, ``circle.vr-log/1``).
        out: the .npz to write (atomically).
        units: BVH length unit ("mm" | "cm" | "m"); None for session.json or inference. C3D files
            declare their own (POINT:UNITS), so it is ignored for them.
        up: the capture's up axis ("z" | "y"); None for session.json or the format's default.
    Returns:
        a JSON-able summary (kind, frames, rate, units, what cleaning did).
    Raises:
        InputError (BVHError, C3DError, VRLogError, ConfigError): bad input, naming file and place.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such file")
    suffix = path.suffix.lower()
    summary: dict = {"path": str(path), "out": str(out)}
    if suffix == ".bvh":
        from circle_core.io.bvh import read_bvh

        m = read_bvh(path, units=units, up=up)
        positions = m.positions_world()
        write_npz(out, joint_names=_strings(m.joint_names), parents=m.parents.astype(np.int64),
                  positions=positions, rate_hz=np.float64(m.rate_hz),
                  units=np.str_(m.units), up_axis=np.str_(m.up_axis))
        summary.update(kind="bvh", frames=m.n_frames, joints=m.n_joints, rate_hz=m.rate_hz,
                       units=m.units, up_axis=m.up_axis, units_source=m.units_source)
    elif suffix == ".c3d":
        from circle_core.io.c3d import read_c3d

        md = read_c3d(path, up=up)
        write_npz(out, labels=_strings(md.labels), markers=md.markers,
                  rate_hz=np.float64(md.rate_hz), residuals=md.residuals,
                  first_frame=np.int64(md.first_frame))
        summary.update(kind="c3d", rate_hz=md.rate_hz, units=md.units, up_axis=md.up_axis,
                       first_frame=md.first_frame, **md.report())
        if units is not None and units != md.units:
            summary["note"] = f"--units {units} ignored: the file declares {md.units}"
    elif suffix == ".json":
        from circle_core.io.vrlog import FORMAT, read_vr_log

        try:
            fmt = json.loads(path.read_text()).get("format")
        except (OSError, ValueError, AttributeError):
            fmt = None
        if fmt != FORMAT:
            raise InputError(path, f"not a VR log: format is {fmt!r}, expected {FORMAT!r}",
                             where="field format")
        log = read_vr_log(path)
        write_npz(out, t_ms=log.t_ms, position=log.position, quat_xyzw=log.quat_xyzw)
        summary.update(kind="vr-log", clip_id=log.meta.clip_id, samples=len(log.t_ms),
                       duration_s=float(log.t_ms[-1] - log.t_ms[0]) / 1000.0,
                       **log.report.as_dict())
    else:
        raise InputError(path, f"unknown file type {suffix or '(none)'!r}: expected .bvh, .c3d "
                               f"or a VR log .json", where="file name")
    return summary


__all__ = ["ingest_file"]
