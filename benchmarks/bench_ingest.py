"""Ingest and sync throughput against their anchors, on the same generated files in one run.

    .venv/bin/python benchmarks/bench_ingest.py [--bvh-frames 100000] [--c3d-frames 144000]
                                                [--clips 200] [--repeat 3]
                                                [--only bvh|c3d|sync]

Prints, best of ``--repeat`` runs each, throughput in frames per CPU-second:
- BVH parse frames/s vs pybvh's ``read_bvh_file`` (goal >= 2x), on a generated 22-joint BVH;
- BVH forward kinematics frames/s vs pybvh's ``joint_positions`` (goal >= 5x);
- C3D read frames/s vs a plain ``ezc3d.c3d`` read of a 20-minute take (144k frames, 53 markers),
  and the peak memory of that read (goal < 2 GB), measured in a fresh process;
- sync (estimate_offset + synchronize) mocap frames/s on synthetic clips and on one 20-minute
  take (goal >= 1M frames/s), with the compiled kernels (``engine="numba"``, the default) against
  the numpy path (``engine="numpy"``, the implementation before them) as the in-run anchor.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from circle_core.io.bvh import make_motion, numba_available, read_bvh, write_bvh  # noqa: E402
from circle_core.io.c3d import read_c3d, write_c3d  # noqa: E402
from circle_core.skeleton import SMPLX_PARENTS  # noqa: E402
from circle_core.sync import estimate_offset, synchronize  # noqa: E402


def best_of(fn, repeat: int) -> tuple[float, object]:
    """Best CPU time (this process, all threads) of ``repeat`` calls, and the last result.

    CPU time, not wall time: the 2-core machines this runs on are shared, and wall time there
    swings 2-3x with the neighbours' load while CPU time stays within ~10 %.
    """
    best, out = float("inf"), None
    for _ in range(repeat):
        t = time.process_time()
        out = fn()
        best = min(best, time.process_time() - t)
    return best, out


def line(name: str, ours: float, anchor: float | None, unit: str, goal: str = "") -> None:
    ratio = f"  ratio {ours / anchor:5.2f}x" if anchor else ""
    anc = f"  anchor {anchor:12,.0f} {unit}" if anchor else ""
    print(f"{name:34s} {ours:12,.0f} {unit}{anc}{ratio}  {goal}")


# --- BVH ------------------------------------------------------------------------------------------

def make_bvh(path: Path, n_frames: int, seed: int = 0) -> None:
    """22 joints (SMPL-X tree), root 6 channels, others 3 (what pybvh accepts), cm, Y up."""
    rng = np.random.default_rng(seed)
    channels = [["Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"]]
    channels += [["Zrotation", "Xrotation", "Yrotation"]] * 21
    motion = rng.uniform(-60.0, 60.0, (n_frames, 6 + 3 * 21))
    motion[:, :3] = rng.normal(0, 100.0, (n_frames, 3))
    m = make_motion([f"joint{j:02d}" for j in range(22)], SMPLX_PARENTS,
                    rng.normal(0, 10.0, (22, 3)), channels, motion, 120.0,
                    end_sites=[10, 11, 15, 20, 21], units="cm", up_axis="y")
    write_bvh(path, m)


def bench_bvh(tmp: Path, n_frames: int, repeat: int) -> dict:
    import pybvh

    path = tmp / "bench.bvh"
    make_bvh(path, n_frames)
    small = tmp / "warm.bvh"
    make_bvh(small, 50)
    read_bvh(small, units="cm")  # compile (or load) the numba scanner, import frames
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t_anchor, ref = best_of(lambda: pybvh.read_bvh_file(path, world_up="+y"), repeat)
        t_ours, m = best_of(lambda: read_bvh(path, units="cm"), repeat)
        t_arrow, _ = best_of(lambda: read_bvh(path, units="cm", engine="arrow"), repeat)

        def anchor_fk():
            ref._node_positions_cached = None  # pybvh caches FK; time a fresh computation
            return ref.joint_positions()

        t_fk_anchor, ref_pos = best_of(anchor_fk, repeat)
        t_fk, pos = best_of(m.positions_local, repeat)
    err = float(np.abs(pos - ref_pos).max())
    engine = "numba" if numba_available() else "arrow"
    print(f"BVH: {n_frames:,} frames x 22 joints, {path.stat().st_size / 1e6:.0f} MB; FK max "
          f"|ours - pybvh| = {err:.1e} file units")
    line(f"BVH parse ({engine}) frames/s", n_frames / t_ours, n_frames / t_anchor, "f/s",
         "goal >= 2x")
    line("BVH parse (arrow fallback) frames/s", n_frames / t_arrow, n_frames / t_anchor, "f/s")
    line("BVH FK frames/s", n_frames / t_fk, n_frames / t_fk_anchor, "f/s", "goal >= 5x")
    return {"bvh_parse_fps": n_frames / t_ours, "bvh_parse_anchor_fps": n_frames / t_anchor,
            "bvh_parse_arrow_fps": n_frames / t_arrow, "bvh_fk_fps": n_frames / t_fk,
            "bvh_fk_anchor_fps": n_frames / t_fk_anchor, "bvh_fk_max_err": err}


# --- C3D ------------------------------------------------------------------------------------------

# Peak resident memory from /proc (VmHWM): ru_maxrss would carry over the parent's peak.
_MEMORY_PROBE = """
import json, sys
sys.path.insert(0, {repo!r})
def hwm_mb():
    for row in open("/proc/self/status"):
        if row.startswith("VmHWM:"):
            return int(row.split()[1]) / 1024
