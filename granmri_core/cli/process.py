"""`granmri process`: velocity and variance profiles from a PFG signal file."""

from __future__ import annotations

from ..errors import InputError
from ..processing.process import MODELS
from ..units import MM
from ._args import check_output
from ._args import number as _number

__all__ = ["register", "run"]


def register(subparsers) -> None:
    """Add the ``process`` sub-command."""
    parser = subparsers.add_parser(
        "process", help="velocity, variance and rotation profiles from a PFG signal file",
        description="Fit every voxel of SIGNAL.h5: mean velocity (slope of the unwrapped "
        "phase), velocity variance with an automatic or fixed fit window, uncertainties, "
        "flags, and optionally the rotational decomposition. Writes PROFILE.csv and the "
        "settings as PROFILE.csv.json.")
    parser.add_argument("signal", metavar="SIGNAL.h5", help="PFG signal file (granmri format)")
    parser.add_argument("-o", "--output", metavar="PROFILE.csv", required=True,
                        help="output CSV (one header row; settings in PROFILE.csv.json)")
    parser.add_argument("--p-max", metavar="S_PER_M", default=None,
                        help="fixed fit window |p| <= p_max in s/m (default: automatic plateau)")
    parser.add_argument("--model", choices=MODELS,
                        default="cumulant",
                        help="attenuation model (default: cumulant - the second cumulant with "
                        "the fourth as a nuisance where the data need it, truncation error "
                        "included, and the excess kurtosis)")
    parser.add_argument("--radius-mm", metavar="R", default=None,
                        help="particle radius in mm (default: the file's particle_radius_m)")
    parser.add_argument("--translational", metavar="FILE", default=None,
                        help="independent translational variance: CSV (position_mm, "
                        "variance_mm2_per_s2[, variance_err_mm2_per_s2]) or a translational "
                        "signal .h5 (S_total/S_trans isolates rotation)")
    parser.add_argument("--fit-on", choices=("real", "magnitude"), default="real",
                        help="fit the phase-corrected real part (default, no Rician bias) "
                        "or |S| (as the paper)")
    parser.add_argument("--homogeneous-translation", action="store_true",
                        help="with --joint: assert that each voxel's translational velocities "
                        "are one homogeneous Gaussian ensemble (idealised scenes); without it "
                        "joint results are flagged 'unseparated'")
    parser.add_argument("--joint", action="store_true",
                        help="rotation model: fit <u^2> and <omega^2> jointly from this signal "
                        "(the p^4 signature; also the default for --model rotation without "
                        "--translational unless the file's case is 'rotation', then <u^2> = 0)")
    parser.add_argument("--truncation-pool", metavar="N", type=int, default=4,
                        help="cumulant model: truncation error from the mean next-order shift "
                        "of the voxels within N positions (default 4; 0: each voxel's own "
                        "shift, more conservative)")
    parser.add_argument("--noise-sigma", metavar="SIGMA", default=None,
                        help="known noise per real/imaginary component, signal units "
                        "(default: estimated from the data)")
    parser.set_defaults(func=run)


def run(args) -> int:
    """Process the signal file and write the profile; returns the exit status."""
    from ..formats.hdf5 import read_signal
    from ..processing.process import process

    inputs = [args.signal] + ([args.translational] if args.translational else [])
    out = check_output(args.output, inputs, sidecar=True)
    if args.joint and args.model != "rotation":
        raise InputError("--joint", True, "--model rotation")
    p_max = _number("--p-max", args.p_max, positive=True)
    radius_mm = _number("--radius-mm", args.radius_mm, positive=True)
    noise = _number("--noise-sigma", args.noise_sigma, positive=False)
    sig = read_signal(args.signal)
    profile = process(
        sig, p_max=p_max, model=args.model,
        radius=None if radius_mm is None else radius_mm * MM,
        translational=args.translational, fit_on=args.fit_on, noise_sigma=noise,
        joint=True if args.joint else None,
        homogeneous_translation=args.homogeneous_translation,
        truncation_pool=args.truncation_pool)
    profile.settings["source"] = str(args.signal)
    profile.to_csv(out)
    n_flag = int(sum(f != "ok" for f in profile.flag))
    print(f"wrote {out} ({profile.n_voxel} voxels, {n_flag} flagged; settings in {out}.json)")
    return 0
