"""The paper's evaluation metrics (Sec. 5.2), per sequence and averaged, and Tables 2/3.

For a generated motion against its ground truth (same length, 20 FPS, metres, Y-up world):

- success rate (%): the reaching wrist at the last frame within 10 cm of the ground truth's
  (the paper's definition: generated vs ground-truth wrist, so the ground truth scores 100 %);
- distance to goal (cm): that distance;
- cumulative collision depth (cm): per frame, the deepest penetration of a body vertex into the
  scene (inside an object, or below the floor y = 0); frames under 2 cm are dropped (the paper's
  correction for fitting error) and the rest summed over the sequence;
- foot sliding (%): frames whose lowest vertex moves more than 1 cm horizontally to the next frame
  (at 20 FPS; the threshold scales with the rate, as in wandr's evaluator);
- MVPE / MJPE (cm): mean vertex / joint position error;
- root translation error (cm): mean pelvis position error;
- joint orientation error: mean Frobenius norm of the difference of the root's rotation matrices.

Each metric is computed for every test sequence and averaged over sequences (paper 5.3). The
ground-truth row comes from the same code with the ground truth as the prediction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from circle_core.errors import ConfigError

METRIC_KEYS = ("success_rate", "dist_to_goal_cm", "collision_depth_cm", "foot_sliding_pct",
               "mvpe_cm", "mjpe_cm", "root_trans_err_cm", "joint_orn_err")
# Display names and order of Tables 2/3.
MODEL_LABELS = {"ground_truth": "Ground truth", "no-scene": "NO-SCENE", "goal": "GOAL",
                "bps": "Ours (BPS)", "pointnet2": "Ours (PN2)"}
COLUMN_LABELS = ("Success rate (%)", "Dist. to goal (cm)", "Cumulative collision depth (cm)",
                 "Foot sliding (%)", "MVPE (cm)", "MJPE (cm)", "Root trans. error (cm)",
                 "Joint orn. error")


@dataclass(frozen=True)
class MetricsConfig:
    success_threshold_m: float = 0.10        # paper: success below 10 cm
    collision_min_depth_m: float = 0.02      # paper: collisions under 2 cm filtered
    floor_height_m: float = 0.0              # scenes stand on y = 0
    foot_slide_m_per_frame: float = 0.01     # paper: 1 cm per frame ...
    foot_slide_rate_hz: float = 20.0         # ... at 20 FPS


@dataclass
class BodyMotion:
    """One motion as the metrics need it (metres, Y-up world, T frames).

    Attributes:
        joints: (T, 22, 3).
        vertices: (T, V, 3) body mesh vertices.
        root_rotmat: (T, 3, 3) the root's (pelvis) global orientation.
        root_translation: (T, 3) the pelvis position.
    """

    joints: np.ndarray
    vertices: np.ndarray
    root_rotmat: np.ndarray
    root_translation: np.ndarray

    def __len__(self) -> int:
        return len(self.joints)


# --- the individual metrics -----------------------------------------------------------------------

def final_wrist_error_m(pred_joints: np.ndarray, gt_joints: np.ndarray, wrist: int = 21) -> float:
    """Distance between generated and ground-truth wrist at the last frame, metres.

    pred_joints, gt_joints: (T, 22, 3) metres; wrist: joint index (21 right, 20 left).
    """
    return float(np.linalg.norm(pred_joints[-1, wrist] - gt_joints[-1, wrist]))


def mean_position_error_m(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean Euclidean distance of corresponding points, metres. pred, gt: (T, N, 3) or (T, 3)."""
    return float(np.linalg.norm(np.asarray(pred) - np.asarray(gt), axis=-1).mean())


def root_orientation_error(pred_rotmat: np.ndarray, gt_rotmat: np.ndarray) -> float:
    """Mean over frames of ||R_pred - R_gt||_F. pred_rotmat, gt_rotmat: (T, 3, 3)."""
    return float(np.linalg.norm(np.asarray(pred_rotmat) - np.asarray(gt_rotmat), axis=(-2, -1)).mean())