from circle_core.io.c3d import read_c3d
import circle_core.frames, ezc3d  # imports count in the baseline
base = hwm_mb()
md = read_c3d({path!r})
print(json.dumps({{"base_mb": base, "peak_mb": hwm_mb(), "frames": md.n_frames}}))
"""


def bench_c3d(tmp: Path, n_frames: int, repeat: int) -> dict:
    import ezc3d

    rng = np.random.default_rng(1)
    n_markers = 53
    mk = rng.normal(0, 800.0, (n_frames, n_markers, 3))
    mk[rng.random((n_frames, n_markers)) < 0.05] = np.nan  # ~5 % gaps
    path = write_c3d(tmp / "take.c3d", [f"M{i:02d}" for i in range(n_markers)], mk, 120.0)
    del mk
    t_anchor = t_ours = float("inf")
    for _ in range(repeat):  # interleaved, so both see the same page cache and neighbours
        t, raw = best_of(lambda: ezc3d.c3d(str(path)), 1)
        assert raw["data"]["points"].shape[2] == n_frames
        del raw
        t_anchor = min(t_anchor, t)
        t, md = best_of(lambda: read_c3d(path), 1)
        assert md.n_frames == n_frames
        del md
        t_ours = min(t_ours, t)
    repo = str(Path(__file__).resolve().parents[1])
    probe = subprocess.run([sys.executable, "-c", _MEMORY_PROBE.format(repo=repo, path=str(path))],
                           capture_output=True, text=True, check=True)
    mem = json.loads(probe.stdout.strip().splitlines()[-1])
    peak_mb, extra_mb = mem["peak_mb"], mem["peak_mb"] - mem["base_mb"]
    print(f"C3D: {n_frames:,} frames x {n_markers} markers, {path.stat().st_size / 1e6:.0f} MB")
    line("C3D read (checked, cleaned) f/s", n_frames / t_ours, n_frames / t_anchor, "f/s",
         "anchor: plain ezc3d read")
    print(f"{'C3D read peak memory':34s} {peak_mb:12,.0f} MB  (of which the read: "
          f"{extra_mb:,.0f} MB)  goal < 2,048 MB")
    return {"c3d_read_fps": n_frames / t_ours, "c3d_ezc3d_fps": n_frames / t_anchor,
            "c3d_peak_rss_mb": peak_mb, "c3d_read_extra_mb": extra_mb}


# --- sync -----------------------------------------------------------------------------------------

def synthetic_clip(rng, duration_s: float, rate: float = 120.0) -> dict:
    """A compact version of tests/test_sync.py's generator: walking head + rigid headset."""
    from scipy.ndimage import gaussian_filter1d
    from scipy.spatial.transform import Rotation

    fine = 250.0
    n = int((duration_s + 2.5) * fine)
    t = np.arange(n) / fine

    def smooth(sigma, scale):
        x = gaussian_filter1d(rng.normal(size=n), sigma, mode="wrap")
        return x / x.std() * scale

    speed = np.clip(smooth(100, 0.6) + 0.7, 0, 1.4)
    heading = np.cumsum(smooth(100, 0.6)) / fine
    pos = np.stack([np.cumsum(speed * np.cos(heading)) / fine,
                    1.6 + 0.025 * np.sin(2 * np.pi * 3.6 * t) + smooth(90, 0.05),
                    np.cumsum(speed * np.sin(heading)) / fine], 1)
    yaw, pitch = -heading + smooth(75, 0.4), smooth(75, 0.25)
    lat = rng.uniform(0, 2.0)
    tm = lat + np.arange(int((duration_s + 1.0 - lat) * rate)) / rate
    head = np.stack([np.interp(tm, t, pos[:, k]) for k in range(3)], 1)
    th = np.cumsum(rng.uniform(0.8, 1.2, int(duration_s * 130)) / rng.uniform(60, 120))
    th = th[th < duration_s]
    rot = Rotation.from_euler("YX", np.stack([np.interp(th, t, yaw), np.interp(th, t, pitch)], 1))
    hs = np.stack([np.interp(th, t, pos[:, k]) for k in range(3)], 1) + rot.apply([0, 0.08, -0.1])
    return {"head": head, "t": th * 1000.0, "pos": hs, "quat": rot.as_quat(),
            "prior": 0.0, "truth": lat * 1000.0}


