"""circle_core.render: cameras, the three backends against ray casting, clip files, previews, memory.

Ground truth for depth is embree ray casting through pixel centres (itself checked against
analytic planes and spheres). PyOpenGL binds its platform process-wide, so the pyrender backends
run in subprocesses; moderngl (no PyOpenGL) and ray casting run here.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import trimesh

from circle_core.errors import ConfigError, DependencyError, InputError
from circle_core.render import (BACKENDS, FrameStats, MeshData, PreviewConfig, RenderConfig,
                                hide_vertices, intrinsics_from_fov, look_at, make_backend,
                                pose_to_matrix, project_points, read_depth, read_rgb_frames,
                                read_video_info, render_clip, render_preview, resolve_backend_name,
                                scene_mesh_data)
from circle_core.render.camera import gl_projection, pixel_rays, view_matrix
from circle_core.render.raycast_backend import RaycastBackend
from circle_core.render.video import (DEPTH_UNIT_M, DepthFfv1Writer, Mp4Writer, depth_mkv_to_npy,
                                      depth_to_uint16, read_depth_uint16)

REPO = Path(__file__).resolve().parents[1]

# Tolerances, in one place.
DEPTH_TOL_M = 1e-3  # the bar: every pixel within 1 mm of ray casting
# A rasteriser snaps vertices to a sub-pixel grid (llvmpipe: 8 bits, 1/256 px; GL requires >= 4
# bits), so a pixel centre closer than that to a silhouette edge may land on either side. Such
# pixels must match a ray cast within this distance of their centre instead.
RASTER_SUBPIXEL_PX = 1.0 / 256.0
MAX_TIE_FRACTION = 1e-4  # and they must stay rare


def _have_egl() -> bool:
    try:
        make_backend(intrinsics_from_fov(8, 8), "moderngl").close()
        return True
    except DependencyError:
        return False


HAVE_EGL = _have_egl()
needs_egl = pytest.mark.skipif(not HAVE_EGL, reason="no EGL context on this machine")


# --------------------------------------------------------------------------------------------
# synthetic geometry: a furnished box room and a deforming "body" (capsule + head ball)


def synthetic_room() -> MeshData:
    room = trimesh.creation.box((5.0, 2.6, 4.0))
    room.apply_translation([0, 1.3, 0])
    parts = [room]
    for size, pos in [((1.2, 0.75, 0.7), (0.6, 0.375, -1.2)), ((0.4, 1.8, 0.4), (-1.9, 0.9, -1.5)),
                      ((0.9, 0.45, 0.5), (-1.2, 0.225, 0.9))]:
        b = trimesh.creation.box(size)
        b.apply_translation(pos)
        parts.append(b)
    ball = trimesh.creation.icosphere(3, 0.25)
    ball.apply_translation([1.5, 1.2, -1.7])
    parts.append(ball)
    rod = trimesh.creation.cylinder(0.02, 1.5, sections=12)  # thin: silhouettes on both sides
    rod.apply_translation([-0.4, 0.9, -1.0])
    parts.append(rod)
    mesh = trimesh.util.concatenate(parts)
    rng = np.random.default_rng(0)
    return MeshData.make(mesh.vertices, mesh.faces, rng.integers(40, 250, (len(mesh.vertices), 3)))


def synthetic_body(n_frames: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A breathing, bending, walking capsule with a head ball: vertices (N, V, 3), faces, head ids."""
    torso = trimesh.creation.capsule(height=1.1, radius=0.18, count=[24, 24])
    torso.apply_transform(trimesh.transformations.rotation_matrix(-np.pi / 2, [1, 0, 0]))  # along y
    torso.apply_translation([0, 0.85, 0])
    arm = trimesh.creation.capsule(height=0.6, radius=0.045, count=[12, 12])
    arm.apply_translation([0.3, 1.2, 0])
    head = trimesh.creation.icosphere(2, 0.11)
    head.apply_translation([0, 1.62, 0])
    body = trimesh.util.concatenate([torso, arm, head])
    head_ids = np.arange(len(body.vertices) - len(head.vertices), len(body.vertices))
    rest = body.vertices
    t = np.linspace(0, 1, n_frames)[:, None, None]
    v = np.repeat(rest[None], n_frames, axis=0)
    v[..., 0] *= 1 + 0.15 * np.sin(2 * np.pi * t[..., 0])  # breathing
    v[..., 0] += 0.25 * np.sin(np.pi * t[..., 0]) * (rest[:, 1] / 1.6) ** 2  # bending
    v[..., 2] += -1.2 * t[..., 0]  # walking towards -Z
    return v.astype(np.float32), np.asarray(body.faces), head_ids


def headset_poses_following(body_vertices: np.ndarray, pitch_deg: float = -40.0) -> np.ndarray:
    """(N, 7) poses 0.35 m behind and above the body's top, looking down at it along -Z."""
    from scipy.spatial.transform import Rotation

    top = body_vertices.max(axis=1)
    centre = body_vertices.mean(axis=1)
    pos = np.stack([centre[:, 0], top[:, 1] + 0.1, centre[:, 2] + 0.55], axis=1)
    q = Rotation.from_euler("x", pitch_deg, degrees=True).as_quat()
    return np.concatenate([pos, np.tile(q, (len(pos), 1))], axis=1)


