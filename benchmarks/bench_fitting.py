"""Stage II marker-fitting throughput against MoSh++ (0.25-0.4 frames/s, STACK-NOTES).

    .venv/bin/python benchmarks/bench_fitting.py [--clips 4] [--frames 1200] [--repeat 2]
                                                 [--session RAW_SESSION_DIR] [--device cpu|cuda]
    .venv/bin/python benchmarks/bench_fitting.py --pig-figure docs/img/pig_fit.png

Workload: ``--clips`` clips of ``--frames`` frames at 120 Hz, 53 studio markers with 0.7 mm noise,
10 % occlusion gaps and one label swap each, from ``circle_core.fitting.synthetic`` (no scenes
needed); or, with ``--session``, the C3D clips of a raw studio session (stage I is run first and
not timed: it is once per subject). Stage II accuracy against the known truth is printed with the
speed, so a faster setting that fits worse shows.

Printed:
- frames per CPU-second with one thread (CPU time, not wall: this 2-core machine is shared and
  wall time swings 2-3x with the neighbours' load while CPU time holds within ~10 %);
- wall frames/s of two worker processes, one thread each, fitting clips in parallel (what the
  Dask fan-out does on 2 cores) - the figure the goal is about;
- wall frames/s of one process with two torch threads (``FitConfig(cpu_threads=2)``: barely
  faster than one and much slower when the machine is loaded - the ops are many and small -
  which is why ``cpu_threads`` defaults to 1 and clips are parallelised over processes);
- the CUDA figure when ``--device cuda`` (or a GPU is present with ``--device auto``);
- each as a ratio against MoSh++ at 0.4 frames/s (the generous end of 0.25-0.4). Goal: >= 500
  frames/s on 2 CPU cores, i.e. >= 1000x.
"""

from __future__ import annotations

import argparse
import glob
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

MOSH_FPS = (0.25, 0.4)


def _workload(args):
    """(clips, subject, truth joints per clip) for the benchmark."""
    import torch

    from circle_core.body import load_body_model
    from circle_core.fitting import FitConfig, fit_subject, load_layout
    from circle_core.fitting.synthetic import make_clip, perturbed_subject

    body = load_body_model("anny")
    if args.session:
        from circle_core.atomic import load_npz
        from circle_core.io.c3d import read_c3d

        files = sorted(glob.glob(os.path.join(args.session, "mocap", "*.c3d")))
        clips = [read_c3d(f) for f in files]
        truths = []
        for f, c in zip(files, clips):
            t = Path(f).parent.parent / "truth" / (Path(f).stem + ".npz")
            if t.exists():
                tr = load_npz(t)
                # truth lives in the scene frame, the C3D in the mocap frame: one constant shift
                shift = np.nanmedian((tr["markers"] - c.markers).reshape(-1, 3), axis=0) \
                    if tr["markers"].shape == c.markers.shape else np.zeros(3)
                truths.append(tr["joints"] - shift)
            else:
                truths.append(None)
        torch.set_num_threads(1)
        subject = fit_subject(clips, load_layout("studio"), body, FitConfig(device="cpu"))
        return clips, subject, truths
    rng = np.random.default_rng(0)
    subject = perturbed_subject(load_layout("studio"), body, rng)
    clips = [make_clip(body, subject, n_frames=args.frames, seed=100 + i, noise_mm=0.7,
                       gap_rate=0.1, swap_pairs=1) for i in range(args.clips)]
    return clips, subject, [c.truth_joints for c in clips]


def _fit_all(clips, subject, device="cpu", threads=1):
    from circle_core.body import load_body_model
    from circle_core.fitting import FitConfig, fit_clip

    body = load_body_model("anny", device=device if device != "auto" else "cpu")
    cfg = FitConfig(device=device, cpu_threads=threads)
    return [fit_clip(c, subject, body, cfg) for c in clips]


def _worker(payload):
    import torch

    torch.set_num_threads(1)
    clips, subject = payload
    t = time.perf_counter()
    fits = _fit_all(clips, subject)
    return time.perf_counter() - t, sum(f.num_frames for f in fits)


def _accuracy(fits, truths) -> dict:
    marker = np.concatenate([f.marker_error_mm for f in fits])
    joints = [np.linalg.norm(f.joints - t, axis=-1).mean(axis=1) * 1000
              for f, t in zip(fits, truths) if t is not None and t.shape == f.joints.shape]
    out = {"marker_error_mm": round(float(np.nanmean(marker)), 3)}
    if joints:
        out["joint_error_mm"] = round(float(np.concatenate(joints).mean()), 3)
    return out