def bench_sync(n_clips: int, long_frames: int, repeat: int) -> dict:
    rng = np.random.default_rng(3)
    clips = [synthetic_clip(rng, rng.uniform(5, 20)) for _ in range(n_clips)]
    long_clip = synthetic_clip(rng, long_frames / 120.0)

    def run(cs, engine="auto"):
        errs = []
        for c in cs:
            r = estimate_offset(c["head"], c["t"], c["pos"], 120.0, prior_offset_ms=c["prior"],
                                headset_quat_xyzw=c["quat"], engine=engine)
            synchronize(c["head"], c["t"], c["pos"], c["quat"], 120.0, result=r, engine=engine)
            errs.append(abs(r.offset_ms - c["truth"]))
        return errs

    run(clips[:2])  # imports and the kernels' first compile (or cache load) outside the timing
    run(clips[:2], "numpy")
    frames = sum(len(c["head"]) for c in clips)
    t_clips = t_clips_np = t_long = t_long_np = float("inf")
    for _ in range(repeat):  # interleaved, so both engines see the same neighbours
        t, errs = best_of(lambda: run(clips), 1)
        t_clips = min(t_clips, t)
        t, errs_np = best_of(lambda: run(clips, "numpy"), 1)
        t_clips_np = min(t_clips_np, t)
        t, errs_long = best_of(lambda: run([long_clip]), 1)
        t_long = min(t_long, t)
        t, _ = best_of(lambda: run([long_clip], "numpy"), 1)
        t_long_np = min(t_long_np, t)
    same = float(np.max(np.abs(np.array(errs) - np.array(errs_np))))
    print(f"sync: {n_clips} clips of 5-20 s ({frames / n_clips:,.0f} frames each, "
          f"{np.mean(np.array(errs) <= 1000 / 120) * 100:.0f} % within a frame, max |numba - "
          f"numpy| offset {same:.1e} ms) and one {len(long_clip['head']):,}-frame take (error "
          f"{errs_long[0]:.2f} ms)")
    line("sync frames/s, typical clips", frames / t_clips, frames / t_clips_np, "f/s",
         "anchor: numpy engine; goal >= 1,000,000")
    line("sync frames/s, 20-minute take", len(long_clip["head"]) / t_long,
         len(long_clip["head"]) / t_long_np, "f/s")
    return {"sync_clips_fps": frames / t_clips, "sync_long_fps": len(long_clip["head"]) / t_long,
            "sync_clips_numpy_fps": frames / t_clips_np,
            "sync_long_numpy_fps": len(long_clip["head"]) / t_long_np}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bvh-frames", type=int, default=100_000)
    ap.add_argument("--c3d-frames", type=int, default=144_000)
    ap.add_argument("--clips", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--json", type=Path, help="also write the numbers here")
    ap.add_argument("--only", choices=("bvh", "c3d", "sync"), help="run one part")
    args = ap.parse_args(argv)
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:
        pass
    results = {}
    with tempfile.TemporaryDirectory(prefix="bench-ingest-") as d:
        tmp = Path(d)
        if args.only in (None, "bvh"):
            results.update(bench_bvh(tmp, args.bvh_frames, args.repeat))
        if args.only in (None, "c3d"):
            results.update(bench_c3d(tmp, args.c3d_frames, args.repeat))
    if args.only in (None, "sync"):
        results.update(bench_sync(args.clips, args.c3d_frames, args.repeat))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
