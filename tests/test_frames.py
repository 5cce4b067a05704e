"""circle_core.frames: Vicon (Z up, mm) <-> world (metres, Y up, -Z forward)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from circle_core import frames
from circle_core.errors import ConfigError

UNITS = ["mm", "cm", "m"]
UPS = ["z", "y"]


def _points(n: int = 50, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-3000.0, 3000.0, (n, 3))


def test_known_point_mm_z_up():
    # 1 m right, 2 m forward (Vicon +Y), 3 m up -> world (1, 3, -2): up is +Y, forward is -Z.
    got = frames.vicon_to_world(np.array([1000.0, 2000.0, 3000.0]))
    np.testing.assert_allclose(got, [1.0, 3.0, -2.0], rtol=1e-15)


def test_z_up_change_of_basis_is_a_proper_rotation():
    frame = frames.vicon_frame("mm", "z")
    c = frame.rotation
    np.testing.assert_allclose(c @ c.T, np.eye(3), atol=0)
    assert np.linalg.det(c) == pytest.approx(1.0)
    np.testing.assert_array_equal(c @ [0, 0, 1], [0, 1, 0])    # Vicon up -> world up
    np.testing.assert_array_equal(c @ [0, 1, 0], [0, 0, -1])   # Vicon forward -> world forward (-Z)
    np.testing.assert_array_equal(c @ [1, 0, 0], [1, 0, 0])
    np.testing.assert_allclose(c, Rotation.from_euler("x", -90, degrees=True).as_matrix(), atol=1e-15)
    # and the point conversion is exactly scale * C
    p = _points()
    np.testing.assert_allclose(frames.vicon_to_world(p), 1e-3 * p @ c.T, rtol=1e-15, atol=1e-15)


@pytest.mark.parametrize("units", UNITS)
@pytest.mark.parametrize("up", UPS)
def test_points_round_trip(units, up):
    p = _points(seed=1)
    world = frames.vicon_to_world(p, units=units, up=up)
    np.testing.assert_allclose(frames.world_to_vicon(world, units=units, up=up), p, rtol=1e-14)
    # lengths scale by the unit, nothing else: a rotation preserves distances
    d_in = np.linalg.norm(p[1:] - p[:-1], axis=-1) * frames.UNIT_SCALE[units]
    np.testing.assert_allclose(np.linalg.norm(world[1:] - world[:-1], axis=-1), d_in, rtol=1e-12)


def test_y_up_only_scales():
    p = _points(seed=2)
    np.testing.assert_allclose(frames.vicon_to_world(p, units="cm", up="y"), p * 1e-2, rtol=1e-15)
    r = Rotation.random(5, random_state=0).as_matrix()
    np.testing.assert_array_equal(frames.vicon_rotation_to_world(r, up="y"), r)


def test_unit_scale_table():
    assert frames.UNIT_SCALE == {"mm": 1e-3, "cm": 1e-2, "m": 1.0}


@pytest.mark.parametrize("up", UPS)
def test_rotations_follow_the_points(up):
    # Rotating a point then converting == converting both and rotating in the world.
    r = Rotation.random(20, random_state=3).as_matrix()
    p = _points(20, seed=3)
    lhs = frames.vicon_to_world(np.einsum("nij,nj->ni", r, p), units="mm", up=up)
    r_world = frames.vicon_rotation_to_world(r, up=up)
    rhs = np.einsum("nij,nj->ni", r_world, frames.vicon_to_world(p, units="mm", up=up))
    np.testing.assert_allclose(lhs, rhs, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(r_world), 1.0, atol=1e-12)
    np.testing.assert_allclose(frames.world_rotation_to_vicon(r_world, up=up), r, atol=1e-15)


@pytest.mark.parametrize("up", UPS)
def test_quaternions_follow_the_rotations(up):
    rot = Rotation.random(20, random_state=4)
    q_world = frames.vicon_quat_to_world(rot.as_quat(), up=up)
    want = frames.vicon_rotation_to_world(rot.as_matrix(), up=up)
    np.testing.assert_allclose(Rotation.from_quat(q_world).as_matrix(), want, atol=1e-12)
    np.testing.assert_allclose(frames.world_quat_to_vicon(q_world, up=up), rot.as_quat(), atol=1e-15)


def test_a_head_facing_vicon_forward_faces_world_forward():
    # Yaw of 90 deg about Vicon up (Z) turns +Y forward to -X; in the world that is yaw about +Y.
    q_vicon = Rotation.from_euler("z", 90, degrees=True).as_quat()
    q_world = frames.vicon_quat_to_world(q_vicon)
    forward_world = Rotation.from_quat(q_world).apply([0.0, 0.0, -1.0])
    np.testing.assert_allclose(forward_world, [-1.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(Rotation.from_quat(q_world).as_rotvec(), [0, np.pi / 2, 0], atol=1e-12)


def test_gaps_stay_nan_per_coordinate():
    p = np.array([[np.nan, np.nan, np.nan], [1000.0, np.nan, 500.0], [1.0, 2.0, 3.0]])
    world = frames.vicon_to_world(p)
    assert np.isnan(world[0]).all()
    # only the coordinate that was missing is missing (Vicon y -> world z)
    np.testing.assert_array_equal(np.isnan(world[1]), [False, False, True])
    np.testing.assert_allclose(world[1, :2], [1.0, 0.5])
    assert np.isfinite(world[2]).all()


def test_torch_inputs_stay_torch():
    p = torch.tensor(_points(10, seed=5), dtype=torch.float32)
    world = frames.vicon_to_world(p)
    assert isinstance(world, torch.Tensor) and world.dtype == torch.float32
    np.testing.assert_allclose(world.numpy(), frames.vicon_to_world(p.numpy().astype(np.float64)),
                               rtol=1e-6)
    r = torch.as_tensor(Rotation.random(3, random_state=6).as_matrix())
    r_world = frames.vicon_rotation_to_world(r)
    assert isinstance(r_world, torch.Tensor) and r_world.dtype == torch.float64
    q = torch.as_tensor(Rotation.random(3, random_state=7).as_quat())
    assert isinstance(frames.vicon_quat_to_world(q), torch.Tensor)


def test_non_float_input_becomes_float64_and_batch_shape_is_kept():
    world = frames.vicon_to_world(np.array([[[1000, 0, 0]] * 4] * 2))  # ints, (2, 4, 3)
    assert world.dtype == np.float64 and world.shape == (2, 4, 3)
    assert frames.vicon_to_world(np.zeros((3, 3), np.float32)).dtype == np.float32
    r32 = Rotation.random(2, random_state=8).as_matrix().astype(np.float32)
    assert frames.vicon_rotation_to_world(r32).dtype == np.float32


def test_unknown_units_or_up_raise_config_error():
    with pytest.raises(ConfigError, match="'inch'"):
        frames.vicon_to_world(np.zeros(3), units="inch")
    with pytest.raises(ConfigError, match="'x'"):
        frames.vicon_to_world(np.zeros(3), up="x")
    with pytest.raises(ConfigError, match="'w'"):
        frames.vicon_quat_to_world(np.array([0.0, 0.0, 0.0, 1.0]), up="w")
    with pytest.raises(ConfigError) as err:
        frames.vicon_frame("km", "z", path="raw/s1/session.json")
    assert "session.json" in str(err.value) and err.value.where == "mocap.units"
    assert frames.vicon_frame("mm", "Z").up == "z"  # case of the axis letter is ignored


def test_wrong_shape_raises_value_error():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\).*\(4, 2\)"):
        frames.vicon_to_world(np.zeros((4, 2)))
    with pytest.raises(ValueError):
        frames.vicon_rotation_to_world(np.zeros((4, 3)))
