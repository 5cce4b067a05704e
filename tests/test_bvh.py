"""circle_core.io.bvh: parsing (three engines), FK against independent paths, writer, errors."""

from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from circle_core.errors import BVHError, ConfigError
from circle_core.io import ingest_file
from circle_core.io.bvh import (BVHMotion, format_bvh, make_motion, numba_available, read_bvh,
                                write_bvh)
from circle_core.rotations import np_euler_to_matrix
from circle_core.skeleton import SMPLX_PARENTS, forward_kinematics_np

ENGINES = ["arrow", "python"] + (["numba"] if numba_available() else [])
SAMPLE = "cmu_12_01_walk.bvh"
ORDERS = ["ZXY", "XYZ", "YZX", "ZYX", "XZY", "YXZ"]


def _smpl_motion(n_frames: int = 40, seed: int = 0, six: bool = True, units: str = "mm",
                 up: str = "z") -> BVHMotion:
    """A 22-joint SMPL-order skeleton (breadth-first: not the BVH's depth-first order), mixed
    Euler orders, 6 channels per joint (Shogun) or 6 on the root and 3 elsewhere."""
    rng = np.random.default_rng(seed)
    names = [f"j{j:02d}" for j in range(22)]
    offsets = rng.normal(0, 80.0, (22, 3))
    channels, cols = [], []
    for j in range(22):
        order = ORDERS[j % len(ORDERS)]
        rot = [f"{a}rotation" for a in order]
        pos = ["Xposition", "Yposition", "Zposition"]
        ch = pos + rot if (six or j == 0) else rot
        channels.append(ch)
        block = rng.uniform(-70, 70, (n_frames, len(ch)))
        if len(ch) == 6:
            # Position channels: the offset (Shogun) plus a little per-frame stretch.
            block[:, :3] = offsets[j] + rng.normal(0, 2.0, (n_frames, 3))
        cols.append(block)
    motion = np.concatenate(cols, axis=1)
    ends = [10, 11, 15, 20, 21]
    return make_motion(names, SMPLX_PARENTS, offsets, channels, motion, 120.0, end_sites=ends,
                       end_site_offsets=rng.normal(0, 50, (len(ends), 3)), units=units, up_axis=up)


def _naive_positions(m: BVHMotion) -> np.ndarray:
    """Per-frame, per-joint FK with scipy rotations (intrinsic upper-case orders): (F, J, 3)."""
    out = np.zeros((m.n_frames, m.n_joints, 3))
    starts = np.cumsum([0] + [len(c) for c in m.channels])
    for f in range(m.n_frames):
        glob = [None] * m.n_joints
        for j in range(m.n_joints):
            vals = dict(zip(m.channels[j], m.motion[f, starts[j]:starts[j + 1]]))
            order = "".join(c[0] for c in m.channels[j] if c.endswith("rotation"))
            angles = [vals[f"{a}rotation"] for a in order]
            rot = (Rotation.from_euler(order, angles, degrees=True).as_matrix() if order
                   else np.eye(3))
            t = np.array([vals.get(f"{a}position", m.offsets[j][i]) for i, a in enumerate("XYZ")])
            p = m.parents[j]
            if p < 0:
                glob[j], out[f, j] = rot, t
            else:
                glob[j] = glob[p] @ rot
                out[f, j] = out[f, p] + glob[p] @ t
    return out


def _write_text(tmp_path, text: str, name: str = "clip.bvh"):
    p = tmp_path / name
    p.write_text(text)
    return p


# --- real sample ---------------------------------------------------------------------------------

@pytest.mark.parametrize("engine", ENGINES)
def test_sample_parses_identically_with_every_engine(samples_dir, engine):
    path = samples_dir / SAMPLE
    m = read_bvh(path, units="cm", engine=engine)
    text = path.read_text()
    body = text.split("Frame Time:", 1)[1].split("\n", 1)[1]
    expected = np.loadtxt(body.splitlines())
    assert m.motion.shape == (524, 96) == expected.shape
    assert np.array_equal(m.motion, expected)  # bit-identical to strtod
    assert m.n_joints == 31 and m.rate_hz == 120.0
    assert m.joint_names[:3] == ["Hips", "LHipJoint", "LeftUpLeg"]
    assert len(m.end_sites) == 7


def test_sample_positions_match_pybvh_within_1e6_m(samples_dir):
    pybvh = pytest.importorskip("pybvh")
    path = samples_dir / SAMPLE
    m = read_bvh(path, units="cm", up="y")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = pybvh.read_bvh_file(path, world_up="+y").joint_positions() * 0.01  # cm -> m
    got = m.positions_world()
    assert got.shape == ref.shape == (524, 31, 3)
    assert np.abs(got - ref).max() < 1e-6


