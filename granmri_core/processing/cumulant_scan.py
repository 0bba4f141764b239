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
sqrt(err^2 + t^2) with the truncation part t the larger of (a) the mean next-order shift d over
the voxels within ``pool`` positions (the systematic part of d varies smoothly across a gap, its
noise does not: the mean keeps the first and averages the second away) and (b) the voxel's own
shift beyond ``OWN_SHIFT_SIGMA`` of its standard deviations, t^2 = max(d^2 - 4 sd^2, 0) (a voxel
unlike its neighbours, such as a wall voxel with glued grains); ``pool=0``: the voxel's own
full shift. Among the admissible (order, window) pairs, orders 1 and 2, the one with the smallest
total uncertainty is chosen per voxel; so a voxel whose data show no kurtosis is fitted as a
Gaussian in a wide window, a heterogeneous one with k4 in a window where k6 does not matter. The
choice is recorded per voxel (``order``, ``p_max``).

Geometric tail (order 3 reported): heavy-tailed agitation (lognormal temperatures) makes the
shifts over orders decay slowly, each the same sign, so the truncated k2 reads low by more than
the last shift. Where in the chosen order-2 window the shifts d1 = k2[2] - k2[1] (significant)
and d2 = k2[3] - k2[2] have a ratio r = d2 / d1 in (0, ``AITKEN_MAX_RATIO``), k2 is Aitken's
extrapolation k2[3] + d2 r / (1 - r) with the statistical error of order 3 and the tail
d2 r / (1 - r) as its truncation part. With ``pool`` (automatic window), where the voxel's own
shifts agree within their noise with the mean relative shifts of its neighbourhood in the same
window, those means give r and the correction (:func:`_aitken_pooled`): measured on lognormal
agitation (log-sd 1.2, S0/sigma 100) the median k2 bias falls from -9.7 % to -7.2 % and the
z-score sd from 1.30 to 1.09; at S0/sigma 1000 from -1.2 % to -0.4 %.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..signal.cumulants import excess_kurtosis, fit_even, solve_normal, sum_by_abs
from ..signal.fitting import plateau_index

__all__ = ["CumulantScan", "scan_cumulants", "ORDERS"]

#: Even orders the rule chooses from (the third is only the check of the second).
ORDERS = (1, 2)
#: Largest ratio of successive order shifts of k2 taken as a converging geometric tail.
AITKEN_MAX_RATIO = 0.6
#: A voxel's own next-order shift counts beyond this many of its standard deviations.
OWN_SHIFT_SIGMA = 2.0
#: Default half-width (voxels) of the neighbourhood whose mean shift estimates the truncation.
DEFAULT_POOL = 4
#: Fraction of the neighbourhood mean shift's own noise variance taken off its square in the
#: truncation error: none. The noise part pays for the choice of the (order, window) whose
#: shift happened to be small. Measured: removing 25 % of it narrows the Gaussian-data error
#: bars from +6...+24 % to +4...+16 % over the Gaussian model's, but Gaussian voxels with unlike
#: neighbours then under-cover (z sd 1.07 -> 1.14, 300 voxels) and lognormal ones reach z sd
#: 1.21 with 2.5 % of |z| > 4 (1.09 and 1.1 % without).
POOL_NOISE_REMOVED = 0.0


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
    k1_shift : ndarray
        k1 of the cubic phase fit minus the line's, m/s (the statistic of the nonlinear-phase
        test; NaN where the cubic cannot be fitted).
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
    k1_shift: np.ndarray
    offset: np.ndarray
    k3: np.ndarray
    amplitude: np.ndarray
    chi2: np.ndarray
    dof: np.ndarray
    ok: np.ndarray
    scan_k2: np.ndarray
    scan_err: np.ndarray


def _window_moments(weight, work, basis):
    """Normal equations of every window at once from (n, n_w, n_u) weights and responses.

    Returns m (n, n_w, k, k), g (n, n_w, k), the weighted sum of squared responses and the
    number of weighted points (n, n_w); one matrix product over the points.
    """
    k = basis.shape[1]
    outer = (basis[:, :, None] * basis[:, None, :]).reshape(len(basis), k * k)
    m = np.matmul(weight, outer).reshape(*weight.shape[:2], k, k)
    g = np.matmul(weight * work, basis)
    zz = np.sum(weight * work**2, axis=-1)
    n_pts = np.count_nonzero(weight > 0, axis=-1)
    return m, g, zz, n_pts


