"""process_session over a studio session set: capture-minutes processed per wall-minute, and peak RSS.

Anchor: real time (1x); MoSh++-bound pipelines manage ~0.005x (issue 9). Local Dask on 2 cores,
with and without rendering. Peak RSS is the sum over this process and its children (the Dask
workers), sampled every 0.2 s; the Prefect server is left out of it and reported on its own.
Capture-minutes per CPU-minute of the same tree is printed too: on a shared machine it moves much
less with the load than the wall-time figure (2 free cores would give up to 2x it in real time).

The flows talk to a real local Prefect server started (outside the timed region) in the bench
folder: Prefect's temporary server starts inside the first flow call, which on a loaded 2-core
machine timed out and would have been counted as pipeline time.

    .venv/bin/python benchmarks/bench_pipeline.py --sessions 2 --sequences 12 [--render]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path


def _tree_pids(pid: int, exclude: frozenset[int] = frozenset()):
    """``pid`` and its live descendants (from /proc); ``exclude`` prunes subtrees."""
    todo = [pid]
    while todo:
        p = todo.pop()
        if p in exclude:
            continue
        yield p
        try:
            # children of every thread: LocalCluster spawns its worker processes from a non-main thread
            for tid in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{tid}/children") as f:
                    todo += [int(c) for c in f.read().split()]
        except OSError:
            continue


def _rss_tree_bytes(pid: int, exclude: frozenset[int] = frozenset()) -> int:
    """Resident memory of ``pid`` and all its descendants, bytes."""
    total = 0
    for p in _tree_pids(pid, exclude):
        try:
            with open(f"/proc/{p}/statm") as f:
                total += int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except OSError:
            continue
    return total


def _cpu_tree_seconds(pid: int, exclude: frozenset[int] = frozenset()) -> float:
    """User + system CPU seconds of ``pid`` and its live descendants (from /proc/<pid>/stat)."""
    total, tick = 0.0, os.sysconf("SC_CLK_TCK")
    for p in _tree_pids(pid, exclude):
        try:
            with open(f"/proc/{p}/stat") as f:
                fields = f.read().rsplit(") ", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick  # utime, stime
        except OSError:
            continue
    return total


class PeakRSS:
    """Peak of ``_rss_tree_bytes`` over this process tree while the block runs (sampled)."""

    def __init__(self, interval_s: float = 0.2, exclude: frozenset[int] = frozenset()):
        self.peak, self.interval_s, self._stop = 0, interval_s, threading.Event()
        self.exclude = exclude
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_tree_bytes(os.getpid(), self.exclude))
            time.sleep(self.interval_s)

    def __enter__(self):
        self._t.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()


def capture_minutes(raw_dirs: list[Path]) -> float:
    """Minutes of mocap captured in the raw sessions (BVH frames / rate)."""
    from circle_core.io.bvh import read_bvh

    total = 0.0
    for raw in raw_dirs:
        for bvh in sorted((raw / "mocap").glob("*.bvh")):
            m = read_bvh(bvh)
            total += m.n_frames / m.rate_hz / 60.0
    return total


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sessions", type=int, default=2)
    ap.add_argument("--sequences", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--render", action="store_true", help="also measure with egocentric rendering")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--keep", type=Path, default=None, help="work folder to keep (default: a temp one)")
    a = ap.parse_args()

    root = a.keep or Path(tempfile.mkdtemp(prefix="bench-pipeline-"))
    os.environ.setdefault("PREFECT_HOME", str(root / "prefect"))
    # reuse the machine's body-model cache (configure() below moves CIRCLE_HOME to the bench folder)
    from circle_core.workspace import model_cache_dir

    os.environ.setdefault("CIRCLE_MODEL_CACHE", str(model_cache_dir()))
    from infra import services

    server = None
    if not os.environ.get("PREFECT_API_URL"):
        print("starting a Prefect server for the bench ...", flush=True)
        server = services.start("prefect", root / "ws", port=services.free_port(), wait_s=300)
        os.environ["PREFECT_API_URL"] = server.url
    try:
        _run(a, root, server)
    finally:
        if server is not None:
            services.stop("prefect", root / "ws")
        if a.keep is None:
            shutil.rmtree(root, ignore_errors=True)


def _run(a, root: Path, server) -> None:
    from infra.env import configure

    configure(root / "ws")
    from circle_core.process import ProcessConfig
    from circle_core.studio import StudioConfig, run_studio
    from flows.process_session import process_session

    raws = sorted(p.parent for p in (root / "raw").glob("*/session.json"))
    if len(raws) < a.sessions:
        raws = run_studio(root / "raw", root / "scenes",
                          StudioConfig(sessions=a.sessions, sequences=a.sequences, subjects=min(a.sessions, 2),
                                       seed=a.seed))
    minutes = capture_minutes(raws)
    results = []
    for render in ([False, True] if a.render else [False]):
        ws = root / f"ws-{'render' if render else 'norender'}"
        shutil.rmtree(ws / "processed", ignore_errors=True)
        from infra.dask import dask_client

        exclude = frozenset([server.pid]) if server is not None else frozenset()
        with dask_client(None, n_workers=a.workers) as client, PeakRSS(exclude=exclude) as rss:
            t0, cpu0 = time.perf_counter(), _cpu_tree_seconds(os.getpid(), exclude)
            for raw in raws:
                process_session(str(raw), str(ws), dask_address=client.scheduler.address,
                                config=ProcessConfig(render=render, preview=render))
            wall_min = (time.perf_counter() - t0) / 60.0
            # CPU time of the tree while the workers still live: steadier than wall time under load
            cpu_min = (_cpu_tree_seconds(os.getpid(), exclude) - cpu0) / 60.0
        row = {"render": render, "capture_min": round(minutes, 3), "wall_min": round(wall_min, 3),
               "realtime_x": round(minutes / wall_min, 3), "cpu_min": round(cpu_min, 3),
               "capture_min_per_cpu_min": round(minutes / cpu_min, 3),
               "peak_rss_gb": round(rss.peak / 2**30, 2),
               "sessions": len(raws), "workers": a.workers, "cpus": os.cpu_count(),
               "prefect_server_rss_gb": (round(_rss_tree_bytes(server.pid) / 2**30, 2)
                                         if server is not None else None),
               "load_avg_1m": round(os.getloadavg()[0], 2)}
        results.append(row)
        print(f"render={render}: {minutes:.2f} capture-min in {wall_min:.2f} wall-min -> "
              f"{row['realtime_x']:.2f}x real time (goal >= 1x without rendering; MoSh++ ~0.005x), "
              f"{row['capture_min_per_cpu_min']:.2f} capture-min per CPU-min ({cpu_min:.2f} CPU-min); "
              f"peak RSS {row['peak_rss_gb']:.2f} GB (goal < 8 GB); load {row['load_avg_1m']}", flush=True)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
