"""The studio's sensors: a VR headset on its own clock, Vicon-like marker noise and occlusions,
and the faults a real capture has (marker label swaps, skeleton joint jumps).

Headset (:func:`headset_times`, :func:`headset_track`): samples at ~``rate_hz`` with jittered
intervals and occasional dropped samples, on the headset clock. A sample at headset time
``t_h`` shows the actor at mocap time ``t_h - offset_ms`` (DESIGN.md's offset), interpolated
from the 120-FPS motion (linear positions, slerp rotations). The reported point is the eye
midpoint, rigid on the head bone; its frame is the mocap world shifted by the A.1 planar offset
``o`` (orientation and floor height already agree after the headset's own calibration).

Head geometry (:class:`HeadGeometry`): the head bone's top-face midpoint (the BVH's head End
Site) and the eye midpoint, both rigid in the head's rest frame. The studio's skeleton defines the
head bone's forward direction as pointing from the head top through the eyes, so the supplement's
A.1 model ``r_e = r_ht + λ f_h + o`` holds exactly (up to sensor noise) with λ = their distance.

Markers (:func:`marker_observations`): white Gaussian noise per coordinate, positive residuals
of about the noise size, occlusion spans (NaN, residual -1). Faults: :func:`swap_markers`
exchanges two markers' labels over a span; :func:`jump_joint` adds a rotation to one skeleton
joint for a frame or a few.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from circle_core.skeleton import SMPLX_JOINT_NAMES

_J = {name: i for i, name in enumerate(SMPLX_JOINT_NAMES)}


# ------------------------------------------------------------------------------------------------
# Head geometry
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class HeadGeometry:
    """Rigid points on the head, in the head joint's rest frame (metres, offsets from the joint).

    Attributes:
        top: (3,) the head bone's top-face midpoint (crown), the BVH head End Site.
        eye: (3,) the eye midpoint (what the headset reports).
    """

    top: np.ndarray
    eye: np.ndarray

    @property
    def forward(self) -> np.ndarray:
        """(3,) unit head-bone forward in the rest frame: from the head top through the eyes."""
        d = self.eye - self.top
        return d / np.linalg.norm(d)

    @property
    def lam(self) -> float:
        """λ of A.1: distance from the head top to the eye midpoint, metres."""
        return float(np.linalg.norm(self.eye - self.top))


def head_geometry(rest_vertices: np.ndarray, skin_weights: np.ndarray, rest_joints: np.ndarray,
                  skin_vertex_ids: np.ndarray | None = None) -> HeadGeometry:
    """Find the crown and the eye midpoint on a rest-pose body.

    The crown is the highest head vertex; the eyes sit 11.5 cm below it on an average adult
    (scaled by the head's height above the head joint), 1.5 cm behind the front of the face at
    that height (the nose bridge's surface).

    Args:
        rest_vertices: (V, 3) metres, rest pose, Y up, facing -Z.
        skin_weights: (V, 22).
        rest_joints: (22, 3) metres.
        skin_vertex_ids: optional outer-skin vertex ids.
    """
    v = np.asarray(rest_vertices, dtype=np.float64)
    pool = np.arange(len(v)) if skin_vertex_ids is None else np.asarray(skin_vertex_ids)
    head = pool[np.argmax(np.asarray(skin_weights)[pool], axis=1) == _J["head"]]
    hv = v[head]
    joint = np.asarray(rest_joints, dtype=np.float64)[_J["head"]]
    top_y = float(hv[:, 1].max())
    top = np.array([joint[0], top_y, float(hv[np.argmax(hv[:, 1]), 2])])
    scale = (top_y - joint[1]) / 0.15  # anny's average adult: crown ~15 cm above the head joint
    eye_y = top_y - 0.115 * scale
    band = hv[(np.abs(hv[:, 1] - eye_y) < 0.012) & (np.abs(hv[:, 0] - joint[0]) < 0.03)]
    front_z = float(band[:, 2].min()) if len(band) else float(joint[2] - 0.1)
    eye = np.array([joint[0], eye_y, front_z + 0.015 * scale])
    return HeadGeometry(top=top - joint, eye=eye - joint)


# ------------------------------------------------------------------------------------------------
# Headset
# ------------------------------------------------------------------------------------------------

def headset_times(rng: np.random.Generator, t0_ms: float, t1_ms: float, rate_hz: float,
                  jitter_ms: float, drop_rate: float) -> np.ndarray:
    """Irregular headset sample times in [t0_ms, t1_ms] (headset clock).

    Intervals are ``1000 / rate_hz`` plus Gaussian jitter (clipped to keep them positive); each
    sample is dropped with probability ``drop_rate`` (a missed frame: the interval doubles).

    Returns:
        (N,) strictly increasing float64 ms, first = t0_ms.
    """
    period = 1000.0 / rate_hz
    n = int(np.ceil((t1_ms - t0_ms) / period * 1.1)) + 8
    dt = period + jitter_ms * rng.standard_normal(n)
    dt = np.clip(dt, 0.25 * period, 1.75 * period)
    t = t0_ms + np.concatenate([[0.0], np.cumsum(dt)])
    t = t[t <= t1_ms]
    keep = rng.random(len(t)) >= drop_rate
    keep[0] = keep[-1] = True
    return t[keep]


def headset_track(t_headset_ms: np.ndarray, offset_ms: float, rate_hz: float,
                  head_pos: np.ndarray, head_rot: np.ndarray, geometry: HeadGeometry,
                  planar_offset_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The headset's reported poses at its sample times.

    Args:
        t_headset_ms: (N,) headset clock.
        offset_ms: the headset time of ``head_pos[0]`` (with ``head_pos`` starting at mocap frame
            0 this is DESIGN.md's clock offset; the studio passes the actor's whole timeline,
            which starts before the mocap does, and that timeline's start time).
        rate_hz: frame rate of ``head_pos`` / ``head_rot``.
        head_pos: (F, 3) metres, Y-up world: the head joint per frame.
        head_rot: (F, 3, 3) head joint global rotations.
        geometry: eye point on the head.
        planar_offset_m: (3,) o = (o_x, 0, o_z): headset frame = mocap world + o.
    Returns:
        position (N, 3) metres in the headset frame, quat_xyzw (N, 4) (headset forward is the
        head's rest -Z axis rotated by the head).
    """
    f = np.clip((np.asarray(t_headset_ms) - offset_ms) * rate_hz / 1000.0, 0.0, len(head_pos) - 1)
    i0 = np.minimum(np.floor(f).astype(np.int64), len(head_pos) - 2)
    w = (f - i0)[:, None]
    pos = head_pos[i0] * (1.0 - w) + head_pos[i0 + 1] * w
    frames = np.arange(len(head_pos), dtype=np.float64)
    rots = Slerp(frames, Rotation.from_matrix(head_rot))(f)
    eye = pos + rots.apply(geometry.eye) + np.asarray(planar_offset_m)[None]
    quat = rots.as_quat()  # scipy: xyzw
    quat = np.where(quat[:, 3:4] < 0, -quat, quat)  # w >= 0: one sign convention in the log
    return eye, quat


def calibration_samples(rng: np.random.Generator, head_pos: np.ndarray, head_rot: np.ndarray,
                        geometry: HeadGeometry, planar_offset_m: np.ndarray,
                        headset_noise_m: float = 0.0005, mocap_noise_m: float = 0.0008
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A.1 calibration measurements for K head poses.

    Args:
        head_pos: (K, 3) metres, head joint positions (mocap world).
        head_rot: (K, 3, 3) head global rotations.
        geometry: head top / eye points.
        planar_offset_m: (3,) the true o.
    Returns:
        eye_mid (K, 3) headset frame, head_top (K, 3) mocap frame, head_forward (K, 3) unit.
    """
    top = head_pos + np.einsum("kab,b->ka", head_rot, geometry.top)
    eye = head_pos + np.einsum("kab,b->ka", head_rot, geometry.eye)
    fwd = np.einsum("kab,b->ka", head_rot, geometry.forward)
    k = len(head_pos)
    eye_mid = eye + np.asarray(planar_offset_m)[None] + headset_noise_m * rng.standard_normal((k, 3))
    head_top = top + mocap_noise_m * rng.standard_normal((k, 3))
    return eye_mid, head_top, fwd


# ------------------------------------------------------------------------------------------------
# Markers
# ------------------------------------------------------------------------------------------------

@dataclass
class MarkerObservation:
    """What the optical system reports for one clip.

    Attributes:
        markers_m: (F, M, 3) metres, Y-up world, noisy, NaN in gaps (after any swap).
        residuals_mm: (F, M) positive reconstruction residuals, -1 in gaps.
        gaps: list of (marker index, start frame, end frame exclusive).
    """

    markers_m: np.ndarray
    residuals_mm: np.ndarray
    gaps: list[tuple[int, int, int]]


def marker_observations(rng: np.random.Generator, true_m: np.ndarray, noise_mm: float,
                        gap_rate: float, gap_frames: tuple[int, int]) -> MarkerObservation:
    """Noise and occlusion spans on true marker trajectories.

    Args:
        true_m: (F, M, 3) metres, true marker centres.
        noise_mm: std per coordinate.
        gap_rate: expected fraction of marker samples inside occlusion spans.
        gap_frames: (lo, hi) span lengths, uniform.
    """
    f, m, _ = true_m.shape
    noise = noise_mm * rng.standard_normal((f, m, 3))
    obs = true_m + noise * 1e-3
    # Vicon residual: RMS ray miss of the reconstruction, about the noise scale, always > 0
    res = np.abs(noise).mean(axis=2) * 0.8 + 0.15 + 0.1 * rng.random((f, m))
    gaps: list[tuple[int, int, int]] = []
    if gap_rate > 0 and f > 2:
        lo, hi = gap_frames
        mean_len = 0.5 * (lo + hi)
        n_gaps = rng.poisson(gap_rate * f * m / mean_len)
        for _ in range(int(n_gaps)):
            k = int(rng.integers(m))
            length = int(rng.integers(lo, hi + 1))
            start = int(rng.integers(0, max(1, f - length)))
            end = min(f, start + length)
            gaps.append((k, start, end))
        gaps.sort()
        for k, s, e in gaps:
            obs[s:e, k] = np.nan
            res[s:e, k] = -1.0
        gaps = _merge_spans(gaps)
    return MarkerObservation(markers_m=obs, residuals_mm=res, gaps=gaps)


def _merge_spans(spans: list[tuple[int, int, int]]) -> list[tuple[int, int, int]]:
    out: list[tuple[int, int, int]] = []
    for k, s, e in sorted(spans):
        if out and out[-1][0] == k and s <= out[-1][2]:
            out[-1] = (k, out[-1][1], max(out[-1][2], e))
        else:
            out.append((k, s, e))
    return out


# Marker pairs close enough on the body for a labeller to confuse them.
SWAP_PAIRS: tuple[tuple[str, str], ...] = (
    ("LWRA", "LWRB"), ("RWRA", "RWRB"), ("LFHD", "RFHD"), ("LBHD", "RBHD"), ("LKNE", "LTHI"),
    ("RKNE", "RTHI"), ("LTOE", "LMT1"), ("RTOE", "RMT1"), ("LELB", "LUPA"), ("RELB", "RUPA"),
    ("LANK", "LHEE"), ("RANK", "RHEE"), ("CLAV", "STRN"), ("LFIN", "LTHM"), ("RFIN", "RTHM"),
)


def swap_markers(rng: np.random.Generator, obs: MarkerObservation, labels: tuple[str, ...],
                 span_frames: tuple[int, int] = (24, 180)) -> dict:
    """Exchange two nearby markers' data over a span (the label swap a QA check must catch).

    Modifies ``obs`` in place. Returns the truth: {"labels": [a, b], "frames": [start, end)}.
    """
    pairs = [p for p in SWAP_PAIRS if p[0] in labels and p[1] in labels]
    a, b = pairs[int(rng.integers(len(pairs)))]
    ia, ib = labels.index(a), labels.index(b)
    f = obs.markers_m.shape[0]
    length = int(min(f - 2, rng.integers(span_frames[0], span_frames[1] + 1)))
    start = int(rng.integers(1, max(2, f - length)))
    end = min(f, start + length)
    for arr in (obs.markers_m, obs.residuals_mm):
        tmp = arr[start:end, ia].copy()
        arr[start:end, ia] = arr[start:end, ib]
        arr[start:end, ib] = tmp
    return {"labels": [a, b], "frames": [start, end]}


# Skeleton joints whose solve can glitch (limb and spine joints, not the root).
JUMP_JOINTS: tuple[str, ...] = ("left_elbow", "right_elbow", "left_knee", "right_knee",
                                "left_shoulder", "right_shoulder", "spine2", "neck",
                                "left_wrist", "right_wrist")


def jump_joint(rng: np.random.Generator, local_rotmats: np.ndarray,
               frames: tuple[int, int] = (1, 3), angle_deg: tuple[float, float] = (35.0, 80.0)
               ) -> tuple[np.ndarray, dict]:
    """A joint-value jump: one joint's local rotation is off by a large angle for a few frames.

    Args:
        local_rotmats: (F, 22, 3, 3) the true local rotations (not modified).
    Returns:
        the faulty copy, and the truth {"joint": name, "frames": [start, end), "angle_deg": a}.
    """
    f = len(local_rotmats)
    out = local_rotmats.copy()
    joint = JUMP_JOINTS[int(rng.integers(len(JUMP_JOINTS)))]
    j = _J[joint]
    length = int(rng.integers(frames[0], frames[1] + 1))
    start = int(rng.integers(f // 5, max(f // 5 + 1, f - f // 5 - length)))
    end = min(f, start + length)
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    angle = float(rng.uniform(*angle_deg))
    kick = Rotation.from_rotvec(np.radians(angle) * axis).as_matrix()
    out[start:end, j] = out[start:end, j] @ kick
    return out, {"joint": joint, "frames": [start, end], "angle_deg": round(angle, 3)}


__all__ = ["HeadGeometry", "head_geometry", "headset_times", "headset_track",
           "calibration_samples", "MarkerObservation", "marker_observations", "SWAP_PAIRS",
           "swap_markers", "JUMP_JOINTS", "jump_joint"]
