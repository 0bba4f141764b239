"""`granmri import-signal`: a spectrometer export (.npz, .mat, CSV) to a signal file."""

from __future__ import annotations

import argparse
from pathlib import Path

from .._validate import number
from ..formats.hdf5 import SOURCES, write_signal
from ..formats.lab_exports import FORMATS, P_UNITS, POSITION_UNITS, read_signal_export
from ..units import MM, MS
from ._args import check_output

__all__ = ["register", "run"]

_EPILOG = """\
input formats:
  .npz / .mat  arrays 'signal' (complex, n_voxel x n_p) or 'real' + 'imag', 'p' (n_p),
               'position' (n_voxel), optional 's0'; units from --p-units / --position-units
  .csv         long format, one row per voxel and p value, columns
               position_m | position_mm, p_s_per_m | p_s_per_mm, real, imag
               (the column names carry the units; '#' starts a comment line)
The paper labels p in "s mm^-1" but its numbers are s/m (0.34 T/m, 1 ms, 3.5 ms -> 318 s/m):
choose --p-units by the numbers.
"""


def register(subparsers) -> None:
    """Add the ``import-signal`` sub-command."""
    parser = subparsers.add_parser(
        "import-signal", help="lab exports (.npz, .mat, CSV) to a signal file",
        description="Convert a PFG signal exported by spectrometer software into a granmri "
        "signal file (HDF5, SI units, written atomically).",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("input", metavar="INPUT", help="the export (.npz, .mat or .csv)")
    parser.add_argument("-o", "--output", required=True, metavar="SIGNAL.h5",
                        help="signal file to write")
    parser.add_argument("--format", choices=FORMATS, default=None,
                        help="input format (default: from the extension)")
    parser.add_argument("--p-units", choices=tuple(P_UNITS), default=None,
                        help="unit of p in .npz/.mat (default s/m); CSV headers carry it")
    parser.add_argument("--position-units", choices=tuple(POSITION_UNITS), default=None,
                        help="unit of position in .npz/.mat (default m)")
    parser.add_argument("--source", choices=SOURCES, default="experiment",
                        help="where the signal comes from (default experiment)")
    parser.add_argument("--delta-ms", type=float, default=None, metavar="MS",
                        help="gradient pulse duration delta, ms")
    parser.add_argument("--Delta-ms", type=float, default=None, metavar="MS",
                        help="observation time Delta, ms")
    parser.add_argument("--particle-radius-mm", type=float, default=None, metavar="MM",
                        help="particle radius, mm")
    parser.add_argument("--description", default=None, metavar="TEXT",
                        help="free text stored in the file")
    parser.set_defaults(func=run)


def _positive(flag: str, value: float | None) -> float | None:
    return number(flag, value, positive=True, allow_none=True, expected="a finite positive number")


def run(args: argparse.Namespace) -> int:
    """Read ``args.input``, write ``args.output``; return 0."""

    src = Path(args.input)
    out = check_output(args.output, [src])
    attrs: dict[str, object] = {"source": args.source, "producer": "granmri import-signal"}
    for flag, key, value, unit in (("--delta-ms", "delta_s", args.delta_ms, MS),
                                   ("--Delta-ms", "Delta_s", args.Delta_ms, MS),
                                   ("--particle-radius-mm", "particle_radius_m",
                                    args.particle_radius_mm, MM)):
        if _positive(flag, value) is not None:
            attrs[key] = value * unit
    if args.description is not None:
        attrs["description"] = args.description
    signal = read_signal_export(src, fmt=args.format, p_units=args.p_units,
                                position_units=args.position_units, attrs=attrs)
    write_signal(out, signal)
    p_max = float(abs(signal.p).max())
    extra = ""
    if "implied_g_max_T_per_m" in signal.attrs:
        extra = f", implied g_max {signal.attrs['implied_g_max_T_per_m']:.3g} T/m"
    print(f"wrote {out}: {signal.n_voxel} voxel(s) x {signal.n_p} p values, "
          f"|p| <= {p_max:.4g} s/m{extra}")
    return 0