def foot_sliding_fraction(vertices: np.ndarray, rate_hz: float = 20.0,
                          config: MetricsConfig = MetricsConfig()) -> float:
    """Fraction of frames whose lowest vertex slides (paper 5.2).

    The lowest vertex of frame t (smallest y) is followed to frame t + 1; the frame slides when
    its horizontal (x, z) displacement exceeds 1 cm per frame at 20 FPS, i.e.
    ``0.01 m * 20 / rate_hz`` per frame at other rates.

    Args:
        vertices: (T, V, 3) metres, Y up.
        rate_hz: frame rate of ``vertices``.
    Returns:
        in [0, 1]; 0 for fewer than 2 frames.
    """
    vertices = np.asarray(vertices)
    if len(vertices) < 2:
        return 0.0
    lowest = np.argmin(vertices[:-1, :, 1], axis=1)                          # (T-1,)
    t = np.arange(len(vertices) - 1)
    step = vertices[t + 1, lowest][:, [0, 2]] - vertices[t, lowest][:, [0, 2]]
    threshold = config.foot_slide_m_per_frame * config.foot_slide_rate_hz / rate_hz
    return float(np.mean(np.linalg.norm(step, axis=1) > threshold))


class SceneCollider:
    """Penetration depth of body vertices into a scene: inside an object, or below the floor.

    A vertex inside an object (the scenes' objects are watertight solids; an open mesh uses the
    generalized winding number like ``Scene.contains``) penetrates by its distance to that
    object's surface; a vertex below the floor plane by its depth under it; the deepest counts.
    Only vertices in an object's bounding box, in frames whose body box meets it, are tested.

    Args:
        scene: a ``circle_core.scenes.Scene`` or a list of ``trimesh.Trimesh`` objects, metres,
            Y-up world. A Scene's "floor" objects are left out: the floor plane term measures the
            same depth (a slab under y = 0) without a point-in-solid test for every sole vertex.
        floor_height_m: the floor plane.
    """

    def __init__(self, scene, floor_height_m: float = 0.0):
        if hasattr(scene, "objects"):
            meshes = [o.mesh for o in scene.objects.values() if o.label != "floor"]
        else:
            meshes = list(scene)
        self.meshes = meshes
        self.bounds = np.array([m.bounds for m in meshes]).reshape(-1, 2, 3)   # (O, 2, 3)
        self.floor_height_m = floor_height_m

    # A ray from the point along this direction leaves a closed, outward-oriented solid first
    # through a face whose normal points along it iff the point is inside. Tilted off the axes so
    # it never runs along the boxes' faces. One embree first-hit query per point: 15x faster than
    # trimesh's contains (0.05 vs 0.83 s for 100k points in a counter), same answers on those
    # 100k points in each of four kitchen objects.
    _RAY = np.array([0.0123, 1.0, 0.0071]) / np.linalg.norm([0.0123, 1.0, 0.0071])

    def _inside(self, o: int, points: np.ndarray) -> np.ndarray:
        mesh = self.meshes[o]
        if mesh.is_watertight and mesh.is_winding_consistent:
            hit = mesh.ray.intersects_first(points, np.broadcast_to(self._RAY, points.shape))
            return (hit >= 0) & (mesh.face_normals[np.maximum(hit, 0)] @ self._RAY > 0)
        from circle_core.scenes.scene import winding_number

        return winding_number(mesh, points) > 0.5

    def frame_max_depth(self, vertices: np.ndarray) -> np.ndarray:
        """(T,) metres: per frame the deepest penetration of any vertex. vertices: (T, V, 3)."""
        vertices = np.asarray(vertices, dtype=np.float64)
        best = np.maximum(self.floor_height_m - vertices[..., 1], 0.0).max(axis=1)   # (T,)
        lo, hi = vertices.min(axis=1), vertices.max(axis=1)                         # body boxes
        x = np.ascontiguousarray(vertices[..., 0], dtype=np.float32)                # (T, V)
        for o, mesh in enumerate(self.meshes):
            b_lo, b_hi = self.bounds[o]
            # 1. frames whose body box meets the object's box, then vertices inside that box
            #    (x first on a float32 copy, the other two axes on the survivors: ~3x cheaper)
            frames = np.flatnonzero(np.all((hi >= b_lo) & (lo <= b_hi), axis=1))
            if len(frames) == 0:
                continue
            xs = x[frames]
            ti, vi = np.nonzero((xs >= b_lo[0] - 1e-6) & (xs <= b_hi[0] + 1e-6))
            if len(ti) == 0:
                continue
            rows = frames[ti]
            cand = vertices[rows, vi]
            keep = np.all((cand >= b_lo) & (cand <= b_hi), axis=1)
            if not keep.any():
                continue
            cand, rows = cand[keep], rows[keep]
            # 2. inside the solid, 3. depth = distance to the object's surface
            inside = self._inside(o, cand)
            if inside.any():
                np.maximum.at(best, rows[inside], point_triangle_distance(cand[inside], mesh.triangles))
        return best

    def depths(self, points: np.ndarray) -> np.ndarray:
        """(N,) metres: penetration depth of each point (N, 3), 0 outside."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        depth = np.maximum(self.floor_height_m - points[:, 1], 0.0)
        for o, mesh in enumerate(self.meshes):
            cand = np.flatnonzero(np.all((points >= self.bounds[o, 0]) & (points <= self.bounds[o, 1]), axis=1))
            if len(cand) == 0:
                continue
            cand = cand[self._inside(o, points[cand])]
            if len(cand):
                depth[cand] = np.maximum(depth[cand], point_triangle_distance(points[cand], mesh.triangles))
        return depth


def point_triangle_distance(points: np.ndarray, triangles: np.ndarray,
                            chunk_terms: int = 100_000) -> np.ndarray:
    """Exact distance from each point to the nearest of a set of triangles.

    Per (point, triangle): the plane distance when the point projects inside the triangle, else
    the nearest of its three edges (segments); every term is a matrix product over points x
    triangles, so BLAS does the work. Written here because trimesh's closest_point (an r-tree
    candidate search per point) took 3 s for 28k points inside one 108-face counter; this is
    exact to 1e-14 against it and several times faster (tests/test_metrics.py checks both).
    Degenerate (zero-area) triangles count by their edges only.

    Args:
        points: (N, 3); triangles: (F, 3, 3) vertices a, b, c.
    Returns:
        (N,) float64 distances.
    """
    p_all = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    tri = np.asarray(triangles, dtype=np.float64)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    normal = np.cross(b - a, c - a)
    norm = np.linalg.norm(normal, axis=1)
    good = norm > 1e-14
    normal = np.where(good[:, None], normal / np.where(good, norm, 1.0)[:, None], 0.0)   # (F, 3)
    starts = np.stack([a, b, c])                                   # (3, F, 3) edge k starts here
    edges = np.stack([b - a, c - b, a - c])                        # (3, F, 3)
    inward = np.cross(normal[None], edges)                         # in-plane edge normals
    inward_off = (inward * starts).sum(-1)                         # (3, F)
    edge_len2 = np.maximum((edges ** 2).sum(-1), 1e-30)            # (3, F)
    start_dot_edge = (starts * edges).sum(-1)                      # (3, F)
    start_len2 = (starts ** 2).sum(-1)                             # (3, F)
    plane_off = (normal * a).sum(-1)                               # (F,)
    out = np.empty(len(p_all))
    step = max(1, chunk_terms // max(1, len(tri)))
    for s in range(0, len(p_all), step):
        p = p_all[s:s + step]                                      # (k, 3)
        p_len2 = (p ** 2).sum(-1)[:, None]                         # (k, 1)
        plane = p @ normal.T - plane_off                           # (k, F) signed plane distance
        side = [p @ inward[j].T - inward_off[j] for j in range(3)]  # (k, F) each
        inside = good & (((side[0] >= 0) & (side[1] >= 0) & (side[2] >= 0))
                         | ((side[0] <= 0) & (side[1] <= 0) & (side[2] <= 0)))
        edge_d2 = np.full(plane.shape, np.inf)
        for j in range(3):
            along = p @ edges[j].T - start_dot_edge[j]             # (p - start) . edge
            t = np.clip(along / edge_len2[j], 0.0, 1.0)
            # |p - start - t edge|^2 expanded into products of p with the triangle constants
            d2 = p_len2 - 2.0 * (p @ starts[j].T) + start_len2[j] - 2.0 * t * along + t * t * edge_len2[j]
            np.minimum(edge_d2, d2, out=edge_d2)
        d2 = np.where(inside, plane * plane, edge_d2)
        out[s:s + step] = np.sqrt(np.maximum(d2.min(axis=1), 0.0))
    return out


def frame_penetration_m(vertices: np.ndarray, collider: SceneCollider) -> np.ndarray:
    """Per frame, the deepest penetration of any vertex: (T,) metres. vertices: (T, V, 3)."""
    return collider.frame_max_depth(vertices)


def cumulative_collision_depth_m(frame_depths_m: np.ndarray,
                                 config: MetricsConfig = MetricsConfig()) -> float:
    """Sum over frames of the per-frame depths, frames under the 2 cm threshold dropped."""
    d = np.asarray(frame_depths_m, dtype=np.float64)
    return float(d[d >= config.collision_min_depth_m].sum())


# --- per sequence and averaged ---------------------------------------------------------------------

def sequence_metrics(pred: BodyMotion, gt: BodyMotion, collider: SceneCollider | None,
                     wrist: int = 21, rate_hz: float = 20.0,
                     config: MetricsConfig = MetricsConfig()) -> dict[str, float]:
    """All eight metrics of one generated sequence (units as in ``METRIC_KEYS``).

    Args:
        pred: the generated motion; gt: its ground truth, same length and vertex layout.
        collider: the sequence's scene (None: collision depth reported as NaN).
        wrist: the reaching wrist (21 right, the paper's; 20 for left-hand reaches).
        rate_hz: frame rate (20 FPS in the paper).
    """
    if len(pred) != len(gt) or pred.vertices.shape[1:] != gt.vertices.shape[1:]:
        raise ConfigError(None, f"prediction ({len(pred)} frames, {pred.vertices.shape[1:]}) and "
                                f"ground truth ({len(gt)} frames, {gt.vertices.shape[1:]}) differ",
                          where="sequence_metrics")
    err = final_wrist_error_m(pred.joints, gt.joints, wrist)
    collision = (float("nan") if collider is None else
                 cumulative_collision_depth_m(frame_penetration_m(pred.vertices, collider), config))
    return {
        "success_rate": 100.0 if err < config.success_threshold_m else 0.0,
        "dist_to_goal_cm": 100.0 * err,
        "collision_depth_cm": 100.0 * collision,
        "foot_sliding_pct": 100.0 * foot_sliding_fraction(pred.vertices, rate_hz, config),
        "mvpe_cm": 100.0 * mean_position_error_m(pred.vertices, gt.vertices),
        "mjpe_cm": 100.0 * mean_position_error_m(pred.joints, gt.joints),
        "root_trans_err_cm": 100.0 * mean_position_error_m(pred.root_translation, gt.root_translation),
        "joint_orn_err": root_orientation_error(pred.root_rotmat, gt.root_rotmat),
    }


def average_metrics(per_sequence: list[dict[str, float]]) -> dict[str, float]:
    """Mean of each metric over sequences (NaNs ignored; NaN if none)."""
    out = {}
    for k in METRIC_KEYS:
        v = np.array([m[k] for m in per_sequence if k in m], dtype=np.float64)
        v = v[np.isfinite(v)]
        out[k] = float(v.mean()) if len(v) else float("nan")
    return out


# --- Tables 2 and 3 ---------------------------------------------------------------------------------

def format_table(rows: list[dict], digits: int = 2) -> str:
    """Tables 2/3 of the paper as Markdown: one block per split, rows Ground truth, NO-SCENE,
    GOAL, Ours (BPS), Ours (PN2) (those present), eight metric columns.

    Args:
        rows: dicts with "model" (``MODEL_LABELS`` keys, or any other name, listed last), "split"
            and the ``METRIC_KEYS``.
    """
    order = list(MODEL_LABELS)
    header = "| Test split | Model | " + " | ".join(COLUMN_LABELS) + " |"
    lines = [header, "|" + "---|" * (2 + len(COLUMN_LABELS))]
    splits = []
    for r in rows:
        if r.get("split") not in splits:
            splits.append(r.get("split"))
    for split in splits:
        group = [r for r in rows if r.get("split") == split]
        group.sort(key=lambda r: (order.index(r["model"]) if r["model"] in order else len(order)))
        for i, r in enumerate(group):
            cells = [str(split or "").capitalize() if i == 0 else "",
                     MODEL_LABELS.get(r["model"], str(r["model"]))]
            for k in METRIC_KEYS:
                v = r.get(k)
                cells.append("—" if v is None or not np.isfinite(v) else f"{v:.{digits}f}")
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


__all__ = ["METRIC_KEYS", "MODEL_LABELS", "MetricsConfig", "BodyMotion", "final_wrist_error_m",
           "mean_position_error_m", "root_orientation_error", "foot_sliding_fraction",
           "SceneCollider", "point_triangle_distance", "frame_penetration_m", "cumulative_collision_depth_m",
           "sequence_metrics", "average_metrics", "format_table"]
