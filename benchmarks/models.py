"""Signal models: speed against error, truth from mpmath computed in the same run.

Isotropic rotation: the paper's Eq. 12 series at orders 2-40, the truncated
Eq. 13 and the exact closed form, on 200 x^2 values log-spaced 1e-6..1e8,
against mpmath's 1F1(1; 5/2; -x^2). Anisotropic rotation: the exact integral at
several quadrature node counts (and the order-40 series) on a grid of
(x_z^2, x_y^2) pairs including one variance zero, against mpmath quadrature of
SPEC's Bessel-I0 integral. Also the exact isotropic form's cost relative to
``np.exp`` on the same 1e6-element array (target: at most 10x).

Run alone with ``python -m benchmarks.models [--quick]``.
"""

from __future__ import annotations

import argparse

import mpmath as mp
import numpy as np
from scipy import special
from tqdm import tqdm

from granmri_core.signal import models

from ._common import best_time, best_times, fmt, markdown_table, pyplot, save_figure

__all__ = ["run"]

ISO_X2 = np.logspace(-6, 8, 200)
SERIES_ORDERS = (2, 4, 10, 20, 40)
ANISO_NODES = (24, 48, 96, 168, 240)
ISO_TARGET, ANISO_TARGET = 1e-12, 1e-10
EXP_RATIO_TARGET = 10.0
_VALID_TOL = 1e-6  # "valid up to": first x^2 where the error exceeds this


def _mp_iso(c: float) -> float:
    with mp.workdps(30):
        return float(mp.hyp1f1(1, mp.mpf(5) / 2, -mp.mpf(c)))


def _mp_aniso(a: float, b: float) -> float:
    """(3/2) int_0^1 sqrt(1-u) exp(-u(a+b)/2) I0(u(a-b)/2) du, overflow-free, with breakpoints."""
    with mp.workdps(20):
        a, b = mp.mpf(a), mp.mpf(b)
        big, small = max(a, b), min(a, b)
        half = (big - small) / 2

        def integrand(u):
            z = u * half
            return mp.sqrt(1 - u) * mp.exp(-u * small - z) * mp.besseli(0, z)

        points = {mp.mpf(0), mp.mpf(1)}
        for scale in (big, small):
            if scale > 0:
                u = 1 / scale
                while u < 1:
                    points.add(u)
                    u *= 16
        return float(mp.mpf(3) / 2 * mp.quad(integrand, sorted(points)))


def _aniso_pairs(quick: bool) -> np.ndarray:
    """(a, b) = (x_z^2, x_y^2) with a > b, b = 0 included, plus near-isotropic pairs."""
    values = np.concatenate([[0.0], np.logspace(-6, 8, 8 if quick else 15)])
    pairs = [(a, b) for a in values for b in values if a > b]
    centres = (1e-3, 1.0, 1e3, 1e6) if quick else (1e-3, 0.3, 1.0, 30.0, 1e3, 1e6, 1e8)
    ratios = (1 + 1e-6, 2.0) if quick else (1 + 1e-9, 1 + 1e-6, 1.01, 2.0, 10.0)
    pairs += [(c * r, c) for c in centres for r in ratios]
    return np.array(pairs)


def _first_invalid(x2: np.ndarray, err: np.ndarray) -> str:
    order = np.argsort(x2)
    bad = np.nonzero(err[order] > _VALID_TOL)[0]
    return "never" if bad.size == 0 else fmt(x2[order][bad[0]], 2)


def _measure(name, family, func, args_full, args_time, truth, x2, n_time):
    with np.errstate(all="ignore"):  # the paper's series overflows by design
        got = func(*args_full)
    err = np.abs(got - truth) / np.abs(truth)
    err = np.where(np.isfinite(err), err, np.inf)
    per_eval = best_time(lambda: func(*args_time), repeat=5) / n_time
    small = x2 <= 1.0
    return {"method": name, "family": family, "time": per_eval, "rate": 1.0 / per_eval,
            "err": float(err.max()), "err_small": float(err[small].max()),
            "valid": _first_invalid(x2, err)}


