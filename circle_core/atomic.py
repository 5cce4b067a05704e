"""Atomic file writes and content hashes.

Every file the pipeline writes goes through here: written to a temporary file in the same
folder, flushed, then ``os.replace``d over the target, so a crash never leaves a partial file.
Content hashes (not paths or mtimes) key the rerun-skip logic.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import numpy as np

_UMASK = os.umask(0)
os.umask(_UMASK)


@contextmanager
def atomic_path(target: str | Path, suffix: str = "") -> Iterator[Path]:
    """Yield a temporary path beside ``target``; on success it replaces ``target``.

    For writers that insist on a file name (ezc3d, video encoders). The temporary name keeps the
    target's suffix so format detection by extension still works.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=suffix or target.suffix,
                               dir=target.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    os.chmod(tmp_path, 0o666 & ~_UMASK)  # mkstemp makes 0600; outputs should read like any file
    try:
        yield tmp_path
        os.replace(tmp_path, target)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def write_bytes(target: str | Path, data: bytes) -> Path:
    """Atomically write ``data`` to ``target``."""
    target = Path(target)
    with atomic_path(target) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return target


def write_text(target: str | Path, text: str) -> Path:
    return write_bytes(target, text.encode("utf-8"))


def write_json(target: str | Path, obj: Any, indent: int | None = 1) -> Path:
    """Atomically write ``obj`` as JSON (sorted keys off: field order is part of the format)."""
    return write_text(target, json.dumps(obj, indent=indent, default=_json_default) + "\n")


def write_npz(target: str | Path, compressed: bool = True, **arrays: Any) -> Path:
    """Atomically write arrays to an ``.npz`` (no object arrays, so it loads with allow_pickle=False)."""
    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    return write_bytes(target, buf.getvalue())


def load_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Load an ``.npz`` safely (never unpickles)."""
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def load_json(path: str | Path) -> Any:
    """Read a JSON file; unreadable or invalid JSON raises SchemaError naming the file."""
    from circle_core.errors import SchemaError

    path = Path(path)
    try:
        return json.loads(path.read_text())
    except OSError as e:
        raise SchemaError(path, f"cannot read: {e.strerror or e}", where="file") from None
    except ValueError as e:
        raise SchemaError(path, f"not valid JSON: {e}", where="file") from None


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while True:
            b = f.read(chunk)
            if not b:
                break
            h.update(b)
    return h.hexdigest()


def sha256_json(obj: Any) -> str:
    """Hex SHA-256 of a JSON-able object in canonical form (sorted keys), e.g. a stage config."""
    s = json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)
    return hashlib.sha256(s.encode("utf-8")).hexdigest()
