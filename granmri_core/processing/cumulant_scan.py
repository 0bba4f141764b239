"""The cumulant estimator of :func:`granmri_core.process` (``model="cumulant"``, the default).

Per voxel and per nested window |p| <= p_max of the scan grid, all at once:

1. the unwrapped phase is fitted with b0 + k1 p - k3 p^3/6 (odd cumulants), and the signal is
   phase-corrected with that polynomial, so a mixture's non-linear phase neither leaks into the
   attenuation nor counts as noise;
2. the corrected real part is fitted with exp(-k2 p^2/2 + ...) to orders 1 (Gaussian), 2 (+k4)
   and 3 (+k6) (:func:`granmri_core.signal.cumulants.fit_even`).

Window and order rule (truncation error counted): order K in window j is *admissible* when the
next order does not move k2 beyond its noise, |k2[K+1] - k2[K]| <= n_sigma sd + rel_tol |k2|,
with sd^2 = err[K+1]^2 - err[K]^2 (nested fits: the variance of the difference is the difference
of the variances), in every window of the unbroken run from the smallest. Its uncertainty is
sqrt(err^2 + t^2) with the truncation part t^2 = max(d^2 - sd^2, 0), d the next order's shift
(an unbiased estimate of the squared systematic). Among the admissible (order, window) pairs,
orders 1 and 2, the one with the smallest total uncertainty is chosen per voxel; so a voxel whose
data show no kurtosis is fitted as a Gaussian in a wide window, a heterogeneous one with k4 in a
window where k6 does not matter. The choice is recorded per voxel (``order``, ``p_max``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..signal.cumulants import excess_kurtosis, fit_even, fit_odd
from ..signal.fitting import plateau_index

__all__ = ["CumulantScan", "scan_cumulants", "ORDERS"]

#: Even orders the rule chooses from (the third is only the check of the second).
ORDERS = (1, 2)
_BLOCK = 2**19
_FULL_SHIFT = True
_PLATEAU = True


@dataclass(frozen=True)
class CumulantScan:
    """Chosen-window cumulant estimates per voxel (arrays (n,), scans (n, n_window)).

    Attributes
    ----------
    k2, k2_err, k2_stat_err, k2_trunc_err : ndarray
        Second cumulant (m^2/s^2), total, statistical and truncation uncertainty.
    order : ndarray of int
        Even order chosen (1: Gaussian, 2: with k4); 0 where nothing could be fitted.
    index : ndarray of int
        Chosen window.
    admissible : ndarray of bool
        A window/order passed the truncation test (False: smallest window, flagged).
    kurtosis, kurtosis_err : ndarray
        Excess kurtosis k4/k2^2 of the order-2 fit in the widest admissible order-2 window.
    k1, k1_err : ndarray
        First cumulant (mean spin velocity, m/s) in the chosen window.
    k1_nonlinear : ndarray of bool
        The cubic phase term moved k1 significantly (reported k1 is from the cubic fit).
    offset : ndarray
        Phase offset b0, rad, of the chosen window.
    k3 : ndarray
        Third cumulant of the chosen window's cubic phase fit, m^3/s^3.
    amplitude, chi2, dof : ndarray
        Of the chosen even fit.
    ok : ndarray of bool
    scan_k2, scan_err : ndarray, shape (n, n_window)
        k2 and its total uncertainty per window for the chosen order.
    """

    k2: np.ndarray
    k2_err: np.ndarray
    k2_stat_err: np.ndarray
    k2_trunc_err: np.ndarray
    order: np.ndarray
    index: np.ndarray
    admissible: np.ndarray
    kurtosis: np.ndarray
    kurtosis_err: np.ndarray
    k1: np.ndarray
    k1_err: np.ndarray
    k1_nonlinear: np.ndarray
    offset: np.ndarray
    k3: np.ndarray
    amplitude: np.ndarray
    chi2: np.ndarray
    dof: np.ndarray
    ok: np.ndarray
    scan_k2: np.ndarray
    scan_err: np.ndarray


def _window_fits(p, data, s0, weight, phase, phase_w, masks):
    """Odd and even fits of every window for a block of curves: dict of (m, n_w) arrays."""
    m, n_u = data.shape
    n_w = masks.shape[0]
    rep = (m * n_w, n_u)
    pw = (phase_w[:, None, :] * masks[None]).reshape(rep)
    ph = np.broadcast_to(phase[:, None, :], (m, n_w, n_u)).reshape(rep)
    odd2 = fit_odd(p, ph, pw, 2)
    odd1 = fit_odd(p, ph, pw, 1)
    use2 = odd2.ok & (odd2.dof >= 1)
    b0 = np.where(use2, odd2.offset, odd1.offset)
    k1 = np.where(use2, odd2.k1, odd1.k1)
    k3 = np.where(use2, odd2.k3, 0.0)
    k3 = np.where(np.isfinite(k3), k3, 0.0)
    model_phase = b0[:, None] + k1[:, None] * p - k3[:, None] * p**3 / 6.0
    dat = np.broadcast_to(data[:, None, :], (m, n_w, n_u)).reshape(rep)
    with np.errstate(invalid="ignore", divide="ignore"):
        y = np.real(dat * np.exp(-1j * model_phase)) / np.repeat(s0, n_w)[:, None]
    w = (weight[:, None, :] * masks[None]).reshape(rep)
    out = {"odd1": odd1, "odd2": odd2, "b0": b0, "k3": k3}
    for order in (1, 2, 3):
        out[order] = fit_even(p, y, w, order)
    return out


def scan_cumulants(p, data, s0, weight, phase, phase_weight, grid, *, n_sigma: float = 3.0,
                   rel_tol: float = 1e-3, fixed_index: int | None = None) -> CumulantScan:
    """Cumulant fits in every window of ``grid`` and the per-voxel choice (module notes).

    Parameters
    ----------
    p : ndarray, shape (n_u,)
        Sorted unique p, s/m.
    data : ndarray, complex, shape (n, n_u)
        Signal (signal units).
    s0 : ndarray, shape (n,)
        S0 per curve (signal units).
    weight : ndarray, shape (n, n_u)
        Inverse variances of the normalised real part (mult S0^2 / sigma^2).
    phase : ndarray, shape (n, n_u)
        Unwrapped phase, rad.
    phase_weight : ndarray, shape (n, n_u)
        Inverse variances of the phase (0 for points below the SNR threshold).
    grid : ndarray, shape (n_window,)
        Ascending window half-widths, s/m.
    n_sigma, rel_tol : float
        Truncation test thresholds.
    fixed_index : int, optional
        Use this window for every voxel (orders still chosen by the rule).

    Returns
    -------
    CumulantScan
    """
    n, n_u = data.shape
    n_w = len(grid)
    masks = (np.abs(p)[None, :] <= grid[:, None] * (1 + 1e-12)).astype(np.float64)
    fields = ("k2", "k2_err", "k4", "k4_err", "cov24", "amplitude", "chi2", "dof", "ok")
    ev = {o: {f: np.full((n, n_w), np.nan) for f in fields} for o in (1, 2, 3)}
    odd = {f: np.full((n, n_w), np.nan) for f in ("b0", "k3", "k1_1", "e1_1", "k1_2", "e1_2",
                                                  "dof2")}
    block = max(1, _BLOCK // max(n_w * n_u, 1))
    for lo in range(0, n, block):
        sl = slice(lo, min(n, lo + block))
        m = sl.stop - lo
        res = _window_fits(p, data[sl], s0[sl], weight[sl], phase[sl], phase_weight[sl], masks)
        for o in (1, 2, 3):
            for f in fields:
                ev[o][f][sl] = getattr(res[o], f).reshape(m, n_w)
        odd["b0"][sl] = res["b0"].reshape(m, n_w)
        odd["k3"][sl] = res["k3"].reshape(m, n_w)
        odd["k1_1"][sl] = res["odd1"].k1.reshape(m, n_w)
        odd["e1_1"][sl] = res["odd1"].k1_err.reshape(m, n_w)
        odd["k1_2"][sl] = res["odd2"].k1.reshape(m, n_w)
        odd["e1_2"][sl] = res["odd2"].k1_err.reshape(m, n_w)
        odd["dof2"][sl] = res["odd2"].dof.reshape(m, n_w)

    def good(o):
        return (ev[o]["ok"] > 0) & (ev[o]["dof"] >= 1) & np.isfinite(ev[o]["k2"])

    total = {}
    run = {}
    stat = {}
    trunc = {}
    with np.errstate(invalid="ignore"):
        for o in ORDERS:
            k, e = ev[o]["k2"], ev[o]["k2_err"]
            kn, en = ev[o + 1]["k2"], ev[o + 1]["k2_err"]
            testable = good(o + 1)
            d = kn - k
            var_d = np.maximum(en**2 - e**2, 0.0)
            passed = np.abs(d) <= n_sigma * np.sqrt(var_d) + rel_tol * np.abs(k)
            t2 = np.where(testable, d**2 if _FULL_SHIFT else np.maximum(d**2 - var_d, 0.0), 0.0)
            acc = good(o) & (passed | ~testable)
            if _PLATEAU:
                _, consistent = plateau_index(k, e, n_sigma=n_sigma, rel_tol=rel_tol)
                acc &= consistent
            run[o] = np.cumprod(acc, axis=1).astype(bool)
            stat[o] = e
            trunc[o] = np.sqrt(t2)
            total[o] = np.sqrt(e**2 + t2)
    cand = np.stack([np.where(run[o], total[o], np.inf) for o in ORDERS])  # (n_o, n, n_w)
    if fixed_index is not None:
        keep = np.zeros(n_w, bool)
        keep[fixed_index] = True
        cand = np.where(keep[None, None, :], cand, np.inf)
    flat = cand.transpose(1, 0, 2).reshape(n, -1)
    best = np.argmin(flat, axis=1)
    admissible = np.isfinite(flat[np.arange(n), best])
    o_idx, index = np.divmod(best, n_w)
    order = np.asarray(ORDERS)[o_idx]
    # nothing admissible: the highest order in the smallest (or the fixed) window that fits
    fallback_o = ORDERS[-1]
    first_ok = np.argmax(good(fallback_o), axis=1) if fixed_index is None else \
        np.full(n, fixed_index)
    order = np.where(admissible, order, fallback_o)
    index = np.where(admissible, index, first_ok)
    rows = np.arange(n)

    def pick(table):
        return np.select([order == o for o in ORDERS], [table[o][rows, index] for o in ORDERS])

    k2 = pick({o: ev[o]["k2"] for o in ORDERS})
    stat_e = pick(stat)
    trunc_e = pick(trunc)
    tot_e = np.sqrt(stat_e**2 + trunc_e**2)
    ok = np.isfinite(k2) & np.isfinite(tot_e)
    amp = pick({o: ev[o]["amplitude"] for o in ORDERS})
    chi2 = pick({o: ev[o]["chi2"] for o in ORDERS})
    dof = pick({o: ev[o]["dof"] for o in ORDERS})
    order = np.where(ok, order, 0)
    # kurtosis: order-2 fit in the widest admissible order-2 window (else the chosen window)
    r2 = run[2]
    kwin = np.where(r2.any(axis=1), n_w - 1 - np.argmax(r2[:, ::-1], axis=1), index)
    kurt, kurt_e = excess_kurtosis(*(ev[2][f][rows, kwin] for f in ("k2", "k2_err", "k4",
                                                                   "k4_err", "cov24")))
    # first cumulant: the line unless the cubic term moves it beyond its noise
    k1a, e1a = odd["k1_1"][rows, index], odd["e1_1"][rows, index]
    k1b, e1b = odd["k1_2"][rows, index], odd["e1_2"][rows, index]
    with np.errstate(invalid="ignore"):
        var_d = np.maximum(e1b**2 - e1a**2, 0.0)
        shift = np.abs(k1b - k1a)
        cubic = (odd["dof2"][rows, index] >= 1) & np.isfinite(k1b) \
            & (shift > n_sigma * np.sqrt(var_d) + rel_tol * np.abs(k1a))
        t1 = np.where(np.isfinite(k1b) & ~cubic, np.sqrt(np.maximum(shift**2 - var_d, 0.0)), 0.0)
    k1 = np.where(cubic, k1b, k1a)
    k1_err = np.where(cubic, e1b, np.sqrt(e1a**2 + t1**2))
    scan_k2 = np.select([order[:, None] == o for o in ORDERS], [ev[o]["k2"] for o in ORDERS],
                        np.nan)
    scan_err = np.select([order[:, None] == o for o in ORDERS], [total[o] for o in ORDERS],
                         np.nan)
    nan_if = ~ok
    out = dict(k2=k2, k2_err=tot_e, k2_stat_err=stat_e, k2_trunc_err=trunc_e, kurtosis=kurt,
               kurtosis_err=kurt_e, k1=k1, k1_err=k1_err, amplitude=amp)
    for key in out:
        out[key] = np.where(nan_if, np.nan, out[key])
    return CumulantScan(order=order, index=index, admissible=admissible & ok,
                        k1_nonlinear=cubic & ok, offset=odd["b0"][rows, index],
                        k3=odd["k3"][rows, index], chi2=chi2, dof=dof, ok=ok,
                        scan_k2=scan_k2, scan_err=scan_err, **out)
