"""Tests for circle_core.body: the anny body model, its interface semantics, sampling, SMPL-X hooks.

The anny model is built once per machine into $CIRCLE_MODEL_CACHE (the first run of this file
takes 1-3 minutes for that; later runs load it in milliseconds).
"""

from __future__ import annotations

import os

os.environ.setdefault("CIRCLE_MODEL_CACHE", "/work/main/circle-workspace/models")

import numpy as np
import pytest
import torch

from circle_core.body import BodyOutput, build_body_model, load_body_model
from circle_core.body.anny_backend import (
    SHAPE_LABELS,
    AnnyBody,
    cache_path,
    load_anny_arrays,
    phenotype_coefficients,
)
from circle_core.body.base import linear_blend_skinning
from circle_core.body.sampling import coverage_distances, farthest_point_sampling
from circle_core.errors import ConfigError, DependencyError
from circle_core.rotations import axis_angle_to_matrix
from circle_core.skeleton import SMPLX_JOINT_NAMES, SMPLX_PARENTS, forward_kinematics
from circle_core.workspace import model_cache_dir

DESIGN_PARENTS = [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19]
J = {name: i for i, name in enumerate(SMPLX_JOINT_NAMES)}


@pytest.fixture(scope="module")
def body() -> AnnyBody:
    return load_body_model()


@pytest.fixture(scope="module")
def body64() -> AnnyBody:
    return load_body_model(dtype=torch.float64)


def random_pose(batch: int, seed: int = 0, scale: float = 0.4, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)  # drawn in float64 so both dtypes get the same pose
    root = torch.randn(batch, 3, generator=g, dtype=torch.float64) * scale
    pose = torch.randn(batch, 21, 3, generator=g, dtype=torch.float64) * scale
    trans = torch.randn(batch, 3, generator=g, dtype=torch.float64)
    return root.to(dtype), pose.to(dtype), trans.to(dtype)


def zeros_pose(batch: int, dtype=torch.float32):
    return (torch.zeros(batch, 3, dtype=dtype), torch.zeros(batch, 21, 3, dtype=dtype),
            torch.zeros(batch, 3, dtype=dtype))


# --- structure -----------------------------------------------------------------------------------

def test_counts_faces_and_tree(body):
    assert body.name == "anny"
    assert body.num_vertices == 13718
    assert body.shape_dim == 6 and tuple(body.shape_labels) == SHAPE_LABELS
    f = body.faces
    assert f.dtype == np.int64 and f.ndim == 2 and f.shape[1] == 3
    assert f.min() == 0 and f.max() == body.num_vertices - 1
    assert len(np.unique(f)) == body.num_vertices           # no unreferenced vertices
    assert np.all((f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2]))
    assert list(body.parents) == DESIGN_PARENTS == list(SMPLX_PARENTS)
    assert tuple(body.joint_names) == SMPLX_JOINT_NAMES


def test_mesh_is_closed_and_outward(body):
    import trimesh

    rest = body.rest_vertices(body.default_shape())[0].numpy()
    mesh = trimesh.Trimesh(rest, body.faces, process=False)
    assert mesh.is_winding_consistent
    assert mesh.volume > 0.03  # outward normals give a positive volume (~60 L for an adult)


def test_float32_default_and_float64(body, body64):
    out = body(body.default_shape(), *random_pose(2))
    assert out.joints.dtype == torch.float32 and out.vertices.dtype == torch.float32
    assert out.joint_rotmats.dtype == torch.float32
    assert isinstance(out, BodyOutput)
    assert out.joints.shape == (2, 22, 3) and out.vertices.shape == (2, 13718, 3)
    assert out.joint_rotmats.shape == (2, 22, 3, 3)
    out64 = body64(body64.default_shape(), *random_pose(2, dtype=torch.float64))
    assert out64.vertices.dtype == torch.float64
    assert torch.allclose(out64.vertices.float(), out.vertices, atol=1e-5)


