"""Offline synchronization of the headset and mocap clocks (paper 3.4).

The headset and the head bone move together, so the clock offset is the time shift that best
aligns their velocity profiles. :func:`estimate_offset`:

1. velocity of the head bone at the mocap rate, and of the headset after resampling its irregular
   samples (linear interpolation) onto a uniform grid at the same rate, both through the same
   derivative-of-Gaussian filter (smooths marker/tracking noise, no phase shift);
2. normalised cross-correlation (Pearson r over the overlap, for every lag; FFT for the sums)
   inside the search window ``prior ± max_offset_ms``;
3. the best lag, refined to a fraction of a frame by a parabola through the peak and its
   neighbours;
4. confidence = the peak's r; the result is flagged ``low_confidence`` with a reason when the
   motion is too static, the peak is weak, a competing peak elsewhere is nearly as high given
   the overlap's length (Fisher z, :func:`peak_z`: periodic walking), or the peak sits on the
   window's edge — never a silent wrong offset.

Velocity vectors, not speeds, are correlated by default (the paper's "velocity profiles"; the
frames' axes are aligned by A.1): on 300 synthetic clips speed put 72 % within one frame, velocity
100 %. When headset orientations are given, the headset's rigid lever arm from the head point
(eyes ~10 cm ahead of the head) is fitted and removed (:func:`fit_lever_arm`) and the peak
re-searched in its lobe: median error 0.6 -> 0.1 ms, and short clips stop being biased.

Offset definition (DESIGN.md): ``t_headset_ms = t_mocap_ms + offset_ms`` with
``t_mocap_ms = frame * 1000 / rate_hz`` from the raw clip's first mocap frame.

:func:`synchronize` then trims both streams to their common span and interpolates the headset
pose onto every mocap frame there (linear positions, slerp rotations), giving the clip's
``vr_data.json`` content (:class:`circle_core.io.vr_data.VRData`).

Engines: ``engine="numba"`` (the default when numba imports) runs the per-sample work in a few
compiled kernels (``_k_*``: filter, resampling, normalisation, peak search, lever arm, slerp) and
the global search on a circular FFT about half the linear length; ``engine="numpy"`` is the
original array code, kept as the fallback and as the reference the tests hold the kernels to
(offsets within 1e-6 ms). Measured (bench_ingest.py, same run): 5.0-5.8x the numpy path on 5-20 s
clips, 2.6-2.7x on a 20-minute take.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from functools import lru_cache

import numpy as np
from scipy import fft as sfft
from scipy.ndimage import correlate1d

from circle_core.errors import InputError
from circle_core.io.vr_data import SyncInfo, VRData

# Smallest eigenvalue of I - R̄^T R̄ (about the variance of head rotation, rad²) needed to fit a
# lever arm: below it the head hardly turned and r is not separable from the planar offset.
MIN_ROTATION_SPREAD = 1e-3
# The lever-arm correction moves the peak by a few frames at most: re-search only ± this.
REFINE_MS = 40.0


@dataclass
class SyncConfig:
    """Knobs of :func:`estimate_offset` (defaults measured on synthetic clips, see tests)."""

    max_offset_ms: float = 3000.0  # search prior ± this (the issue: latencies up to 2 s)
    smooth_ms: float = 25.0  # σ of the derivative-of-Gaussian filter (3 frames at 120 Hz)
    min_overlap_s: float = 1.5  # lags whose overlap is shorter are not considered ...
    min_overlap_frac: float = 0.5  # ... or shorter than this fraction of the shorter stream
    # ... but never more than this fraction of the shorter stream: a clip shorter than
    # min_overlap_s (studio: a 1-1.5 s mocap clip after a 2 s latency, the log ending before
    # the mocap) could otherwise never reach its true lag and peaked at the window's edge.
    max_overlap_frac: float = 0.75
    min_speed_std_m_s: float = 0.02  # head speed std below this: too static to synchronize
    min_peak_corr: float = 0.8  # peak normalised correlation below this: low confidence
    min_peak_z: float = 2.0  # Fisher z of best vs best other peak below this: ambiguous
    independent_per_s: float = 5.0  # ~independent velocity samples per second (σ = 25 ms filter)
    lobe_ms: float = 150.0  # other peaks must be this far from the main peak to compete
    profile: str = "velocity"  # "velocity" (3D vectors, axes aligned by A.1) or "speed"
    lever_iterations: int = 2  # lever-arm fit + re-search rounds when orientations are given


@dataclass
class SyncResult:
    """Output of :func:`estimate_offset`.

    Attributes:
        offset_ms: t_headset_ms - t_mocap_ms (DESIGN.md), best estimate (also when flagged).
        confidence: the peak's normalised correlation r in [-1, 1] (0 when not computed).
        method: "xcorr-velocity" or "xcorr-speed", with "+lever" when the lever arm was used.
        low_confidence: True when the offset must not be trusted without review.
        reason: why it is low confidence (None otherwise).
        peak_margin: peak r minus the best competing peak's r (beyond the main lobe).
        peak_z: Fisher z of that difference given the overlap (see :func:`peak_z`).
        psr: peak-to-sidelobe ratio (peak - mean) / std of r outside the main lobe.
        curve_offsets_ms: (L,) offsets searched. curve_r: (L,) normalised correlation at each.
        lever_arm_m: (3,) fitted headset lever arm (headset frame), or None.
    """

    offset_ms: float
    confidence: float
    method: str
    low_confidence: bool
    reason: str | None
    peak_margin: float
    peak_z: float
    psr: float
    curve_offsets_ms: np.ndarray
    curve_r: np.ndarray
    lever_arm_m: np.ndarray | None = None

    @property
    def curve(self) -> tuple[np.ndarray, np.ndarray]:
        """(offsets_ms, r): the correlation curve over the search window."""
        return self.curve_offsets_ms, self.curve_r

    def info(self) -> SyncInfo:
        """The ``sync`` block of vr_data.json."""
        return SyncInfo(offset_ms=self.offset_ms, confidence=self.confidence, method=self.method,
                        low_confidence=self.low_confidence, reason=self.reason)


@lru_cache(maxsize=16)
def _derivative_kernel(sigma: float) -> np.ndarray:
    """Derivative-of-Gaussian weights (per sample) for scipy's correlate1d, truncated at 4σ."""
    radius = int(4.0 * sigma + 0.5)
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    g = np.exp(-0.5 * (x / sigma) ** 2)
    g /= g.sum()
    # correlate1d(f, w)[i] = sum_j w[j] f[i + j - radius]: w = -g' gives the derivative of g * f.
    return (x / sigma ** 2) * g