def _isotropic_rows(quick: bool, truth: np.ndarray) -> list[dict]:
    n_time = 20_000 if quick else 200_000
    tiled = np.resize(ISO_X2, n_time)
    rows = []
    for order in SERIES_ORDERS:
        rows.append(_measure(
            f"series Eq. 12, m = {order}", "isotropic",
            lambda c, m=order: models.rotation_series(1.0, 1.0, 2 * c, order=m),
            (ISO_X2,), (tiled,), truth, ISO_X2, n_time))
    rows.append(_measure("truncated Eq. 13", "isotropic",
                         lambda c: models.rotation_truncated(1.0, 1.0, 2 * c),
                         (ISO_X2,), (tiled,), truth, ISO_X2, n_time))
    rows.append(_measure("exact closed form", "isotropic",
                         lambda c: models.rotation_attenuation(1.0, 1.0, 2 * c),
                         (ISO_X2,), (tiled,), truth, ISO_X2, n_time))
    return rows


def _anisotropic_rows(quick: bool, pairs: np.ndarray, truth: np.ndarray) -> list[dict]:
    n_time = 2_000 if quick else 20_000
    a_all, b_all = pairs.T
    a_t, b_t = np.resize(a_all, n_time), np.resize(b_all, n_time)
    x2 = np.maximum(a_all, b_all)
    rows = []
    for n in ANISO_NODES:
        rows.append(_measure(
            f"exact integral, {n} nodes", "anisotropic",
            lambda a, b, n=n: models.rotation_attenuation(1.0, 1.0, 2 * b, 2 * a, n_nodes=n),
            (a_all, b_all), (a_t, b_t), truth, x2, n_time))
    rows.append(_measure(
        "series Eq. 12, m = 40", "anisotropic",
        lambda a, b: models.rotation_series(1.0, 1.0, 2 * b, 2 * a, order=40),
        (a_all, b_all), (a_t, b_t), truth, x2, n_time))
    return rows


def _exp_ratio() -> dict[str, float]:
    """Exact isotropic form against np.exp on the same 1e6-element arrays."""
    c_log = np.logspace(-6, 8, 1_000_000)
    c_band = np.random.default_rng(0).uniform(0.5, 30.0, 1_000_000)
    out = {}
    x_band = np.sqrt(c_band)
    for label, c in (("log", c_log), ("band", c_band)):
        w2 = 2.0 * c
        funcs = [lambda w2=w2: models.rotation_attenuation(1.0, 1.0, w2), lambda c=c: np.exp(-c)]
        if label == "band":
            funcs.append(lambda: special.dawsn(x_band))
        times = best_times(funcs, repeat=9)
        out[f"{label}_model"], out[f"{label}_exp"] = times[:2]
        if label == "band":
            out["band_dawsn"] = times[2]
    return out


def _short_label(method: str) -> str:
    return (method.replace("series Eq. 12, ", "").replace("exact integral, ", "n=")
            .replace(" nodes", "").replace("truncated ", "").replace("m = ", "m=")
            .replace("exact closed form", "exact"))


def _plot(rows: list[dict]) -> str:
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.8), sharex=True, sharey=True)
    for ax, key, title in ((axes[0], "err", "all x² (1e-6 .. 1e8)"),
                           (axes[1], "err_small", "x² ≤ 1 only")):
        for row in rows:
            iso = row["family"] == "isotropic"
            err = min(max(row[key], 1e-17), 1e3)
            ax.scatter(row["time"], err, marker="o" if iso else "s",
                       color="tab:blue" if iso else "tab:orange")
            ax.annotate(_short_label(row["method"]), (row["time"], err), fontsize=7,
                        xytext=(3, 4), textcoords="offset points",
                        rotation=35 if err >= 1e3 else 0)
        ax.axhline(ISO_TARGET, color="tab:blue", lw=0.8, ls="--", label="isotropic target")
        ax.axhline(ANISO_TARGET, color="tab:orange", lw=0.8, ls="--", label="anisotropic target")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(1e-17, 1e6)
        ax.set_xlabel("time per evaluation (s)")
        ax.set_title(title, fontsize=10)
    axes[0].set_ylabel("max relative error vs mpmath (clipped at 1e3)")
    axes[1].legend(loc="upper right", fontsize=8)
    fig.suptitle("Rotational attenuation: speed against error "
                 "(circles isotropic, squares anisotropic; m: series order, n: nodes)",
                 fontsize=10)
    save_figure(fig, "models.png")
    return "models.png"


