"""Sync accuracy against the studio's ground truth (issue 4), through process_session's sync path.

    .venv/bin/python benchmarks/bench_sync_accuracy.py [--sessions 2] [--sequences 12] [--seed 0]
                                                       [--json OUT.json] [--keep DIR]

Captures raw sessions with the synthetic studio (``run_studio``: BVH, C3D, VR log on the headset
clock, truth in ``<session>/truth/clips.json``) over several configurations: the default knobs;
start latencies up to 2 s with headset rates of 60, 90 and 120 Hz; and some "static" clips (the
actor barely moves). Every clip then goes through ``circle_core.process.sync_clip``, the code
``process_session`` runs (read BVH / VR log, head bone FK, ``synchronize`` with the log's
``mocap_request_ms`` as prior), and the ``offset_ms`` it wrote to ``meta.json`` is compared with
the truth's ``offset_ms`` (DESIGN.md: the headset time of raw mocap frame 0).

Prints, per configuration and over all: the share of moving clips within one mocap frame
(8.33 ms; issue goal >= 99 % over >= 200 clips), the |error| distribution, how many clips were
flagged low confidence, and the static clips' outcome: flagged with a reason (right) or given a
silent offset (wrong). A clip more than a frame off that is not flagged is a "silent wrong".
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

FRAME_MS = 1000.0 / 120.0


@dataclass(frozen=True)
class Setting:
    """One studio configuration of the sweep (StudioConfig fields)."""

    name: str
    latency_ms: tuple[float, float] = (30.0, 500.0)  # StudioConfig's default
    headset_hz: float = 72.0                         # StudioConfig's default
    static_rate: float = 0.0


# The envelope: default knobs, latencies up to 2 s, headset rates 60..120 Hz, static clips.
SETTINGS = (
    Setting("defaults"),
    Setting("lat0-2000 hz60", (0.0, 2000.0), 60.0),
    Setting("lat0-2000 hz90", (0.0, 2000.0), 90.0),
    Setting("lat0-2000 hz120", (0.0, 2000.0), 120.0),
    Setting("lat1500-2000 hz60 static", (1500.0, 2000.0), 60.0, 0.25),
    Setting("lat1500-2000 hz120 static", (1500.0, 2000.0), 120.0, 0.25),
)


def evaluate_session(session_dir: Path, work_dir: Path) -> list[dict]:
    """Run process_session's calibrate + sync stages on every clip of one raw session.

    Returns:
        one row per clip: clip id, kind, static (truth fault), true and estimated offset (ms),
        error (ms, estimate - truth; NaN if quarantined), low_confidence, reason, latency (ms),
        headset rate (Hz, from the log's samples), mocap frames.
    """
    from circle_core.process import calibrate_session, sync_clip

    truth = json.loads((session_dir / "truth" / "clips.json").read_text())
    out = work_dir / session_dir.name
    out.mkdir(parents=True, exist_ok=True)
    calibration = calibrate_session(session_dir, out)
    rows = []
    for cid, t in truth.items():
        status = sync_clip(session_dir, cid, out, calibration)
        row = {"clip": f"{session_dir.name}/{cid}", "kind": t["kind"],
               "static": "static" in t["faults"], "true_ms": float(t["offset_ms"]),
               "latency_ms": float(t["latency_ms"]), "frames": int(t["frames"]),
               "headset_hz": 1000.0 * (t["headset_samples"] - 1) / max(t["duration_s"] * 1000, 1)}
        if status.status == "quarantined":
            q = json.loads((out / cid / "quarantine.json").read_text())
            row.update(est_ms=float("nan"), err_ms=float("nan"), low_confidence=True,
                       reason=f"quarantined: {q.get('message', q)}")
        else:
            sync = json.loads((out / cid / "meta.json").read_text())["sync"]
            row.update(est_ms=sync["offset_ms"], err_ms=sync["offset_ms"] - row["true_ms"],
                       low_confidence=bool(sync["low_confidence"]), reason=sync["reason"])
        rows.append(row)
    return rows


def capture(raw_dir: Path, scenes_dir: Path, setting: Setting, sessions: int, sequences: int,
            seed: int) -> list[Path]:
    """Studio sessions for one setting (no rendering: the studio writes sensor files only)."""
    from circle_core.studio import StudioConfig, run_studio

    cfg = StudioConfig(sessions=sessions, sequences=sequences, seed=seed,
                       subjects=min(2, sessions), latency_ms=setting.latency_ms,
                       headset_hz=setting.headset_hz, static_rate=setting.static_rate)
    return run_studio(raw_dir, scenes_dir, cfg)


def run_sweep(root: Path, settings=SETTINGS, sessions: int = 2, sequences: int = 12,
              seed: int = 0, progress=print) -> list[dict]:
    """Capture and evaluate every setting under ``root``; rows carry their setting's name.

    Sessions already captured under ``root`` (``--keep`` of an earlier run, same arguments) are
    reused; the sync outputs are always recomputed (a fresh processed folder: sync_clip would
    skip clips whose inputs and config are unchanged, even if the code changed).
    """
    import shutil

    scenes = root / "scenes"
    rows = []
    for i, s in enumerate(settings):
        t0 = time.perf_counter()
        raw = root / f"raw{i}"
        paths = sorted(p.parents[1] for p in raw.glob("s*/truth/clips.json"))
        if len(paths) != sessions:
            paths = capture(raw, scenes, s, sessions, sequences, seed + 101 * i)
        t1 = time.perf_counter()
        got = []
        shutil.rmtree(root / f"processed{i}", ignore_errors=True)
        for p in paths:
            got += evaluate_session(p, root / f"processed{i}")
        for r in got:
            r["setting"] = s.name
        rows += got
        if progress:
            progress(f"  {s.name}: {len(got)} clips (studio {t1 - t0:.0f} s, sync "
                     f"{time.perf_counter() - t1:.0f} s)")
    return rows


def summarize(rows: list[dict]) -> dict:
    """Accuracy figures of a set of rows (see the module docstring)."""
    moving = [r for r in rows if not r["static"]]
    static = [r for r in rows if r["static"]]
    err = np.abs(np.array([r["err_ms"] for r in moving], dtype=np.float64))
    ok = np.nan_to_num(err, nan=np.inf) <= FRAME_MS
    flagged = np.array([r["low_confidence"] for r in moving], dtype=bool)

    def wrong_silent(r) -> bool:
        e = abs(r["err_ms"])
        return not r["low_confidence"] and not (e <= FRAME_MS)

    return {
        "clips": len(rows), "moving": len(moving), "static": len(static),
        "within_frame": float(ok.mean()) if len(moving) else float("nan"),
        "within_frame_n": int(ok.sum()),
        "err_median_ms": float(np.nanmedian(err)) if len(moving) else float("nan"),
        "err_p95_ms": float(np.nanpercentile(err, 95)) if len(moving) else float("nan"),
        "err_p99_ms": float(np.nanpercentile(err, 99)) if len(moving) else float("nan"),
        "err_max_ms": float(np.nanmax(err)) if len(moving) else float("nan"),
        "moving_flagged": int(flagged.sum()),
        "silent_wrong": sum(wrong_silent(r) for r in rows),
        "static_flagged_with_reason": sum(bool(r["low_confidence"] and r["reason"])
                                          for r in static),
        "static_silent": sum(not r["low_confidence"] for r in static),
        "static_silent_wrong": sum(wrong_silent(r) for r in static),
    }


def report(rows: list[dict]) -> dict:
    """Print the per-setting and overall tables; return the overall summary."""
    names = list(dict.fromkeys(r["setting"] for r in rows))
    head = (f"{'setting':28s} {'clips':>5s} {'static':>6s} {'<=1 frame':>10s} {'median':>7s} "
            f"{'p95':>6s} {'p99':>6s} {'max':>7s} {'flagged':>7s} {'silent wrong':>12s}")
    print(head)
    for name in names + ["ALL"]:
        sub = rows if name == "ALL" else [r for r in rows if r["setting"] == name]
        s = summarize(sub)
        print(f"{name:28s} {s['clips']:5d} {s['static']:6d} {s['within_frame'] * 100:9.1f}% "
              f"{s['err_median_ms']:7.2f} {s['err_p95_ms']:6.2f} {s['err_p99_ms']:6.2f} "
              f"{s['err_max_ms']:7.2f} {s['moving_flagged']:7d} {s['silent_wrong']:12d}")
    s = summarize(rows)
    print(f"(errors in ms over moving clips; 1 mocap frame = {FRAME_MS:.2f} ms)")
    print(f"moving clips within one frame: {s['within_frame_n']}/{s['moving']} = "
          f"{s['within_frame'] * 100:.1f} % (goal >= 99 % over >= 200 clips)")
    print(f"static clips: {s['static']}, flagged low-confidence with a reason "
          f"{s['static_flagged_with_reason']}, given a silent offset {s['static_silent']} "
          f"(of which wrong by > 1 frame: {s['static_silent_wrong']})")
    print(f"silent wrong offsets (> 1 frame, not flagged), all clips: {s['silent_wrong']}")
    bad = [r for r in rows if not (abs(r["err_ms"]) <= FRAME_MS) or r["low_confidence"]]
    for r in bad[:30]:
        print(f"  {r['setting']:28s} {r['clip']:24s} static={r['static']!s:5s} err "
              f"{r['err_ms']:9.2f} ms  latency {r['latency_ms']:6.0f} ms  {r['frames']} frames  "
              f"flag={r['low_confidence']}  {r['reason'] or ''}")
    return s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sessions", type=int, default=2, help="studio sessions per setting")
    ap.add_argument("--sequences", type=int, default=12, help="reaching sequences per session")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, help="also write the rows and summary here")
    ap.add_argument("--keep", type=Path, help="capture into this folder and keep it (a later "
                    "run with the same folder and arguments reuses the captured sessions)")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench-sync-acc-") as tmp:
        root = args.keep or Path(tmp)
        rows = run_sweep(root, SETTINGS, args.sessions, args.sequences, args.seed)
    print(f"{len(rows)} clips over {len(SETTINGS)} settings in {time.perf_counter() - t0:.0f} s")
    summary = report(rows)
    if args.json:
        from circle_core.atomic import write_json

        write_json(args.json, {"summary": summary, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