def velocity_profile(positions: np.ndarray, rate_hz: float, smooth_ms: float) -> np.ndarray:
    """Velocity through a derivative-of-Gaussian filter (smooths noise, no phase shift).

    Args:
        positions: (T, 3) metres, uniformly sampled at ``rate_hz``.
        smooth_ms: the Gaussian's σ in milliseconds.
    Returns:
        (T, 3) m/s.
    """
    sigma = max(smooth_ms * rate_hz / 1000.0, 0.5)
    # Filter along contiguous rows (channels first): 3x faster than along axis 0 of (T, D).
    cols = np.ascontiguousarray(np.asarray(positions, dtype=np.float64).T)
    return correlate1d(cols, _derivative_kernel(sigma), axis=1, mode="nearest").T * rate_hz


def speed_profile(positions: np.ndarray, rate_hz: float, smooth_ms: float) -> np.ndarray:
    """(T,) speed in m/s of (T, 3) positions, through :func:`velocity_profile`'s filter."""
    v = velocity_profile(positions, rate_hz, smooth_ms)
    return np.sqrt(np.einsum("ij,ij->i", v, v))


def motion_profile(positions: np.ndarray, rate_hz: float, smooth_ms: float,
                   kind: str = "velocity") -> np.ndarray:
    """The series correlated: velocity vectors (T, 3) m/s, or speed (T,) m/s."""
    if kind == "speed":
        return speed_profile(positions, rate_hz, smooth_ms)
    if kind != "velocity":
        raise ValueError(f"profile must be 'velocity' or 'speed', not {kind!r}")
    return velocity_profile(positions, rate_hz, smooth_ms)


def resample_uniform(t_ms: np.ndarray, values: np.ndarray, rate_hz: float,
                     t0_ms: float | None = None) -> tuple[float, np.ndarray]:
    """Linear resampling of an irregular series onto ``t0 + k * 1000 / rate_hz``.

    Args:
        t_ms: (N,) strictly increasing times, ms. values: (N, D).
        t0_ms: grid origin (default t_ms[0]).
    Returns:
        (t0_ms, (K, D)) covering [t0, t_ms[-1]].
    """
    t0 = float(t_ms[0]) if t0_ms is None else float(t0_ms)
    step = 1000.0 / rate_hz
    k = int(np.floor((t_ms[-1] - t0) / step + 1e-9)) + 1
    grid = t0 + step * np.arange(k)
    # One searchsorted for all columns (np.interp would redo it per column).
    hi = np.clip(np.searchsorted(t_ms, grid, side="right"), 1, len(t_ms) - 1)
    lo = hi - 1
    w = np.clip((grid - t_ms[lo]) / (t_ms[hi] - t_ms[lo]), 0.0, 1.0)[:, None]
    return t0, values[lo] * (1.0 - w) + values[hi] * w


