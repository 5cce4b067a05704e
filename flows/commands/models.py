"""``circle models build``: build and cache the body model (the ~3 minute step, once per machine)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from flows.cli_app import WORKSPACE_HELP, models_app


@models_app.command("build")
def models_build(
    name: str = typer.Option("anny", "--name", help="Body model: anny (default) or smplx."),
    workspace: Optional[Path] = typer.Option(None, "--workspace", help=WORKSPACE_HELP),
) -> None:
    """Build the body model into the model cache ($CIRCLE_MODEL_CACHE or <workspace>/models)."""
    import time

    from circle_core.body import build_body_model
    from circle_core.workspace import model_cache_dir
    from flows.console import out as stdout

    t0 = time.perf_counter()
    path = build_body_model(name, cache_dir=model_cache_dir(workspace))
    stdout.print(f"body model '{name}' ready at {path} ({time.perf_counter() - t0:.1f} s)")
