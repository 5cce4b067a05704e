"""Fit results: the per-clip fit, its per-frame quality flags, and the body ``.npz`` writer.

The body ``.npz`` (DESIGN.md "Formats") is AMASS-like, so CIRCLE-release readers load it::

    trans (N, 3) m, root_orient (N, 3), pose_body (N, 63) axis-angle radians,
    poses (N, 165) = [root_orient, pose_body, zeros for jaw/eyes/hands],
    betas (S,) the body model's shape vector (anny: its 6 phenotype values in [0, 1]),
    phenotype (S,) + shape_labels (S,) (anny only), gender, mocap_frame_rate, body_model,
    joints (N, 22, 3) m Y-up, marker_error_mm (N,), quality (N,) uint8 flags (below),
    markers_used (N,), outliers (N,), frame_range (2,) [start, stop) in the raw clip's frames.

Quality flags (bits; 0 = good):

- ``FEW_MARKERS`` (1): fewer than ``min_markers_frame`` markers visible; the frame was not fit but
  interpolated between its fitted neighbours (or held at the nearest one at the ends);
  ``marker_error_mm`` is NaN when no marker was visible at all.
- ``OUTLIERS`` (2): at least one marker was rejected as an outlier (swap, ghost, jump).
- ``HIGH_ERROR`` (4): the mean marker error exceeds ``high_error_mm``.

Parameters are always finite: the writer refuses NaN/inf rather than write them as if fine.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from circle_core.atomic import write_npz
from circle_core.errors import PipelineError

if TYPE_CHECKING:
    from circle_core.fitting.stage1 import SubjectFit

FEW_MARKERS = 1
OUTLIERS = 2
HIGH_ERROR = 4
QUALITY_FLAGS = {"few_markers": FEW_MARKERS, "outliers": OUTLIERS, "high_error": HIGH_ERROR}

NUM_POSES = 165  # SMPL-X axis-angle layout: root 3 + body 63 + jaw/eyes 9 + hands 90


@dataclass
class ClipFit:
    """Stage II result for one clip (or a span of it).

    Attributes:
        root_orient: (N, 3) axis-angle radians, body rotation about the rest pelvis.
        pose_body: (N, 63) axis-angle radians, joints 1..21 local, world-aligned rest axes.
        trans: (N, 3) metres, Y-up world.
        joints: (N, 22, 3) metres, Y-up world, SMPL-X order.
        marker_error_mm: (N,) mean distance of the used markers to the fitted ones, mm
            (NaN where no marker was visible).
        quality: (N,) uint8 flags (module docstring).
        markers_used: (N,) markers in the data term after outlier rejection.
        outliers: (N,) markers rejected as outliers.
        frame_start: first raw-clip frame fitted; the fit covers [frame_start, frame_start + N).
        rate_hz: mocap frame rate.
        report: JSON-able summary (errors, flags, timing, warnings).
    """

    root_orient: np.ndarray
    pose_body: np.ndarray
    trans: np.ndarray
    joints: np.ndarray
    marker_error_mm: np.ndarray
    quality: np.ndarray
    markers_used: np.ndarray
    outliers: np.ndarray
    frame_start: int
    rate_hz: float
    report: dict = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(len(self.trans))

    def poses(self) -> np.ndarray:
        """(N, 165) AMASS/SMPL-X layout: root, body, zeros for jaw, eyes and hands."""
        out = np.zeros((self.num_frames, NUM_POSES), dtype=np.float32)
        out[:, :3] = self.root_orient
        out[:, 3:66] = self.pose_body
        return out


def _gender_from_phenotype(shape: np.ndarray, body_model: str) -> str:
    """anny's gender phenotype is 0 male .. 1 female; mixed values are "neutral"."""
    if body_model != "anny" or len(shape) == 0:
        return "neutral"
    g = float(shape[0])
    return "male" if g < 1 / 3 else "female" if g > 2 / 3 else "neutral"


def write_body_npz(path: str | Path, clip_fit: ClipFit, subject_fit: "SubjectFit",
                   rate_hz: float, body, gender: str | None = None) -> Path:
    """Write the body ``.npz`` of one clip (atomic; module docstring for the keys).

    Args:
        path: target ``.npz``.
        clip_fit: stage II result.
        subject_fit: stage I result (the shape).
        rate_hz: mocap frame rate written as ``mocap_frame_rate``.
        body: the body model (its ``name`` and ``shape_labels``).
        gender: "male" | "female" | "neutral"; default from session.json's subject if the caller
            has it, else from anny's gender phenotype.
    Raises:
        PipelineError: a parameter array holds NaN/inf (never written as if fine).
    """
    params = {"trans": clip_fit.trans, "root_orient": clip_fit.root_orient,
              "pose_body": clip_fit.pose_body, "joints": clip_fit.joints,
              "betas": subject_fit.shape}
    for name, arr in params.items():
        if not np.all(np.isfinite(arr)):
            bad = np.argwhere(~np.isfinite(np.asarray(arr).reshape(len(arr), -1)))[0]
            raise PipelineError(f"{path}: fitted {name} is not finite (first at row {bad[0]}); "
                                f"refusing to write it")
    n = clip_fit.num_frames
    for name, arr in (("pose_body", clip_fit.pose_body), ("joints", clip_fit.joints),
                      ("marker_error_mm", clip_fit.marker_error_mm),
                      ("quality", clip_fit.quality)):
        if len(arr) != n:
            raise PipelineError(f"{path}: {name} has {len(arr)} rows, trans has {n}")
    shape = np.asarray(subject_fit.shape, dtype=np.float32)
    arrays = {
        "trans": clip_fit.trans.astype(np.float32),
        "root_orient": clip_fit.root_orient.astype(np.float32),
        "pose_body": clip_fit.pose_body.astype(np.float32),
        "poses": clip_fit.poses(),
        "betas": shape,
        "gender": np.array(gender or _gender_from_phenotype(shape, body.name)),
        "mocap_frame_rate": np.array(float(rate_hz)),
        "body_model": np.array(body.name),
        "joints": clip_fit.joints.astype(np.float32),
        "marker_error_mm": clip_fit.marker_error_mm.astype(np.float32),
        "quality": clip_fit.quality.astype(np.uint8),
        "markers_used": clip_fit.markers_used.astype(np.int16),
        "outliers": clip_fit.outliers.astype(np.int16),
        "frame_range": np.array([clip_fit.frame_start, clip_fit.frame_start + n], dtype=np.int64),
    }
    if body.name == "anny":
        arrays["phenotype"] = shape
        arrays["shape_labels"] = np.array(list(body.shape_labels))
    return write_npz(path, **arrays)


__all__ = ["ClipFit", "write_body_npz", "FEW_MARKERS", "OUTLIERS", "HIGH_ERROR",
           "QUALITY_FLAGS", "NUM_POSES"]