def _normalised_xcorr(a: np.ndarray, b: np.ndarray, lag_lo: int, lag_hi: int,
                      min_overlap: int, engine: str = "numpy"
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pearson r between a[i] and b[i + L] over their overlap, for L in [lag_lo, lag_hi].

    Multi-channel series (velocity vectors) correlate as vectors: the per-channel sums of
    covariance and variance are added before normalising.

    Args:
        a: (Na,) or (Na, D) reference series. b: (Nb,) or (Nb, D) the other series.
        engine: "numpy", or "numba" (circular FFT + compiled normalisation; same r to ~1e-15).
    Returns:
        (lags (L,), r (L,), overlap (L,) samples); r is NaN where the overlap is shorter than
        ``min_overlap``.
    """
    a = np.ascontiguousarray(a.reshape(len(a), -1), dtype=np.float64)
    b = np.ascontiguousarray(b.reshape(len(b), -1), dtype=np.float64)
    na, nb = len(a), len(b)
    lags = np.arange(lag_lo, lag_hi + 1)
    if engine == "numba":
        # Circular cross sums c[L mod n] = sum_i a[i] . b[(i + L) mod n]: exact (no wrapped
        # term) for the window's lags once n >= max(nb - lag_lo, lag_hi + na), about half the
        # full linear length on long takes. Only the channels' sum enters r: one inverse FFT.
        n_fft = sfft.next_fast_len(max(nb - lag_lo, lag_hi + na, na, nb), real=True)
        circ = sfft.irfft(_kernels()["cross_spectrum"](sfft.rfft(a, n_fft, axis=0),
                                                       sfft.rfft(b, n_fft, axis=0)), n_fft)
        r, n = _kernels()["xcorr_norm"](a, b, circ, lag_lo, len(lags), min_overlap)
        return lags, r, n
    # Raw cross sums S_ab(L) = sum_i a[i] . b[i+L] for every L in -(na-1)..nb-1, by FFT.
    n_fft = sfft.next_fast_len(na + nb - 1, real=True)
    fa = sfft.rfft(a[::-1], n_fft, axis=0)
    fb = sfft.rfft(b, n_fft, axis=0)
    full = sfft.irfft(fa * fb, n_fft, axis=0)[: na + nb - 1]  # (na + nb - 1, D), row L + na - 1
    valid = (lags > -na) & (lags < nb)
    sab = np.zeros((len(lags), a.shape[1]))
    sab[valid] = full[lags[valid] + na - 1]
    # Overlap: i in [max(0, -L), min(na, nb - L)) in a; i + L in b.
    i0 = np.clip(-lags, 0, na)
    i1 = np.clip(nb - lags, 0, na)
    n = np.maximum(i1 - i0, 0)[:, None]
    zero = np.zeros((1, a.shape[1]))
    ca, caa = np.concatenate([zero, np.cumsum(a, 0)]), np.concatenate([zero, np.cumsum(a * a, 0)])
    cb, cbb = np.concatenate([zero, np.cumsum(b, 0)]), np.concatenate([zero, np.cumsum(b * b, 0)])
    sa, saa = ca[i1] - ca[i0], caa[i1] - caa[i0]
    j0, j1 = np.clip(i0 + lags, 0, nb), np.clip(i1 + lags, 0, nb)
    sb, sbb = cb[j1] - cb[j0], cbb[j1] - cbb[j0]
    with np.errstate(invalid="ignore", divide="ignore"):
        cov = (sab - sa * sb / n).sum(1)
        va = (saa - sa * sa / n).sum(1)
        vb = (sbb - sb * sb / n).sum(1)
        r = cov / np.sqrt(va * vb)
    n = n[:, 0]
    r[(n < min_overlap) | ~np.isfinite(r)] = np.nan
    return lags, r, n


def fit_lever_arm(head_pos: np.ndarray, rate_hz: float, offset_ms: float,
                  t_headset_ms: np.ndarray, headset_pos: np.ndarray,
                  headset_rotmats: np.ndarray, engine: str = "numpy") -> np.ndarray | None:
    """The headset's rigid offset from the head bone point, in the headset's own frame.

    The paper assumes the headset sits rigidly on the head, so ``headset(t) = head(t) + R(t) r + c``
    for a constant lever arm r (headset local frame) and a constant c (the frames' planar offset).
    At a trial clock offset this is linear in (r, c). Eliminating c (it is the mean residual)
    leaves the 3x3 normal equations ``M r = v`` with ``M = sum (R_k - R̄)^T (R_k - R̄)`` and
    ``v = sum (R_k - R̄)^T (d_k - d̄)``, ``d_k = headset_k - head_k``. Removing ``R(t) r`` takes
    the head turning's contribution out of the headset velocity, which otherwise biases the
    correlation peak (measured: median error 4.7 ms -> 0.14 ms on synthetic clips).

    Args:
        head_pos: (F, 3) metres at ``rate_hz``. t_headset_ms: (N,). headset_pos: (N, 3) metres.
        headset_rotmats: (N, 3, 3) headset orientations. offset_ms: the trial clock offset.
        engine: "numpy", or "numba" (the same sums and solve in one compiled pass).
    Returns:
        (3,) r in metres, or None when the matched span is short or the head hardly turned.
    """
    step = 1000.0 / rate_hz
    frame = (np.asarray(t_headset_ms) - offset_ms) / step
    if engine == "numba":  # the same sums and 3x3 solve in one compiled pass
        ok, arm = _kernels()["lever"](head_pos, frame, headset_pos, headset_rotmats,
                                      MIN_ROTATION_SPREAD)
        return arm if ok else None
    ok = (frame >= 0) & (frame <= len(head_pos) - 1)
    k = int(ok.sum())
    if k < 30:
        return None
    f = frame[ok]
    i0 = np.minimum(np.floor(f).astype(np.int64), len(head_pos) - 2)
    w = (f - i0)[:, None]
    d = np.asarray(headset_pos)[ok] - (head_pos[i0] * (1.0 - w) + head_pos[i0 + 1] * w)
    rot = headset_rotmats[ok]  # (K, 3, 3)
    r_mean = rot.mean(axis=0)
    m = np.eye(3) - r_mean.T @ r_mean  # M / K, using R_k^T R_k = I
    v = np.einsum("kji,kj->i", rot, d) / k - r_mean.T @ d.mean(axis=0)
    if np.linalg.eigvalsh(m)[0] < MIN_ROTATION_SPREAD:  # the head barely turned
        return None
    return np.linalg.solve(m, v)


def peak_z(peak: float, second: float, overlap_s: float, independent_per_s: float) -> float:
    """How far the best correlation stands above the runner-up, in standard errors.

    ``(atanh(peak) - atanh(second)) * sqrt(n - 3)`` with n = overlap_s * independent_per_s, the
    Fisher-z comparison of two correlations. On synthetic clips wrong offsets never exceeded
    1.9 and 99.5 % of right ones exceeded 2.0 (periodic walking, short clips included).
    """
    if second <= -1.0:
        return float("inf")
    clip = 1.0 - 1e-9
    n = max(overlap_s * independent_per_s - 3.0, 1.0)
    return float((np.arctanh(min(peak, clip)) - np.arctanh(min(second, clip))) * np.sqrt(n))


def _correlate(a: np.ndarray, b: np.ndarray, t0: float, step: float, prior: float, half: float,
               min_overlap: int, cfg: "SyncConfig", engine: str = "numpy") -> dict:
    """One search: normalised xcorr over prior ± half, peak, parabola, confidence measures."""
    lag_lo = int(np.floor((prior - half - t0) / step))
    lag_hi = int(np.ceil((prior + half - t0) / step))
    lags, r, overlap = _normalised_xcorr(a, b, lag_lo, lag_hi, max(min_overlap, 3), engine)
    offsets = t0 + lags * step
    out = {"offsets": offsets, "r": r}
    lobe = max(int(round(cfg.lobe_ms / step)), 1)
    if engine == "numba":
        k, second, side_mean, side_std, n_side = _kernels()["peak"](r, lobe)
        if k < 0:
            return out
        psr = (float((r[k] - side_mean) / side_std) if n_side > 2 and side_std > 0
               else np.inf)
    elif not np.isfinite(r).any():
        return out
    else:
        k = int(np.nanargmax(r))
    peak = float(r[k])
    # Sub-frame refinement: vertex of the parabola through the peak and its neighbours.
    delta = 0.0
    on_edge = k == 0 or k == len(r) - 1 or not (np.isfinite(r[k - 1]) and np.isfinite(r[k + 1]))
    if not on_edge:
        den = r[k - 1] - 2.0 * r[k] + r[k + 1]
        if den < 0:
            delta = float(np.clip(0.5 * (r[k - 1] - r[k + 1]) / den, -0.5, 0.5))
    # Competitors: local maxima (and the window's ends) beyond the main lobe.
    if engine != "numba":
        rr = np.where(np.isfinite(r), r, -np.inf)
        is_max = np.zeros(len(rr), dtype=bool)
        is_max[1:-1] = (rr[1:-1] >= rr[:-2]) & (rr[1:-1] >= rr[2:])
        is_max[[0, -1]] = True
        far = np.abs(np.arange(len(rr)) - k) > lobe
        competitors = rr[is_max & far & np.isfinite(r)]
        second = float(competitors.max()) if competitors.size else -1.0
        side = r[far & np.isfinite(r)]
        psr = (float((peak - side.mean()) / side.std()) if side.size > 2 and side.std() > 0
               else np.inf)
    out.update(offset=float(t0 + (lags[k] + delta) * step), peak=peak, global_peak=peak,
               second=second,
               margin=peak - second, psr=psr, on_edge=on_edge,
               overlap_s=float(overlap[k]) * step / 1000.0)
    return out


def _local_refine(a: np.ndarray, b: np.ndarray, t0: float, step: float, center_lag: int,
                  half_lags: int, engine: str = "numpy") -> dict | None:
    """Pearson r at the lags center ± half_lags over the overlap they all share; parabola peak.

    Cheaper than another FFT search: one sliding-window product over a few lags.
    """
    a, b = a.reshape(len(a), -1), b.reshape(len(b), -1)
    na, nb = len(a), len(b)
    lo_lag, hi_lag = center_lag - half_lags, center_lag + half_lags
    i0, i1 = max(0, -lo_lag), min(na, nb - hi_lag)
    if i1 - i0 < 30:
        return None
    n = i1 - i0
    if engine == "numba":
        r = _kernels()["window_r"](np.ascontiguousarray(a), np.ascontiguousarray(b), i0, i1,
                                   lo_lag, hi_lag - lo_lag + 1)
        return _refine_peak(r, t0, step, lo_lag)
    aa = a[i0:i1] - a[i0:i1].mean(axis=0)  # centred, so cov needs no mean of b
    seg = b[i0 + lo_lag: i1 + hi_lag]  # every b sample any of the lags uses
    # Windows of b starting at i0 + L for each lag L (a view, no copy).  # (n_lags, D, n)
    win = np.lib.stride_tricks.sliding_window_view(seg, n, axis=0)
    cov = np.einsum("nd,ldn->l", aa, win)
    c1 = np.concatenate([np.zeros((1, seg.shape[1])), np.cumsum(seg, axis=0)])
    c2 = np.concatenate([np.zeros((1, seg.shape[1])), np.cumsum(seg * seg, axis=0)])
    lags_n = np.arange(hi_lag - lo_lag + 1)
    s1 = c1[lags_n + n] - c1[lags_n]
    var_b = (c2[lags_n + n] - c2[lags_n] - s1 * s1 / n).sum(axis=1)
    r = cov / np.sqrt(np.einsum("nd,nd->", aa, aa) * var_b)
    return _refine_peak(r, t0, step, lo_lag)


def _refine_peak(r: np.ndarray, t0: float, step: float, lo_lag: int) -> dict | None:
    """Parabola vertex of a local r curve (lags lo_lag ...); None when the peak is at its end."""
    k = int(np.argmax(r))
    if k == 0 or k == len(r) - 1:
        return None
    den = r[k - 1] - 2.0 * r[k] + r[k + 1]
    delta = float(np.clip(0.5 * (r[k - 1] - r[k + 1]) / den, -0.5, 0.5)) if den < 0 else 0.0
    return {"offset": float(t0 + (lo_lag + k + delta) * step), "peak": float(r[k]),
            "lag": lo_lag + k}


def estimate_offset(head_pos: np.ndarray, t_headset_ms: np.ndarray, headset_pos: np.ndarray,
                    rate_hz: float = 120.0, max_offset_ms: float | None = None,
                    prior_offset_ms: float | None = None,
                    headset_quat_xyzw: np.ndarray | None = None,
                    config: SyncConfig | None = None, engine: str = "auto") -> SyncResult:
    """The clock offset maximising the correlation of head-bone and headset motion profiles.

    Args:
        head_pos: (F, 3) head bone position, metres, at ``rate_hz`` from the raw clip's first frame.
        t_headset_ms: (N,) strictly increasing headset-clock times, ms.
        headset_pos: (N, 3) headset position, metres, axes aligned with the mocap's (A.1); a
            constant translation between the frames does not matter.
        rate_hz: mocap frame rate.
        max_offset_ms: search half-width around the prior (default ``config.max_offset_ms``).
        prior_offset_ms: expected offset, e.g. the log's ``mocap_request_ms`` (the mocap's first
            frame comes a latency after the request); default ``t_headset_ms[0]``.
        headset_quat_xyzw: (N, 4) headset orientation; when given, the headset's lever arm is
            fitted and removed (:func:`fit_lever_arm`) and the peak re-searched in its lobe.
        config: :class:`SyncConfig`.
        engine: "numba" (compiled kernels), "numpy", or "auto" (numba when it imports); the two
            agree to rounding (tests).
    Returns:
        :class:`SyncResult` (check ``low_confidence``).
    """
    engine = _engine(engine)
    cfg = config or SyncConfig()
    half = cfg.max_offset_ms if max_offset_ms is None else float(max_offset_ms)
    head = np.asarray(head_pos, dtype=np.float64)
    t_h = np.asarray(t_headset_ms, dtype=np.float64)
    hs = np.asarray(headset_pos, dtype=np.float64)
    if head.ndim != 2 or head.shape[1] != 3 or len(head) < 3:
        raise ValueError(f"head_pos must be (F >= 3, 3), not {head.shape}")
    if t_h.ndim != 1 or hs.shape != (len(t_h), 3) or len(t_h) < 3:
        raise ValueError(f"t_headset_ms (N >= 3,) and headset_pos (N, 3) expected, got "
                         f"{t_h.shape}, {hs.shape}")
    step = 1000.0 / rate_hz
    prior = float(t_h[0]) if prior_offset_ms is None else float(prior_offset_ms)
    method = f"xcorr-{cfg.profile}"

    def result(reason, offset=prior, peak=0.0, margin=np.nan, psr=np.nan, offs=np.zeros(0),
               r=np.zeros(0), lever=None, z=np.nan) -> SyncResult:
        return SyncResult(float(offset), float(peak), method, reason is not None, reason,
                          float(margin), float(z), float(psr), offs, r,
                          None if lever is None else np.asarray(lever, dtype=np.float64))

    if cfg.profile not in ("velocity", "speed"):
        raise ValueError(f"profile must be 'velocity' or 'speed', not {cfg.profile!r}")

    def profile(vel: np.ndarray) -> np.ndarray:
        return np.sqrt(np.einsum("ij,ij->i", vel, vel)) if cfg.profile == "speed" else vel

    # 1. Motion profiles on one clock rate: positions (and orientations, for the lever arm)
    #    resampled together.  # (F, 3), (K, 3)
    rotmats = None
    stacked = hs
    if engine == "numba":
        kern = _kernels()
        w_dog = _derivative_kernel(max(cfg.smooth_ms * rate_hz / 1000.0, 0.5))
        if headset_quat_xyzw is not None:
            rotmats = kern["rotmats"](np.ascontiguousarray(headset_quat_xyzw, dtype=np.float64))
            stacked = np.concatenate([hs, rotmats.reshape(-1, 9)], axis=1)
        head = np.ascontiguousarray(head)
        t_h, hs = np.ascontiguousarray(t_h), np.ascontiguousarray(hs)
        vel_a = kern["dog"](head, w_dog, rate_hz)
        t0 = float(t_h[0])
        n_grid = int(np.floor((t_h[-1] - t0) / step + 1e-9)) + 1  # as resample_uniform
        grid = kern["resample"](t_h, np.ascontiguousarray(stacked), t0, step, n_grid)
        # Only the positions are filtered here; the lever-arm rounds filter position - R r
        # (velocity is linear), 3 channels a round instead of 9 rotation channels up front.
        vel_b = kern["dog"](np.ascontiguousarray(grid[:, :3]), w_dog, rate_hz)
    else:
        if headset_quat_xyzw is not None:
            from scipy.spatial.transform import Rotation

            rotmats = Rotation.from_quat(np.asarray(headset_quat_xyzw, dtype=np.float64)
                                         ).as_matrix()
            stacked = np.concatenate([hs, rotmats.reshape(-1, 9)], axis=1)
        vel_a = velocity_profile(head, rate_hz, cfg.smooth_ms)
        t0, grid = resample_uniform(t_h, stacked, rate_hz)
        vel_grid = velocity_profile(grid, rate_hz, cfg.smooth_ms)
        vel_b = vel_grid[:, :3]
    # Speed spread for the static check; every 4th sample estimates it just as well.
    if engine == "numba":
        sa, sb = kern["speed_std"](vel_a, 4), kern["speed_std"](vel_b, 4)
    else:
        sa = float(np.linalg.norm(vel_a[::4], axis=1).std())
        sb = float(np.linalg.norm(vel_b[::4], axis=1).std())
    a, b = profile(vel_a), profile(vel_b)
    if min(sa, sb) < cfg.min_speed_std_m_s:
        which = "head bone" if sa <= sb else "headset"
        return result(f"too static to synchronize: {which} speed std {min(sa, sb):.4f} m/s < "
                      f"{cfg.min_speed_std_m_s} m/s; offset left at the prior")
    shorter = min(len(a), len(b))
    min_overlap = int(max(min(cfg.min_overlap_s * rate_hz, cfg.max_overlap_frac * shorter),
                          cfg.min_overlap_frac * shorter))

    # 2. Search the window; 3. with orientations, remove the lever arm and search again.
    best = _correlate(a, b, t0, step, prior, half, min_overlap, cfg, engine)
    lever = None
    if rotmats is not None and "offset" in best:
        # Velocity is linear in position: vel(headset - R r) = vel(headset) - vel(R) r, with the
        # resampled, filtered rotation matrices from step 1.  # (K, 3, 3)
        if engine == "numba":
            def corrected(arm):
                return kern["dog"](kern["minus_arm"](grid, np.asarray(arm, np.float64)), w_dog,
                                   rate_hz)
        else:
            vel_rot = np.ascontiguousarray(vel_grid[:, 3:]).reshape(-1, 3, 3)

            def corrected(arm):
                return vel_b - vel_rot @ arm
        half_lags = max(int(round(REFINE_MS / step)), 2)
        lag = int(round((best["offset"] - t0) / step))
        for _ in range(cfg.lever_iterations):
            arm = fit_lever_arm(head, rate_hz, best["offset"], t_h, hs, rotmats, engine)
            if arm is None:
                break
            # The lever arm changes the peak's position by milliseconds, not which peak wins:
            # search only the main lobe again.
            again = _local_refine(a, profile(corrected(arm)), t0, step, lag, half_lags, engine)
            # Keep the correction only if the rigid-headset model fits better (it does not when
            # the frames' axes are misaligned, e.g. a bad headset forward calibration).
            if again is None or again["peak"] <= best["peak"]:
                break
            moved = abs(again["offset"] - best["offset"])
            best = {**best, "offset": again["offset"], "peak": again["peak"]}
            lever, lag = arm, again["lag"]
            if moved < 0.5 * step:
                break
    if "offset" not in best:
        return result(f"no lag within prior ± {half:.0f} ms overlaps the streams by "
                      f"{min_overlap / rate_hz:.2f} s", offs=best["offsets"], r=best["r"])

    # 4. Confidence. The best peak must beat every competitor by more than chance: Fisher's z of
    #    the two correlations with ~independent_per_s independent samples per second of overlap.
    peak, margin = best["peak"], best["margin"]
    z = peak_z(peak, best["second"], best["overlap_s"], cfg.independent_per_s)
    reason = None
    if best["on_edge"]:
        reason = (f"correlation peak at the edge of the search window (prior ± {half:.0f} ms): "
                  f"the true offset may lie outside it")
    elif peak < cfg.min_peak_corr:
        reason = f"weak correlation peak r = {peak:.2f} < {cfg.min_peak_corr}"
    elif z < cfg.min_peak_z:
        reason = (f"ambiguous: another offset correlates almost as well (r {best['second']:.3f} vs "
                  f"{peak:.3f}, z = {z:.2f} < {cfg.min_peak_z}; periodic or featureless motion)")
    if lever is not None:
        method += "+lever"
    return result(reason, best["offset"], peak, margin, best["psr"], best["offsets"], best["r"],
                  lever, z)


def slerp_xyzw(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Shortest-arc slerp, element-wise.

    Own few lines instead of ``rotations.np_quat_interp`` (a torch round trip) or scipy's
    ``Slerp``: each took ~45 % of sync time on 200 typical clips (measured); same maths.

    Args:
        q0, q1: (M, 4) xyzw (normalised here). t: (M,) in [0, 1].
    Returns:
        (M, 4) unit xyzw.
    """
    q0 = q0 / np.linalg.norm(q0, axis=1, keepdims=True)
    q1 = q1 / np.linalg.norm(q1, axis=1, keepdims=True)
    dot = np.einsum("ij,ij->i", q0, q1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    omega = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_omega = np.sin(omega)
    near = sin_omega < 1e-6  # nearly equal: slerp is lerp to machine precision
    safe = np.where(near, 1.0, sin_omega)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * omega) / safe)
    w1 = np.where(near, t, np.sin(t * omega) / safe)
    out = w0[:, None] * q0 + w1[:, None] * q1
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def trim_span(n_frames: int, rate_hz: float, offset_ms: float, t_first_ms: float,
              t_last_ms: float) -> tuple[int, int]:
    """Mocap frames [start, end) whose headset time lies within [t_first_ms, t_last_ms]."""
    step = 1000.0 / rate_hz
    start = max(0, int(np.ceil((t_first_ms - offset_ms) / step - 1e-9)))
    end = min(n_frames, int(np.floor((t_last_ms - offset_ms) / step + 1e-9)) + 1)
    return start, max(start, end)