def _linear_fits(m, g, zz, n_pts, s, orders=(1, 2, 3)):
    """Even fits of every window from the shared normal equations (leading blocks)."""
    n, n_w = zz.shape
    out = {}
    for order in orders:
        k = order + 1
        mk = m[..., :k, :k].reshape(-1, k, k)
        gk = g[..., :k].reshape(-1, k)
        theta, cov = solve_normal(mk, gk)
        chi2 = zz.reshape(-1) - np.einsum("bk,bk->b", theta, gk)
        theta = theta.reshape(n, n_w, k)
        cov = cov.reshape(n, n_w, k, k)
        s2 = s * s
        with np.errstate(invalid="ignore"):
            res = {"theta": theta, "k2": -2.0 * theta[..., 1] / s2,
                   "k2_err": 2.0 * np.sqrt(np.maximum(cov[..., 1, 1], 0.0)) / s2,
                   "chi2": chi2.reshape(n, n_w), "dof": n_pts - k}
            if order >= 2:
                res["k4"] = 24.0 * theta[..., 2] / s2**2
                res["k4_err"] = 24.0 * np.sqrt(np.maximum(cov[..., 2, 2], 0.0)) / s2**2
        res["ok"] = np.isfinite(res["k2"]) & np.isfinite(res["k2_err"]) & (res["dof"] >= 1)
        out[order] = res
    return out


def _linear_fits_from(fits_a, wm, y, basis, s, n_pts):
    """One Gauss-Newton step of every window and order, linearised about its own pass-A fit.

    With f = exp(B theta_A) of that window and order, the step solves the weighted linear
    problem z = ln f + (y - f) / f with weights w f^2 (the Gauss-Newton normal equations of
    y ~ exp(B theta)); it removes the log-transform bias of pass A. ``wm`` and ``y`` are
    (n, n_w, n_g): weights already masked to each window, and each window's attenuation, at
    the distinct |p| of ``basis`` (the points at +p and -p merged: same normal equations);
    ``n_pts`` (n, n_w) counts the points themselves.
    """
    out = {}
    for order in (1, 2, 3):
        k = order + 1
        b = basis[:, :k]
        theta = fits_a[order]["theta"]                                  # (n, n_w, k)
        with np.errstate(invalid="ignore", over="ignore"):
            # ln f is the clipped linear predictor itself (no log of the exp)
            eta = np.matmul(theta, b.T)
            np.clip(eta, -50.0, 50.0, out=eta)
            f = np.exp(eta)
            wf = f * f
            wf *= wm
            good = np.isfinite(wf) & (wf > 0)
            wf[~good] = 0.0
            z = y - f
            z /= f
            z += eta
            z[~good] = 0.0
        m, g, zz, _ = _window_moments(wf, z, b)
        pad = 4 - k
        res = _linear_fits(np.pad(m, ((0, 0), (0, 0), (0, pad), (0, pad))),
                           np.pad(g, ((0, 0), (0, 0), (0, pad))), zz, n_pts, s,
                           orders=(order,))
        out[order] = res[order]
    return out


