#!/usr/bin/env python3
"""Run the bundled LAMMPS Couette scenes and record their provenance.

Each scene runs ``dem/couette_scene.in`` (a periodic slice of the paper's Couette cell, sheared
under a controlled vertical stress) and leaves in ``OUT/<scene>/``:

* ``window_NNN.dump.gz`` -- one LAMMPS ``dump custom`` file per encoding window (46 frames,
  100 us apart, columns ``id type x y z vx vy vz omegax omegay omegaz radius``, SI units);
* ``stress.txt``         -- cell stresses, box height and solid fraction every 100 us of shear;
* ``log.lammps``, ``stdout.txt``;
* ``provenance.json``    -- engine and version, every parameter, command line, runtime,
  timestamps, and the mean pressure / solid fraction of every window.

This is a developer tool: it needs the ``lammps`` wheel (``pip install "lammps[mpi]"`` in a
separate venv, see dem/README.md), takes minutes per scene on two cores, is never run in CI and
must not be imported by tests.

    python example_experiments/make_dem_scenes.py --scene d060_U41_mu05 --out /work/dem_runs --np 2
"""
from __future__ import annotations

import argparse
import datetime as _dt
import gzip
import hashlib
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
INPUT = HERE / "dem" / "couette_scene.in"

# Friction-dependent packing parameters: phin only sets the number of free spheres (so that the
# pressure-controlled slice ends close to its nominal height), phidef is the fast-compression
# target (below jamming for that friction).
_FRICTION = {0.5: {"phin": 0.58, "phidef": 0.50}, 0.1: {"phin": 0.61, "phidef": 0.52}}

# Diameter-dependent slice and window settings (compute budget: 2 shared cores).
#  d = 0.60 mm: 6 rings of glued spheres at the paper spacing d/sqrt(2) -> slice 4.24 d
#               (~12 k atoms), windows every 30 ms.
#  d = 0.44 mm: 4 rings 0.8 d apart -> slice 3.2 d (~17 k atoms), windows every 20 ms,
#               0.15 s spin-up, 30 ms damped settling.
_DIAMETER = {
    0.60e-3: {"ncell": 3, "hring": 0.70710678, "wevery": 0.03, "tspin": 0.2},
    0.44e-3: {"ncell": 2, "hring": 0.8, "wevery": 0.02, "tspin": 0.15, "tsettle": 0.03},
}

SCENES = {}
for _d in (0.44e-3, 0.60e-3):
    for _u in (0.017, 0.041):
        for _mu in (0.1, 0.5):
            _name = f"d{round(_d * 1e5):03d}_U{round(_u * 1e3)}_mu{int(round(_mu * 10)):02d}"
            SCENES[_name] = {"d": _d, "vwall": _u, "mu": _mu, **_FRICTION[_mu], **_DIAMETER[_d]}
# Rolling-friction grid (the paper's Fig. 13: mu_R = 0 / 0.05 / 0.5) on the d060 scene; mu_R = 0 is
# d060_U41_mu05 itself. Suffix _murNNN = mu_R x 100.
ROLLING = {"kroll": 100.0, "groll": 1e-3}
for _base in ("d060_U41_mu05",):
    for _mur in (0.05, 0.5):
        SCENES[f"{_base}_mur{round(_mur * 100):03d}"] = {**SCENES[_base], "mur": _mur, **ROLLING}
REQUIRED = ("d060_U41_mu05", "d044_U17_mu01")
ROLLING_GRID = ("d060_U41_mu05_mur005", "d060_U41_mu05_mur050")

# Parameters common to all scenes (names are the LAMMPS -var names of couette_scene.in).
COMMON = {
    "pd": 0.05, "rho": 1000, "Ri": 0.016, "Ro": 0.02365, "phiins": 0.22,
    "E": 1e7, "nu": 0.33, "e": 0.9, "dt": 2e-6, "Ptarget": 400, "rate0p": 10.0, "rate0s": 1.0,
    "taup": 1e-3, "tcomp": 0.03, "tsettle": 0.04, "twall": 0.004, "tramp": 0.002,
    "nwin": 10, "wlen": 4.5e-3, "dout": 1e-4, "seed": 8121, "thevery": 0.002,
}

