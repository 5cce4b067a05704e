"""circle_core.evaluation.metrics: each metric of paper 5.2 on hand-made cases with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from circle_core.evaluation.metrics import (METRIC_KEYS, BodyMotion, MetricsConfig, SceneCollider,
                                            average_metrics, cumulative_collision_depth_m,
                                            final_wrist_error_m, foot_sliding_fraction, format_table,
                                            frame_penetration_m, point_triangle_distance,
                                            root_orientation_error, sequence_metrics)

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def body():
    from circle_core.body import load_body_model

    return load_body_model("anny")


@pytest.fixture(scope="module")
def standing(body):
    """20 frames of the default body standing at the origin: a BodyMotion and its pieces."""
    t = 20
    out = body(body.default_shape(), torch.zeros(t, 3), torch.zeros(t, 21, 3), torch.zeros(t, 3))
    return _motion(out)


def _motion(out, root_rotmat=None) -> BodyMotion:
    t = out.joints.shape[0]
    return BodyMotion(joints=out.joints.numpy().astype(np.float64),
                      vertices=out.vertices.numpy().astype(np.float64),
                      root_rotmat=np.repeat(np.eye(3)[None], t, 0) if root_rotmat is None else root_rotmat,
                      root_translation=out.joints[:, 0].numpy().astype(np.float64))


def _shifted(m: BodyMotion, offset) -> BodyMotion:
    offset = np.asarray(offset, dtype=np.float64)
    return BodyMotion(m.joints + offset, m.vertices + offset, m.root_rotmat.copy(),
                      m.root_translation + offset)


def _box(lo, hi) -> trimesh.Trimesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return trimesh.creation.box(extents=hi - lo, transform=trimesh.transformations.translation_matrix((lo + hi) / 2))


FLOOR = _box([-5, -0.1, -5], [5, 0.0, 5])  # a floor slab, top at y = 0


def test_ground_truth_scores_100_percent_and_zero_errors(standing):
    m = sequence_metrics(standing, standing, SceneCollider([FLOOR]))
    assert set(m) == set(METRIC_KEYS)
    assert m["success_rate"] == 100.0
    for k in ("dist_to_goal_cm", "mvpe_cm", "mjpe_cm", "root_trans_err_cm", "joint_orn_err",
              "foot_sliding_pct", "collision_depth_cm"):
        assert m[k] == 0.0, k


def test_body_pushed_5cm_into_a_box_has_5cm_depth_per_frame(standing):
    # a box whose top is 5 cm above the soles, under the whole body footprint: the soles are 5 cm in
    lowest = standing.vertices[..., 1].min()
    lo, hi = standing.vertices.min((0, 1)), standing.vertices.max((0, 1))
    box = _box([lo[0] - 0.3, lowest - 0.5, lo[2] - 0.3], [hi[0] + 0.3, lowest + 0.05, hi[2] + 0.3])
    collider = SceneCollider([box])
    per_frame = frame_penetration_m(standing.vertices, collider)
    assert np.allclose(per_frame, 0.05, atol=1e-6)
    cm = sequence_metrics(standing, standing, collider)["collision_depth_cm"]
    assert math.isclose(cm, 5.0 * len(standing), rel_tol=1e-6)       # summed over the 20 frames
    # 1.5 cm in: under the paper's 2 cm filter, so no collision counted
    shallow = SceneCollider([_box([lo[0] - 0.3, lowest - 0.5, lo[2] - 0.3],
                                  [hi[0] + 0.3, lowest + 0.015, hi[2] + 0.3])])
    assert sequence_metrics(standing, standing, shallow)["collision_depth_cm"] == 0.0
    # depth inside a solid is the distance to its nearest face, not to its top
    assert np.allclose(collider.depths(np.array([[0.0, lowest + 0.04, 0.0], [9.0, 0.0, 9.0]])),
                       [0.01, 0.0], atol=1e-9)


def test_floor_penetration_counts_and_a_hand_in_a_table_counts(standing):
    sunk = _shifted(standing, [0.0, -0.03, 0.0])  # soles 3 cm under the floor plane
    d = frame_penetration_m(sunk.vertices, SceneCollider([]))
    assert np.allclose(d, 0.03 - standing.vertices[..., 1].min(axis=1), atol=1e-9)
    wrist = standing.joints[0, 21]
    table = _box(wrist + [-0.3, -0.08, -0.3], wrist + [0.3, 0.08, 0.3])  # the right hand 8 cm deep
    depth = frame_penetration_m(standing.vertices, SceneCollider([table]))
    assert np.all(depth > 0.05) and np.all(depth <= 0.08 + 1e-9)


def test_collisions_in_frames_only_where_the_body_meets_the_object(standing):
    moved = BodyMotion(standing.joints.copy(), standing.vertices.copy(), standing.root_rotmat,
                       standing.root_translation.copy())
    moved.vertices[10:] += [3.0, 0.0, 0.0]  # the body walks away after frame 10
    lowest = standing.vertices[..., 1].min()
    box = _box([-1, lowest - 0.5, -1], [1, lowest + 0.05, 1])
    d = frame_penetration_m(moved.vertices, SceneCollider([box]))
    assert np.allclose(d[:10], 0.05, atol=1e-6) and np.all(d[10:] == 0)
    assert math.isclose(cumulative_collision_depth_m(d), 0.5, rel_tol=1e-6)


def test_foot_sliding_counts_frames_whose_lowest_vertex_moves_over_1cm(standing):
    assert foot_sliding_fraction(standing.vertices, 20.0) == 0.0
    t = len(standing)
    slide = standing.vertices + np.arange(t)[:, None, None] * np.array([0.02, 0.0, 0.0])
    assert foot_sliding_fraction(slide, 20.0) == 1.0                    # 2 cm a frame
    creep = standing.vertices + np.arange(t)[:, None, None] * np.array([0.0, 0.0, 0.006])
    assert foot_sliding_fraction(creep, 20.0) == 0.0                    # 0.6 cm a frame
    assert foot_sliding_fraction(creep, 120.0) == 1.0                   # ... is fast at 120 FPS
    # sliding in half the frames only
    half = standing.vertices.copy()
    half[10:] += np.arange(t - 10)[:, None, None] * np.array([0.02, 0.0, 0.0])
    assert math.isclose(foot_sliding_fraction(half, 20.0), 9 / 19)
    # vertical motion of the lowest vertex is not sliding
    lift = standing.vertices + np.arange(t)[:, None, None] * np.array([0.0, 0.05, 0.0])
    assert foot_sliding_fraction(lift, 20.0) == 0.0
    m = sequence_metrics(BodyMotion(standing.joints, slide, standing.root_rotmat, standing.root_translation),
                         standing, None)
    assert m["foot_sliding_pct"] == 100.0 and math.isnan(m["collision_depth_cm"])


def test_success_threshold_and_distance_to_goal(standing):
    for dy, success in ((0.09, 100.0), (0.11, 0.0)):
        pred = BodyMotion(standing.joints.copy(), standing.vertices, standing.root_rotmat,
                          standing.root_translation)
        pred.joints[-1, 21, 1] += dy
        m = sequence_metrics(pred, standing, None)
        assert m["success_rate"] == success
        assert math.isclose(m["dist_to_goal_cm"], 100 * dy, rel_tol=1e-9)
    left = standing.joints.copy()
    left[-1, 20] += [0.2, 0, 0]
    assert final_wrist_error_m(left, standing.joints, wrist=20) == pytest.approx(0.2)
    assert final_wrist_error_m(left, standing.joints, wrist=21) == 0.0


def test_similarity_errors_of_a_known_offset_and_rotation(standing):
    pred = _shifted(standing, [0.03, 0.04, 0.0])                        # 5 cm away everywhere
    m = sequence_metrics(pred, standing, None)
    for k in ("mvpe_cm", "mjpe_cm", "root_trans_err_cm"):
        assert m[k] == pytest.approx(5.0, rel=1e-9), k
    theta = 0.3
    c, s = math.cos(theta), math.sin(theta)
    r = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    err = root_orientation_error(np.repeat(r[None], 4, 0), np.repeat(np.eye(3)[None], 4, 0))
    assert err == pytest.approx(2.0 * math.sqrt(1.0 - c), rel=1e-12)   # ||R - I||_F = 2 sqrt(1 - cos)
    with pytest.raises(Exception):
        sequence_metrics(_shifted(standing, [0, 0, 0]), BodyMotion(standing.joints[:5], standing.vertices[:5],
                                                                   standing.root_rotmat[:5],
                                                                   standing.root_translation[:5]), None)


def test_point_triangle_distance_is_exact_against_trimesh():
    rng = np.random.default_rng(0)
    for mesh in (trimesh.creation.icosphere(2), trimesh.creation.box(), trimesh.creation.cylinder(0.3, 1.0)):
        pts = rng.normal(size=(3000, 3)) * 0.8
        ref = trimesh.proximity.closest_point(mesh, pts)[1]
        assert np.allclose(point_triangle_distance(pts, mesh.triangles), ref, atol=1e-9)
    degenerate = np.array([[[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]])       # a zero-area triangle
    assert point_triangle_distance(np.array([[0.5, 1.0, 0.0]]), degenerate)[0] == pytest.approx(1.0)


def test_collider_on_a_real_scene_agrees_with_scene_contains():
    from circle_core.scenes import build_scene

    scene = build_scene("kitchen")
    rng = np.random.default_rng(1)
    lo, hi = scene.bounds
    pts = rng.uniform(lo, hi, (4000, 3))
    depth = SceneCollider(scene).depths(pts)
    inside = scene.contains(pts) | (pts[:, 1] < 0)
    assert np.array_equal(depth > 0, inside)
    assert np.allclose(depth[inside & (pts[:, 1] >= 0)],
                       scene.surface_distance(pts[inside & (pts[:, 1] >= 0)]), atol=1e-6)


def test_average_and_table_layout():
    rows = [{"model": m, "split": "random", **{k: float(i) for k in METRIC_KEYS}}
            for i, m in enumerate(["pointnet2", "goal", "ground_truth", "bps", "no-scene"])]
    table = format_table(rows)
    lines = table.strip().splitlines()
    assert lines[0].startswith("| Test split | Model | Success rate (%) | Dist. to goal (cm) |")
    assert "Joint orn. error" in lines[0]
    models = [l.split("|")[2].strip() for l in lines[2:]]
    assert models == ["Ground truth", "NO-SCENE", "GOAL", "Ours (BPS)", "Ours (PN2)"]
    assert lines[2].split("|")[1].strip() == "Random" and lines[3].split("|")[1].strip() == ""
    assert "| 2.00 |" in lines[2]
    nan_row = [{"model": "bps", "split": "task", **{k: float("nan") for k in METRIC_KEYS}}]
    assert "—" in format_table(nan_row)
    avg = average_metrics([{k: 1.0 for k in METRIC_KEYS}, {k: 3.0 for k in METRIC_KEYS},
                           {**{k: 5.0 for k in METRIC_KEYS}, "collision_depth_cm": float("nan")}])
    assert avg["mvpe_cm"] == 3.0 and avg["collision_depth_cm"] == 2.0
    assert MetricsConfig().success_threshold_m == 0.10 and MetricsConfig().collision_min_depth_m == 0.02
