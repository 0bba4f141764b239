"""DEM dump import: MB/s of the LAMMPS text reader against a pure-numpy baseline.

The dump imitates the project's LAMMPS runs (``dump custom ... id type x y z vx vy vz
omegax omegay omegaz radius``, LAMMPS's default ``%g`` floats with a trailing space,
14 400 atoms, 4 windows x 46 frames: ~280 MB; quick: 4000 atoms, 1 window). Measured in one run:

- parse: :func:`granmri_core.dem.dump.read_dump_frames` (pandas C reader per frame block
  from a refilled byte buffer), every frame parsed;
- baseline: the same frames read with ``numpy.loadtxt`` from the open file after skipping
  each header (pure numpy, the obvious alternative);
- import: the whole :func:`granmri_core.dem.dump.import_dump` (parse, sort by id, windows,
  glued-particle detection, HDF5 writing) with gzip, lzf and no compression, once each.

Parse and baseline are timed interleaved, best of 3 (best_times), as the machine is shared.

Instrument import (issue 17): a 256-voxel x 64-step dataset as a ParaVision scan folder (PV 6
``fid``, int32, 1024-byte blocks), a TopSpin folder (``ser``, int32) and an ISMRMRD file, each read
into a PFGSignal (parameters, binary data, FFT along read), against reading the same signal
from ``.npz`` (:func:`granmri_core.formats.lab_exports.read_signal_export`), interleaved best of 7.
The datasets are written by the test suite's writer (``tests/formats/instrument_writer.py``).

Run alone with ``python -m benchmarks.io [--quick]``.
"""

from __future__ import annotations

import argparse
import io as _io
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from granmri_core.dem import dump
from granmri_core.formats.hdf5 import Geometry

from ._common import best_times, fmt, markdown_table, pyplot, save_figure

__all__ = ["run"]

COLUMNS = "id type x y z vx vy vz omegax omegay omegaz radius"
GEOMETRY = Geometry("couette", inner_radius=0.016, outer_radius=0.02365)


