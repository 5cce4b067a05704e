"""``circle process RAW_SESSION_DIR...`` and ``circle fit SESSION_DIR`` (paper 3.3–3.4)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from flows.cli_app import WORKSPACE_HELP, app

DASK_HELP = "Dask scheduler, e.g. tcp://127.0.0.1:8786 (default: $CIRCLE_DASK_ADDRESS, else a local cluster)."


def print_session_table(summaries: list[dict], console, title: str = "processed sessions") -> None:
    """One row per session: clips, pass / inspect / discard, quarantined clips, output folder."""
    from rich.table import Table

    t = Table(title=title)
    for col in ("session", "clips", "pass", "inspect", "discard", "quarantined", "out"):
        t.add_column(col, justify="right" if col in ("clips", "pass", "inspect", "discard") else "left")
    for s in summaries:
        q = s.get("quarantined", [])
        t.add_row(str(s["session_id"]), str(s["clips"]), str(s.get("pass", "")), str(s.get("inspect", "")),
                  str(s.get("discard", "")), ", ".join(q) if q else "-", str(s.get("out_dir", "")))
    console.print(t)


@app.command("process")
def process(
    raw_dirs: list[Path] = typer.Argument(..., help="Raw session folders (each with session.json)."),
    workspace: Optional[Path] = typer.Option(None, "--workspace", help=WORKSPACE_HELP),
    dask_address: Optional[str] = typer.Option(None, "--dask-address", help=DASK_HELP),
    render: bool = typer.Option(False, "--render/--no-render", help="Egocentric RGB-D videos (slow)."),
    fit: bool = typer.Option(True, "--fit/--no-fit", help="Fit the body model (stage I + II)."),
    preview: bool = typer.Option(False, "--preview/--no-preview", help="Third-person preview PNG per clip."),
    wait: bool = typer.Option(False, "--wait", help="Queue behind a running pipeline instead of exiting."),
) -> None:
    """Ingest, calibrate, sync, fit, render and QA raw sessions into <workspace>/processed/."""
    from infra.env import configure

    ws = configure(workspace)
    from circle_core.errors import InputError
    from circle_core.locking import workspace_lock
    from circle_core.process import ProcessConfig
    from flows.console import out as stdout
    from flows.process_session import process_session

    for d in raw_dirs:
        if not (d / "session.json").is_file():
            raise InputError(d / "session.json", "not a raw session folder (session.json missing)")
    config = ProcessConfig(render=render, fit=fit, preview=preview)
    summaries = []
    with workspace_lock(ws, "pipeline", wait_s=float("inf") if wait else 0.0):
        for i, d in enumerate(raw_dirs):
            stdout.print(f"[bold]process[/] {i + 1}/{len(raw_dirs)}: {d}")
            summaries.append(process_session(str(d.resolve()), str(ws), dask_address=dask_address,
                                             config=config))
    print_session_table(summaries, stdout)


@app.command("fit")
def fit_cmd(
    session_dir: Path = typer.Argument(..., help="A processed session (<workspace>/processed/<id>) or its "
                                                 "raw folder (with session.json)."),
    workspace: Optional[Path] = typer.Option(None, "--workspace", help=WORKSPACE_HELP),
) -> None:
    """Run only the fitting stage (stage I subject fit, stage II per clip) on an ingested session."""
    from infra.env import configure

    ws = configure(workspace)
    from circle_core.errors import InputError
    from circle_core.locking import workspace_lock
    from circle_core.process import ProcessConfig, fit_clip_stage, fit_subject_stage, session_out_dir
    from flows.console import out as stdout, progress_bar

    out_dir = session_dir
    if (session_dir / "session.json").is_file():
        from circle_core.io.session import read_session

        out_dir = session_out_dir(ws, read_session(session_dir / "session.json").session_id)
    clips = sorted(p.name for p in out_dir.iterdir() if (p / "stages.json").is_file()) \
        if out_dir.is_dir() else []
    if not clips:
        raise InputError(out_dir, "no synced clips (run `circle process --no-fit` first)")
    config = ProcessConfig()
    with workspace_lock(ws, "pipeline"):
        with stdout.status("stage I: subject fit …"):
            subj = fit_subject_stage(out_dir, clips, config)
        statuses = []
        with progress_bar("stage II") as progress:
            for i, c in enumerate(clips):
                statuses.append(fit_clip_stage(out_dir, c, config))
                progress(i + 1, len(clips), c)
    counts = {k: sum(1 for s in statuses if s.status == k) for k in ("done", "skipped", "quarantined", "blocked")}
    quarantined = [s.clip_id for s in statuses if s.status == "quarantined"]
    stdout.print(f"subject fit: {subj['status']}; clips: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    if quarantined:
        stdout.print("[yellow]quarantined: " + ", ".join(quarantined))