# --- semantics -----------------------------------------------------------------------------------

def test_zero_pose_is_rest_plus_trans(body):
    shape = torch.rand(3, 6, generator=torch.Generator().manual_seed(1))
    root, pose, _ = zeros_pose(3)
    trans = torch.tensor([[0.0, 0.0, 0.0], [1.0, -2.0, 0.5], [-0.3, 0.1, 4.0]])
    out = body(shape, root, pose.reshape(3, 63), trans)   # (B, 63) layout accepted too
    assert torch.allclose(out.joints, body.rest_joints(shape) + trans[:, None], atol=1e-6)
    assert torch.allclose(out.vertices, body.rest_vertices(shape) + trans[:, None], atol=1e-6)
    assert torch.allclose(out.joint_rotmats, torch.eye(3).expand(3, 22, 3, 3), atol=1e-7)


def test_fk_follows_skeleton_semantics(body):
    shape = body.default_shape()
    root, pose, trans = random_pose(4, seed=2)
    out = body(shape, root, pose, trans, return_vertices=False)
    assert out.vertices is None
    rest = body.rest_joints(shape)                                             # (1, 22, 3)
    local = axis_angle_to_matrix(torch.cat([root[:, None], pose], dim=1))
    parent = [max(p, 0) for p in SMPLX_PARENTS]
    offsets = rest - rest[:, parent] * torch.tensor([0.0] + [1.0] * 21)[:, None]
    fk = forward_kinematics(local, offsets.expand(4, -1, -1), trans)
    assert torch.allclose(out.joints, fk.positions, atol=1e-5)
    assert torch.allclose(out.joint_rotmats, fk.global_rotmats, atol=1e-6)
    # the root rotates the body about the rest pelvis: the pelvis only moves by trans
    assert torch.allclose(out.joints[:, 0], rest[:, 0] + trans, atol=1e-6)


def test_root_orient_is_rigid_about_pelvis(body):
    shape = body.default_shape()
    root = torch.tensor([[0.3, -1.2, 0.5]])
    _, pose, trans = zeros_pose(1)
    out = body(shape, root, pose, trans)
    rest_v, pelvis = body.rest_vertices(shape), body.rest_joints(shape)[:, 0]
    R = axis_angle_to_matrix(root)[0]
    expected = (rest_v[0] - pelvis) @ R.T + pelvis
    assert torch.allclose(out.vertices[0], expected, atol=1e-5)


def test_bending_an_elbow_moves_only_that_forearm(body):
    shape = body.default_shape()
    root, pose, trans = zeros_pose(1)
    pose[0, J["right_elbow"] - 1] = torch.tensor([0.0, 1.5, 0.0])
    moved = (body(shape, root, pose, trans).vertices - body.rest_vertices(shape))[0].norm(dim=1)
    w = body.skin_weights
    forearm = (w[:, J["right_elbow"]] + w[:, J["right_wrist"]]) > 0
    assert moved[~forearm].max() < 1e-6                    # unbound vertices stay exactly
    hand = w[:, J["right_wrist"]] > 0.99
    assert moved[hand].min() > 0.1                         # the hand swings by decimetres
    rest_v = body.rest_vertices(shape)[0]
    assert rest_v[hand, 0].min() > 0                        # and it is the +X (right) hand