def synchronize(head_pos: np.ndarray, t_headset_ms: np.ndarray, headset_pos: np.ndarray,
                headset_quat_xyzw: np.ndarray, rate_hz: float = 120.0,
                target_bone: str = "RightHand", goal=None, prior_offset_ms: float | None = None,
                result: SyncResult | None = None, config: SyncConfig | None = None,
                path=None, engine: str = "auto") -> tuple[VRData, SyncResult]:
    """Align one clip: estimate the offset (unless given), trim, resample the headset per frame.

    Args:
        head_pos: (F, 3) head bone position, metres, at ``rate_hz`` (raw clip).
        t_headset_ms: (N,) headset clock, ms. headset_pos: (N, 3) metres (calibrated or not:
            written as given). headset_quat_xyzw: (N, 4).
        target_bone: the reaching hand's bone, for vr_data.json.
        goal: (3,) metres or None.
        prior_offset_ms: the log's ``mocap_request_ms`` (see :func:`estimate_offset`).
        result: a precomputed :class:`SyncResult` (skips estimation).
        path: the VR log, named in the error when the streams do not overlap.
        engine: see :func:`estimate_offset`.
    Returns:
        (VRData for vr_data.json, the SyncResult used).
    Raises:
        InputError: the streams share fewer than 2 frames at the estimated offset.
    """
    engine = _engine(engine)
    head = np.asarray(head_pos, dtype=np.float64)
    t_h = np.asarray(t_headset_ms, dtype=np.float64)
    if result is None:
        result = estimate_offset(head, t_h, headset_pos, rate_hz, prior_offset_ms=prior_offset_ms,
                                 headset_quat_xyzw=headset_quat_xyzw, config=config,
                                 engine=engine)
    start, end = trim_span(len(head), rate_hz, result.offset_ms, t_h[0], t_h[-1])
    if end - start < 2:
        raise InputError(path, f"headset and mocap share {end - start} frames at offset "
                               f"{result.offset_ms:.1f} ms (headset {t_h[0]:.0f}..{t_h[-1]:.0f} "
                               f"ms, mocap {len(head)} frames)", where="samples")
    step = 1000.0 / rate_hz
    tau = np.arange(start, end) * step + result.offset_ms  # headset time of each kept frame
    hs = np.asarray(headset_pos, dtype=np.float64)
    q = np.asarray(headset_quat_xyzw, dtype=np.float64)
    if engine == "numba":
        pos, quat = _kernels()["interp_pose"](np.ascontiguousarray(t_h), np.ascontiguousarray(hs),
                                              np.ascontiguousarray(q), tau)
    else:
        hi = np.clip(np.searchsorted(t_h, tau, side="right"), 1, len(t_h) - 1)
        lo = hi - 1
        w = np.clip((tau - t_h[lo]) / (t_h[hi] - t_h[lo]), 0.0, 1.0)[:, None]
        pos = hs[lo] * (1.0 - w) + hs[hi] * w
        quat = slerp_xyzw(q[lo], q[hi], w[:, 0])
    dt = np.full(end - start, step)
    dt[0] = 0.0
    vr = VRData(bvh_trim_indices=(start, end), target_bone=target_bone,
                goal=None if goal is None else np.asarray(goal, dtype=np.float64),
                dt_ms=dt, position=pos, quat_xyzw=quat, sync=result.info())
    return vr, result


