"""One synthetic capture session: plan -> actor -> sensors -> the raw files + ground truth.

Writes exactly DESIGN.md's raw session layout::

    <out>/<session_id>/session.json      circle.session/1 (subject, mocap block, A.1 samples)
    <out>/<session_id>/plan.json         the sequences captured (circle.plan/1)
    <out>/<session_id>/mocap/<clip>.bvh  Shogun-style skeleton, 120 FPS (units/up: mocap block)
    <out>/<session_id>/mocap/<clip>.c3d  labelled markers, mm, Z up, gaps NaN / residual -1
    <out>/<session_id>/vr/<clip>.json    circle.vr-log/1 on the headset clock
    <out>/<session_id>/truth/clips.json  {clip_id: {offset_ms, faults, kind, goal, ...}}
    <out>/<session_id>/truth/<clip>.npz  joints (F, 22, 3), body parameters, true markers, metrics
    <out>/<session_id>/truth/session.json  the subject's body, the planar offset o, the config

Frames. The scene (and the VR app, hence the headset and the goals) lives in the world frame;
the mocap volume is that frame shifted by the A.1 planar offset: ``p_mocap = p_world - o``,
``o = (o_x, 0, o_z)``. So the raw BVH / C3D, converted to world axes by ingest, are the truth
minus ``o``; the headset log and the goals are in the world frame; the truth (joints, markers,
body parameters, goal) is in the world frame, and ``planar_offset_m`` (truth) is ``o``.

Clocks. Each clip's headset log starts at ``t0`` (headset clock, ms); the app asks the mocap to
record a few ms later (``mocap_request_ms``); the first mocap frame comes a latency later. The
truth ``offset_ms`` is DESIGN.md's: the headset time of mocap frame 0, so
``t_headset_ms = frame * 1000 / 120 + offset_ms``. The actor is simulated from the log's start
(the pre-roll the mocap misses) to the mocap's stop (a stop latency after the log ends).

Truth. ``clips.json`` per clip: ``offset_ms`` (above), ``faults`` (any of ``gaps``,
``marker_swap``, ``joint_jump``, ``static``) with ``fault_details`` (``gaps``: [label, start,
end) per true marker, moved with a swap; ``marker_swap``: labels and [start, end) mocap frames;
``joint_jump``: SMPL-X joint name, frames, angle), ``kind``, ``goal``, ``sequence_id``, ``scene``,
``task``, ``hand``, ``frames``, ``latency_ms``, ``completed`` / ``completion_distance_m`` (as the
VR log), ``foot_sliding_pct`` (20 FPS, paper's metric), ``collision_depth_cm`` (cumulative, 2 cm
filter) and ``max_penetration_cm``, ``reach`` (the posture), ``events_frame`` (mocap frames of the
first step, the reach, ...). ``<clip>.npz``: ``joints`` (F, 22, 3), ``root_orient`` (F, 3),
``pose_body`` (F, 63), ``trans`` (F, 3), ``shape``, ``body_model``, ``gender``, ``rate_hz``,
``markers`` (F, M, 3) true marker centres (no noise, no gaps, no swap), ``marker_labels``,
``marker_vertex_ids``, ``marker_offset_m``, ``planar_offset_m``, ``offset_ms``,
``frame_penetration_m`` (20 FPS), ``foot_sliding_pct``, ``collision_depth_cm``; float32, world
frame. Sequences the actor could not perform are listed in ``truth/session.json``.

Same seed, same bytes: every random draw comes from ``numpy.random.default_rng`` streams keyed by
(seed, clip index, purpose); no wall clock; torch and BLAS on one thread while capturing.
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from circle_core.atomic import write_json, write_npz
from circle_core.errors import NavigationError
from circle_core.frames import world_rotation_to_vicon, world_to_vicon
from circle_core.io.bvh import make_motion, write_bvh
from circle_core.io.c3d import write_c3d
from circle_core.io.session import CalibrationSamples, MocapSettings, Session, write_session
from circle_core.io.session import Subject as SessionSubject
from circle_core.io.vrlog import VRLogMeta, write_vr_log
from circle_core.progress import ProgressFn, report
from circle_core.skeleton import SMPLX_JOINT_NAMES, SMPLX_PARENTS
from circle_core.studio import sensors
from circle_core.studio.actor import (
    BodyDims,
    Motion,
    plan_reach,
    refine_reach,
    stance_candidates,
    synthesize_clip,
    synthesize_static,
)
from circle_core.studio.config import StudioConfig
from circle_core.studio.markers import MarkerSet, marker_positions, place_markers, skin_points

TRUTH_FORMAT = "circle.studio-truth/1"
# Shogun-style names of the 22 body joints (the CIRCLE release's target bones are "RightHand" /
# "LeftHand").
SHOGUN_NAMES: tuple[str, ...] = (
    "Hips", "LeftUpLeg", "RightUpLeg", "Spine", "LeftLeg", "RightLeg", "Spine1", "LeftFoot",
    "RightFoot", "Spine2", "LeftToeBase", "RightToeBase", "Neck", "LeftShoulder",
    "RightShoulder", "Head", "LeftArm", "RightArm", "LeftForeArm", "RightForeArm", "LeftHand",
    "RightHand",
)
_J = {name: i for i, name in enumerate(SMPLX_JOINT_NAMES)}
# Seconds between clips on the headset clock: after a reach / across a scene change.
_GAP_S = (0.6, 2.5)
_SCENE_CHANGE_S = (40.0, 80.0)
_METRIC_RATE_HZ = 20.0  # the paper's metrics run on 20 FPS sequences
_METRIC_VERTICES = 2500  # evenly spread skin vertices for the ground-truth metrics
_SOLE_HEIGHT_M = 0.04  # ... plus every vertex this close to the ground at rest
_COLLISION_MIN_DEPTH_M = 0.02  # paper: collisions under 2 cm are filtered out


# ------------------------------------------------------------------------------------------------
# Subjects
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Subject:
    """A synthetic actor: a body shape and what session.json says about it.

    Attributes:
        subject_id: e.g. "p01".
        shape: (S,) body model shape values (anny: gender, age, muscle, weight, height,
            proportions, each in [0, 1]).
        height_m: standing height of the rest mesh.
        gender: "female" | "male" | "neutral".
    """

    subject_id: str
    shape: tuple[float, ...]
    height_m: float
    gender: str


def make_subjects(count: int, seed: int, body=None) -> list[Subject]:
    """``count`` different bodies drawn from ``seed`` (adult phenotypes, 1.55-1.95 m or so).

    Args:
        body: a loaded BodyModel (default: the anny model).
    """
    import torch

    body = body if body is not None else _body_model("anny")
    rng = np.random.default_rng([seed, 0x5B])
    out = []
    for k in range(count):
        if body.shape_dim == 6:
            gender = float(rng.uniform(0.05, 0.95))
            # anny: age 2/3 = young adult; height 0.22..0.52 -> ~1.55..1.92 m
            shape = (gender, float(rng.uniform(0.62, 0.78)), float(rng.uniform(0.3, 0.7)),
                     float(rng.uniform(0.3, 0.7)), float(rng.uniform(0.22, 0.52)),
                     float(rng.uniform(0.35, 0.65)))
            label = "female" if gender > 0.5 else "male"
        else:  # SMPL-X betas
            shape = tuple(float(x) for x in rng.normal(0.0, 0.8, body.shape_dim))
            label = "neutral"
        verts = body.rest_vertices(torch.tensor([shape], dtype=body.dtype))[0] \
            if hasattr(body, "rest_vertices") else None
        if verts is not None:
            height = float(verts[:, 1].max() - verts[:, 1].min())
        else:
            height = float(body.rest_joints(torch.tensor([shape], dtype=body.dtype))[0, 15, 1]) * 1.1
        out.append(Subject(subject_id=f"p{k + 1:02d}", shape=tuple(round(x, 6) for x in shape),
                           height_m=round(height, 4), gender=label))
    return out


_BODY_CACHE: dict = {}


def _body_model(name: str):
    """The body model, loaded once per process."""
    if name not in _BODY_CACHE:
        from circle_core.body import load_body_model

        _BODY_CACHE[name] = load_body_model(name, dtype=__import__("torch").float64)
    return _BODY_CACHE[name]


@dataclass
class SubjectRig:
    """Everything per subject the session needs (built once).

    Attributes:
        dims: actor skeleton; markers: placed marker set; head: head top / eye geometry;
        rest_vertices: (V, 3) metres; end_sites: {name: (parent joint, (3,) rest offset)}.
    """

    subject: Subject
    shape_t: object
    dims: BodyDims
    markers: MarkerSet
    head: sensors.HeadGeometry
    rest_vertices: np.ndarray
    end_sites: dict
    collision_points: np.ndarray | None = None
    collision_weights: np.ndarray | None = None
    metric_vertex_ids: np.ndarray | None = None


def build_rig(body, subject: Subject) -> SubjectRig:
    """Rest skeleton, markers and head geometry of one subject on ``body``."""
    import torch

    key = (id(body), subject)
    if key in _RIG_CACHE:
        return _RIG_CACHE[key]
    shape_t = torch.tensor([subject.shape], dtype=body.dtype)
    with torch.no_grad():
        rest_j = body.rest_joints(shape_t)[0].double().cpu().numpy()
        rest_v = body.rest_vertices(shape_t)[0].double().cpu().numpy()
    weights = body.skin_weights.double().cpu().numpy()
    skin = getattr(body, "skin_vertex_ids", None)
    dims = BodyDims.from_rest(rest_j, rest_v)
    markers = place_markers(rest_v, body.faces, weights, rest_j, skin)
    head = sensors.head_geometry(rest_v, weights, rest_j, skin)
    bps = np.asarray(body.bps_vertex_ids)
    rig = SubjectRig(subject=subject, shape_t=shape_t, dims=dims, markers=markers, head=head,
                      rest_vertices=rest_v, end_sites=_end_sites(rest_v, weights, rest_j, head),
                      collision_points=rest_v[bps], collision_weights=weights[bps],
                      metric_vertex_ids=_metric_vertex_ids(body))
    _RIG_CACHE[key] = rig
    return rig


def _metric_vertex_ids(body) -> np.ndarray:
    """(K,) an even subset of the skin for collision depth (farthest-point sampled on the
    default body once per process; the mesh topology is the same for every shape)."""
    key = (body.name, body.num_vertices)
    if key not in _METRIC_IDS:
        import torch

        from circle_core.body.sampling import farthest_point_sampling

        with torch.no_grad():
            v = body.rest_vertices(body.default_shape())[0].double().cpu().numpy()
        skin = getattr(body, "skin_vertex_ids", None)
        count = min(_METRIC_VERTICES, len(v) if skin is None else len(skin))
        spread = farthest_point_sampling(v, count, seed=0, candidates=skin)
        soles = np.flatnonzero(v[:, 1] < v[:, 1].min() + _SOLE_HEIGHT_M)
        _METRIC_IDS[key] = np.unique(np.concatenate([spread, soles]))
    return _METRIC_IDS[key]


_METRIC_IDS: dict = {}
_RIG_CACHE: dict = {}


def _end_sites(rest_v: np.ndarray, weights: np.ndarray, rest_j: np.ndarray,
               head: sensors.HeadGeometry) -> dict:
    """BVH End Sites: head top (the A.1 head-top point), finger tips, toe tips (rest offsets)."""
    dom = np.argmax(weights, axis=1)
    out = {"Head": (_J["head"], head.top)}
    for side in ("left", "right"):
        wr = _J[f"{side}_wrist"]
        hv = rest_v[dom == wr]
        fore = rest_j[wr] - rest_j[_J[f"{side}_elbow"]]
        fore /= np.linalg.norm(fore)
        tip = hv[np.argmax((hv - rest_j[wr]) @ fore)] if len(hv) else rest_j[wr] + 0.18 * fore
        out[f"{side.capitalize()}Hand"] = (wr, tip - rest_j[wr])
        toe = _J[f"{side}_foot"]
        tv = rest_v[dom == toe]
        tip = tv[np.argmin(tv[:, 2])] if len(tv) else rest_j[toe] + np.array([0, 0, -0.06])
        out[f"{side.capitalize()}ToeBase"] = (toe, np.array([0.0, 0.0, tip[2] - rest_j[toe, 2]]))
    return out


# ------------------------------------------------------------------------------------------------
# Clips
# ------------------------------------------------------------------------------------------------

@dataclass
class ClipPlan:
    """What one clip performs (before sensors).

    Attributes:
        clip_id, kind ("reaching" | "transition"), spec (the SequenceSpec it belongs to; for a
        transition the one it leads to), motion (actor timeline), static (the static fault).
    """

    clip_id: str
    kind: str
    spec: object
    motion: Motion
    start_xyz: list
    goal_xyz: list | None
    static: bool = False


def _rng(seed: int, *keys) -> np.random.Generator:
    return np.random.default_rng([int(seed) & 0xFFFFFFFF] + [int(k) & 0xFFFFFFFF for k in keys])


def _key(text: str) -> int:
    return zlib.crc32(text.encode())


class _SceneCache:
    """Scenes, their navigation grids and colliders, loaded once per session."""

    def __init__(self, scenes_dir: Path, grid_config):
        self.scenes_dir = Path(scenes_dir)
        self.grid_config = grid_config
        self._scenes: dict = {}

    def body_collider(self, scene_id: str, rig: "SubjectRig"):
        """``collide`` for ``plan_reach``: the deepest penetration of the subject's BPS skin
        vertices (the paper's 699) into the scene, per candidate posture."""
        _, _, collider = self.get(scene_id)

        def collide(global_rotmats: np.ndarray, joints: np.ndarray) -> np.ndarray:
            pts = skin_points(rig.collision_points, rig.collision_weights, global_rotmats,
                               joints, rig.dims.rest)                          # (K, N, 3)
            return collider.depths(pts.reshape(-1, 3)).reshape(pts.shape[:2]).max(axis=1)

        return collide

    def get(self, scene_id: str):
        if scene_id not in self._scenes:
            from circle_core.evaluation.metrics import SceneCollider
            from circle_core.scenes import load_scene, occupancy_grid

            sc = load_scene(self.scenes_dir / scene_id)
            # The floor object adds nothing to the collider's own floor plane (y = 0), and a rug
            # or mat thinner than the 2 cm collision filter can never count; both cost a
            # point-in-solid test for every sole vertex, so they are left out (same metric).
            solids = [o.mesh for o in sc.objects.values() if o.label != "floor"
                      and float(np.ptp(o.mesh.bounds[:, 1])) >= _COLLISION_MIN_DEPTH_M]
            self._scenes[scene_id] = (sc, occupancy_grid(sc, self.grid_config),
                                      SceneCollider(solids))
        return self._scenes[scene_id]


def _path(grid, a_xz: np.ndarray, b_xz: np.ndarray) -> np.ndarray:
    """A floor path a -> b; a straight line when the grid cannot connect them."""
    from circle_core.scenes import nearest_free, shortest_path

    try:
        a = nearest_free(grid, a_xz)
        b = nearest_free(grid, b_xz)
        mid = shortest_path(grid, a, b)
        pts = [np.asarray(a_xz)[None], mid, np.asarray(b_xz)[None]]
        return _dedupe(np.concatenate(pts))
    except NavigationError:
        return np.stack([a_xz, b_xz])


def _surface_normal(scene, goal: np.ndarray) -> tuple[float, float, float] | None:
    """Unit direction from the scene surface nearest to ``goal`` toward it (the hand must not
    point into that surface), or None when the goal touches nothing near."""
    import trimesh

    closest, dist, _ = trimesh.proximity.closest_point(scene.mesh, goal[None])
    if not np.isfinite(dist[0]) or dist[0] > 0.3 or dist[0] < 1e-6:
        return None
    n = (goal - closest[0]) / dist[0]
    return (float(n[0]), float(n[1]), float(n[2]))


def _dedupe(p: np.ndarray) -> np.ndarray:
    keep = np.concatenate([[True], np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-6])
    return p[keep]


def _plan_clips(rig: SubjectRig, sequences: list, scenes: _SceneCache, config: StudioConfig,
                seed: int, progress: ProgressFn | None) -> tuple[list[ClipPlan], list, dict]:
    """The actor's performance of up to ``config.sequences`` of ``sequences``.

    A sequence whose goal the actor cannot reach (out of reach from every stance, or only with
    the body deeper than ``actor.max_penetration_m`` inside furniture: under a bed, behind a
    cabinet) is skipped, as an operator would re-sample it; the next one is taken instead.

    Returns:
        the clips (reaching, with a transition before each one that follows another in the same
        scene), the sequences performed, and {sequence_id: reason} for the skipped ones.
    """
    from circle_core.scenes import nearest_free

    acfg = config.actor
    clips: list[ClipPlan] = []
    done: list = []
    skipped: dict = {}
    prev: tuple | None = None  # (scene, reach pose or None, xz, yaw)
    for spec in sequences:
        if len(done) >= config.sequences:
            break
        report(progress, len(done), config.sequences, f"actor: {spec.sequence_id}")
        scene, grid, _ = scenes.get(spec.scene)
        start_xz = np.array([spec.start[0], spec.start[2]], dtype=np.float64)
        start_yaw = math.radians(spec.start_heading_deg)
        goal = np.asarray(spec.goal, dtype=np.float64)
        rng = _rng(seed, len(done), _key("reaching"))
        static = bool(rng.random() < config.static_rate)
        reach = None
        if not static:
            comp = grid.component_of(nearest_free(grid, start_xz)[None])[0]
            cand = stance_candidates(goal, grid, comp)
            if len(cand) == 0:
                skipped[spec.sequence_id] = "no floor near the goal"
                continue
            reach = plan_reach(rig.dims, acfg, goal, spec.hand, cand,
                               collide=scenes.body_collider(spec.scene, rig),
                               surface_normal=_surface_normal(scene, goal))
            if reach.reach_ratio > acfg.max_reach:
                skipped[spec.sequence_id] = f"out of reach ({reach.reach_ratio:.2f} arm lengths)"
                continue
            if reach.penetration_m > acfg.max_penetration_m:
                skipped[spec.sequence_id] = (f"only reachable {100 * reach.penetration_m:.1f} cm "
                                             f"inside the furniture")
                continue
        # transition from the previous sequence's end (same scene only: a scene change resets
        # the app, the actor walks while no clip records)
        if prev is not None and prev[0] == spec.scene and config.transitions:
            t_rng = _rng(seed, len(done), _key("transition"))
            _, prev_reach, prev_xz, prev_yaw = prev
            path = _path(grid, prev_xz, start_xz)
            motion = synthesize_clip(rig.dims, acfg, t_rng, path, prev_yaw, start_yaw,
                                     initial_reach=prev_reach)
            clips.append(ClipPlan(f"c{len(clips):03d}_transition", "transition", spec, motion,
                                  [float(prev_xz[0]), 0.0, float(prev_xz[1])],
                                  [float(spec.start[0]), float(spec.start[1]),
                                   float(spec.start[2])]))
        if static:
            motion = synthesize_static(rig.dims, acfg, rng, start_xz, start_yaw,
                                       float(rng.uniform(3.0, 6.0)))
            prev = (spec.scene, None, start_xz, start_yaw)
        else:
            path = _path(grid, start_xz, np.asarray(reach.stance_xz))
            motion = synthesize_clip(rig.dims, acfg, rng, path, start_yaw, reach.yaw,
                                     final_reach=reach)
            prev = (spec.scene, reach, np.asarray(reach.stance_xz), reach.yaw)
        clips.append(ClipPlan(f"c{len(clips):03d}_reaching", "reaching", spec, motion,
                              [float(x) for x in spec.start], [float(x) for x in spec.goal],
                              static=static))
        done.append(spec)
    return clips, done, skipped


def _extend(motion: Motion, extra: int) -> None:
    """Hold the last pose for ``extra`` more frames (the mocap's stop latency)."""
    if extra <= 0:
        return
    p = motion.pose
    rep = lambda a: np.concatenate([a, np.repeat(a[-1:], extra, axis=0)])  # noqa: E731
    p.local_rotmats, p.global_rotmats = rep(p.local_rotmats), rep(p.global_rotmats)
    p.joints, p.trans = rep(p.joints), rep(p.trans)
    motion.t_s = np.arange(len(p.trans)) / motion.rate_hz
    if motion.planted is not None:
        motion.planted = np.concatenate([motion.planted, np.repeat(motion.planted[:, -1:], extra,
                                                                   axis=1)], axis=1)
    w = motion.events.get("w_reach")
    if w is not None:
        motion.events["w_reach"] = rep(w)


# ------------------------------------------------------------------------------------------------
# Writers
# ------------------------------------------------------------------------------------------------

def skeleton_bvh(rig: SubjectRig, local_rotmats: np.ndarray, pelvis_m: np.ndarray,
                 rate_hz: float, units: str, up: str):
    """The Shogun-style BVH motion of a clip.

    Args:
        local_rotmats: (F, 22, 3, 3) body local rotations (world-aligned rest frames).
        pelvis_m: (F, 3) metres, mocap frame (world axes): the pelvis joint.
        units, up: the file's unit and up axis.
    Returns:
        a ``circle_core.io.bvh.BVHMotion``: 22 joints, the root with 6 channels (position,
        ZXY rotation), the others ZXY rotations, End Sites at head top, finger and toe tips.
    """
    rest = rig.dims.rest
    offsets_world = rest - rest[np.maximum(np.asarray(SMPLX_PARENTS), 0)]
    offsets_world[0] = rest[0]
    offsets = world_to_vicon(offsets_world, units, up)
    # a rotation in capture axes is C^T R C; intrinsic Z-X-Y Euler angles (channel order)
    rot_file = world_rotation_to_vicon(local_rotmats.reshape(-1, 3, 3), up)
    euler = Rotation.from_matrix(rot_file).as_euler("ZXY", degrees=True).reshape(-1, 22, 3)
    pos = world_to_vicon(pelvis_m, units, up)
    motion = np.concatenate([pos, euler.reshape(len(euler), -1)], axis=1)
    channels = [("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")]
    channels += [("Zrotation", "Xrotation", "Yrotation")] * 21
    ends = list(rig.end_sites.values())
    return make_motion(list(SHOGUN_NAMES), list(SMPLX_PARENTS), offsets, channels, motion, rate_hz,
                       end_sites=[p for p, _ in ends],
                       end_site_offsets=world_to_vicon(np.array([o for _, o in ends]), units, up),
                       units=units, up_axis=up)


def _body_frames(body, rig: SubjectRig, motion: Motion, frames: np.ndarray, vertices: bool,
                 vertex_ids: np.ndarray | None = None):
    """Body model forward on ``frames`` of a motion (float64 torch)."""
    import torch

    ids = None if vertex_ids is None else torch.as_tensor(vertex_ids)

    lr = motion.pose.local_rotmats[frames]
    aa = Rotation.from_matrix(lr.reshape(-1, 3, 3)).as_rotvec().reshape(len(frames), 22, 3)
    aa_t = torch.as_tensor(aa, dtype=body.dtype)
    trans = torch.as_tensor(motion.pose.trans[frames], dtype=body.dtype)
    with torch.no_grad():
        out = body(rig.shape_t, aa_t[:, 0], aa_t[:, 1:].reshape(len(frames), 63), trans,
                   return_vertices=vertices, vertex_ids=ids)
    return aa, out


def _write_clip(out: Path, body, rig: SubjectRig, clip: ClipPlan, config: StudioConfig,
                seed: int, index: int, clock_ms: float, planar_offset: np.ndarray,
                scenes: _SceneCache) -> tuple[dict, float]:
    """Sensors for one clip: write its BVH, C3D and VR log and its truth; returns the clips.json
    entry and the headset clock at the clip's end."""
    rate = config.actor.mocap_rate_hz
    motion = clip.motion
    rng = _rng(seed, index, _key("sensors"))
    # 1. Clocks: request a few ms after the log starts, first frame a latency later.
    request_ms = clock_ms + float(rng.uniform(2.0, 15.0))
    latency = float(rng.uniform(*config.latency_ms))
    k0 = int(math.ceil((request_ms - clock_ms + latency) * rate / 1000.0 - 1e-9))
    log_end_actor_s = float(motion.t_s[-1])
    stop = int(round(float(rng.uniform(*config.stop_latency_ms)) * rate / 1000.0))
    _extend(motion, stop)
    n_actor = motion.n_frames
    k0 = min(k0, n_actor - 2)
    frames = np.arange(k0, n_actor)
    n = len(frames)
    offset_ms = clock_ms + k0 * 1000.0 / rate
    # 2. Truth body on the mocap frames (the body model's own FK).
    aa, bo = _body_frames(body, rig, motion, frames, vertices=False)
    joints = bo.joints.double().cpu().numpy()
    rotmats = bo.joint_rotmats.double().cpu().numpy()
    true_markers = marker_positions(rig.markers, rotmats, joints, rig.dims.rest)
    # 3. Markers: noise, gaps, faults; mocap frame (world - o) -> Vicon mm, Z up.
    faults: list[str] = []
    details: dict = {}
    obs = sensors.marker_observations(rng, true_markers - planar_offset, config.marker_noise_mm,
                                      config.gap_rate, config.gap_frames)
    if obs.gaps:
        faults.append("gaps")
        details["gaps"] = [[rig.markers.labels[k], s, e] for k, s, e in obs.gaps]
    if rng.random() < config.swap_rate:
        faults.append("marker_swap")
        details["marker_swap"] = sensors.swap_markers(rng, obs, rig.markers.labels)
    markers_mm = world_to_vicon(obs.markers_m, "mm", "z")
    cid = clip.clip_id
    write_c3d(out / "mocap" / f"{cid}.c3d", list(rig.markers.labels), markers_mm, rate,
              residuals=obs.residuals_mm)
    # 4. Skeleton BVH (mocap frame), with a joint jump where the truth says.
    local = motion.pose.local_rotmats[frames]
    if rng.random() < config.jump_rate:
        local, jump = sensors.jump_joint(rng, local)
        faults.append("joint_jump")
        details["joint_jump"] = jump
    bvh = skeleton_bvh(rig, local, joints[:, 0] - planar_offset, rate, config.bvh_units,
                       config.bvh_up_axis)
    write_bvh(out / "mocap" / f"{cid}.bvh", bvh)
    if clip.static:
        faults.append("static")
    # 5. Headset: head joint + eye offset at irregular headset times, world (= headset) frame.
    head_pos = motion.pose.joints[:, _J["head"]]
    head_rot = motion.pose.global_rotmats[:, _J["head"]]
    t_h = sensors.headset_times(rng, clock_ms, clock_ms + log_end_actor_s * 1000.0,
                                config.headset_hz, config.headset_jitter_ms,
                                config.headset_drop_rate)
    hs_pos, hs_quat = sensors.headset_track(t_h, clock_ms, rate, head_pos, head_rot, rig.head,
                                            np.zeros(3))
    spec = clip.spec
    wrist = _J["left_wrist"] if getattr(spec, "hand", "right") == "left" else _J["right_wrist"]
    completed, dist = None, None
    if clip.kind == "reaching":
        goal = np.asarray(spec.goal)
        # the app tests the live skeleton (mocap + o, i.e. the world) while it logs
        live = motion.pose.joints[: int(round(log_end_actor_s * rate)) + 1, wrist]
        d_all = np.linalg.norm(live - goal[None], axis=1)
        dist = float(d_all[-1])
        completed = bool(d_all.min() <= config.actor.completion_m)
    meta = VRLogMeta(clip_id=cid, kind=clip.kind, sequence_id=spec.sequence_id,
                     scene=spec.scene, task=spec.task_id if clip.kind == "reaching" else None,
                     hand=spec.hand if clip.kind == "reaching" else None, start=clip.start_xyz,
                     goal=clip.goal_xyz, mocap_request_ms=round(request_ms, 3),
                     completed=completed,
                     completion_distance_m=None if dist is None else round(dist, 6))
    write_vr_log(out / "vr" / f"{cid}.json", meta, t_h, hs_pos, hs_quat)
    # 6. Ground-truth metrics at 20 FPS (the paper's rate) on a dense subset of the skin: every
    # vertex near the soles (the lowest vertex is there unless the actor kneels or crouches on a
    # hand) plus 2,500 evenly spread (the evaluator's collider on all 13.7k vertices cost 0.6 s
    # per clip, most of the studio's time; the subset covers the skin within ~1.5 cm).
    step = int(round(rate / _METRIC_RATE_HZ))
    sub = frames[::step]
    _, full = _body_frames(body, rig, motion, sub, vertices=True,
                           vertex_ids=rig.metric_vertex_ids)
    verts = full.vertices.double().cpu().numpy()
    from circle_core.evaluation.metrics import (cumulative_collision_depth_m,
                                                foot_sliding_fraction, frame_penetration_m)

    slide = 100.0 * foot_sliding_fraction(verts, _METRIC_RATE_HZ)
    _, _, collider = scenes.get(spec.scene)
    pen = frame_penetration_m(verts, collider)
    coll_cm = 100.0 * cumulative_collision_depth_m(pen)
    # 7. Truth files.
    f32 = lambda a: np.asarray(a, dtype=np.float32)  # noqa: E731  (0.1 um at 1 m)
    write_npz(out / "truth" / f"{cid}.npz",
              joints=f32(joints), root_orient=f32(aa[:, 0]), pose_body=f32(aa[:, 1:].reshape(n, 63)),
              trans=f32(motion.pose.trans[frames]), shape=np.asarray(rig.subject.shape),
              body_model=np.array(body.name), gender=np.array(rig.subject.gender),
              rate_hz=np.array(rate), marker_labels=np.array(rig.markers.labels),
              markers=true_markers.astype(np.float32),
              marker_vertex_ids=rig.markers.vertex_ids,
              marker_offset_m=np.array(rig.markers.offset_m),
              planar_offset_m=planar_offset, offset_ms=np.array(offset_ms),
              frame_penetration_m=pen.astype(np.float32),
              foot_sliding_pct=np.array(slide), collision_depth_cm=np.array(coll_cm))
    ev = motion.events
    entry = {
        "offset_ms": round(offset_ms, 6),
        "faults": faults,
        "kind": clip.kind,
        "goal": clip.goal_xyz,
        "sequence_id": spec.sequence_id,
        "scene": spec.scene,
        "task": spec.task_id if clip.kind == "reaching" else None,
        "hand": spec.hand if clip.kind == "reaching" else None,
        "frames": n,
        "duration_s": round(n / rate, 4),
        "latency_ms": round(offset_ms - request_ms, 6),
        "mocap_request_ms": round(request_ms, 3),
        "headset_samples": int(len(t_h)),
        "completed": completed,
        "completion_distance_m": None if dist is None else round(dist, 6),
        "foot_sliding_pct": round(slide, 4),
        "collision_depth_cm": round(coll_cm, 4),
        "max_penetration_cm": round(100.0 * float(pen.max(initial=0.0)), 4),
        "fault_details": details,
        "events_frame": {k: (None if v is None else int(round(v * rate)) - k0)
                         for k, v in ev.items() if k.endswith("_s")},
        "n_steps": ev.get("n_steps"),
    }
    if motion.reach is not None:
        r = motion.reach
        entry["reach"] = {"stance_xz": list(r.stance_xz), "heading_deg": round(math.degrees(r.yaw), 3),
                          "crouch_m": round(r.drop, 4), "lean_deg": round(math.degrees(r.lean), 3),
                          "side_bend_deg": round(math.degrees(r.lateral), 3),
                          "tiptoe_deg": round(math.degrees(r.heel), 3),
                          "reach_ratio": round(r.reach_ratio, 4)}
    end_ms = clock_ms + motion.t_s[-1] * 1000.0
    return entry, end_ms


def _calibration(rig: SubjectRig, config: StudioConfig, seed: int, planar_offset: np.ndarray,
                 grid_xz: np.ndarray) -> CalibrationSamples:
    """A.1 samples: the actor stands and turns the head (yaw +-60, pitch -30..40 degrees)."""
    from circle_core.studio.actor import _posture_drivers, pose_from_drivers

    rng = _rng(seed, _key("calibration"))
    k = max(2, int(config.calibration_poses))
    yaw0 = float(rng.uniform(-np.pi, np.pi))
    d = _posture_drivers(rig.dims, config.actor, np.repeat(grid_xz[None], k, 0), np.full(k, yaw0),
                         np.zeros(k), np.zeros(k), np.zeros(k), np.zeros(k), np.zeros(k),
                         np.zeros(k), np.ones(k))
    d.head_yaw = np.radians(rng.uniform(-60, 60, k))
    d.head_pitch = np.radians(rng.uniform(-30, 40, k))
    pose = pose_from_drivers(rig.dims, d, arms=False)
    eye, top, fwd = sensors.calibration_samples(rng, pose.joints[:, _J["head"]],
                                                pose.global_rotmats[:, _J["head"]], rig.head,
                                                np.zeros(3))
    # eye_mid in the headset (world) frame; head_top from the mocap: world - o
    return CalibrationSamples(eye_mid=eye, head_top=top - planar_offset, head_forward=fwd)


def capture_session(out_dir: str | Path, scenes_dir: str | Path, plan, subject: Subject,
                    config: StudioConfig = StudioConfig(), seed: int = 0, *,
                    session_id: str | None = None, body=None,
                    progress: ProgressFn | None = None) -> Path:
    """Perform ``plan`` with ``subject`` and write one raw session (module docstring).

    Args:
        out_dir: the raw folder; the session goes to ``<out_dir>/<session_id>``.
        scenes_dir: the scenes the plan's sequences refer to.
        plan: a ``circle_core.prepare.Plan``; its sequences are performed in order until
            ``config.sequences`` are captured, skipping any the actor cannot reach (listed in
            ``truth/session.json`` as ``skipped_sequences``); plan.json lists the captured ones.
        subject: the actor.
        config: studio knobs.
        seed: the session's seed (same seed, same bytes).
        session_id: default ``"s" + seed``.
        body: a loaded body model (default: ``config.body_model``, float64).
        progress: ``progress(done, total, label)``.
    Returns:
        the session folder.
    """
    with _one_thread():
        return _capture_session(out_dir, scenes_dir, plan, subject, config, seed,
                                session_id=session_id, body=body, progress=progress)


@contextmanager
def _one_thread():
    """Run torch (and numpy's BLAS, when threadpoolctl is there) on one thread: float reductions
    then add up in one order whatever the machine's core count or load, so the same seed writes
    the same bytes. The studio's arrays are small; threads buy little here."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        try:
            from threadpoolctl import threadpool_limits
        except ImportError:  # optional: numpy's BLAS keeps its threads
            yield
        else:
            with threadpool_limits(limits=1):
                yield
    finally:
        torch.set_num_threads(threads)


def _capture_session(out_dir, scenes_dir, plan, subject: Subject, config: StudioConfig, seed: int,
                     session_id: str | None, body, progress: ProgressFn | None) -> Path:
    from circle_core.prepare import Plan, transition_overhead, write_plan

    body = body if body is not None else _body_model(config.body_model)
    sid = session_id or f"s{seed}"
    out = Path(out_dir) / sid
    rig = build_rig(body, subject)
    if not plan.sequences:
        raise ValueError("the plan has no sequences to capture")
    scenes = _SceneCache(Path(scenes_dir), plan.config.reach.grid_config())
    rng = _rng(seed, _key("session"))
    # o: the headset frame's planar offset from the mocap volume (A.1), per session
    r = config.headset_offset_m * math.sqrt(float(rng.random()))
    a = float(rng.uniform(-np.pi, np.pi))
    planar_offset = np.array([r * math.cos(a), 0.0, r * math.sin(a)])
    clock = float(rng.uniform(*config.headset_epoch_ms))
    # 1. The actor's performance.
    clips, sequences, skipped = _plan_clips(rig, list(plan.sequences), scenes, config, seed,
                                            progress)
    if not sequences:
        raise ValueError(f"the actor can perform none of the plan's sequences: {skipped}")
    # 2. Refinement of every reach on the real body model.
    refine = {}
    for clip in clips:
        if clip.kind == "reaching" and clip.motion.reach is not None:
            res = refine_reach(body, rig.shape_t, clip.motion, config.actor)
            refine[clip.clip_id] = res
    # 3. Sensors and files.
    truth: dict = {}
    prev_scene = None
    for i, clip in enumerate(clips):
        report(progress, i, len(clips), f"sensors: {clip.clip_id}")
        if prev_scene is not None:
            gap = _SCENE_CHANGE_S if clip.spec.scene != prev_scene else _GAP_S
            clock += 1000.0 * float(_rng(seed, i, _key("gap")).uniform(*gap))
        entry, clock = _write_clip(out, body, rig, clip, config, seed, i, clock, planar_offset,
                                   scenes)
        if clip.clip_id in refine:
            res = refine[clip.clip_id]
            entry["refine"] = {"error_before_m": round(res.error_before_m, 9),
                               "error_after_m": round(res.error_after_m, 9), "steps": res.steps}
        truth[clip.clip_id] = entry
        prev_scene = clip.spec.scene
    # 4. Session, plan, truth.
    start = np.array([sequences[0].start[0], sequences[0].start[2]])
    calib = _calibration(rig, config, seed, planar_offset, start)
    day = 1 + (seed % 28)
    session = Session(session_id=sid, date=f"2026-01-{day:02d}",
                      subject=SessionSubject(id=subject.subject_id, height_m=subject.height_m,
                                             gender=subject.gender),
                      mocap=MocapSettings(rate_hz=config.actor.mocap_rate_hz,
                                          units=config.bvh_units, up_axis=config.bvh_up_axis),
                      calibration=calib, clips=[c.clip_id for c in clips])
    captured = Plan(sequences, plan.config, dict(plan.rejected), transition_overhead(
        sequences, plan.config.costs), transition_overhead(sequences, plan.config.costs),
        dict(plan.unfilled))
    write_plan(captured, out / "plan.json")
    write_json(out / "truth" / "clips.json", truth)
    write_json(out / "truth" / "session.json", {
        "format": TRUTH_FORMAT, "session_id": sid, "seed": seed,
        "subject": dataclasses.asdict(subject),
        "planar_offset_m": planar_offset.round(9).tolist(),
        "head_lambda_m": round(rig.head.lam, 9),
        "marker_labels": list(rig.markers.labels),
        "marker_vertex_ids": rig.markers.vertex_ids.tolist(),
        "frame": "truth is in the world (scene/headset) frame; raw mocap = truth - planar_offset_m",
        "skipped_sequences": skipped,
        "config": config.to_dict(),
    })
    # session.json last: a raw session whose session.json exists is complete
    write_session(out / "session.json", session)
    report(progress, len(clips), len(clips), f"session {sid}")
    return out


# ------------------------------------------------------------------------------------------------
# Session sets
# ------------------------------------------------------------------------------------------------

def reach_model_for(rig_or_dims, config: StudioConfig):
    """Preparation's reach model for this actor (so every planned goal is within its reach)."""
    from circle_core.prepare import Posture, ReachModel
    from circle_core.studio.actor import reach_envelope

    dims = rig_or_dims.dims if hasattr(rig_or_dims, "dims") else rig_or_dims
    env = reach_envelope(dims, config.actor)
    return ReachModel(arm_length_m=round(0.96 * config.actor.max_reach * dims.arm_length, 4),
                      postures=tuple(Posture(n, (round(lo, 4), round(hi, 4)), round(f, 4))
                                     for n, (lo, hi), f in env))


def session_plan(scenes_dir: str | Path, rig: SubjectRig, config: StudioConfig, seed: int):
    """The plan of one session: scenes drawn in a seeded order, one plan per scene via
    ``prepare_plan`` (the session seed, this actor's reach model), until about twice
    ``config.sequences`` sequences are sampled (spares for goals the actor turns out unable to
    reach without going through furniture); returns the Plan (sequences in capture order)."""
    from circle_core.prepare import Plan, PrepareConfig, find_scene_dirs, prepare_plan, \
        transition_overhead

    from circle_core.scenes import load_regions

    found = find_scene_dirs(scenes_dir)
    dirs = [p.name for p in found]
    rng = _rng(seed, _key("scenes"))
    order = [dirs[i] for i in rng.permutation(len(dirs))]
    reach = reach_model_for(rig, config)
    want = 2 * config.sequences + 2
    # enough draws per task for long sessions (sequence ids are unique per task and draw)
    n_tasks = sum(len(load_regions(p / "regions.json").tasks) for p in found)
    per_task = max(1, math.ceil(want / max(1, n_tasks)))
    seqs: list = []
    rejected: dict = {}
    unfilled: dict = {}
    pcfg = None
    for scene_id in order:
        pcfg = PrepareConfig(sequences_per_task=per_task, seed=seed, reach=reach,
                             scene_ids=(scene_id,))
        p = prepare_plan(scenes_dir, pcfg)
        # keep whole tasks' order; a random start inside the scene varies sessions
        s = p.sequences
        if s:
            k = int(rng.integers(len(s)))
            s = s[k:] + s[:k]
        seqs += s
        for key, v in p.rejected.items():
            rejected[key] = rejected.get(key, 0) + v
        unfilled.update(p.unfilled)
        # spares: a sequence the actor cannot perform is skipped at capture
        if len(seqs) >= want:
            break
    seqs = seqs[:want]
    cfg = dataclasses.replace(pcfg, scene_ids=tuple(dict.fromkeys(s.scene for s in seqs)))
    over = transition_overhead(seqs, cfg.costs)
    return Plan(seqs, cfg, rejected, over, over, unfilled)


def run_studio(out_dir: str | Path, scenes_dir: str | Path | None = None,
               config: StudioConfig = StudioConfig(), progress: ProgressFn | None = None
               ) -> list[Path]:
    """Capture ``config.sessions`` raw sessions into ``out_dir`` (see the module docstring).

    Args:
        out_dir: the raw folder (sessions ``s000``, ``s001``, ...).
        scenes_dir: scenes to capture in; built with ``build_all_scenes(scenes_dir, seed)`` if it
            holds none (default: ``scenes`` beside ``out_dir``).
        config: studio knobs (``config.seed`` drives everything).
        progress: ``progress(done, total, label)`` per session.
    Returns:
        the session folders, in order.
    """
    with _one_thread():
        return _run_studio(out_dir, scenes_dir, config, progress)


def _run_studio(out_dir, scenes_dir, config: StudioConfig, progress: ProgressFn | None
                ) -> list[Path]:
    from circle_core.scenes import build_all_scenes

    out_dir = Path(out_dir)
    scenes_dir = Path(scenes_dir) if scenes_dir is not None else out_dir.parent / "scenes"
    if not any(scenes_dir.glob("*/regions.json")):
        build_all_scenes(scenes_dir, seed=config.seed)
    body = _body_model(config.body_model)
    subjects = make_subjects(config.subjects, config.seed, body)
    rigs = [build_rig(body, s) for s in subjects]
    paths = []
    for i in range(config.sessions):
        report(progress, i, config.sessions, f"session {i + 1}/{config.sessions}")
        seed = int(np.random.SeedSequence([config.seed, i]).generate_state(1)[0])
        rig = rigs[i % len(rigs)]
        plan = session_plan(scenes_dir, rig, config, seed)
        paths.append(capture_session(out_dir, scenes_dir, plan, rig.subject, config, seed,
                                     session_id=f"s{i:03d}", body=body))
    report(progress, config.sessions, config.sessions, "studio")
    return paths


__all__ = ["SHOGUN_NAMES", "Subject", "make_subjects", "SubjectRig", "build_rig", "skeleton_bvh",
           "capture_session", "session_plan", "reach_model_for", "run_studio", "TRUTH_FORMAT"]
