"""``granmri average``: DEM direct averages per voxel with exact volume fractions."""

from __future__ import annotations

from ..geometry.roi import ROI_KINDS
from ..units import MM
from ._args import check_output
from .simulate import add_scale_arguments, scale_options

__all__ = ["register"]


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "average", help="DEM direct averages with exact volume fractions",
        description="Direct averages of a trajectory file per voxel (Eqs. 15-17, 20-22): mean "
        "velocity, translational and angular-velocity variances, apparent rotational variance, "
        "volume fraction, effective counts and standard errors, weighted by the exact volume "
        "fraction of each sphere in each voxel. Writes a CSV and its settings in CSV.json.")
    p.add_argument("trajectories", metavar="TRAJ.h5")
    p.add_argument("-o", "--output", required=True, metavar="DEM_PROFILE.csv")
    p.add_argument("--roi", choices=ROI_KINDS, default=None,
                   help="region of interest (default: paper for a Couette cell, box for a box)")
    p.add_argument("--voxel-mm", type=float, default=0.127, help="voxel size (default 0.127)")
    p.add_argument("--include-fixed", action="store_true",
                   help="include wall-glued particles in the velocity statistics")
    p.add_argument("--z-center-mm", type=float, default=None,
                   help="paper bar centre along z (default: middle of the particles' z range)")
    p.add_argument("--height-mm", type=float, default=None,
                   help="bed height for annulus voxel volumes (default: from the dump box)")
    p.add_argument("--delta-ms", type=float, default=None,
                   help="encoding lobe duration delta, ms (with --Delta-ms: the acquisition's "
                   "bipolar sequence; default that of 'granmri simulate', 1 ms)")
    p.add_argument("--Delta-ms", type=float, default=None,
                   help="lobe separation Delta, ms (default 3.5); windows are delta + Delta")
    p.add_argument("--omega-model", choices=("mean", "left"), default="mean",
                   help="angular velocity between frames in the spin-resolved columns")
    p.add_argument("--spin-weights", choices=("volume", "sphere"), default="volume",
                   help="grain-slice weight of the spin-resolved columns: volume (every spin, "
                   "default) or fraction of its sphere (simulate --weights sphere)")
    p.add_argument("--finite-only", action="store_true",
                   help="leave out voxels without a finite variance and error (empty, glued-only, "
                   "single-particle), e.g. for 'granmri process --translational'")
    add_scale_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from ..dem.settings import AverageOptions
    from ..scale import ChunkOptions, run_average

    check_output(args.output, [args.trajectories], sidecar=True)
    sequence = None
    if args.delta_ms is not None or args.Delta_ms is not None:
        from ..simulation.sequence import Sequence

        sequence = Sequence.bipolar(delta=1e-3 if args.delta_ms is None else args.delta_ms * MM,
                                    Delta=3.5e-3 if args.Delta_ms is None else args.Delta_ms * MM)
    options = AverageOptions(roi=args.roi, voxel_size=args.voxel_mm * MM,
                             include_fixed=args.include_fixed,
                             z_center=None if args.z_center_mm is None else args.z_center_mm * MM,
                             height=None if args.height_mm is None else args.height_mm * MM,
                             sequence=sequence, omega_model=args.omega_model,
                             spin_weights=args.spin_weights)
    profile = run_average(args.trajectories, options, ChunkOptions(**scale_options(args)))
    path = profile.to_csv(args.output, finite_only=args.finite_only)
    n_ok = int(sum(f == "ok" for f in profile.flag))
    print(f"wrote {path} (+ .json): {profile.n_voxel} voxels ({n_ok} ok), "
          f"{profile.settings['n_sample']} samples, roi {profile.settings['roi']}")
    return 0
