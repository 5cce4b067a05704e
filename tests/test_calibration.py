"""circle_core.calibration (supplement A.1) and the session.json schema that carries its samples."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from circle_core.calibration import apply_calibration, solve_calibration
from circle_core.errors import ConfigError, SchemaError
from circle_core.io.session import (CalibrationSamples, MocapSettings, Session, Subject,
                                    read_session, write_session)


def _samples(k: int = 40, offset=(0.23, 0.0, -0.41), lam: float = 0.09, pos_noise: float = 0.0,
             dir_noise_deg: float = 0.0, seed: int = 0) -> CalibrationSamples:
    """The actor turns and tilts the head; the headset sees the eyes λ ahead of the head top."""
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-np.pi, np.pi, k)
    pitch = rng.uniform(-0.5, 0.5, k)
    fwd = np.stack([-np.sin(yaw) * np.cos(pitch), np.sin(pitch), -np.cos(yaw) * np.cos(pitch)], 1)
    head_top = rng.normal([0.5, 1.72, 0.3], [0.4, 0.02, 0.4], (k, 3))
    eye = head_top + lam * fwd + np.asarray(offset) + rng.normal(0, pos_noise, (k, 3))
    if dir_noise_deg:
        jitter = Rotation.from_rotvec(rng.normal(0, np.deg2rad(dir_noise_deg), (k, 3)))
        fwd = jitter.apply(fwd)
    top_meas = head_top + rng.normal(0, pos_noise, (k, 3))
    return CalibrationSamples(eye_mid=eye, head_top=top_meas, head_forward=fwd)


def test_exact_samples_give_the_exact_offset():
    c = solve_calibration(_samples())
    np.testing.assert_allclose(c.offset_m, [0.23, 0.0, -0.41], atol=1e-12)
    assert c.lam == pytest.approx(0.09, abs=1e-12) and c.residual_m < 1e-12 and c.n == 40
    assert c.offset_m[1] == 0.0  # height is never modified


@pytest.mark.parametrize("seed", range(5))
def test_noisy_samples_recover_the_offset_within_5_mm(seed):
    c = solve_calibration(_samples(pos_noise=0.003, dir_noise_deg=1.0, seed=seed))
    assert np.linalg.norm(c.offset_m - [0.23, 0.0, -0.41]) < 0.005
    assert abs(c.lam - 0.09) < 0.005
    assert 0.002 < c.residual_m < 0.015  # reported misfit reflects the noise


def test_head_that_never_turns_cannot_separate_lambda():
    s = _samples(k=10)
    s.head_forward[:] = [0.0, 0.0, -1.0]  # always level, always facing -Z
    with pytest.raises(ConfigError, match="cannot separate"):
        solve_calibration(s)
    with pytest.raises(ConfigError, match="at least 2"):
        solve_calibration(eye_mid=[[0, 1, 0]], head_top=[[0, 1, 0]], head_forward=[[0, 0, -1]])


def test_apply_calibration_moves_between_frames():
    c = solve_calibration(_samples())
    s = _samples()
    on_skeleton = apply_calibration(s.eye_mid, c)
    np.testing.assert_allclose(on_skeleton, s.head_top + c.lam * s.head_forward, atol=1e-12)
    np.testing.assert_allclose(apply_calibration(on_skeleton, c, "mocap_to_headset"), s.eye_mid,
                               atol=1e-12)


# --- session.json ---------------------------------------------------------------------------------

def _session() -> Session:
    return Session(session_id="s001", date="2026-12-14",
                   subject=Subject(id="p01", height_m=1.74, gender="female"),
                   mocap=MocapSettings(rate_hz=120.0, units="mm", up_axis="z"),
                   calibration=_samples(k=12), clips=["c0001", "c0002"],
                   extra={"operator": "studio"})


def test_session_round_trip_and_calibration_from_it(tmp_path):
    s = _session()
    back = read_session(write_session(tmp_path / "session.json", s))
    assert back.session_id == "s001" and back.subject == s.subject and back.mocap == s.mocap
    assert back.clips == s.clips and back.extra == {"operator": "studio"}
    np.testing.assert_allclose(back.calibration.eye_mid, s.calibration.eye_mid, atol=1e-6)
    c = solve_calibration(back.calibration)
    np.testing.assert_allclose(c.offset_m, [0.23, 0.0, -0.41], atol=1e-5)


@pytest.mark.parametrize("edit, where", [
    (lambda o: o["mocap"].update(units="inch"), "field mocap.units"),
    (lambda o: o["mocap"].update(up_axis="x"), "field mocap.up_axis"),
    (lambda o: o["subject"].pop("height_m"), "field subject.height_m"),
    (lambda o: o["calibration"]["samples"][3].pop("head_top"), "field calibration.samples[3]"),
    (lambda o: o["calibration"]["samples"][1].update(head_forward=[0, 0, 0]),
     "field calibration.samples[1].head_forward"),
    (lambda o: o.update(clips=["a", "a"]), "field clips"),
    (lambda o: o.update(format="circle.session/2"), "field format"),
])
def test_session_schema_errors_name_the_field(tmp_path, edit, where):
    obj = _session().to_json()
    obj = json.loads(json.dumps(obj))
    edit(obj)
    p = tmp_path / "session.json"
    p.write_text(json.dumps(obj))
    with pytest.raises(SchemaError) as e:
        read_session(p)
    assert e.value.where == where and str(p) in str(e.value)