def test_sample_units_must_be_given_when_the_skeleton_height_fits_no_unit(samples_dir):
    # cgspeed's CMU conversion is in (inches / 0.45): 24 units tall, human in none of mm/cm/m.
    with pytest.raises(ConfigError) as e:
        read_bvh(samples_dir / SAMPLE)
    assert "cannot infer" in str(e.value) and SAMPLE in str(e.value)


# --- FK against independent paths ----------------------------------------------------------------

@pytest.mark.parametrize("six", [True, False])
def test_fk_matches_naive_scipy_per_frame_fk(six):
    m = _smpl_motion(n_frames=25, six=six)
    fast = m.positions_local()
    naive = _naive_positions(m)
    assert np.abs(fast - naive).max() < 1e-9


def test_fk_matches_shared_skeleton_fk_and_rotations():
    m = _smpl_motion(n_frames=60)
    orders = m.rotation_orders()
    rot = np.empty((m.n_frames, m.n_joints, 3, 3))
    angles = np.deg2rad(m.rotations_deg)
    for j, order in enumerate(orders):
        rot[:, j] = np_euler_to_matrix(angles[:, j], order)
    ref = forward_kinematics_np(rot, m.translations, None, tuple(m.parents)).positions
    assert np.abs(m.positions_local() - ref).max() < 1e-9


def test_end_sites_follow_their_parent():
    m = _smpl_motion(n_frames=10)
    p = m.positions_local(end_sites=True)
    assert p.shape == (10, 22 + 5, 3)
    assert np.array_equal(p[:, :22], m.positions_local())
    # End Site distance to its parent is its OFFSET's length in every frame.
    for e, parent in enumerate(m.end_sites):
        d = np.linalg.norm(p[:, 22 + e] - p[:, parent], axis=1)
        np.testing.assert_allclose(d, np.linalg.norm(m.end_site_offsets[e]), rtol=1e-12)


def test_world_frame_conversion_z_up_mm():
    m = _smpl_motion(n_frames=5, units="mm", up="z")
    local = m.positions_local()
    world = m.positions_world()
    np.testing.assert_allclose(world, np.stack([local[..., 0], local[..., 2], -local[..., 1]],
                                               axis=-1) * 1e-3, rtol=1e-15)


# --- writer ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("engine", ENGINES)
def test_write_trimmed_reads_back_identically(tmp_path, engine):
    m = _smpl_motion(n_frames=50)
    out = write_bvh(tmp_path / "trim.bvh", m, frames=(10, 35))
    back = read_bvh(out, units="mm", up="z", engine=engine)
    assert back.n_frames == 25 and back.rate_hz == 120.0
    # Written depth first: match joints by name.
    index = [back.joint_names.index(n) for n in m.joint_names]
    assert [m.joint_names[m.parents[j]] if m.parents[j] >= 0 else None for j in range(22)] == [
        back.joint_names[back.parents[i]] if back.parents[i] >= 0 else None for i in index]
    np.testing.assert_allclose(back.offsets[index], m.offsets, atol=1e-6)
    assert np.abs(back.positions_local()[:, index] - m.positions_local()[10:35]).max() < 1e-4
    again = read_bvh(write_bvh(tmp_path / "again.bvh", back), units="mm", up="z")
    assert np.abs(again.motion - back.motion).max() <= 1e-6  # a second round trip is exact


def test_sample_round_trip_through_writer(tmp_path, samples_dir):
    m = read_bvh(samples_dir / SAMPLE, units="cm")
    back = read_bvh(write_bvh(tmp_path / "w.bvh", m, frames=slice(100, 200)), units="cm")
    assert back.joint_names == m.joint_names and back.channels == m.channels
    assert np.abs(back.motion - m.motion[100:200]).max() <= 5e-7
    assert np.abs(back.positions_world() - m.positions_world()[100:200]).max() < 1e-6


def test_spaces_tabs_and_crlf_parse_the_same(tmp_path):
    m = _smpl_motion(n_frames=8)
    text = format_bvh(m)
    variant = text.replace("\t", "  ").replace("\n", "\r\n").replace(" ", "   ")
    a = read_bvh(_write_text(tmp_path, text, "a.bvh"), units="mm")
    b = read_bvh(_write_text(tmp_path, variant, "b.bvh"), units="mm")
    assert a.joint_names == b.joint_names and np.array_equal(a.motion, b.motion)


def test_units_and_up_come_from_session_json(tmp_path):
    clip = tmp_path / "raw" / "s1" / "mocap" / "c1.bvh"
    clip.parent.mkdir(parents=True)
    write_bvh(clip, _smpl_motion(n_frames=3))
    (tmp_path / "raw" / "s1" / "session.json").write_text(
        json.dumps({"mocap": {"units": "cm", "up_axis": "z"}}))
    m = read_bvh(clip)
    assert (m.units, m.up_axis) == ("cm", "z") and m.units_source == "units: session, up: session"


