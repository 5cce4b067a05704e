"""circle_core.sync (paper 3.4) on synthetic head/headset clips with known offsets; vr_data.json."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.interpolate import CubicSpline
from scipy.ndimage import gaussian_filter1d
from scipy.spatial.transform import Rotation

from circle_core.errors import InputError
from circle_core.io.vr_data import read_vr_data, write_vr_data
from circle_core.sync import (SyncConfig, _normalised_xcorr, estimate_offset, fit_lever_arm,
                              resample_uniform, synchronize, trim_span)

RATE = 120.0
FRAME_MS = 1000.0 / RATE
TRUE_HZ = 250.0  # grid of the continuous ground-truth motion (cubic between samples)
EYE_OFFSET = np.array([0.0, 0.08, -0.10])  # eyes above and ahead of the head point, head frame


def _smooth(rng, n, sigma, scale):
    x = gaussian_filter1d(rng.normal(size=n), sigma, mode="wrap")
    return x / (x.std() + 1e-12) * scale


def _true_motion(rng, span_s: float, kind: str):
    """Head point trajectory and orientation (yaw, pitch) on a 250 Hz grid: walking with starts,
    stops and turns, gait bob and sway, and reaching/bending while standing."""
    n = int(span_s * TRUE_HZ) + 2
    t = np.arange(n) / TRUE_HZ
    if kind == "static":
        pos = np.zeros((n, 3)) + [0.0, 1.6, 0.0] + _smooth(rng, n, 75, 0.0005)[:, None]
        return t, pos, _smooth(rng, n, 100, 0.005), _smooth(rng, n, 100, 0.005)
    periodic = kind == "periodic"
    n_knots = int(span_s / 1.2) + 3
    knots = np.full(n_knots, 1.2) if periodic else rng.uniform(0, 1.4, n_knots)
    if not periodic:
        knots[rng.random(len(knots)) < 0.3] = 0.0
    speed = np.clip(gaussian_filter1d(np.interp(t, np.linspace(0, span_s, len(knots)), knots), 75),
                    0, None)
    heading = rng.uniform(0, 2 * np.pi) + np.cumsum(
        _smooth(rng, n, 100, 0.0 if periodic else 0.6)) / TRUE_HZ
    x = np.cumsum(speed * np.cos(heading)) / TRUE_HZ
    z = np.cumsum(speed * np.sin(heading)) / TRUE_HZ
    phase = 2 * np.pi * np.cumsum(1.6 + 0.3 * speed) / TRUE_HZ
    gait = np.clip(speed / 1.2, 0, 1)
    reach = 0.0 if periodic else -gaussian_filter1d(
        np.clip(_smooth(rng, n, 90, 0.15), 0, None) * (speed < 0.4), 25)
    sway = 0.02 * gait * np.sin(phase)
    pos = np.stack([x - sway * np.sin(heading), 1.6 + 0.025 * gait * np.sin(2 * phase) + reach,
                    z + sway * np.cos(heading)], axis=1)
    wobble = 0.05 if periodic else 1.0
    yaw = -heading + _smooth(rng, n, 75, 0.4) * wobble
    pitch = _smooth(rng, n, 75, 0.25) * wobble - 0.5 * reach
    return t, pos, yaw, pitch


def synthetic_clip(rng, kind: str = "default", duration_s: float | None = None,
                   latency_ms: float | None = None, headset_hz: float | None = None) -> dict:
    """One clip as capture produces it: the VR log covers [0, T] on the headset clock; the mocap
    is requested at t_req and starts a latency (0-2 s) later, stopping up to 2 s after the log.
    Headset = head + R(head) @ eye offset, irregular sampling (+-20 % jitter, 2 % dropped),
    1 mm headset noise, 0.5 mm mocap noise. Truth offset = headset time of mocap frame 0."""
    T = rng.uniform(5, 20) if duration_s is None else duration_s
    lat = rng.uniform(0, 2000) if latency_ms is None else latency_ms
    hz = rng.uniform(60, 120) if headset_hz is None else headset_hz
    t_req, lat_end = rng.uniform(0, 0.5), rng.uniform(0, 2.0)
    t, pos, yaw, pitch = _true_motion(rng, T + lat_end + 0.2, kind)
    spline = CubicSpline(t, np.column_stack([pos, yaw, pitch]), axis=0)
    t_m0 = t_req + lat / 1000.0
    tm = t_m0 + np.arange(int((T + lat_end - t_m0) * RATE)) / RATE
    head = spline(tm)[:, :3] + rng.normal(0, 0.0005, (len(tm), 3))
    dts = (1.0 / hz) * (1 + rng.uniform(-0.2, 0.2, int(T * hz * 1.5) + 10))
    dts[rng.random(len(dts)) < 0.02] *= 2
    th = np.cumsum(dts)
    th = th[th < T]
    s = spline(th)
    rot = Rotation.from_euler("YX", s[:, 3:5])
    hs = s[:, :3] + rot.apply(EYE_OFFSET) + rng.normal(0, 0.001, (len(th), 3))
    epoch = rng.uniform(1e6, 1e9)
    return {"head": head, "t_headset": th * 1000 + epoch, "headset_pos": hs,
            "headset_quat": rot.as_quat(), "offset": t_m0 * 1000 + epoch,
            "prior": t_req * 1000 + epoch, "latency": lat, "headset_hz": hz,
            "truth": spline, "epoch": epoch, "t_m0": t_m0}


def _estimate(c: dict, **kw):
    return estimate_offset(c["head"], c["t_headset"], c["headset_pos"], RATE,
                           prior_offset_ms=c["prior"], headset_quat_xyzw=c["headset_quat"], **kw)


# --- accuracy -------------------------------------------------------------------------------------

def test_offset_within_one_frame_on_99_percent_of_300_clips():
    rng = np.random.default_rng(2026)
    errors, flagged = [], []
    for _ in range(300):
        c = synthetic_clip(rng)
        r = _estimate(c)
        errors.append(r.offset_ms - c["offset"])
        flagged.append(r.low_confidence)
    errors, flagged = np.abs(np.array(errors)), np.array(flagged)
    good = errors <= FRAME_MS
    assert good.mean() >= 0.99, f"{good.mean():.3f} within one frame"
    assert not np.any(~good & ~flagged), "a wrong offset was not flagged"
    assert np.median(errors) < 1.0  # sub-frame refinement: well under a frame
    assert flagged.mean() < 0.03


def test_extremes_of_latency_and_headset_rate():
    rng = np.random.default_rng(7)
    for latency, hz in [(0.0, 60.0), (2000.0, 60.0), (2000.0, 120.0), (5.0, 120.0)]:
        c = synthetic_clip(rng, duration_s=12.0, latency_ms=latency, headset_hz=hz)
        r = _estimate(c)
        assert not r.low_confidence and abs(r.offset_ms - c["offset"]) <= FRAME_MS, (latency, hz)


def test_without_orientations_velocity_correlation_still_within_a_frame():
    rng = np.random.default_rng(3)
    errs = []
    for _ in range(40):
        c = synthetic_clip(rng)
        r = estimate_offset(c["head"], c["t_headset"], c["headset_pos"], RATE,
                            prior_offset_ms=c["prior"])
        assert r.method == "xcorr-velocity" and r.lever_arm_m is None
        errs.append(abs(r.offset_ms - c["offset"]))
    assert np.mean(np.array(errs) <= FRAME_MS) >= 0.95


# --- never a silent wrong offset ------------------------------------------------------------------

def test_static_clip_is_flagged_with_a_reason():
    c = synthetic_clip(np.random.default_rng(1), kind="static", duration_s=10.0)
    r = _estimate(c)
    assert r.low_confidence and "too static" in r.reason
    assert r.offset_ms == pytest.approx(c["prior"])  # left at the prior, not a fitted guess


def test_periodic_walking_is_flagged_whenever_wrong():
    rng = np.random.default_rng(5)
    for _ in range(25):
        c = synthetic_clip(rng, kind="periodic")
        r = _estimate(c)
        if abs(r.offset_ms - c["offset"]) > FRAME_MS:
            assert r.low_confidence and "ambiguous" in r.reason


def test_true_offset_outside_the_window_is_flagged():
    c = synthetic_clip(np.random.default_rng(9), duration_s=15.0, latency_ms=1800.0)
    r = estimate_offset(c["head"], c["t_headset"], c["headset_pos"], RATE,
                        prior_offset_ms=c["prior"] - 2500.0, max_offset_ms=1000.0,
                        headset_quat_xyzw=c["headset_quat"])
    assert r.low_confidence


# --- pieces against naive references --------------------------------------------------------------

def test_normalised_xcorr_matches_per_lag_corrcoef():
    rng = np.random.default_rng(0)
    a = rng.normal(size=(300, 3))
    b = np.concatenate([rng.normal(size=(40, 3)), a + 0.3 * rng.normal(size=a.shape),
                        rng.normal(size=(60, 3))])
    lags, r, n = _normalised_xcorr(a, b, -50, 120, min_overlap=100)
    for L, rl in zip(lags, r):
        i0, i1 = max(0, -L), min(len(a), len(b) - L)
        if i1 - i0 < 100:
            assert np.isnan(rl)
            continue
        x, y = a[i0:i1], b[i0 + L:i1 + L]
        xc, yc = x - x.mean(0), y - y.mean(0)
        ref = (xc * yc).sum() / np.sqrt((xc ** 2).sum() * (yc ** 2).sum())
        assert rl == pytest.approx(ref, abs=1e-10)
    assert lags[np.nanargmax(r)] == 40


def test_lever_arm_is_recovered():
    c = synthetic_clip(np.random.default_rng(4), duration_s=15.0)
    rot = Rotation.from_quat(c["headset_quat"]).as_matrix()
    arm = fit_lever_arm(c["head"], RATE, c["offset"], c["t_headset"], c["headset_pos"], rot)
    np.testing.assert_allclose(arm, EYE_OFFSET, atol=0.005)
    assert _estimate(c).lever_arm_m is not None


def test_resample_uniform_is_exact_for_linear_motion():
    t = np.sort(np.random.default_rng(0).uniform(0, 1000, 80))
    vals = np.stack([2.0 * t + 1.0, -t, 0.5 * t], 1)
    t0, grid = resample_uniform(t, vals, 120.0)
    g = t0 + np.arange(len(grid)) * FRAME_MS
    np.testing.assert_allclose(grid, np.stack([2.0 * g + 1.0, -g, 0.5 * g], 1), atol=1e-9)
    assert g[-1] <= t[-1] < g[-1] + FRAME_MS


def test_bad_config_is_refused():
    c = synthetic_clip(np.random.default_rng(0), duration_s=6.0)
    with pytest.raises(ValueError, match="profile"):
        _estimate(c, config=SyncConfig(profile="acceleration"))


# --- synchronize and vr_data.json -----------------------------------------------------------------

def test_synchronize_trims_and_resamples_onto_mocap_frames(tmp_path):
    c = synthetic_clip(np.random.default_rng(12), duration_s=12.0, latency_ms=900.0)
    vr, r = synchronize(c["head"], c["t_headset"], c["headset_pos"], c["headset_quat"], RATE,
                        target_bone="RightHand", goal=[1.0, 0.9, -2.0], prior_offset_ms=c["prior"])
    start, end = vr.bvh_trim_indices
    assert (start, end) == trim_span(len(c["head"]), RATE, r.offset_ms, c["t_headset"][0],
                                     c["t_headset"][-1])
    assert vr.n_frames == end - start and vr.dt_ms[0] == 0.0
    np.testing.assert_allclose(vr.dt_ms[1:], FRAME_MS)
    # The headset time of each kept frame lies inside the log; one frame more would not.
    tau = np.arange(start, end) * FRAME_MS + r.offset_ms
    assert tau[0] >= c["t_headset"][0] and tau[-1] <= c["t_headset"][-1]
    assert (end == len(c["head"])) or (tau[-1] + FRAME_MS > c["t_headset"][-1])
    # Positions and orientations match the ground truth at those instants (noise + interpolation).
    truth = c["truth"]((tau - c["epoch"]) / 1000.0)
    rot = Rotation.from_euler("YX", truth[:, 3:5])
    expected = truth[:, :3] + rot.apply(EYE_OFFSET)
    assert np.median(np.linalg.norm(vr.position - expected, axis=1)) < 0.002
    ang = (Rotation.from_quat(vr.quat_xyzw) * rot.inv()).magnitude()
    assert np.degrees(ang).max() < 0.5
    np.testing.assert_allclose(np.linalg.norm(vr.quat_xyzw, axis=1), 1.0, atol=1e-9)
    # vr_data.json in the release layout, plus the sync block.
    back = read_vr_data(write_vr_data(tmp_path / "vr_data.json", vr))
    assert back.bvh_trim_indices == (start, end) and back.target_bone == "RightHand"
    assert back.n_frames == end - start and back.dt_ms[0] == 0.0
    assert back.t_ms[-1] == pytest.approx((end - start - 1) * FRAME_MS, abs=1e-5)
    np.testing.assert_allclose(back.position, vr.position, atol=1e-6)
    assert back.sync.offset_ms == pytest.approx(r.offset_ms) and back.sync.method == r.method
    assert not back.sync.low_confidence and back.sync.confidence > 0.9


def test_offset_sign_follows_the_design_contract():
    # Headset clock = mocap clock + 5000 ms: a headset sample at t_h shows mocap frame
    # (t_h - 5000) / 8.33.
    c = synthetic_clip(np.random.default_rng(21), duration_s=10.0, latency_ms=0.0)
    shift = 5000.0 - c["offset"]
    r = estimate_offset(c["head"], c["t_headset"] + shift, c["headset_pos"], RATE,
                        prior_offset_ms=c["prior"] + shift, headset_quat_xyzw=c["headset_quat"])
    assert r.offset_ms == pytest.approx(5000.0, abs=FRAME_MS)


def test_streams_that_do_not_overlap_raise():
    c = synthetic_clip(np.random.default_rng(2), duration_s=6.0)
    r = _estimate(c)
    far = type(r)(**{**r.__dict__, "offset_ms": r.offset_ms + 1e6})
    with pytest.raises(InputError, match="share 0 frames"):
        synchronize(c["head"], c["t_headset"], c["headset_pos"], c["headset_quat"], RATE,
                    result=far)


def test_slerp_matches_the_shared_rotation_module():
    from circle_core.rotations import np_quat_slerp
    from circle_core.sync import slerp_xyzw

    rng = np.random.default_rng(0)
    q0 = Rotation.random(200, random_state=1).as_quat()
    q1 = Rotation.random(200, random_state=2).as_quat()
    q1[:20] = q0[:20] * -1.0  # same rotation, opposite sign
    q1[20:40] = (Rotation.from_quat(q0[20:40]) * Rotation.from_rotvec(
        rng.normal(0, 1e-8, (20, 3)))).as_quat()  # nearly equal
    t = rng.uniform(0, 1, 200)
    ours = slerp_xyzw(q0, q1, t)
    ref = np_quat_slerp(q0, q1, t)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", ours, ref)), 1.0, atol=1e-12)


# --- compiled kernels against the numpy path ------------------------------------------------------

def test_numba_and_numpy_engines_agree():
    pytest.importorskip("numba")
    rng = np.random.default_rng(31)
    cases = [dict(), dict(kind="periodic"), dict(duration_s=2.5, latency_ms=1900.0),
             dict(headset_hz=60.0), dict(headset_hz=120.0, latency_ms=0.0)]
    for i, kw in enumerate(cases):
        c = synthetic_clip(rng, **kw)
        quat = None if i == 3 else c["headset_quat"]  # one clip without orientations
        cfg = SyncConfig(profile="speed") if i == 4 else None
        out = {}
        for engine in ("numpy", "numba"):
            r = estimate_offset(c["head"], c["t_headset"], c["headset_pos"], RATE,
                                prior_offset_ms=c["prior"], headset_quat_xyzw=quat, config=cfg,
                                engine=engine)
            vr, _ = synchronize(c["head"], c["t_headset"], c["headset_pos"], c["headset_quat"],
                                RATE, result=r, engine=engine)
            out[engine] = (r, vr)
        (a, va), (b, vb) = out["numpy"], out["numba"]
        assert a.method == b.method and a.low_confidence == b.low_confidence, kw
        assert a.reason == b.reason
        assert b.offset_ms == pytest.approx(a.offset_ms, abs=1e-6)
        for name in ("confidence", "peak_margin", "peak_z", "psr"):
            assert getattr(b, name) == pytest.approx(getattr(a, name), rel=1e-9, abs=1e-9), name
        np.testing.assert_allclose(b.curve_r, a.curve_r, atol=1e-10)
        np.testing.assert_array_equal(b.curve_offsets_ms, a.curve_offsets_ms)
        if a.lever_arm_m is None:
            assert b.lever_arm_m is None
        else:
            np.testing.assert_allclose(b.lever_arm_m, a.lever_arm_m, atol=1e-9)
        assert va.bvh_trim_indices == vb.bvh_trim_indices
        np.testing.assert_allclose(vb.position, va.position, atol=1e-12)
        np.testing.assert_allclose(vb.quat_xyzw, va.quat_xyzw, atol=1e-12)


def test_derivative_filter_kernel_matches_scipy_at_the_edges():
    pytest.importorskip("numba")
    from scipy.ndimage import correlate1d

    from circle_core.sync import _derivative_kernel, _kernels

    w = _derivative_kernel(3.0)  # 25 taps: clips of 1..30 samples exercise both clamped ends
    for n in (1, 2, 5, 12, 13, 24, 25, 30, 400):
        x = np.random.default_rng(n).normal(size=(n, 3))
        ref = correlate1d(x, w, axis=0, mode="nearest") * 120.0
        np.testing.assert_allclose(_kernels()["dog"](x, w, 120.0), ref, atol=1e-12, err_msg=n)


def test_unknown_engine_is_refused():
    c = synthetic_clip(np.random.default_rng(0), duration_s=6.0)
    with pytest.raises(ValueError, match="engine"):
        _estimate(c, engine="fortran")


def test_a_clip_shorter_than_the_minimum_overlap_still_reaches_its_true_lag():
    # A ~1.3 s mocap clip that stops 0.1 s after the log (studio: a 2 s latency on a short
    # transition) under min_overlap_s = 1.5 s: before max_overlap_frac (the old rule is
    # max_overlap_frac = inf) its true lag was never searched and the peak sat on the window's
    # edge, frames off.
    rng = np.random.default_rng(44)
    hits = {0.75: 0, float("inf"): 0}
    for _ in range(10):
        c = synthetic_clip(rng, duration_s=3.2, latency_ms=1900.0)
        keep = int((3.3 - c["t_m0"]) * RATE)
        c["head"] = c["head"][:keep]
        assert len(c["head"]) / RATE < SyncConfig().min_overlap_s
        for frac in hits:
            r = _estimate(c, config=SyncConfig(max_overlap_frac=frac))
            ok = abs(r.offset_ms - c["offset"]) <= FRAME_MS
            assert ok or r.low_confidence  # never a silent wrong offset
            hits[frac] += ok
    assert hits[0.75] >= 8 and hits[float("inf")] <= 2, hits


# --- the real studio, through process_session's sync stage ---------------------------------------

def _studio_bench():
    import importlib.util
    import sys
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_sync_accuracy.py"
    spec = importlib.util.spec_from_file_location("bench_sync_accuracy", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # its dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_studio_clips_at_the_extremes_are_synchronized_or_flagged(tmp_path):
    # ~18 studio clips: 2 s latencies at 60 and 120 Hz with static clips, through sync_clip.
    bench = _studio_bench()
    settings = (bench.Setting("lat1500-2000 hz60 static", (1500.0, 2000.0), 60.0, 0.35),
                bench.Setting("lat0-2000 hz120 static", (0.0, 2000.0), 120.0, 0.35))
    rows = bench.run_sweep(tmp_path, settings, sessions=1, sequences=5, seed=7, progress=None)
    s = bench.summarize(rows)
    assert s["clips"] >= 16 and s["static"] >= 2 and s["moving"] >= 10, s
    assert s["silent_wrong"] == 0, [r for r in rows if not r["low_confidence"]
                                    and not abs(r["err_ms"]) <= FRAME_MS]
    for r in rows:
        if r["static"]:
            assert r["low_confidence"] and "too static" in r["reason"], r
    assert s["within_frame"] >= 0.9, s
    assert s["err_median_ms"] < 1.0


@pytest.mark.acceptance
def test_studio_accuracy_over_200_clips_acceptance(tmp_path):
    # The figure: >= 200 studio clips over the default knobs, latencies up to 2 s,
    # headset 60/90/120 Hz and static clips; >= 99 % of moving clips within one mocap frame,
    # every static clip flagged with a reason, no silent wrong offset.
    bench = _studio_bench()
    rows = bench.run_sweep(tmp_path, bench.SETTINGS, sessions=2, sequences=10, seed=0)
    s = bench.report(rows)
    assert s["clips"] >= 200
    assert s["within_frame"] >= 0.99, s
    assert s["silent_wrong"] == 0
    assert s["static"] > 0 and s["static_flagged_with_reason"] == s["static"]
