"""`granmri import-signal`: a lab export or instrument data set to a signal file."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from .._validate import number as _check
from ..errors import InputError
from ..formats.hdf5 import SOURCES, write_signal
from ..formats.lab_exports import ALL_FORMATS, P_UNITS, POSITION_UNITS, read_lab_signal
from ..units import MM
from ._args import check_output, number

__all__ = ["register", "run"]

_EPILOG = """\
input formats (auto-detected; --format forces one):
  .npz / .mat  arrays 'signal' (complex, n_voxel x n_p) or 'real' + 'imag', 'p' (n_p),
               'position' (n_voxel), optional 's0'; units from --p-units / --position-units
  .csv         long format, one row per voxel and p value, columns
               position_m | position_mm, p_s_per_m | p_s_per_mm, real, imag
               (the column names carry the units; '#' starts a comment line)
  paravision   a Bruker ParaVision scan folder (acqp, method, fid or rawdata.job0):
               FLOWMAP Fourier-flow, diffusion methods (PVM_DwGradAmp), or a custom method
               with --grad-param NAME --grad-units UNIT (+ --delta-param/--Delta-param or
               --delta-ms/--Delta-ms); --q-loop when the gradient loop is ambiguous
  topspin      a Bruker TopSpin folder (acqus, acqu2s, ser, difflist in G/cm):
               delta = 2 P30, Delta = D20 unless given; needs --fov-mm or
               --read-gradient-mT-per-m (TopSpin records no field of view)
  mrd          an ISMRMRD .h5 file: step index in --mrd-counter (default repetition),
               p from --mrd-p-user-float K or --p-list FILE (units --p-units)