def test_frame_up_forward_right(body):
    shapes = torch.tensor([list(body.default_shape()[0]),
                           [0.0, 1.0, 0.2, 0.8, 0.1, 0.3], [1.0, 0.7, 0.9, 0.1, 0.9, 0.9]])
    joints = body.rest_joints(shapes)
    verts = body.rest_vertices(shapes)
    for b in range(len(shapes)):
        j, v = joints[b], verts[b]
        assert j[J["head"], 1] > j[J["neck"], 1] > j[J["pelvis"], 1] > j[J["left_knee"], 1] > 0
        assert abs(float(v[:, 1].min())) < 0.005           # soles on y = 0
        assert j[J["right_wrist"], 0] > 0.2 and j[J["left_wrist"], 0] < -0.2
        assert j[J["right_hip"], 0] > 0 > j[J["left_hip"], 0]
        # facing -Z: toes ahead of ankles, the nose ahead of the heels
        for side in ("left", "right"):
            assert j[J[f"{side}_foot"], 2] < j[J[f"{side}_ankle"], 2] - 0.05
        head_v = v[body.head_vertex_ids]
        nose_z = head_v[:, 2].min()
        heel_z = v[v[:, 1] < 0.05, 2].max()
        assert nose_z < heel_z - 0.1
        assert nose_z < j[J["head"], 2] - 0.05


def test_default_shape_is_an_adult(body):
    s = body.default_shape(2)
    assert s.shape == (2, 6) and torch.all((s >= 0) & (s <= 1))
    assert 1.6 < float(body.stature(s)[0]) < 1.8


def test_taller_phenotype_is_taller(body):
    shape = body.default_shape(5)
    shape[:, SHAPE_LABELS.index("height")] = torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0])
    stature = body.stature(shape)
    assert torch.all(stature[1:] > stature[:-1] + 0.1)
    head_y = body.rest_joints(shape)[:, J["head"], 1]
    assert torch.all(head_y[1:] > head_y[:-1])
    # and the inverse: a measured height picks the phenotype
    target = torch.tensor([1.55, 1.72, 1.93])
    fitted = body.shape_for_stature(target)
    assert torch.allclose(body.stature(fitted), target, atol=1e-3)
    with pytest.raises(ConfigError, match="out of reach"):
        body.shape_for_stature(3.5)


# --- vertex subsets ------------------------------------------------------------------------------

@pytest.mark.parametrize("per_frame_shape", [False, True])
def test_vertex_subset_equals_full_mesh_rows(body, per_frame_shape):
    batch = 4
    shape = (torch.rand(batch, 6, generator=torch.Generator().manual_seed(3)) if per_frame_shape
             else body.default_shape())
    root, pose, trans = random_pose(batch, seed=4)
    ids = torch.as_tensor(body.bps_vertex_ids[::14][:50])
    full = body(shape, root, pose, trans)
    sub = body(shape, root, pose, trans, vertex_ids=ids)
    assert sub.vertices.shape == (batch, 50, 3)
    assert torch.allclose(sub.vertices, full.vertices[:, ids], atol=1e-5)
    assert torch.equal(sub.joints, full.joints)


def test_repeated_shape_rows_match_shared_shape(body):
    root, pose, trans = random_pose(3, seed=5)
    shared = body(body.default_shape(1), root, pose, trans)
    repeated = body(body.default_shape(3), root, pose, trans)
    assert torch.allclose(shared.vertices, repeated.vertices, atol=1e-5)


def test_lbs_paths_agree():
    g = torch.Generator().manual_seed(6)
    weights = torch.rand(30, 22, generator=g, dtype=torch.float64)
    weights /= weights.sum(1, keepdim=True)
    rest_v = torch.randn(1, 30, 3, generator=g, dtype=torch.float64)
    rest_j = torch.randn(1, 22, 3, generator=g, dtype=torch.float64)
    R = axis_angle_to_matrix(torch.randn(5, 22, 3, generator=g, dtype=torch.float64))
    p = torch.randn(5, 22, 3, generator=g, dtype=torch.float64)
    shared = linear_blend_skinning(rest_v, weights, R, rest_j, p)
    per_row = linear_blend_skinning(rest_v.expand(5, -1, -1), weights, R,
                                    rest_j.expand(5, -1, -1), p)
    # naive: sum_j w_vj (R_j (x - rest_j) + p_j)
    naive = torch.einsum("vj,bjcd,bjvd->bvc", weights, R,
                         rest_v[:, None] - rest_j[:, :, None]) + torch.einsum("vj,bjc->bvc",
                                                                             weights, p)
    assert torch.allclose(shared, naive, atol=1e-12)
    assert torch.allclose(per_row, naive, atol=1e-12)