def _select(fits, n_sigma, rel_tol, fixed_index, pool):
    """Per-voxel (order, window) of smallest total error among the admissible (module notes)."""
    n, n_w = fits[1]["k2"].shape
    total, run, pooled_t2 = {}, {}, {}
    with np.errstate(invalid="ignore"):
        for o in ORDERS:
            k, e = fits[o]["k2"], fits[o]["k2_err"]
            kn, en = fits[o + 1]["k2"], fits[o + 1]["k2_err"]
            # a next order with fewer than 3 spare points is too noisy to test against
            testable = fits[o + 1]["ok"] & (fits[o + 1]["dof"] >= 3)
            d = kn - k
            var_d = np.maximum(en**2 - e**2, 0.0)
            passed = np.abs(d) <= n_sigma * np.sqrt(var_d) + rel_tol * np.abs(k)
            if pool:
                d_bar, v_bar = _pooled(np.where(testable, d, np.nan), var_d, pool)
                own = np.maximum(d**2 - OWN_SHIFT_SIGMA**2 * var_d, 0.0)
                sys2 = np.maximum(d_bar**2 - POOL_NOISE_REMOVED * v_bar, 0.0)
                t2 = np.where(testable, np.fmax(np.where(np.isfinite(d_bar), sys2, d**2),
                                                own), 0.0)
            else:
                t2 = np.where(testable, d**2, 0.0)
            pooled_t2[o] = t2
            acc = fits[o]["ok"] & (passed | ~testable)
            # the plateau test makes ~n_w^2/2 correlated comparisons per voxel: one more sigma
            _, consistent = plateau_index(np.where(fits[o]["ok"], k, np.nan), e,
                                          n_sigma=n_sigma + 1.0, rel_tol=rel_tol)
            run[o] = np.cumprod(acc & consistent, axis=1).astype(bool)
            total[o] = np.sqrt(e**2 + t2)
    cand = np.stack([np.where(run[o], total[o], np.inf) for o in ORDERS])
    if fixed_index is not None:
        keep = np.zeros(n_w, bool)
        keep[fixed_index] = True
        cand = np.where(keep[None, None, :], cand, np.inf)
    flat = cand.transpose(1, 0, 2).reshape(n, -1)
    best = np.argmin(flat, axis=1)
    admissible = np.isfinite(flat[np.arange(n), best])
    o_idx, index = np.divmod(best, n_w)
    order = np.asarray(ORDERS)[o_idx]
    # nothing admissible: the smallest total error among every fit that worked (flagged)
    loose = np.stack([np.where(fits[o]["ok"], total[o], np.inf) for o in ORDERS])
    if fixed_index is not None:
        loose = np.where(keep[None, None, :], loose, np.inf)
    best_l = np.argmin(loose.transpose(1, 0, 2).reshape(n, -1), axis=1)
    o_l, i_l = np.divmod(best_l, n_w)
    order = np.where(admissible, order, np.asarray(ORDERS)[o_l])
    index = np.where(admissible, index, i_l)
    # the kurtosis window: k4 of order 2 tested against order 3 in the same way (k4 is more
    # sensitive to truncation than k2), smallest total error of k4
    with np.errstate(invalid="ignore"):
        k4, e4 = fits[2]["k4"], fits[2]["k4_err"]
        d4 = fits[3]["k4"] - k4
        var4 = np.maximum(fits[3]["k4_err"] ** 2 - e4**2, 0.0)
        test4 = fits[3]["ok"] & (fits[3]["dof"] >= 3)
        acc4 = fits[2]["ok"] & (~test4 | (np.abs(d4) <= n_sigma * np.sqrt(var4)))
        _, cons4 = plateau_index(np.where(fits[2]["ok"], k4, np.nan), e4, n_sigma=n_sigma + 1.0,
                                 rel_tol=rel_tol)
        run4 = np.cumprod(acc4 & cons4, axis=1).astype(bool)
        tot4 = np.where(run4, np.sqrt(e4**2 + np.where(test4, d4**2, 0.0)), np.inf)
    kwin = np.where(run4.any(axis=1), np.argmin(tot4, axis=1), index)
    shift4 = np.where(test4, np.abs(d4), 0.0)[np.arange(n), kwin]
    return order, index, admissible, (kwin, shift4), total, pooled_t2


def _odd_all(p, phase, phase_w, masks, s):
    """Odd fits (orders 1, 2) of every window from shared normal equations: (n, n_w) arrays.

    phase = b0 + b1 x (+ b3 x^3), x = p / s: k1 = b1 / s, k3 = -6 b3 / s^3.
    """
    x = p / s
    basis = np.stack([np.ones_like(x), x, x**3], axis=1)
    wm = phase_w[:, None, :] * masks[None]
    work = np.broadcast_to(np.where(phase_w > 0, phase, 0.0)[:, None, :], wm.shape)
    m, g, zz, n_pts = _window_moments(wm, work, basis)
    n, n_w = zz.shape
    out = {}
    for order in (1, 2):
        k = order + 1
        b, cov = solve_normal(m[..., :k, :k].reshape(-1, k, k), g[..., :k].reshape(-1, k))
        b = b.reshape(n, n_w, k)
        cov = cov.reshape(n, n_w, k, k)
        dof = n_pts - k
        ok = np.all(np.isfinite(b), axis=-1) & (dof >= 0)
        with np.errstate(invalid="ignore"):
            out[order] = {
                "offset": b[..., 0], "k1": np.where(ok, b[..., 1] / s, np.nan),
                "k1_err": np.where(ok, np.sqrt(np.maximum(cov[..., 1, 1], 0.0)) / s, np.nan),
                "k3": np.where(ok, -6.0 * b[..., 2] / s**3, np.nan) if order == 2
                else np.full((n, n_w), np.nan),
                "dof": dof, "ok": ok}
    return out