def render_all(backend, static: MeshData, faces, colors, Ts, verts) -> np.ndarray:
    backend.set_static(static)
    backend.set_dynamic(faces, colors)
    return np.stack([backend.render(T, v).depth_m.copy() for T, v in zip(Ts, verts)])


def compare_to_raycast(depth: np.ndarray, static: MeshData, faces, colors, Ts, verts, intr) -> dict:
    """Check ``depth`` (N, H, W) against ray casting; returns counts for the assertions."""
    rc = RaycastBackend(intr)
    ref = render_all(rc, static, faces, colors, Ts, verts)
    err = np.abs(depth.astype(np.float64) - ref)
    bad = np.argwhere(err > DEPTH_TOL_M)
    offs = np.array([[dx, dy] for dx in (-1, 0, 1) for dy in (-1, 0, 1)]) * RASTER_SUBPIXEL_PX
    unexplained = []
    for f, r, c in bad:
        near = rc.depth_at(Ts[f], verts[f], np.array([c, r]) + offs)
        if np.abs(near - depth[f, r, c]).min() > DEPTH_TOL_M:
            unexplained.append((int(f), int(r), int(c), float(depth[f, r, c]), float(ref[f, r, c])))
    # silhouette pixels: a depth jump > 5 cm to a neighbour (the pixels MSAA or offsets get wrong)
    jump = np.zeros(ref.shape, bool)
    dx = np.abs(np.diff(ref, axis=2)) > 0.05
    dy = np.abs(np.diff(ref, axis=1)) > 0.05
    jump[:, :, 1:] |= dx
    jump[:, :, :-1] |= dx
    jump[:, 1:, :] |= dy
    jump[:, :-1, :] |= dy
    ok = err <= DEPTH_TOL_M
    return {"unexplained": unexplained, "ties": len(bad), "pixels": err.size,
            "silhouette_pixels": int(jump.sum()), "silhouette_exact": int((ok & jump).sum()),
            "max_err_exact_pixels": float(err[ok].max()), "hit_pixels": int((ref > 0).sum())}


@pytest.fixture(scope="module")
def synth_case():
    intr = intrinsics_from_fov(160, 120, 90.0)
    verts, faces, head = synthetic_body(6)
    keep, bfaces = hide_vertices(faces, verts.shape[1], head)
    verts = np.ascontiguousarray(verts[:, keep])
    poses = headset_poses_following(verts)
    poses[:, 0] += np.linspace(-0.3, 0.3, len(poses))
    Ts = pose_to_matrix(poses)
    colors = np.full((verts.shape[1], 3), 200, np.uint8)
    return {"intr": intr, "static": synthetic_room(), "faces": bfaces, "colors": colors, "Ts": Ts,
            "verts": verts}


def _anny_case():
    """The anny body (reaching) in a real scene, if the model cache is present (it is not built here)."""
    from circle_core.body.anny_backend import cache_path

    if not cache_path().exists():
        pytest.skip("anny model cache not built (make models)")
    import torch
    from scipy.spatial.transform import Rotation

    from circle_core.body import load_body_model
    from circle_core.scenes import build_scene

    body = load_body_model("anny")
    n = 4
    t = np.linspace(0, 1, n)
    pose = np.zeros((n, 21, 3))
    pose[:, 16, 2] = 1.2 * t  # right shoulder raises the arm
    pose[:, 18, 1] = 0.8 * t  # elbow
    pose[:, 2, 0] = 0.3 * t  # spine bends
    trans = np.stack([0.4 * t - 0.3, 0 * t, 0.2 - 0.5 * t], axis=1)
    with torch.no_grad():
        out = body(body.default_shape(1), torch.zeros(n, 3), torch.tensor(pose.reshape(n, 63), dtype=torch.float32),
                   torch.tensor(trans, dtype=torch.float32))
    verts = out.vertices.numpy()
    head = out.joints.numpy()[:, 15]
    rot = Rotation.from_euler("x", -50, degrees=True)
    pos = head + rot.apply([0, 0, -0.1]) + [0, 0.05, 0]
    poses = np.concatenate([pos, np.tile(rot.as_quat(), (n, 1))], axis=1)
    keep, bfaces = hide_vertices(body.faces, body.num_vertices, body.head_vertex_ids)
    return {"intr": intrinsics_from_fov(320, 240, 90.0), "static": scene_mesh_data(build_scene("bathroom")),
            "faces": bfaces, "colors": np.full((len(keep), 3), 200, np.uint8), "Ts": pose_to_matrix(poses),
            "verts": np.ascontiguousarray(verts[:, keep]), "body": body, "poses": poses, "all_verts": verts}


@pytest.fixture(scope="module")
def anny_case():
    return _anny_case()


# --------------------------------------------------------------------------------------------
# camera