def line(name: str, fps: float) -> None:
    lo, hi = (fps / m for m in reversed(MOSH_FPS))
    print(f"{name:48s} {fps:9.1f} frames/s   {lo:8.0f}x-{hi:.0f}x MoSh++")


def pig_figure(out_png: str) -> dict:
    """Fit the Plug-in Gait sample (stage I + II), print its marker error, draw the fit.

    The picture: three frames of the walk seen along world Z (the walk goes along X) and along
    world X, the fitted anny mesh (flat shaded, painter's order) with the C3D's markers (red)
    and the fitted latent markers (blue).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from circle_core.body import load_body_model
    from circle_core.fitting import FitConfig, fit_clip, fit_subject, load_layout
    from circle_core.fitting.stage2 import PoseState, solver_for_subject
    from circle_core.io.c3d import read_c3d
    from circle_core.rotations import axis_angle_to_matrix

    torch.set_num_threads(1)
    sample = Path(__file__).resolve().parents[2] / "shared" / "samples" / \
        "PiG_Motion-FlatFoot-Full.c3d"
    data = read_c3d(sample)
    body = load_body_model("anny")
    cfg = FitConfig(device="cpu")
    subject = fit_subject([data], load_layout("plug-in-gait"), body, cfg)
    fit = fit_clip(data, subject, body, cfg)
    rep = {"sample": sample.name, "frames": fit.num_frames,
           "markers": fit.report["markers_matched"],
           "mean_marker_error_mm": fit.report["mean_marker_error_mm"],
           "median_marker_error_mm": fit.report["median_marker_error_mm"],
           "p95_marker_error_mm": fit.report["p95_marker_error_mm"],
           "stage1_marker_error_mm": subject.report["mean_marker_error_mm"],
           "shape": subject.report["shape"]}
    frames = np.linspace(0, fit.num_frames - 1, 3).round().astype(int)
    t = lambda x: torch.as_tensor(np.asarray(x), dtype=torch.float32)  # noqa: E731
    with torch.no_grad():
        verts = body(t(subject.shape[None]), t(fit.root_orient[frames]),
                     t(fit.pose_body[frames]), t(fit.trans[frames])).vertices.numpy()
        match = subject.layout.match(data.labels)
        solver = solver_for_subject(subject, body, match.layout_index, cfg)
        rot = axis_angle_to_matrix(t(np.concatenate([fit.root_orient[:, None],
                                                     fit.pose_body.reshape(-1, 21, 3)], 1)))
        fitted = solver.pose_markers(PoseState(rot, t(fit.trans)))[0].numpy()
    observed = data.markers[:, match.data_index]
    faces = body.faces
    fig, axes = plt.subplots(2, 3, figsize=(12, 9))
    for col, f in enumerate(frames):
        v = verts[col]
        for row, (ax_h, ax_d, name) in enumerate(((0, 2, "seen along Z"), (2, 0, "seen along X"))):
            ax = axes[row, col]
            tri = v[faces]                                             # (F, 3, 3)
            normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
            view = np.zeros(3)
            front = name.endswith("Z")
            view[ax_d] = 1.0 if front else -1.0
            shade = np.clip(normal @ -view, 0, 1) * 0.6 + 0.3
            depth = tri[:, :, ax_d].mean(axis=1) * (1.0 if front else -1.0)
            order = np.argsort(-depth)                                 # far first
            sgn = 1 if front else -1
            hx = v[:, ax_h] * sgn
            ax.tripcolor(hx, v[:, 1], faces[order], facecolors=shade[order], cmap="Greys_r",
                         vmin=0, vmax=1.2, edgecolors="none")
            ok = np.isfinite(observed[f]).all(axis=1)
            ax.scatter(sgn * observed[f, ok, ax_h], observed[f, ok, 1], s=14, c="red",
                       label="C3D markers", zorder=3)
            ax.scatter(sgn * fitted[f, :, ax_h], fitted[f, :, 1], s=5, c="blue",
                       label="fitted markers", zorder=4)
            ax.set_aspect("equal")
            ax.set_title(f"frame {f} ({name}), {fit.marker_error_mm[f]:.1f} mm")
            ax.axis("off")
    axes[0, 0].legend(loc="lower left", fontsize=8)
    fig.suptitle(f"{sample.name}: anny fitted to {rep['markers']} Plug-in Gait markers, "
                 f"mean marker error {rep['mean_marker_error_mm']:.2f} mm over "
                 f"{fit.num_frames} frames")
    fig.tight_layout()
    Path(out_png).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=90)
    plt.close(fig)
    print(f"Plug-in Gait sample: {json.dumps(rep)}")
    print(f"picture: {out_png}")
    return rep


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=4)
    parser.add_argument("--frames", type=int, default=1200)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--session", default=None, help="raw studio session dir (C3D + truth)")
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda", "auto"])
    parser.add_argument("--json", action="store_true", help="print one JSON line at the end")
    parser.add_argument("--pig-figure", default=None, metavar="PNG",
                        help="fit the Plug-in Gait sample, print its marker error, draw the fit "
                             "to PNG (docs/img/pig_fit.png) and exit")
    args = parser.parse_args(argv)
    import torch

    if args.pig_figure:
        pig_figure(args.pig_figure)
        return 0

    clips, subject, truths = _workload(args)
    n_frames = sum(c.markers.shape[0] for c in clips)
    print(f"workload: {len(clips)} clips, {n_frames} frames, {clips[0].markers.shape[1]} markers"
          f"{' from ' + args.session if args.session else ' (synthetic)'}")
    results = {}

    # 1. one thread, CPU time (best of repeat)
    torch.set_num_threads(1)
    _fit_all(clips[:1], subject)  # warm-up
    best = float("inf")
    for _ in range(args.repeat):
        t = time.process_time()
        fits = _fit_all(clips, subject)
        best = min(best, time.process_time() - t)
    results["cpu_1thread_fps"] = n_frames / best
    results.update(_accuracy(fits, truths))
    print(f"accuracy: {json.dumps(_accuracy(fits, truths))}")
    line("CPU, 1 thread (frames per CPU-second)", results["cpu_1thread_fps"])

    # 2. two processes x one thread, wall (the 2-core figure)
    # balance the two workers by frames (longest clips first, to the lighter worker)
    loads, shares = [0, 0], [[], []]
    for c in sorted(clips, key=lambda c: -c.markers.shape[0]):
        w = int(np.argmin(loads))
        shares[w].append(c)
        loads[w] += c.markers.shape[0]
    halves = [(share, subject) for share in shares]
    ctx = mp.get_context("fork")
    best = float("inf")
    for _ in range(args.repeat):
        t = time.perf_counter()
        with ctx.Pool(2) as pool:
            pool.map(_worker, halves)
        best = min(best, time.perf_counter() - t)
    results["cpu_2proc_wall_fps"] = n_frames / best
    line("CPU, 2 processes x 1 thread (wall, 2 cores)", results["cpu_2proc_wall_fps"])

    # 3. one process, two threads, wall
    best = float("inf")
    for _ in range(args.repeat):
        t = time.perf_counter()
        _fit_all(clips, subject, threads=2)
        best = min(best, time.perf_counter() - t)
    results["cpu_2threads_wall_fps"] = n_frames / best
    line("CPU, 1 process x 2 threads (wall)", results["cpu_2threads_wall_fps"])

    # 4. CUDA
    if args.device in ("cuda", "auto") and torch.cuda.is_available():
        _fit_all(clips[:1], subject, "cuda")
        torch.cuda.synchronize()
        best = float("inf")
        for _ in range(args.repeat):
            t = time.perf_counter()
            fits = _fit_all(clips, subject, "cuda")
            torch.cuda.synchronize()
            best = min(best, time.perf_counter() - t)
        results["cuda_fps"] = n_frames / best
        results["cuda_device"] = torch.cuda.get_device_name(0)
        print(f"accuracy (cuda): {json.dumps(_accuracy(fits, truths))}")
        line(f"CUDA ({results['cuda_device']})", results["cuda_fps"])
    goal = results["cpu_2proc_wall_fps"] >= 500
    print(f"goal >= 500 frames/s on 2 CPU cores (>= 1000x MoSh++): "
          f"{'met' if goal else 'NOT met'} ({results['cpu_2proc_wall_fps']:.0f} frames/s)")
    if args.json:
        print(json.dumps({k: (round(v, 1) if isinstance(v, float) else v)
                          for k, v in results.items()}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
