"""Processing: vectorised fits against a per-voxel lmfit loop; variance bias and scatter.

Speed: voxels of 64 p values per second for the vectorised Levenberg-Marquardt
(:func:`granmri_core.signal.fitting.fit_curves`, Gaussian model, one window) against
the per-voxel lmfit loop (:func:`granmri_core.signal.lmfit_models.reference_fit`) on
the same data, checking that both give the same numbers; and the whole
:func:`granmri_core.processing.process.process` (automatic window scan included) on the
app's 512 x 64 problem. Targets: >= 100x the lmfit loop, >= 1e5 voxels/s,
process(512 x 64) <= 150 ms.

Accuracy: bias and scatter of the fitted variance against the fit window p_max
and the signal-to-noise ratio S0/sigma, for the phase-corrected real part and for
|S| (Rician bias), Gaussian model on Gaussian data (<u^2> = 20 mm^2/s^2), and
the z-score calibration of process() with its automatic window.

Rotation fits (issue 14): voxels/s of the rotation-model fits, joint (<u^2> and <omega^2>,
T-parametrised) and rotation-only (<u^2> = 0), for ``fit_curves`` on one window and for the
whole ``process(model="rotation", joint=True)`` scan (16 windows x 512 voxels), this tree
against a baseline tree (default ``main``, ``git archive`` into a temporary folder) timed in
the same run by a subprocess, with the largest parameter differences in standard errors.
Wall and CPU time are both given: on a shared machine CPU time is the steadier.

Run alone with ``python -m benchmarks.processing [--quick] [--baseline REF]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from granmri_core.formats.hdf5 import PFGSignal
from granmri_core.processing.process import process
from granmri_core.signal import fitting, models
from granmri_core.signal.cumulants import fit_even
from granmri_core.signal.lmfit_models import reference_fit

from ._common import (
    against_baseline,
    best_time,
    best_times,
    fmt,
    markdown_table,
    pyplot,
    save_figure,
)

__all__ = ["run"]

ROT_RADIUS = 2.2e-4
ROT_RATE_TARGET = 1e4

P64 = np.linspace(-318.0, 318.0, 64)
VARIANCE = 2e-5
SPEEDUP_TARGET, RATE_TARGET, APP_TARGET_S = 100.0, 1e5, 0.150
P_MAX_GRID = (50.0, 100.0, 150.0, 200.0, 250.0, 318.0)
SNR_GRID = (10.0, 30.0, 100.0, 300.0)


def _curves(n, sigma, rng, variance=VARIANCE):
    return models.signal(P64, 0.0, variance).real + rng.normal(0, sigma, (n, 64))


def _speed(quick: bool) -> dict:
    rng = np.random.default_rng(0)
    n_vec, n_ref = (20_000, 40) if quick else (100_000, 300)
    sigma = 0.01
    y = _curves(n_vec, sigma, rng)
    w = np.full(y.shape, sigma**-2)
    t_vec = best_time(lambda: fitting.fit_curves("gaussian", P64, y, w), repeat=3, min_time=0.0)
    # the cumulant model's kernel on the same curves and window: kappa_2 (+ kappa_4)
    t_cum = [best_time(lambda o=o: fit_even(P64, y, w, o), repeat=3, min_time=0.0)
             for o in (1, 2)]
    ys, ws = y[:n_ref], w[:n_ref]
    t_small, t_ref = best_times([lambda: fitting.fit_curves("gaussian", P64, ys, ws),
                                 lambda: reference_fit("gaussian", P64, ys, ws)], repeat=2)
    vec = fitting.fit_curves("gaussian", P64, ys, ws)
    ref = reference_fit("gaussian", P64, ys, ws)
    dv = np.max(np.abs(vec.params[:, 1] - ref["params"][:, 1]) / ref["errors"][:, 1])
    de = np.max(np.abs(vec.errors[:, 1] / ref["errors"][:, 1] - 1))
    sig = PFGSignal(signal=models.signal(P64, np.linspace(0, 0.041, 512)[:, None],
                                         np.linspace(1e-6, 4e-5, 512)[:, None]) * 50
                    + rng.normal(size=(512, 64)) + 1j * rng.normal(size=(512, 64)),
                    p=P64, position=np.arange(512) * 1.5e-5)
    t_app = best_time(lambda: process(sig), repeat=5, min_time=0.0)
    t_gauss = best_time(lambda: process(sig, model="gaussian"), repeat=5, min_time=0.0)
    t_rot = best_time(lambda: process(sig, model="rotation", radius=2.2e-4, joint=True),
                      repeat=1, min_time=0.0)
    return {"rate_vec": n_vec / t_vec, "rate_vec_small": n_ref / t_small,
            "rate_ref": n_ref / t_ref, "n_vec": n_vec, "n_ref": n_ref, "dv": dv, "de": de,
            "t_app": t_app, "t_gauss": t_gauss, "t_rot": t_rot,
            "rate_cum1": n_vec / t_cum[0], "rate_cum2": n_vec / t_cum[1]}


def _best_wall_cpu(func, repeat):
    """Best wall and best CPU time of ``repeat`` calls (seconds) and the last result."""
    wall, cpu, out = np.inf, np.inf, None
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        out = func()
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return wall, cpu, out


def rotation_timings(path: str, quick: int = 0) -> None:
    """Time the rotation fits of the current granmri_core; save times and results to ``path``.

    Importable by a subprocess of another tree (see :func:`benchmarks._common.run_in_tree`):
    only APIs that exist on main are used.
    """
    rng = np.random.default_rng(3)
    repeat = 2 if quick else 3
    n = 1024 if quick else 4096
    w_true = rng.uniform(200.0, 1500.0, n)
    v_true = rng.uniform(2e-6, 2e-5, n)
    y = models.signal(P64, 0.0, v_true[:, None], ROT_RADIUS, w_true[:, None]).real
    y = y + rng.normal(0, 0.01, y.shape)
    w = np.full(y.shape, 1e4)
    out = {}
    for name, kw in (("joint", dict(free=(True, True, True), total=True, max_iter=80)),
                     ("rotation", dict(free=(True, False, True)))):
        def fit(kw=kw):
            return fitting.fit_curves("rotation", P64, y, w, radius=ROT_RADIUS, **kw)
        wall, cpu, res = _best_wall_cpu(fit, repeat)
        out.update({f"fit_{name}_wall": wall / n, f"fit_{name}_cpu": cpu / n,
                    f"fit_{name}_params": res.params, f"fit_{name}_errors": res.errors,
                    f"fit_{name}_ok": res.ok, f"fit_{name}_chi2": res.chi2})
    n_vox = 512
    sig = PFGSignal(signal=models.signal(P64, np.linspace(0, 0.041, n_vox)[:, None],
                                         np.linspace(1e-6, 4e-5, n_vox)[:, None]) * 50
                    + rng.normal(size=(n_vox, 64)) + 1j * rng.normal(size=(n_vox, 64)),
                    p=P64, position=np.arange(n_vox) * 1.5e-5)
    wall, cpu, prof = _best_wall_cpu(
        lambda: process(sig, model="rotation", radius=ROT_RADIUS, joint=True), repeat)
    out.update({"process_wall": wall / n_vox, "process_cpu": cpu / n_vox})
    for key in ("variance", "omega_variance", "variance_err", "omega_variance_err"):
        out[f"process_{key}"] = np.asarray(getattr(prof, key), dtype=float)
    np.savez(path, **out)


def _rotation_speed(quick: bool, baseline: str | None) -> dict:
    new, old, used = against_baseline("benchmarks.processing.rotation_timings", quick, baseline)
    out = {"new": new, "old": old, "baseline": used}
    if old is not None:
        diffs = {}
        for name in ("joint", "rotation"):
            err = old[f"fit_{name}_errors"]
            with np.errstate(invalid="ignore", divide="ignore"):
                d = np.abs(new[f"fit_{name}_params"] - old[f"fit_{name}_params"]) / err
            diffs[name] = float(np.nanmax(np.where(err > 0, d, 0.0)))
        with np.errstate(invalid="ignore", divide="ignore"):
            diffs["process"] = float(np.nanmax(
                [np.abs(new[f"process_{k}"] - old[f"process_{k}"]) / old[f"process_{k}_err"]
                 for k in ("variance", "omega_variance")]))
        out["diff_se"] = diffs
        # which tree's fit is nearer the least-squares minimum (the same data and model)
        d_chi2 = new["fit_joint_chi2"] - old["fit_joint_chi2"]
        out["joint_chi2"] = {"lower": int(np.sum(d_chi2 < -1e-6)),
                             "higher": int(np.sum(d_chi2 > 1e-6)),
                             "max_gain": float(-np.nanmin(d_chi2)),
                             "max_loss": float(np.nanmax(d_chi2)), "n": int(d_chi2.size)}
    return out


def _rotation_table(rs: dict) -> tuple[str, str]:
    new, old = rs["new"], rs["old"]
    rows = []
    for label, key in (("fit_curves joint (a, T, W), 1 window", "fit_joint"),
                       ("fit_curves rotation-only (a, W), 1 window", "fit_rotation"),
                       ("process(rotation, joint), 512 x 16 windows", "process")):
        cells = []
        for src in (old, new):
            if src is None:
                cells.append("-")
                continue
            cells.append(f"{fmt(1 / src[key + '_wall'])} / {fmt(1 / src[key + '_cpu'])}")
        rate = 1 / new[key + "_cpu"]
        rows.append([label, *cells, f">= {ROT_RATE_TARGET:.0e}/s",
                     "yes" if rate >= ROT_RATE_TARGET else "no"])
    base = rs["baseline"] or "none"
    table = markdown_table(["rotation fit (64 p)", f"baseline `{base}` voxels/s (wall / CPU)",
                            "this tree voxels/s (wall / CPU)", "target", "meets (CPU)"],
                           rows, align="lrrrc")
    if old is None:
        note = "No baseline tree (not a git checkout, or the ref does not exist)."
    else:
        d = rs["diff_se"]
        note = (f"Largest |Δparameter| against `{base}`, in `{base}`'s standard errors: "
                f"joint fit {fmt(d['joint'])}, rotation-only fit {fmt(d['rotation'])}, "
                f"process() ⟨u²⟩ and ⟨ω²⟩ {fmt(d['process'])}.")
        c = rs.get("joint_chi2")
        if c is not None:
            note += (f" Joint fits with a lower χ² than `{base}`'s (by > 1e-6): {c['lower']} of "
                     f"{c['n']} (up to {fmt(c['max_gain'])}); higher: {c['higher']} (up to "
                     f"{fmt(max(c['max_loss'], 0.0))}) (the joint fit no longer stops above "
                     "the Gaussian fit it contains: README, joint fit).")
    return table, note


def _accuracy(quick: bool) -> list[dict]:
    rng = np.random.default_rng(1)
    n = 400 if quick else 2000
    rows = []
    for snr in SNR_GRID:
        s = models.signal(P64, 0.02, VARIANCE) * snr
        s = s + rng.normal(size=(n, 64)) + 1j * rng.normal(size=(n, 64))
        sig = PFGSignal(signal=s, p=P64, position=np.arange(n) * 1e-5)
        for fit_on in ("real", "magnitude"):
            for p_max in P_MAX_GRID:
                prof = process(sig, p_max=p_max, fit_on=fit_on)
                rel = prof.variance / VARIANCE - 1
                z = (prof.variance - VARIANCE) / prof.variance_err
                rows.append({"snr": snr, "fit_on": fit_on, "p_max": p_max,
                             "bias": float(np.mean(rel)), "scatter": float(np.std(rel)),
                             "z_std": float(np.std(z)), "z_mean": float(np.mean(z))})
    return rows


def _calibration(quick: bool) -> list[dict]:
    rng = np.random.default_rng(2)
    n = 500 if quick else 3000
    v = rng.uniform(-0.041, 0.041, n)
    var = rng.uniform(1e-6, 4e-5, n)
    out = []
    for snr in (20.0, 100.0):
        s = models.signal(P64, v[:, None], var[:, None]) * snr * np.exp(0.5j)
        s = s + rng.normal(size=s.shape) + 1j * rng.normal(size=s.shape)
        prof = process(PFGSignal(signal=s, p=P64, position=np.arange(n) * 1e-5))
        zv = (prof.velocity - v) / prof.velocity_err
        zvar = (prof.variance - var) / prof.variance_err
        out.append({"snr": snr, "n": n, "zv": (zv.mean(), zv.std()),
                    "zvar": (zvar.mean(), zvar.std()), "ok": float(np.mean(prof.flag == "ok"))})
    return out


def _plot(rows):
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    colors = plt.cm.viridis(np.linspace(0, 0.85, len(SNR_GRID)))
    for snr, color in zip(SNR_GRID, colors, strict=True):
        for fit_on, style in (("real", "-o"), ("magnitude", "--s")):
            sel = [r for r in rows if r["snr"] == snr and r["fit_on"] == fit_on]
            x = [r["p_max"] for r in sel]
            axes[0].plot(x, [100 * r["bias"] for r in sel], style, color=color, ms=4,
                         label=f"S0/σ={snr:g}, {fit_on}")
            axes[1].plot(x, [100 * r["scatter"] for r in sel], style, color=color, ms=4)
    axes[0].axhline(0, color="k", lw=0.8)
    axes[0].set(xlabel="p_max (s/m)", ylabel="bias of ⟨u²⟩ (%)",
                title="Gaussian fit, ⟨u²⟩ = 20 mm²/s²")
    axes[1].set(xlabel="p_max (s/m)", ylabel="scatter of ⟨u²⟩ (%)", yscale="log")
    axes[0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return save_figure(fig, "processing.png")


def run(quick: bool = False, baseline: str | None = "main") -> str:
    """Measure, print the tables, write ``results/processing.png``; return Markdown.

    ``baseline``: git revision whose rotation fits are timed in the same run (None: skip).
    """
    sp = _speed(quick)
    rot_table, rot_note = _rotation_table(_rotation_speed(quick, baseline))
    acc = _accuracy(quick)
    cal = _calibration(quick)
    image = _plot(acc)
    speedup = sp["rate_vec_small"] / sp["rate_ref"]
    speed_table = markdown_table(
        ["method", "voxels (64 p)", "voxels/s", "target", "meets"],
        [["vectorised LM (fit_curves)", sp["n_vec"], fmt(sp["rate_vec"]),
          f">= {RATE_TARGET:.0e}/s", "yes" if sp["rate_vec"] >= RATE_TARGET else "no"],
         ["cumulant fit_even, kappa_2 (Gaussian order), same voxels", sp["n_vec"],
          fmt(sp["rate_cum1"]), f">= {RATE_TARGET:.0e}/s",
          "yes" if sp["rate_cum1"] >= RATE_TARGET else "no"],
         ["cumulant fit_even, kappa_2 + kappa_4, same voxels", sp["n_vec"],
          fmt(sp["rate_cum2"]), f">= {RATE_TARGET:.0e}/s",
          "yes" if sp["rate_cum2"] >= RATE_TARGET else "no"],
         ["vectorised LM, same voxels as lmfit", sp["n_ref"], fmt(sp["rate_vec_small"]), "", ""],
         ["per-voxel lmfit loop (baseline)", sp["n_ref"], fmt(sp["rate_ref"]), "", ""],
         ["speed-up on the same voxels", "", f"{speedup:.0f}x", f">= {SPEEDUP_TARGET:.0f}x",
          "yes" if speedup >= SPEEDUP_TARGET else "no"],
         ["process() 512 x 64, cumulant (default), auto window", 512,
          f"{1e3 * sp['t_app']:.0f} ms", f"<= {1e3 * APP_TARGET_S:.0f} ms",
          "yes" if sp["t_app"] <= APP_TARGET_S else "no"],
         ["process() 512 x 64, Gaussian model, auto window", 512,
          f"{1e3 * sp['t_gauss']:.0f} ms", f"<= {1e3 * APP_TARGET_S:.0f} ms",
          "yes" if sp["t_gauss"] <= APP_TARGET_S else "no"],
         ["process() 512 x 64, rotation joint fit", 512, f"{1e3 * sp['t_rot']:.0f} ms", "", ""]],
        align="lrrrc")
    agree = (f"Vectorised vs lmfit on the same {sp['n_ref']} voxels: max |Δ⟨u²⟩| = "
             f"{fmt(sp['dv'])} standard errors, max relative difference of the errors "
             f"{fmt(sp['de'])}.")
    acc_rows = []
    for snr in SNR_GRID:
        for fit_on in ("real", "magnitude"):
            sel = [r for r in acc if r["snr"] == snr and r["fit_on"] == fit_on]
            cells = [f"{100 * r['bias']:+.2f} / {100 * r['scatter']:.2f}" for r in sel]
            acc_rows.append([f"{snr:g}", fit_on] + cells)
    acc_table = markdown_table(["S0/σ", "fit on"] + [f"p_max {p:g}" for p in P_MAX_GRID],
                               acc_rows, align="ll" + "r" * len(P_MAX_GRID))
    z_rows = [[f"{r['snr']:g}", r["n"], f"{r['zv'][0]:+.3f} / {r['zv'][1]:.3f}",
               f"{r['zvar'][0]:+.3f} / {r['zvar'][1]:.3f}", f"{100 * r['ok']:.1f} %"] for r in cal]
    z_table = markdown_table(["S0/σ", "voxels", "velocity z mean / std",
                              "variance z mean / std", "flag ok"], z_rows, align="lrrrr")
    print(speed_table, agree, "", rot_table, rot_note, "", acc_table, "", z_table, sep="\n")
    return "\n\n".join([
        "## Processing",
        "Gaussian-model and cumulant fits of 64-point curves; baselines measured in the same "
        "run.",
        speed_table, agree,
        "Rotation-model fits, this tree against a baseline tree timed in the same run "
        "(best of 2-3 calls each):",
        rot_table, rot_note,
        "Variance bias / scatter (% of the true 20 mm²/s²) against the fit window and "
        "S0/σ (noise per component), Gaussian data and model, fixed windows:",
        acc_table,
        "z-score calibration of process() (automatic window), v uniform in ±41 mm/s, "
        "⟨u²⟩ uniform in 1-40 mm²/s²:",
        z_table, f"![processing]({image.name})"])


if __name__ == "__main__":  # pragma: no cover
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--baseline", default="main",
                        help="git revision timed alongside for the rotation fits ('' to skip)")
    args = parser.parse_args()
    run(quick=args.quick, baseline=args.baseline or None)