def test_intrinsics_from_fov_is_centred_and_gives_the_fov():
    intr = intrinsics_from_fov(640, 480, 90.0)
    assert intr.fx == pytest.approx(320.0) and intr.fy == pytest.approx(320.0)
    assert (intr.cx, intr.cy) == (319.5, 239.5)
    assert intr.hfov_deg == pytest.approx(90.0)
    assert intr.K.shape == (3, 3) and intr.K[2, 2] == 1.0
    assert json.loads(json.dumps(intr.to_json()))["K"][0][2] == 319.5
    with pytest.raises(ConfigError):
        intrinsics_from_fov(640, 480, 180.0)
    with pytest.raises(ConfigError):
        intrinsics_from_fov(640, 480, 90.0, near_m=1.0, far_m=0.5)


def test_pose_view_and_projection_agree_with_pixel_rays():
    rng = np.random.default_rng(1)
    intr = intrinsics_from_fov(64, 48, 75.0)
    q = rng.normal(size=4)
    pose = np.concatenate([[0.3, 1.6, -0.2], q / np.linalg.norm(q)])
    T = pose_to_matrix(pose)
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    assert np.allclose(view_matrix(T) @ T, np.eye(4), atol=1e-12)
    # q and -q are the same orientation
    assert np.allclose(pose_to_matrix(np.concatenate([pose[:3], -pose[3:]])), T)
    # a point on the ray through pixel (u, v) at depth d projects back to (u, v) with depth d
    rays = pixel_rays(intr)
    u, v, d = 13, 40, 2.5
    p_cam = rays[v, u] * d
    p_world = T[:3, :3] @ p_cam + T[:3, 3]
    uv, depth = project_points(p_world[None], T, intr)
    assert np.allclose(uv[0], [u, v], atol=1e-9) and depth[0] == pytest.approx(d)
    # the GL projection puts that point at pixel (u, v)'s window centre
    clip = gl_projection(intr) @ np.append(p_cam, 1.0)
    ndc = clip[:3] / clip[3]
    win_x = (ndc[0] + 1) / 2 * intr.width
    win_y_top = (1 - ndc[1]) / 2 * intr.height
    assert (win_x, win_y_top) == (pytest.approx(u + 0.5), pytest.approx(v + 0.5))
    with pytest.raises(ConfigError):
        pose_to_matrix(np.array([0, 0, 0, 0, 0, 0, 0.0]))


def test_look_at_looks_along_minus_z():
    T = look_at([0, 2, 3], [0, 1, 0])
    fwd = -T[:3, 2]
    assert np.allclose(fwd, np.array([0, -1, -3]) / np.sqrt(10))
    assert T[:3, 1][1] > 0  # up stays up


# --------------------------------------------------------------------------------------------
# ray casting is exact on analytic shapes


def test_raycast_depth_is_exact_on_a_plane_and_a_sphere():
    intr = intrinsics_from_fov(80, 60, 90.0)
    plane = trimesh.creation.box((20, 20, 0.01))
    plane.apply_translation([0, 0, -3.005])  # front face at z = -3
    sphere = trimesh.creation.icosphere(5, 0.5)
    sphere.apply_translation([0, 0, -2.0])
    r = RaycastBackend(intr)
    r.set_static(MeshData.make(plane.vertices, plane.faces))
    r.set_dynamic(sphere.faces, np.full((len(sphere.vertices), 3), 200, np.uint8))
    T = np.eye(4)
    d_plane = r.render(T, None).depth_m
    assert np.abs(d_plane - 3.0).max() < 2e-6
    d = r.render(T, sphere.vertices).depth_m
    rays = pixel_rays(intr).reshape(-1, 3)
    # analytic first hit of each ray (t = z-depth since ray z = -1) on the true sphere
    c = np.array([0, 0, -2.0])
    a = (rays * rays).sum(1)
    b = -2 * rays @ c
    disc = b * b - 4 * a * (c @ c - 0.25)
    on = disc > 1e-3  # away from the rim, where the icosphere's facets differ most
    t = (-b[on] - np.sqrt(disc[on])) / (2 * a[on])
    got = d.reshape(-1)[on]
    # faceting: the inscribed icosphere (5 subdivisions) is at most ~0.2 mm inside the sphere
    assert np.abs(got - t).max() < 2e-3 and np.median(np.abs(got - t)) < 2e-4
    assert np.all(d.reshape(-1)[~on & (disc < -1e-3)] == pytest.approx(3.0, abs=1e-5))


def test_raycast_two_pass_path_for_large_scenes_matches_the_merged_path(synth_case, monkeypatch):
    import circle_core.render.raycast_backend as rb

    c = synth_case
    merged = render_all(RaycastBackend(c["intr"]), c["static"], c["faces"], c["colors"], c["Ts"], c["verts"])
    monkeypatch.setattr(rb, "_MERGE_STATIC_FACES", 0)  # as if the scene were large
    split = render_all(RaycastBackend(c["intr"]), c["static"], c["faces"], c["colors"], c["Ts"], c["verts"])
    assert np.abs(merged - split).max() < 1e-6


# --------------------------------------------------------------------------------------------
# every backend's depth agrees with ray casting at every pixel, silhouettes included

