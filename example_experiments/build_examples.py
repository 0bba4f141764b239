"""Build the bundled example data sets from finished LAMMPS scenes.

For each scene made by ``make_dem_scenes.py`` (dumps in ``RUNS/<scene>/``) this script

1. imports the dumps into a full trajectory file (``granmri import-dump``; kept in RUNS, not here),
2. computes the DEM direct averages (``granmri average``, annulus ROI),
3. simulates the MRI signal of cases 1-3 (``granmri simulate``, exact method, annulus ROI,
   the paper's simulated sequence: delta 1 ms, Delta 3.5 ms, 64 steps to 0.34 T/m),
4. makes a *synthetic* experiment: the case-3 signal acquired as the experiment was
   (Delta = 3 ms, 127 um pixels, 64 gradient steps that miss p = 0) with complex Gaussian noise,
   labelled ``source = "experiment"`` and saying plainly in ``description`` that it is synthetic,
5. writes a trimmed trajectory file (<= 10 MB) a newcomer can simulate/average in seconds,
6. fits everything with ``granmri process`` and plots the profiles (``profiles.png``),
7. records provenance (engine, parameters, runtimes, commands, file hashes) in ``provenance.json``.

Never run in CI. Usage::

    .venv/bin/python example_experiments/build_examples.py --runs /work/dem_runs \
        --scene d060_U41_mu05 --scene d044_U17_mu01

``--refit`` redoes only step 6 (and the hashes of step 7) on the bundled files, with the current
``granmri process`` defaults: what a change of estimator needs, without the LAMMPS runs.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np

from granmri_core.dem.average import average, read_dem_profile
from granmri_core.dem.dump import import_dump
from granmri_core.formats.hdf5 import (
    Geometry,
    Trajectories,
    read_signal,
    read_trajectories,
    write_signal,
    write_trajectories,
)
from granmri_core.geometry.roi import frame_angles, make_roi, rotate_about_z
from granmri_core.processing.process import process
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.simulate import simulate
from granmri_core.units import MIB, MM, MM2_PER_S2, MM_PER_S, MS

HERE = Path(__file__).resolve().parent
RI, RO = 0.016, 0.02365
ROI_KIND = "annulus"
EXPERIMENT_SNR = 150.0
TRIM_BUDGET_BYTES = 10 * MIB


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _import(scene_dir: Path, prov: dict) -> tuple[Path, float]:
    traj_path = scene_dir / "traj.h5"
    if traj_path.exists():
        return traj_path, 0.0
    dt = float(prov["parameters"]["dt"])
    t0 = time.perf_counter()
    import_dump(sorted(scene_dir.glob("window_*.dump*")), traj_path, window_s=4.5e-3,
                geometry=Geometry("couette", inner_radius=RI, outer_radius=RO),
                timestep_s=dt, fixed_types=(2, 3), compression="lzf")
    return traj_path, time.perf_counter() - t0


def _trim(traj: Trajectories, n_sample: int) -> Trajectories:
    """Particles that end a window near either paper bar, over the first ``n_sample`` windows."""
    roi = make_roi(traj.geometry, "paper", z_range=(traj.position[..., 2].min(),
                                                    traj.position[..., 2].max()))
    end = traj.position[:n_sample, -1]
    local = rotate_about_z(end, frame_angles(end, roi))
    margin = 2.0 * traj.radius.max()
    near = ((np.abs(local[..., 0]) < 0.5 * roi.bar_width + margin)
            & (np.abs(local[..., 2] - roi.z_center) < 0.5 * roi.bar_height + margin))
    keep = np.flatnonzero(near.any(axis=0))
    attrs = dict(traj.attrs)
    attrs["trimmed"] = (f"first {n_sample} windows; {keep.size} of {traj.n_particle} particles: "
                        "those ending a window within 2 radii of a paper ROI bar")
    return Trajectories(time=traj.time[:n_sample], position=traj.position[:n_sample][:, :, keep],
                        omega=traj.omega[:n_sample][:, :, keep], radius=traj.radius[keep],
                        geometry=traj.geometry, velocity=None,
                        fixed=None if traj.fixed is None else traj.fixed[keep], attrs=attrs)


def _write_trimmed(traj: Trajectories, path: Path, budget: int = TRIM_BUDGET_BYTES) -> int:
    for n_sample in range(traj.n_sample, 0, -1):
        write_trajectories(path, _trim(traj, n_sample))
        if path.stat().st_size <= budget:
            return n_sample
    raise RuntimeError("cannot trim the trajectory file below the size budget")


def _experiment_sequence() -> Sequence:
    return Sequence.bipolar(delta=1 * MS, Delta=3 * MS, g_max=0.34, n_steps=64)


def build_scene(runs: Path, scene: str, out_root: Path, seed: int,
                trim_budget: int = TRIM_BUDGET_BYTES) -> dict:
    scene_dir = runs / scene
    dem_prov = json.loads((scene_dir / "provenance.json").read_text())
    out = out_root / scene
    out.mkdir(parents=True, exist_ok=True)
    timings = {}
    traj_path, timings["import_s"] = _import(scene_dir, dem_prov)
    traj = read_trajectories(traj_path)
    radius = float(np.mean(traj.radius[~traj.fixed])) if traj.fixed is not None else float(
        np.mean(traj.radius))

    t0 = time.perf_counter()
    dem = average(traj, roi=ROI_KIND)
    dem.to_csv(out / "dem_profile.csv")
    timings["average_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    # per-sample sums stored (as `granmri simulate` does by default): the simulated profiles
    # then carry their finite-ensemble error (jackknife over samples in process)
    cases = simulate(traj, case="all", roi=ROI_KIND, store_samples=traj.n_sample >= 2)
    timings["simulate_3_cases_s"] = time.perf_counter() - t0
    for case, sig in cases.items():
        sig.attrs["description"] = (f"simulated MRI signal, case {case}, of LAMMPS scene {scene} "
                                    f"({ROI_KIND} ROI, exact sphere method)")
        write_signal(out / f"simulated_{case}.h5", sig)

    t0 = time.perf_counter()
    exp = simulate(traj, sequence=_experiment_sequence(), case="both", roi=ROI_KIND,
                   snr=EXPERIMENT_SNR, rng=seed)
    timings["synthetic_experiment_s"] = time.perf_counter() - t0
    exp.attrs.update(
        source="experiment",
        description=(
            "SYNTHETIC experiment, not measured data: the case-3 (translation + rotation) signal "
            f"of LAMMPS scene {scene}, acquired as in the experiment (delta 1 ms, Delta 3 ms, "
            "64 gradient steps over +-0.34 T/m that miss p = 0, 127 um voxels, annulus ROI), "
            f"with complex Gaussian noise sigma = max(s0)/{EXPERIMENT_SNR:g} per channel "
            f"(seed {seed}). No real measured data ship with granmri."),
    )
    exp.attrs.pop("case", None)
    write_signal(out / "experiment.h5", exp)

    n_trim = _write_trimmed(traj, out / "trajectories_trimmed.h5", trim_budget)

    t0 = time.perf_counter()
    fits = {"experiment": process(exp)}
    for case, sig in cases.items():
        fits[case] = process(sig)
    timings["process_4_signals_s"] = time.perf_counter() - t0
    for name, prof in fits.items():
        prof.to_csv(out / f"profile_{name}.csv")
    fractions = _plot(scene, out / "profiles.png", fits, dem, radius)

    files = sorted(p for p in out.iterdir() if p.is_file() and p.name != "provenance.json")
    prov = {
        "scene": scene,
        "made_by": "example_experiments/build_examples.py",
        "dem": {k: dem_prov[k] for k in ("engine", "lammps_version", "parameters", "atoms",
                                         "runtime_s", "started_utc", "finished_utc", "rotation",
                                         "command")
                if k in dem_prov},
        "rolling_friction": float(dem_prov["parameters"].get("mur", 0.0)),
        "trim_budget_bytes": trim_budget,
        "dem_input_script": "example_experiments/dem/couette_scene.in",
        "windows": len(dem_prov.get("windows", [])),
        "window_repeat_s": dem_prov["parameters"].get("wevery"),
        "roi": ROI_KIND,
        "simulated_sequence": "delta 1 ms, Delta 3.5 ms, 64 steps over +-0.34 T/m (the paper's)",
        "experiment_sequence": "delta 1 ms, Delta 3 ms, 64 steps over +-0.34 T/m (synthetic)",
        "experiment_snr": EXPERIMENT_SNR,
        "seed": seed,
        "trimmed_trajectory_windows": n_trim,
        "particle_radius_mean_m": radius,
        "timings_s": timings,
        "rotation_fraction": fractions,
        "commands": [
            "granmri import-dump window_*.dump.gz -o traj.h5 --window-ms 4.5 --geometry couette "
            f"--inner-radius-mm 16 --outer-radius-mm 23.65 --fixed-types 2 3 "
            f"--timestep-s {dem_prov['parameters']['dt']}",
            f"granmri average traj.h5 -o dem_profile.csv --roi {ROI_KIND}",
            f"granmri simulate traj.h5 -o simulated.h5 --case all --roi {ROI_KIND}",
            f"granmri simulate traj.h5 -o experiment.h5 --case both --roi {ROI_KIND} "
            f"--Delta-ms 3 --snr {EXPERIMENT_SNR:g} --seed {seed}",
            "granmri process <signal>.h5 -o profile_<name>.csv",
        ],
        "files": {p.name: {"bytes": p.stat().st_size, "sha256": _sha256(p)} for p in files},
    }
    (out / "provenance.json").write_text(json.dumps(prov, indent=2, default=float) + "\n")
    return prov


def refit_scene(out: Path) -> dict:
    """Step 6 again on the bundled signals of ``out`` (profiles, plot, provenance hashes)."""
    prov = json.loads((out / "provenance.json").read_text())
    dem = read_dem_profile(out / "dem_profile.csv")
    t0 = time.perf_counter()
    fits = {name: process(read_signal(out / f"{stem}.h5"))
            for name, stem in (("experiment", "experiment"),
                               ("translation", "simulated_translation"),
                               ("rotation", "simulated_rotation"), ("both", "simulated_both"))}
    prov.setdefault("timings_s", {})["process_4_signals_s"] = time.perf_counter() - t0
    for name, prof in fits.items():
        prof.to_csv(out / f"profile_{name}.csv")
    prov["rotation_fraction"] = _plot(prov["scene"], out / "profiles.png", fits, dem,
                                      prov["particle_radius_mean_m"])
    prov["processing"] = (f"profiles refitted with granmri process defaults (model "
                          f"{fits['both'].settings['model']}) by build_examples.py --refit")
    files = sorted(p for p in out.iterdir() if p.is_file() and p.name != "provenance.json")
    prov["files"] = {p.name: {"bytes": p.stat().st_size, "sha256": _sha256(p)} for p in files}
    (out / "provenance.json").write_text(json.dumps(prov, indent=2, default=float) + "\n")
    return prov


def _plot(scene: str, path: Path, fits: dict, dem, radius: float) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 4, figsize=(19, 4.2), constrained_layout=True)
    style = {"experiment": ("k", "o", "synthetic experiment"),
             "translation": ("C0", "s", "simulated case 1 (translation)"),
             "rotation": ("C1", "^", "simulated case 2 (rotation)"),
             "both": ("C2", "D", "simulated case 3 (both)")}
    x_dem = dem.position / MM
    for name, prof in fits.items():
        color, marker, label = style[name]
        x = prof.position / MM
        axes[0].errorbar(x, prof.velocity / MM_PER_S, prof.velocity_err / MM_PER_S, color=color,
                         marker=marker, ms=3, lw=0.8, ls="none", label=label)
        axes[1].errorbar(x, prof.variance / MM2_PER_S2, prof.variance_err / MM2_PER_S2, color=color,
                         marker=marker, ms=3, lw=0.8, ls="none", label=label)
        if prof.kurtosis is not None:
            axes[3].errorbar(x, prof.kurtosis, prof.kurtosis_err, color=color, marker=marker,
                             ms=3, lw=0.8, ls="none", label=label)
    axes[0].plot(x_dem, dem.velocity / MM_PER_S, "r-", label="DEM direct average")
    axes[1].plot(x_dem, dem.variance / MM2_PER_S2, "r-", label="DEM ⟨u²⟩ (translation)")
    axes[1].plot(x_dem, dem.rotational_variance / MM2_PER_S2, "m--",
                 label="DEM (2/5)R²⟨ω²⟩ (rotation)")
    axes[1].plot(x_dem, (dem.variance + dem.rotational_variance) / MM2_PER_S2, "k:",
                 label="DEM sum")
    frac_dem = dem.rotational_variance / (dem.variance + dem.rotational_variance)
    frac_sim = fits["rotation"].variance / fits["both"].variance
    axes[2].plot(x_dem, 100 * frac_dem, "r-", label="DEM direct averages")
    # Only where the DEM has free particles: next to the walls the glued layers make
    # both variances ~0 and their ratio meaningless.
    x_sim = fits["both"].position / MM
    finite_dem = x_dem[np.isfinite(frac_dem)]
    inside = (x_sim >= finite_dem.min()) & (x_sim <= finite_dem.max())
    axes[2].plot(x_sim[inside], 100 * frac_sim[inside], "C2D", ms=3,
                 label="simulated: case 2 / case 3 fitted variance")
    for ax, ylabel in zip(axes, ("mean velocity (mm/s)", "apparent variance κ₂ (mm²/s²)",
                                 "rotational share of variance (%)",
                                 "excess kurtosis κ₄/κ₂² (heterogeneity)"), strict=True):
        ax.set_xlabel("distance from inner wall (mm)")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    axes[2].set_ylim(0, 100)
    axes[3].set_ylim(-1, 12)
    fig.suptitle(f"{scene}: DEM (LAMMPS) direct averages, simulated MRI cases 1-3 and the "
                 "synthetic experiment (annulus ROI)")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    good = np.isfinite(frac_dem) & (dem.n_eff > 10)
    bands = {}
    for lo, hi in ((0.5, 1.5), (1.5, 3.0), (3.0, 5.0), (5.0, 7.0)):
        sel = good & (x_dem >= lo) & (x_dem < hi)
        sel_sim = (fits["both"].position / MM >= lo) & (fits["both"].position / MM < hi)
        bands[f"{lo}-{hi} mm"] = {
            "dem_percent": float(100 * np.nanmean(frac_dem[sel])) if sel.any() else None,
            "simulated_percent": float(100 * np.nanmedian(frac_sim[sel_sim])),
        }
    return bands


#: Shear-band bands of the <omega^2> table, mm from the inner wall.
OMEGA_BANDS = ((0.5, 1.5), (1.5, 3.0))


def omega_table(scene_dirs: list[Path]) -> str:
    """Markdown table of <omega^2> in the shear band: DEM direct average and simulated MRI.

    DEM: Eq. 22 isotropic <omega^2> of the free grains (``dem_profile.csv``), mean over the
    voxels of the band with n_eff > 10. Simulated MRI: the case-2 (rotation only) signal's fitted
    kappa2 = (2/5) R^2 <omega^2> (Eq. 14) over (2/5) R^2, median over the band's voxels; both on the
    annulus ROI of the whole scene.
    """
    from granmri_core.processing.process import read_profile_csv

    rows = ["| scene | μ_R | " + " | ".join(
        f"DEM ⟨ω²⟩ {lo}–{hi} mm | MRI ⟨ω²⟩ {lo}–{hi} mm" for lo, hi in OMEGA_BANDS) + " |",
        "|---|---|" + "---|---|" * len(OMEGA_BANDS)]
    for d in scene_dirs:
        prov = json.loads((d / "provenance.json").read_text())
        radius = float(prov["particle_radius_mean_m"])
        mur = float(prov.get("rolling_friction", prov["dem"]["parameters"].get("mur", 0.0)))
        dem = read_dem_profile(d / "dem_profile.csv")
        rot, _ = read_profile_csv(d / "profile_rotation.csv")
        cells = []
        for lo, hi in OMEGA_BANDS:
            x = dem.position / MM
            sel = (x >= lo) & (x < hi) & (dem.n_eff > 10) & np.isfinite(dem.omega_variance)
            xr = rot["position_mm"].to_numpy()
            var = rot["variance_mm2_per_s2"].to_numpy() * MM2_PER_S2
            selr = (xr >= lo) & (xr < hi) & np.isfinite(var)
            mri = var[selr] / (0.4 * radius**2)
            cells += [f"{np.mean(dem.omega_variance[sel]):.0f}", f"{np.median(mri):.0f}"]
        rows.append(f"| `{d.name}` | {mur:g} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=Path, default=Path("/work/dem_runs"))
    parser.add_argument("--scene", action="append", required=True)
    parser.add_argument("--out", type=Path, default=HERE)
    parser.add_argument("--seed", type=int, default=20191)
    parser.add_argument("--refit", action="store_true",
                        help="only refit the bundled signals (step 6) and update the hashes")
    parser.add_argument("--trim-mb", type=float, default=TRIM_BUDGET_BYTES / MIB,
                        help="size budget of trajectories_trimmed.h5, MiB (default 10)")
    parser.add_argument("--omega-table", action="store_true",
                        help="print the <omega^2> shear-band table of the bundled --scene "
                        "folders (rad^2/s^2) and exit")
    args = parser.parse_args(argv)
    if args.omega_table:
        print(omega_table([args.out / s for s in args.scene]))
        return 0
    for scene in args.scene:
        if args.refit:
            prov = refit_scene(args.out / scene)
            print(f"{scene}: refitted; rotation share {prov['rotation_fraction']}")
            continue
        t0 = time.perf_counter()
        prov = build_scene(args.runs, scene, args.out, args.seed,
                           trim_budget=int(args.trim_mb * MIB))
        print(f"{scene}: {time.perf_counter() - t0:.1f} s; "
              f"rotation share {prov['rotation_fraction']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
