"""circle_core.skeleton: the SMPL-X tree, its checks, and forward kinematics (torch and numpy)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from circle_core import skeleton as sk
from circle_core.errors import ConfigError

EXPECTED_NAMES = [
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck", "left_collar",
    "right_collar", "head", "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist",
]
EXPECTED_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19]
J = 22


def _rest_joints(seed: int = 0) -> np.ndarray:
    """A plausible rest skeleton: children a few tens of cm from their parents."""
    rng = np.random.default_rng(seed)
    rest = np.zeros((J, 3))
    rest[0] = [0.0, 0.95, 0.0]
    for j in range(1, J):
        rest[j] = rest[EXPECTED_PARENTS[j]] + rng.normal(scale=0.15, size=3)
    return rest


def _random_pose(frames: int, seed: int = 1, n_joints: int = J):
    rng = np.random.default_rng(seed)
    local = Rotation.random(frames * n_joints, random_state=seed).as_matrix()
    return local.reshape(frames, n_joints, 3, 3), rng.normal(size=(frames, 3))


def _naive_fk(local: np.ndarray, offsets: np.ndarray, trans: np.ndarray, parents) -> np.ndarray:
    """Reference: one frame at a time, recursive 4x4 homogeneous transforms per joint."""
    frames = local.shape[0]
    out = np.zeros((frames, len(parents), 3))
    for f in range(frames):
        offs = offsets if offsets.ndim == 2 else offsets[f]

        def world(j: int) -> np.ndarray:
            m = np.eye(4)
            m[:3, :3] = local[f, j]
            m[:3, 3] = offs[j] + (trans[f] if parents[j] < 0 else 0.0)
            return m if parents[j] < 0 else world(parents[j]) @ m

        for j in range(len(parents)):
            out[f, j] = world(j)[:3, 3]
    return out


# --- the tree ----------------------------------------------------------------------------------

def test_smplx_names_and_parents():
    assert list(sk.SMPLX_JOINT_NAMES) == EXPECTED_NAMES
    assert list(sk.SMPLX_PARENTS) == EXPECTED_PARENTS
    assert sk.NUM_BODY_JOINTS == 22 and isinstance(sk.SMPLX_PARENTS, tuple)
    assert sk.topological_check(sk.SMPLX_PARENTS) == tuple(EXPECTED_PARENTS)
    names = sk.SMPLX_JOINT_NAMES
    # left/right pairs hang off mirrored parents
    for j, name in enumerate(names):
        if name.startswith("left_"):
            mirror = names.index("right_" + name[5:])
            pj, pm = EXPECTED_PARENTS[j], EXPECTED_PARENTS[mirror]
            assert pj == pm or names[pj].replace("left_", "") == names[pm].replace("right_", "")


def test_children_and_leaves():
    kids = sk.children(sk.SMPLX_PARENTS)
    assert kids[0] == (1, 2, 3)
    assert kids[9] == (12, 13, 14)
    assert kids[12] == (15,)
    leaves = [sk.SMPLX_JOINT_NAMES[j] for j, k in enumerate(kids) if not k]
    assert sorted(leaves) == sorted(["left_foot", "right_foot", "head", "left_wrist", "right_wrist"])
    assert sum(len(k) for k in kids) == J - 1  # every joint but the root is someone's child


@pytest.mark.parametrize("bad, where", [
    ([0, 0, 1], "parents[0]"),          # root must have parent -1
    ([-1, 2, 0], "parents[1]"),         # parent after child
    ([-1, 0, -1], "parents[2]"),        # a second root
    ([-1, 1], "parents[1]"),            # own parent
    ([-1, 0, 7], "parents[2]"),         # out of range
])
def test_topological_check_rejects_bad_trees(bad, where):
    with pytest.raises(ConfigError) as err:
        sk.topological_check(bad)
    assert err.value.where == where


def test_topological_check_rejects_non_integer_and_empty():
    with pytest.raises(ConfigError, match="integers"):
        sk.topological_check([-1, 0.5])
    with pytest.raises(ConfigError, match="non-empty"):
        sk.topological_check([])
    assert sk.topological_check(np.array([-1, 0, 1], dtype=np.int64)) == (-1, 0, 1)


# --- offsets and FK ------------------------------------------------------------------------------

def test_offsets_from_rest_joints_and_identity_pose_reproduces_rest():
    rest = _rest_joints()
    offsets = sk.offsets_from_rest_joints(rest)
    np.testing.assert_array_equal(offsets[0], rest[0])
    np.testing.assert_allclose(offsets[4], rest[4] - rest[1])
    eye = np.broadcast_to(np.eye(3), (3, J, 3, 3))
    trans = np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0], [-0.5, 0.0, 0.2]])
    res = sk.forward_kinematics_np(eye, offsets, trans)
    np.testing.assert_allclose(res.positions, rest[None] + trans[:, None], atol=1e-12)
    np.testing.assert_allclose(res.global_rotmats, eye, atol=0)
    # torch gives the same offsets, differentiably
    rest_t = torch.tensor(rest, requires_grad=True)
    off_t = sk.offsets_from_rest_joints(rest_t)
    np.testing.assert_allclose(off_t.detach().numpy(), offsets, atol=0)
    off_t.sum().backward()
    assert torch.isfinite(rest_t.grad).all()


def test_two_joint_chain_by_hand():
    parents = (-1, 0)
    local = np.stack([Rotation.from_euler("z", 90, degrees=True).as_matrix(), np.eye(3)])[None]
    offsets = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    res = sk.forward_kinematics_np(local, offsets, np.array([[10.0, 0.0, 0.0]]), parents=parents)
    # root at translation + its rest position; child's x offset turned to +y by the root's yaw
    np.testing.assert_allclose(res.positions[0], [[10.0, 1.0, 0.0], [10.0, 2.0, 0.0]], atol=1e-12)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("per_frame_offsets", [False, True])
def test_fk_numpy_and_torch_against_naive_loop(dtype, per_frame_offsets):
    frames = 12
    local, trans = _random_pose(frames, seed=2)
    offsets = sk.offsets_from_rest_joints(_rest_joints(seed=3))
    if per_frame_offsets:  # Shogun BVHs can put position channels on every joint
        offsets = offsets + np.random.default_rng(4).normal(scale=0.01, size=(frames, J, 3))
    want = _naive_fk(local, offsets, trans, EXPECTED_PARENTS)
    tol = 1e-5 if dtype == np.float32 else 1e-12
    res = sk.forward_kinematics_np(local.astype(dtype), offsets.astype(dtype), trans.astype(dtype))
    assert res.positions.dtype == dtype and res.positions.shape == (frames, J, 3)
    assert res.global_rotmats.shape == (frames, J, 3, 3) and res.positions.flags.c_contiguous
    np.testing.assert_allclose(res.positions, want, atol=tol)
    tdt = torch.float32 if dtype == np.float32 else torch.float64
    res_t = sk.forward_kinematics(torch.as_tensor(local, dtype=tdt), torch.as_tensor(offsets, dtype=tdt),
                                  torch.as_tensor(trans, dtype=tdt))
    assert res_t.positions.dtype == tdt
    np.testing.assert_allclose(res_t.positions.numpy(), want, atol=tol)
    np.testing.assert_allclose(res_t.global_rotmats.numpy(), res.global_rotmats, atol=tol)
    # global rotations are products down the chain: right wrist = R0 R2 ... R21 (by hand)
    chain = [0, 3, 6, 9, 14, 17, 19, 21]
    g = np.eye(3)
    for j in chain:
        g = g @ local[0, j]
    np.testing.assert_allclose(res.global_rotmats[0, 21], g, atol=tol)


def test_fk_on_another_tree_and_batch_shapes():
    parents = (-1, 0, 1, 1, 3, 0, 5)  # a small BVH-like tree with a branch
    local, trans = _random_pose(6, seed=5, n_joints=7)
    offsets = np.random.default_rng(6).normal(size=(7, 3))
    want = _naive_fk(local, offsets, trans, parents)
    got = sk.forward_kinematics_np(local.reshape(2, 3, 7, 3, 3), offsets, trans.reshape(2, 3, 3),
                                   parents=parents)
    assert got.positions.shape == (2, 3, 7, 3)
    np.testing.assert_allclose(got.positions.reshape(6, 7, 3), want, atol=1e-12)
    # torch: offsets (B, 1, J, 3) per body broadcast over frames; no translation
    offs_b = torch.as_tensor(np.stack([offsets, 2 * offsets]))[:, None]  # (2, 1, 7, 3)
    res = sk.forward_kinematics(torch.as_tensor(local.reshape(2, 3, 7, 3, 3)), offs_b, parents=parents)
    assert res.positions.shape == (2, 3, 7, 3) and res.global_rotmats.shape == (2, 3, 7, 3, 3)
    want_b1 = _naive_fk(local[3:], 2 * offsets, np.zeros((3, 3)), parents)
    np.testing.assert_allclose(res.positions[1].numpy(), want_b1, atol=1e-12)


def test_rotating_the_root_rotates_the_whole_body_about_it():
    local, trans = _random_pose(4, seed=7)
    offsets = sk.offsets_from_rest_joints(_rest_joints(seed=8))
    base = sk.forward_kinematics_np(local, offsets, trans)
    q = Rotation.random(random_state=9).as_matrix()
    turned = local.copy()
    turned[:, 0] = q @ local[:, 0]
    res = sk.forward_kinematics_np(turned, offsets, trans)
    root = base.positions[:, :1]
    np.testing.assert_allclose(res.positions, root + (base.positions - root) @ q.T, atol=1e-12)
    # bone lengths are kept by any pose
    bones = np.linalg.norm(res.positions[:, 1:] - res.positions[:, EXPECTED_PARENTS[1:]], axis=-1)
    np.testing.assert_allclose(bones, np.broadcast_to(np.linalg.norm(offsets[1:], axis=-1), bones.shape),
                               atol=1e-12)


def test_fk_gradcheck_float64():
    gen = torch.Generator().manual_seed(0)
    # rotations from axis-angle so the check runs over a valid pose manifold
    from circle_core.rotations import axis_angle_to_matrix

    aa = torch.randn(1, J, 3, generator=gen, dtype=torch.float64, requires_grad=True)
    offsets = torch.as_tensor(sk.offsets_from_rest_joints(_rest_joints(seed=10))).requires_grad_(True)
    trans = torch.randn(1, 3, generator=gen, dtype=torch.float64, requires_grad=True)

    def fk(a, o, t):
        res = sk.forward_kinematics(axis_angle_to_matrix(a), o, t)
        return res.positions, res.global_rotmats[..., [7, 15, 21], :, :]  # leaves: fewer backward passes

    assert torch.autograd.gradcheck(fk, (aa, offsets, trans))


def test_fk_shape_errors_name_expected_and_received():
    local = np.broadcast_to(np.eye(3), (2, J, 3, 3))
    with pytest.raises(ValueError, match=r"offsets must be \(\.\.\., 22, 3\), not \(21, 3\)"):
        sk.forward_kinematics_np(local, np.zeros((21, 3)))
    with pytest.raises(ValueError, match="local_rotmats"):
        sk.forward_kinematics(torch.zeros(2, J, 3), torch.zeros(J, 3))
    with pytest.raises(ValueError, match="root_translation"):
        sk.forward_kinematics(torch.eye(3).expand(2, J, 3, 3), torch.zeros(J, 3), torch.zeros(2, 2))
    with pytest.raises(ConfigError):
        sk.forward_kinematics_np(local[:, :3], np.zeros((3, 3)), parents=(0, 0, 1))
