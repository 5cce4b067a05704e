"""Synthetic marker clips straight from the body model, with known truth (tests, benchmarks).

Not the studio (``circle_core.studio`` performs whole capture sessions in scenes): this makes
short, self-contained clips for exercising the fitter in seconds - smooth random poses within
anatomical ranges, a turning, drifting root, markers skinned from a subject's latent placement
(the studio's model: vertex + 9.5 mm along the normal, moving with the vertex's skinning), sensor
noise, occlusion gaps and label swaps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from circle_core.body.base import posed_skeleton
from circle_core.fitting.latent import skin_markers
from circle_core.rotations import axis_angle_to_matrix
from circle_core.skeleton import SMPLX_JOINT_NAMES

# Per-joint (mean, std) of each axis-angle component (radians, world-aligned rest axes: X right,
# Y up, Z back) for the right side; the left side mirrors (x, -y, -z). Knees bend one way.
_POSE_STATS = {
    "spine1": ((-0.1, 0, 0), (0.15, 0.1, 0.08)), "spine2": ((0, 0, 0), (0.1, 0.08, 0.06)),
    "spine3": ((0, 0, 0), (0.1, 0.08, 0.06)), "neck": ((0, 0, 0), (0.15, 0.25, 0.1)),
    "head": ((0, 0, 0), (0.15, 0.25, 0.1)), "right_collar": ((0, 0, 0), (0.05, 0.08, 0.08)),
    "right_hip": ((0.3, 0, 0.05), (0.4, 0.15, 0.12)),
    "right_knee": ((-0.5, 0, 0), (0.35, 0.05, 0.03)),
    "right_ankle": ((0, 0, 0), (0.2, 0.1, 0.1)), "right_foot": ((0, 0, 0), (0.1, 0.03, 0.03)),
    "right_shoulder": ((0, 0, 0.3), (0.5, 0.4, 0.4)),
}
# Elbows and wrists in their anatomical frames (priors.PosePrior: flexion, twist, third axis).
_BONE_STATS = {"elbow": ((0.7, 0, 0), (0.45, 0.4, 0.05)), "wrist": ((0, 0, 0), (0.3, 0.15, 0.2))}


@dataclass
class SyntheticMarkers:
    """A synthetic clip in the shape of ``circle_core.io.c3d.MarkerData``, plus its truth.

    Attributes:
        labels: (M,) marker labels.
        markers: (F, M, 3) metres, Y-up world, NaN where occluded.
        rate_hz: frame rate.
        truth_joints: (F, 22, 3) metres.
        truth_markers: (F, M, 3) metres, noise-free, true labels.
        root_orient, pose_body, trans: (F, 3), (F, 63), (F, 3) true parameters.
        swapped: (F,) bool, frames where a marker pair exchanged labels.
    """

    labels: list[str]
    markers: np.ndarray
    rate_hz: float
    truth_joints: np.ndarray
    truth_markers: np.ndarray
    root_orient: np.ndarray
    pose_body: np.ndarray
    trans: np.ndarray
    swapped: np.ndarray
    path: str | None = None
    info: dict = field(default_factory=dict)


def random_poses(n_frames: int, rate_hz: float, rng: np.random.Generator, rest_joints,
                 key_interval_s: float = 0.6, amplitude: float = 1.0) -> np.ndarray:
    """(F, 22, 3) smooth local axis-angle poses (root zero): cubic through random key poses.

    Args:
        rest_joints: (22, 3) metres, for the arm joints' anatomical frames.
    """
    from scipy.interpolate import CubicSpline

    from circle_core.fitting.priors import PosePrior

    frames = PosePrior.build(rest_joints, dtype=torch.float64).frames.numpy()
    names = {n: i for i, n in enumerate(SMPLX_JOINT_NAMES)}
    mean = np.zeros((22, 3))
    std = np.zeros((22, 3))
    for name, (mu, sd) in _POSE_STATS.items():
        mean[names[name]], std[names[name]] = mu, sd
        if name.startswith("right_"):
            left = names["left_" + name[6:]]
            mean[left] = np.array(mu) * [1, -1, -1]
            std[left] = sd
    n_keys = max(2, int(np.ceil(n_frames / rate_hz / key_interval_s)) + 2)
    keys = mean + amplitude * std * rng.standard_normal((n_keys, 22, 3))
    knees = [names["left_knee"], names["right_knee"]]
    keys[:, knees, 0] = np.minimum(keys[:, knees, 0], 0.0)     # knees bend backwards only
    for bone, (mu, sd) in _BONE_STATS.items():
        for side in ("left", "right"):
            j = names[f"{side}_{bone}"]
            anat = np.array(mu) + amplitude * np.array(sd) * rng.standard_normal((n_keys, 3))
            if bone == "elbow":
                anat[:, 0] = np.clip(anat[:, 0], -0.7, 1.9)     # rest is bent ~0.73 rad
            keys[:, j] = anat @ frames[j]                      # theta = F^T a
    t_keys = np.arange(n_keys) * key_interval_s
    t = np.arange(n_frames) / rate_hz
    return CubicSpline(t_keys, keys, axis=0)(t)


def make_clip(body, subject, n_frames: int = 240, rate_hz: float = 120.0, seed: int = 0,
              noise_mm: float = 0.7, gap_rate: float = 0.1, swap_pairs: int = 0,
              amplitude: float = 1.0) -> SyntheticMarkers:
    """A synthetic clip of ``subject`` (a SubjectFit-like: rest_positions, skin_weights, shape).

    Args:
        n_frames: frames at ``rate_hz``.
        noise_mm: per-axis Gaussian marker noise, mm.
        gap_rate: fraction of marker samples occluded, in spans of 5-40 frames.
        swap_pairs: number of label swaps (a nearby marker pair exchanging labels over a span).
        amplitude: scale of the random pose deviations.
    """
    rng = np.random.default_rng(seed)
    dt = torch.float64
    local = random_poses(n_frames, rate_hz, rng, subject.rest_joints, amplitude=amplitude)
    t = np.arange(n_frames) / rate_hz
    yaw = rng.uniform(-np.pi, np.pi) + np.cumsum(rng.normal(0, 0.01, n_frames))
    local[:, 0] = np.stack([np.zeros(n_frames), yaw, np.zeros(n_frames)], axis=1)
    speed = rng.uniform(0.2, 1.0)
    heading = yaw - np.pi / 2
    trans = np.stack([np.cumsum(speed / rate_hz * np.cos(heading)),
                      0.02 * np.sin(2 * np.pi * 1.5 * t),
                      np.cumsum(speed / rate_hz * np.sin(heading))], axis=1)
    trans += rng.uniform(-2, 2, 3) * [1, 0, 1]
    rest_j = torch.as_tensor(subject.rest_joints, dtype=dt)
    with torch.no_grad():
        rot = axis_angle_to_matrix(torch.as_tensor(local, dtype=dt))
        g, p = posed_skeleton(rot, rest_j[None])
        tr = torch.as_tensor(trans, dtype=dt)
        m, _ = skin_markers(torch.as_tensor(subject.rest_positions, dtype=dt),
                            torch.as_tensor(subject.skin_weights, dtype=dt), rest_j, g, p, tr)
        joints = (p + tr[:, None]).numpy()
    truth = m.numpy()
    obs = truth + rng.normal(0, noise_mm * 1e-3, truth.shape)
    n_markers = truth.shape[1]
    # occlusion gaps: spans per marker until the rate is reached
    hidden = np.zeros((n_frames, n_markers), dtype=bool)
    target = gap_rate * hidden.size
    while hidden.sum() < target:
        j = rng.integers(n_markers)
        length = int(rng.integers(5, 41))
        start = int(rng.integers(0, max(1, n_frames - length)))
        hidden[start:start + length, j] = True
    obs[hidden] = np.nan
    swapped = np.zeros(n_frames, dtype=bool)
    labels = list(subject.labels)
    for _ in range(swap_pairs):
        a = int(rng.integers(n_markers))
        dist = np.linalg.norm(truth[0] - truth[0, a], axis=1)
        dist[a] = np.inf
        b = int(np.argmin(dist))                       # the nearest marker: a plausible swap
        length = int(rng.integers(10, 60))
        start = int(rng.integers(0, max(1, n_frames - length)))
        sl = slice(start, start + length)
        obs[sl, [a, b]] = obs[sl, [b, a]]
        swapped[sl] = True
    return SyntheticMarkers(labels=labels, markers=obs, rate_hz=rate_hz, truth_joints=joints,
                            truth_markers=truth, root_orient=local[:, 0],
                            pose_body=local[:, 1:].reshape(n_frames, 63), trans=trans,
                            swapped=swapped, info={"seed": seed, "noise_mm": noise_mm,
                                                   "gap_rate": gap_rate,
                                                   "swap_pairs": swap_pairs})


def perturbed_subject(layout, body, rng: np.random.Generator, shape_std: float = 0.15,
                      slide_m: float = 0.0):
    """A "true" subject: a random shape around the default, markers optionally slid off their
    layout vertex by up to ``slide_m`` along the skin (real markers are never exactly there)."""
    from circle_core.fitting.stage1 import rest_normals, subject_from_layout

    shape = np.clip(body.default_shape()[0].double().cpu().numpy()
                    + rng.normal(0, shape_std, body.shape_dim), 0.05, 0.95)
    subj = subject_from_layout(layout, body, shape=shape)
    if slide_m > 0:
        s = torch.as_tensor(shape, dtype=body.dtype)[None]
        n = rest_normals(body, s, layout.vertex_ids)
        tang = rng.normal(0, 1, n.shape)
        tang -= (tang * n).sum(1, keepdims=True) * n
        tang /= np.linalg.norm(tang, axis=1, keepdims=True)
        slide = tang * rng.uniform(0, slide_m, (len(n), 1))
        subj = subject_from_layout(layout, body, shape=shape,
                                   offsets_m=subj.offsets_m + slide)
    return subj


__all__ = ["SyntheticMarkers", "make_clip", "random_poses", "perturbed_subject"]
