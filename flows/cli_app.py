"""The typer application objects. Command modules in ``flows/commands`` register on these.

Nothing heavy is imported here: ``circle --help`` must stay fast, so each command imports the
library it needs inside its body.
"""

from __future__ import annotations

import typer

app = typer.Typer(
    name="circle",
    help="circle: contextual human motion capture — capture sessions in, a QA'd dataset and "
         "compared reaching-motion models out.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
scenes_app = typer.Typer(help="Furnished indoor scenes (scene.glb + regions.json).", no_args_is_help=True)
app.add_typer(scenes_app, name="scenes")
models_app = typer.Typer(help="Body models: build the cached model once per machine.", no_args_is_help=True)
app.add_typer(models_app, name="models")

WORKSPACE_HELP = "Workspace folder (default: $CIRCLE_HOME or ./circle-workspace)."
