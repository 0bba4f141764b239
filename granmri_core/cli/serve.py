"""`granmri serve`: the dashboard (Panel), on this machine only by default.

Panel and HoloViews are imported only when the command runs, so the rest of
the CLI (and ``granmri_core``) never loads them.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from pathlib import Path

from .._validate import number
from ..errors import InputError
from ..units import MIB

__all__ = ["register", "run"]

DEFAULT_PORT = 5006
DEFAULT_MAX_UPLOAD_MB = 200.0


def register(subparsers) -> None:
    """Add the ``serve`` parser."""
    parser = subparsers.add_parser(
        "serve", help="the dashboard: load signals, fit them live, overlay DEM profiles",
        description="Serve the granmri dashboard on 127.0.0.1 (this machine only). Without "
        "PATHs it serves the bundled example_experiments folder. Folders are listed in the "
        "file picker (files inside them only: no '..', no links pointing out); files named "
        "directly are also loaded at start.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("paths", nargs="*", metavar="PATH",
                        help="signal/trajectory .h5 files, profile .csv files, or folders")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="TCP port (0: any free)")
    parser.add_argument("--address", default="127.0.0.1",
                        help="interface to bind (anything but 127.0.0.1 exposes your files)")
    parser.add_argument("--show", action="store_true", help="open a browser tab")
    parser.add_argument("--max-upload-mb", type=float, default=DEFAULT_MAX_UPLOAD_MB,
                        help="upload size cap, MB (2^20 bytes)")
    parser.set_defaults(func=run)


def run(args) -> int:
    """Validate the arguments, print the URL and serve until interrupted."""
    number("--port", args.port, integer=True, minimum=0, maximum=65535,
           expected="an integer 0..65535")
    number("--max-upload-mb", args.max_upload_mb, positive=True,
           expected="a positive size in MB")
    for raw in args.paths:
        if not Path(raw).exists():
            raise InputError("PATH", raw, "an existing file or folder to serve")
    from granmri_app.main import serve  # lazy: Panel is heavy, the other commands need none
    from granmri_app.state import EXAMPLE_DIR

    if not args.paths and not EXAMPLE_DIR.is_dir():
        print(f"granmri serve: no example folder at {EXAMPLE_DIR}; "
              "upload files in the page or pass PATHs")
    elif not args.paths:
        print(f"granmri serve: serving the bundled examples in {EXAMPLE_DIR} (read-only; "
              "'granmri examples DIR' writes a copy of your own)", flush=True)
    if args.port:  # with port 0 Panel prints the URL it picked
        print(f"granmri dashboard: http://{args.address}:{args.port}/  (Ctrl+C to stop)",
              flush=True)
    server = serve(args.paths, port=args.port, address=args.address, show=args.show,
                   max_upload_bytes=int(args.max_upload_mb * MIB), start=False)
    if _serve_until_stopped(server) == signal.SIGTERM:
        print("granmri serve: terminated (SIGTERM); server stopped", file=sys.stderr, flush=True)
        return 143
    return 0


def _serve_until_stopped(server) -> int | None:
    """Run the server's IOLoop until SIGINT (Panel's handler) or SIGTERM stops it.

    A handler that *raises* (as the CLI's SIGTERM handler does, for atomic outputs) would raise
    inside whatever Bokeh callback is running, which logs and swallows it, so the server kept
    running. Here SIGTERM only asks the loop to stop, from the loop itself. Returns the signal
    that stopped it (None: SIGINT or the loop stopped otherwise).
    """
    loop = server.io_loop
    stopped_by: list[int] = []

    def on_sigterm(signum, frame):
        stopped_by.append(signum)
        loop.asyncio_loop.call_soon_threadsafe(loop.stop)

    main_thread = threading.current_thread() is threading.main_thread()
    old = signal.signal(signal.SIGTERM, on_sigterm) if main_thread else None
    try:
        server.start()
        loop.start()
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, old)
        server.stop()
    return stopped_by[0] if stopped_by else None
