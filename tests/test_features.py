"""circle_core.features: nearest neighbours, the BPS encoding and PointNet++."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from circle_core.errors import ConfigError
from circle_core.features.bps import (ball_basis, bps_frame_features, cylinder_basis, cylinder_points,
                                      nearest_deltas)
from circle_core.features.nn import PointIndex, brute_force_neighbours
from circle_core.features.pointnet2 import (FEATURE_DIM, PointNet2Config, PointNet2SemSeg, ball_query,
                                            farthest_point_sample, interpolate_features, load_pointnet2,
                                            pointnet2_frame_features, save_pointnet2,
                                            scene_point_features, three_nn_interpolate, train_pointnet2)

torch.set_num_threads(1)

TINY = PointNet2Config(num_classes=3, sa_centroids=(64, 32, 16, 8), sa_neighbours=8,
                       sa_mlps=((8, 8, 16), (16, 16, 32), (32, 32, 32), (32, 32, 64)),
                       fp_mlps=((32, 32), (32, 32), (32, 32), (128, 128, 128)), points_per_block=128,
                       batch_size=8, iterations=60, lr=1e-2, lr_decay_every=1000, dropout=0.0)


@pytest.fixture(scope="module")
def cloud():
    rng = np.random.default_rng(0)
    return rng.uniform(-2, 2, (3000, 3)).astype(np.float32)


# --- nearest neighbours -----------------------------------------------------------------------------

@pytest.mark.parametrize("k", [1, 3])
def test_kdtree_and_chunked_cdist_agree_with_brute_force(cloud, k):
    rng = np.random.default_rng(1)
    queries = rng.uniform(-2.5, 2.5, (500, 3)).astype(np.float32)
    ref = brute_force_neighbours(cloud, queries, k)
    tree = PointIndex(cloud).query(queries, k)
    # tiny blocks so the chunking loop runs many times
    cdist = PointIndex(cloud, method="cdist", max_block_terms=3000 * 37).query(queries, k)
    for got in (tree, cdist):
        assert got.indices.shape == (500, k)
        assert np.allclose(got.distances, ref.distances, atol=1e-5)
        assert np.mean(got.indices == ref.indices) > 0.999  # ties aside
        assert np.all(np.diff(got.distances, axis=1) >= 0)


@pytest.fixture(scope="module")
def studio_cloud():
    """A real studio scene's 50k-point surface cloud (the training default), far + near queries and
    their brute-force 3 nearest."""
    from circle_core.scenes import build_scene, sample_labelled_points

    points, _ = sample_labelled_points(build_scene("bathroom", 0), 50_000, 0)
    points = points.astype(np.float32)
    rng = np.random.default_rng(5)
    lo, hi = points.min(0), points.max(0)
    far = rng.uniform(lo, hi, (600, 3))                                # free space, like BPS
    near = points[rng.integers(len(points), size=250)] + rng.normal(0, 0.01, (250, 3))
    on = points[rng.integers(len(points), size=50)]                   # exactly on cloud points
    outside = rng.uniform(lo - 2.0, hi + 2.0, (100, 3))                # partly beyond the grid
    queries = np.concatenate([far, near, on, outside]).astype(np.float32)
    parts = [brute_force_neighbours(points, queries[s:s + 250], 3) for s in range(0, len(queries), 250)]
    return (points, queries, np.concatenate([p.distances for p in parts]),
            np.concatenate([p.indices for p in parts]))


@pytest.mark.parametrize("k", [1, 3])
def test_cell_grid_is_exact_on_a_studio_scene(studio_cloud, k):
    points, queries, ref_d, ref_i = studio_cloud
    ref_d, ref_i = ref_d[:, :k], ref_i[:, :k]
    far_d = ref_d[:600, 0]
    assert np.median(far_d) > 0.15          # the hard case for a KD-tree: far from every surface
    grid = PointIndex(points, method="grid")
    got = grid.query(queries, k)
    assert got.indices.shape == (len(queries), k)
    assert np.allclose(got.distances, ref_d, atol=1e-5)
    # exact, not approximate: the same points (a tie would differ in index, not in distance)
    assert np.mean(got.indices == ref_i) > 0.999
    lists = grid._cells[k]
    assert 0 < lists.mean_candidates < 200                              # pruning worked
    assert lists.query(queries[-100:], k)[2].any()                      # some queries missed the grid
    # "auto": the KD-tree until enough queries were asked, then the grid; same answers throughout
    auto = PointIndex(points)
    first = auto.query(queries, k)
    assert not auto._cells
    auto._asked = 10 ** 9
    second = auto.query(queries, k)
    assert k in auto._cells
    assert np.array_equal(first.distances, second.distances)
    # threads split the queries, same answer
    grid.workers = 2
    both = grid.query(np.tile(queries, (25, 1)), k)
    assert np.array_equal(both.distances[-len(queries):], got.distances)


def test_cell_grid_keeps_every_tied_neighbour():
    # a lattice: many queries sit at equal distance from several points; distances must agree
    g = np.stack(np.meshgrid(*[np.arange(0, 1.01, 0.1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    q = np.stack(np.meshgrid(*[np.arange(-0.25, 1.3, 0.1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    for k in (1, 3):
        ref = brute_force_neighbours(g, q, k)
        got = PointIndex(g, method="grid", cell_m=0.1).query(q, k)
        assert np.allclose(got.distances, ref.distances, atol=1e-6)


def test_point_index_rejects_bad_input(cloud):
    with pytest.raises(ConfigError):
        PointIndex(np.zeros((0, 3)))
    with pytest.raises(ConfigError):
        PointIndex(np.zeros((5, 2)))
    with pytest.raises(ConfigError):
        PointIndex(cloud).query(np.zeros((1, 3)), k=0)
    with pytest.raises(ConfigError):
        PointIndex(cloud, method="faiss")
    with pytest.raises(ConfigError):
        PointIndex(cloud, method="grid").query(np.zeros((1, 3)), k=0)
    empty = PointIndex(cloud).query(np.zeros((0, 3)), k=2)
    assert empty.indices.shape == (0, 2)


# --- BPS --------------------------------------------------------------------------------------------

def test_cylinder_basis_fills_the_papers_cylinder_uniformly():
    b = cylinder_basis(20000, 0.6, 2.0, seed=3)
    r = np.linalg.norm(b[:, [0, 2]], axis=1)
    assert b.shape == (20000, 3) and b.dtype == np.float32
    assert r.max() <= 0.6 + 1e-6 and b[:, 1].min() >= 0 and b[:, 1].max() <= 2.0
    # uniform in the volume: E[r^2] = R^2 / 2, E[y] = h / 2, half the points within R / sqrt(2)
    assert abs(np.mean(r ** 2) - 0.18) < 0.005
    assert abs(b[:, 1].mean() - 1.0) < 0.02
    assert abs(np.mean(r < 0.6 / np.sqrt(2)) - 0.5) < 0.02
    assert np.array_equal(cylinder_basis(1024, seed=0), cylinder_basis(1024, seed=0))
    assert not np.array_equal(cylinder_basis(1024, seed=0), cylinder_basis(1024, seed=1))


def test_ball_basis_is_inside_the_ball_and_fills_it():
    b = ball_basis(20000, 1.0, seed=0)
    r = np.linalg.norm(b, axis=1)
    assert r.max() <= 1.0 + 1e-6
    assert abs(np.mean(r < 0.5 ** (1 / 3)) - 0.5) < 0.02  # half the volume within 0.794 R


def test_cylinder_points_stand_under_each_root():
    basis = cylinder_basis(64)
    pts = cylinder_points(np.array([[1.0, 2.0], [-3.0, 0.5]]), basis)
    assert pts.shape == (2, 64, 3)
    assert np.allclose(pts[1] - pts[0], [-4.0, 0.0, -1.5], atol=1e-6)
    assert np.allclose(pts[0, :, 1], basis[:, 1])


def test_bps_deltas_point_at_the_nearest_scene_point(cloud):
    index = PointIndex(cloud)
    rng = np.random.default_rng(4)
    verts = rng.uniform(-1, 1, (5, 20, 3)).astype(np.float32)
    cyl = cylinder_points(rng.uniform(-1, 1, (5, 2)), cylinder_basis(30))
    feats, cyl_nn = bps_frame_features(verts, cyl, index)
    assert feats.shape == (5, 50, 3) and cyl_nn.shape == (5, 30)
    queries = np.concatenate([verts, cyl], axis=1).reshape(-1, 3)
    landed = queries + feats.reshape(-1, 3)
    ref = brute_force_neighbours(cloud, queries, 1)
    assert np.allclose(landed, cloud[ref.indices[:, 0]], atol=1e-5)
    assert np.allclose(np.linalg.norm(feats.reshape(-1, 3), axis=1), ref.distances[:, 0], atol=1e-5)
    assert np.array_equal(cyl_nn, ref.indices[:, 0].reshape(5, 50)[:, 20:])
    d, idx = nearest_deltas(queries[:7], index)
    assert d.shape == (7, 3) and idx.shape == (7,)


# --- PointNet++ ---------------------------------------------------------------------------------------

def test_farthest_point_sampling_spreads_out():
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(2, 500, 3, generator=g)
    idx = farthest_point_sample(xyz, 50)
    assert idx.shape == (2, 50) and torch.all(idx[:, 0] == 0)
    assert all(len(set(row.tolist())) == 50 for row in idx)
    picked = torch.gather(xyz, 1, idx[..., None].expand(-1, -1, 3))
    spread = torch.cdist(picked, picked) + torch.eye(50) * 10
    random = xyz[:, :50]
    spread_rand = torch.cdist(random, random) + torch.eye(50) * 10
    assert float(spread.min()) > float(spread_rand.min())  # farther apart than a random pick


def test_ball_query_returns_neighbours_within_the_radius_padded_with_the_first():
    xyz = torch.tensor([[[0.0, 0, 0], [0.05, 0, 0], [0.5, 0, 0], [0.08, 0, 0], [2.0, 0, 0]]])
    centroids = xyz[:, [0, 4]]
    idx = ball_query(0.1, 4, xyz, centroids)
    assert idx.shape == (1, 2, 4)
    assert idx[0, 0].tolist() == [0, 1, 3, 0]     # lowest indices in range, padded with the first
    assert idx[0, 1].tolist() == [4, 4, 4, 4]     # only itself


def test_three_nn_interpolation_preserves_constants_and_hits_samples():
    g = torch.Generator().manual_seed(2)
    src = torch.rand(1, 40, 3, generator=g)
    feats = torch.rand(1, 40, 5, generator=g)
    at_src = three_nn_interpolate(src, src, feats)
    assert torch.allclose(at_src, feats, atol=1e-5)
    const = torch.ones(1, 40, 2) * 3.0
    assert torch.allclose(three_nn_interpolate(torch.rand(1, 9, 3, generator=g), src, const), torch.full((1, 9, 2), 3.0))
    # the numpy version at scene points (paper's f(e, F^s)) agrees
    index = PointIndex(src[0].numpy())
    q = torch.rand(12, 3, generator=g)
    a = interpolate_features(q.numpy(), index, feats[0].numpy())
    b = three_nn_interpolate(q[None], src, feats)[0].numpy()
    assert np.allclose(a, b, atol=1e-5)


def test_pointnet2_shapes_match_the_papers_layout():
    net = PointNet2SemSeg(PointNet2Config())  # the full peers.md architecture
    assert [l.n_centroids for l in net.sa] == [1024, 256, 64, 16]
    assert [l.radius for l in net.sa] == [0.1, 0.2, 0.4, 0.8]
    assert [l.out_channels for l in net.sa] == [64, 128, 256, 512]
    assert net.fp[-1].out_channels == FEATURE_DIM == 128
    tiny = PointNet2SemSeg(TINY).eval()
    logits, feats = tiny(torch.rand(2, 256, 3), torch.rand(2, 256, 6))
    assert logits.shape == (2, 256, 3) and feats.shape == (2, 256, 128)
    with pytest.raises(ConfigError):
        PointNet2SemSeg(PointNet2Config(fp_mlps=((256, 256), (256, 256), (256, 128), (128, 64))))


def _toy_room(seed: int):
    """A floor (class 1), a wall (class 2) and a box on the floor (class 0): labelled points."""
    rng = np.random.default_rng(seed)
    floor = np.c_[rng.uniform(0, 2, 3000), np.zeros(3000), rng.uniform(0, 2, 3000)]
    wall = np.c_[rng.uniform(0, 2, 2000), rng.uniform(0, 2.5, 2000), np.zeros(2000)]
    box = np.c_[rng.uniform(0.8, 1.2, 1500), rng.uniform(0.0, 0.5, 1500), rng.uniform(0.8, 1.2, 1500)]
    pts = np.concatenate([floor, wall, box]).astype(np.float32)
    labels = np.concatenate([np.full(3000, 1), np.full(2000, 2), np.zeros(1500)]).astype(np.int64)
    return pts, labels


def test_pointnet2_learns_a_toy_segmentation_and_round_trips(tmp_path):
    import dataclasses

    pts, labels = _toy_room(0)
    untrained, _ = train_pointnet2([(pts, labels)], dataclasses.replace(TINY, iterations=0))
    chance = float(np.mean(scene_point_features(untrained, pts)[1] == labels))
    model, summary = train_pointnet2([(pts, labels)], TINY)
    feats, pred = scene_point_features(model, pts)
    assert feats.shape == (len(pts), 128) and np.all(np.isfinite(feats))
    assert np.all(np.abs(feats).sum(1) > 0)          # every point got a feature
    accuracy = float(np.mean(pred == labels))
    # majority class: 0.46; measured 0.75 after these 60 steps (0.23 untrained)
    assert accuracy > 0.65 and accuracy > chance + 0.3, (accuracy, chance)
    path = tmp_path / "pn2.pt"
    save_pointnet2(path, model, {"scenes": ["toy"], **summary})
    again, meta = load_pointnet2(path)
    feats2, _ = scene_point_features(again, pts)
    assert np.allclose(feats, feats2, atol=1e-5) and meta["scenes"] == ["toy"]
    # frame features: means of interpolated features, 2 x 128
    index = PointIndex(pts)
    verts = pts[None, :50] + 0.01
    f = pointnet2_frame_features(np.repeat(verts, 3, 0), np.tile(np.arange(20), (3, 1)), index, feats)
    assert f.shape == (3, 256)
    assert np.allclose(f[0, 128:], feats[:20].mean(0), atol=1e-5)
    # the sparse-weights sum equals the mean of the per-vertex 3-NN interpolations
    rng = np.random.default_rng(3)
    verts = rng.uniform(0, 2, (4, 30, 3)).astype(np.float32)
    cyl_nn = rng.integers(len(pts), size=(4, 25))
    f = pointnet2_frame_features(verts, cyl_nn, index, feats)
    ref_h = interpolate_features(verts.reshape(-1, 3), index, feats).reshape(4, 30, -1).mean(1)
    assert np.allclose(f[:, :128], ref_h, atol=1e-5)
    assert np.allclose(f[:, 128:], feats[cyl_nn].mean(1), atol=1e-5)
