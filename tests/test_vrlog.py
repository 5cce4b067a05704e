"""circle_core.io.vrlog: circle.vr-log/1 round trip and validation."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from circle_core.errors import InputError, VRLogError
from circle_core.io import ingest_file
from circle_core.io.vrlog import (QUAT_NORM_TOL, VRLogMeta, read_vr_log, validate_samples,
                                  write_vr_log)


def _log(n: int = 200, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = 1.7e9 + np.cumsum(rng.uniform(8.0, 14.0, n))  # ~72-120 Hz, own epoch
    pos = np.cumsum(rng.normal(0, 0.01, (n, 3)), axis=0) + [0, 1.6, 0]
    quat = Rotation.random(n, random_state=seed).as_quat()
    meta = VRLogMeta(clip_id="c0001", kind="reaching", sequence_id="seq1", scene="kitchen",
                     task="t3", hand="right", start=[0.0, 0.0, 1.0], goal=[1.0, 1.2, -0.5],
                     mocap_request_ms=float(t[0] + 100.0), completed=True,
                     completion_distance_m=0.04, extra={"app_version": "2.1"})
    return meta, t, pos, quat


def _write_obj(tmp_path, obj, name="log.json"):
    p = tmp_path / name
    p.write_text(json.dumps(obj))
    return p


def test_round_trip(tmp_path):
    meta, t, pos, quat = _log()
    log = read_vr_log(write_vr_log(tmp_path / "log.json", meta, t, pos, quat))
    assert log.meta == meta
    np.testing.assert_allclose(log.t_ms, t, atol=5e-4)
    np.testing.assert_allclose(log.position, pos, atol=5e-7)
    np.testing.assert_allclose(np.abs(np.sum(log.quat_xyzw * quat, axis=1)), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(log.quat_xyzw, axis=1), 1.0, atol=1e-12)
    assert log.report.gaps == [] and log.report.duplicates_dropped == []


def test_near_unit_quaternions_are_normalised_and_reported():
    meta, t, pos, quat = _log(50)
    quat[10] *= 1.0 + 0.5 * QUAT_NORM_TOL
    _, _, q, report = validate_samples(t, pos, quat)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert report.max_quat_norm_error == pytest.approx(0.5 * QUAT_NORM_TOL, rel=1e-6)


def test_non_unit_quaternion_names_the_sample(tmp_path):
    meta, t, pos, quat = _log(50)
    quat[17] *= 1.5
    p = write_vr_log(tmp_path / "q.json", meta, t, pos, quat)
    with pytest.raises(VRLogError) as e:
        read_vr_log(p)
    assert e.value.where == "sample 17" and "norm 1.5" in e.value.message
    assert str(p) in str(e.value)


def test_time_going_backwards_names_the_sample(tmp_path):
    meta, t, pos, quat = _log(80)
    t[40] = t[38] - 1.0
    p = write_vr_log(tmp_path / "b.json", meta, t, pos, quat)
    with pytest.raises(VRLogError) as e:
        read_vr_log(p)
    assert e.value.where == "sample 40" and "backwards" in e.value.message


def test_repeated_timestamps_are_dropped_and_gaps_reported():
    meta, t, pos, quat = _log(100)
    t[21] = t[20]
    t[60:] += 500.0  # a half-second gap before sample 60
    tt, pp, qq, report = validate_samples(t, pos, quat)
    assert len(tt) == 99 and report.duplicates_dropped == [21]
    assert np.all(np.diff(tt) > 0)
    assert [g[0] for g in report.gaps] == [60] and report.gaps[0][1] > 500.0


def test_malformed_sample_and_fields(tmp_path):
    meta, t, pos, quat = _log(10)
    obj = json.loads(write_vr_log(tmp_path / "ok.json", meta, t, pos, quat).read_text())
    bad = dict(obj, samples=obj["samples"][:5] + [[1.0, [0, 1], [0, 0, 0, 1]]] + obj["samples"][6:])
    with pytest.raises(VRLogError) as e:
        read_vr_log(_write_obj(tmp_path, bad))
    assert e.value.where == "sample 5"
    with pytest.raises(VRLogError) as e:
        read_vr_log(_write_obj(tmp_path, dict(obj, format="circle.vr-log/0")))
    assert e.value.where == "field format"
    with pytest.raises(VRLogError) as e:
        read_vr_log(_write_obj(tmp_path, dict(obj, kind="walking")))
    assert e.value.where == "field kind"
    with pytest.raises(VRLogError) as e:
        read_vr_log(_write_obj(tmp_path, dict(obj, goal=[1, 2])))
    assert e.value.where == "field goal"
    nan = dict(obj, samples=[[s[0], [float("nan"), 0, 0], s[2]] for s in obj["samples"]])
    p = tmp_path / "nan.json"
    p.write_text(json.dumps(nan))  # json writes NaN; the reader must refuse it
    with pytest.raises(VRLogError) as e:
        read_vr_log(p)
    assert e.value.where == "sample 0"


def test_ingest_vr_log_writes_the_contract(tmp_path):
    meta, t, pos, quat = _log(30)
    src = write_vr_log(tmp_path / "log.json", meta, t, pos, quat)
    summary = ingest_file(src, tmp_path / "v.npz")
    assert summary["kind"] == "vr-log" and summary["samples"] == 30
    with np.load(tmp_path / "v.npz", allow_pickle=False) as z:
        assert z["t_ms"].shape == (30,) and z["position"].shape == (30, 3)
        assert z["quat_xyzw"].shape == (30, 4)
    other = _write_obj(tmp_path, {"format": "circle.session/1"}, "session.json")
    with pytest.raises(InputError, match="not a VR log"):
        ingest_file(other, tmp_path / "s.npz")
    with pytest.raises(InputError, match="unknown file type"):
        ingest_file(_write_obj(tmp_path, {}, "x.txt"), tmp_path / "t.npz")
