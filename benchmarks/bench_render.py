"""RGB-D frames/s of each render backend, with the deforming body in view, as ratios against pyrender.

    .venv/bin/python benchmarks/bench_render.py [--frames 300] [--scene media_room] [--sizes 320x240,640x480]

Anchor: plain patched pyrender on OSMesa (the design card's renderer with the STACK-NOTES fixes),
measured in the same run. Each backend runs in its own subprocess (PyOpenGL binds its platform
process-wide, and a fresh process keeps the measurements independent). A frame = upload the
posed body, render colour + z-depth, read both back into numpy; the scene is the largest built-in
room and the body is anny (9.2k vertices and 18.4k faces once the head is hidden) walking and
reaching, seen from the headset looking down (if the anny cache is missing, a deforming capsule
stands in). The last line measures a whole ``render_clip`` (render + H.264 + FFV1 encode) with
the automatic backend.

Printed per backend and size: wall-clock FPS over the run, FPS of the best 30-frame stretch and
process CPU ms per frame (all threads) -- both useful on a shared machine, where wall time
depends on the neighbours --, the share of pixels showing the body, and FPS / pyrender FPS.
Goal: fastest >= 100 FPS at 640x480 on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

ANCHOR = "pyrender"
BACKENDS = ("pyrender", "pyrender-egl", "moderngl", "moderngl-1thread", "raycast")
# "-1thread": the same backend with llvmpipe rasterising on the calling thread (LP_NUM_THREADS=0),
# which wins on a machine whose cores are busy with other work
VARIANT_ENV = {"moderngl-1thread": ("moderngl", {"LP_NUM_THREADS": "0"})}
MAX_SECONDS = 20.0  # per backend and size: slow backends render fewer frames
WINDOW = 30  # frames of the "best window" figure


def make_motion(n_frames: int):
    """Body vertices (N, V', 3) with the head hidden, faces, headset poses (N, 7), body name."""
    from scipy.spatial.transform import Rotation

    from circle_core.render import hide_vertices

    t = np.linspace(0.0, 1.0, n_frames)
    try:
        import torch

        from circle_core.body import load_body_model
        from circle_core.body.anny_backend import cache_path

        if not cache_path().exists():
            raise FileNotFoundError(cache_path())
        body = load_body_model("anny")
        torch.set_num_threads(1)
        pose = np.zeros((n_frames, 21, 3))
        pose[:, 16, 2] = 1.3 * np.sin(np.pi * t)  # right shoulder: reach up and back down
        pose[:, 18, 1] = 0.9 * np.sin(np.pi * t)  # elbow
        pose[:, 2, 0] = 0.35 * np.sin(np.pi * t)  # spine bend
        pose[:, 0, 0] = -0.4 * np.sin(4 * np.pi * t)  # legs swing: walking
        pose[:, 1, 0] = 0.4 * np.sin(4 * np.pi * t)
        trans = np.stack([1.2 * t - 0.6, 0 * t, 0.8 - 1.6 * t], axis=1)
        yaw = np.arctan2(-1.2, 1.6)
        root = np.zeros((n_frames, 3))
        root[:, 1] = yaw
        verts, joints = [], []
        with torch.no_grad():
            for s in range(0, n_frames, 100):
                sl = slice(s, s + 100)
                out = body(body.default_shape(1), torch.tensor(root[sl], dtype=torch.float32),
                           torch.tensor(pose[sl].reshape(-1, 63), dtype=torch.float32),
                           torch.tensor(trans[sl], dtype=torch.float32))
                verts.append(out.vertices.numpy())
                joints.append(out.joints.numpy())
        verts, joints = np.concatenate(verts), np.concatenate(joints)
        faces, head_ids, name = body.faces, body.head_vertex_ids, "anny"
        head = joints[:, 15]
        rot = Rotation.from_euler("y", yaw) * Rotation.from_euler("x", -45, degrees=True)
    except (FileNotFoundError, ImportError):
        sys.path.insert(0, str(REPO / "tests"))
        from test_render import headset_poses_following, synthetic_body

        verts, faces, head_ids = synthetic_body(n_frames)
        poses = headset_poses_following(verts)
        keep, bfaces = hide_vertices(faces, verts.shape[1], head_ids)
        return np.ascontiguousarray(verts[:, keep]), bfaces, poses, "capsule"
    pos = head + rot.apply([0.0, 0.0, -0.1]) + [0.0, 0.05, 0.0]
    poses = np.concatenate([pos, np.tile(rot.as_quat(), (n_frames, 1))], axis=1)
    keep, bfaces = hide_vertices(faces, verts.shape[1], head_ids)
    return np.ascontiguousarray(verts[:, keep]), bfaces, poses, name


def worker(backend: str, sizes: list[tuple[int, int]], n_frames: int, scene_id: str) -> dict:
    """Measure one backend at each size (runs in its own process)."""
    from circle_core.render import intrinsics_from_fov, make_backend, pose_to_matrix, scene_mesh_data
    from circle_core.scenes import build_scene

    static = scene_mesh_data(build_scene(scene_id))
    verts, faces, poses, body_name = make_motion(n_frames)
    Ts = pose_to_matrix(poses)
    colors = np.full((verts.shape[1], 3), 200, np.uint8)
    out = {"backend": backend, "body": body_name, "body_vertices": int(verts.shape[1]),
           "body_faces": int(len(faces)), "scene": scene_id, "scene_faces": int(len(static.faces)),
           "results": []}
    for w, h in sizes:
        intr = intrinsics_from_fov(w, h, 90.0)
        with make_backend(intr, backend) as r:
            r.set_static(static)
            r.set_dynamic(faces, colors)
            if backend == "moderngl":
                out["gl_renderer"] = r.ctx.info.get("GL_RENDERER")
            # share of pixels where the body is in front of the scene (is it in view?)
            body_px = []
            for i in range(0, n_frames, max(1, n_frames // 10)):
                with_body = r.render(Ts[i], verts[i]).depth_m.copy()
                without = r.render(Ts[i], None).depth_m
                body_px.append(float((np.abs(with_body - without) > 1e-4).mean()))
            for i in range(3):  # warm-up
                r.render(Ts[i], verts[i])
            c0, t0 = time.process_time(), time.perf_counter()
            done = 0
            stamps = [t0]
            for i in range(n_frames):
                fr = r.render(Ts[i], verts[i])
                done += 1
                stamps.append(time.perf_counter())
                if stamps[-1] - t0 > MAX_SECONDS:
                    break
            wall = time.perf_counter() - t0
            cpu = time.process_time() - c0
            # best WINDOW-frame stretch: the least disturbed by other processes on a shared machine
            st = np.asarray(stamps)
            win = min(WINDOW, done)
            best = win / np.min(st[win:] - st[:-win])
            assert fr.rgb.shape == (h, w, 3) and fr.depth_m.shape == (h, w)
        out["results"].append({"size": f"{w}x{h}", "frames": done, "fps": done / wall, "best_fps": float(best),
                               "cpu_ms_per_frame": 1000 * cpu / done,
                               "body_pixel_fraction": float(np.mean(body_px))})
    return out


def clip_worker(n_frames: int, scene_id: str, size: tuple[int, int]) -> dict:
    """A whole render_clip (auto backend): render + H.264 + FFV1, frames/s of output video."""
    import tempfile

    from circle_core.render import RenderConfig, render_clip
    from circle_core.scenes import build_scene

    verts, faces, poses, body_name = make_motion(n_frames)
    cfg = RenderConfig(width=size[0], height=size[1], frame_step=1)
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        res = render_clip(build_scene(scene_id), verts, faces, poses, cfg, d, "bench")
        wall = time.perf_counter() - t0
        sizes = {k: p.stat().st_size for k, p in res.paths.items()}
    return {"backend": res.backend, "frames": len(res.frames), "fps": len(res.frames) / wall,
            "bytes": sizes, "size": f"{size[0]}x{size[1]}"}


def _run(args: list[str], env: dict | None = None) -> dict:
    res = subprocess.run([sys.executable, __file__, *args], capture_output=True, text=True,
                         env={**os.environ, "PYOPENGL_PLATFORM": "", **(env or {})}, timeout=1800)
    if res.returncode != 0:
        return {"error": (res.stderr.strip().splitlines() or ["?"])[-1]}
    return json.loads(res.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--scene", default="media_room")
    ap.add_argument("--sizes", default="320x240,640x480")
    ap.add_argument("--backends", default=",".join(BACKENDS))
    ap.add_argument("--worker", help=argparse.SUPPRESS)
    ap.add_argument("--clip", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    sizes = [tuple(int(x) for x in s.split("x")) for s in a.sizes.split(",")]
    if a.worker:
        print(json.dumps(worker(a.worker, sizes, a.frames, a.scene)))
        return
    if a.clip:
        print(json.dumps(clip_worker(a.frames, a.scene, sizes[-1])))
        return
    common = ["--frames", str(a.frames), "--scene", a.scene, "--sizes", a.sizes]
    runs = {}
    for b in a.backends.split(","):
        backend, env = VARIANT_ENV.get(b, (b, {}))
        runs[b] = _run(["--worker", backend, *common], env)
    load = os.getloadavg()
    first = next((r for r in runs.values() if "results" in r), {})
    print(f"bench_render: {os.cpu_count()} CPUs, load average {load[0]:.1f} {load[1]:.1f}; "
          f"scene {a.scene} ({first.get('scene_faces')} faces), body {first.get('body')} "
          f"({first.get('body_vertices')} vertices, {first.get('body_faces')} faces, head hidden); "
          f"GL renderer: {runs.get('moderngl', {}).get('gl_renderer', '?')}")
    anchor = {r["size"]: r["fps"] for r in runs.get(ANCHOR, {}).get("results", [])}
    print(f"{'backend':<17}{'size':>9}{'frames':>8}{'FPS':>9}{'best ' + str(WINDOW):>9}{'CPU ms/f':>10}"
          f"{'body px':>9}{'x ' + ANCHOR:>13}")
    for b, r in runs.items():
        if "error" in r:
            print(f"{b:<17}  unavailable: {r['error']}")
            continue
        for s in r["results"]:
            ratio = s["fps"] / anchor[s["size"]] if s["size"] in anchor else float("nan")
            print(f"{b:<17}{s['size']:>9}{s['frames']:>8}{s['fps']:>9.1f}{s['best_fps']:>9.1f}"
                  f"{s['cpu_ms_per_frame']:>10.1f}{s['body_pixel_fraction']:>9.1%}{ratio:>12.1f}x")
    clip = _run(["--clip", *common])
    if "error" in clip:
        print(f"render_clip: unavailable: {clip['error']}")
    else:
        mb = {k: round(v / 2**20, 2) for k, v in clip["bytes"].items()}
        print(f"render_clip ({clip['backend']}, {clip['size']}, render + H.264 + FFV1 depth): "
              f"{clip['fps']:.1f} frames/s over {clip['frames']} frames; files MB {mb}")


if __name__ == "__main__":
    main()
