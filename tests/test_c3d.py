"""circle_core.io.c3d: reader checks and cleaning against ezc3d's raw read; our long-file writer."""

from __future__ import annotations

import struct

import ezc3d
import numpy as np
import pytest

from circle_core.errors import C3DError
from circle_core.frames import vicon_to_world
from circle_core.io import ingest_file
from circle_core.io.c3d import clean_labels, read_c3d, write_c3d

SAMPLE = "PiG_Motion-FlatFoot-Full.c3d"


def _raw(path):
    c = ezc3d.c3d(str(path))
    pts = c["data"]["points"]
    res = c["data"]["meta_points"]["residuals"][0]
    labels = c["parameters"]["POINT"]["LABELS"]["value"]
    return labels, pts[:3].transpose(2, 1, 0), res.T  # (P,), (F, P, 3), (F, P)


# --- real sample ----------------------------------------------------------------------------------

def test_sample_matches_ezc3d_raw_read(samples_dir):
    path = samples_dir / SAMPLE
    md = read_c3d(path)
    labels, xyz, res = _raw(path)
    assert md.n_frames == xyz.shape[0] == 315 and md.rate_hz == 100.0 and md.units == "mm"
    assert md.first_frame == 148  # TRIAL:ACTUAL_START_FIELD, 1-based
    assert md.labels == [labels[i] for i in md.source_index]
    raw_gaps = (np.isnan(xyz).any(-1) | (res < 0))[:, md.source_index]
    assert np.array_equal(md.gap_mask, raw_gaps) and raw_gaps.any()
    expected = vicon_to_world(xyz[:, md.source_index], "mm", "z")
    ok = ~raw_gaps
    assert np.array_equal(md.markers[ok], expected[ok])
    assert np.isnan(md.markers[raw_gaps]).all() and (md.residuals[raw_gaps] == -1).all()


def test_sample_model_outputs_are_dropped(samples_dir):
    md = read_c3d(samples_dir / SAMPLE)
    assert len(md.labels) == 35 and "RFHD" in md.labels and "LTOE" in md.labels
    dropped = set(md.model_outputs)
    assert {"LHipAngles", "LAnklePower", "LGroundReactionForce", "LKneeMoment",
            "CentreOfMass", "HEDO", "PELP"} <= dropped
    assert not dropped & set(md.labels)
    assert len(md.labels) + len(dropped) + len(md.unlabelled) == 193


def test_sample_z_up_becomes_y_up(samples_dir):
    md = read_c3d(samples_dir / SAMPLE)
    head = md.markers[:, md.labels.index("RFHD")]
    toe = md.markers[:, md.labels.index("RTOE")]
    # The head is ~1.5 m above the toes along +Y after conversion.
    assert 1.2 < np.nanmedian(head[:, 1] - toe[:, 1]) < 1.9


# --- label cleaning -------------------------------------------------------------------------------

def test_clean_labels_prefixes_duplicates_unlabelled_outputs():
    labels = ["Bob:RFHD", "Bob:LFHD", "Ann:RFHD", "*12", "", "Bob:LKneeAngles", "RFHD_2", "LHEE",
              "Ann:RFHD"]
    keep, clean, dups, unl, outs = clean_labels(labels, model_outputs={"LHEE"})
    assert clean == ["RFHD", "LFHD", "RFHD_3", "RFHD_2", "RFHD_4"]
    assert keep == [0, 1, 2, 6, 8]
    assert dups == [("Ann:RFHD", "RFHD_3"), ("Ann:RFHD", "RFHD_4")]
    assert unl == ["*12", ""] and outs == ["Bob:LKneeAngles", "LHEE"]


# --- writer ---------------------------------------------------------------------------------------

def _markers(n_frames: int, n_markers: int = 4, seed: int = 0):
    rng = np.random.default_rng(seed)
    mk = rng.normal(0.0, 800.0, (n_frames, n_markers, 3))
    res = rng.uniform(0.0, 3.0, (n_frames, n_markers))
    return mk, res