PARAM_DOC = {
    "d": "mean particle diameter (m)", "pd": "uniform polydispersity, diameters in d*[1-pd,1+pd]",
    "rho": "particle density (kg/m3)", "Ri": "inner cylinder radius (m)",
    "Ro": "outer cylinder radius (m)", "ncell": "slice holds 2*ncell rings of glued spheres",
    "hring": "ring spacing in d; slice height Lz = 2*ncell*hring*d (before barostat changes)",
    "phin": "nominal solid fraction setting the number of free spheres",
    "phiins": "solid fraction at random insertion", "phidef": "fast-compression target fraction",
    "vwall": "inner wall surface speed at r=Ri (m/s), counter-clockwise seen from +z",
    "mu": "sliding friction coefficient", "E": "Young's modulus (Pa)", "nu": "Poisson ratio",
    "e": "normal restitution coefficient", "dt": "time step (s)",
    "Ptarget": "target vertical stress sigma_zz over the annulus (Pa)",
    "rate0p": "barostat z strain rate at zero stress, settling (1/s)",
    "rate0s": "barostat z strain rate at zero stress, shear (1/s)", "taup": "barostat Pdamp (s)",
    "tcomp": "max compression time (s)", "tsettle": "damped settling time (s)",
    "twall": "relaxation after adding wall layers (s)", "tramp": "wall speed ramp (s)",
    "tspin": "shear time before the first window (s)", "nwin": "number of encoding windows",
    "wevery": "window repeat interval (s)", "wlen": "window length (s)",
    "dout": "frame interval inside a window (s)", "seed": "random seed",
    "thevery": "thermo output interval (s)",
    "mur": "rolling friction coefficient mu_R (pair granular 'rolling sds'); absent = 0",
    "kroll": "rolling spring stiffness k_R (N/m), ~ the Mindlin k_t of a 400 Pa contact",
    "groll": "rolling damping gamma_R (N s/m)",
}


def _venv_default() -> Path:
    return Path(os.environ.get("DEM_VENV", "/work/dem_venv"))


def scene_vars(name: str, overrides: dict) -> dict:
    v = dict(COMMON)
    v.update(SCENES[name])
    v.update({k: val for k, val in overrides.items() if val is not None})
    return v


def build_command(args, name: str, params: dict, outdir: Path) -> list[str]:
    venv = Path(args.venv)
    cmd = [str(venv / "bin" / "mpiexec"), "-np", str(args.np), str(venv / "bin" / "lmp"),
           "-in", str(INPUT), "-log", str(outdir / "log.lammps"), "-nocite"]
    for k, val in params.items():
        cmd += ["-var", k, repr(val) if isinstance(val, float) else str(val)]
    cmd += ["-var", "outdir", str(outdir)]
    return cmd


def _lammps_version(log_text: str) -> str:
    m = re.search(r"LAMMPS \(([^)]*)\)", log_text)
    return m.group(1) if m else "unknown"


def _read_stress(path: Path):
    rows = []
    with open(path) as fh:
        for line in fh:
            if line.startswith("#") or not line.strip():
                continue
            rows.append([float(x) for x in line.split()])
    cols = ["step", "t_shear", "lz", "sxx", "syy", "szz", "p", "phi_free"]
    return cols, rows


def _mean(xs):
    return sum(xs) / len(xs) if xs else float("nan")


def _sd(xs):
    if len(xs) < 2:
        return float("nan")
    m = _mean(xs)
    return (sum((x - m) ** 2 for x in xs) / (len(xs) - 1)) ** 0.5


def _count_frames(path: Path) -> int:
    n = 0
    with gzip.open(path, "rt") as fh:
        for line in fh:
            if line.startswith("ITEM: TIMESTEP"):
                n += 1
    return n


