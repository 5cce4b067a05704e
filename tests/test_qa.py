"""QA checks on hand-made signals with known answers."""

from __future__ import annotations

import numpy as np

from circle_core.qa import (ClipSignals, QAConfig, clip_statistics, completion_distance,
                            detect_marker_swaps, max_joint_acceleration, max_local_angular_velocity,
                            session_verdicts)
from circle_core.rotations import axis_angle_to_matrix

RATE = 120.0


def walking_markers(F=600, M=20, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.uniform(-0.3, 0.3, size=(M, 3)) + [0, 1, 0]
    t = np.arange(F) / RATE
    path = np.stack([0.8 * t, 0.02 * np.sin(2 * np.pi * 2 * t), -0.3 * t], axis=1)
    return base[None] + path[:, None] + rng.normal(scale=0.001, size=(F, M, 3))


def test_a_label_swap_is_detected_and_occlusion_is_not():
    x = walking_markers()
    clean = detect_marker_swaps(x)
    assert len(clean) == 0
    occluded = x.copy()
    occluded[100:140, 3] = np.nan
    assert len(detect_marker_swaps(occluded)) == 0
    swapped = x.copy()
    swapped[300:320, [4, 9]] = swapped[300:320, [9, 4]]
    hits = detect_marker_swaps(swapped)
    frames = set(hits[:, 0].tolist())
    assert {299, 319} <= frames <= {299, 300, 319, 320}  # entering and leaving the swapped span
    assert {tuple(sorted(h[1:])) for h in hits} == {(4, 9)}
    assert len(detect_marker_swaps(swapped, predict=False)) > 0


def test_fast_markers_close_together_are_not_a_swap():
    # a toe marker and the one 9 cm behind it both swinging at 4.6 cm per frame (5.5 m/s): the
    # trailing marker at t+1 is nearer the leading one's old position than the leader itself
    F = 200
    t = np.arange(F)
    speed = np.minimum(t, 20) / 20 * 0.046  # from rest, as clips start
    a = np.stack([np.cumsum(speed), np.zeros(F), np.zeros(F)], axis=1)
    b = a - [0.09, 0.0, 0.0]
    x = np.stack([a, b], axis=1)
    assert len(detect_marker_swaps(x, predict=False)) > 0
    assert len(detect_marker_swaps(x)) == 0


def test_joint_acceleration_sees_a_one_frame_jump():
    F, J = 400, 22
    t = np.arange(F) / RATE
    pos = np.zeros((F, J, 3))
    pos[..., 0] = 0.5 * t[:, None]
    smooth, _ = max_joint_acceleration(pos, RATE)
    assert smooth < 1e-6
    pos[200, 7, 1] += 0.05  # a 5 cm jump on one frame
    jump, prof = max_joint_acceleration(pos, RATE)
    assert abs(jump - 2 * 0.05 * RATE ** 2) < 1e-6  # centred second difference peaks at 2·Δ·rate²
    assert prof.argmax() in (198, 199, 200)


def test_local_angular_velocity_of_a_constant_spin():
    F = 240
    omega = 3.0  # rad/s about Y
    import torch

    aa = torch.zeros(F, 22, 3, dtype=torch.float64)
    aa[:, 5, 1] = torch.arange(F, dtype=torch.float64) * omega / RATE
    R = axis_angle_to_matrix(aa).numpy()
    w, _ = max_local_angular_velocity(R, RATE)
    assert abs(w - omega) < 1e-6


def test_completion_distance_uses_the_last_frames():
    wrist = np.zeros((50, 3))
    wrist[-1] = [0.05, 0, 0]
    assert completion_distance(wrist, np.zeros(3), last_frames=5) == 0.0
    assert abs(completion_distance(wrist, np.zeros(3), last_frames=1) - 0.05) < 1e-12


def test_session_verdicts_rank_discard_over_inspect_and_pass_clean():
    cfg = QAConfig()
    rng = np.random.default_rng(1)
    stats, kinds = {}, {}
    for i in range(40):
        stats[f"c{i}"] = {"max_acc_m_s2": float(rng.uniform(20, 40)), "max_angvel_rad_s": float(rng.uniform(5, 9)),
                          "swap_frames": 0, "completion_distance_m": 0.004, "fit_error_mm": 3.0,
                          "sync_low_confidence": False}
        kinds[f"c{i}"] = "reaching"
    stats["c3"]["max_acc_m_s2"] = 1400.0            # a jump
    stats["c5"]["swap_frames"] = 12                 # a swap
    stats["c7"]["sync_low_confidence"] = True       # static clip
    stats["c9"]["completion_distance_m"] = 0.03
    v = session_verdicts(stats, kinds, cfg, quarantine={"c11": [{"message": "truncated BVH"}]})
    assert v["c3"].verdict == "inspect" and "joint_jump" in v["c3"].reasons[0]
    assert v["c5"].verdict == "discard"
    assert v["c7"].verdict == "inspect"
    assert v["c9"].verdict == "inspect"
    assert v["c11"].verdict == "discard"
    flagged_clean = [c for c, q in v.items() if q.verdict != "pass" and c not in {"c3", "c5", "c7", "c9", "c11"}]
    assert flagged_clean == []


def test_clip_statistics_end_to_end_on_arrays():
    x = walking_markers(F=300)
    x[100:110, [1, 2]] = x[100:110, [2, 1]]
    sig = ClipSignals("c0", "reaching", RATE, markers=x, wrist=np.zeros((300, 3)), goal=np.zeros(3),
                      sync={"confidence": 9.0, "low_confidence": False}, fit_error_mm=np.full(300, 2.0))
    st = clip_statistics(sig, QAConfig())
    assert 2 <= st["swap_frames"] <= 4 and st["completion_distance_m"] == 0.0 and st["fit_error_mm"] == 2.0