def run(quick: bool = False) -> str:
    """Measure, print the table, write ``results/models.png``; return a Markdown section."""
    iso_truth = np.array([_mp_iso(c) for c in ISO_X2])
    pairs = _aniso_pairs(quick)
    aniso_truth = np.array([_mp_aniso(a, b) for a, b in
                            tqdm(pairs, desc="mpmath anisotropic truth", disable=None)])
    rows = _isotropic_rows(quick, iso_truth) + _anisotropic_rows(quick, pairs, aniso_truth)
    ratio = _exp_ratio()
    image = _plot(rows)

    def target(row):
        goal = ISO_TARGET if row["family"] == "isotropic" else ANISO_TARGET
        return "yes" if row["err"] <= goal else "no"

    table = markdown_table(
        ["method", "family", "evals/s", "time/eval (s)", "max rel err", "max rel err (x² ≤ 1)",
         f"err > {_VALID_TOL:g} from x² =", "meets target"],
        [[r["method"], r["family"], fmt(r["rate"]), fmt(r["time"]), fmt(r["err"]),
          fmt(r["err_small"]), r["valid"], target(r)] for r in rows],
        align="llrrrrrc")
    log_ratio = ratio["log_model"] / ratio["log_exp"]
    band_ratio = ratio["band_model"] / ratio["band_exp"]
    exp_table = markdown_table(
        ["array (1e6 elements)", "exact Rot (ms)", "np.exp (ms)", "ratio", "target"],
        [["x² log-spaced 1e-6..1e8", fmt(1e3 * ratio["log_model"]), fmt(1e3 * ratio["log_exp"]),
          f"{log_ratio:.1f}x", "yes" if log_ratio <= EXP_RATIO_TARGET else "no"],
         ["x² uniform in [0.5, 30] (Dawson-bound)", fmt(1e3 * ratio["band_model"]),
          fmt(1e3 * ratio["band_exp"]), f"{band_ratio:.1f}x",
          f"(scipy dawsn alone: {ratio['band_dawsn'] / ratio['band_exp']:.1f}x)"]],
        align="lrrrl")
    print(table)
    print()
    print(exp_table)
    return "\n".join([
        "## Signal models: speed against error",
        "",
        f"Isotropic: {ISO_X2.size} values of x² = p²R²⟨ω²⟩/2 log-spaced 1e-6..1e8, truth "
        "mpmath 1F1(1; 5/2; -x²). Anisotropic: "
        f"{len(pairs)} pairs (x_z², x_y²) with one variance zero, both large, and near-isotropic "
        "ratios, truth mpmath quadrature of SPEC's Bessel-I0 integral. Targets: relative error "
        f"≤ {ISO_TARGET:g} (isotropic), ≤ {ANISO_TARGET:g} (anisotropic). Timing arrays: the "
        "sets tiled to "
        f"{20_000 if quick else 200_000} (isotropic) and {2_000 if quick else 20_000} "
        "(anisotropic) elements; x² of anisotropic rows is the larger one. "
        f"Default anisotropic node count: {models.DEFAULT_ANISOTROPIC_NODES}.",
        "",
        table,
        "",
        "Cost of the exact isotropic form relative to `np.exp` on the same array "
        f"(target ≤ {EXP_RATIO_TARGET:g}x on the log-spaced set; the [0.5, 30] band is where "
        "`scipy.special.dawsn` itself is slowest):",
        "",
        exp_table,
        "",
        f"![error against time per evaluation]({image})",
        "",
    ])


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m benchmarks.models")
    parser.add_argument("--quick", action="store_true")
    run(parser.parse_args().quick)
