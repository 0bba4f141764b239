"""`granmri synth`: synthetic trajectory scenes (the paper's idealised test)."""

from __future__ import annotations

from ..units import MM, MM2_PER_S2
from ._args import check_output
from ._args import number as _number
from ._args import seed as parse_seed

__all__ = ["register", "run"]


def register(subparsers) -> None:
    """Add the ``synth`` sub-command."""
    parser = subparsers.add_parser(
        "synth", help="synthetic trajectory scenes (the paper's idealised test)",
        description="Write a synthetic trajectory file. 'idealised': non-interacting spheres in "
        "a box with Gaussian translational (u_x) and angular (omega_y, omega_z) velocities, "
        "constant during encoding, frames every 0.1 ms over 4.5 ms (Clarke et al. 2019, "
        "Section 4.1); simulate it with 'granmri simulate' and compare with the models.")
    parser.add_argument("scene", choices=("idealised",), help="scene kind")
    parser.add_argument("-o", "--output", metavar="SCENE.h5", required=True,
                        help="output trajectory file")
    parser.add_argument("--particles", metavar="N", default="10000",
                        help="spheres per sample (default 10000)")
    parser.add_argument("--variance-mm2", metavar="V", default="0",
                        help="translational velocity variance <u_x^2>, mm^2/s^2 (default 0)")
    parser.add_argument("--omega-var", metavar="W", default="0",
                        help="angular-velocity variance <w_y^2> (and <w_z^2>), rad^2/s^2 "
                        "(default 0)")
    parser.add_argument("--omega-var-z", metavar="W", default=None,
                        help="<w_z^2>, rad^2/s^2, for an anisotropic scene (default: --omega-var)")
    parser.add_argument("--omega-var-x", metavar="W", default="0",
                        help="<w_x^2>, rad^2/s^2 (default 0, as in the paper)")
    parser.add_argument("--correlated", action="store_true",
                        help="omega_z follows omega_y (the paper's failing, correlated case)")
    parser.add_argument("--radius-mm", metavar="R", default="0.3",
                        help="sphere radius, mm (default 0.3)")
    parser.add_argument("--box-mm", metavar="L", default="10",
                        help="edge of the cubic box, mm (default 10)")
    parser.add_argument("--samples", metavar="N", default="1",
                        help="independent samples (default 1)")
    parser.add_argument("--seed", metavar="S", default=None, help="random seed")
    parser.add_argument("--temperature-log-sd", metavar="S", default="0",
                        help="heterogeneous agitation: log-sd of a per-grain temperature tau "
                        "(lognormal, E[tau] = 1) scaling each grain's velocity and angular "
                        "velocity variances (default 0: homogeneous Gaussian scene)")
    parser.set_defaults(func=run)


def run(args) -> int:
    """Generate the scene and write it; returns the exit status."""
    from ..formats.hdf5 import write_trajectories
    from ..simulation.synth import idealised_scene

    out = check_output(args.output, [])
    seed = parse_seed("--seed", args.seed)
    var_z = _number("--omega-var-z", args.omega_var_z)
    traj = idealised_scene(
        n_particles=_number("--particles", args.particles, positive=True, integer=True),
        variance=_number("--variance-mm2", args.variance_mm2) * MM2_PER_S2,
        omega_var=_number("--omega-var", args.omega_var), omega_var_z=var_z,
        omega_var_x=_number("--omega-var-x", args.omega_var_x), correlated=args.correlated,
        radius=_number("--radius-mm", args.radius_mm, positive=True) * MM,
        box_size=_number("--box-mm", args.box_mm, positive=True) * MM,
        n_samples=_number("--samples", args.samples, positive=True, integer=True), rng=seed,
        temperature_log_sd=_number("--temperature-log-sd", args.temperature_log_sd))
    write_trajectories(out, traj)
    print(f"wrote {out} (idealised: {traj.n_sample} x {traj.n_particle} spheres, "
          f"{traj.n_frame} frames)")
    return 0