# --- gradients -----------------------------------------------------------------------------------

@pytest.mark.parametrize("at_zero_pose", [False, True])
def test_gradients_reach_shape_pose_trans(body, at_zero_pose):
    shape = body.default_shape().requires_grad_(True)
    root, pose, trans = zeros_pose(2) if at_zero_pose else random_pose(2, seed=7)
    root, pose, trans = (x.clone().requires_grad_(True) for x in (root, pose, trans))
    ids = torch.as_tensor(body.bps_vertex_ids[:50])
    out = body(shape, root, pose, trans, vertex_ids=ids)
    target = torch.randn_like(out.vertices)
    ((out.vertices - target).square().sum() + out.joints.square().sum()).backward()
    for name, x in (("shape", shape), ("root", root), ("pose", pose), ("trans", trans)):
        assert x.grad is not None and torch.isfinite(x.grad).all(), name
        assert x.grad.abs().sum() > 0, name


def test_gradcheck_float64(body64):
    g = torch.Generator().manual_seed(8)
    shape = (0.2 + 0.6 * torch.rand(2, 6, generator=g, dtype=torch.float64)).requires_grad_(True)
    root, pose, trans = random_pose(2, seed=9, dtype=torch.float64)
    root, pose, trans = (x.requires_grad_(True) for x in (root, pose, trans))
    ids = torch.as_tensor(body64.bps_vertex_ids[:6])

    def fn(s, r, p, t):
        out = body64(s, r, p, t, vertex_ids=ids)
        return out.vertices, out.joints

    # fast_mode: checks random projections of the Jacobian (seconds, not tens of seconds)
    assert torch.autograd.gradcheck(fn, (shape, root, pose, trans), eps=1e-6, atol=1e-5,
                                    fast_mode=True)


# --- fixed vertex subsets ------------------------------------------------------------------------

def test_bps_subset_covers_the_skin(body):
    ids = body.bps_vertex_ids
    assert ids.shape == (699,) and ids.dtype == np.int64
    assert len(np.unique(ids)) == 699
    assert np.isin(ids, body.skin_vertex_ids).all()
    rest = body.rest_vertices(body.default_shape())[0].numpy()
    d = coverage_distances(rest, ids)
    assert d.mean() <= 0.025
    # deterministic: the same sampling gives the same subset
    again = farthest_point_sampling(rest.astype(np.float64), 699, seed=0,
                                    candidates=body.skin_vertex_ids)
    assert np.array_equal(again, ids)


def test_head_vertices(body):
    rest = body.rest_vertices(body.default_shape())[0]
    joints = body.rest_joints(body.default_shape())[0]
    head = body.head_vertex_ids
    assert 500 < len(head) < body.num_vertices // 2
    assert len(np.unique(head)) == len(head)
    y = rest[:, 1]
    assert int(torch.argmax(y)) in set(head.tolist())               # the crown is hidden
    assert float(y[head].min()) > float(joints[J["neck"], 1]) - 0.03  # nothing below the neck
    hands = body.skin_weights[:, [J["left_wrist"], J["right_wrist"]]].sum(1) > 0
    assert not np.isin(np.flatnonzero(hands.numpy()), head).any()
    # most of what lies above the head joint is hidden
    above = torch.nonzero(y > joints[J["head"], 1]).flatten().numpy()
    assert np.isin(above, head).mean() > 0.95


# --- cache and cross-check with anny -------------------------------------------------------------

def test_cache_file_reloads_identically(body):
    path = cache_path()
    assert path.exists() and path.parent == model_cache_dir()
    assert build_body_model("anny") == path                           # cached: no rebuild
    tensors, metadata = load_anny_arrays(path)
    again = AnnyBody(tensors, metadata)
    out_a = body(body.default_shape(), *random_pose(1, seed=10))
    out_b = again(again.default_shape(), *random_pose(1, seed=10))
    assert torch.equal(out_a.vertices, out_b.vertices)


