"""circle_core.rotations against scipy, round trips, q vs -q, 6D, Euler orders, slerp, gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation, Slerp

from circle_core import rotations as rot
from circle_core.errors import ConfigError

DTYPES = [torch.float32, torch.float64]
TOL = {torch.float32: 2e-5, torch.float64: 1e-10}  # float32 noise on unit-scale entries
TAIT_BRYAN = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]
PROPER_EULER = ["XYX", "XZX", "YXY", "YZY", "ZXZ", "ZYZ"]


def _random(n: int, seed: int = 0) -> Rotation:
    return Rotation.random(n, random_state=seed)


def _t(x: np.ndarray, dtype: torch.dtype) -> torch.Tensor:
    return torch.as_tensor(x, dtype=dtype)


def _same_quat(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """Equal up to the q / -q ambiguity, per quaternion."""
    d = np.minimum(np.abs(a - b).max(axis=-1), np.abs(a + b).max(axis=-1))
    return bool(np.all(d < tol))


def _angle_between(qa: np.ndarray, qb: np.ndarray) -> np.ndarray:
    return (Rotation.from_quat(qa).inv() * Rotation.from_quat(qb)).magnitude()


# --- against scipy ------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES)
def test_axis_angle_matrix_against_scipy(dtype):
    r = _random(200)
    rotvec = r.as_rotvec()  # angles in [0, pi]
    got = rot.axis_angle_to_matrix(_t(rotvec, dtype))
    assert got.dtype == dtype
    np.testing.assert_allclose(got.numpy(), r.as_matrix(), atol=TOL[dtype])
    back = rot.matrix_to_axis_angle(_t(r.as_matrix(), dtype))
    np.testing.assert_allclose(back.numpy(), rotvec, atol=20 * TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
def test_quaternion_matrix_against_scipy(dtype):
    r = _random(200, seed=1)
    quat = r.as_quat()  # scipy is xyzw
    got = rot.quat_xyzw_to_matrix(_t(quat, dtype))
    np.testing.assert_allclose(got.numpy(), r.as_matrix(), atol=TOL[dtype])
    back = rot.matrix_to_quat_xyzw(_t(r.as_matrix(), dtype)).numpy()
    assert _same_quat(back, quat, 10 * TOL[dtype])
    assert np.all(back[:, 3] >= 0)
    np.testing.assert_allclose(np.linalg.norm(back, axis=-1), 1.0, atol=TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
def test_axis_angle_quaternion_against_scipy(dtype):
    r = _random(200, seed=2)
    q = rot.axis_angle_to_quat_xyzw(_t(r.as_rotvec(), dtype)).numpy()
    assert _same_quat(q, r.as_quat(), TOL[dtype])
    aa = rot.quat_xyzw_to_axis_angle(_t(r.as_quat(), dtype)).numpy()
    np.testing.assert_allclose(aa, r.as_rotvec(), atol=20 * TOL[dtype])


@pytest.mark.parametrize("dtype", DTYPES)
def test_round_trips(dtype):
    r = _random(300, seed=3)
    mats = _t(r.as_matrix(), dtype)
    tol = 20 * TOL[dtype]
    np.testing.assert_allclose(rot.quat_xyzw_to_matrix(rot.matrix_to_quat_xyzw(mats)), mats, atol=tol)
    np.testing.assert_allclose(rot.axis_angle_to_matrix(rot.matrix_to_axis_angle(mats)), mats, atol=tol)
    np.testing.assert_allclose(rot.sixd_to_matrix(rot.matrix_to_sixd(mats)), mats, atol=tol)
    q = _t(r.as_quat(), dtype)
    q_back = rot.axis_angle_to_quat_xyzw(rot.quat_xyzw_to_axis_angle(q))
    assert _same_quat(q_back.numpy(), q.numpy(), tol)


def test_small_and_zero_angles_are_finite_and_exact():
    aa = torch.tensor([[0.0, 0.0, 0.0], [1e-9, 0.0, 0.0], [0.0, 1e-5, 0.0]], dtype=torch.float64)
    mats = rot.axis_angle_to_matrix(aa)
    np.testing.assert_allclose(mats.numpy(), Rotation.from_rotvec(aa.numpy()).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(rot.matrix_to_axis_angle(mats).numpy(), aa.numpy(), atol=1e-12)


def test_angle_near_pi_round_trips():
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    aa = torch.as_tensor(axis * (np.pi - 1e-7), dtype=torch.float64)
    back = rot.matrix_to_axis_angle(rot.axis_angle_to_matrix(aa))
    np.testing.assert_allclose(back.numpy(), aa.numpy(), atol=1e-6)


# --- q vs -q, normalisation, batch shapes --------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES)
def test_q_and_minus_q_are_the_same_rotation(dtype):
    q = _t(_random(100, seed=4).as_quat(), dtype)
    np.testing.assert_allclose(rot.quat_xyzw_to_matrix(-q), rot.quat_xyzw_to_matrix(q), atol=TOL[dtype])
    np.testing.assert_allclose(rot.quat_xyzw_to_axis_angle(-q), rot.quat_xyzw_to_axis_angle(q),
                               atol=20 * TOL[dtype])
    # non-unit input (headset float noise, or a scaled quaternion) is normalised first
    np.testing.assert_allclose(rot.quat_xyzw_to_matrix(3.0 * q), rot.quat_xyzw_to_matrix(q), atol=TOL[dtype])
    np.testing.assert_allclose(torch.linalg.norm(rot.quat_normalize(2.5 * q), dim=-1), 1.0, atol=TOL[dtype])


def test_any_batch_shape_is_kept():
    r = _random(24, seed=5)
    mats = torch.as_tensor(r.as_matrix()).reshape(2, 3, 4, 3, 3)
    assert rot.matrix_to_quat_xyzw(mats).shape == (2, 3, 4, 4)
    assert rot.matrix_to_axis_angle(mats).shape == (2, 3, 4, 3)
    assert rot.matrix_to_sixd(mats).shape == (2, 3, 4, 6)
    assert rot.sixd_to_matrix(rot.matrix_to_sixd(mats)).shape == (2, 3, 4, 3, 3)
    single = rot.axis_angle_to_matrix(torch.tensor([0.0, 0.0, np.pi / 2], dtype=torch.float64))
    assert single.shape == (3, 3)
    np.testing.assert_allclose(single.numpy() @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)


def test_wrong_trailing_shape_names_expected_and_received():
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\).*\(4, 3\)"):
        rot.matrix_to_quat_xyzw(torch.zeros(4, 3))
    with pytest.raises(ValueError, match="xyzw"):
        rot.quat_xyzw_to_matrix(torch.zeros(5, 3))
    with pytest.raises(ValueError):
        rot.sixd_to_matrix(torch.zeros(6, 5))


# --- 6D -------------------------------------------------------------------------------------------

def test_sixd_layout_is_the_first_two_columns():
    mats = torch.as_tensor(_random(10, seed=6).as_matrix())
    sixd = rot.matrix_to_sixd(mats)
    np.testing.assert_array_equal(sixd[:, :3].numpy(), mats[:, :, 0].numpy())
    np.testing.assert_array_equal(sixd[:, 3:].numpy(), mats[:, :, 1].numpy())


@pytest.mark.parametrize("dtype", DTYPES)
def test_sixd_gram_schmidt_gives_rotations(dtype):
    gen = torch.Generator().manual_seed(0)
    raw = torch.randn(500, 6, generator=gen, dtype=dtype) * 3.0  # unnormalised network outputs
    mats = rot.sixd_to_matrix(raw)
    eye = torch.eye(3, dtype=dtype).expand(500, 3, 3)
    np.testing.assert_allclose(mats.transpose(-1, -2) @ mats, eye, atol=10 * TOL[dtype])
    np.testing.assert_allclose(torch.linalg.det(mats), 1.0, atol=10 * TOL[dtype])
    # column 0 keeps the direction of the first 3-vector; column 1 stays in the plane of both
    c0 = raw[:, :3] / raw[:, :3].norm(dim=-1, keepdim=True)
    np.testing.assert_allclose(mats[..., 0], c0, atol=10 * TOL[dtype])
    assert torch.all((mats[..., 1] * raw[:, 3:]).sum(-1) > 0)
    # scale invariant, and a projection: the 6D of the result maps to the same matrix
    np.testing.assert_allclose(rot.sixd_to_matrix(raw * 7.0), mats, atol=10 * TOL[dtype])
    np.testing.assert_allclose(rot.sixd_to_matrix(rot.matrix_to_sixd(mats)), mats, atol=10 * TOL[dtype])


def test_sixd_is_continuous_where_axis_angle_jumps():
    # One turn about a fixed axis: the rotation moves smoothly, so should its representation.
    angles = np.linspace(0.0, 2 * np.pi, 721)
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    mats = torch.as_tensor(Rotation.from_rotvec(angles[:, None] * axis).as_matrix())
    step = angles[1] - angles[0]
    sixd_jump = (rot.matrix_to_sixd(mats).diff(dim=0)).norm(dim=-1).max().item()
    aa_jump = (rot.matrix_to_axis_angle(mats).diff(dim=0)).norm(dim=-1).max().item()
    assert sixd_jump < 2.5 * step          # Lipschitz: |d 6D| <= sqrt(2) * 2 * |d angle|
    assert aa_jump > 3.0                   # axis-angle flips from +pi*axis to -pi*axis


def test_sixd_to_matrix_gradcheck_float64():
    gen = torch.Generator().manual_seed(1)
    raw = torch.randn(4, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rot.sixd_to_matrix, (raw,))


def test_axis_angle_and_euler_gradcheck_float64():
    gen = torch.Generator().manual_seed(2)
    aa = torch.randn(3, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rot.axis_angle_to_matrix, (aa,))
    ang = torch.randn(3, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a: rot.euler_to_matrix(a, "ZXY"), (ang,))


# --- Euler ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("order", TAIT_BRYAN + PROPER_EULER)
@pytest.mark.parametrize("intrinsic", [True, False])
@pytest.mark.parametrize("dtype", DTYPES)
def test_euler_all_orders_against_scipy(order, intrinsic, dtype):
    angles = np.random.default_rng(7).uniform(-np.pi, np.pi, (64, 3))
    want = Rotation.from_euler(order.upper() if intrinsic else order.lower(), angles).as_matrix()
    got = rot.euler_to_matrix(_t(angles, dtype), order, intrinsic=intrinsic)
    assert got.dtype == dtype and got.shape == (64, 3, 3)
    np.testing.assert_allclose(got.numpy(), want, atol=TOL[dtype])
    # the case of the order string does not matter, `intrinsic` decides
    got_lower = rot.euler_to_matrix(_t(angles, dtype), order.lower(), intrinsic=intrinsic)
    np.testing.assert_array_equal(got_lower.numpy(), got.numpy())
    np_dtype = np.float32 if dtype == torch.float32 else np.float64
    got_np = rot.np_euler_to_matrix(angles.astype(np_dtype), order, intrinsic=intrinsic)
    assert isinstance(got_np, np.ndarray) and got_np.dtype == np_dtype
    np.testing.assert_allclose(got_np, want, atol=TOL[dtype])


def test_euler_intrinsic_is_bvh_channel_order():
    # BVH "Zrotation Xrotation Yrotation" means R = Rz(a) @ Rx(b) @ Ry(c).
    a, b, c = 0.3, -1.1, 2.0
    want = (Rotation.from_rotvec([0, 0, a]) * Rotation.from_rotvec([b, 0, 0])
            * Rotation.from_rotvec([0, c, 0])).as_matrix()
    np.testing.assert_allclose(rot.np_euler_to_matrix(np.array([a, b, c]), "ZXY"), want, atol=1e-12)
    # and extrinsic with the same letters is the reverse composition
    want_ext = (Rotation.from_rotvec([0, c, 0]) * Rotation.from_rotvec([b, 0, 0])
                * Rotation.from_rotvec([0, 0, a])).as_matrix()
    np.testing.assert_allclose(rot.np_euler_to_matrix(np.array([a, b, c]), "ZXY", intrinsic=False),
                               want_ext, atol=1e-12)


def test_euler_batch_shapes_and_other_axis_counts():
    angles = np.random.default_rng(8).uniform(-3, 3, (5, 22, 3))
    assert rot.np_euler_to_matrix(angles, "YXZ").shape == (5, 22, 3, 3)
    one = rot.np_euler_to_matrix(np.array([[0.7]]), "Y")
    np.testing.assert_allclose(one[0], Rotation.from_euler("Y", 0.7).as_matrix(), atol=1e-12)


def test_euler_bad_order_raises_config_error():
    with pytest.raises(ConfigError, match="'XQZ'"):
        rot.euler_to_matrix(torch.zeros(3), "XQZ")
    with pytest.raises(ConfigError, match="3 per rotation"):
        rot.euler_to_matrix(torch.zeros(4, 3), "XY")


# --- slerp ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", DTYPES)
def test_slerp_end_points_and_midpoint(dtype):
    q0 = _random(50, seed=9).as_quat()
    q1 = _random(50, seed=10).as_quat()
    tq0, tq1 = _t(q0, dtype), _t(q1, dtype)
    tol = 50 * TOL[dtype]
    assert _same_quat(rot.quat_slerp(tq0, tq1, 0.0).numpy(), q0, tol)
    assert _same_quat(rot.quat_slerp(tq0, tq1, 1.0).numpy(), q1, tol)
    mid = rot.quat_slerp(tq0, tq1, 0.5).numpy().astype(np.float64)
    full = _angle_between(q0, q1)
    np.testing.assert_allclose(_angle_between(q0, mid), full / 2, atol=tol)
    np.testing.assert_allclose(_angle_between(mid, q1), full / 2, atol=tol)
    # a quarter of the way along is a quarter of the (shortest) angle
    quarter = rot.quat_slerp(tq0, tq1, 0.25).numpy().astype(np.float64)
    np.testing.assert_allclose(_angle_between(q0, quarter), full / 4, atol=tol)


def test_slerp_takes_the_shortest_path_whatever_the_sign():
    q0 = _random(40, seed=11).as_quat()
    q1 = _random(40, seed=12).as_quat()
    t = np.linspace(0.0, 1.0, 40)
    a = rot.np_quat_slerp(q0, q1, t)
    b = rot.np_quat_slerp(q0, -q1, t)
    assert _same_quat(a, b, 1e-10)
    # same as scipy's Slerp (which works on rotations, so is sign-blind) pair by pair
    for i in range(0, 40, 7):
        want = Slerp([0.0, 1.0], Rotation.from_quat([q0[i], q1[i]]))([t[i]]).as_quat()[0]
        assert _same_quat(a[i], want, 1e-10)


def test_slerp_broadcasts_t_elementwise():
    q0 = torch.as_tensor(_random(3, seed=13).as_quat())[None]   # (1, 3, 4)
    q1 = torch.as_tensor(_random(3, seed=14).as_quat())[None]
    t = torch.linspace(0.0, 1.0, 5, dtype=torch.float64)[:, None]  # (5, 1)
    out = rot.quat_slerp(q0, q1, t)
    assert out.shape == (5, 3, 4)
    for k in range(5):
        np.testing.assert_allclose(out[k], rot.quat_slerp(q0[0], q1[0], float(t[k, 0])), atol=1e-12)


def test_slerp_of_identical_quaternions_is_finite_with_finite_gradient():
    q = torch.as_tensor(_random(4, seed=15).as_quat(), dtype=torch.float64)
    t = torch.full((4,), 0.3, dtype=torch.float64, requires_grad=True)
    q0 = q.clone().requires_grad_(True)
    out = rot.quat_slerp(q0, q, t)
    np.testing.assert_allclose(out.detach().numpy(), q.numpy(), atol=1e-12)
    out.sum().backward()
    assert torch.isfinite(q0.grad).all() and torch.isfinite(t.grad).all()


def test_slerp_gradcheck_float64():
    q0 = torch.as_tensor(_random(3, seed=16).as_quat()).requires_grad_(True)
    q1 = torch.as_tensor(_random(3, seed=17).as_quat()).requires_grad_(True)
    t = torch.tensor([0.1, 0.5, 0.9], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rot.quat_slerp, (q0, q1, t))


def test_np_quat_interp_matches_scipy_slerp_series():
    t_keys = np.cumsum(np.random.default_rng(18).uniform(8.0, 14.0, 30))  # headset-like, ms
    keys = _random(30, seed=19).as_quat()
    keys[::3] *= -1  # sign flips in the log must not matter
    t_query = np.linspace(t_keys[0], t_keys[-1], 200)
    got = rot.np_quat_interp(t_query, t_keys, keys)
    want = Slerp(t_keys, Rotation.from_quat(keys))(t_query).as_quat()
    assert got.shape == (200, 4)
    assert _same_quat(got, want, 1e-9)
    # outside the keys: held at the end keys
    ends = rot.np_quat_interp(np.array([t_keys[0] - 50.0, t_keys[-1] + 50.0]), t_keys, keys)
    assert _same_quat(ends, keys[[0, -1]], 1e-12)
    with pytest.raises(ValueError, match="increasing"):
        rot.np_quat_interp(t_query, t_keys[::-1], keys)


# --- numpy mirrors --------------------------------------------------------------------------------

def test_numpy_mirrors_match_torch_and_keep_dtype():
    r = _random(20, seed=20)
    for dtype in (np.float32, np.float64):
        q = r.as_quat().astype(dtype)
        m = rot.np_quat_xyzw_to_matrix(q)
        assert isinstance(m, np.ndarray) and m.dtype == dtype
        np.testing.assert_allclose(m, r.as_matrix(), atol=2e-6)
        assert _same_quat(rot.np_matrix_to_quat_xyzw(m), r.as_quat(), 2e-6)
        np.testing.assert_allclose(rot.np_axis_angle_to_matrix(r.as_rotvec().astype(dtype)),
                                   r.as_matrix(), atol=2e-6)
        np.testing.assert_allclose(rot.np_matrix_to_axis_angle(m), r.as_rotvec(), atol=2e-5)
    read_only = r.as_quat()
    read_only.flags.writeable = False
    np.testing.assert_allclose(rot.np_quat_xyzw_to_matrix(read_only), r.as_matrix(), atol=1e-12)
    ints = rot.np_euler_to_matrix(np.array([0, 0, 0]), "XYZ")
    assert ints.dtype == np.float64
    np.testing.assert_array_equal(ints, np.eye(3))
