"""Progress reporting without a UI dependency.

Long-running core functions take an optional ``progress`` callable and call it as
``progress(done, total, label)`` (``done`` items of ``total``; ``label`` says what). The CLI passes a
rich progress bar adapter (flows/console.py); tasks pass a Prefect logger adapter; tests pass
nothing. ``report`` makes the ``None`` case free.
"""

from __future__ import annotations

from typing import Callable, Optional

ProgressFn = Callable[[int, int, str], None]


def report(progress: Optional[ProgressFn], done: int, total: int, label: str = "") -> None:
    """Call ``progress`` if given; never lets a progress failure break the work."""
    if progress is None:
        return
    try:
        progress(done, total, label)
    except Exception:  # a broken progress bar must not lose data
        pass
