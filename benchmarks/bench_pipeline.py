"""process_session over a studio session set: capture-minutes processed per wall-minute, and peak RSS.

Anchor: real time (1x); MoSh++-bound pipelines manage ~0.005x (issue 9). Local Dask on 2 cores,
with and without rendering. Peak RSS is the sum over this process and its children (the Dask
workers), sampled every 0.2 s.

    .venv/bin/python benchmarks/bench_pipeline.py --sessions 2 --sequences 4 [--render]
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


def _rss_tree_bytes(pid: int) -> int:
    """Resident memory of ``pid`` and all its descendants (from /proc)."""
    total, todo = 0, [pid]
    while todo:
        p = todo.pop()
        try:
            with open(f"/proc/{p}/statm") as f:
                total += int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
            with open(f"/proc/{p}/task/{p}/children") as f:
                todo += [int(c) for c in f.read().split()]
        except OSError:
            continue
    return total


class PeakRSS:
    def __init__(self, interval_s: float = 0.2):
        self.peak, self.interval_s, self._stop = 0, interval_s, threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            self.peak = max(self.peak, _rss_tree_bytes(os.getpid()))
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
    from infra.env import configure

    configure(root / "ws")
    from circle_core.process import ProcessConfig
    from circle_core.studio import StudioConfig, run_studio
    from flows.process_session import process_session

    raws = sorted(p.parent for p in (root / "raw").glob("*/session.json"))
    if len(raws) < a.sessions:
        raws = run_studio(root / "raw", root / "scenes", StudioConfig(sessions=a.sessions, sequences=a.sequences,
                                                                        subjects=min(a.sessions, 2), seed=a.seed))
    minutes = capture_minutes(raws)
    results = []
    for render in ([False, True] if a.render else [False]):
        ws = root / f"ws-{'render' if render else 'norender'}"
        shutil.rmtree(ws / "processed", ignore_errors=True)
        from infra.dask import dask_client

        with dask_client(None, n_workers=a.workers) as client, PeakRSS() as rss:
            t0 = time.perf_counter()
            for raw in raws:
                process_session(str(raw), str(ws), dask_address=client.scheduler.address,
                                config=ProcessConfig(render=render, preview=render))
            wall_min = (time.perf_counter() - t0) / 60.0
        row = {"render": render, "capture_min": round(minutes, 3), "wall_min": round(wall_min, 3),
               "realtime_x": round(minutes / wall_min, 3), "peak_rss_gb": round(rss.peak / 2**30, 2),
               "sessions": len(raws), "workers": a.workers, "cpus": os.cpu_count()}
        results.append(row)
        print(f"render={render}: {minutes:.2f} capture-min in {wall_min:.2f} wall-min -> "
              f"{row['realtime_x']:.2f}x real time (goal >= 1x without rendering; MoSh++ ~0.005x); "
              f"peak RSS {row['peak_rss_gb']:.2f} GB (goal < 8 GB)", flush=True)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