def test_units_inferred_from_a_human_height(tmp_path):
    text = """HIERARCHY
ROOT Hips
{
  OFFSET 0 95 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Head
  {
    OFFSET 0 65 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 15 0
    }
  }
  JOINT Foot
  {
    OFFSET 0 -90 0
    CHANNELS 3 Zrotation Xrotation Yrotation
  }
}
MOTION
Frames: 1
Frame Time: 0.0083333
0 95 0 0 0 0 0 0 0 0 0 0
"""
    m = read_bvh(_write_text(tmp_path, text))
    assert m.units == "cm" and m.up_axis == "y"  # 170 units tall
    np.testing.assert_allclose(m.positions_world()[0, 1], [0, 1.6, 0])


# --- errors ---------------------------------------------------------------------------------------

def _small(frames: int = 3, declared: int | None = None) -> str:
    rows = "\n".join(" ".join(f"{v:.2f}" for v in np.arange(12) + f) for f in range(frames))
    return f"""HIERARCHY
ROOT Hips
{{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT Spine
\t{{
\t\tOFFSET 0 10 0
\t\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\t}}
}}
MOTION
Frames: {frames if declared is None else declared}
Frame Time: 0.0083333
{rows}
"""  # the first motion line is line 15


@pytest.mark.parametrize("engine", ENGINES)
def test_truncated_file_names_the_missing_line(tmp_path, engine):
    p = _write_text(tmp_path, _small(frames=3, declared=5))
    with pytest.raises(BVHError) as e:
        read_bvh(p, units="cm", engine=engine)
    assert e.value.where == "line 18" and "truncated" in e.value.message
    assert str(p) in str(e.value)


@pytest.mark.parametrize("engine", ENGINES)
def test_non_numeric_value_names_its_line(tmp_path, engine):
    text = _small(frames=4).splitlines()
    text[15] = text[15].replace("5.00", "5.o0")
    p = _write_text(tmp_path, "\n".join(text) + "\n")
    with pytest.raises(BVHError) as e:
        read_bvh(p, units="cm", engine=engine)
    assert e.value.where == "line 16" and "'5.o0'" in e.value.message


@pytest.mark.parametrize("engine", ENGINES)
def test_wrong_value_count_names_its_line(tmp_path, engine):
    text = _small(frames=4).splitlines()
    text[16] = text[16] + " 1.0"
    p = _write_text(tmp_path, "\n".join(text) + "\n")
    with pytest.raises(BVHError) as e:
        read_bvh(p, units="cm", engine=engine)
    assert e.value.where == "line 17" and "expected 12 values" in e.value.message


@pytest.mark.parametrize("engine", ENGINES)
def test_more_frames_than_declared_is_an_error(tmp_path, engine):
    p = _write_text(tmp_path, _small(frames=4, declared=3))
    with pytest.raises(BVHError) as e:
        read_bvh(p, units="cm", engine=engine)
    assert e.value.where == "line 18"


def test_unknown_channel_names_its_line(tmp_path):
    p = _write_text(tmp_path, _small().replace("Zrotation Xrotation Yrotation\n\t}",
                                               "Zrotation Xrotation Wrotation\n\t}"))
    with pytest.raises(BVHError) as e:
        read_bvh(p, units="cm")
    assert e.value.where == "line 9" and "'Wrotation'" in e.value.message


def test_non_numeric_offset_and_missing_motion(tmp_path):
    p = _write_text(tmp_path, _small().replace("OFFSET 0 10 0", "OFFSET 0 ten 0"), "a.bvh")
    with pytest.raises(BVHError) as e:
        read_bvh(p, units="cm")
    assert e.value.where == "line 8"
    p = _write_text(tmp_path, _small().split("MOTION")[0], "b.bvh")
    with pytest.raises(BVHError, match="no MOTION"):
        read_bvh(p, units="cm")


# --- ingest ---------------------------------------------------------------------------------------

def test_ingest_bvh_writes_the_contract(tmp_path, samples_dir):
    out = tmp_path / "x.npz"
    summary = ingest_file(samples_dir / SAMPLE, out, units="cm")
    assert summary["kind"] == "bvh" and summary["frames"] == 524
    with np.load(out, allow_pickle=False) as z:
        assert z["joint_names"].dtype.kind == "U" and z["joint_names"][0] == "Hips"
        assert z["positions"].shape == (524, 31, 3) and z["parents"].shape == (31,)
        assert float(z["rate_hz"]) == 120.0