_SUBPROCESS_RENDER = textwrap.dedent("""
    import sys, numpy as np
    sys.path.insert(0, {repo!r})
    from circle_core.render import make_backend, intrinsics_from_fov, MeshData
    z = np.load({inp!r}, allow_pickle=False)
    intr = intrinsics_from_fov(int(z["W"]), int(z["H"]), float(z["hfov"]))
    r = make_backend(intr, {backend!r})
    r.set_static(MeshData(z["sv"], z["sf"], z["sc"]))
    r.set_dynamic(z["bf"], z["bc"])
    depth = np.stack([r.render(T, v).depth_m.copy() for T, v in zip(z["Ts"], z["verts"])])
    progs = len(r._renderer._renderer._program_cache._program_cache)
    for T, v in zip(z["Ts"], z["verts"]):  # more frames: the shader cache must not grow
        r.render(T, v * 1.001)
    progs_after = len(r._renderer._renderer._program_cache._program_cache)
    np.savez({out!r}, depth=depth, progs=progs, progs_after=progs_after)
""")


def _render_in_subprocess(backend: str, case: dict, tmp_path: Path) -> dict:
    inp, out = tmp_path / f"in_{backend}.npz", tmp_path / f"out_{backend}.npz"
    intr = case["intr"]
    np.savez(inp, W=intr.width, H=intr.height, hfov=intr.hfov_deg, sv=case["static"].vertices,
             sf=case["static"].faces, sc=case["static"].colors, bf=case["faces"], bc=case["colors"],
             Ts=case["Ts"], verts=case["verts"])
    code = _SUBPROCESS_RENDER.format(repo=str(REPO), inp=str(inp), out=str(out), backend=backend)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                         env={**os.environ, "PYOPENGL_PLATFORM": ""})
    if res.returncode != 0 and "could not make" in res.stderr:
        pytest.skip(f"{backend}: no GL context here: {res.stderr.strip().splitlines()[-1]}")
    assert res.returncode == 0, res.stderr
    with np.load(out, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _check_agreement(depth, case, min_silhouettes: int):
    rep = compare_to_raycast(depth, case["static"], case["faces"], case["colors"], case["Ts"],
                             case["verts"], case["intr"])
    assert rep["unexplained"] == [], rep["unexplained"][:5]
    assert rep["ties"] <= MAX_TIE_FRACTION * rep["pixels"] + 1, rep
    assert rep["silhouette_pixels"] >= min_silhouettes, rep  # the check did look at silhouettes
    assert rep["silhouette_exact"] >= rep["silhouette_pixels"] - rep["ties"]
    assert rep["hit_pixels"] == rep["pixels"]  # the room surrounds the camera: a hit everywhere
    return rep


@needs_egl
def test_moderngl_depth_matches_raycast_everywhere(synth_case):
    c = synth_case
    with make_backend(c["intr"], "moderngl") as r:
        depth = render_all(r, c["static"], c["faces"], c["colors"], c["Ts"], c["verts"])
    rep = _check_agreement(depth, c, min_silhouettes=1000)
    # exact linear depth: not even z-buffer quantisation
    assert rep["max_err_exact_pixels"] < 1e-4


def test_closed_pieces_finds_solids_and_their_orientation():
    from circle_core.render.moderngl_backend import closed_pieces

    box = trimesh.creation.box((1.0, 1.0, 1.0))
    ball = trimesh.creation.icosphere(2, 0.5)
    ball.apply_translation([3.0, 0.0, 0.0])
    inside_out = box.copy()
    inside_out.invert()
    inside_out.apply_translation([0.0, 3.0, 0.0])
    touching = box.copy()  # shares an edge position with `box`, but not vertex indices
    touching.apply_translation([1.0, 0.0, 0.0])
    sheet = trimesh.Trimesh([[0, 0, 5], [1, 0, 5], [0, 1, 5]], [[0, 1, 2]])
    m = trimesh.util.concatenate([box, ball, inside_out, touching, sheet])
    piece, orientation = closed_pieces(m.vertices, m.faces)
    assert np.bincount(piece).tolist() == [12, 320, 12, 12, 1]
    assert orientation.tolist() == [1, 1, -1, 1, 0]
    seamed = box.copy()
    seamed.unmerge_vertices()  # faces share positions only: index-disconnected patches...
    _, o = closed_pieces(seamed.vertices, seamed.faces)
    assert len(o) == 12 and (o == 0).all()  # ...are open pieces: never culled
    v0 = box.faces[0, 0]  # face 0 gets its own copy of a vertex: welded, still closed
    f = box.faces.copy()
    f[0, 0] = len(box.vertices)
    split_seam = trimesh.Trimesh(np.vstack([box.vertices, box.vertices[v0]]), f, process=False)
    assert closed_pieces(split_seam.vertices, split_seam.faces)[1].tolist() == [1]
    # an outward and an inside-out box sharing one vertex index: two pieces, each its own way
    joined_f = np.vstack([box.faces, inside_out.faces + len(box.vertices)])
    joined_v = np.vstack([box.vertices, inside_out.vertices])
    k = int(inside_out.faces[0, 0]) + len(box.vertices)
    joined_v[k] = box.vertices[0]
    joined_f[joined_f == k] = 0
    p2, o2 = closed_pieces(joined_v, joined_f)
    assert np.bincount(p2).tolist() == [12, 12] and o2.tolist() == [1, -1]
    holed = trimesh.Trimesh(box.vertices, box.faces[1:])  # one face missing
    assert closed_pieces(holed.vertices, holed.faces)[1].tolist() == [0]


@needs_egl
def test_moderngl_culling_is_exact_inside_near_and_around_solids():
    """Back faces of closed pieces are culled only where that cannot change the nearest hit."""
    intr = intrinsics_from_fov(96, 72, 90.0)
    room = trimesh.creation.box((4.0, 3.0, 4.0))  # outward normals, camera inside: two-sided
    crate = trimesh.creation.box((0.6, 0.6, 0.6))
    crate.apply_translation([0.0, 0.0, -1.2])
    hollow = trimesh.creation.icosphere(2, 0.3)  # inward normals, seen from outside
    hollow.invert()
    hollow.apply_translation([0.9, 0.2, -1.0])
    sheet = trimesh.creation.box((0.5, 0.5, 0.5))
    sheet = trimesh.Trimesh(sheet.vertices, sheet.faces[:6])  # open: two-sided
    sheet.apply_translation([-0.9, 0.0, -1.0])
    m = trimesh.util.concatenate([room, crate, hollow, sheet])
    rng = np.random.default_rng(1)
    static = MeshData.make(m.vertices, m.faces, rng.integers(40, 250, (len(m.vertices), 3)))
    Ts = np.stack([
        look_at([0.0, 0.3, 0.5], [0.0, 0.0, -1.2]),  # outside everything but the room
        look_at([0.0, 0.0, -0.895], [0.0, 0.0, -1.2]),  # 5 mm from the crate: near plane cuts in
        look_at([0.0, 0.0, -1.2], [0.0, 0.0, -2.0]),  # inside the crate: sees its inner faces
        look_at([0.9, 0.2, -1.0], [0.9, 0.2, -2.0]),  # inside the inverted ball
        look_at([-0.9, 0.0, -1.0], [-0.9, 0.0, 0.0]),  # inside the open box, looking out of it
    ])
    body_faces = np.zeros((0, 3), np.int32)
    verts = np.zeros((len(Ts), 0, 3), np.float32)
    rc = RaycastBackend(intr)
    ref = render_all(rc, static, body_faces, np.zeros((0, 3), np.uint8), Ts, verts)
    with make_backend(intr, "moderngl") as r:
        r.set_static(static)
        assert r._pieces[4].tolist() == [1, 1, -1, 0]
        depth = np.stack([r.render(T).depth_m.copy() for T in Ts])
        modes = [{c for c, _, _ in r._static_draws(T[:3, 3])} for T in Ts]
    assert modes[0] == {"back", "front", None}  # culling is on where it is safe
    assert "back" not in modes[1] and "back" not in modes[2]  # not at or in the crate
    rep = compare_to_raycast(depth, static, body_faces, np.zeros((0, 3), np.uint8), Ts, verts, intr)
    assert rep["unexplained"] == [], rep["unexplained"][:5]
    assert rep["ties"] <= MAX_TIE_FRACTION * rep["pixels"] + 1, rep
    assert rep["hit_pixels"] == rep["pixels"] and (depth > 0).all()


@pytest.mark.parametrize("backend", ["pyrender", "pyrender-egl"])
def test_pyrender_depth_matches_raycast_everywhere_and_its_shader_cache_hits(backend, synth_case, tmp_path):
    out = _render_in_subprocess(backend, synth_case, tmp_path)
    _check_agreement(out["depth"], synth_case, min_silhouettes=1000)
    # the OSMesa fix: programs are compiled once, not once per mesh per frame
    assert int(out["progs_after"]) == int(out["progs"]) <= 4


@needs_egl
def test_depth_agrees_for_the_anny_body_in_a_real_scene(anny_case):
    c = anny_case
    with make_backend(c["intr"], "moderngl") as r:
        depth = render_all(r, c["static"], c["faces"], c["colors"], c["Ts"], c["verts"])
    rep = _check_agreement(depth, c, min_silhouettes=300)
    # the body (arm, hand) is in view: a good share of the pixels is nearer than 1 m
    assert (depth < 1.0).mean() > 0.05, rep


def test_raycast_colour_matches_moderngl(synth_case):
    if not HAVE_EGL:
        pytest.skip("no EGL")
    c = synth_case
    rc = RaycastBackend(c["intr"])
    rc.set_static(c["static"])
    rc.set_dynamic(c["faces"], c["colors"])
    with make_backend(c["intr"], "moderngl") as r:
        r.set_static(c["static"])
        r.set_dynamic(c["faces"], c["colors"])
        a = r.render(c["Ts"][2], c["verts"][2]).rgb.astype(int)
    b = rc.render(c["Ts"][2], c["verts"][2]).rgb.astype(int)
    # same shading formula: only rounding and the odd silhouette tie differ
    assert np.mean(np.abs(a - b) > 3) < 1e-3


# --------------------------------------------------------------------------------------------
# backend choice


def test_backend_choice_rules(monkeypatch):
    monkeypatch.delenv("CIRCLE_RENDER_BACKEND", raising=False)
    assert resolve_backend_name("auto") == "auto"
    assert resolve_backend_name("raycast") == "raycast"
    monkeypatch.setenv("CIRCLE_RENDER_BACKEND", "raycast")
    assert resolve_backend_name("auto") == "raycast"
    assert resolve_backend_name("moderngl") == "moderngl"  # config beats the environment
    intr = intrinsics_from_fov(16, 12)
    with make_backend(intr) as r:
        assert r.name == "raycast"
    monkeypatch.setenv("CIRCLE_RENDER_BACKEND", "blender")
    with pytest.raises(ConfigError):
        resolve_backend_name("auto")
    with pytest.raises(ConfigError):
        make_backend(intr, "blender")
    assert set(BACKENDS) == {"moderngl", "pyrender", "pyrender-egl", "raycast"}


def test_auto_falls_back_to_raycasting_when_no_gl_context(monkeypatch):
    import circle_core.render as render

    monkeypatch.delenv("CIRCLE_RENDER_BACKEND", raising=False)
    original = render._construct

    def no_gl(name, intr):
        if name != "raycast":
            raise DependencyError(f"{name}: no GL in this test")
        return original(name, intr)

    monkeypatch.setattr(render, "_construct", no_gl)
    monkeypatch.setattr(render, "_unavailable", {})
    r, notes = make_backend(intrinsics_from_fov(16, 12), return_notes=True)
    assert r.name == "raycast"
    assert [n.split(":")[0] for n in notes] == ["moderngl", "pyrender"]


@needs_egl
def test_auto_prefers_moderngl_when_egl_works(monkeypatch):
    monkeypatch.delenv("CIRCLE_RENDER_BACKEND", raising=False)
    with make_backend(intrinsics_from_fov(16, 12)) as r:
        assert r.name == "moderngl"


# --------------------------------------------------------------------------------------------
# clip files


def _clip_inputs(n_mocap: int = 37):
    verts, faces, head = synthetic_body(n_mocap)
    poses = headset_poses_following(verts)
    return verts, faces, head, poses


def test_render_clip_writes_playable_video_depth_and_camera(tmp_path):
    verts, faces, head, poses = _clip_inputs(37)
    cfg = RenderConfig(backend="moderngl" if HAVE_EGL else "raycast", width=160, height=120,
                       depth_format="both")
    res = render_clip(synthetic_room(), verts, faces, poses, cfg, tmp_path, "seq.A.1", head_vertex_ids=head)
    expected = len(range(0, 37, 4))
    assert res.frames.tolist() == list(range(0, 37, 4)) and expected == 10
    # the mp4 opens with OpenCV, is H.264, and has every frame
    info = read_video_info(res.paths["rgb"])
    assert info["frames"] == expected and (info["width"], info["height"]) == (160, 120)
    assert info["fourcc"].lower() in ("h264", "avc1")
    assert info["fps"] == pytest.approx(30.0)
    # depth: release float16 npy and lossless FFV1 agree with each other and with a fresh render
    d16 = np.load(res.paths["depth_npy"], allow_pickle=False)
    assert d16.dtype == np.float16 and d16.shape == (expected, 120, 160)
    d_mkv = read_depth(res.paths["depth_ffv1"])
    assert np.abs(d_mkv - d16.astype(np.float32)).max() < 0.5 * DEPTH_UNIT_M + 4e-3  # float16 at 4 m: 2 mm
    keep, bfaces = hide_vertices(faces, verts.shape[1], head)
    with make_backend(res.intrinsics, cfg.backend) as r:
        r.set_static(synthetic_room())
        r.set_dynamic(bfaces, np.full((len(keep), 3), 200, np.uint8))
        fresh = r.render(pose_to_matrix(poses[8]), verts[8][keep]).depth_m
    raw = read_depth_uint16(res.paths["depth_ffv1"])
    assert np.array_equal(raw[2], depth_to_uint16(fresh))  # bit exact, frame 2 = mocap frame 8
    # camera metadata
    meta = json.loads(res.paths["camera"].read_text())
    assert meta["mocap_frames"] == res.frames.tolist() and meta["fps"] == 30.0
    assert np.allclose(meta["intrinsics"]["K"], res.intrinsics.K)
    assert meta["intrinsics"]["near_m"] == 0.01 and meta["intrinsics"]["far_m"] == 10.0
    assert meta["config"]["frame_step"] == 4 and meta["backend"] == cfg.backend
    assert set(meta["files"]) == {"rgb", "depth_ffv1", "depth_npy"}
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(p.name for p in res.paths.values())


def test_rendered_frames_are_neither_black_nor_empty(tmp_path):
    verts, faces, head, poses = _clip_inputs(24)
    cfg = RenderConfig(backend="moderngl" if HAVE_EGL else "raycast", width=160, height=120, frame_step=3)
    res = render_clip(synthetic_room(), verts, faces, poses, cfg, tmp_path, "clip", head_vertex_ids=head)
    rgb = read_rgb_frames(res.paths["rgb"])
    assert rgb.shape == (8, 120, 160, 3)
    grey = rgb.astype(np.float32).mean(axis=-1)
    assert np.all(grey.mean(axis=(1, 2)) > 30) and np.all(grey.mean(axis=(1, 2)) < 240)
    assert np.all(grey.std(axis=(1, 2)) > 10)  # structure, not one colour
    # the body is in view: skin-coloured pixels (reddish) in every frame
    skin = (rgb[..., 0].astype(int) - rgb[..., 2]) > 25
    assert np.all(skin.mean(axis=(1, 2)) > 0.01)
    assert res.stats.problems() == [] and np.all(res.stats.valid_depth_fraction == 1.0)
    # the detector catches a broken clip: the camera outside the room looking away sees nothing
    away = poses.copy()
    away[:, :3] = [0.0, 1.0, 30.0]
    bad = render_clip(synthetic_room(), verts, faces, away, cfg, tmp_path / "bad", "clip")
    assert any("no geometry" in p for p in bad.stats.problems())
    assert any("flat colour" in p for p in bad.stats.problems())
    black = FrameStats(np.zeros(3), np.zeros(3), np.ones(3))
    assert any("flat colour" in p for p in black.problems())


def test_head_vertices_are_hidden_from_the_headset_camera():
    verts, faces, head, _ = _clip_inputs(2)
    intr = intrinsics_from_fov(64, 48)
    centre = verts[0][head].mean(axis=0)
    T = pose_to_matrix(np.concatenate([centre, [0, 0, 0, 1]]))
    rc = RaycastBackend(intr)
    rc.set_static(synthetic_room())
    rc.set_dynamic(faces, np.full((verts.shape[1], 3), 200, np.uint8))
    inside = rc.render(T, verts[0]).depth_m
    assert inside.max() < 0.12  # inside the head: the skull fills the view
    keep, bfaces = hide_vertices(faces, verts.shape[1], head)
    assert not np.isin(head, keep).any() and bfaces.max() < len(keep)
    rc.set_dynamic(bfaces, np.full((len(keep), 3), 200, np.uint8))
    seen = rc.render(T, verts[0][keep]).depth_m
    assert seen[: intr.height // 2].min() > 0.5  # looking level and up: the room, not the head


def test_render_clip_rejects_mismatched_inputs(tmp_path):
    verts, faces, head, poses = _clip_inputs(8)
    with pytest.raises(ConfigError, match="frames"):
        render_clip(None, verts, faces, poses[:5], RenderConfig(backend="raycast"), tmp_path, "x")
    with pytest.raises(ConfigError):
        render_clip(None, verts, faces, poses, RenderConfig(backend="raycast", depth_format="exr"), tmp_path, "x")
    with pytest.raises(ConfigError):
        render_clip(None, verts[..., :2], faces, poses, RenderConfig(backend="raycast"), tmp_path, "x")
    assert not any(tmp_path.iterdir())


def test_depth_files_round_trip_and_writers_are_atomic(tmp_path):
    rng = np.random.default_rng(3)
    depth = rng.uniform(0.01, 10.0, size=(5, 24, 32)).astype(np.float32)
    depth[:, :3] = 0.0  # no surface
    with DepthFfv1Writer(tmp_path / "d.mkv", 32, 24, 30.0) as w:
        for d in depth:
            w.write(d)
    raw = read_depth_uint16(tmp_path / "d.mkv")
    assert raw.dtype == np.uint16 and np.array_equal(raw, depth_to_uint16(depth))
    assert np.abs(read_depth(tmp_path / "d.mkv") - depth).max() <= 0.5 * DEPTH_UNIT_M + 1e-6
    assert np.all(read_depth(tmp_path / "d.mkv")[:, :3] == 0)
    npy = depth_mkv_to_npy(tmp_path / "d.mkv", tmp_path / "d_d.npy")
    d16 = np.load(npy, allow_pickle=False)
    assert d16.dtype == np.float16 and d16.shape == depth.shape
    assert np.allclose(d16, raw * DEPTH_UNIT_M, rtol=1e-3, atol=1e-6)
    # a failed write leaves neither the target nor a temporary file behind
    with pytest.raises(RuntimeError):
        with Mp4Writer(tmp_path / "v.mp4", 32, 24, 30.0) as w:
            w.write(np.zeros((24, 32, 3), np.uint8))
            raise RuntimeError("boom")
    assert not (tmp_path / "v.mp4").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.mkv", "d_d.npy"]
    with pytest.raises(InputError):
        read_depth(tmp_path / "missing.mkv")


# --------------------------------------------------------------------------------------------
# previews


def test_preview_strip_shows_the_body_moving_and_the_goal(tmp_path):
    verts, faces, head, _ = _clip_inputs(30)
    goal = np.array([0.6, 0.9, -1.2])
    cfg = PreviewConfig(backend="moderngl" if HAVE_EGL else "raycast", width=160, height=120, stills=3)
    res = render_preview(synthetic_room(), verts, faces, goal, tmp_path / "p.png", cfg, title="clip")
    assert res.path.is_file() and res.image.shape == (120, 480, 3)
    assert res.frames.tolist() == [0, 14, 29]
    import cv2

    png = cv2.imread(str(res.path))[..., ::-1]
    assert np.array_equal(png, res.image)
    stills = res.image.reshape(120, 3, 160, 3).transpose(1, 0, 2, 3)
    # the body moves between stills
    assert np.abs(stills[0].astype(int) - stills[2]).mean() > 1.0
    # the goal is marked in red (ball and ring) in every still: red pixels that are not there
    # without a goal
    def red_per_still(img):
        red = (img[..., 0] > 150) & (img[..., 1] < 90) & (img[..., 2] < 90)
        return red.reshape(120, 3, 160).sum(axis=(0, 2))

    no_goal = render_preview(synthetic_room(), verts, faces, None, tmp_path / "n.png", cfg)
    assert np.all(red_per_still(res.image) - red_per_still(no_goal.image) > 30)
    # the stills are not empty
    assert np.all(stills.reshape(3, -1, 3).std(axis=1).mean(axis=1) > 10)


def test_preview_without_goal_and_bad_input(tmp_path):
    verts, faces, _, _ = _clip_inputs(5)
    cfg = PreviewConfig(backend="raycast", width=64, height=48, stills=2)
    res = render_preview(None, verts, faces, None, tmp_path / "p.png", cfg)
    assert res.image.shape == (48, 128, 3)
    with pytest.raises(ConfigError):
        render_preview(None, verts[0], faces, None, tmp_path / "q.png", cfg)


# --------------------------------------------------------------------------------------------
# memory stays flat over a 300-frame render

_SUBPROCESS_MEMORY = textwrap.dedent("""
    import json, os, sys, numpy as np
    sys.path.insert(0, {repo!r})
    sys.path.insert(0, {tests!r})
    from test_render import synthetic_body, synthetic_room, headset_poses_following
    from circle_core.render import RenderConfig, render_clip

    def rss_mb():
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20

    verts, faces, head = synthetic_body(300)
    poses = headset_poses_following(verts)
    out = {{}}
    for backend in {backends!r}:
        samples = {{}}
        def progress(done, total, label):
            if done in (30, 300):
                samples[done] = rss_mb()
        cfg = RenderConfig(backend=backend, width=160, height=120, frame_step=1)
        render_clip(synthetic_room(), verts, faces, poses, cfg, {tmp!r} + "/" + backend, "m",
                    head_vertex_ids=head, progress=progress)
        out[backend] = samples
    print(json.dumps(out))
""")


@pytest.mark.slow
def test_memory_stays_flat_over_300_frames(tmp_path):
    backends = ["pyrender", "raycast"] + (["moderngl"] if HAVE_EGL else [])
    code = _SUBPROCESS_MEMORY.format(repo=str(REPO), tests=str(REPO / "tests"), tmp=str(tmp_path),
                                     backends=backends)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600,
                         env={**os.environ, "PYOPENGL_PLATFORM": ""})
    assert res.returncode == 0, res.stderr
    samples = json.loads(res.stdout.strip().splitlines()[-1])
    for backend, s in samples.items():
        growth = s["300"] - s["30"]
        # unpatched pyrender on OSMesa leaks a GL program per mesh per frame: hundreds of MB here
        assert growth < 25.0, (backend, s)


def test_render_fitted_clip_from_the_processed_files(anny_case, tmp_path):
    from circle_core.atomic import write_npz
    from circle_core.io.vr_data import VRData, write_vr_data
    from circle_core.render.egocentric import render_fitted_clip

    body = anny_case["body"]
    n = 9
    rng = np.random.default_rng(0)
    trans = np.stack([np.linspace(-0.3, 0.3, n), np.zeros(n), np.linspace(0.3, -0.3, n)], axis=1)
    pose_body = rng.normal(0, 0.05, (n, 63))
    write_npz(tmp_path / "fit.npz", trans=trans.astype(np.float32), root_orient=np.zeros((n, 3), np.float32),
              pose_body=pose_body.astype(np.float32), betas=np.full(6, 0.5, np.float32))
    head_y = 1.55
    from scipy.spatial.transform import Rotation

    q = Rotation.from_euler("x", -45, degrees=True).as_quat()
    vr = VRData(bvh_trim_indices=(10, 10 + n), target_bone="RightHand", goal=np.array([0.5, 1.0, -0.8]),
                dt_ms=np.r_[0.0, np.full(n - 1, 1000 / 120)], position=trans + [0, head_y, -0.1],
                quat_xyzw=np.tile(q, (n, 1)))
    write_vr_data(tmp_path / "vr_data.json", vr)
    cfg = RenderConfig(backend="moderngl" if HAVE_EGL else "raycast", width=96, height=72)
    res, prev = render_fitted_clip(anny_case["static"], body, tmp_path / "fit.npz", tmp_path / "vr_data.json",
                                   tmp_path / "out", "seq", cfg)
    assert res.frames.tolist() == [0, 4, 8]
    assert read_video_info(res.paths["rgb"])["frames"] == 3
    meta = json.loads(res.paths["camera"].read_text())
    assert meta["mocap_frames"] == [0, 4, 8] and meta["fps"] == 30.0 and meta["head_hidden"]
    assert prev is not None and prev.path.name == "seq_preview.png" and res.paths["preview"] == prev.path
    # the skinned body is in view: near pixels in the depth
    assert (read_depth(res.paths["depth_ffv1"]) < 1.0).mean() > 0.02
    write_npz(tmp_path / "short.npz", trans=trans[:5], root_orient=np.zeros((5, 3)), pose_body=pose_body[:5],
              betas=np.full(6, 0.5))
    with pytest.raises(InputError, match="frames"):
        render_fitted_clip(None, body, tmp_path / "short.npz", tmp_path / "vr_data.json", tmp_path / "o2", "x", cfg)