# --- compiled kernels -----------------------------------------------------------------------------
# Plain-Python loops that numba compiles (``engine="numba"``, the default when numba imports): one
# pass each where the numpy path above makes ~100 small array calls per clip (measured: call
# overhead, not arithmetic, dominated sync time). The numpy functions stay as the fallback and the
# reference the tests compare these with.

def _k_dog(x, w, scale):
    """(T, D) -> (T, D): correlate1d(x, w, mode="nearest") * scale for an odd antisymmetric w."""
    n, dims = x.shape
    r = w.shape[0] // 2
    out = np.empty((n, dims))
    pad = np.empty(n + 2 * r)  # one channel, edge-padded ("nearest")
    acc = np.empty(n)
    for d in range(dims):
        for i in range(r):
            pad[i] = x[0, d]
            pad[n + r + i] = x[n - 1, d]
        for i in range(n):
            pad[r + i] = x[i, d]
        acc[:] = 0.0
        for k in range(1, r + 1):
            wk = w[r + k]  # w[r - k] == -wk and w[r] == 0 (derivative of a symmetric Gaussian)
            hi = pad[r + k: r + k + n]  # slices: the inner loop vectorises (measured 4x)
            lo = pad[r - k: r - k + n]
            for i in range(n):
                acc[i] += wk * (hi[i] - lo[i])
        for i in range(n):
            out[i, d] = acc[i] * scale
    return out


