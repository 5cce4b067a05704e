"""``circle ingest FILE --out OUT.npz``: read one capture file into canonical arrays, for inspection."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from flows.cli_app import app


@app.command("ingest")
def ingest(
    file: Path = typer.Argument(..., help="A .bvh, .c3d or VR log .json file."),
    out: Path = typer.Option(..., "--out", help="The .npz to write (metres, Y up; see DESIGN.md)."),
    units: Optional[str] = typer.Option(None, "--units", help="mm|cm|m (default: session.json, the "
                                                            "file's own, or inferred)"),
    up: Optional[str] = typer.Option(None, "--up", help="y|z (default: session.json or the file's own)"),
) -> None:
    """Ingest one file: BVH -> joint positions, C3D -> labelled markers, VR log -> headset track."""
    from circle_core.io import ingest_file
    from flows.console import out as stdout

    summary = ingest_file(file, out, units=units, up=up)
    stdout.print(", ".join(f"{k}: {v}" for k, v in summary.items()))
