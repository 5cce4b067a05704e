"""Quality assurance of processed clips (paper 3.4, "Quality assurance").

Per clip:
- **task completion**: the fitted body's task-hand wrist within 1 cm of the goal at the end of a
  reaching clip (the VR app's own completion test, re-checked on the pipeline's output);
- **marker swaps**: for each marker, the nearest marker at t+1 carrying another label → discard;
- **jumps in joint values**: maximum joint linear acceleration in global space and maximum angular
  velocity in local space, against thresholds from the session's own distribution → inspect;
- the pipeline's own signals: sync confidence, fit error, quarantine reasons.

Verdicts: ``discard`` (swap, quarantine) > ``inspect`` (jump, low sync confidence, high fit error,
completion failure) > ``pass``. ``qa.json`` = {"clip_id", "verdict", "reasons", "checks"}.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

VERDICTS = ("pass", "inspect", "discard")


@dataclass
class QAConfig:
    completion_tol_m: float = 0.01        # paper: wrist within 1 cm of the goal
    completion_frames: int = 12           # the goal may be touched in the last 0.1 s, not only the last frame
    swap_min_frames: int = 1              # frames with a swap before a clip is discarded
    swap_margin_m: float = 0.0            # the other label must be nearer by this much (noise guard)
    jump_min_acc_m_s2: float = 150.0      # floors: a human limb stays under these (mocap noise included)
    jump_min_angvel_rad_s: float = 40.0   # ~2300 °/s; fast human joint rotation peaks near 20–30 rad/s
    jump_ratio_median: float = 3.0        # a clip's maximum over this many times the session median
    min_sync_confidence: float | None = None  # None: trust the sync stage's own low-confidence flag
    max_fit_error_mm: float = 15.0        # mean marker error of the fit


@dataclass
class ClipQA:
    clip_id: str
    verdict: str = "pass"
    reasons: list[str] = field(default_factory=list)
    checks: dict = field(default_factory=dict)

    def add(self, verdict: str, reason: str) -> None:
        self.reasons.append(reason)
        if VERDICTS.index(verdict) > VERDICTS.index(self.verdict):
            self.verdict = verdict

    def to_json(self) -> dict:
        return asdict(self)


# --- individual checks -------------------------------------------------------------------------

def completion_distance(wrist: np.ndarray, goal: np.ndarray, last_frames: int = 12) -> float:
    """Smallest wrist-goal distance over the last ``last_frames`` frames.

    Args:
        wrist: (F, 3) metres, world frame — the task hand's wrist of the fitted body.
        goal: (3,) metres, world frame.
    """
    w = np.asarray(wrist, dtype=np.float64)[-max(1, last_frames):]
    return float(np.min(np.linalg.norm(w - np.asarray(goal, dtype=np.float64), axis=-1)))


def detect_marker_swaps(markers: np.ndarray, margin_m: float = 0.0, predict: bool = True,
                        chunk: int = 2048) -> np.ndarray:
    """Frames/markers where the nearest marker at t+1 carries another label (paper 3.4).

    A marker counts only when it is visible at t and t+1 and the other marker at t+1 is nearer than
    its own label's position at t+1 by ``margin_m`` — an occluded marker is not a swap. With
    ``predict`` the position at t is first extrapolated at constant velocity (from t-1): a toe
    marker swinging at 5 m/s moves 4-5 cm a frame at 120 Hz, as far as its neighbour 9 cm away is
    from the midpoint, so the paper's plain nearest-neighbour test flags clean walking (measured on
    studio clips).

    Args:
        markers: (F, M, 3) metres, NaN where occluded.
    Returns:
        (K, 3) int array of (frame t, marker index, index of the nearest other marker at t+1).
    """
    x = np.asarray(markers, dtype=np.float32)
    F, M, _ = x.shape
    ref = x.copy()
    if predict and F > 2:
        vel = x[1:] - x[:-1]
        pred = x[1:] + vel
        ok = np.isfinite(pred).all(axis=-1)
        ref[1:][ok] = pred[ok]
    out = []
    idx = np.arange(M)
    for s in range(0, F - 1, chunk):
        a = ref[s:min(F - 1, s + chunk)]        # (C, M, 3) predicted for t+1 from t
        b = x[s + 1:min(F, s + chunk + 1)]      # (C, M, 3) observed at t+1
        d = np.linalg.norm(a[:, :, None, :] - b[:, None, :, :], axis=-1)  # (C, M, M)
        d = np.where(np.isnan(d), np.inf, d)
        own = np.diagonal(d, axis1=1, axis2=2).copy()  # (C, M) distance to own label at t+1
        d[:, idx, idx] = np.inf
        nearest = np.argmin(d, axis=2)          # (C, M)
        d_near = np.take_along_axis(d, nearest[..., None], axis=2)[..., 0]
        hit = np.isfinite(own) & np.isfinite(d_near) & (d_near + margin_m < own)
        t, m = np.nonzero(hit)
        out.append(np.stack([t + s, m, nearest[t, m]], axis=1))
    return np.concatenate(out, axis=0) if out else np.zeros((0, 3), dtype=np.int64)


def max_joint_acceleration(positions: np.ndarray, rate_hz: float) -> tuple[float, np.ndarray]:
    """Maximum global joint linear acceleration (m/s²) and its per-frame profile.

    Args:
        positions: (F, J, 3) metres, world frame.
    Returns:
        (max over frames and joints, (F-2,) per-frame max over joints).
    """
    p = np.asarray(positions, dtype=np.float64)
    if p.shape[0] < 3:
        return 0.0, np.zeros(0)
    acc = (p[2:] - 2 * p[1:-1] + p[:-2]) * rate_hz ** 2
    prof = np.nanmax(np.linalg.norm(acc, axis=-1), axis=-1)
    return float(np.nanmax(prof)), prof


def max_local_angular_velocity(local_rotmats: np.ndarray, rate_hz: float) -> tuple[float, np.ndarray]:
    """Maximum local joint angular velocity (rad/s) and its per-frame profile.

    Args:
        local_rotmats: (F, J, 3, 3) local (parent-relative) joint rotations.
    Returns:
        (max, (F-1,) per-frame max over joints).
    """
    R = np.asarray(local_rotmats, dtype=np.float64)
    if R.shape[0] < 2:
        return 0.0, np.zeros(0)
    rel = np.einsum("fjba,fjbc->fjac", R[:-1], R[1:])  # R_t^T R_{t+1}
    cos = np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    prof = np.max(np.arccos(cos), axis=-1) * rate_hz
    return float(np.max(prof)), prof


def robust_thresholds(values: np.ndarray, floor: float, ratio: float) -> float:
    """A session threshold from its own distribution: ``ratio`` × the session median, floored.

    The median of the per-clip maxima describes the session's clean motion as long as fewer than
    half its clips are faulty; a spread term (median + k·MAD) does not: with a quarter of the clips
    jumping, the spread grew past the jumps themselves (measured on studio sessions with
    ``--jump-rate 0.25``). The floor keeps a session of very smooth clips from flagging ordinary
    motion.

    Args:
        values: (N,) per-clip maxima (positive).
    """
    v = np.asarray([x for x in values if np.isfinite(x) and x > 0], dtype=np.float64)
    if v.size == 0:
        return floor
    return float(max(floor, ratio * np.median(v)))


# --- one session ---------------------------------------------------------------------------------

@dataclass
class ClipSignals:
    """What QA needs to know of one processed clip (arrays already trimmed to the synced span).

    Attributes:
        joint_positions: (F, J, 3) metres — the mocap skeleton's global joints (BVH).
        local_rotmats: (F, J, 3, 3) — the skeleton's local joint rotations.
        markers: (F, M, 3) metres, NaN gaps — labelled markers.
        wrist: (F, 3) metres — fitted body's task-hand wrist (None when not fitted).
        goal: (3,) metres, or None for transition clips.
    """
    clip_id: str
    kind: str
    rate_hz: float
    joint_positions: np.ndarray | None = None
    local_rotmats: np.ndarray | None = None
    markers: np.ndarray | None = None
    wrist: np.ndarray | None = None
    goal: np.ndarray | None = None
    sync: dict | None = None
    fit_error_mm: np.ndarray | None = None
    quarantine: list[dict] = field(default_factory=list)


def clip_statistics(sig: ClipSignals, config: QAConfig) -> dict:
    """Per-clip numbers (the session-independent part of QA); JSON-able."""
    st: dict = {}
    if sig.joint_positions is not None:
        st["max_acc_m_s2"], _ = max_joint_acceleration(sig.joint_positions, sig.rate_hz)
    if sig.local_rotmats is not None:
        st["max_angvel_rad_s"], _ = max_local_angular_velocity(sig.local_rotmats, sig.rate_hz)
    if sig.markers is not None:
        sw = detect_marker_swaps(sig.markers, margin_m=config.swap_margin_m)
        st["swap_frames"] = int(np.unique(sw[:, 0]).size)
        st["swap_examples"] = sw[:5].tolist()
    if sig.wrist is not None and sig.goal is not None and sig.kind == "reaching":
        st["completion_distance_m"] = completion_distance(sig.wrist, sig.goal, config.completion_frames)
    if sig.fit_error_mm is not None and np.size(sig.fit_error_mm):
        st["fit_error_mm"] = float(np.nanmean(sig.fit_error_mm))
    if sig.sync is not None:
        st["sync_confidence"] = sig.sync.get("confidence")
        st["sync_low_confidence"] = bool(sig.sync.get("low_confidence", False))
        if sig.sync.get("reason"):
            st["sync_reason"] = sig.sync["reason"]
    return st


def session_verdicts(stats: dict[str, dict], kinds: dict[str, str], config: QAConfig,
                     quarantine: dict[str, list[dict]] | None = None,
                     labels: dict[str, list[str]] | None = None) -> dict[str, ClipQA]:
    """Verdicts for all clips of a session; jump thresholds come from the session's distribution.

    Args:
        stats: clip_id -> clip_statistics(...) output.
        kinds: clip_id -> "reaching" | "transition".
        quarantine: clip_id -> reasons of clips that could not be processed.
    """
    quarantine = quarantine or {}
    acc_thr = robust_thresholds([s.get("max_acc_m_s2", np.nan) for s in stats.values()],
                                config.jump_min_acc_m_s2, config.jump_ratio_median)
    ang_thr = robust_thresholds([s.get("max_angvel_rad_s", np.nan) for s in stats.values()],
                                config.jump_min_angvel_rad_s, config.jump_ratio_median)
    out: dict[str, ClipQA] = {}
    for cid in sorted(set(stats) | set(quarantine)):
        qa = ClipQA(cid)
        st = stats.get(cid, {})
        qa.checks = {**st, "thresholds": {"max_acc_m_s2": acc_thr, "max_angvel_rad_s": ang_thr}}
        for q in quarantine.get(cid, []):
            qa.add("discard", f"quarantined: {q.get('message', q)}")
        if st.get("swap_frames", 0) >= config.swap_min_frames:
            qa.add("discard", f"marker_swap: {st['swap_frames']} frames where a marker's nearest "
                              f"neighbour at t+1 carries another label")
        if st.get("max_acc_m_s2", 0.0) > acc_thr:
            qa.add("inspect", f"joint_jump: max joint acceleration {st['max_acc_m_s2']:.0f} m/s² > "
                              f"{acc_thr:.0f}")
        if st.get("max_angvel_rad_s", 0.0) > ang_thr:
            qa.add("inspect", f"joint_jump: max local angular velocity {st['max_angvel_rad_s']:.1f} "
                              f"rad/s > {ang_thr:.1f}")
        if st.get("sync_low_confidence") or (
                config.min_sync_confidence is not None and st.get("sync_confidence") is not None
                and st["sync_confidence"] < config.min_sync_confidence):
            qa.add("inspect", f"sync_low_confidence: {st.get('sync_reason', 'confidence')} "
                              f"({st.get('sync_confidence')})")
        if st.get("fit_error_mm", 0.0) > config.max_fit_error_mm:
            qa.add("inspect", f"fit_error: mean marker error {st['fit_error_mm']:.1f} mm > "
                              f"{config.max_fit_error_mm} mm")
        if kinds.get(cid) == "reaching" and "completion_distance_m" in st and \
                st["completion_distance_m"] > config.completion_tol_m:
            qa.add("inspect", f"task_incomplete: wrist {100 * st['completion_distance_m']:.1f} cm from "
                              f"the goal (> {100 * config.completion_tol_m:.0f} cm)")
        out[cid] = qa
    return out
