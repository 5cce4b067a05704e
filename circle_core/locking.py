"""An advisory lock on the workspace, so two pipeline runs never process the same data at once.

``fcntl.flock`` on ``<workspace>/locks/<name>.lock``: released by the kernel when the holder dies
(even by ``kill -9``), so a crashed run never leaves a stale lock behind. The file records who holds
it, for the message the second run prints.
"""

from __future__ import annotations

import fcntl
import json
import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from circle_core.errors import CircleError


class LockedError(CircleError):
    """Another run holds the lock and the caller chose not to wait."""

    exit_code = 3


@contextmanager
def workspace_lock(workspace: str | Path, name: str = "pipeline", wait_s: float = 0.0,
                   poll_s: float = 0.5) -> Iterator[Path]:
    """Hold ``<workspace>/locks/<name>.lock`` for the block.

    Args:
        wait_s: 0 → fail at once with LockedError if held; > 0 → wait up to that long; inf → forever.
    """
    path = Path(workspace) / "locks" / f"{name}.lock"
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    deadline = time.monotonic() + wait_s
    try:
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() >= deadline:
                    holder = _holder(path)
                    raise LockedError(f"another circle run holds {path} ({holder}); wait for it, or "
                                      f"pass --wait to queue behind it") from None
                time.sleep(poll_s)
        os.ftruncate(fd, 0)
        os.write(fd, json.dumps({"pid": os.getpid(), "since": time.strftime("%Y-%m-%d %H:%M:%S")}).encode())
        yield path
    finally:
        try:
            fcntl.flock(fd, fcntl.LOCK_UN)
        finally:
            os.close(fd)


def _holder(path: Path) -> str:
    try:
        info = json.loads(path.read_text() or "{}")
        return f"pid {info.get('pid')} since {info.get('since')}"
    except (OSError, ValueError):
        return "holder unknown"
