"""The studio's optical marker set: Vicon Plug-in Gait full-body names plus extras, placed on the
body model's skin and moved with it.

Placement (:func:`place_markers`, once per subject): each marker has an anatomical rule, a ray
from a rest-pose joint (or a point between joints) in a body direction; the marker's vertex is the
skin vertex farthest along that ray among those near it and bound mostly to the listed body
segments. The marker sits ``offset_m`` (9.5 mm: MoSh++'s marker-to-skin distance for body
markers) out along the vertex normal.

Motion (:func:`marker_positions`): the offset point is skinned with its vertex's skinning weights
(linear blend skinning of the 22 joints), so a marker rides on the skin, including the skin's
rotation, and only M points are skinned per frame.

Names: the 39 Plug-in Gait full-body markers (LFHD ... RTOE) and 14 common extras (ARIEL head
top, T8, medial knee / ankle / elbow, 1st and 5th metatarsal heads, thumb): 53 markers.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from circle_core.skeleton import SMPLX_JOINT_NAMES

_J = {name: i for i, name in enumerate(SMPLX_JOINT_NAMES)}

# Marker-to-skin distance for body markers (MoSh++, paper's fitting anchor), metres.
MARKER_OFFSET_M = 0.0095
# Vertices within this distance of a marker's ray are candidates (doubled until some are found).
RAY_RADIUS_M = 0.02


@dataclass(frozen=True)
class MarkerRule:
    """Where a marker goes on a rest-pose body.

    Attributes:
        name: Vicon label.
        origin: joints whose weighted mean is the ray origin: ((joint, weight), ...).
        shift: (3,) metres added to the origin (body axes at rest: +X right, +Y up, -Z forward).
        direction: (3,) ray direction, same axes (normalised).
        segments: joints whose skinning the vertex must be bound to (largest weight among them).
    """

    name: str
    origin: tuple[tuple[str, float], ...]
    shift: tuple[float, float, float]
    direction: tuple[float, float, float]
    segments: tuple[str, ...]


def _side_rules() -> list[MarkerRule]:
    rules: list[MarkerRule] = []
    for s, sx in (("L", -1.0), ("R", 1.0)):
        side = "left" if s == "L" else "right"
        j = lambda n: f"{side}_{n}"  # noqa: E731
        hand = (j("wrist"),)
        rules += [
            MarkerRule(f"{s}FHD", (("head", 1.0),), (0.0, 0.075, 0.0), (0.45 * sx, 0.3, -1.0),
                       ("head",)),
            MarkerRule(f"{s}BHD", (("head", 1.0),), (0.0, 0.06, 0.0), (0.45 * sx, 0.15, 1.0),
                       ("head",)),
            MarkerRule(f"{s}SHO", ((j("shoulder"), 1.0),), (0.0, 0.0, 0.0), (0.25 * sx, 1.0, 0.0),
                       (j("shoulder"), j("collar"))),
            MarkerRule(f"{s}UPA", ((j("shoulder"), 0.45), (j("elbow"), 0.55)), (0.0, 0.0, 0.0),
                       (sx, 0.0, 0.45), (j("shoulder"),)),
            MarkerRule(f"{s}ELB", ((j("elbow"), 1.0),), (0.0, 0.0, 0.0), (sx, 0.0, 0.35),
                       (j("shoulder"), j("elbow"))),
            MarkerRule(f"{s}ELBI", ((j("elbow"), 1.0),), (0.0, 0.0, 0.0), (-sx, 0.0, -0.2),
                       (j("shoulder"), j("elbow"))),
            MarkerRule(f"{s}FRM", ((j("elbow"), 0.45), (j("wrist"), 0.55)), (0.0, 0.0, 0.0),
                       (sx, 0.0, 0.6), (j("elbow"),)),
            MarkerRule(f"{s}WRA", ((j("wrist"), 1.0),), (0.0, 0.0, 0.0), (0.3 * sx, 0.0, -1.0),
                       (j("elbow"), j("wrist"))),
            MarkerRule(f"{s}WRB", ((j("wrist"), 1.0),), (0.0, 0.0, 0.0), (0.3 * sx, 0.0, 1.0),
                       (j("elbow"), j("wrist"))),
            MarkerRule(f"{s}FIN", ((j("wrist"), 1.0),), (0.04 * sx, -0.06, -0.03),
                       (sx, 0.0, 0.15), hand),
            MarkerRule(f"{s}THM", ((j("wrist"), 1.0),), (0.02 * sx, -0.05, -0.03),
                       (0.0, 0.0, -1.0), hand),
            MarkerRule(f"{s}ASI", (("pelvis", 1.0),), (0.11 * sx, 0.05, 0.0), (0.0, 0.0, -1.0),
                       ("pelvis",)),
            MarkerRule(f"{s}PSI", (("pelvis", 1.0),), (0.05 * sx, 0.07, 0.0), (0.0, 0.0, 1.0),
                       ("pelvis", "spine1")),
            MarkerRule(f"{s}THI", ((j("hip"), 0.4), (j("knee"), 0.6)), (0.0, 0.0, 0.0),
                       (sx, 0.0, -0.25), (j("hip"),)),
            MarkerRule(f"{s}KNE", ((j("knee"), 1.0),), (0.0, 0.0, 0.0), (sx, 0.0, 0.0),
                       (j("hip"), j("knee"))),
            MarkerRule(f"{s}KNI", ((j("knee"), 1.0),), (0.0, 0.0, 0.0), (-sx, 0.0, 0.0),
                       (j("hip"), j("knee"))),
            MarkerRule(f"{s}TIB", ((j("knee"), 0.45), (j("ankle"), 0.55)), (0.0, 0.0, 0.0),
                       (sx, 0.0, -0.35), (j("knee"),)),
            MarkerRule(f"{s}ANK", ((j("ankle"), 1.0),), (0.0, 0.0, 0.0), (sx, 0.0, 0.0),
                       (j("knee"), j("ankle"))),
            MarkerRule(f"{s}MED", ((j("ankle"), 1.0),), (0.0, 0.0, 0.0), (-sx, 0.0, 0.0),
                       (j("knee"), j("ankle"))),
            MarkerRule(f"{s}HEE", ((j("ankle"), 1.0),), (0.0, -0.035, 0.0), (0.0, -0.1, 1.0),
                       (j("ankle"),)),
            MarkerRule(f"{s}TOE", ((j("ankle"), 0.25), (j("foot"), 0.75)), (0.0, 0.0, 0.0),
                       (0.0, 1.0, -0.15), (j("ankle"), j("foot"))),
            MarkerRule(f"{s}MT1", ((j("foot"), 1.0),), (0.0, 0.0, 0.02), (-sx, 0.3, 0.0),
                       (j("ankle"), j("foot"))),
            MarkerRule(f"{s}MT5", ((j("foot"), 1.0),), (0.0, 0.0, 0.03), (sx, 0.3, 0.0),
                       (j("ankle"), j("foot"))),
        ]
    return rules


_CENTRE_RULES = [
    MarkerRule("ARIEL", (("head", 1.0),), (0.0, 0.0, 0.0), (0.0, 1.0, 0.05), ("head",)),
    MarkerRule("C7", (("neck", 1.0),), (0.0, 0.0, 0.0), (0.0, 0.25, 1.0),
               ("neck", "spine3")),
    MarkerRule("T8", (("spine3", 0.6), ("spine2", 0.4)), (0.0, 0.0, 0.0), (0.0, 0.0, 1.0),
               ("spine2", "spine3")),
    MarkerRule("T10", (("spine2", 1.0),), (0.0, -0.02, 0.0), (0.0, 0.0, 1.0),
               ("spine1", "spine2")),
    MarkerRule("CLAV", (("neck", 1.0),), (0.0, -0.06, 0.0), (0.0, 0.0, -1.0),
               ("spine3", "neck")),
    MarkerRule("STRN", (("spine3", 1.0),), (0.0, -0.05, 0.0), (0.0, 0.0, -1.0),
               ("spine2", "spine3")),
    MarkerRule("RBAK", (("spine3", 1.0),), (0.09, 0.04, 0.0), (0.0, 0.0, 1.0),
               ("spine3", "right_collar")),
]

MARKER_RULES: tuple[MarkerRule, ...] = tuple(
    [r for r in _CENTRE_RULES if r.name in ("ARIEL",)]
    + sorted(_side_rules(), key=lambda r: r.name[1:] + r.name[0])
    + [r for r in _CENTRE_RULES if r.name != "ARIEL"])
MARKER_NAMES: tuple[str, ...] = tuple(r.name for r in MARKER_RULES)


@dataclass
class MarkerSet:
    """One subject's placed markers.

    Attributes:
        labels: (M,) Vicon names.
        vertex_ids: (M,) int64 skin vertex each marker rides on.
        rest_points: (M, 3) metres, rest pose (Y-up world): marker centres ``offset_m`` off the skin.
        weights: (M, 22) skinning weights of the marker's vertex (rows sum to 1).
        offset_m: marker-to-skin distance used.
    """

    labels: tuple[str, ...]
    vertex_ids: np.ndarray
    rest_points: np.ndarray
    weights: np.ndarray
    offset_m: float = MARKER_OFFSET_M

    def index(self, label: str) -> int:
        return self.labels.index(label)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (V, 3) of a triangle mesh (faces counter-clockwise seen
    from outside), as trimesh computes them, without building a Trimesh."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # area-weighted
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def place_markers(rest_vertices: np.ndarray, faces: np.ndarray, skin_weights: np.ndarray,
                  rest_joints: np.ndarray, skin_vertex_ids: np.ndarray | None = None,
                  offset_m: float = MARKER_OFFSET_M,
                  rules: tuple[MarkerRule, ...] = MARKER_RULES) -> MarkerSet:
    """Place the marker set on one body.

    Args:
        rest_vertices: (V, 3) metres, rest pose, Y-up world (body faces -Z, right is +X).
        faces: (F, 3) triangles.
        skin_weights: (V, 22) per-vertex joint weights.
        rest_joints: (22, 3) metres, rest pose.
        skin_vertex_ids: optional outer-skin vertices (no eyeballs / mouth); default all.
        offset_m: marker centre distance from the skin along the normal.
        rules: the marker rules (default :data:`MARKER_RULES`).
    Returns:
        MarkerSet in ``rules`` order.
    """
    v = np.asarray(rest_vertices, dtype=np.float64)
    w = np.asarray(skin_weights, dtype=np.float64)
    rest = np.asarray(rest_joints, dtype=np.float64)
    normals = vertex_normals(v, faces)
    pool = np.arange(len(v)) if skin_vertex_ids is None else np.asarray(skin_vertex_ids)
    dominant = np.argmax(w[pool], axis=1)
    ids, points = [], []
    for rule in rules:
        seg = np.array([_J[s] for s in rule.segments])
        # bound mostly to the listed segments: their largest weight is the vertex's largest
        allowed = np.isin(dominant, seg)
        cand = pool[allowed]
        origin = sum(wt * rest[_J[name]] for name, wt in rule.origin) / sum(
            wt for _, wt in rule.origin) + np.asarray(rule.shift)
        d = np.asarray(rule.direction, dtype=np.float64)
        d /= np.linalg.norm(d)
        rel = v[cand] - origin
        t = rel @ d
        perp = np.linalg.norm(rel - t[:, None] * d, axis=1)
        radius = RAY_RADIUS_M
        pick = None
        while pick is None and radius < 0.5:
            ok = (t > 0) & (perp < radius)
            if ok.any():
                pick = cand[ok][np.argmax(t[ok])]
            radius *= 2.0
        if pick is None:  # no vertex along the ray at all: the nearest allowed vertex
            pick = cand[np.argmin(np.linalg.norm(rel, axis=1))]
        ids.append(int(pick))
        points.append(v[pick] + offset_m * normals[pick])
    ids_arr = np.asarray(ids, dtype=np.int64)
    return MarkerSet(labels=tuple(r.name for r in rules), vertex_ids=ids_arr,
                     rest_points=np.asarray(points), weights=w[ids_arr].copy(), offset_m=offset_m)


def marker_positions(markers: MarkerSet, global_rotmats: np.ndarray, posed_joints: np.ndarray,
                     rest_joints: np.ndarray) -> np.ndarray:
    """Skin the marker points with their vertices' weights (linear blend skinning).

    Joint j's transform is ``x -> R_j (x - rest_j) + p_j``; a marker moves by the weight-blended
    transforms (the body model's own skinning, applied to the offset point).

    Args:
        markers: the subject's MarkerSet.
        global_rotmats: (F, 22, 3, 3) global joint rotations.
        posed_joints: (F, 22, 3) metres, posed joints in the world (``trans`` included).
        rest_joints: (22, 3) metres, rest joints.
    Returns:
        (F, M, 3) metres, Y-up world.
    """
    r = np.asarray(global_rotmats, dtype=np.float64)
    p = np.asarray(posed_joints, dtype=np.float64)
    rest = np.asarray(rest_joints, dtype=np.float64)
    return skin_points(markers.rest_points, markers.weights, r, p, rest)


def skin_points(rest_points: np.ndarray, weights: np.ndarray, global_rotmats: np.ndarray,
                posed_joints: np.ndarray, rest_joints: np.ndarray) -> np.ndarray:
    """Linear blend skinning of arbitrary rest points.

    Args:
        rest_points: (N, 3) metres, rest pose. weights: (N, 22), rows summing to 1.
        global_rotmats: (F, 22, 3, 3). posed_joints: (F, 22, 3) metres (trans included).
        rest_joints: (22, 3) metres.
    Returns:
        (F, N, 3) metres.
    """
    f = len(global_rotmats)
    t = posed_joints - (global_rotmats @ rest_joints[..., None])[..., 0]      # (F, 22, 3)
    # [R_j | t_j] flattened per joint; blended[f, n] = sum_j w[n, j] [R_j | t_j]  (one matmul)
    affine = np.concatenate([global_rotmats.reshape(f, 22, 9), t], axis=2)     # (F, 22, 12)
    blended = weights @ affine                                                # (F, N, 12)
    rot = blended[..., :9].reshape(f, -1, 3, 3)
    return (rot @ rest_points[..., None])[..., 0] + blended[..., 9:]


__all__ = ["MARKER_OFFSET_M", "MarkerRule", "MARKER_RULES", "MARKER_NAMES", "MarkerSet",
           "vertex_normals", "place_markers", "marker_positions", "skin_points"]
