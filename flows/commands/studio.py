"""``circle studio``: the synthetic capture studio writes raw sessions with ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from flows.cli_app import app


@app.command("studio")
def studio(
    out: Path = typer.Option(..., "--out", help="RAW_DIR: sessions are written to RAW_DIR/<session_id>/."),
    scenes: Optional[Path] = typer.Option(None, "--scenes", help="Scenes folder (built if empty; "
                                                                 "default: RAW_DIR/../scenes)."),
    sessions: int = typer.Option(1, "--sessions", min=1),
    sequences: int = typer.Option(4, "--sequences", min=1, help="Reaching sequences per session."),
    subjects: int = typer.Option(1, "--subjects", min=1, help="Distinct bodies (session i: subject i % K)."),
    seed: int = typer.Option(0, "--seed", help="Same seed, same bytes."),
    latency_ms: tuple[float, float] = typer.Option((30.0, 500.0), "--latency-ms",
                                                   help="Headset/mocap start offset range LO HI (ms)."),
    headset_hz: float = typer.Option(72.0, "--headset-hz", help="Headset rate (irregular, with jitter)."),
    marker_noise_mm: float = typer.Option(0.7, "--marker-noise-mm"),
    gap_rate: float = typer.Option(0.003, "--gap-rate", help="Fraction of marker samples occluded."),
    swap_rate: float = typer.Option(0.0, "--swap-rate", help="P(a clip has a marker label swap)."),
    jump_rate: float = typer.Option(0.0, "--jump-rate", help="P(a clip has a joint-value jump)."),
    static_rate: float = typer.Option(0.0, "--static-rate", help="P(a reaching clip is near static)."),
) -> None:
    """Capture synthetic sessions in the real formats (C3D, BVH, VR logs) plus truth/."""
    from circle_core.studio import StudioConfig, run_studio
    from flows.console import out as stdout, progress_bar

    config = StudioConfig(sessions=sessions, sequences=sequences, subjects=subjects, seed=seed,
                          latency_ms=tuple(latency_ms), headset_hz=headset_hz,
                          marker_noise_mm=marker_noise_mm, gap_rate=gap_rate, swap_rate=swap_rate,
                          jump_rate=jump_rate, static_rate=static_rate)
    with progress_bar("studio") as progress:
        paths = run_studio(out, scenes, config, progress=progress)
    stdout.print(f"wrote {len(paths)} session(s) to {out}: " + ", ".join(p.name for p in paths))