def _k_resample(t, v, t0, step, k):
    """Linear resampling of (N, D) values at times t onto t0 + step * i, i < k (merge walk)."""
    n, dims = v.shape
    out = np.empty((k, dims))
    j = 1
    for i in range(k):
        g = t0 + step * i
        while j < n - 1 and t[j] <= g:
            j += 1
        w = (g - t[j - 1]) / (t[j] - t[j - 1])
        w = min(max(w, 0.0), 1.0)
        for d in range(dims):
            out[i, d] = v[j - 1, d] * (1.0 - w) + v[j, d] * w
    return out


def _k_quat_rotmats(q):
    """(N, 4) xyzw (any norm) -> (N, 3, 3) rotation matrices (scipy's convention)."""
    n = q.shape[0]
    out = np.empty((n, 3, 3))
    for i in range(n):
        s = np.sqrt(q[i, 0] ** 2 + q[i, 1] ** 2 + q[i, 2] ** 2 + q[i, 3] ** 2)
        x, y, z, w = q[i, 0] / s, q[i, 1] / s, q[i, 2] / s, q[i, 3] / s
        out[i, 0, 0] = 1.0 - 2.0 * (y * y + z * z)
        out[i, 0, 1] = 2.0 * (x * y - z * w)
        out[i, 0, 2] = 2.0 * (x * z + y * w)
        out[i, 1, 0] = 2.0 * (x * y + z * w)
        out[i, 1, 1] = 1.0 - 2.0 * (x * x + z * z)
        out[i, 1, 2] = 2.0 * (y * z - x * w)
        out[i, 2, 0] = 2.0 * (x * z - y * w)
        out[i, 2, 1] = 2.0 * (y * z + x * w)
        out[i, 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    return out


def _k_cross_spectrum(fa, fb):
    """(M, D), (M, D) complex -> (M,): sum over channels of conj(fa) * fb."""
    m, dims = fa.shape
    out = np.zeros(m, dtype=np.complex128)
    for i in range(m):
        for d in range(dims):
            out[i] += np.conj(fa[i, d]) * fb[i, d]
    return out


def _k_xcorr_norm(a, b, circ, lag_lo, n_lags, min_overlap):
    """:func:`_normalised_xcorr`'s normalisation given the circular FFT cross sums ``circ``
    (summed over channels: (n,), lag L at row L mod n).

    Returns (r (L,), overlap (L,)); r NaN where the overlap is under ``min_overlap``.
    """
    na, dims = a.shape
    nb = b.shape[0]
    ca = np.zeros((na + 1, dims))
    caa = np.zeros((na + 1, dims))
    cb = np.zeros((nb + 1, dims))
    cbb = np.zeros((nb + 1, dims))
    for i in range(na):
        for d in range(dims):
            ca[i + 1, d] = ca[i, d] + a[i, d]
            caa[i + 1, d] = caa[i, d] + a[i, d] * a[i, d]
    for i in range(nb):
        for d in range(dims):
            cb[i + 1, d] = cb[i, d] + b[i, d]
            cbb[i + 1, d] = cbb[i, d] + b[i, d] * b[i, d]
    r = np.full(n_lags, np.nan)
    overlap = np.zeros(n_lags, dtype=np.int64)
    for li in range(n_lags):
        lag = lag_lo + li
        i0 = min(max(-lag, 0), na)
        i1 = min(max(nb - lag, 0), na)
        m = max(i1 - i0, 0)
        overlap[li] = m
        if m < min_overlap or m == 0:
            continue
        j0, j1 = i0 + lag, i1 + lag
        cov = circ[lag % circ.shape[0]]
        va = 0.0
        vb = 0.0
        for d in range(dims):
            sa = ca[i1, d] - ca[i0, d]
            sb = cb[j1, d] - cb[j0, d]
            cov -= sa * sb / m
            va += caa[i1, d] - caa[i0, d] - sa * sa / m
            vb += cbb[j1, d] - cbb[j0, d] - sb * sb / m
        rr = cov / np.sqrt(va * vb)
        if np.isfinite(rr):
            r[li] = rr
    return r, overlap


def _k_peak(r, lobe):
    """Peak index of r (NaN-aware, first maximum), best competitor beyond the lobe, side stats.

    Returns (k or -1, second (-1 without competitors), side mean, side std, side count).
    """
    n = r.shape[0]
    k = -1
    best = -np.inf
    for i in range(n):
        if np.isfinite(r[i]) and r[i] > best:
            best, k = r[i], i
    if k < 0:
        return -1, -1.0, 0.0, 0.0, 0
    second = -np.inf
    s = 0.0
    m = 0
    for i in range(n):
        if not np.isfinite(r[i]) or abs(i - k) <= lobe:
            continue
        s += r[i]
        m += 1
        left = r[i - 1] if i > 0 and np.isfinite(r[i - 1]) else -np.inf
        right = r[i + 1] if i < n - 1 and np.isfinite(r[i + 1]) else -np.inf
        if (i == 0 or i == n - 1 or (r[i] >= left and r[i] >= right)) and r[i] > second:
            second = r[i]
    if second == -np.inf:
        second = -1.0
    mean = s / m if m else 0.0
    v = 0.0
    for i in range(n):
        if np.isfinite(r[i]) and abs(i - k) > lobe:
            v += (r[i] - mean) ** 2
    return k, second, mean, np.sqrt(v / m) if m else 0.0, m


def _k_lever_arm(head, frame, hs, rot, min_spread):
    """:func:`fit_lever_arm` in one pass over the headset samples whose mocap frame (``frame``,
    fractional) lies in the clip. Returns (ok, (3,) lever arm); ok False as None there."""
    nf = head.shape[0]
    count = 0
    rsum = np.zeros((3, 3))
    dsum = np.zeros(3)
    rtd = np.zeros(3)  # sum R^T d, d = headset - interpolated head
    d = np.zeros(3)
    for s in range(frame.shape[0]):
        f = frame[s]
        if not (f >= 0.0 and f <= nf - 1):
            continue
        i0 = min(int(np.floor(f)), nf - 2)
        w = f - i0
        for c in range(3):
            d[c] = hs[s, c] - (head[i0, c] * (1.0 - w) + head[i0 + 1, c] * w)
            dsum[c] += d[c]
        for i in range(3):
            for j in range(3):
                rsum[i, j] += rot[s, i, j]
                rtd[i] += rot[s, j, i] * d[j]
        count += 1
    arm = np.zeros(3)
    if count < 30:
        return False, arm
    rm = rsum / count
    m = np.eye(3) - rm.T @ rm  # M / K, using R_k^T R_k = I
    if np.linalg.eigvalsh(m)[0] < min_spread:  # the head barely turned
        return False, arm
    v = rtd / count - rm.T @ (dsum / count)
    return True, np.linalg.solve(m, v)


def _k_speed_std(v, stride):
    """Population std of |v[i]| over every ``stride``-th row of (T, 3) velocities."""
    n = v.shape[0]
    m = (n + stride - 1) // stride
    sp = np.empty(m)
    for j in range(m):
        i = j * stride
        sp[j] = np.sqrt(v[i, 0] ** 2 + v[i, 1] ** 2 + v[i, 2] ** 2)
    mean = sp.sum() / m
    return np.sqrt(((sp - mean) ** 2).sum() / m)


def _k_minus_arm(grid, arm):
    """(K, 12) resampled [position, row-major rotation matrix] -> (K, 3) position - R @ arm."""
    k = grid.shape[0]
    out = np.empty((k, 3))
    for i in range(k):
        for c in range(3):
            out[i, c] = grid[i, c] - (grid[i, 3 + 3 * c] * arm[0] + grid[i, 4 + 3 * c] * arm[1]
                                      + grid[i, 5 + 3 * c] * arm[2])
    return out


def _k_window_r(a, b, i0, i1, lo_lag, n_lags):
    """Pearson r of a[i0:i1] against b[i0 + L : i1 + L] for L = lo_lag .. lo_lag + n_lags - 1."""
    dims = a.shape[1]
    n = i1 - i0
    ac = np.empty((dims, n))  # centred a, channels first
    saa = 0.0
    for d in range(dims):
        m = 0.0
        for i in range(n):
            m += a[i0 + i, d]
        m /= n
        for i in range(n):
            ac[d, i] = a[i0 + i, d] - m
            saa += ac[d, i] * ac[d, i]
    nb = b.shape[0]
    bt = np.empty((dims, nb))
    for i in range(nb):
        for d in range(dims):
            bt[d, i] = b[i, d]
    r = np.empty(n_lags)
    for li in range(n_lags):
        off = i0 + lo_lag + li
        cov = 0.0
        sbb = 0.0
        for d in range(dims):
            s1 = 0.0
            s2 = 0.0
            c = 0.0
            for i in range(n):  # a centred: the covariance needs no mean of b
                v = bt[d, off + i]
                c += ac[d, i] * v
                s1 += v
                s2 += v * v
            cov += c
            sbb += s2 - s1 * s1 / n
        r[li] = cov / np.sqrt(saa * sbb)
    return r


def _k_interp_pose(t, pos, quat, tau):
    """Headset pose at times tau (increasing): linear positions, shortest-arc slerp rotations."""
    n = t.shape[0]
    m = tau.shape[0]
    p_out = np.empty((m, 3))
    q_out = np.empty((m, 4))
    q0 = np.empty(4)
    q1 = np.empty(4)
    j = 1
    for i in range(m):
        g = tau[i]
        while j < n - 1 and t[j] <= g:
            j += 1
        w = min(max((g - t[j - 1]) / (t[j] - t[j - 1]), 0.0), 1.0)
        for c in range(3):
            p_out[i, c] = pos[j - 1, c] * (1.0 - w) + pos[j, c] * w
        s0 = np.sqrt(quat[j - 1, 0] ** 2 + quat[j - 1, 1] ** 2 + quat[j - 1, 2] ** 2
                     + quat[j - 1, 3] ** 2)
        s1 = np.sqrt(quat[j, 0] ** 2 + quat[j, 1] ** 2 + quat[j, 2] ** 2 + quat[j, 3] ** 2)
        dot = 0.0
        for c in range(4):
            q0[c] = quat[j - 1, c] / s0
            q1[c] = quat[j, c] / s1
            dot += q0[c] * q1[c]
        if dot < 0.0:
            for c in range(4):
                q1[c] = -q1[c]
            dot = -dot
        omega = np.arccos(min(max(dot, -1.0), 1.0))
        so = np.sin(omega)
        if so < 1e-6:  # nearly equal: slerp is lerp to machine precision
            w0, w1 = 1.0 - w, w
        else:
            w0, w1 = np.sin((1.0 - w) * omega) / so, np.sin(w * omega) / so
        norm = 0.0
        for c in range(4):
            q_out[i, c] = w0 * q0[c] + w1 * q1[c]
            norm += q_out[i, c] ** 2
        norm = np.sqrt(norm)
        for c in range(4):
            q_out[i, c] /= norm
    return p_out, q_out


_KERNELS = None


def _kernels():
    """The jitted kernels (compiled once per machine; numba caches them in __pycache__)."""
    global _KERNELS
    if _KERNELS is None:
        import numba

        jit = numba.njit(cache=True, nogil=True)
        # Reassociation lets the sums vectorise; no "nnan"/"ninf": the NaN tests must hold.
        fast = numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract", "nsz"})
        _KERNELS = {"dog": fast(_k_dog), "resample": jit(_k_resample),
                    "rotmats": jit(_k_quat_rotmats), "xcorr_norm": jit(_k_xcorr_norm),
                    "cross_spectrum": jit(_k_cross_spectrum),
                    "peak": jit(_k_peak), "lever": jit(_k_lever_arm),
                    "speed_std": jit(_k_speed_std),
                    "minus_arm": jit(_k_minus_arm), "window_r": fast(_k_window_r),
                    "interp_pose": jit(_k_interp_pose)}
    return _KERNELS


def _engine(engine: str) -> str:
    """Resolve "auto" to "numba" when numba imports and compiles, else "numpy"."""
    if engine not in ("auto", "numba", "numpy"):
        raise ValueError(f"sync engine must be 'auto', 'numba' or 'numpy', not {engine!r}")
    if engine == "numpy":
        return engine
    try:
        _kernels()
        return "numba"
    except Exception:  # no numba, or one that cannot compile here: the numpy path is exact too
        if engine == "numba":
            raise
        return "numpy"


def config_dict(config: SyncConfig | None = None) -> dict:
    """The config as a dict (for stage hashes and clip metadata)."""
    return asdict(config or SyncConfig())


__all__ = ["SyncConfig", "SyncResult", "estimate_offset", "synchronize", "speed_profile",
           "velocity_profile", "resample_uniform", "trim_span", "fit_lever_arm", "peak_z",
           "slerp_xyzw",
           "config_dict"]
