"""The CircleError family: typed errors for bad user input and pipeline failures.

User data errors name the file, the place (line, frame, field, marker) and what was expected,
so the CLI can print them as one line and exit 2, and a flow can quarantine one clip with the
reason while the others go on.
"""

from __future__ import annotations

from pathlib import Path


class CircleError(Exception):
    """Base of every error circle raises on purpose."""

    exit_code = 1


class InputError(CircleError):
    """Bad user input: a file that is malformed, inconsistent or unreadable.

    Args:
        path: the offending file (or None when the input is not a file, e.g. a CLI value).
        where: the place inside it: ``"line 12"``, ``"frame 300"``, ``"field goals[3].center"``.
        message: what is wrong, ideally expected vs received.
    """

    exit_code = 2

    def __init__(self, path: str | Path | None, message: str, where: str | None = None):
        self.path = None if path is None else Path(path)
        self.where = where
        self.message = message
        super().__init__(self.one_line())

    def one_line(self) -> str:
        parts = []
        if self.path is not None:
            parts.append(str(self.path))
        if self.where:
            parts.append(self.where)
        head = ": ".join(parts)
        return f"{head}: {self.message}" if head else self.message

    def reason(self) -> dict:
        """A JSON-able quarantine reason (for qa.json and the manifest)."""
        return {
            "error": type(self).__name__,
            "file": None if self.path is None else str(self.path),
            "where": self.where,
            "message": self.message,
        }


class SchemaError(InputError):
    """A JSON file (regions.json, session.json, plan.json, a layout) misses or mistypes a field."""


class SceneError(InputError):
    """A scene mesh cannot be loaded or is unusable (empty, not a mesh)."""


class BVHError(InputError):
    """A BVH file is malformed (truncated, non-numeric, unknown channel)."""


class C3DError(InputError):
    """A C3D file is malformed or inconsistent (no frames, frame count disagreeing with the file)."""


class VRLogError(InputError):
    """A VR headset log is malformed (time going backwards, non-unit quaternions)."""


class ConfigError(InputError):
    """A configuration value is out of range or inconsistent."""


class DependencyError(CircleError):
    """An optional dependency or model file is missing; the message says how to get it."""

    exit_code = 2


class PipelineError(CircleError):
    """An internal stage failed in a way that is not the input's fault."""


class NavigationError(SceneError):
    """A floor point is off the navigable floor, or no collision-free path joins two points."""


class FitError(InputError):
    """Markers cannot be fit: too few layout labels in a C3D, or no frame with enough markers."""
