"""`granmri simulate`: simulated PFG acquisition from a DEM trajectory file."""

from __future__ import annotations

from pathlib import Path

from .._atomic import atomic_paths
from ..errors import InputError
from ..formats.hdf5 import CASES
from ..geometry.roi import ROI_KINDS
from ..simulation.rotation import OMEGA_MODELS
from ..simulation.simulate import FACE_MODELS, METHODS, TIME_MODELS
from ..units import MM, MS
from ._args import check_output, number
from ._args import seed as parse_seed

__all__ = ["register", "run", "case_paths", "add_scale_arguments", "scale_options"]


def register(subparsers) -> None:
    """Add the ``simulate`` sub-command."""
    parser = subparsers.add_parser(
        "simulate", help="simulated MRI acquisition (PFG signal) from DEM trajectories",
        description="Simulate the 1D-resolved PFG signal an MRI experiment would record from "
        "TRAJ.h5 (granmri trajectory format): exact sphere integrals (default) or the paper's "
        "satellite points. With --case all, writes OUT_translation.h5, OUT_rotation.h5 and "
        "OUT_both.h5 next to -o OUT.h5, as one set (all three or none).")
    parser.add_argument("trajectories", metavar="TRAJ.h5", help="trajectory file")
    parser.add_argument("-o", "--output", metavar="SIGNAL.h5", required=True,
                        help="output signal file (for --case all: the name the three case "
                        "files are derived from)")
    parser.add_argument("--case", choices=(*CASES, "all"),
                        default="both", help="motion simulated (default: both)")
    parser.add_argument("--method", choices=METHODS, default="exact",
                        help="exact sphere integrals (default) or satellite points")
    parser.add_argument("--satellites", metavar="N", default="3500",
                        help="satellite points per sphere (--method satellites; default 3500)")
    parser.add_argument("--voxel-mm", metavar="V", default="0.127",
                        help="voxel size along the profile axis, mm (default 0.127)")
    parser.add_argument("--roi", choices=ROI_KINDS, default=None,
                        help="region of interest (default: paper for a Couette cell, box for "
                        "a box)")
    parser.add_argument("--snr", metavar="X", default=None,
                        help="add complex Gaussian noise, sigma per channel = max(s0)/X")
    parser.add_argument("--seed", metavar="S", default=None,
                        help="random seed (satellites and noise)")
    parser.add_argument("--delta-ms", metavar="MS", default="1.0",
                        help="gradient lobe duration delta, ms (default 1)")
    parser.add_argument("--Delta-ms", metavar="MS", default="3.5",
                        help="start of the second lobe Delta, ms (default 3.5)")
    parser.add_argument("--g-max", metavar="T_PER_M", default="0.34",
                        help="largest gradient amplitude, T/m (default 0.34)")
    parser.add_argument("--steps", metavar="N", default="64",
                        help="number of gradient amplitudes, linspace(-g_max, g_max, N) "
                        "(default 64)")
    parser.add_argument("--omega-model", choices=OMEGA_MODELS, default="mean",
                        help="exact method: omega between frames, mean of the two frames "
                        "(default) or the earlier one")
    parser.add_argument("--time-model", choices=TIME_MODELS, default="continuous",
                        help="exact method: continuous-time integrals (default) or the exact "
                        "limit of the paper's discretisation (the satellites' N -> infinity)")
    parser.add_argument("--weights", choices=("sphere", "volume"), default="sphere",
                        help="exact method: each sphere counts once (default, the paper's "
                        "satellites) or by its volume (every spin, a real MRI)")
    parser.add_argument("--no-samples", action="store_true",
                        help="do not store the per-sample signals (datasets samples and "
                        "s0_samples, for ensemble errors by a jackknife over samples; stored by "
                        "default when the file has 2 or more samples)")
    parser.add_argument("--faces", choices=FACE_MODELS, default="exact",
                        help="exact method, paper ROI: spheres cut by the bar's x/z faces "
                        "integrated exactly (default) or weighted by their volume inside "
                        "(faster, approximate)")
    parser.add_argument("--quad-nodes", metavar="M", default=None,
                        help="exact method: fixed even Gauss-Legendre node count of the "
                        "ball-slab integrals (default: automatic per sphere, error < 1e-10)")
    parser.add_argument("--like", metavar="EXPERIMENT.h5", default=None,
                        help="simulate on this signal file's acquisition: its p values, "
                        "waveform (delta, Delta), voxel positions and size and ROI (replaces "
                        "--delta-ms, --Delta-ms, --g-max, --steps, --voxel-mm; --roi only for "
                        "a file that records none); recorded in the output attrs")
    add_scale_arguments(parser)
    parser.set_defaults(func=run)


