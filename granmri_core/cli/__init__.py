"""The ``granmri`` command line.

Each sub-command lives in its own module of this package and exposes
``register(subparsers)``, which adds its parser and sets ``func`` to a
callable taking the parsed arguments and returning an exit status.

Errors a user caused (:class:`~granmri_core.errors.GranmriError`) print one
line on stderr and exit with status 2; an interrupt exits 130. Outputs are
written atomically by the library, so nothing partial is left behind.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import GranmriError

__all__ = ["main", "build_parser"]

#: Sub-command modules, in the order ``granmri --help`` lists them.
_COMMAND_MODULES = (
    "process",
    "simulate",
    "synth",
    "average",
    "import_dump",
    "import_signal",
    "serve",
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



def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except GranmriError as err:
        print(f"granmri {args.command}: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"granmri {args.command}: interrupted; no output written", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