#: Voxels per block of the window passes: (block, n_window, n_p) arrays stay in cache.
BLOCK_VOXELS = 256


def _window_fits(p, data, inv_s0, weight, phase, phase_weight, masks, basis, s, magnitude):
    """Attenuation (n, n_w, n_u) and linearised fits of every window and order of some voxels."""
    odd = _odd_all(p, phase, phase_weight, masks, s)
    # every window's attenuation is the real part after removing that window's own phase
    # polynomial (cubic where it can be fitted): (n, n_w, n_u)
    y = _real_windows(data, inv_s0, odd, p, magnitude)
    # pass A: the classical weighted log fit (ln y, weights w y^2)
    wm = weight[:, None, :] * masks[None]
    use = (wm > 0) & (y * np.sqrt(wm) > 3.0)
    w_a = np.where(use, wm * y * y, 0.0)
    z_a = np.log(np.where(use, y, 1.0))
    m, g, zz, n_pts = _window_moments(w_a, z_a, basis)
    fits = _linear_fits(m, g, zz, n_pts, s)
    # pass B: one Gauss-Newton step of every (window, order) from its own pass-A fit, which
    # removes the log-transform bias (the normal equations of all windows are one matrix
    # product whatever their weights), on the distinct |p| (+-p merged: exact, half the work)
    values, (w_g, wy_g) = sum_by_abs(p, wm, wm * y)
    y_g = np.divide(wy_g, w_g, out=np.zeros_like(w_g), where=w_g > 0)
    basis_g = ((values / s) ** 2)[:, None] ** np.arange(basis.shape[1])[None, :]
    return y, _linear_fits_from(fits, w_g, y_g, basis_g, s, np.count_nonzero(wm > 0, axis=-1))


def _window_fits_chunked(p, data, inv_s0, weight, phase, phase_weight, masks, basis, s,
                         magnitude):
    """:func:`_window_fits` in blocks of ``BLOCK_VOXELS`` voxels (voxel-local, memory-bound)."""
    n = len(data)
    if n <= BLOCK_VOXELS:
        return _window_fits(p, data, inv_s0, weight, phase, phase_weight, masks, basis, s,
                            magnitude)
    parts = [_window_fits(p, data[sl], inv_s0[sl], weight[sl], phase[sl], phase_weight[sl],
                          masks, basis, s, magnitude)
             for sl in (slice(i, i + BLOCK_VOXELS) for i in range(0, n, BLOCK_VOXELS))]
    y = np.concatenate([part[0] for part in parts])
    fits = {o: {key: np.concatenate([part[1][o][key] for part in parts])
                for key in parts[0][1][o]} for o in parts[0][1]}
    return y, fits


