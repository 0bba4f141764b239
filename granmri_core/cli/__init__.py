"""The ``granmri`` command line.

Each sub-command lives in its own module of this package and exposes
``register(subparsers)``, which adds its parser and sets ``func`` to a
callable taking the parsed arguments and returning an exit status.

Errors a user caused (:class:`~granmri_core.errors.GranmriError`) print one
line on stderr and exit with status 2; an I/O failure of the system (disk full,
...) prints one line and exits 1; an interrupt (SIGINT) exits 130 and SIGTERM
143. Outputs are written atomically by the library, so an output is either
complete or absent, and temporary files are removed.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import signal
import sys
import threading
from collections.abc import Iterator

from ..errors import GranmriError, _oneline
from ._args import check_output

__all__ = ["main", "build_parser", "check_output"]

#: Sub-command modules, in the order ``granmri --help`` lists them.
_COMMAND_MODULES = (
    "process",
    "simulate",
    "synth",
    "average",
    "compare",
    "import_dump",
    "import_signal",
    "serve",
    "examples",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="granmri",
        description="MRI velocimetry of granular flows: process PFG signals, simulate MRI "
        "acquisition from DEM trajectories, average DEM data, serve the dashboard.",
    )
    parser.add_argument("--version", action="version", version=_version())
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _COMMAND_MODULES:
        module = importlib.import_module(f"{__name__}.{name}")
        module.register(sub)
    return parser


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"granmri {version('granmri')}"
    except PackageNotFoundError:  # running from a source tree
        return "granmri (source)"



class _Terminated(BaseException):
    """SIGTERM, raised like KeyboardInterrupt so that temporary outputs are cleaned up."""


@contextlib.contextmanager
def _sigterm_raises() -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise _Terminated

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    try:
        with _sigterm_raises():
            return int(args.func(args) or 0)
    except GranmriError as err:
        print(f"granmri {args.command}: error: {_oneline(str(err))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"granmri {args.command}: interrupted; no partial output left",
              file=sys.stderr)
        return 130
    except _Terminated:
        print(f"granmri {args.command}: terminated; no partial output left", file=sys.stderr)
        return 143
    except OSError as err:  # the system failed us (disk full, I/O error): not a traceback
        where = f"{err.filename}: " if err.filename else ""
        print(f"granmri {args.command}: error: {_oneline(where + (err.strerror or str(err)))}",
              file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
