"""The synthetic capture studio against its own ground truth, read back with independent parsers.

One small session (module fixture, ~10 s): the C3D read with ezc3d and the BVH with pybvh give
the truth's frames, labels, markers and joints; reaching clips pass the paper's 1 cm completion
test; foot sliding and collision depth are within bounds; every injected fault is where the truth
says; the same seed writes the same bytes.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from circle_core.atomic import load_npz, sha256_file
from circle_core.frames import vicon_to_world
from circle_core.skeleton import SMPLX_JOINT_NAMES, SMPLX_PARENTS
from circle_core.studio import SHOGUN_NAMES, StudioConfig, make_subjects, run_studio
from circle_core.studio import ik
from circle_core.studio.actor import BodyDims, synthesize_clip
from circle_core.studio.config import ActorConfig
from circle_core.studio.markers import MARKER_NAMES, skin_points

ezc3d = pytest.importorskip("ezc3d")
pybvh = pytest.importorskip("pybvh")

torch.set_num_threads(1)

CONFIG = StudioConfig(sessions=1, sequences=3, subjects=1, seed=11, swap_rate=1.0,
                      jump_rate=1.0, gap_rate=0.01)
WRIST = {"left": SMPLX_JOINT_NAMES.index("left_wrist"),
         "right": SMPLX_JOINT_NAMES.index("right_wrist")}
PIG = ("LFHD", "RFHD", "LBHD", "RBHD", "C7", "T10", "CLAV", "STRN", "RBAK", "LSHO", "LUPA",
       "LELB", "LFRM", "LWRA", "LWRB", "LFIN", "RSHO", "RUPA", "RELB", "RFRM", "RWRA", "RWRB",
       "RFIN", "LASI", "RASI", "LPSI", "RPSI", "LTHI", "LKNE", "LTIB", "LANK", "LHEE", "LTOE",
       "RTHI", "RKNE", "RTIB", "RANK", "RHEE", "RTOE")


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("studio")


@pytest.fixture(scope="module")
def session(workdir) -> Path:
    (path,) = run_studio(workdir / "raw", workdir / "scenes", CONFIG)
    return path


@pytest.fixture(scope="module")
def truth(session) -> dict:
    return json.loads((session / "truth" / "clips.json").read_text())


@pytest.fixture(scope="module")
def offset_o(session) -> np.ndarray:
    return np.asarray(json.loads((session / "truth" / "session.json").read_text())
                      ["planar_offset_m"])


def _npz(session: Path, clip: str) -> dict:
    return load_npz(session / "truth" / f"{clip}.npz")


def _read_c3d(path: Path):
    c = ezc3d.c3d(str(path))
    labels = list(c["parameters"]["POINT"]["LABELS"]["value"])
    pts = np.transpose(c["data"]["points"][:3], (2, 1, 0))           # (F, M, 3) mm, Z up
    res = c["data"]["meta_points"]["residuals"][0].T                  # (F, M)
    return labels, pts, res, float(c["parameters"]["POINT"]["RATE"]["value"][0])


def _expected_labels_of_columns(entry: dict, labels: list[str], n: int) -> np.ndarray:
    """(F, M) index of the true marker each C3D column shows (the swap exchanges two)."""
    owner = np.tile(np.arange(len(labels)), (n, 1))
    swap = entry["fault_details"].get("marker_swap")
    if swap:
        a, b = (labels.index(x) for x in swap["labels"])
        s, e = swap["frames"]
        owner[s:e, a], owner[s:e, b] = b, a
    return owner


# --- layout -----------------------------------------------------------------------------------

def test_raw_session_layout_and_readers(session, truth):
    from circle_core.io.session import read_session
    from circle_core.io.vrlog import read_vr_log
    from circle_core.prepare import read_plan

    s = read_session(session / "session.json")
    assert s.mocap.rate_hz == 120 and s.mocap.units == CONFIG.bvh_units
    assert s.clips == list(truth)
    assert len(s.calibration) >= 2
    plan = read_plan(session / "plan.json")
    assert len(plan.sequences) == CONFIG.sequences
    kinds = [truth[c]["kind"] for c in s.clips]
    assert kinds.count("reaching") == CONFIG.sequences
    for clip in s.clips:
        for rel in (f"mocap/{clip}.bvh", f"mocap/{clip}.c3d", f"vr/{clip}.json",
                    f"truth/{clip}.npz"):
            assert (session / rel).is_file(), rel
        log = read_vr_log(session / "vr" / f"{clip}.json")
        assert log.meta.kind == truth[clip]["kind"]
        assert log.meta.sequence_id == truth[clip]["sequence_id"]
        t = _npz(session, clip)
        assert t["joints"].shape == (truth[clip]["frames"], 22, 3)
        assert t["pose_body"].shape == (truth[clip]["frames"], 63)


# --- C3D (ezc3d) ------------------------------------------------------------------------------

def test_c3d_read_by_ezc3d_matches_true_markers(session, truth, offset_o):
    for clip, entry in truth.items():
        labels, pts_mm, res, rate = _read_c3d(session / "mocap" / f"{clip}.c3d")
        t = _npz(session, clip)
        assert rate == 120.0
        assert labels == list(t["marker_labels"]) == list(MARKER_NAMES)
        assert len(labels) >= 50 and set(PIG) <= set(labels)
        assert pts_mm.shape[0] == entry["frames"]
        # raw = world - o, in Vicon mm Z up; each column shows its (possibly swapped) marker
        world = vicon_to_world(pts_mm, "mm", "z") + offset_o
        owner = _expected_labels_of_columns(entry, labels, entry["frames"])
        expect = np.take_along_axis(t["markers"].astype(np.float64), owner[..., None], axis=1)
        ok = ~np.isnan(world).any(axis=2)
        err_mm = 1000.0 * np.linalg.norm(world - expect, axis=2)[ok]
        # white noise of marker_noise_mm per axis: |e| ~ Chi(3) * sigma
        assert abs(np.sqrt(np.mean(err_mm ** 2)) - math.sqrt(3) * CONFIG.marker_noise_mm) < 0.15
        assert err_mm.max() < 8 * CONFIG.marker_noise_mm
        # gaps: NaN exactly where the truth says (per true marker, moved with a swap)
        gap_true = np.zeros(world.shape[:2], dtype=bool)
        for label, s, e in entry["fault_details"].get("gaps", []):
            gap_true[s:e, labels.index(label)] = True
        gap_shown = np.take_along_axis(gap_true, owner, axis=1)
        np.testing.assert_array_equal(~ok, gap_shown)
        assert np.all(res[~ok] < 0) and np.all(res[ok] >= 0)


def test_markers_sit_on_the_skin_with_the_offset(session, truth):
    from circle_core.studio.session import _body_model

    body = _body_model(CONFIG.body_model)
    clip = next(iter(truth))
    t = _npz(session, clip)
    idx = np.arange(0, len(t["joints"]), 40)
    with torch.no_grad():
        out = body(torch.as_tensor(t["shape"][None], dtype=body.dtype),
                   torch.as_tensor(t["root_orient"][idx], dtype=body.dtype),
                   torch.as_tensor(t["pose_body"][idx], dtype=body.dtype),
                   torch.as_tensor(t["trans"][idx], dtype=body.dtype),
                   vertex_ids=torch.as_tensor(t["marker_vertex_ids"]))
    d = np.linalg.norm(t["markers"][idx] - out.vertices.numpy(), axis=2)
    # 9.5 mm from the vertex, give or take skin deformation
    assert np.all(np.abs(d - float(t["marker_offset_m"])) < 0.002)
    # the truth joints are the body model's
    np.testing.assert_allclose(t["joints"][idx], out.joints.numpy(), atol=1e-5)


# --- BVH (pybvh) ------------------------------------------------------------------------------

def test_bvh_read_by_pybvh_gives_the_true_joints(session, truth, offset_o):
    scale = {"mm": 1e-3, "cm": 1e-2, "m": 1.0}[CONFIG.bvh_units]
    for clip, entry in truth.items():
        b = pybvh.read_bvh_file(str(session / "mocap" / f"{clip}.bvh"))
        assert b.frame_count == entry["frames"]
        assert abs(b.fps - 120.0) < 1e-6
        assert set(b.joint_names) == set(SHOGUN_NAMES)
        pos = b.joint_positions()                                    # (F, J, 3) file units
        order = [b.joint_names.index(n) for n in SHOGUN_NAMES]
        world = vicon_to_world(pos[:, order], CONFIG.bvh_units, CONFIG.bvh_up_axis) + offset_o
        t = _npz(session, clip)
        err = np.linalg.norm(world - t["joints"], axis=2)            # (F, 22) metres
        good = np.ones(len(err), dtype=bool)
        jump = entry["fault_details"].get("joint_jump")
        if jump:
            good[jump["frames"][0]:jump["frames"][1]] = False
        # print precision (1e-6 file units) and float32 truth; everywhere but the injected jump
        assert err[good].max() < 2e-5 + 1e-6 * scale
        # head End Site is the A.1 head top, above the head joint
        names = b.joint_names
        assert "Head" in names


# --- the actor ---------------------------------------------------------------------------------

def test_every_reaching_clip_completes_within_1cm(session, truth):
    from circle_core.io.vrlog import read_vr_log

    reaching = [c for c, e in truth.items() if e["kind"] == "reaching"]
    assert reaching
    for clip in reaching:
        entry = truth[clip]
        t = _npz(session, clip)
        goal = np.asarray(entry["goal"])
        hand = entry["hand"]
        # the wrist holds the goal at the end of the clip (paper 3.4: within 1 cm)
        d = np.linalg.norm(t["joints"][-1, WRIST[hand]] - goal)
        assert d <= 0.01, (clip, d)
        log = read_vr_log(session / "vr" / f"{clip}.json")
        assert log.meta.completed is True
        assert log.meta.completion_distance_m <= 0.01
        # and it got there from the start position
        start = np.asarray(log.meta.start)
        assert np.linalg.norm(t["joints"][0, 0, [0, 2]] - start[[0, 2]]) < 0.4


def test_ground_truth_foot_sliding_and_collision_depth(session, truth):
    from circle_core.evaluation.metrics import cumulative_collision_depth_m, foot_sliding_fraction
    from circle_core.studio.session import _body_model

    body = _body_model(CONFIG.body_model)
    slides = []
    for clip, entry in truth.items():
        t = _npz(session, clip)
        # recomputed independently on the full mesh at 20 FPS
        idx = np.arange(0, len(t["joints"]), 6)
        with torch.no_grad():
            out = body(torch.as_tensor(t["shape"][None], dtype=body.dtype),
                       torch.as_tensor(t["root_orient"][idx], dtype=body.dtype),
                       torch.as_tensor(t["pose_body"][idx], dtype=body.dtype),
                       torch.as_tensor(t["trans"][idx], dtype=body.dtype))
        slide = 100.0 * foot_sliding_fraction(out.vertices.numpy(), 20.0)
        slides.append(slide)
        assert slide <= 3.0, (clip, slide)
        assert abs(slide - entry["foot_sliding_pct"]) <= 100.0 / len(idx) + 1e-9
        # collision depth: reported, consistent with the per-frame depths, bounded
        pen = t["frame_penetration_m"].astype(np.float64)
        assert len(pen) == len(idx)
        assert entry["collision_depth_cm"] == pytest.approx(
            100.0 * cumulative_collision_depth_m(pen), abs=1e-2)
        assert 0.0 <= entry["max_penetration_cm"] < 12.0
        # nobody sinks into the floor
        assert out.vertices.numpy()[..., 1].min() > -0.02
    assert np.mean(slides) <= 3.0


def test_motion_is_smooth_and_the_head_moves(session, truth):
    for clip, entry in truth.items():
        t = _npz(session, clip)
        j = t["joints"].astype(np.float64)
        v = np.diff(j, axis=0) * 120.0                                # m/s
        assert np.abs(v).max() < 8.0                                  # no teleports
        pelvis_speed = np.linalg.norm(v[:, 0, [0, 2]], axis=1)
        assert pelvis_speed.max() < 2.0                               # walking, not running
        head_speed = np.linalg.norm(v[:, 15], axis=1)
        assert head_speed.std() > 0.05                                # structure for sync


# --- faults ------------------------------------------------------------------------------------

def test_marker_swap_is_in_the_c3d_over_the_span(session, truth):
    swapped = [(c, e) for c, e in truth.items() if "marker_swap" in e["faults"]]
    assert swapped  # swap_rate = 1
    for clip, entry in swapped:
        a, b = entry["fault_details"]["marker_swap"]["labels"]
        s, e = entry["fault_details"]["marker_swap"]["frames"]
        labels, pts_mm, _, _ = _read_c3d(session / "mocap" / f"{clip}.c3d")
        t = _npz(session, clip)
        ia, ib = labels.index(a), labels.index(b)
        world = vicon_to_world(pts_mm, "mm", "z")
        true = t["markers"] - json.loads((session / "truth" / "session.json").read_text())[
            "planar_offset_m"]

        def dist(col, true_col, frames):
            d = np.linalg.norm(world[frames, col] - true[frames, true_col], axis=1)
            return d[~np.isnan(d)]

        inside = np.arange(s, e)
        outside = np.r_[0:s, e:len(world)]
        assert np.all(dist(ia, ib, inside) < 0.005)                   # a shows b's marker
        assert np.all(dist(ib, ia, inside) < 0.005)
        assert np.all(dist(ia, ia, outside) < 0.005)                  # and its own elsewhere
        # the markers really are apart, so the swap is visible (QA's nearest-marker check)
        sep = np.linalg.norm(true[inside, ia] - true[inside, ib], axis=1)
        assert sep.min() > 0.02


def test_joint_jump_is_in_the_bvh_where_the_truth_says(session, truth, offset_o):
    jumped = [(c, e) for c, e in truth.items() if "joint_jump" in e["faults"]]
    assert jumped  # jump_rate = 1
    for clip, entry in jumped:
        jump = entry["fault_details"]["joint_jump"]
        j = SMPLX_JOINT_NAMES.index(jump["joint"])
        child = SMPLX_PARENTS.index(j) if j in SMPLX_PARENTS else None
        b = pybvh.read_bvh_file(str(session / "mocap" / f"{clip}.bvh"))
        ang = b.joint_angles                                          # (F, J, 3) radians
        name = SHOGUN_NAMES[j]
        k = b.joint_names.index(name)
        # frame-to-frame rotation of the joint (channels Z X Y, intrinsic); Euler angles
        # themselves jump near gimbal lock, rotations do not
        from scipy.spatial.transform import Rotation

        rot = Rotation.from_euler("ZXY", ang[:, k])
        step = (rot[:-1].inv() * rot[1:]).magnitude()
        s, e = jump["frames"]
        # the joint's rotation jumps into and out of the span, nowhere else
        big = np.flatnonzero(np.degrees(step) > 20.0)
        assert set(big) <= {s - 1, e - 1} and len(big) >= 1
        if child is not None:
            pos = b.joint_positions()
            order = [b.joint_names.index(n) for n in SHOGUN_NAMES]
            world = vicon_to_world(pos[:, order], CONFIG.bvh_units, CONFIG.bvh_up_axis) + offset_o
            t = _npz(session, clip)
            d = np.linalg.norm(world[:, child] - t["joints"][:, child], axis=1)
            assert d[s:e].min() > 0.01 and np.delete(d, np.arange(s, e)).max() < 1e-4


def test_static_fault_barely_moves(workdir):
    cfg = CONFIG.replace(sequences=1, static_rate=1.0, swap_rate=0.0, jump_rate=0.0, seed=5)
    (path,) = run_studio(workdir / "raw_static", workdir / "scenes", cfg)
    clips = json.loads((path / "truth" / "clips.json").read_text())
    (clip, entry), = clips.items()
    assert entry["faults"].count("static") == 1 and entry["completed"] is False
    head = load_npz(path / "truth" / f"{clip}.npz")["joints"][:, 15].astype(np.float64)
    speed = np.linalg.norm(np.diff(head, axis=0), axis=1) * 120.0
    # below the sync's 0.02 m/s "too static" threshold
    assert speed.std() < 0.02 and np.ptp(head[:, [0, 2]], axis=0).max() < 0.03


# --- headset ------------------------------------------------------------------------------------

def test_headset_log_clock_and_pose(session, truth):
    from scipy.spatial.transform import Rotation

    from circle_core.io.vrlog import read_vr_log
    from circle_core.studio.session import _body_model, build_rig
    from circle_core.studio.session import Subject as StudioSubject

    sess_truth = json.loads((session / "truth" / "session.json").read_text())
    body = _body_model(CONFIG.body_model)
    subj = dict(sess_truth["subject"], shape=tuple(sess_truth["subject"]["shape"]))
    rig = build_rig(body, StudioSubject(**subj))
    for clip, entry in truth.items():
        log = read_vr_log(session / "vr" / f"{clip}.json")
        dt = np.diff(log.t_ms)
        assert np.all(dt > 0)
        # irregular, at about the configured rate, with an occasional drop
        assert abs(np.median(dt) - 1000.0 / CONFIG.headset_hz) < 0.05 * 1000.0 / CONFIG.headset_hz
        assert dt.std() > 0.5 * CONFIG.headset_jitter_ms
        # clock: the log starts before the mocap; offset = request + latency (DESIGN.md)
        off = entry["offset_ms"]
        assert log.t_ms[0] < off
        lat = off - log.meta.mocap_request_ms
        assert CONFIG.latency_ms[0] <= lat <= CONFIG.latency_ms[1] + 1000.0 / 120.0
        assert lat == pytest.approx(entry["latency_ms"], abs=1e-3)
        # pose: t_headset = frame * 1000/120 + offset shows the head joint + eye offset
        t = _npz(session, clip)
        idx = np.arange(0, entry["frames"], 25)
        with torch.no_grad():
            out = body(rig.shape_t, torch.as_tensor(t["root_orient"][idx], dtype=body.dtype),
                       torch.as_tensor(t["pose_body"][idx], dtype=body.dtype),
                       torch.as_tensor(t["trans"][idx], dtype=body.dtype), return_vertices=False)
        head_rot = out.joint_rotmats.numpy()[:, 15]
        eye = out.joints.numpy()[:, 15] + head_rot @ rig.head.eye
        t_frames = idx * 1000.0 / 120.0 + off
        inside = (t_frames > log.t_ms[0]) & (t_frames < log.t_ms[-1])
        hs = np.stack([np.interp(t_frames, log.t_ms, log.position[:, k]) for k in range(3)], 1)
        assert np.abs(hs - eye)[inside].max() < 0.005                 # linear interpolation error
        q = Rotation.from_quat(log.quat_xyzw)
        near = np.searchsorted(log.t_ms, t_frames[inside])
        ang = (q[near].inv() * Rotation.from_matrix(head_rot[inside])).magnitude()
        assert np.degrees(ang).max() < 5.0


def test_calibration_samples_recover_the_planar_offset(session, offset_o):
    from circle_core.calibration import solve_calibration
    from circle_core.io.session import read_session

    s = read_session(session / "session.json")
    cal = solve_calibration(s.calibration)
    np.testing.assert_allclose(cal.offset_m, offset_o, atol=0.003)
    lam = json.loads((session / "truth" / "session.json").read_text())["head_lambda_m"]
    assert cal.lam == pytest.approx(lam, abs=0.003)


# --- determinism, subjects -------------------------------------------------------------------------

def test_same_seed_same_bytes(session, workdir):
    (again,) = run_studio(workdir / "raw_again", workdir / "scenes", CONFIG)
    files = sorted(p.relative_to(session) for p in session.rglob("*") if p.is_file())
    files_again = sorted(p.relative_to(again) for p in again.rglob("*") if p.is_file())
    assert files == files_again and len(files) > 10
    for rel in files:
        assert sha256_file(session / rel) == sha256_file(again / rel), rel


def test_subjects_differ_in_body_and_height(session):
    from circle_core.io.session import read_session

    subjects = make_subjects(4, seed=3)
    heights = [s.height_m for s in subjects]
    assert len(set(heights)) == 4 and max(heights) - min(heights) > 0.05
    assert all(1.45 < h < 2.05 for h in heights)
    assert len({s.shape for s in subjects}) == 4
    s = read_session(session / "session.json")
    (subject,) = make_subjects(1, CONFIG.seed)
    assert s.subject.height_m == subject.height_m and s.subject.gender == subject.gender


# --- IK and actor units ----------------------------------------------------------------------------

def test_two_bone_ik_reaches_and_bends_toward_the_pole():
    rng = np.random.default_rng(0)
    rest = np.array([[0.0, 1.0, 0.0], [0.0, 0.6, -0.02], [0.0, 0.2, 0.0]])
    n = 200
    root = rng.normal(0, 0.1, (n, 3)) + [0, 1.0, 0]
    target = root + ik.normalize(rng.normal(0, 1, (n, 3))) * rng.uniform(0.2, 0.75, (n, 1))
    pole = ik.normalize(rng.normal(0, 1, (n, 3)))
    sol = ik.two_bone_ik(root, target, rest[0], rest[1], rest[2], np.array([0, 0, -1.0]), pole)
    assert sol.reach_error.max() < 1e-9
    # posed by the global rotations, the rest bones land on the solution (lengths kept)
    mid = root + sol.upper_global @ (rest[1] - rest[0])
    end = mid + sol.lower_global @ (rest[2] - rest[1])
    np.testing.assert_allclose(mid, sol.mid, atol=1e-9)
    np.testing.assert_allclose(end, target, atol=1e-9)
    # the middle joint bends to the pole's side of the root-target line
    line = ik.normalize(target - root)
    off = sol.mid - root - np.sum((sol.mid - root) * line, 1, keepdims=True) * line
    assert np.all(np.sum(off * pole, axis=1) > -1e-9)
    # rotations are proper
    np.testing.assert_allclose(np.linalg.det(sol.upper_global), 1.0, atol=1e-9)


def test_walk_plants_feet_and_follows_the_path():
    from circle_core.studio.session import _body_model

    body = _body_model(CONFIG.body_model)
    shape = body.default_shape()
    with torch.no_grad():
        rest = body.rest_joints(shape)[0].numpy()
        rest_v = body.rest_vertices(shape)[0].numpy()
    dims = BodyDims.from_rest(rest, rest_v)
    path = np.array([[0.0, 0.0], [2.0, -0.5], [2.5, -2.5]])
    m = synthesize_clip(dims, ActorConfig(), np.random.default_rng(3), path, 1.0, 0.0)
    p = m.pose
    assert p.leg_error.max() < 1e-6
    # a planted foot stays put: over each stance the ball of the foot moves < 1 cm (only the
    # heel-toe roll), and the walk really steps
    n_stances = 0
    for k, ball in enumerate((10, 11)):
        planted = m.planted[k].astype(int)
        edges = np.flatnonzero(np.diff(np.r_[0, planted, 0]))
        for a, b in zip(edges[::2], edges[1::2]):
            xz = p.joints[a:b, ball][:, [0, 2]]
            assert np.ptp(xz, axis=0).max() < 0.01
            n_stances += 1
    assert n_stances >= 6
    # it ends at the end of the path, facing the end heading
    assert np.linalg.norm(p.joints[-1, 0, [0, 2]] - path[-1]) < 0.1
    assert abs(ik.heading_of(m.pose.global_rotmats[-1, 0] @ np.array([0, 0, -1.0]))) < 0.1
    # our FK agrees with the body model's
    from scipy.spatial.transform import Rotation

    aa = Rotation.from_matrix(p.local_rotmats.reshape(-1, 3, 3)).as_rotvec().reshape(-1, 22, 3)
    with torch.no_grad():
        out = body(shape, torch.as_tensor(aa[:, 0], dtype=body.dtype),
                   torch.as_tensor(aa[:, 1:].reshape(-1, 63), dtype=body.dtype),
                   torch.as_tensor(p.trans, dtype=body.dtype), return_vertices=False)
    np.testing.assert_allclose(out.joints.numpy(), p.joints, atol=1e-6)


def test_skin_points_matches_the_body_models_skinning():
    from circle_core.studio.session import _body_model

    body = _body_model(CONFIG.body_model)
    rng = np.random.default_rng(1)
    shape = body.default_shape()
    aa = rng.normal(0, 0.3, (5, 22, 3))
    trans = rng.normal(0, 0.5, (5, 3))
    ids = torch.as_tensor(rng.choice(body.num_vertices, 40, replace=False))
    with torch.no_grad():
        out = body(shape, torch.as_tensor(aa[:, 0]), torch.as_tensor(aa[:, 1:].reshape(5, 63)),
                   torch.as_tensor(trans), vertex_ids=ids)
        rest_v = body.rest_vertices(shape, ids)[0].numpy()
        rest_j = body.rest_joints(shape)[0].numpy()
    mine = skin_points(rest_v, body.skin_weights.numpy()[ids.numpy()], out.joint_rotmats.numpy(),
                       out.joints.numpy(), rest_j)
    np.testing.assert_allclose(mine, out.vertices.numpy(), atol=1e-6)


def test_config_rejects_bad_values():
    from circle_core.errors import ConfigError

    with pytest.raises(ConfigError):
        StudioConfig(latency_ms=(500.0, 30.0))
    with pytest.raises(ConfigError):
        StudioConfig(gap_rate=0.9)
    with pytest.raises(ConfigError):
        StudioConfig(sessions=0)


@pytest.mark.parametrize("units,up", [("cm", "y"), ("m", "z")])
def test_bvh_in_other_units_and_up_axes(tmp_path, units, up):
    from circle_core.io.bvh import write_bvh
    from circle_core.studio.session import _body_model, build_rig, skeleton_bvh

    body = _body_model(CONFIG.body_model)
    (subject,) = make_subjects(1, seed=8, body=body)
    rig = build_rig(body, subject)
    m = synthesize_clip(rig.dims, ActorConfig(), np.random.default_rng(2),
                        np.array([[0.0, 0.0], [1.0, 0.4]]), 0.3, -0.5)
    path = write_bvh(tmp_path / "a.bvh", skeleton_bvh(rig, m.pose.local_rotmats,
                                                      m.pose.joints[:, 0], 120.0, units, up))
    b = pybvh.read_bvh_file(str(path))
    order = [b.joint_names.index(n) for n in SHOGUN_NAMES]
    world = vicon_to_world(b.joint_positions()[:, order], units, up)
    np.testing.assert_allclose(world, m.pose.joints, atol=2e-5)