def scan_cumulants(p, data, s0, weight, phase, phase_weight, grid, *, n_sigma: float = 3.0,
                   rel_tol: float = 1e-3, fixed_index: int | None = None,
                   magnitude: bool = False, pool: int = DEFAULT_POOL) -> CumulantScan:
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
    magnitude : bool
        Fit |S|/S0 (the paper's choice; Rician-biased at low SNR) instead of the real part.
    pool : int
        Half-width (voxels, in the order of ``data``) of the neighbourhood whose mean
        next-order shift is the truncation error (module notes); 0: each voxel's own shift.

    Returns
    -------
    CumulantScan
    """
    n, n_u = data.shape
    n_w = len(grid)
    masks = (np.abs(p)[None, :] <= grid[:, None] * (1 + 1e-12)).astype(np.float64)
    s = float(grid[-1]) if n_w else 1.0
    u = (p / s) ** 2
    basis = u[:, None] ** np.arange(4)[None, :]                       # (n_u, 4)
    rows = np.arange(n)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        y, fits = _window_fits_chunked(p, data, 1.0 / s0, weight, phase, phase_weight, masks,
                                       basis, s, magnitude)
        order, index, admissible, (kwin, shift4), total, pooled_t2 = _select(
            fits, n_sigma, rel_tol, fixed_index, pool)
        # the chosen window, fitted exactly (data domain), with the next order for its
        # truncation part
        win = masks[index] * weight
        y_win = y[rows, index]
        fits_exact = {o: fit_even(p, y_win, win, o, start=fits[o]["theta"][rows, index],
                                  scale=s, iterations=4) for o in (1, 2, 3)}
    # where the exact fit fails (a Gauss-Newton step left the basin), the linearised
    # estimate of the same window and order stands in
    for o in (1, 2, 3):
        fe = fits_exact[o]
        bad = ~(fe.ok & np.isfinite(fe.k2) & np.isfinite(fe.k2_err))
        if np.any(bad):
            lin_k2, lin_e = fits[o]["k2"][rows, index], fits[o]["k2_err"][rows, index]
            lin_ok = fits[o]["ok"][rows, index]
            fits_exact[o] = dataclasses.replace(
                fe, k2=np.where(bad, lin_k2, fe.k2), k2_err=np.where(bad, lin_e, fe.k2_err),
                ok=np.where(bad, lin_ok, fe.ok),
                amplitude=np.where(bad, np.exp(fits[o]["theta"][rows, index, 0]), fe.amplitude))
    k2 = np.select([order == o for o in ORDERS], [fits_exact[o].k2 for o in ORDERS], np.nan)
    stat_e = np.select([order == o for o in ORDERS], [fits_exact[o].k2_err for o in ORDERS],
                       np.nan)
    nxt = np.select([order == o for o in ORDERS], [fits_exact[o + 1].k2 for o in ORDERS], np.nan)
    nxt_ok = np.select([order == o for o in ORDERS], [fits_exact[o + 1].ok & (
        fits_exact[o + 1].dof >= 1) for o in ORDERS], False)
    with np.errstate(invalid="ignore"):
        # automatic window: the whole shift, whose noise part compensates the choice of the
        # (order, window) whose shift happened to be small (a debiased shift under-covers on
        # heterogeneous data); one fixed window: half the shift's noise variance removed
        shift2 = (nxt - k2) ** 2
        if fixed_index is not None:
            nxt_e = np.select([order == o for o in ORDERS],
                              [fits_exact[o + 1].k2_err for o in ORDERS], np.nan)
            shift2 = np.maximum(shift2 - 0.5 * np.maximum(nxt_e**2 - stat_e**2, 0.0), 0.0)
        if pool and fixed_index is None:
            nxt_e1 = np.select([order == o for o in ORDERS],
                               [fits_exact[o + 1].k2_err for o in ORDERS], np.nan)
            own = np.maximum(shift2 - OWN_SHIFT_SIGMA**2 * np.maximum(nxt_e1**2 - stat_e**2, 0.0),
                             0.0)
            pool_t2 = np.select([order == o for o in ORDERS],
                                [pooled_t2[o][rows, index] for o in ORDERS], np.nan)
            shift2 = np.fmax(pool_t2, own)
        trunc_e = np.where(nxt_ok, np.sqrt(shift2), 0.0)
    k2_own = _aitken(fits_exact, order, k2, stat_e, trunc_e, n_sigma)
    if pool and fixed_index is None:
        k2p = _aitken_pooled(fits, order, index, rows, k2, stat_e, trunc_e, n_sigma, pool)
        k2, stat_e, trunc_e, tail = (np.where(k2p[3], a, b) for a, b in zip(k2p, k2_own,
                                                                               strict=True))
        tail = k2p[3] | k2_own[3]
    else:
        k2, stat_e, trunc_e, tail = k2_own
    tot_e = np.sqrt(stat_e**2 + trunc_e**2)
    ok = np.isfinite(k2) & np.isfinite(tot_e)

    def pick(attr):
        return np.select([order == o for o in ORDERS],
                         [getattr(fits_exact[o], attr) for o in ORDERS], np.nan)

    amp, chi2, dof = pick("amplitude"), pick("chi2"), pick("dof")
    order = np.where(ok, order, 0)
    # kurtosis: order-2 fit in the widest admissible order-2 window (else the chosen window)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        kf = fit_even(p, y[rows, kwin], masks[kwin] * weight, 2,
                      start=fits[2]["theta"][rows, kwin], scale=s, iterations=4)
    kurt, kurt_stat_e = excess_kurtosis(kf.k2, kf.k2_err, kf.k4, kf.k4_err, kf.cov24)
    with np.errstate(invalid="ignore", divide="ignore"):
        kurt_e = np.sqrt(kurt_stat_e**2
                         + np.where(np.isfinite(shift4), shift4, 0.0) ** 2 / kf.k2**4)
    kurt, kurt_e = _kurtosis_higher_order(p, y[rows, kwin], masks[kwin] * weight, fits, kurt,
                                          kurt_e, kwin, rows, s, order, pool,
                                          stat_err=kurt_stat_e)
    # first cumulant: the line unless the cubic term moves it beyond its noise; weights from
    # the fitted attenuation (a measured |S| as weight would favour upward noise)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        model_mag = np.exp(np.clip(pick_theta(fits, order, index, rows) @ basis.T, -50.0, 1.0))
        snr_ok = phase_weight > 0
        w_phi = np.where(snr_ok, weight * model_mag**2, 0.0) * masks[index]
        w_phi = np.where(np.isfinite(w_phi), w_phi, 0.0)
        fin = _odd_all(p, phase, w_phi, np.ones((1, n_u)), s)
    k1a, e1a = fin[1]["k1"][:, 0], fin[1]["k1_err"][:, 0]
    k1b, e1b = fin[2]["k1"][:, 0], fin[2]["k1_err"][:, 0]
    with np.errstate(invalid="ignore"):
        var_d = np.maximum(e1b**2 - e1a**2, 0.0)
        shift = np.abs(k1b - k1a)
        cubic = (fin[2]["dof"][:, 0] >= 1) & np.isfinite(k1b) \
            & (shift > n_sigma * np.sqrt(var_d) + rel_tol * np.abs(k1a))
    # a line the cubic does not move beyond its noise keeps, as its truncation error, the
    # neighbourhood's mean shift to the cubic (a skewed mixture's k3 varies smoothly across
    # the gap; one voxel's shift is mostly noise) or its own shift beyond 2 sd
    with np.errstate(invalid="ignore"):
        d1 = np.where(np.isfinite(k1b) & (fin[2]["dof"][:, 0] >= 1), k1b - k1a, np.nan)
        own = np.maximum(d1**2 - OWN_SHIFT_SIGMA**2 * var_d, 0.0)
        if pool:
            # (the mean's own noise removed: nothing is chosen on it)
            d_bar, var_bar = _pooled(d1, var_d, pool)
            t1 = np.fmax(np.where(np.isfinite(d_bar), np.maximum(d_bar**2 - var_bar, 0.0), 0.0),
                         own)
        else:
            t1 = d1**2
        t1 = np.where(np.isfinite(t1), t1, 0.0)
    k1 = np.where(cubic, k1b, k1a)
    k1_err = np.where(cubic, e1b, np.sqrt(e1a**2 + t1))
    offset = np.where(cubic, fin[2]["offset"][:, 0], fin[1]["offset"][:, 0])
    k3 = fin[2]["k3"][:, 0]
    scan_k2 = np.select([order[:, None] == o for o in ORDERS], [fits[o]["k2"] for o in ORDERS],
                        np.nan)
    scan_err = np.select([order[:, None] == o for o in ORDERS], [total[o] for o in ORDERS],
                         np.nan)
    nan_if = ~ok
    out = dict(k2=k2, k2_err=tot_e, k2_stat_err=stat_e, k2_trunc_err=trunc_e, kurtosis=kurt,
               kurtosis_err=kurt_e, amplitude=amp)
    for key in out:
        out[key] = np.where(nan_if, np.nan, out[key])
    out.update(k1=k1, k1_err=k1_err)
    # order 3: the order-2 window's k2 extrapolated over orders 1-3 (geometric tail)
    order = np.where(tail & ok, 3, order)
    return CumulantScan(order=order, index=index, admissible=admissible & ok,
                        k1_nonlinear=cubic & np.isfinite(k1), k1_shift=d1, offset=offset, k3=k3,
                        chi2=chi2,
                        dof=dof,
                        ok=ok, scan_k2=scan_k2, scan_err=scan_err, **out)


def pick_theta(fits, order, index, rows):
    """Coefficients (n, 4) of each voxel's chosen linearised even fit (zero-padded)."""
    theta = np.zeros((len(rows), 4))
    for o in ORDERS:
        sel = order == o
        theta[sel, : o + 1] = fits[o]["theta"][rows[sel], index[sel]]
    return np.where(np.isfinite(theta), theta, 0.0)


def _real_windows(data, inv_s0, odd, p, magnitude):
    """Normalised attenuation of every window: (n, n_w, n_u).

    |S|/S0, or the real part after removing the window's own odd polynomial (the cubic where
    it could be fitted with a spare degree of freedom, else the line).
    """
    n_w = odd[1]["k1"].shape[1]
    if magnitude:
        mag = np.abs(data) * inv_s0[:, None]
        return np.broadcast_to(mag[:, None, :], (len(data), n_w, len(p)))
    cub = odd[2]["ok"] & (odd[2]["dof"] >= 1)
    b0 = np.where(cub, odd[2]["offset"], odd[1]["offset"])
    k1 = np.where(cub, odd[2]["k1"], odd[1]["k1"])
    k3 = np.where(cub, odd[2]["k3"], 0.0)
    b0, k1, k3 = (np.where(np.isfinite(a), a, 0.0) for a in (b0, k1, k3))
    model = b0[..., None] + k1[..., None] * p - k3[..., None] * p**3 / 6.0
    return np.real(data[:, None, :] * np.exp(-1j * model)) * inv_s0[:, None, None]


def _aitken(fe, order, k2, stat_e, trunc_e, n_sigma):
    """Geometric-tail (Aitken) extrapolation of k2 over orders 1-3 in the chosen window."""
    k1_, k2_, k3_ = fe[1].k2, fe[2].k2, fe[3].k2
    e1, e2, e3 = fe[1].k2_err, fe[2].k2_err, fe[3].k2_err
    with np.errstate(invalid="ignore", divide="ignore"):
        d1, d2 = k2_ - k1_, k3_ - k2_
        r = d2 / d1
        sd1 = np.sqrt(np.maximum(e2**2 - e1**2, 0.0))
        use = ((order == 2) & fe[3].ok & (fe[3].dof >= 1) & (r > 0) & (r < AITKEN_MAX_RATIO)
               & (np.abs(d1) > n_sigma * sd1))
        tail = d2 * r / (1.0 - r)
        new = k3_ + tail
        new_t = np.abs(tail)
    return (np.where(use, new, k2), np.where(use, e3, stat_e), np.where(use, new_t, trunc_e),
            use)


def _aitken_pooled(fits, order, index, rows, k2, stat_e, trunc_e, n_sigma, pool):
    """Geometric tail from the neighbourhood's mean order shifts in each voxel's window.

    The shifts d1 = k2[2] - k2[1] and d2 = k2[3] - k2[2] of one voxel are mostly noise where
    they matter (low SNR, strong heterogeneity); their systematic part, relative to k2, varies
    smoothly across the gap. The means of the relative shifts over the voxels within ``pool``
    positions, in the voxel's own window (linearised fits), give the ratio r and the
    correction k2 (d2 + d2 r / (1 - r)) added to the voxel's own order-2 k2 — where the voxel's
    own shifts agree with its neighbourhood's within ``n_sigma`` of their noise (a wall voxel
    unlike its neighbours keeps its own tail, :func:`_aitken`). The mean's noise enters the
    statistical error; the whole correction is the truncation part (the geometric tail
    under-estimates a heavy, lognormal-like one).
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        k_1, k_2, k_3 = (fits[o]["k2"] for o in (1, 2, 3))
        e_1, e_2, e_3 = (fits[o]["k2_err"] for o in (1, 2, 3))
        ok3 = fits[3]["ok"] & (fits[3]["dof"] >= 1) & fits[2]["ok"] & fits[1]["ok"] & (k_2 > 0)
        scale = np.where(ok3, k_2, np.nan)
        r1 = (k_2 - k_1) / scale
        r2 = (k_3 - k_2) / scale
        w1 = np.maximum(e_2**2 - e_1**2, 0.0) / scale**2
        w2 = np.maximum(e_3**2 - e_2**2, 0.0) / scale**2
        d1, v1 = _pooled(r1, w1, pool)
        d2, v2 = _pooled(r2, w2, pool)
        own1, own2, o1, o2 = (a[rows, index] for a in (r1, r2, w1, w2))
        d1, v1, d2, v2 = (a[rows, index] for a in (d1, v1, d2, v2))
        like = ((np.abs(own1 - d1) <= n_sigma * np.sqrt(o1 + v1))
                & (np.abs(own2 - d2) <= n_sigma * np.sqrt(o2 + v2)))
        r = d2 / d1
        use = ((order == 2) & np.isfinite(k2) & (k2 > 0) & np.isfinite(r) & (r > 0)
               & (r < AITKEN_MAX_RATIO) & (np.abs(d1) > n_sigma * np.sqrt(v1)) & like)
        corr = k2 * (d2 + d2 * r / (1.0 - r))
        new = k2 + corr
        new_stat = np.sqrt(stat_e**2 + k2**2 * v2)
    return (np.where(use, new, k2), np.where(use, new_stat, stat_e),
            np.where(use, np.abs(corr), trunc_e), use)


def _pooled(d, var, half):
    """Mean of ``d`` over the voxels i-half..i+half (voxel order) and its variance; NaN skipped."""
    valid = np.isfinite(d) & np.isfinite(var)
    dz = np.where(valid, d, 0.0)
    vz = np.where(valid, var, 0.0)
    pad = ((1, 0),) + ((0, 0),) * (d.ndim - 1)
    c_d = np.pad(np.cumsum(dz, axis=0), pad)
    c_v = np.pad(np.cumsum(vz, axis=0), pad)
    c_n = np.pad(np.cumsum(valid, axis=0), pad)
    n = d.shape[0]
    lo = np.clip(np.arange(n) - half, 0, n)
    hi = np.clip(np.arange(n) + half + 1, 0, n)
    cnt = (c_n[hi] - c_n[lo]).astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = (c_d[hi] - c_d[lo]) / cnt
        var_mean = (c_v[hi] - c_v[lo]) / cnt**2
    mean = np.where(cnt > 0, mean, np.nan)
    return mean, np.where(cnt > 0, var_mean, np.nan)


def _kurtosis_higher_order(p, y, w, fits, kurt, kurt_e, kwin, rows, s, order, pool=4,
                           stat_err=None):
    """Excess kurtosis from the order-4 fit (k6, k8 as nuisance) where k2 needed k4.

    k4 converges over orders far more slowly than k2 (measured on lognormal agitation, log-sd
    1, noise-free: k4/k2^2 = 3.2 / 4.5 / 4.9 at orders 2 / 3 / 4 against the exact 5.15), and
    a window where order 3 does not move k4 beyond its noise still leaves the order-2 value
    low by several of its standard errors (z -3 ... -6 at log-sd >= 1). Where the k2 rule
    chose order >= 2 (the voxel shows kurtosis), the mean shift from the order-2 to the
    order-4 fit (k6, k8 as nuisance) over the ``pool`` neighbouring voxels corrects the
    order-2 value where it exceeds 2 of its standard errors (the noise of that mean added to
    the error), and is added to the error as the truncation part where it does not
    (``pool=0``: the voxel's own order-4 value and error, honest but ~2x wider); where it
    chose order 1 (no kurtosis seen), the order-2 value and its error stand (then
    calibrated, z sd 0.8-1.0).
    """
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        start3 = fits[3]["theta"][rows, kwin]
        start = np.pad(np.where(np.isfinite(start3), start3, 0.0), ((0, 0), (0, 1)))
        kf4 = fit_even(p, y, w, 4, start=start, scale=s, iterations=6)
        k4_, k4_e = excess_kurtosis(kf4.k2, kf4.k2_err, kf4.k4, kf4.k4_err, kf4.cov24)
    # the model depends on p^2 only: the order-4 fit (5 coefficients) needs spare distinct |p|
    # (in a window of 5 distinct |p| it interpolates, and its k4 is anything)
    distinct = np.count_nonzero(sum_by_abs(p, w > 0)[1][0], axis=1)
    hi = (order >= 2) & kf4.ok & (distinct - 5 >= 2) & np.isfinite(k4_) & np.isfinite(k4_e)
    if stat_err is not None:
        # nested fits of the same points: the order-4 error cannot be below the order-2 one;
        # where it is, one of them is not at its minimum (a degenerate window), and its shift
        # would poison the neighbourhood mean
        with np.errstate(invalid="ignore"):
            hi &= k4_e >= (1.0 - 1e-6) * stat_err
    if not pool:
        return np.where(hi, k4_, kurt), np.where(hi, k4_e, kurt_e)
    with np.errstate(invalid="ignore"):
        shift = np.where(hi, k4_ - kurt, np.nan)
        shift_bar, var_bar = _pooled(shift, np.maximum(k4_e**2 - kurt_e**2, 0.0), pool)
        use = hi & np.isfinite(shift_bar) & np.isfinite(var_bar)
        significant = use & (np.abs(shift_bar) > 2.0 * np.sqrt(var_bar))
        # a significant mean shift corrects the value (its noise in the error); one within
        # the noise is the size of the truncation error of the order-2 value
        value = np.where(significant, kurt + shift_bar, kurt)
        err = np.where(significant, np.sqrt(kurt_e**2 + var_bar + shift_bar**2),
                       np.where(use, np.sqrt(kurt_e**2 + shift_bar**2), kurt_e))
        return value, err