def add_scale_arguments(parser) -> None:
    """``--scheduler``, ``--chunk-samples``, ``--chunk-particles`` (simulate and average)."""
    parser.add_argument("--scheduler", metavar="S", default=None,
                        help="run the chunks on Dask: threads, processes, or a distributed "
                        "scheduler address host:port (needs granmri[dask]; default: serially, "
                        "one chunk in memory at a time)")
    parser.add_argument("--scheduler-timeout", metavar="S", default=None,
                        help="seconds to wait for a scheduler address to answer (default "
                        "10)")
    parser.add_argument("--chunk-samples", metavar="N", default=None,
                        help="samples per chunk (default: as many as fit in 64 MB)")
    parser.add_argument("--chunk-particles", metavar="N", default=None,
                        help="particles per chunk (default: all, unless one sample exceeds "
                        "64 MB)")


def scale_options(args) -> dict:
    """Keyword arguments of granmri_core.scale from the flags of add_scale_arguments."""
    from ..scale import DEFAULT_CONNECT_TIMEOUT

    timeout = _number("--scheduler-timeout", args.scheduler_timeout)
    return {"scheduler": args.scheduler,
            "connect_timeout": DEFAULT_CONNECT_TIMEOUT if timeout is None else timeout,
            "chunk_samples": _number("--chunk-samples", args.chunk_samples, integer=True),
            "chunk_particles": _number("--chunk-particles", args.chunk_particles,
                                       integer=True)}


def _number(flag: str, text: str | None, *, integer: bool = False):
    """Every numeric flag of ``simulate`` is positive."""
    return number(flag, text, positive=True, integer=integer)


def case_paths(output: str | Path) -> dict[str, Path]:
    """Output files of ``--case all``: OUT_translation.h5, OUT_rotation.h5, OUT_both.h5."""
    out = Path(output)
    suffix = out.suffix or ".h5"
    return {c: out.with_name(f"{out.stem if out.suffix else out.name}_{c}{suffix}")
            for c in ("translation", "rotation", "both")}


def run(args) -> int:
    """Simulate and write the signal file(s); returns the exit status."""
    from ..formats.hdf5 import trajectory_info, write_signal
    from ..scale import simulate_file
    from ..simulation.sequence import Sequence

    out = check_output(args.output, [args.trajectories])
    targets = case_paths(out) if args.case == "all" else {args.case: out}
    for path in targets.values():
        check_output(path, [args.trajectories])
    n_sat = _number("--satellites", args.satellites, integer=True)
    voxel_mm = _number("--voxel-mm", args.voxel_mm)
    snr = _number("--snr", args.snr)
    seed = parse_seed("--seed", args.seed)
    quad = _number("--quad-nodes", args.quad_nodes, integer=True)
    if quad is not None and quad % 2:
        raise InputError("--quad-nodes", args.quad_nodes, "an even positive integer")
    seq = Sequence.bipolar(delta=_number("--delta-ms", args.delta_ms) * MS,
                           Delta=_number("--Delta-ms", args.Delta_ms) * MS,
                           g_max=_number("--g-max", args.g_max),
                           n_steps=_number("--steps", args.steps, integer=True))
    roi = args.roi
    if args.like is not None:
        from ..simulation.like import acquisition_like_files

        for path in targets.values():
            check_output(path, [args.like])
        seq, roi = acquisition_like_files(args.like, args.trajectories, roi=args.roi)
    store = not args.no_samples and trajectory_info(args.trajectories)["n_sample"] >= 2
    # chunk by chunk from the file (serially or on Dask): it never has to fit in memory
    result = simulate_file(args.trajectories, seq, case=args.case, method=args.method,
                           n_satellites=n_sat, voxel_size=voxel_mm * MM, roi=roi,
                           snr=snr, rng=seed, quad_nodes=quad, omega_model=args.omega_model,
                           time_model=args.time_model, faces=args.faces, weights=args.weights,
                           store_samples=store, **scale_options(args))
    signals = result if args.case == "all" else {args.case: result}
    for sig in signals.values():
        sig.attrs["trajectory_file"] = str(args.trajectories)
        if seed is not None:
            sig.attrs["seed"] = seed
        if args.like is not None:
            from ..simulation.like import like_attrs

            sig.attrs.update(like_attrs(args.like, roi))
    # --case all: the three files are one set, all replaced or none (like CSV + sidecar)
    with atomic_paths(*targets.values()) as temps:
        for case, tmp in zip(targets, temps, strict=True):
            write_signal(tmp, signals[case])
    for case, path in targets.items():
        sig = signals[case]
        print(f"wrote {path} ({case}, {args.method}: {sig.n_voxel} voxels x {sig.n_p} p, "
              f"{sig.attrs['n_particle_samples']} particle-samples in the ROI)")
    return 0
