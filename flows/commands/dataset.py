"""``circle dataset build`` and ``circle dataset import DIR`` (paper 3.5)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from flows.cli_app import WORKSPACE_HELP, app

dataset_app = typer.Typer(help="The dataset in the CIRCLE release layout (manifest, Table 1, splits).",
                          no_args_is_help=True)
app.add_typer(dataset_app, name="dataset")


def print_dataset_summary(summary: dict, console) -> None:
    v = summary["verdicts"]
    console.print(f"dataset {summary['dataset_dir']}: {summary['rows']} clips in the manifest, "
                  f"{summary['in_dataset']} in the dataset ({summary['minutes']:.2f} min); "
                  f"pass {v['pass']}, inspect {v['inspect']}, discard {v['discard']}")
    if "added" in summary:
        console.print(f"added {len(summary['added'])}, updated {len(summary['updated'])}, "
                      f"unchanged {summary['unchanged']}, removed {len(summary['removed'])}")
    console.print(f"Table 1: {Path(summary['dataset_dir']) / 'stats.md'}")


@dataset_app.command("build")
def build(
    workspace: Optional[Path] = typer.Option(None, "--workspace", help=WORKSPACE_HELP),
    wait: bool = typer.Option(False, "--wait", help="Queue behind a running pipeline instead of exiting."),
) -> None:
    """Assemble <workspace>/processed into <workspace>/dataset (idempotent)."""
    from infra.env import configure

    ws = configure(workspace)
    from circle_core.locking import workspace_lock
    from flows.build_dataset import build_dataset
    from flows.console import out as stdout

    with workspace_lock(ws, "pipeline", wait_s=float("inf") if wait else 0.0):
        summary = build_dataset(str(ws))
    print_dataset_summary(summary, stdout)


@dataset_app.command("import")
def import_cmd(
    src: Path = typer.Argument(..., help="A folder in the CIRCLE release layout (<seq>/<seq>.bvh, .npz, "
                                         "vr_data.json)."),
    workspace: Optional[Path] = typer.Option(None, "--workspace", help=WORKSPACE_HELP),
) -> None:
    """Import a published CIRCLE release into <workspace>/dataset, ready for training."""
    from infra.env import configure

    ws = configure(workspace)
    from circle_core.locking import workspace_lock
    from flows.build_dataset import build_dataset
    from flows.console import out as stdout

    with workspace_lock(ws, "pipeline"):
        summary = build_dataset(str(ws), import_dir=str(src.resolve()))
    print_dataset_summary(summary, stdout)