def _write_dump(path: Path, n_frame: int, n_atom: int, rng) -> list[int]:
    """A LAMMPS-like dump; frames differ (a drift per frame) so nothing is cached."""
    r = rng.uniform(0.0163, 0.0233, n_atom)
    th = rng.uniform(0, 2 * np.pi, n_atom)
    z = rng.uniform(0, 3e-3, n_atom)
    steps = [100_000 * (k // 46) + 100 * (k % 46) for k in range(n_frame)]
    with open(path, "w") as fh:
        for k, step in enumerate(steps):
            a = th + 1e-4 * k
            data = np.c_[np.arange(1, n_atom + 1), np.ones(n_atom), r * np.cos(a), r * np.sin(a),
                         z, rng.normal(0, 0.01, (n_atom, 3)), rng.normal(0, 30, (n_atom, 3)),
                         np.full(n_atom, 3e-4)]
            buf = _io.StringIO()
            np.savetxt(buf, data, fmt=["%d", "%d"] + ["%g"] * 10, delimiter=" ", newline=" \n")
            fh.write(f"ITEM: TIMESTEP\n{step}\nITEM: NUMBER OF ATOMS\n{n_atom}\n"
                     "ITEM: BOX BOUNDS ff ff pp\n-2.415e-02 2.415e-02\n-2.415e-02 2.415e-02\n"
                     f"0.0e+00 3.0e-03\nITEM: ATOMS {COLUMNS}\n")
            fh.write(buf.getvalue())
    return steps


def _parse(path: Path) -> int:
    n = 0
    for frame in dump.read_dump_frames(path):
        n += frame.data.shape[0]
    return n


def _numpy_baseline(path: Path) -> int:
    n = 0
    with open(path) as fh:
        while True:
            header = [fh.readline() for _ in range(9)]
            if not header[0]:
                return n
            rows = int(header[3])
            data = np.loadtxt(fh, max_rows=rows)
            n += data.shape[0]


def _timed(func, *args, **kw) -> float:
    start = time.perf_counter()
    func(*args, **kw)
    return time.perf_counter() - start


def _instrument_rows(tmp: Path) -> tuple[list[list[str]], float, float]:
    """Import times of a 256 x 64 dataset per instrument format and of the same .npz."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "formats"))
    import instrument_writer as writer

    from granmri_core.formats.lab_exports import read_signal_export
    from granmri_core.formats.mrd import read_mrd
    from granmri_core.formats.paravision import read_paravision
    from granmri_core.formats.topspin import read_topspin
    from granmri_core.signal.models import GAMMA_PROTON
    from granmri_core.signal.models import signal as model_signal

    n_vox, n_step, voxel = 256, 64, 127e-6
    p = np.linspace(-300.0, 300.0, n_step)
    pos = voxel * np.arange(n_vox)
    sig = 1000.0 * model_signal(p[None, :], np.linspace(0, 0.04, n_vox)[:, None], 2e-5)
    np.savez(tmp / "same.npz", signal=sig, p=p, position=pos)
    writer.write_scan(tmp / "pv", sig, pos, grad=writer.dw_grad(p, 1e-3, 3e-3), n_read=n_vox,
                      voxel=voxel, word="int32", loop="NI")
    x_rel = (np.arange(n_vox) - n_vox // 2) * voxel
    writer.write_topspin(tmp / "ts", sig, x_rel, fov=n_vox * voxel, n_read=n_vox,
                         grad_G_per_cm=p / (GAMMA_PROTON * 1e-3 * 3e-3) * 100, p30_us=500.0,
                         d20_s=3e-3)
    writer.write_mrd(tmp / "scan.h5", sig, x_rel, fov=n_vox * voxel, n_read=n_vox,
                     n_recon=n_vox, p=p)
    calls = [lambda: read_signal_export(tmp / "same.npz"),
             lambda: read_paravision(tmp / "pv"),
             lambda: read_topspin(tmp / "ts", fov=n_vox * voxel),
             lambda: read_mrd(tmp / "scan.h5", p_user_float=0)]
    t_npz, t_pv, t_ts, t_mrd = best_times(calls, repeat=7)
    rows = [["baseline: same signal from .npz", fmt(t_npz), "1.0"],
            ["ParaVision scan folder (fid, int32)", fmt(t_pv), fmt(t_pv / t_npz)],
            ["TopSpin folder (ser, int32)", fmt(t_ts), fmt(t_ts / t_npz)],
            ["ISMRMRD file (64 acquisitions)", fmt(t_mrd), fmt(t_mrd / t_npz)]]
    return rows, max(t_pv, t_ts, t_mrd), t_npz


def run(quick: bool = False) -> str:
    """Measure, print the table, write ``results/io.png``; return Markdown."""
    rng = np.random.default_rng(0)
    n_frame, n_atom = (46, 4000) if quick else (184, 14_400)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "couette.dump"
        _write_dump(path, n_frame, n_atom, rng)
        mb = path.stat().st_size / 1e6
        rows = []
        # interleaved best-of-3, so that load elsewhere on the machine hits both alike
        t_parse, t_base = best_times([lambda: _parse(path), lambda: _numpy_baseline(path)],
                                     repeat=3)
        rows.append(["parse (pandas C reader per frame)", fmt(t_parse), fmt(mb / t_parse), ""])
        rows.append(["baseline: numpy.loadtxt per frame", fmt(t_base), fmt(mb / t_base), ""])
        for comp in ("gzip", "lzf", None):
            out = Path(tmp) / f"t_{comp}.h5"
            t = _timed(dump.import_dump, path, out, window_s=4.5e-3, geometry=GEOMETRY,
                       compression=comp, progress=False)
            rows.append([f"import_dump, compression {comp}", fmt(t), fmt(mb / t),
                         f"{out.stat().st_size / 1e6:.0f} MB"])
            out.unlink()
        inst_rows, t_worst, t_npz = _instrument_rows(Path(tmp))
    speedup = t_base / t_parse
    table = markdown_table(["step", "time (s)", "MB/s", "output"], rows, align="lrrr")
    note = (f"Dump: {mb:.0f} MB text, {n_frame} frames x {n_atom} atoms, 12 columns (%g). "
            f"Parsing is {speedup:.1f}x the numpy.loadtxt baseline.")
    inst_table = markdown_table(["import of 256 voxels x 64 steps", "time (s)", "x npz"],
                                inst_rows, align="lrr")
    inst_note = (f"Slowest instrument import {t_worst:.3f} s (target <= 0.5 s: "
                 f"{'met' if t_worst <= 0.5 else 'NOT met'}); .npz baseline {t_npz:.4f} s.")
    print(table, note, inst_table, inst_note, sep="\n")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 3))
    labels = [r[0] for r in rows]
    ax.barh(labels[::-1], [float(r[2]) for r in rows][::-1], color="tab:blue")
    ax.set_xlabel("MB/s of dump text")
    ax.set_title(f"LAMMPS dump import ({mb:.0f} MB)")
    image = save_figure(fig, "io.png")
    return "\n\n".join(["## DEM dump import",
                        "Baseline measured in the same run on the same file.", table, note,
                        f"![io]({image.name})", "## Instrument data import",
                        "Baseline (.npz of the same signal) measured in the same run.",
                        inst_table, inst_note])


if __name__ == "__main__":  # pragma: no cover
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    run(quick=parser.parse_args().quick)