p = gamma g delta Delta with the signed gradient of the list, S ~ exp(+i p v);
--flip-velocity negates p for the opposite polarity convention. Instrument formats need
pip install "granmri[instruments]".
The paper labels p in "s mm^-1" but its numbers are s/m (0.34 T/m, 1 ms, 3.5 ms -> 318 s/m):
choose --p-units by the numbers.
"""


def register(subparsers) -> None:
    """Add the ``import-signal`` sub-command."""
    parser = subparsers.add_parser(
        "import-signal", help="lab exports and instrument data to a signal file",
        description="Convert a PFG signal (a spectrometer export, a Bruker ParaVision scan "
        "folder, a Bruker TopSpin folder or an ISMRMRD file) into a granmri signal file "
        "(HDF5, SI units, written atomically).",
        epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("input", metavar="INPUT",
                        help="export (.npz, .mat, .csv), scan folder or ISMRMRD .h5")
    parser.add_argument("-o", "--output", required=True, metavar="SIGNAL.h5",
                        help="signal file to write")
    parser.add_argument("--format", choices=ALL_FORMATS, default=None,
                        help="input format (default: detected)")
    parser.add_argument("--p-units", choices=tuple(P_UNITS), default=None,
                        help="unit of p in .npz/.mat and --p-list (default s/m)")
    parser.add_argument("--position-units", choices=tuple(POSITION_UNITS), default=None,
                        help="unit of position in .npz/.mat (default m)")
    parser.add_argument("--source", choices=SOURCES, default="experiment",
                        help="where the signal comes from (default experiment)")
    parser.add_argument("--delta-ms", type=float, default=None, metavar="MS",
                        help="gradient pulse duration delta, ms (overrides the file's)")
    parser.add_argument("--Delta-ms", type=float, default=None, metavar="MS",
                        help="observation time Delta, ms (overrides the file's)")
    parser.add_argument("--particle-radius-mm", type=float, default=None, metavar="MM",
                        help="particle radius, mm")
    parser.add_argument("--description", default=None, metavar="TEXT",
                        help="free text stored in the file")
    parser.add_argument("--flip-velocity", action="store_true",
                        help="instrument formats: negate p (opposite gradient polarity)")
    pv = parser.add_argument_group("ParaVision")
    pv.add_argument("--grad-param", metavar="NAME", default=None,
                    help="parameter holding the gradient list of a custom method")
    pv.add_argument("--grad-units", metavar="UNIT", default=None,
                    help="unit of --grad-param / --grad-file: T/m, mT/m, G/cm, %%, fraction "
                    "(of g_max) or s/m (the list is p)")
    pv.add_argument("--gmax-mT-per-m", metavar="G", default=None,
                    help="maximum gradient, mT/m (default from PVM_GradCalConst)")
    pv.add_argument("--delta-param", metavar="NAME", default=None,
                    help="parameter holding delta (ms)")
    pv.add_argument("--Delta-param", metavar="NAME", default=None,
                    help="parameter holding Delta (ms)")
    pv.add_argument("--q-loop", choices=("dim1", "NI", "NR"), default=None,
                    help="loop over gradient steps: ACQ_size[1], NI or NR (default: inferred)")
    ts = parser.add_argument_group("TopSpin")
    ts.add_argument("--fov-mm", metavar="MM", default=None, help="field of view, mm")
    ts.add_argument("--read-gradient-mT-per-m", metavar="G", default=None,
                    help="read gradient, mT/m (FOV = 2 pi SW_h / (gamma G))")
    ts.add_argument("--read-offset-mm", metavar="MM", default=None,
                    help="position of the FOV centre, mm (default 0)")
    ts.add_argument("--grad-file", metavar="FILE", default=None,
                    help="gradient list instead of difflist (units --grad-units, default G/cm)")
    mrd = parser.add_argument_group("ISMRMRD")
    mrd.add_argument("--mrd-counter", metavar="NAME", default=None,
                     help="encoding counter holding the step index (default repetition)")
    mrd.add_argument("--mrd-p-user-float", metavar="K", default=None,
                     help="index of the user float holding p (s/m)")
    mrd.add_argument("--p-list", metavar="FILE", default=None,
                     help="p per step, one per line (units --p-units)")
    parser.set_defaults(func=run)


def _positive(flag: str, value: float | None) -> float | None:
    return _check(flag, value, positive=True, allow_none=True, expected="a finite positive number")


def _signed(flag: str, text: str | None) -> float | None:
    if text is None:
        return None
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not math.isfinite(value):
        raise InputError(flag, text, "a finite number")
    return value


def _instrument_options(args: argparse.Namespace) -> dict:
    """Reader keyword arguments from the flags (None for flags not given)."""
    def ms(flag, value):
        return None if _positive(flag, value) is None else value * 1e-3

    opts: dict[str, object] = {
        "delta": ms("--delta-ms", args.delta_ms), "Delta": ms("--Delta-ms", args.Delta_ms),
        "flip_velocity": args.flip_velocity, "grad_param": args.grad_param,
        "grad_units": args.grad_units, "delta_param": args.delta_param,
        "Delta_param": args.Delta_param, "q_loop": args.q_loop, "grad_file": args.grad_file,
        "counter": args.mrd_counter,
        "p_user_float": number("--mrd-p-user-float", args.mrd_p_user_float, integer=True),
    }
    gmax = number("--gmax-mT-per-m", args.gmax_mT_per_m, positive=True)
    opts["g_max"] = None if gmax is None else gmax * 1e-3
    fov = number("--fov-mm", args.fov_mm, positive=True)
    opts["fov"] = None if fov is None else fov * 1e-3
    grad = number("--read-gradient-mT-per-m", args.read_gradient_mT_per_m, positive=True)
    opts["read_gradient"] = None if grad is None else grad * 1e-3
    offset = _signed("--read-offset-mm", args.read_offset_mm)
    opts["offset"] = None if offset is None else offset * 1e-3
    if args.p_list is not None:
        from ..formats._instrument import read_number_list

        factor = P_UNITS[args.p_units or "s/m"]
        path = Path(args.p_list)
        if not path.is_file():
            raise InputError("--p-list", args.p_list, "an existing text file of p values")
        opts["p_list"] = read_number_list(path, path.name, str(path)) * factor
    return opts


def run(args: argparse.Namespace) -> int:
    """Read ``args.input``, write ``args.output``; return 0."""

    src = Path(args.input)
    inputs = [src] if src.is_file() else [p for p in src.glob("*") if p.is_file()]
    out = check_output(args.output, inputs)
    attrs: dict[str, object] = {"source": args.source, "producer": "granmri import-signal"}
    if _positive("--particle-radius-mm", args.particle_radius_mm) is not None:
        attrs["particle_radius_m"] = args.particle_radius_mm * MM
    if args.description is not None:
        attrs["description"] = args.description
    opts = _instrument_options(args)
    fmt = args.format
    if fmt is None:
        from ..formats.lab_exports import detect_format

        fmt = detect_format(src)
    if fmt in ("npz", "mat", "csv"):
        for key, name in (("delta", "delta_s"), ("Delta", "Delta_s")):
            value = opts.pop(key)
            if value is not None:
                attrs[name] = value
        opts.update(p_units=args.p_units, position_units=args.position_units)
    elif args.position_units is not None:
        raise InputError("--position-units", args.position_units, "an option of .npz/.mat "
                         f"(the {fmt} reader gives positions in m)")
    elif args.p_units is not None and args.p_list is None:
        raise InputError("--p-units", args.p_units, f"an option of .npz/.mat/--p-list "
                         f"(not read by {fmt})")
    if fmt == "topspin" and opts.get("grad_units") is None:
        opts.pop("grad_units")
    if fmt == "topspin" and opts.get("offset") is None:
        opts.pop("offset")
    if fmt == "mrd" and opts.get("counter") is None:
        opts.pop("counter")
    signal = read_lab_signal(src, fmt=fmt, attrs=attrs, **opts)
    write_signal(out, signal)
    p_max = float(abs(signal.p).max())
    extra = ""
    if "implied_g_max_T_per_m" in signal.attrs:
        extra = f", implied g_max {signal.attrs['implied_g_max_T_per_m']:.3g} T/m"
    print(f"wrote {out}: {signal.n_voxel} voxel(s) x {signal.n_p} p values, "
          f"|p| <= {p_max:.4g} s/m{extra}")
    return 0
