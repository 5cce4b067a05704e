"""Benchmark: simulated capture minutes per wall minute of the synthetic studio on this machine.

Anchor (issue 3): at least 10x real time, so the paper's ten hours of capture (Table 1) take
under an hour. Runs ``run_studio`` on a small session set after a warm-up session (model load,
scene build and imports are one-time costs and reported apart) and prints the ratio.

    .venv/bin/python benchmarks/bench_studio.py [--sessions 2] [--sequences 6] [--seed 0]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

ANCHOR_X_REAL_TIME = 10.0


def _capture_seconds(session: Path) -> float:
    clips = json.loads((session / "truth" / "clips.json").read_text())
    return sum(c["duration_s"] for c in clips.values())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=2)
    ap.add_argument("--sequences", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (CI: 1)")
    args = ap.parse_args()

    import torch

    torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    from circle_core.studio import StudioConfig, run_studio
    from circle_core.studio.session import _body_model

    _body_model("anny")
    with tempfile.TemporaryDirectory(prefix="bench-studio-") as tmp:
        tmp = Path(tmp)
        from circle_core.scenes import build_all_scenes

        build_all_scenes(tmp / "scenes", seed=args.seed)
        # warm-up: one short session (first-call costs: rig, sampling, JIT-free numpy paths)
        run_studio(tmp / "warm", tmp / "scenes", StudioConfig(sessions=1, sequences=1,
                                                                seed=args.seed + 1000))
        setup_s = time.perf_counter() - t0
        cfg = StudioConfig(sessions=args.sessions, sequences=args.sequences, seed=args.seed,
                           subjects=min(2, args.sessions))
        t1 = time.perf_counter()
        paths = run_studio(tmp / "raw", tmp / "scenes", cfg)
        wall_s = time.perf_counter() - t1
        capture_s = sum(_capture_seconds(p) for p in paths)
        n_clips = sum(len(json.loads((p / "truth" / "clips.json").read_text())) for p in paths)
    ratio = capture_s / wall_s
    print(f"studio: {args.sessions} sessions, {n_clips} clips, {capture_s / 60:.2f} capture min "
          f"in {wall_s / 60:.2f} wall min (one-time setup {setup_s:.1f} s)")
    print(f"capture minutes per wall minute: {ratio:.1f} (anchor {ANCHOR_X_REAL_TIME:.0f}x: "
          f"{ratio / ANCHOR_X_REAL_TIME:.2f} of it); ten hours of capture in "
          f"{600.0 / ratio:.0f} wall min")


if __name__ == "__main__":
    main()
