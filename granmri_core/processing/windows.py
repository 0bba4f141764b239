"""The p_max scan of :func:`granmri_core.processing.process.process`: every window, every voxel.

For each curve (voxel) the model is fitted in every nested window |p| <= p_max of
a grid, all windows and voxels in one vectorised batch; the window is then
chosen by :func:`granmri_core.signal.fitting.plateau_index` (automatic) or fixed.
``cfg`` is the :class:`~granmri_core.processing.settings.ProcessSettings` of the call
(fields ``model``, ``v_mode``, ``p_max``, ``min_points``, ``max_windows``, ``n_sigma``,
``rel_tol``, ``noise_dof``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from scipy import stats

from ..errors import InputError
from ..signal import fitting
from ..signal.cumulants import abs_groups
from . import _memo

__all__ = ["CHI2_PVALUE", "BLOCK_ELEMENTS", "WindowFit", "scan_grid", "fit_windows",
           "misfit_pvalue"]

CHI2_PVALUE = 1e-4      # goodness-of-fit significance for flags and error scaling
BLOCK_ELEMENTS = 2**20  # curves x points per fitting block (bounds memory)


def scan_grid(p, cfg, k):
    """Scan grid (ascending p_max, s/m) and the index of a fixed window (None: automatic).

    Raises
    ------
    InputError
        If a fixed ``p_max`` window holds fewer than ``k + 1`` p values.
    """
    # +p and -p of a grid built in floating point differ in the last bits: one |p| (else the
    # scan holds the same window twice)
    values, inverse = abs_groups(p)
    absp = values[inverse]
    n_u = len(p)
    grid = fitting.window_grid(absp, min(max(cfg.min_points, k + 2), n_u), cfg.max_windows)
    if len(grid) == 0 and n_u >= k + 1:
        grid = np.array([absp.max()])
    if cfg.p_max is None:
        return grid, None
    inside = absp <= cfg.p_max * (1 + 1e-12)
    if np.count_nonzero(inside) < k + 1:
        raise InputError("p_max", cfg.p_max, f"a window |p| <= p_max holding at least {k + 1} "
                         f"p values (it holds {int(np.count_nonzero(inside))})")
    edge = absp[inside].max()
    grid = np.unique(np.r_[grid, edge])
    return grid, int(np.searchsorted(grid, edge))


@dataclass(frozen=True)
class WindowFit:
    """Chosen-window batch fits of :func:`fit_windows` (arrays over the n curves).

    Attributes
    ----------
    params, cov : ndarray, shapes (n, 3), (n, 3, 3)
        (a, V, W) and their covariance in the chosen window.
    total, err : ndarray, shape (n,)
        Apparent total variance V + (2/5) R^2 W, m^2/s^2, and its error (scaled by
        sqrt(chi2/dof) where the misfit is significant).
    chi2, dof, pval : ndarray, shape (n,)
        Misfit, degrees of freedom and its p-value.
    ok, separated : ndarray of bool, shape (n,)
        The fit worked; <u^2> and <omega^2> were resolved (joint fits).
    index, plateau : ndarray of int, shape (n,)
        Chosen and plateau window.
    no_plateau : ndarray of bool, shape (n,)
    scan_total, scan_err : ndarray, shape (n, n_window)
        Total variance and error of every window.
    abs_tol : float
        Variance below which the signal changes by < 1e-6 anywhere sampled, m^2/s^2.
    """

    params: np.ndarray
    cov: np.ndarray
    total: np.ndarray
    err: np.ndarray
    chi2: np.ndarray
    dof: np.ndarray
    pval: np.ndarray
    ok: np.ndarray
    separated: np.ndarray
    index: np.ndarray
    plateau: np.ndarray
    no_plateau: np.ndarray
    scan_total: np.ndarray
    scan_err: np.ndarray
    abs_tol: float


def fit_windows(cfg, p, y, w, grid, fixed_index, radius, free, fixed, prior_mean=None,
                prior_sd=None, model=None):
    """Fit every window of ``grid`` for every curve; choose the window per curve.

    The rotation model depends on R and W = <omega^2> only through R^2 W (and the
    Marquardt-scaled iteration is invariant under the rescaling), so it is fitted at unit
    radius in R^2 W and mapped back: fits that differ only in the radius are one fit, kept
    in a small memo (:mod:`._memo`) keyed by the data and settings.

    Parameters
    ----------
    y, w : ndarray, shape (n, n_p)
        Normalised data and inverse variances.
    grid : ndarray, shape (n_window,)
    fixed_index : int or None
        Fixed window, or None for the automatic plateau rule.
    radius : ndarray, shape (n,)
    free, fixed, prior_mean, prior_sd
        As for :func:`granmri_core.signal.fitting.fit_curves`.

    Returns
    -------
    WindowFit
    """
    model = model or cfg.model
    radius = np.asarray(radius, dtype=np.float64)
    if model != "rotation" or not np.all(radius > 0) or not np.all(np.isfinite(radius)):
        return _fit_windows(cfg, p, y, w, grid, fixed_index, radius, free, fixed, prior_mean,
                            prior_sd, model)
    r2 = radius**2

    def unit(a):   # the W column in units of R^2 W
        if a is None:
            return None
        a = np.array(np.broadcast_to(a, (len(radius), 3)), dtype=np.float64)
        a[:, 2] *= r2
        return a

    fixed_u, mean_u, sd_u = unit(fixed), unit(prior_mean), unit(prior_sd)
    # (the digest, ~1 ms at 512 voxels, only when fits are kept at all)
    key = _memo.digest("fit_windows", model, cfg.v_mode, cfg.n_sigma, cfg.rel_tol,
                       cfg.noise_dof, tuple(bool(f) for f in free), fixed_index, p, y, w,
                       np.asarray(grid, dtype=np.float64), fixed_u, mean_u,
                       sd_u) if _memo.enabled() else None
    fit = None if key is None else _memo.lookup(key)
    if fit is None:
        fit = _fit_windows(cfg, p, y, w, grid, fixed_index, np.ones_like(radius), free,
                           fixed_u, mean_u, sd_u, model)
        if key is not None:
            _memo.store(key, fit)
    params = fit.params.copy()
    params[:, 2] /= r2
    cov = fit.cov.copy()
    cov[:, 2, :] /= r2[:, None]
    cov[:, :, 2] /= r2[:, None]
    # copies throughout: the memo's entry is never handed out for modification
    return dataclasses.replace(fit, params=params, cov=cov, **{
        f.name: getattr(fit, f.name).copy() for f in dataclasses.fields(fit)
        if f.name not in ("params", "cov") and isinstance(getattr(fit, f.name), np.ndarray)})


def _fit_windows(cfg, p, y, w, grid, fixed_index, radius, free, fixed, prior_mean, prior_sd,
                 model):
    """:func:`fit_windows` itself (any model, the given radius)."""
    n, n_u = y.shape
    n_w = len(grid)
    masks = np.abs(p)[None, :] <= grid[:, None] * (1 + 1e-12)
    # a fixed window needs only the windows up to it: the plateau test of a window looks at
    # the smaller ones only, so its flags are the same (the scan beyond is left NaN)
    n_fit = n_w if fixed_index is None else fixed_index + 1
    par = np.full((n, n_w, 3), np.nan)
    cov = np.full((n, n_w, 3, 3), np.nan)
    chi2 = np.full((n, n_w), np.nan)
    dof = np.zeros((n, n_w), dtype=int)
    ok = np.zeros((n, n_w), dtype=bool)
    sep = np.zeros((n, n_w), dtype=bool)
    joint = model == "rotation" and cfg.v_mode == "joint" and free[1]
    block = max(1, BLOCK_ELEMENTS // max(n_fit * n_u, 1))
    for lo in range(0, n, block):
        sl = slice(lo, min(n, lo + block))
        m = sl.stop - lo

        def rep(a, sl=sl):
            return None if a is None else np.repeat(a[sl], n_fit, axis=0)

        wb = (w[sl][:, None, :] * masks[None, :n_fit]).reshape(-1, n_u)
        res = fitting.fit_curves(model, p, rep(y), wb,
                                 radius=rep(radius), free=free, fixed=rep(fixed),
                                 prior_mean=rep(prior_mean), prior_sd=rep(prior_sd),
                                 total=joint, max_iter=80 if joint else 40)
        fit = (sl, slice(0, n_fit))
        par[fit] = res.params.reshape(m, n_fit, 3)
        cov[fit] = res.cov.reshape(m, n_fit, 3, 3)
        chi2[fit] = res.chi2.reshape(m, n_fit)
        dof[fit] = res.dof.reshape(m, n_fit)
        ok[fit] = res.ok.reshape(m, n_fit)
        sep[fit] = (res.ok & res.resolved).reshape(m, n_fit)
        if joint:
            # the sum T is determined even where the W iteration creeps along its
            # second-order valley; W is then reported as not separated
            c_at = res.cov[:, :2, :2].reshape(m, n_fit, 2, 2)
            ok[fit] = (np.all(np.isfinite(par[fit]), axis=-1)
                       & np.all(np.isfinite(c_at), (-2, -1))
                       & np.isfinite(chi2[fit]) & (dof[fit] >= 0))
    scale = (0.4 * radius**2)[:, None]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if joint:   # (a, T, W) -> (a, V, W), V = T - (2/5) R^2 W
            total = par[..., 1].copy()
            err = np.sqrt(np.maximum(cov[..., 1, 1], 0.0))
            jac = np.zeros((n, n_w, 3, 3))
            jac[..., 0, 0] = jac[..., 1, 1] = jac[..., 2, 2] = 1.0
            jac[..., 1, 2] = -scale
            par[..., 1] = total - scale * par[..., 2]
            cov = np.einsum("...ij,...jk,...lk->...il", jac, np.where(np.isfinite(cov), cov, 0.0),
                            jac)
            cov[~sep] = np.nan
        else:
            total = par[..., 1] + scale * par[..., 2]
            err = np.sqrt(np.maximum(cov[..., 1, 1] + scale**2 * cov[..., 2, 2]
                                     + 2 * scale * cov[..., 1, 2], 0.0))
        pval = np.where(dof > 0, misfit_pvalue(chi2, np.maximum(dof, 1), cfg.noise_dof), 1.0)
        infl = np.where((pval < CHI2_PVALUE) & (dof > 0), np.sqrt(chi2 / np.maximum(dof, 1)), 1.0)
    infl = np.maximum(infl, 1.0)
    total[~ok] = np.nan
    err[~ok] = np.nan
    abs_tol = 2e-6 / np.max(p**2)      # changes the signal by < 1e-6 anywhere sampled
    plateau, consistent = fitting.plateau_index(total, err, n_sigma=cfg.n_sigma,
                                                rel_tol=cfg.rel_tol, abs_tol=abs_tol)
    index = plateau if fixed_index is None else np.full(n, fixed_index)
    rows = np.arange(n)
    return WindowFit(
        separated=sep[rows, index],
        params=par[rows, index], cov=cov[rows, index], total=total[rows, index],
        err=(err * infl)[rows, index], chi2=chi2[rows, index], dof=dof[rows, index],
        pval=pval[rows, index], ok=ok[rows, index], index=index, plateau=plateau,
        no_plateau=(n_w > 1) & (plateau == 0) & ~consistent[:, min(1, n_w - 1)]
        & np.isfinite(total[:, min(1, n_w - 1)]),
        scan_total=total, scan_err=err * infl, abs_tol=abs_tol)


def misfit_pvalue(chi2, dof, noise_dof):
    """Probability of a misfit this large from noise alone.

    chi-square with ``dof`` if the noise is known; if it was estimated from
    ``noise_dof`` degrees of freedom (imaginary part), chi2/dof follows
    F(dof, noise_dof) instead.
    """
    if noise_dof is None:
        return stats.chi2.sf(chi2, dof)
    return stats.f.sf(chi2 / dof, dof, noise_dof)