def summarise(outdir: Path, params: dict) -> dict:
    log = (outdir / "log.lammps").read_text(errors="replace")
    info = {"lammps_version": _lammps_version(log)}
    m = re.search(r"WALLS added: inner (\d+) outer (\d+) free (\d+)", log)
    if m:
        info["atoms"] = {"inner_wall_type2": int(m.group(1)), "outer_wall_type3": int(m.group(2)),
                         "free_type1": int(m.group(3)),
                         "total": int(m.group(1)) + int(m.group(2)) + int(m.group(3))}
    m = re.search(r"Only inserted (\d+) particles out of (\d+)", log)
    if m:
        info["insertion"] = {"inserted": int(m.group(1)), "requested": int(m.group(2))}
    starts = [(int(a), int(b), float(c)) for a, b, c in
              re.findall(r"WINDOW (\d+) START step (\d+) t_shear ([0-9.eE+-]+)", log)]
    ends = {int(a): int(b) for a, b in re.findall(r"WINDOW (\d+) END step (\d+)", log)}
    cols, rows = _read_stress(outdir / "stress.txt")
    dt = float(params["dt"])
    windows = []
    for k, s0, t0 in starts:
        s1 = ends.get(k)
        if s1 is None:
            continue
        sel = [r for r in rows if s0 <= r[0] <= s1]
        f = outdir / f"window_{k:03d}.dump.gz"
        w = {"index": k, "file": f.name, "start_step": s0, "end_step": s1,
             "t_shear_start_s": round(t0, 6), "duration_s": round((s1 - s0) * dt, 6),
             "frames": _count_frames(f) if f.exists() else 0,
             "bytes": f.stat().st_size if f.exists() else 0}
        for name, j in (("sigma_zz_Pa", 5), ("pressure_Pa", 6), ("sigma_xx_Pa", 3),
                        ("sigma_yy_Pa", 4), ("phi_free", 7), ("lz_m", 2)):
            xs = [r[j] for r in sel]
            w[name] = _mean(xs)
            w[name + "_sd"] = _sd(xs)
        windows.append(w)
    info["windows"] = windows
    # spin-up history in 10 ms bins (shows the approach to the steady state)
    hist, b = [], 0.01
    if rows:
        tmax = max(r[1] for r in rows)
        t = 0.0
        while t < tmax:
            sel = [r for r in rows if t <= r[1] < t + b]
            if sel:
                hist.append({"t_shear_s": round(t, 4), "sigma_zz_Pa": _mean([r[5] for r in sel]),
                             "pressure_Pa": _mean([r[6] for r in sel]),
                             "phi_free": _mean([r[7] for r in sel]),
                             "lz_m": _mean([r[2] for r in sel])})
            t += b
    info["shear_history_10ms"] = hist
    m = re.search(r"Total wall time: (\S+)", log)
    if m:
        info["lammps_total_wall_time"] = m.group(1)
    return info