def _anny_cache_ready() -> bool:
    return any((model_cache_dir() / "anny").rglob("build_compact_model_data_*.safetensors"))


@pytest.mark.skipif(not _anny_cache_ready(), reason="anny's own build cache is not present")
def test_unreadable_cache_is_rebuilt(tmp_path, body):
    # share anny's intermediate cache so the rebuild takes a second, not minutes
    (tmp_path / "anny").symlink_to(model_cache_dir() / "anny", target_is_directory=True)
    path = cache_path(tmp_path)
    path.write_bytes(b"not a safetensors file")
    rebuilt = load_body_model(cache_dir=tmp_path)
    assert path.stat().st_size > 1_000_000
    assert np.array_equal(rebuilt.bps_vertex_ids, body.bps_vertex_ids)   # deterministic build
    assert np.array_equal(rebuilt.head_vertex_ids, body.head_vertex_ids)
    shape = torch.rand(2, 6, generator=torch.Generator().manual_seed(13))
    assert torch.equal(rebuilt.rest_joints(shape), body.rest_joints(shape))


@pytest.mark.skipif(not _anny_cache_ready(), reason="anny's own build cache is not present")
def test_matches_anny_itself(body64):
    """Same phenotype + equivalent pose: our torch LBS reproduces anny's own vertices."""
    import roma

    from circle_core.body.anny_backend import ANNY_TO_WORLD, SMPLX_TO_ANNY_BONE, _import_anny

    anny = _import_anny(model_cache_dir() / "anny")
    from anny.models.phenotype import phenotype_blendshape_weights

    model = anny.Anny(rig="game_engine", topology="anny", skinning_method="lbs")
    g = torch.Generator().manual_seed(11)
    shape = torch.rand(3, 6, generator=g, dtype=torch.float64)
    root, pose, _ = random_pose(3, seed=12, dtype=torch.float64)
    trans = torch.zeros(3, 3, dtype=torch.float64)
    ours = body64(shape, root, pose, trans)

    # anny's local-ref deltas are world-aligned local rotations, in anny's frame: C^T R C.
    C = torch.as_tensor(ANNY_TO_WORLD)
    local = C.T @ roma.rotvec_to_rotmat(torch.cat([root[:, None], pose], dim=1)) @ C
    deltas = torch.eye(4, dtype=torch.float64).repeat(3, len(model.bone_labels), 1, 1)
    for j, bone in enumerate(SMPLX_TO_ANNY_BONE):
        deltas[:, model.bone_labels.index(bone), :3, :3] = local[:, j]
    theirs = model(pose_parameters=deltas, phenotype_kwargs=shape)
    assert torch.allclose(theirs["vertices"] @ C.T, ours.vertices, atol=1e-5)
    bone_ids = [model.bone_labels.index(b) for b in SMPLX_TO_ANNY_BONE]
    assert torch.allclose(theirs["bone_poses"][:, bone_ids, :3, 3] @ C.T, ours.joints, atol=1e-5)

    expected = phenotype_blendshape_weights(
        shape, model.phenotype_labels, model.anchors, model.stacked_phenotype_blend_shapes_mask,
        extrapolate=False) @ model.phenotype_blendshape_projection
    assert torch.allclose(body64.shape_coefficients(shape), expected, atol=1e-6)
    # the padded-gather product and anny's dense-mask product agree
    anchors = {k: getattr(body64, f"anchor_{k}") for k in body64._anchor_names}
    dense = phenotype_coefficients(shape, body64._variations, anchors, body64.phenotype_mask,
                                   body64.phenotype_projection)
    assert torch.allclose(dense, expected, atol=1e-6)


