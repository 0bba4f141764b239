"""Accuracy on realistic scenes: every variance route on Gaussian, heterogeneous and DEM signals.

Routes (all through :func:`granmri_core.processing.process.process`):

- ``gaussian``: ``model="gaussian"``, automatic window; kappa_2 = <u^2> + 0.4 R^2 <omega^2>.
- ``parabola``: ``model="parabola"``, fixed window |p| <= 50 s/m; kappa_2.
- ``cumulant``: ``model="cumulant"`` (the default); kappa_2.
- ``ratio``: ``process(total, translational=translational_signal)`` (default model: difference
  of second cumulants) and ``ratio/Rot``: the same with ``model="rotation"`` (S_total/S_trans
  fitted with the exact Rot); ``omega_variance``.
- ``DEM``: ``translational=TranslationalProfile`` holding the known <u^2> (error 0);
  ``omega_variance``.
- ``joint``: ``model="rotation", joint=True`` (defaults otherwise); ``omega_variance`` and
  ``translational_variance``; every voxel is flagged ``unseparated`` by design unless
  ``homogeneous_translation=True``, so the table also gives the share that would be ``ok`` with
  it (no other flag, both parts finite and >= 0, |corr| <= 0.99, 0.4 R^2 err(<omega^2>) <= kappa_2,
  the rule of ``process``).

Scenes: (a) homogeneous Gaussian grains (log-sd 0) and (b) heterogeneous grains from
:func:`granmri_core.signal.models.heterogeneous_signal` (lognormal agitation tau, E[tau] = 1,
log-sd 0.5, 1.0, 1.2; truth kappa_2 = <u^2> + 0.4 R^2 <omega^2> exactly, excess kurtosis of the
translation-only signal 3 (exp(sd^2) - 1)), on a grid of <u^2>, <omega^2>, R and S0/sigma
(complex Gaussian noise per channel, 64 p values in +-318 s/m); noise realisations are stacked
as voxels 1 cm apart at one mean velocity (so the measured shear rate, hence the cross-term
correction of the cumulant routes, is ~0). Statistics per route and log-sd pool all scenes and
S0/sigma: bias = median relative error, z = (estimate - truth) / error (mean, sd), median
error / truth, fraction flagged (flag != ok), voxels/s of the route's calls in this run.

(c) The bundled DEM scenes (noise-free simulated cases and the noisy synthetic experiment):
each route's <omega^2> against the rotation-only signal's kappa_2 / (0.4 R^2) and against the
DEM direct average, in well-populated voxels (DEM flag ok, n_eff >= 1000); and each model's
kappa_2 against an independent low-p second cumulant (least squares of ln|S| = c0 - kappa_2
p^2 / 2 + c4 p^4 and of the unwrapped phase = phi0 + v p + c3 p^3 on |p| <= 60 s/m, computed
here without ``process``).

Run alone with ``python -m benchmarks.accuracy [--quick]``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

from granmri_core.formats.hdf5 import PFGSignal, read_signal
from granmri_core.processing import TranslationalProfile, process
from granmri_core.signal.models import heterogeneous_signal

from ._common import best_times, fmt, markdown_table, pyplot, save_figure

__all__ = ["run"]

P64 = np.linspace(-318.0, 318.0, 64)
LOG_SD = (0.0, 0.5, 1.0, 1.2)
VELOCITY = 0.02  # m/s: 6.4 rad of phase at the largest p, so unwrapping is exercised
SPACING = 1e-2  # m between stacked realisations: velocity noise gives no shear rate
PARABOLA_P_MAX = 50.0
LOW_P = 60.0  # s/m, window of the independent low-p cumulant fit
MIN_N_EFF = 1000.0
SCENES_DIR = Path(__file__).resolve().parent.parent / "example_experiments"
DEM_SCENES = ("d060_U41_mu05", "d044_U17_mu01")
ROUTES = ("gaussian", "parabola", "cumulant", "ratio", "ratio/Rot", "DEM", "joint")
KAPPA_ROUTES = ("gaussian", "parabola", "cumulant")


def _grid(quick: bool):
    """Scenes (<u^2> m^2/s^2, <omega^2> rad^2/s^2, R m), S0/sigma values, realisations."""
    if quick:
        scenes = [(20e-6, 1000.0, 3.0e-4), (100e-6, 2500.0, 2.2e-4)]
        return scenes, (100.0, 1000.0), 60
    scenes = [(u2 * 1e-6, w2, r * 1e-3) for u2, w2, r in
              ((5.0, 200.0, 0.22), (5.0, 2500.0, 0.30), (20.0, 1000.0, 0.30),
               (20.0, 2500.0, 0.22), (100.0, 200.0, 0.30), (100.0, 2500.0, 0.22))]
    return scenes, (100.0, 300.0, 1000.0), 120


def _noisy(clean, snr, n, rng):
    """n realisations of S0 = 1 signal ``clean`` with complex noise sigma = 1/snr per channel."""
    noise = rng.normal(size=(n, clean.size)) + 1j * rng.normal(size=(n, clean.size))
    return clean[None, :] + noise / snr


def _build(quick: bool, rng):
    """Per radius: total and translation-only PFGSignals plus per-voxel truth."""
    scenes, snrs, n = _grid(quick)
    groups = {}
    for u2, w2, r in scenes:
        for sd in LOG_SD:
            tot = heterogeneous_signal(P64, VELOCITY, u2, r, w2, sd)
            tra = heterogeneous_signal(P64, VELOCITY, u2, r, 0.0, sd)
            for snr in snrs:
                g = groups.setdefault(r, {"tot": [], "tra": [], "u2": [], "w2": [], "sd": [],
                                          "snr": []})
                g["tot"].append(_noisy(tot, snr, n, rng))
                g["tra"].append(_noisy(tra, snr, n, rng))
                for key, val in (("u2", u2), ("w2", w2), ("sd", sd), ("snr", snr)):
                    g[key].append(np.full(n, val))
    out = []
    for r, g in groups.items():
        arr = {k: np.concatenate(v) for k, v in g.items()}
        pos = np.arange(len(arr["u2"])) * SPACING
        attrs = {"particle_radius_m": r}
        arr["total"] = PFGSignal(signal=arr.pop("tot"), p=P64, position=pos, attrs=attrs)
        arr["trans"] = PFGSignal(signal=arr.pop("tra"), p=P64, position=pos, attrs=attrs)
        arr["radius"] = r
        arr["k2"] = arr["u2"] + 0.4 * r**2 * arr["w2"]
        out.append(arr)
    return out, len(scenes), snrs, n


def _timed(func):
    start = time.perf_counter()
    value = func()
    return value, time.perf_counter() - start


def _joint_would_be_ok(prof, radius):
    """``ok`` of the joint fit under homogeneous_translation=True (process's rule, see notes)."""
    other = np.array([all(f in ("ok", "unseparated") for f in s.split(";")) for s in prof.flag])
    u, w, w_err = prof.translational_variance, prof.omega_variance, prof.omega_variance_err
    corr = prof.u_omega_correlation
    with np.errstate(invalid="ignore"):
        good = (np.isfinite(u) & np.isfinite(w) & (u >= 0) & (w >= 0) & (np.abs(corr) <= 0.99)
                & (0.4 * radius**2 * w_err <= np.abs(prof.variance)))
    return other & good


def _heterogeneous(quick: bool) -> dict:
    rng = np.random.default_rng(13)
    groups, n_scene, snrs, n = _build(quick, rng)
    keys = ("est", "err", "truth", "flagged", "sd", "snr", "u_est", "u_truth", "would_ok")
    acc = {route: {k: [] for k in keys} for route in ROUTES}
    seconds = dict.fromkeys(ROUTES, 0.0)
    kurt = {k: [] for k in ("est", "err", "sd", "snr", "order")}
    for g in groups:
        tot, tra, r = g["total"], g["trans"], g["radius"]
        tprof = TranslationalProfile(tot.position, g["u2"], np.zeros_like(g["u2"]),
                                     source="known <u^2>")
        calls = {
            "gaussian": lambda tot=tot: process(tot, model="gaussian"),
            "parabola": lambda tot=tot: process(tot, model="parabola", p_max=PARABOLA_P_MAX),
            "cumulant": lambda tot=tot: process(tot, model="cumulant"),
            "ratio": lambda tot=tot, tra=tra: process(tot, translational=tra),
            "ratio/Rot": lambda tot=tot, tra=tra: process(tot, model="rotation",
                                                          translational=tra),
            "DEM": lambda tot=tot, tp=tprof: process(tot, translational=tp),
            "joint": lambda tot=tot: process(tot, model="rotation", joint=True),
        }
        for route, call in calls.items():
            prof, dt = _timed(call)
            seconds[route] += dt
            a = acc[route]
            if route in KAPPA_ROUTES:
                a["est"].append(prof.variance)
                a["err"].append(prof.variance_err)
                a["truth"].append(g["k2"])
            else:
                a["est"].append(prof.omega_variance)
                a["err"].append(prof.omega_variance_err)
                a["truth"].append(g["w2"])
            a["flagged"].append(prof.flag != "ok")
            a["sd"].append(g["sd"])
            a["snr"].append(g["snr"])
            u = prof.translational_variance
            nan = np.full(len(g["u2"]), np.nan)
            a["u_est"].append(u if u is not None and route != "DEM" else nan)
            a["u_truth"].append(g["u2"])
            a["would_ok"].append(_joint_would_be_ok(prof, r) if route == "joint"
                                 else np.zeros(len(g["u2"]), bool))
        kp = process(tra)
        kurt["est"].append(kp.kurtosis)
        kurt["err"].append(kp.kurtosis_err)
        kurt["order"].append(kp.cumulant_order)
        kurt["sd"].append(g["sd"])
        kurt["snr"].append(g["snr"])
    n_vox = sum(len(g["u2"]) for g in groups)
    acc = {route: {k: np.concatenate(v) for k, v in a.items()} for route, a in acc.items()}
    kurt = {k: np.concatenate(v) for k, v in kurt.items()}
    rates = {route: n_vox / s for route, s in seconds.items()}
    return {"acc": acc, "kurt": kurt, "rates": rates, "n_scene": n_scene, "snrs": snrs,
            "n_real": n, "n_vox": n_vox}


def _stats(est, err, truth):
    fin = np.isfinite(est)
    rel = est[fin] / truth[fin] - 1
    zok = fin & np.isfinite(err) & (err > 0)
    z = (est[zok] - truth[zok]) / err[zok]
    nan = float("nan")
    return {"bias": float(np.median(rel)) if rel.size else nan,
            "abs_rel": float(np.median(np.abs(rel))) if rel.size else nan,
            "z_mean": float(np.mean(z)) if z.size else nan,
            "z_sd": float(np.std(z)) if z.size else nan,
            "rel_err": float(np.median(err[zok] / truth[zok])) if z.size else nan,
            "finite": float(np.mean(fin))}


def _het_rows(het):
    rows, plot = [], {}
    for route in ROUTES:
        a = het["acc"][route]
        for sd in LOG_SD:
            sel = a["sd"] == sd
            st = _stats(a["est"][sel], a["err"][sel], a["truth"][sel])
            plot[(route, sd)] = st
            u_fin = np.isfinite(a["u_est"][sel])
            u_rel = a["u_est"][sel][u_fin] / a["u_truth"][sel][u_fin] - 1
            u_bias = f"{100 * np.median(u_rel):+.1f} %" if u_fin.any() else ""
            flagged = f"{100 * np.mean(a['flagged'][sel]):.0f} %"
            ok = (f"{100 * np.mean(~a['flagged'][sel]):.0f} % / "
                  f"{100 * np.mean(a['would_ok'][sel]):.0f} %") if route == "joint" else ""
            rows.append([route, "κ₂" if route in KAPPA_ROUTES else "⟨ω²⟩", f"{sd:g}",
                         f"{100 * st['bias']:+.1f} %", f"{100 * st['abs_rel']:.1f} %",
                         f"{st['z_mean']:+.2f}", f"{st['z_sd']:.2f}",
                         f"{100 * st['rel_err']:.1f} %", flagged,
                         f"{100 * (1 - st['finite']):.0f} %", u_bias, ok,
                         fmt(het["rates"][route]) if sd == LOG_SD[0] else ""])
    return rows, plot


def _kurt_rows(het):
    k = het["kurt"]
    rows = []
    for sd in LOG_SD:
        truth = 3 * (np.exp(sd**2) - 1)
        for snr in het["snrs"]:
            sel = (k["sd"] == sd) & (k["snr"] == snr)
            est, err = k["est"][sel], k["err"][sel]
            fin = np.isfinite(est) & np.isfinite(err) & (err > 0)
            z = (est[fin] - truth) / err[fin]
            rows.append([f"{sd:g}", f"{snr:g}", f"{truth:.2f}", f"{np.median(est[fin]):.2f}",
                         f"{np.median(err[fin]):.2f}", f"{np.mean(z):+.2f}", f"{np.std(z):.2f}",
                         f"{100 * np.mean(k['order'][sel] >= 2):.0f} %"])
    return rows


# --------------------------------------------------------------------------- DEM scenes
def _low_p_cumulants(sig: PFGSignal):
    """kappa_2 from ln|S| = c0 - k2 p^2/2 + c4 p^4 and v from the unwrapped phase, |p| <= LOW_P."""
    order = np.argsort(sig.p)
    p, s = sig.p[order], sig.signal[:, order]
    use = np.abs(p) <= LOW_P
    p, s = p[use], s[:, use]
    with np.errstate(divide="ignore", invalid="ignore"):
        y = np.log(np.abs(s))
    x = np.stack([np.ones_like(p), p**2, p**4], axis=1)
    fin = np.all(np.isfinite(y), axis=1)
    k2 = np.full(sig.n_voxel, np.nan)
    v = np.full(sig.n_voxel, np.nan)
    if fin.any():
        coef = np.linalg.lstsq(x, y[fin].T, rcond=None)[0]
        k2[fin] = -2 * coef[1]
        mid = np.argmin(np.abs(p))
        phase = np.angle(s[fin] * np.conj(s[fin, mid:mid + 1]))
        # unwrap outwards from the smallest |p|, both directions
        phase = np.concatenate([np.unwrap(phase[:, :mid + 1][:, ::-1], axis=1)[:, ::-1][:, :-1],
                                np.unwrap(phase[:, mid:], axis=1)], axis=1)
        xp = np.stack([np.ones_like(p), p, p**3], axis=1)
        v[fin] = np.linalg.lstsq(xp, phase.T, rcond=None)[0][1]
    return k2, v


def _rel(a, b):
    return a / b - 1


def _summ(rel):
    rel = rel[np.isfinite(rel)]
    if not rel.size:
        return "n/a"
    return (f"{100 * np.median(rel):+.1f} / {100 * np.median(np.abs(rel)):.1f} % / "
            f"{100 * np.mean(np.abs(rel) <= 0.1):.0f} %")


def _dem(quick: bool) -> dict:
    omega_rows, kappa_rows, seconds, n_done = [], [], 0.0, 0
    for scene in DEM_SCENES:
        d = SCENES_DIR / scene
        dem = pd.read_csv(d / "dem_profile.csv")
        sig = {c: read_signal(d / f"simulated_{c}.h5") for c in ("translation", "rotation", "both")}
        sig["experiment"] = read_signal(d / "experiment.h5")
        r = float(sig["both"].attrs["particle_radius_m"])
        scale = 0.4 * r**2
        good = ((dem["flag"].astype(str).str.strip() == "ok")
                & (dem["n_particles_eff"] >= MIN_N_EFF)).to_numpy()
        if not np.allclose(dem["position_mm"].to_numpy() * 1e-3, sig["both"].position, atol=1e-9):
            raise RuntimeError(f"{scene}: DEM and signal positions differ")
        w_dem = dem["omega_variance_rad2_per_s2"].to_numpy()
        w_rot = process(sig["rotation"]).variance / scale
        mask = good & np.isfinite(w_rot) & np.isfinite(w_dem)
        csv = d / "dem_profile.csv"
        trans = sig["translation"]
        calls = [
            ("simulated_both", "ratio", lambda s=sig["both"], t=trans: process(s, translational=t)),
            ("simulated_both", "ratio/Rot", lambda s=sig["both"], t=trans:
             process(s, model="rotation", translational=t)),
            ("simulated_both", "DEM", lambda s=sig["both"], c=csv: process(s, translational=c)),
            ("simulated_both", "joint", lambda s=sig["both"]:
             process(s, model="rotation", joint=True)),
            ("experiment", "DEM", lambda s=sig["experiment"], c=csv: process(s, translational=c)),
            ("experiment", "joint", lambda s=sig["experiment"]:
             process(s, model="rotation", joint=True)),
        ]
        for case, route, call in calls:
            prof, dt = _timed(call)
            seconds += dt
            n_done += prof.n_voxel
            w = prof.omega_variance
            ok = f"{int(np.sum(prof.flag[mask] == 'ok'))}/{int(mask.sum())}"
            omega_rows.append([scene, case, route, _summ(_rel(w[mask], w_rot[mask])),
                               _summ(_rel(w[mask], w_dem[mask])), ok])
        low_p = {case: _low_p_cumulants(sig[case])
                 for case in ("translation", "rotation", "both", "experiment")}
        for case in ("translation", "rotation", "both", "experiment"):
            # a noisy voxel's own low-p fit scatters by tens of %: the experiment's kappa_2 is
            # compared with the noise-free case-3 reference (same scene, Delta 3.5 not 3 ms)
            k2_ref = low_p["both" if case == "experiment" else case][0]
            v_ref = low_p[case][1]
            cells = []
            for route, kw in (("gaussian", {"model": "gaussian"}),
                              ("parabola", {"model": "parabola", "p_max": PARABOLA_P_MAX}),
                              ("cumulant", {"model": "cumulant"}),
                              ("joint", {"model": "rotation", "joint": True})):
                if case == "rotation" and route == "joint":
                    kw = {"model": "rotation"}  # rotation-only file: <u^2> = 0 by the file's case
                prof, dt = _timed(lambda kw=kw, s=sig[case]: process(s, **kw))
                seconds += dt
                n_done += prof.n_voxel
                cells.append(_summ(_rel(prof.variance[mask], k2_ref[mask])))
                if route == "cumulant":
                    dv = np.abs(prof.velocity[mask] - v_ref[mask])
            kappa_rows.append([scene, case, *cells, f"{1e3 * np.nanmedian(dv):.3f}"])
    return {"omega": omega_rows, "kappa": kappa_rows, "rate": n_done / seconds}


# --------------------------------------------------------------------------- speed
def _speed(quick: bool) -> dict:
    rng = np.random.default_rng(5)
    clean = heterogeneous_signal(P64, VELOCITY, 20e-6, 3e-4, 1000.0, 1.0)
    sig = PFGSignal(signal=_noisy(clean, 300.0, 512, rng), p=P64,
                    position=np.arange(512) * SPACING, attrs={"particle_radius_m": 3e-4})
    funcs = [lambda: process(sig, model="gaussian"), lambda: process(sig, model="cumulant"),
             lambda: process(sig, model="rotation", joint=True)]
    t = best_times(funcs, repeat=1 if quick else 3)
    return {name: 512 / ti for name, ti in zip(("gaussian", "cumulant", "joint"), t, strict=True)}


def _plot(plot):
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    colors = plt.cm.tab10(np.arange(len(ROUTES)))
    for route, color in zip(ROUTES, colors, strict=True):
        marker = "-o" if route in KAPPA_ROUTES else "--s"
        what = "κ₂" if route in KAPPA_ROUTES else "ω²"
        axes[0].plot(LOG_SD, [100 * plot[(route, sd)]["bias"] for sd in LOG_SD], marker,
                     color=color, ms=4, label=f"{route} ({what})")
        axes[1].plot(LOG_SD, [plot[(route, sd)]["z_sd"] for sd in LOG_SD], marker, color=color,
                     ms=4)
    axes[0].axhline(0, color="k", lw=0.8)
    axes[1].axhline(1, color="k", lw=0.8)
    axes[0].set(xlabel="log-sd of agitation τ", ylabel="median relative error (%)",
                title="bias on heterogeneous scenes (pooled)")
    axes[0].set_yscale("symlog", linthresh=10.0)  # the joint fit's bias is 10x the others
    axes[1].set(xlabel="log-sd of agitation τ", ylabel="sd of z = (est − truth)/err",
                yscale="log", title="error-bar calibration")
    axes[0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return save_figure(fig, "accuracy.png")


def run(quick: bool = False) -> str:
    """Measure, print the tables, write ``results/accuracy.png``; return Markdown."""
    het = _heterogeneous(quick)
    dem = _dem(quick)
    speed = _speed(quick)
    rows, plot = _het_rows(het)
    image = _plot(plot)
    het_table = markdown_table(
        ["route", "estimate", "log-sd", "bias", "med |rel. error|", "z mean", "z sd",
         "med err/truth", "flagged", "NaN", "⟨u²⟩ bias", "ok / ok if homog.", "voxels/s"], rows,
        align="lllrrrrrrrrrr")
    kurt_table = markdown_table(
        ["log-sd", "S0/σ", "true excess kurtosis", "median recovered", "median error", "z mean",
         "z sd", "order ≥ 2 chosen"], _kurt_rows(het), align="llrrrrrr")
    omega_table = markdown_table(
        ["scene", "signal", "route", "⟨ω²⟩ vs rotation-only κ₂/(0.4R²)", "⟨ω²⟩ vs DEM average",
         "ok"], dem["omega"], align="llllll")
    kappa_table = markdown_table(
        ["scene", "case", *KAPPA_ROUTES, "joint (sum)", "cumulant |Δv| (mm/s)"], dem["kappa"],
        align="llllllr")
    speed_table = markdown_table(
        ["model (512 voxels x 64 p, log-sd 1, S0/σ 300)", "voxels/s"],
        [[k, fmt(v)] for k, v in speed.items()] + [["gaussian / cumulant speed ratio",
                                                    f"{speed['gaussian'] / speed['cumulant']:.2f}"],
                                                   ["cumulant / joint speed ratio",
                                                    f"{speed['cumulant'] / speed['joint']:.1f}"]],
        align="lr")
    design = (f"{het['n_scene']} scenes (⟨u²⟩, ⟨ω²⟩, R) x log-sd {', '.join(map(str, LOG_SD))} x "
              f"S0/σ {', '.join(f'{s:g}' for s in het['snrs'])} x {het['n_real']} noise "
              f"realisations = {het['n_vox']} voxels per route; log-sd 0 is the homogeneous "
              "Gaussian scene (a), the rest heterogeneous (b).")
    legend = ("ratio: translational= the translation-only signal, default model (κ₂ "
              "difference); ratio/Rot: the same with model='rotation' (S_total/S_trans fitted "
              "with the exact Rot); DEM: translational= the known ⟨u²⟩ (TranslationalProfile). "
              "bias: median (est/truth − 1); med |rel. error|: median |est/truth − 1| (the issue's "
              "accuracy measure); med err/truth: the median error bar, relative; "
              "z = (est − truth)/err over finite values; flagged: "
              "flag ≠ ok; NaN: no estimate; ⟨u²⟩ bias: the route's translational_variance; ok if "
              "homog.: joint voxels that would be ok with homogeneous_translation=True.")
    dem_note = ("Cells: median signed / median |rel. diff| / fraction within 10 %, in voxels with "
                f"DEM flag ok and n_eff ≥ {MIN_N_EFF:g}; ok: voxels flagged ok among them. "
                "Rotation-only reference: process(simulated_rotation.h5).variance / (0.4 R²), "
                "cumulant model.")
    kappa_note = (f"κ₂ of each signal against the independent low-p cumulant (ln|S| and unwrapped "
                  f"phase, |p| ≤ {LOW_P:g} s/m, least squares here); cells as above. "
                  "experiment.h5 (Δ = 3 ms, no p = 0 sample, S0/σ = 150): against the "
                  "noise-free simulated_both reference (Δ = 3.5 ms), since one noisy voxel's own "
                  "low-p fit scatters by tens of %; its |Δv| is against its own phase fit.")
    print(design, legend, "", het_table, "", kurt_table, "", omega_table, dem_note, "",
          kappa_table, kappa_note, "", speed_table, sep="\n")
    return "\n\n".join([
        "## Accuracy on realistic scenes",
        "Every variance route of process() on homogeneous and heterogeneous (lognormal agitation, "
        "SPEC §8) ensemble signals with known truth, and on the bundled DEM scenes. " + design,
        legend, het_table,
        "Excess kurtosis of the translation-only heterogeneous signals (cumulant model):",
        kurt_table,
        "DEM scenes, ⟨ω²⟩ per route:", omega_table, dem_note,
        "DEM scenes, κ₂ per model:", kappa_table, kappa_note,
        "Speed, same run:", speed_table, f"![accuracy]({image.name})"])


if __name__ == "__main__":  # pragma: no cover
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    run(quick=parser.parse_args().quick)