def test_write_70000_frames_reads_back_every_frame(tmp_path):
    n = 70_000  # over the 16-bit header limit that ezc3d's own writer truncates at
    mk, res = _markers(n)
    mk[1000:1100, 1] = np.nan
    res[5000:5010, 2] = -1.0
    path = write_c3d(tmp_path / "long.c3d", ["A", "B", "C", "D"], mk, 120.0, res)
    labels, xyz, raw_res = _raw(path)
    assert xyz.shape == (n, 4, 3) and labels == ["A", "B", "C", "D"]
    c = ezc3d.c3d(str(path))
    trial = c["parameters"]["TRIAL"]
    end = trial["ACTUAL_END_FIELD"]["value"]
    assert (int(end[0]) & 0xFFFF) + ((int(end[1]) & 0xFFFF) << 16) == n
    gaps = np.zeros((n, 4), bool)
    gaps[1000:1100, 1] = True
    gaps[5000:5010, 2] = True
    assert np.array_equal(np.isnan(xyz).any(-1) | (raw_res < 0), gaps)
    ok = ~gaps
    assert np.abs(xyz[ok] - mk[ok]).max() < 1e-3  # float32 storage
    assert np.abs(raw_res[ok] - res[ok]).max() <= 0.05 + 1e-6  # 0.1 mm residual steps
    md = read_c3d(path)
    assert md.n_frames == n and np.array_equal(md.gap_mask, gaps)


def test_short_file_round_trip_and_zero_is_not_a_gap(tmp_path):
    mk, res = _markers(50)
    mk[7, 0] = 0.0  # a marker exactly at the origin is valid data, not a gap
    mk[9, 3] = np.nan
    md = read_c3d(write_c3d(tmp_path / "s.c3d", ["Sub:A", "B", "*3", "LHipAngles"], mk, 120.0,
                            res, first_frame=11))
    assert md.labels == ["A", "B"] and md.unlabelled == ["*3"]
    assert md.model_outputs == ["LHipAngles"]
    assert md.first_frame == 11 and not md.gap_mask[7, 0]
    np.testing.assert_allclose(md.markers[7, 0], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(md.markers[:, 1], vicon_to_world(mk[:, 1], "mm", "z"), atol=1e-6)


# --- errors ---------------------------------------------------------------------------------------

def _patch_trial_end(path, value: int) -> None:
    data = bytearray(path.read_bytes())
    at = data.index(b"ACTUAL_END_FIELD") + len("ACTUAL_END_FIELD") + 5  # offset, type, ndims, dim
    struct.pack_into("<HH", data, at, value & 0xFFFF, value >> 16)
    path.write_bytes(bytes(data))


def _patch_long_frames(path, value: float) -> None:
    data = bytearray(path.read_bytes())
    at = data.index(b"LONG_FRAMES") + len("LONG_FRAMES") + 4  # offset, type, ndims (0)
    struct.pack_into("<f", data, at, value)
    path.write_bytes(bytes(data))


def test_truncated_file_is_rejected_naming_the_frame(tmp_path):
    mk, res = _markers(400)  # 4 markers: 64 bytes a frame
    path = write_c3d(tmp_path / "t.c3d", list("ABCD"), mk, 120.0, res)
    data = path.read_bytes()
    data_start = len(data) - (400 * 64 + (-400 * 64) % 512)
    path.write_bytes(data[: data_start + 300 * 64])  # keep 300 of 400 frames
    with pytest.raises(C3DError) as e:
        read_c3d(path)
    assert str(path) in str(e.value)
    assert "truncated" in e.value.message and e.value.where == "frame 301"


def test_header_and_trial_disagreeing_is_rejected(tmp_path):
    mk, res = _markers(300)
    path = write_c3d(tmp_path / "d.c3d", list("ABCD"), mk, 120.0, res)
    _patch_trial_end(path, 250)
    with pytest.raises(C3DError) as e:
        read_c3d(path)
    assert "disagree" in e.value.message and e.value.where == "frame 251"


def test_no_frames_is_rejected(tmp_path):
    mk, res = _markers(1)
    path = write_c3d(tmp_path / "z.c3d", list("ABCD"), mk, 120.0, res)
    data = bytearray(path.read_bytes())
    struct.pack_into("<H", data, 8, 0)  # header last frame 0 < first frame 1
    path.write_bytes(bytes(data))
    _patch_trial_end(path, 0)
    _patch_long_frames(path, 0.0)
    with pytest.raises(C3DError) as e:
        read_c3d(path)
    assert "no frames" in e.value.message and e.value.where == "frame 1"


def test_not_a_c3d_file(tmp_path):
    p = tmp_path / "x.c3d"
    p.write_bytes(b"\0" * 2048)
    with pytest.raises(C3DError, match="not a C3D"):
        read_c3d(p)


# --- ingest ---------------------------------------------------------------------------------------

def test_ingest_c3d_writes_the_contract(tmp_path, samples_dir):
    out = tmp_path / "m.npz"
    summary = ingest_file(samples_dir / SAMPLE, out)
    assert summary["kind"] == "c3d" and summary["markers"] == 35
    with np.load(out, allow_pickle=False) as z:
        assert z["labels"].dtype.kind == "U" and z["markers"].shape == (315, 35, 3)
        assert float(z["rate_hz"]) == 100.0 and np.isnan(z["markers"]).any()
