"""``granmri import-dump``: LAMMPS/LIGGGHTS text dumps to a trajectory file."""

from __future__ import annotations

import argparse

from ..errors import InputError
from ..formats.hdf5 import GEOMETRY_KINDS, Geometry
from ..units import MM, MS
from ._args import check_output

__all__ = ["register"]

_EPILOG = """\
Windows: a window is the run of frames from its first frame to the first frame at or after
window-ms later. With --every-s, windows start at the first frame at or after t0 + k*every;
without it, at the first frame and at the frame after each completed window; a window that
meets a gap (an interval longer than the window, or off its first interval by > 1.5x) is
restarted, so each burst of frames gives windows of its own. Incomplete windows are dropped
and counted. Time is ITEM: TIME when the dump has it, else ITEM: TIMESTEP x --timestep-s.
Glued wall particles: --fixed-types, else detected by motion (never moving relative to a wall
within a tolerance from the printed precision; --fixed-tol-mm overrides), unless
--no-fixed-detection. The rule used is recorded in the file's attributes.
"""


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "import-dump", help="LAMMPS/LIGGGHTS text dumps to a trajectory file",
        description="Read LAMMPS/LIGGGHTS 'dump custom' text files (gzip accepted; columns id "
        "x y z omegax omegay omegaz radius|diameter, optionally type vx vy vz, any order) and "
        "write a granmri trajectory file of encoding windows.",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("dumps", nargs="+", metavar="DUMP", help="dump files (read in timestep order)")
    p.add_argument("-o", "--output", required=True, metavar="TRAJ.h5")
    p.add_argument("--window-ms", type=float, required=True,
                   help="encoding window delta + Delta in ms (the paper: 4.5)")
    p.add_argument("--every-s", type=float, default=None,
                   help="window spacing in s (default: automatic, windows tile each burst "
                   "of frames)")
    p.add_argument("--geometry", choices=GEOMETRY_KINDS, required=True)
    p.add_argument("--inner-radius-mm", type=float, help="Couette inner cylinder radius")
    p.add_argument("--outer-radius-mm", type=float, help="Couette outer cylinder radius")
    p.add_argument("--box-min-mm", type=float, nargs=3, metavar=("X", "Y", "Z"))
    p.add_argument("--box-max-mm", type=float, nargs=3, metavar=("X", "Y", "Z"))
    p.add_argument("--timestep-s", type=float, default=1e-6,
                   help="DEM time step converting ITEM: TIMESTEP to time (default 1e-6 s)")
    p.add_argument("--fixed-types", type=int, nargs="+", metavar="T",
                   help="atom types of wall-glued particles")
    p.add_argument("--no-fixed-detection", action="store_true",
                   help="do not detect glued particles by motion")
    p.add_argument("--fixed-tol-mm", type=float, default=None,
                   help="motion tolerance of the glued-particle test")
    p.add_argument("--compression", choices=("gzip", "lzf", "none"), default="gzip")
    p.set_defaults(func=run)


def _geometry(args) -> Geometry:
    if args.geometry == "couette":
        if args.inner_radius_mm is None or args.outer_radius_mm is None:
            raise InputError("--inner-radius-mm/--outer-radius-mm",
                             (args.inner_radius_mm, args.outer_radius_mm),
                             "both radii for --geometry couette")
        return Geometry("couette", inner_radius=args.inner_radius_mm * MM,
                        outer_radius=args.outer_radius_mm * MM)
    if args.box_min_mm is None or args.box_max_mm is None:
        raise InputError("--box-min-mm/--box-max-mm", (args.box_min_mm, args.box_max_mm),
                         "both corners for --geometry box")
    return Geometry("box", box_min=tuple(v * MM for v in args.box_min_mm),
                    box_max=tuple(v * MM for v in args.box_max_mm))


def run(args) -> int:
    from ..dem.dump import import_dump
    from ..formats.hdf5 import trajectory_info

    check_output(args.output, args.dumps)
    geometry = _geometry(args)
    tol = None if args.fixed_tol_mm is None else args.fixed_tol_mm * MM
    path = import_dump(args.dumps, args.output, window_s=args.window_ms * MS,
                       every_s=args.every_s, geometry=geometry, timestep_s=args.timestep_s,
                       fixed_types=args.fixed_types, detect_fixed=not args.no_fixed_detection,
                       fixed_tolerance=tol,
                       compression=None if args.compression == "none" else args.compression)
    info = trajectory_info(path)
    attrs = info["attrs"]
    print(f"wrote {path}: {info['n_sample']} window(s) x {info['n_frame']} frames x "
          f"{info['n_particle']} particles; {attrs['n_fixed']} glued ({attrs['fixed_rule']}); "
          f"{attrs['n_frames_dropped']} frame(s) dropped, {attrs['n_frames_skipped']} skipped")
    return 0