def run_scene(args, name: str) -> int:
    params = scene_vars(name, {"nwin": args.nwin, "wevery": args.every, "tspin": args.tspin,
                               "dt": args.dt})
    outdir = Path(args.out).resolve() / name
    cmd = build_command(args, name, params, outdir)
    env = dict(os.environ)
    env["LD_LIBRARY_PATH"] = str(Path(args.venv) / "lib") + (
        ":" + env["LD_LIBRARY_PATH"] if env.get("LD_LIBRARY_PATH") else "")
    print(f"[{name}] " + " ".join(shlex.quote(c) for c in cmd), flush=True)
    if args.dry_run:
        return 0
    if args.summarise_only:
        prov_path = outdir / "provenance.json"
        prov = json.loads(prov_path.read_text()) if prov_path.exists() else {}
        prov.update(summarise(outdir, params))
        prov_path.write_text(json.dumps(prov, indent=2))
        print(f"[{name}] re-summarised -> {prov_path}")
        return 0
    outdir.mkdir(parents=True, exist_ok=True)
    for old in outdir.glob("window_*.dump.gz"):
        old.unlink()
    # keep the exact input next to its output (the repository copy may change later)
    shutil.copyfile(INPUT, outdir / "couette_scene.used.in")
    t_start = _dt.datetime.now(_dt.UTC)
    c0 = time.monotonic()
    with open(outdir / "stdout.txt", "w") as so:
        rc = subprocess.call(cmd, stdout=so, stderr=subprocess.STDOUT, env=env, cwd=outdir)
    runtime = time.monotonic() - c0
    t_end = _dt.datetime.now(_dt.UTC)
    prov = {
        "scene": name,
        "engine": "LAMMPS (pip wheel 'lammps', GRANULAR + COMPRESS packages)",
        "input_script": str(INPUT.relative_to(HERE.parent)),
        "input_copy": "couette_scene.used.in",
        "input_sha256": hashlib.sha256((outdir / "couette_scene.used.in").read_bytes()).hexdigest(),
        "command": cmd,
        "runner_command": [sys.executable] + sys.argv,
        "mpi_ranks": args.np,
        "return_code": rc,
        "started_utc": t_start.isoformat(),
        "finished_utc": t_end.isoformat(),
        "runtime_s": round(runtime, 1),
        "parameters": params,
        "parameter_doc": PARAM_DOC,
        "units": "SI (m, s, m/s, rad/s, Pa)",
        "types": {"1": "free", "2": "inner glued wall layer (rotating)",
                  "3": "outer glued wall layer (fixed)"},
        "rotation": "inner wall rotates counter-clockwise seen from +z about the z axis through "
                    "the origin; omega_z = +vwall/Ri",
        "stress_definition": "virial stress of all pair contacts divided by the annulus volume "
                             "pi*(Ro^2-Ri^2)*lz; pressure = -trace/3 (positive in compression)",
        "phi_free_definition": "total free-sphere volume / pi*((Ro-d)^2-(Ri+d)^2)*lz",
        "dump_columns": "id type x y z vx vy vz omegax omegay omegaz radius",
    }
    if rc == 0:
        prov.update(summarise(outdir, params))
    (outdir / "provenance.json").write_text(json.dumps(prov, indent=2))
    print(f"[{name}] rc={rc} runtime {runtime:.0f} s -> {outdir}", flush=True)
    return rc


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", action="append", default=None,
                    help="scene name (repeatable), 'required', 'rolling' (the mu_R grid) or "
                         f"'all'; "
                         f"known: {', '.join(SCENES)}")
    ap.add_argument("--out", default="/work/dem_runs", help="output root (outside the repository)")
    ap.add_argument("--np", type=int, default=2, help="MPI ranks")
    ap.add_argument("--venv", default=str(_venv_default()),
                    help="venv holding the lammps wheel (bin/lmp, bin/mpiexec, lib/)")
    ap.add_argument("--every", type=float, default=None,
                    help="window repeat interval (s); default per scene (0.03 s for d=0.6 mm, "
                         "0.02 s for 0.44 mm)")
    ap.add_argument("--nwin", type=int, default=None,
                    help=f"number of windows; default {COMMON['nwin']:d}")
    ap.add_argument("--tspin", type=float, default=None,
                    help="shear time before the first window (s)")
    ap.add_argument("--dt", type=float, default=None,
                    help=f"time step (s); default {COMMON['dt']:g}")
    ap.add_argument("--dry-run", action="store_true", help="print the commands only")
    ap.add_argument("--summarise-only", action="store_true",
                    help="re-read an existing run directory and refresh provenance.json")
    args = ap.parse_args(argv)
    names = args.scene or ["required"]
    todo = []
    for n in names:
        todo += (list(REQUIRED) if n == "required" else list(ROLLING_GRID) if n == "rolling"
                 else list(SCENES) if n == "all" else [n])
    for n in todo:
        if n not in SCENES:
            ap.error(f"unknown scene {n!r}")
    rc = 0
    for n in todo:
        rc = run_scene(args, n) or rc
    return rc


if __name__ == "__main__":
    sys.exit(main())
