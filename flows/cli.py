"""Entry point of the ``circle`` command.

Exit codes (DESIGN.md): 0 success, 2 bad input (one line naming the file), 1 internal failure.
"""

from __future__ import annotations

import sys

import typer

from flows.cli_app import app
from flows.commands import prepare as _prepare  # noqa: F401  (registers commands)
from flows.commands import models as _models  # noqa: F401
from flows.commands import demo as _demo  # noqa: F401
from flows.commands import services as _services  # noqa: F401
from flows.commands import ingest as _ingest  # noqa: F401
from flows.commands import studio as _studio  # noqa: F401
from flows.commands import process as _process  # noqa: F401
from flows.commands import dataset as _dataset  # noqa: F401
from flows.commands import nightly as _nightly  # noqa: F401
from flows.commands import train as _train  # noqa: F401


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; map CircleError to a one-line message and its exit code."""
    from circle_core.errors import CircleError

    # typer vendors click; take its exception classes from typer's public ones
    click_exception = next(c for c in typer.BadParameter.__mro__ if c.__name__ == "ClickException")
    try:
        rv = app(args=argv, prog_name="circle", standalone_mode=False)
    except typer.Exit as e:
        return e.exit_code
    except click_exception as e:
        e.show()
        return e.exit_code
    except typer.Abort:
        print("Aborted.", file=sys.stderr)
        return 1
    except CircleError as e:
        print(f"circle: error: {e}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        return 130
    return rv if isinstance(rv, int) else 0


if __name__ == "__main__":
    sys.exit(main())
