"""Console output for the CLI: a rich progress bar behind circle_core's ``progress(done, total, label)``."""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
    TimeRemainingColumn

console = Console(stderr=True, soft_wrap=True)
out = Console(soft_wrap=True)


@contextmanager
def progress_bar(description: str) -> Iterator:
    """Yield a ``progress(done, total, label)`` callable that drives one rich bar."""
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TextColumn("{task.fields[label]}"), TimeElapsedColumn(), TimeRemainingColumn(),
                  console=console, transient=False) as bar:
        tid = bar.add_task(description, total=None, label="")

        def update(done: int, total: int, label: str = "") -> None:
            bar.update(tid, completed=done, total=total, label=label)

        try:
            yield update
        except BaseException:
            bar.remove_task(tid)  # an error should read as one line, not under a half bar
            raise
