"""``granmri compare``: which DEM scene matches the experiment (like-with-like scores)."""

from __future__ import annotations

from pathlib import Path

from ..geometry.roi import ROI_KINDS
from ._args import check_output, number
from ._args import seed as parse_seed

__all__ = ["register", "run", "default_outputs"]


def register(subparsers) -> None:
    """Add the ``compare`` sub-command."""
    p = subparsers.add_parser(
        "compare", help="score DEM scenes against an experiment, like with like",
        description="For each SCENE (a trajectory file, or a folder holding one): simulate it "
        "with EXPERIMENT.h5's acquisition (p values, waveform, voxels, ROI), average it "
        "(MRI-consistent), process experiment and simulation with the same settings and score "
        "the agreement of velocity, apparent variance, excess kurtosis and <omega^2>: chi^2/dof "
        "over the voxels valid on both sides with both sides' errors (the simulation's "
        "ensemble error included) and the voxels beyond 3 sigma. Writes the score table "
        "(COMPARISON.csv + .json sidecar), per-voxel residuals (JSON) and a PNG of profiles "
        "and normalised residuals.")
    p.add_argument("experiment", metavar="EXPERIMENT.h5", help="experiment signal file")
    p.add_argument("scenes", metavar="SCENE", nargs="+",
                   help="trajectory file, or folder holding exactly one")
    p.add_argument("-o", "--output", metavar="COMPARISON.csv", required=True,
                   help="score table, one row per scene, best first")
    p.add_argument("--json", metavar="RESIDUALS.json", default=None,
                   help="per-voxel residuals (default: COMPARISON.residuals.json)")
    p.add_argument("--png", metavar="PLOT.png", default=None,
                   help="profiles and normalised residuals (default: COMPARISON.png)")
    p.add_argument("--roi", choices=ROI_KINDS, default=None,
                   help="ROI kind for an experiment file that records none")
    p.add_argument("--translational", metavar="FILE", default=None,
                   help="independent translational measurement of the experiment (CSV or "
                   "signal file, as 'granmri process --translational'): <omega^2> is then "
                   "ranked too")
    p.add_argument("--no-decompose", action="store_true",
                   help="do not score <omega^2>")
    p.add_argument("--noise", choices=("match", "none"), default="match",
                   help="simulated acquisitions get the experiment's signal-to-noise ratio "
                   "(default) or none")
    p.add_argument("--seed", metavar="S", default=None, help="seed of the simulated noise")
    p.add_argument("--weights", choices=("sphere", "volume"), default="sphere",
                   help="simulation weight of a sphere (as 'granmri simulate --weights')")
    p.add_argument("--p-max", metavar="S_PER_M", default=None,
                   help="fixed fit window |p| <= P for both sides (default automatic)")
    p.add_argument("--chunk-samples", metavar="N", default=None,
                   help="samples per chunk of the simulation and average")
    p.set_defaults(func=run)


def default_outputs(output: str | Path) -> tuple[Path, Path]:
    """COMPARISON.residuals.json and COMPARISON.png beside COMPARISON.csv."""
    out = Path(output)
    stem = out.stem if out.suffix else out.name
    return out.with_name(f"{stem}.residuals.json"), out.with_name(f"{stem}.png")


def run(args) -> int:
    """Compare and write the three outputs; returns the exit status."""
    from ..compare import compare

    inputs = [args.experiment, *args.scenes] + ([args.translational] if args.translational
                                                else [])
    out = check_output(args.output, inputs, sidecar=True)
    json_default, png_default = default_outputs(out)
    json_path = check_output(args.json or json_default, inputs, flag="--json")
    png_path = check_output(args.png or png_default, inputs, flag="--png")
    options = {}
    p_max = number("--p-max", args.p_max, positive=True)
    if p_max is not None:
        options["p_max"] = p_max
    result = compare(args.experiment, args.scenes, roi=args.roi,
                     translational=args.translational, decompose=not args.no_decompose,
                     process_options=options, weights=args.weights, noise=args.noise,
                     rng=parse_seed("--seed", args.seed),
                     chunk_samples=number("--chunk-samples", args.chunk_samples,
                                          positive=True, integer=True))
    result.write(out, json_path, png_path)
    for s in result.scenes:
        parts = ", ".join(f"{q} {sc.chi2_dof:.3g} ({sc.n_outliers} > 3σ)"
                          for q, sc in s.scores.items())
        print(f"{s.rank}. {s.name}: total chi2/dof {s.total_chi2_dof:.4g}; {parts}")
    t = result.timings_s
    print(f"wrote {out} (+ .json), {json_path}, {png_path} in {t['total']:.1f} s (simulate "
          f"{t['simulate']:.1f} s, average {t['average']:.1f} s, process {t['process']:.1f} s)")
    return 0
