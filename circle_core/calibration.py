"""Skeleton/headset alignment (supplement A.1): the planar offset between mocap and headset frames.

The headset's forward direction and floor height are aligned with the mocap volume's by their own
calibration tools, so the two frames differ only by a horizontal translation ``o``. The eye
midpoint the headset measures lies on the head bone's forward line through its top face::

    r_e = r_ht + λ f_h + o,      o = (o_x, 0, o_z)

(the paper writes ``o = (o_x, o_y, 0)`` in Vicon's Z-up axes; ours are Y up, so the free components
are x and z and the height is not modified). With K samples that is 3K linear equations in
(o_x, o_z, λ), solved in the least-squares sense over all of them; the residual is reported.

Frames: ``eye_mid`` is in the headset (VR / scene) frame, ``head_top`` and ``head_forward`` in the
mocap frame (world axes, metres); ``p_headset = p_mocap + o``. Samples come from session.json's
``calibration`` block (:mod:`circle_core.io.session` documents it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from circle_core.errors import ConfigError

# Below this smallest singular value (of the unit-scaled system) λ and o are not separable:
# the head forward direction hardly varied over the samples.
MIN_SINGULAR_VALUE = 1e-3
MIN_SAMPLES = 2


@dataclass
class Calibration:
    """Result of :func:`solve_calibration`.

    Attributes:
        offset_m: (3,) o = (o_x, 0, o_z), metres: headset frame = mocap frame + o.
        lam: λ, metres from the head top along the head's forward direction to the eyes.
        residual_m: RMS over samples of the 3D misfit ‖r_ht + λ f_h + o - r_e‖, metres.
        max_residual_m: largest per-sample misfit, metres.
        n: number of samples used.
    """

    offset_m: np.ndarray
    lam: float
    residual_m: float
    max_residual_m: float
    n: int

    def to_json(self) -> dict:
        return {"offset_m": [float(v) for v in self.offset_m], "lam": float(self.lam),
                "residual_m": float(self.residual_m),
                "max_residual_m": float(self.max_residual_m), "n": int(self.n)}


def solve_calibration(samples=None, *, eye_mid=None, head_top=None, head_forward=None,
                      path=None) -> Calibration:
    """Least-squares planar offset and λ from calibration samples.

    Args:
        samples: a :class:`circle_core.io.session.CalibrationSamples` (or anything with
            ``eye_mid``, ``head_top``, ``head_forward`` attributes); or give the arrays:
        eye_mid: (K, 3) metres, headset frame (Y up).
        head_top: (K, 3) metres, mocap frame (world axes, Y up).
        head_forward: (K, 3) head-bone forward directions (normalised here).
        path: the session.json the samples came from, named in errors.
    Returns:
        :class:`Calibration`.
    Raises:
        ConfigError: fewer than 2 samples, or samples that cannot separate λ from o.
    """
    if samples is not None:
        eye_mid, head_top, head_forward = samples.eye_mid, samples.head_top, samples.head_forward
    e = np.asarray(eye_mid, dtype=np.float64).reshape(-1, 3)
    h = np.asarray(head_top, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(head_forward, dtype=np.float64).reshape(-1, 3)
    k = len(e)
    if not (len(h) == len(f) == k):
        raise ValueError(f"eye_mid, head_top, head_forward need equal lengths, got "
                         f"{len(e)}, {len(h)}, {len(f)}")
    if k < MIN_SAMPLES:
        raise ConfigError(path, f"calibration needs at least {MIN_SAMPLES} samples, got {k}",
                          where="field calibration.samples")
    norms = np.linalg.norm(f, axis=1)
    if np.any(norms < 1e-9):
        raise ConfigError(path, "a head_forward vector is zero",
                          where=f"field calibration.samples[{int(np.argmin(norms))}]")
    f = f / norms[:, None]
    # 1. Stack the 3K equations A @ [o_x, o_z, λ] = r_e - r_ht.  # A (K, 3, 3), b (K, 3)
    a = np.zeros((k, 3, 3))
    a[:, 0, 0] = 1.0  # x row: o_x + λ f_x
    a[:, 2, 1] = 1.0  # z row: o_z + λ f_z
    a[:, :, 2] = f  # every row: λ f
    b = e - h
    a2, b2 = a.reshape(3 * k, 3), b.reshape(3 * k)
    sv = np.linalg.svd(a2 / np.sqrt(k), compute_uv=False)
    if sv[-1] < MIN_SINGULAR_VALUE:
        raise ConfigError(path, f"calibration samples cannot separate λ from the offset "
                                f"(smallest singular value {sv[-1]:.2e} < {MIN_SINGULAR_VALUE}): "
                                f"the head must turn (and tilt) during calibration",
                          where="field calibration.samples")
    # 2. Least squares over all samples.
    x, *_ = np.linalg.lstsq(a2, b2, rcond=None)
    o = np.array([x[0], 0.0, x[1]])
    misfit = np.linalg.norm(h + x[2] * f + o - e, axis=1)
    return Calibration(offset_m=o, lam=float(x[2]), residual_m=float(np.sqrt(np.mean(misfit ** 2))),
                       max_residual_m=float(misfit.max()), n=k)


def apply_calibration(positions, calib: Calibration, direction: str = "headset_to_mocap"):
    """Move positions between the headset and mocap frames by the planar offset.

    Args:
        positions: (..., 3) metres, Y up.
        calib: the solved :class:`Calibration`.
        direction: "headset_to_mocap" (default: the headset trajectory onto the skeleton,
            ``p - o``) or "mocap_to_headset" (the skeleton into the VR scene, ``p + o``).
    Returns:
        (..., 3) metres, in the target frame.
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise ValueError(f"positions must be (..., 3), not {p.shape}")
    if direction == "headset_to_mocap":
        return p - calib.offset_m
    if direction == "mocap_to_headset":
        return p + calib.offset_m
    raise ValueError(f"direction must be headset_to_mocap or mocap_to_headset, not {direction!r}")


__all__ = ["Calibration", "solve_calibration", "apply_calibration"]
