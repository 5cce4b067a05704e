"""Table 1 of the paper, computed from the manifest: frames and minutes by scene and clip type."""

from __future__ import annotations

SCENE_TITLES = {
    "bathroom": "Bathroom", "bedroom": "Bedroom", "clothes_closet": "Clothes closet",
    "dining_room": "Dining room", "kitchen": "Kitchen", "laundry_room": "Laundry room",
    "laundry_closet": "Laundry closet", "living_room": "Living room", "media_room": "Media room",
}


def _frames(n: int) -> str:
    return f"{n / 1000:.1f}k" if n >= 1000 else str(n)


def table1(rows: list[dict]) -> dict:
    """Per scene {T, R, total} frames and minutes, plus totals.

    Args:
        rows: manifest rows with keys scene, kind ("reaching" | "transition"), frames, minutes.
    """
    per: dict[str, dict[str, float]] = {}
    for r in rows:
        d = per.setdefault(r["scene"], {"T_frames": 0, "R_frames": 0, "T_min": 0.0, "R_min": 0.0})
        k = "R" if r["kind"] == "reaching" else "T"
        d[f"{k}_frames"] += int(r["frames"])
        d[f"{k}_min"] += float(r["minutes"])
    total = {k: sum(d[k] for d in per.values()) for k in ("T_frames", "R_frames", "T_min", "R_min")}
    return {"scenes": dict(sorted(per.items())), "total": total}


def stats_markdown(rows: list[dict]) -> str:
    """``stats.md``: the paper's Table 1 layout, computed."""
    t = table1(rows)
    lines = ["# Dataset statistics (paper Table 1)", "",
             f"{len(rows)} clips ({sum(1 for r in rows if r['kind'] == 'reaching')} reaching).", "",
             "| Scene | Frames T | Frames R | Frames total | Minutes T | Minutes R | Minutes total |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for scene, d in t["scenes"].items():
        lines.append(f"| {SCENE_TITLES.get(scene, scene)} | {_frames(d['T_frames'])} | "
                     f"{_frames(d['R_frames'])} | {_frames(d['T_frames'] + d['R_frames'])} | "
                     f"{d['T_min']:.2f} | {d['R_min']:.2f} | {d['T_min'] + d['R_min']:.2f} |")
    tt = t["total"]
    lines.append(f"| **Total** | {_frames(tt['T_frames'])} | {_frames(tt['R_frames'])} | "
                 f"{_frames(tt['T_frames'] + tt['R_frames'])} | {tt['T_min']:.2f} | {tt['R_min']:.2f} | "
                 f"{tt['T_min'] + tt['R_min']:.2f} |")
    lines += ["", f"Exact totals: {tt['T_frames'] + tt['R_frames']} frames, "
                  f"{tt['T_min'] + tt['R_min']:.4f} minutes.", ""]
    return "\n".join(lines)