# --- errors and other backends -------------------------------------------------------------------

def test_bad_inputs_raise_with_expected_shapes(body):
    root, pose, trans = zeros_pose(2)
    with pytest.raises(ValueError, match=r"pose_body must be \(2, 21, 3\)"):
        body(body.default_shape(), root, pose[:, :20], trans)
    with pytest.raises(ValueError, match=r"shape must be \(2, 6\) or \(1, 6\)"):
        body(torch.zeros(2, 10), root, pose, trans)
    with pytest.raises(ValueError, match="vertex_ids must lie in"):
        body(body.default_shape(), root, pose, trans, vertex_ids=torch.tensor([0, 13718]))
    with pytest.raises(ConfigError, match="unknown body model"):
        load_body_model("mano")


def test_smplx_backend_without_files_says_how_to_get_them(monkeypatch):
    monkeypatch.delenv("CIRCLE_SMPLX_DIR", raising=False)
    with pytest.raises(DependencyError, match="CIRCLE_SMPLX_DIR|pip install smplx"):
        load_body_model("smplx")


@pytest.mark.skipif(not os.environ.get("CIRCLE_SMPLX_DIR"), reason="needs $CIRCLE_SMPLX_DIR "
                    "(SMPL-X model files) and the smplx package")
def test_smplx_backend_semantics():
    pytest.importorskip("smplx")
    body = load_body_model("smplx")
    shape = body.default_shape()
    root, pose, trans = zeros_pose(1)
    trans[0] = torch.tensor([0.5, 0.0, -1.0])
    out = body(shape, root, pose, trans)
    assert torch.allclose(out.joints, body.rest_joints(shape) + trans[:, None], atol=1e-5)
    rest = out.joints[0] - trans[0]
    assert rest[J["head"], 1] > rest[J["pelvis"], 1] > 0
    assert rest[J["right_wrist"], 0] > 0 > rest[J["left_wrist"], 0]
    assert rest[J["right_foot"], 2] < rest[J["right_ankle"], 2]
    assert abs(float((out.vertices[0] - trans[0])[:, 1].min())) < 1e-4
    assert body.bps_vertex_ids.shape == (699,)


# --- farthest point sampling ---------------------------------------------------------------------

def test_farthest_point_sampling_properties():
    g = np.random.default_rng(0)
    points = g.uniform(-1, 1, size=(2000, 3))
    ids = farthest_point_sampling(points, 100, seed=3)
    assert ids.shape == (100,) and len(np.unique(ids)) == 100
    assert np.array_equal(ids, farthest_point_sampling(points, 100, seed=3))
    # better spread than a random subset of the same size
    random_ids = g.choice(2000, 100, replace=False)
    assert coverage_distances(points, ids).max() < coverage_distances(points, random_ids).max()
    # each pick is the point farthest from the earlier ones
    d_prev = np.linalg.norm(points[:, None] - points[ids[:5]][None], axis=2).min(axis=1)
    assert np.isclose(d_prev.max(), np.linalg.norm(points[ids[5]] - points[ids[:5]], axis=1).min())
    # candidates restrict the pool; indices stay global
    cand = np.arange(500, 900)
    sub = farthest_point_sampling(points, 20, candidates=cand)
    assert np.isin(sub, cand).all()
    # a unit cube's corners around a small central blob: after the (random) first pick, the
    # corners come first (any unpicked corner is >= 0.78 from every pick, a blob point <= 0.17
    # from a blob pick and <= 0.95 from a corner pick)
    cube = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=float)
    cloud = np.concatenate([cube, g.uniform(0.45, 0.55, size=(200, 3))])
    for seed in range(5):
        assert set(range(8)) <= set(farthest_point_sampling(cloud, 9, seed=seed).tolist())
    with pytest.raises(ConfigError):
        farthest_point_sampling(points, 0)
    with pytest.raises(ConfigError):
        farthest_point_sampling(points[:, :2], 5)
