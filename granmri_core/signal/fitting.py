"""Vectorised fits of PFG signals: signal curves, phase lines and fit windows.

Everything here works on a *batch* of curves at once, arrays ``(n_batch, n_p)``
(a batch is voxels, or voxels x fit windows), with no Python loop over the
batch: closed-form weighted least squares for the phase line and a vectorised
Levenberg-Marquardt (Gauss-Newton with per-curve damping) for the attenuation
models. Weights are inverse variances; a weight of 0 removes a point, which is
how fit windows are expressed.

Attenuation models (normalised signal, SI units, ``a`` the amplitude):

``parabola``  a (1 - p^2 V / 2)                      (Eq. 7/13 truncation)
``gaussian``  a exp(-p^2 V / 2)                      (Eq. 6/7)
``rotation``  a exp(-p^2 V / 2) Rot(p; R, W)         (exact isotropic Rot, SPEC section 2)

with V the translational velocity variance (m^2/s^2) and W = <omega^2>
(rad^2/s^2). Parameters may be free, fixed or carry a Gaussian prior
(a pseudo-observation), which is how an independent translational variance and
its error enter a rotational fit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import special, stats

from .._blas import serial_blas
from .cumulants import abs_groups, sum_by_abs

__all__ = [
    "MODELS",
    "PARAMS",
    "FitResult",
    "rotation_factor",
    "model_curve",
    "fit_curves",
    "initial_guess",
    "window_grid",
    "plateau_index",
]

MODELS = ("parabola", "gaussian", "rotation")
#: Parameter order of every model: amplitude, translational variance, <omega^2>.
PARAMS = ("amplitude", "variance", "omega_variance")

_SERIES_LIMIT = 0.5   # |c| below which the Taylor series of Rot is used (no cancellation)
_C_MIN = -50.0        # Rot(c) grows like e^|c| for c < 0: clamp unphysical trial steps
_EXP_MAX = 600.0
# Taylor coefficients of G(c) = (1 - F(c)) / c = 2/5 - 4c/35 + ..., F = 1F1(1; 5/2; -c):
# F = sum_n a_n c^n with a_n = (-1)^n / prod_{k<n} (k + 5/2), so G = -sum_m a_{m+1} c^m.
# F = 1 - c G and F' = 3G/2 - F then both come from one series (no cancellation: F' ~ -2/5).
_G_COEFFS = tuple(-((-1.0) ** (m + 1)) / math.prod(k + 2.5 for k in range(m + 1))
                  for m in range(30))


def _g_terms(c_max: float) -> int:
    """Terms of the G series whose remainder is below 1e-17 G(0) for |c| <= c_max."""
    n = 1
    while n < len(_G_COEFFS) - 1 and abs(_G_COEFFS[n]) * c_max**n >= 4e-18:
        n += 1
    return n


_G_TERMS = _g_terms(_SERIES_LIMIT)


# --------------------------------------------------------------------------- models
def rotation_factor(c, derivative: bool = False):
    """Isotropic rotational factor F(c) = 1F1(1; 5/2; -c) and optionally dF/dc.

    Parameters
    ----------
    c : array_like
        x^2 = p^2 R^2 <omega^2> / 2 (dimensionless), any shape. Negative values
        (the analytic continuation, reached by unconstrained fits of voxels
        without rotation) are allowed down to -50 (clamped below).
    derivative : bool
        Also return dF/dc.

    Returns
    -------
    f : ndarray, shape of ``c``
    df : ndarray, shape of ``c``, only if ``derivative``

    Notes
    -----
    With H = 1F1(1; 3/2; -c) (= D(x)/x with Dawson's D, x = sqrt(c), for c > 0, and
    sqrt(pi) e^|c| erf(sqrt|c|) / (2 sqrt|c|) for c < 0), F = 3 (1 - H) / (2c) and
    dF/dc = 3 (H - F) / (2c) (Kummer's contiguous relations; no cancellation at
    large c, where F ~ 3/(2c) and H ~ 1/(2c)). For |c| < 0.5 both come from one
    Taylor series of G = (1 - F)/c: F = 1 - cG, dF/dc = 3G/2 - F, with only as many
    terms as |c| = 0.5 needs. Relative error ~1e-15 against mpmath
    (tests/signal/test_fitting.py).
    """
    c = np.maximum(np.asarray(c, dtype=np.float64), _C_MIN)
    if c.ndim == 0:
        out = rotation_factor(c.reshape(1), derivative)
        return tuple(o.reshape(()) for o in out) if derivative else out.reshape(())
    small = np.abs(c) < _SERIES_LIMIT
    n_small = int(np.count_nonzero(small))
    if n_small == c.size:
        return _rot_series(c, derivative)
    if n_small == 0:
        return _rot_closed(c, derivative)
    # mixed: gather each branch, evaluate, scatter back
    f = np.empty_like(c)
    df = np.empty_like(c) if derivative else None
    big = ~small
    rs = _rot_series(c[small], derivative)
    rb = _rot_closed(c[big], derivative)
    if derivative:
        f[small], df[small] = rs
        f[big], df[big] = rb
        return f, df
    f[small] = rs
    f[big] = rb
    return f


def _rot_series(c, derivative):
    """F (and dF/dc) from the Taylor series of G = (1 - F)/c, |c| < 0.5 (new arrays)."""
    if c.size == 0:
        return (c.copy(), c.copy()) if derivative else c.copy()
    # A fixed term count (the one |c| = 0.5 needs): a curve's values must not depend on
    # which other curves share its block (the fits are compared across block layouts).
    n = _G_TERMS
    g = np.full_like(c, _G_COEFFS[n - 1])
    for m in range(n - 2, -1, -1):          # Horner, in place
        g *= c
        g += _G_COEFFS[m]
    f = c * g
    np.subtract(1.0, f, out=f)
    if not derivative:
        return f
    g *= 1.5
    g -= f
    return f, g


def _rot_closed(c, derivative):
    """F (and dF/dc) through H = 1F1(1; 3/2; -c), |c| >= 0.5 (new arrays)."""
    pos = c > 0
    if np.all(pos):
        x = np.sqrt(c)
        h = special.dawsn(x)
        h /= x
    else:
        h = np.empty_like(c)
        xp = np.sqrt(c[pos])
        h[pos] = special.dawsn(xp) / xp
        yn = -c[~pos]
        sn = np.sqrt(yn)
        h[~pos] = np.sqrt(np.pi) * np.exp(yn) * special.erf(sn) / (2.0 * sn)
    f = 1.0 - h
    f *= 1.5
    f /= c
    if not derivative:
        return f
    h -= f
    h *= 1.5
    h /= c
    return f, h


def model_curve(model: str, p, amplitude, variance, omega_variance=0.0, radius=0.0,
                jacobian: bool = False, total: bool = False):
    """Evaluate a model (and its Jacobian) on a batch.

    Parameters
    ----------
    model : {"parabola", "gaussian", "rotation"}
    p : ndarray, shape (n_p,)
        s/m.
    amplitude, variance, omega_variance, radius : ndarray, shape (n_batch,) or scalar
        a, V (m^2/s^2), W (rad^2/s^2), R (m).
    jacobian : bool
        Also return d f / d (a, V, W) as a tuple of three (n_batch, n_p) arrays
        (``None`` for W when the model has no rotation).
    total : bool
        ``rotation`` only: ``variance`` is the apparent total T = V + (2/5) R^2 W
        and the Jacobian is taken at fixed T. In this parametrisation the
        direction that only the p^4 signature resolves is W alone, so T stays
        determined when W is not (at W = 0 the Jacobian column of W vanishes).

    Returns
    -------
    f : ndarray, shape (n_batch, n_p)
    jac : tuple of ndarray, only if ``jacobian``
    """
    p2 = np.asarray(p, dtype=np.float64) ** 2
    a = np.asarray(amplitude, dtype=np.float64)[..., None]
    v = np.asarray(variance, dtype=np.float64)[..., None]
    if model == "parabola":
        t = 1.0 - 0.5 * p2 * v
        f = a * t
        if not jacobian:
            return f
        return f, (t, -0.5 * a * p2 * np.ones_like(t), None)
    if model == "gaussian":
        t = np.exp(np.minimum(-0.5 * p2 * v, _EXP_MAX))
        f = a * t
        if not jacobian:
            return f
        return f, (t, -0.5 * p2 * f, None)
    if model != "rotation":
        raise ValueError(f"unknown model {model!r}")
    r2 = np.asarray(radius, dtype=np.float64)[..., None] ** 2
    w = np.asarray(omega_variance, dtype=np.float64)[..., None]
    if total:
        v = v - 0.4 * r2 * w
    t = np.exp(np.minimum(-0.5 * p2 * v, _EXP_MAX))
    c = 0.5 * p2 * r2 * w
    if not jacobian:
        return a * t * rotation_factor(c)
    rot, drot = rotation_factor(c, derivative=True)
    tr = t * rot
    f = a * tr
    jw = a * t * drot * 0.5 * p2 * r2
    if total:
        # d/dW at fixed T = g_W - (2/5) R^2 g_V; written as R^2 p^2 a t (F/5 + F'/2)
        # so that the cancellation at W -> 0 (F' -> -2/5) is exact in the series.
        jw = a * t * p2 * r2 * (0.2 * rot + 0.5 * drot)
    return f, (tr, -0.5 * p2 * f, jw)


# --------------------------------------------------------------------------- LM fit
@dataclass
class FitResult:
    """Result of :func:`fit_curves` for a batch of ``n_batch`` curves.

    Attributes
    ----------
    params : ndarray, shape (n_batch, 3)
        (amplitude, variance, omega_variance); fixed ones hold their fixed values.
    cov : ndarray, shape (n_batch, 3, 3)
        Covariance from the weights (inverse of J^T W J plus prior precisions);
        zero rows/columns for fixed parameters. Not scaled by chi^2.
    chi2 : ndarray, shape (n_batch,)
        Weighted residual sum of squares (priors included).
    dof : ndarray of int, shape (n_batch,)
        Points with positive weight + priors - free parameters.
    n_points : ndarray of int, shape (n_batch,)
        Points with positive weight.
    ok : ndarray of bool, shape (n_batch,)
        Finite result, converged and determined (dof >= 0).
    resolved : ndarray of bool, shape (n_batch,)
        False where the last free parameter is not determined by the data: its
        variance is inf and the others' covariance is conditional on it.
    converged : ndarray of bool, shape (n_batch,)
        The iteration met its convergence test within ``max_iter``.
    """

    params: np.ndarray
    cov: np.ndarray
    chi2: np.ndarray
    dof: np.ndarray
    n_points: np.ndarray
    ok: np.ndarray
    resolved: np.ndarray
    converged: np.ndarray

    @property
    def errors(self) -> np.ndarray:
        """Standard errors, shape (n_batch, 3)."""
        return np.sqrt(np.maximum(np.diagonal(self.cov, axis1=1, axis2=2), 0.0))

    def chi2_pvalue(self) -> np.ndarray:
        """Upper-tail probability of chi2 (1 where dof <= 0)."""
        dof = np.maximum(self.dof, 1)
        pv = stats.chi2.sf(self.chi2, dof)
        return np.where(self.dof > 0, pv, 1.0)


def initial_guess(model: str, p, y, weights, radius=0.0, variance_fixed=None) -> np.ndarray:
    """Closed-form start values (n_batch, 3) for :func:`fit_curves`.

    Parabola: exact weighted linear least squares of y = c0 + c2 p^2.
    Others: weighted linear fit of ln y = ln a - p^2 V_tot / 2 on points with
    y > 0.1 max(y) (weights w y^2, the variance of ln y being 1/(w y^2)); the
    apparent total variance V_tot is split between translation and rotation
    according to the model and ``variance_fixed``.
    """
    p2 = np.asarray(p, dtype=np.float64) ** 2
    w = np.asarray(weights, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    def parabola_start(rows=slice(None)):
        c0, c2 = _wls_even(p2, y[rows], w[rows])
        with np.errstate(divide="ignore", invalid="ignore"):
            a_par = np.where(np.isfinite(c0) & (c0 != 0), c0, 1.0)
            return a_par, np.where(np.isfinite(c2), -2.0 * c2 / a_par, 0.0)

    if model == "parabola":
        a0, vtot = parabola_start()
    else:
        ymax = np.max(np.where(w > 0, y, -np.inf), axis=-1, keepdims=True)
        use = (w > 0) & (y > 0.1 * ymax)
        wl = np.where(use, w * np.where(use, y, 0.0) ** 2, 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            ly = np.where(use, np.log(np.where(use, y, 1.0)), 0.0)
        l0, l2 = _wls_even(p2, ly, wl)
        good = (np.sum(use, axis=-1) >= 2) & np.isfinite(l0) & np.isfinite(l2)
        with np.errstate(over="ignore", invalid="ignore"):
            a0 = np.exp(np.clip(np.where(good, l0, 0.0), -50, 50))
        vtot = np.where(good, -2.0 * l2, 0.0)
        if not np.all(good):
            bad = ~good
            a0[bad], vtot[bad] = parabola_start(bad)
    out = np.zeros(y.shape[:-1] + (3,))
    out[..., 0] = a0
    out[..., 1] = vtot
    if model == "rotation":
        r2 = np.broadcast_to(np.asarray(radius, dtype=np.float64) ** 2, y.shape[:-1])
        with np.errstate(divide="ignore", invalid="ignore"):
            if variance_fixed is None:          # joint: split half and half
                out[..., 1] = 0.5 * vtot
                out[..., 2] = np.where(r2 > 0, 0.5 * vtot / (0.4 * r2), 0.0)
            else:
                vf = np.broadcast_to(np.asarray(variance_fixed, dtype=np.float64), y.shape[:-1])
                out[..., 1] = vf
                out[..., 2] = np.where(r2 > 0, (vtot - vf) / (0.4 * r2), 0.0)
    out[~np.isfinite(out)] = 0.0
    return out


def _wls_even(p2, y, w):
    """Weighted least squares y = c0 + c2 p^2 over the last axis (closed form)."""
    s0 = np.sum(w, axis=-1)
    s1 = np.einsum("...j,j->...", w, p2)
    s2 = np.einsum("...j,j->...", w, p2 * p2)
    wy = w * y
    t0 = np.sum(wy, axis=-1)
    t1 = np.einsum("...j,j->...", wy, p2)
    det = s0 * s2 - s1 * s1
    with np.errstate(divide="ignore", invalid="ignore"):
        c0 = (s2 * t0 - s1 * t1) / det
        c2 = (s0 * t1 - s1 * t0) / det
    return c0, c2


@serial_blas
def fit_curves(model: str, p, y, weights, *, radius=0.0, free=(True, True, False),
               fixed=None, start=None, prior_mean=None, prior_sd=None, max_iter: int = 40,
               tol: float = 1e-3, chunk: int = 1024, total: bool = False) -> FitResult:
    """Fit ``model`` to a batch of real curves by vectorised Levenberg-Marquardt.

    Parameters
    ----------
    model : {"parabola", "gaussian", "rotation"}
    p : ndarray, shape (n_p,)
        s/m.
    y : ndarray, shape (n_batch, n_p)
        Data (normalised real part or magnitude).
    weights : ndarray, shape (n_batch, n_p)
        Inverse variances of ``y``; 0 excludes a point (fit windows).
    radius : float or ndarray, shape (n_batch,)
        Particle radius R, m (``rotation`` only).
    free : tuple of 3 bool
        Which of (amplitude, variance, omega_variance) are fitted.
    fixed : ndarray, shape (n_batch, 3) or (3,), optional
        Values of the parameters that are not free (default 0; pass 1 for a
        fixed amplitude).
    start : ndarray, shape (n_batch, 3), optional
        Start values of the free parameters; default :func:`initial_guess`.
    prior_mean, prior_sd : ndarray, shape (n_batch, 3), optional
        Gaussian priors (pseudo-observations) on free parameters; ``prior_sd``
        inf or nan means none.
    max_iter, tol : int, float
        Iteration cap; convergence when the undamped step predicts a chi-square
        decrease below ``tol**2`` (the minimum is within ``tol`` standard errors in
        the Mahalanobis metric), or a kept step gains less than ``tol**2``, or the
        cost is flat at working precision.
    chunk : int
        Curves processed together (cache-sized blocks are faster than one huge batch).
    total : bool
        ``rotation``: the second parameter is the apparent total variance
        T = V + (2/5) R^2 W (see :func:`model_curve`); ``params[:, 1]`` is then T.

    Returns
    -------
    FitResult

    Notes
    -----
    Each iteration solves the Marquardt-scaled normal equations
    (D^-1 M D^-1 + lambda I) s = D^-1 g, M = J^T W J + diag(prior precision),
    D = sqrt(diag M), for all curves at once; a step is kept only where it lowers
    the cost, and lambda shrinks (x 0.1) or grows (x 10) per curve.
    """
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}")
    p = np.asarray(p, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    n_b = y.shape[0]
    n_pts = np.count_nonzero(w > 0, axis=1)
    p, y, w, chi2_const = _merge_signs(p, y, w)
    free_idx = [i for i in range(3) if free[i]]
    radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), (n_b,))
    fixed_v = np.zeros((n_b, 3)) if fixed is None else np.broadcast_to(
        np.asarray(fixed, dtype=np.float64), (n_b, 3))
    if start is None:
        theta = initial_guess(model, p, y, w, radius,
                              variance_fixed=None if free[1] else fixed_v[:, 1])
        if total:
            theta[:, 1] += 0.4 * radius**2 * theta[:, 2]
    else:
        theta = np.array(np.broadcast_to(start, (n_b, 3)), dtype=np.float64)
    not_free = [i for i in range(3) if not free[i]]
    theta[:, not_free] = fixed_v[:, not_free]
    prec = np.zeros((n_b, 3))
    mu = np.zeros((n_b, 3))
    if prior_sd is not None:
        sd = np.broadcast_to(np.asarray(prior_sd, dtype=np.float64), (n_b, 3))
        good = np.isfinite(sd) & (sd > 0)
        prec = np.where(good, 1.0 / np.where(good, sd, 1.0) ** 2, 0.0)
        mu = np.where(good, np.broadcast_to(np.asarray(prior_mean, dtype=np.float64),
                                            (n_b, 3)), 0.0)
    out = FitResult(params=theta, cov=np.zeros((n_b, 3, 3)), chi2=np.zeros(n_b),
                    dof=np.zeros(n_b, dtype=int), n_points=np.zeros(n_b, dtype=int),
                    ok=np.zeros(n_b, dtype=bool), resolved=np.zeros(n_b, dtype=bool),
                    converged=np.zeros(n_b, dtype=bool))
    # Curves are independent, so they are ordered by their number of weighted points:
    # the blocks evaluated together then share a fit window (the nested windows of one
    # scan) and drop the p columns none of them uses (see _lm_batch).
    n_used = np.count_nonzero(w != 0, axis=1)
    order = np.argsort(n_used, kind="stable")
    if np.all(order[1:] > order[:-1]):
        order = slice(None)
    th = theta[order]
    _lm_batch(model, p, y[order], w[order], radius[order], free_idx, th,
              prec[order][:, free_idx], mu[order][:, free_idx], max_iter, tol, out, order,
              total, chunk, n_pts[order])
    if model == "rotation" and total and free[1] and free[2] and prior_sd is None \
            and start is None:
        _nested_check(p, y, w, radius, free, fixed_v, max_iter, tol, chunk, out)
    out.chi2 += chi2_const
    return out


def _nested_check(p, y, w, radius, free, fixed, max_iter, tol, chunk, out):
    """A joint (a, T, W) fit may not end above the Gaussian fit it contains (W = 0).

    The joint model at W = 0 is the Gaussian one with V = T, so its minimum chi^2 is at most
    the Gaussian fit's. Where the iteration stopped above it (it creeps along W's flat valley,
    W entering only at second order, and the damping can end it with (a, T) still off),
    the fit is restarted from the Gaussian (a, T) at its own W; where even that stays above,
    the Gaussian fit is the joint minimum: W = 0, not determined (infinite variance,
    ``resolved`` False), (a, T) with their covariance in the limit W -> 0+
    (:func:`_boundary_cov`). Modifies ``out`` (rows of the merged problem; chi^2 without the
    merge constant).
    """
    gauss = fit_curves("gaussian", p, y, w, free=(free[0], True, False), fixed=fixed,
                       max_iter=max_iter, tol=tol, chunk=chunk)
    with np.errstate(invalid="ignore"):
        above = np.isfinite(gauss.chi2) & ~(out.chi2 <= gauss.chi2 + tol**2)
    idx = np.flatnonzero(above)
    if len(idx) == 0:
        return
    start = out.params[idx].copy()
    start[:, :2] = gauss.params[idx, :2]
    start[:, 2] = np.where(np.isfinite(start[:, 2]), start[:, 2], 0.0)
    again = fit_curves("rotation", p, y[idx], w[idx], radius=radius[idx], free=free,
                       fixed=fixed[idx], start=start, max_iter=max_iter, tol=tol, chunk=chunk,
                       total=True)
    with np.errstate(invalid="ignore"):
        better = np.isfinite(again.chi2) & (again.chi2 < out.chi2[idx])
    rows = idx[better]
    for name in ("params", "cov", "chi2", "resolved", "converged"):
        getattr(out, name)[rows] = getattr(again, name)[better]
    with np.errstate(invalid="ignore"):
        nested = np.isfinite(gauss.chi2[idx]) & ~(out.chi2[idx] <= gauss.chi2[idx] + tol**2)
    rows_g = idx[nested]
    out.params[rows_g, :2] = gauss.params[rows_g, :2]
    out.params[rows_g, 2] = 0.0
    out.cov[rows_g] = _boundary_cov(p, w[rows_g], gauss.params[rows_g], radius[rows_g], free)
    out.chi2[rows_g] = gauss.chi2[rows_g]
    out.resolved[rows_g] = False
    out.converged[rows_g] = gauss.converged[rows_g]
    changed = np.r_[rows, rows_g]
    finite = np.all(np.isfinite(out.params[changed]), axis=1) & np.all(
        np.isfinite(out.cov[changed][:, :2, :2]), axis=(1, 2))
    out.ok[changed] = (finite & (out.dof[changed] >= 0) & out.converged[changed]
                       & np.isfinite(out.chi2[changed]))


def _boundary_cov(p, w, params, radius, free):
    """Covariance of a joint fit whose minimum is at W = 0: its limit as W -> 0+.

    W's Jacobian column is W q(p) (it enters at second order), so at W = 0 exactly the
    information matrix leaves (a, T) their covariance with W held; for any W > 0 the
    marginal covariance of (a, T) is that of a fit with the extra shape q free, whatever
    the size of W. That limit is the honest one (it is what the neighbouring windows, fitted
    at small W > 0, report, so the plateau rule compares like with like): evaluated at a W
    whose Rot argument is 1e-3 at the window's largest p. W itself: infinite variance.
    """
    n = len(params)
    cov = np.zeros((n, 3, 3))
    cov[:, 2, 2] = np.inf
    if n == 0:
        return cov
    pmax2 = np.max(np.where(w > 0, p[None, :] ** 2, 0.0), axis=1)
    th = np.array(params, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        th[:, 2] = np.where((pmax2 > 0) & (radius > 0),
                            2e-3 / (np.where(pmax2 > 0, pmax2, 1.0) * radius**2), 0.0)
    p2 = p * p
    pmat = np.asfortranarray(np.stack([np.ones_like(p2), p2, p2 * p2], axis=1))
    with np.errstate(over="ignore", invalid="ignore"):
        _, m, _ = _normal_sums("rotation", p2, pmat, np.zeros_like(w), w, th, radius, True,
                               True)
    fi = np.flatnonzero(free)
    cov_free = _safe_inverse(m[:, fi[:, None], fi[None, :]])
    cov[:, fi[:, None], fi[None, :]] = cov_free
    cov[:, 2, :] = cov[:, :, 2] = 0.0
    cov[:, 2, 2] = np.inf
    return cov


def _merge_signs(p, y, w):
    """Merge the points of equal |p| into one: ``(|p|, ybar, W, chi2 constant)``.

    Every model depends on p through p^2 only, so the points of one |p| (+p and -p) enter the
    normal equations as one point of weight W = sum w at the weighted mean ybar = sum w y / W:
    sum w (y - f)^2 = W (ybar - f)^2 + (sum w y^2 - W ybar^2), the same minimum, gradient
    and curvature, at half the points on a symmetric grid. A non-finite y (which poisons its
    curve, whatever its weight) makes its merged point non-finite.
    """
    n_p = p.shape[0]
    uniq, inverse = abs_groups(p)
    if len(uniq) == n_p:
        return p, y, w, 0.0
    _, (wsum, wysum) = sum_by_abs(p, w, w * y)
    bad = ~np.isfinite(y)
    if bad.any():
        wysum = np.where(sum_by_abs(p, bad)[1][0] > 0, np.nan, wysum)
    with np.errstate(invalid="ignore", divide="ignore"):
        ybar = np.divide(wysum, wsum, out=np.zeros_like(wsum), where=wsum != 0)
    ybar = np.where(np.isfinite(wysum), ybar, np.nan)
    # the spread about the group means, summed as such (no cancellation against chi^2)
    dev = y - ybar[:, inverse]
    const = np.einsum("ij,ij->i", w, dev * dev)
    const = np.where(np.isfinite(const), const, 0.0)
    return uniq, ybar, wsum, const


def _lm_batch(model, p, y, w, radius, free_idx, theta, prec, mu, max_iter, tol, out, sl,
              total=False, chunk=1024, n_pts=None):
    """Levenberg-Marquardt on a batch; writes into ``out[sl]`` (``theta`` in place).

    One iteration loop serves the whole batch (its bookkeeping is a few small arrays
    per curve), while the model is evaluated in blocks of at most ``chunk`` active
    curves: cache-sized blocks are faster than one huge batch, and the stragglers of
    the last iterations of all blocks share one evaluation instead of one each. A
    block drops the p columns where all its weights are zero and all its data finite
    (0 * nan must still poison a curve, as on the full grid): with the curves ordered
    by window, a window of n points then costs n, not n_p.
    """
    n_b = y.shape[0]
    k = len(free_idx)
    if n_pts is None:   # points before any merging (see _merge_signs)
        n_pts = np.count_nonzero(w > 0, axis=1)
    dof = n_pts + np.count_nonzero(prec > 0, axis=1) - k

    # Gaussian and rotation: every Jacobian column is (per-curve scalar) x p^(2m) x (one of
    # two per-point bases), so J^T W J and J^T W r are a few sums against 1, p^2, p^4.
    fused = model in ("gaussian", "rotation")

    needed = (w != 0) | ~np.isfinite(y)

    def evaluate(th, sel):
        rows = np.arange(n_b) if sel is None else sel
        if len(rows) <= chunk:
            return evaluate_block(th, rows)
        parts = [evaluate_block(th[lo:lo + chunk], rows[lo:lo + chunk])
                 for lo in range(0, len(rows), chunk)]
        return tuple(np.concatenate(q) for q in zip(*parts, strict=True))

    def evaluate_block(th, rows):
        cols = np.flatnonzero(np.any(needed[rows], axis=0))
        if len(cols) == len(p):
            ys, ws, pb = y[rows], w[rows], p
        else:
            ix = np.ix_(rows, cols)
            ys, ws, pb = y[ix], w[ix], p[cols]
        pr, mus, rad = prec[rows], mu[rows], radius[rows]
        p2 = pb * pb
        pmat = np.asfortranarray(np.stack([np.ones_like(p2), p2, p2 * p2], axis=1))
        with np.errstate(over="ignore", invalid="ignore"):
            if fused:
                cost, m_all, g_all = _normal_sums(model, p2, pmat, ys, ws, th, rad, total,
                                                  2 in free_idx)
                fi = np.asarray(free_idx)
                m = m_all[:, fi[:, None], fi[None, :]]
                g = g_all[:, fi]
                th_f = th[:, free_idx]
                cost = cost + np.einsum("ij,ij->i", pr, (th_f - mus) ** 2)
                cost = np.where(np.isfinite(cost), cost, np.inf)
                g += pr * (mus - th_f)
                m[:, np.arange(k), np.arange(k)] += pr
                return cost, m, g
            f, jac = model_curve(model, pb, th[:, 0], th[:, 1], th[:, 2], rad, jacobian=True,
                                 total=total)
            r = ys - f
            wr = ws * r
            cost = (np.einsum("ij,ij->i", wr, r)
                    + np.einsum("ij,ij->i", pr, (th[:, free_idx] - mus) ** 2))
            cost = np.where(np.isfinite(cost), cost, np.inf)
            jf = [jac[i] for i in free_idx]
            m = np.empty((len(th), k, k))
            g = np.empty((len(th), k))
            for i in range(k):
                wj = ws * jf[i]
                g[:, i] = np.einsum("ij,ij->i", wj, r) + pr[:, i] * (mus[:, i] - th[:, free_idx[i]])
                for j in range(i, k):
                    m[:, i, j] = m[:, j, i] = np.einsum("ij,ij->i", wj, jf[j])
                m[:, i, i] += pr[:, i]
        return cost, m, g

    cost, m, g = evaluate(theta, None)
    lam = np.full(n_b, 1e-4)
    active = np.isfinite(cost)
    converged = np.zeros(n_b, dtype=bool)
    eye = np.eye(k)
    for _ in range(max_iter):
        idx = np.flatnonzero(active)
        if len(idx) == 0:
            break
        sel = None if len(idx) == n_b else idx
        mi, gi = (m, g) if sel is None else (m[idx], g[idx])
        with np.errstate(divide="ignore", invalid="ignore"):
            d = np.sqrt(np.diagonal(mi, axis1=1, axis2=2))
            d = np.where((d > 0) & np.isfinite(d), d, 1.0)
            ms = mi / (d[:, :, None] * d[:, None, :])
            gs = gi / d
        ms = np.where(np.isfinite(ms), ms, 0.0) + (lam[idx, None, None] + 1e-12) * eye
        inv, _ = _inverse_small(ms)
        step_s = np.einsum("bij,bj->bi", inv, np.where(np.isfinite(gs), gs, 0.0))
        step_s = np.where(np.isfinite(step_s), step_s, 0.0)
        trial = theta[idx]
        trial[:, free_idx] += step_s / d
        cost_t, m_t, g_t = evaluate(trial, sel)
        better = cost_t <= cost[idx]
        # Converged: the undamped step is within tol standard errors of the minimum, or the cost no
        # longer changes at working precision (noise-free data), or no descent is left.
        # (gs . s is the chi-square decrease the step predicts: the squared Mahalanobis
        # distance to the minimum, so flat, correlated directions do not stall convergence)
        small = (np.einsum("bi,bi->b", gs, step_s) < tol**2) & (lam[idx] <= 1e-2)
        flat = np.abs(cost_t - cost[idx]) <= 1e-13 * cost[idx] + 1e-300
        # a kept step that gains less than tol^2 in chi-square: nothing left to gain
        # statistically (this also ends the slow creep along a direction that only
        # enters at second order, e.g. W of a joint fit near W = 0)
        flat |= better & (cost[idx] - cost_t < tol**2)
        acc = idx[better]
        theta[acc] = trial[better]
        cost[acc] = cost_t[better]
        m[acc] = m_t[better]
        g[acc] = g_t[better]
        lam_i = np.where(better, np.maximum(lam[idx] * 0.1, 1e-9),
                         np.minimum(lam[idx] * 10.0, 1e10))
        lam[idx] = lam_i
        done = small | flat | (lam_i >= 1e10)
        converged[idx[done]] = True
        active[idx[done]] = False
    cov_free = _safe_inverse(m)
    resolved = np.all(np.isfinite(cov_free), axis=(1, 2))
    if k > 1 and not np.all(resolved):
        # The last free parameter is not determined (e.g. W of a joint fit at W = 0):
        # give the others their conditional covariance and the last an infinite one.
        bad = ~resolved
        part = _safe_inverse(m[bad][:, :-1, :-1])
        fill = np.full((int(bad.sum()), k, k), 0.0)
        fill[:, :-1, :-1] = part
        fill[:, -1, -1] = np.inf
        cov_free[bad] = fill
    cov = np.zeros((n_b, 3, 3))
    cov[:, np.array(free_idx)[:, None], np.array(free_idx)[None, :]] = cov_free
    finite = np.all(np.isfinite(theta), axis=1) & np.all(np.isfinite(cov_free[:, :-1, :-1]),
                                                         axis=(1, 2))
    if k == 1:
        finite &= resolved
    out.params[sl] = theta
    out.cov[sl] = cov
    out.chi2[sl] = cost
    out.dof[sl] = dof
    out.n_points[sl] = n_pts
    out.resolved[sl] = resolved
    out.converged[sl] = converged
    out.ok[sl] = finite & (dof >= 0) & converged & np.isfinite(cost)


def _normal_sums(model, p2, pmat, y, w, th, radius, total, with_w):
    """Cost and full normal equations of the gaussian / rotation models on a batch.

    Parameters
    ----------
    model : {"gaussian", "rotation"}
    p2 : ndarray, shape (n_p,)
        p^2, s^2/m^2.
    pmat : ndarray, shape (n_p, 3)
        Columns 1, p^2, p^4.
    y, w : ndarray, shape (n, n_p)
        Data and weights.
    th : ndarray, shape (n, 3)
        (a, V or T, W).
    radius : ndarray, shape (n,)
        m.
    total, with_w : bool
        T-parametrisation (see :func:`model_curve`); W column wanted.

    Returns
    -------
    cost : ndarray, shape (n,)
        Weighted residual sum of squares (no priors).
    m : ndarray, shape (n, 3, 3)
        J^T W J over (a, V, W) (W row/column zero unless ``with_w``).
    g : ndarray, shape (n, 3)
        J^T W r.

    Notes
    -----
    With t = exp(-p^2 V/2), F = Rot and f = a t F: J_a = tF, J_V = -a p^2 tF / 2 and
    J_W = a R^2 p^2 E with E = t F'/2 (or t (F/5 + F'/2) at fixed T), the same columns
    as :func:`model_curve` (one elementwise pass per product instead of per column pair).
    """
    n = len(th)
    a = th[:, 0]
    arg = (-0.5 * th[:, 1])[:, None] * p2
    rot = model == "rotation"
    if rot:
        r2 = radius**2
        kc = (0.5 * r2 * th[:, 2])[:, None]
        if total:
            arg += kc * (0.4 * p2)      # V = T - (2/5) R^2 W: -p^2 V/2 = -p^2 T/2 + p^2 R^2 W/5
    np.minimum(arg, _EXP_MAX, out=arg)
    t = np.exp(arg, out=arg)
    e = None
    if rot:
        rf, drf = rotation_factor(kc * p2, derivative=True)
        if with_w:
            if total:
                drf *= 0.5
                drf += 0.2 * rf
            else:
                drf *= 0.5
            e = drf
            e *= t
        t *= rf          # t is now tF
    tr = t
    res = y - a[:, None] * tr
    wr = w * res
    cost = np.einsum("ij,ij->i", wr, res)
    n_prod = 5 if e is not None else 3
    buf = np.empty((n_prod, n, len(p2)))
    np.multiply(w, tr, out=buf[0])
    np.multiply(wr, tr, out=buf[1])
    if e is not None:
        np.multiply(buf[0], e, out=buf[2])
        np.multiply(wr, e, out=buf[3])
        np.multiply(w, e, out=buf[4])
        buf[4] *= e
    buf[0] *= tr
    # matrix-vector products: a (many x n_p) @ (n_p x 3) matrix product goes to a
    # multithreaded GEMM that is 30x slower than three GEMVs on a loaded machine
    flat = buf.reshape(n_prod * n, -1)
    s = np.stack([flat @ pmat[:, q] for q in range(3)], axis=-1).reshape(n_prod, n, 3)
    m = np.zeros((n, 3, 3))
    g = np.zeros((n, 3))
    m[:, 0, 0] = s[0, :, 0]
    m[:, 0, 1] = m[:, 1, 0] = -0.5 * a * s[0, :, 1]
    m[:, 1, 1] = 0.25 * a * a * s[0, :, 2]
    g[:, 0] = s[1, :, 0]
    g[:, 1] = -0.5 * a * s[1, :, 1]
    if e is not None:
        ar2 = a * r2
        m[:, 0, 2] = m[:, 2, 0] = ar2 * s[2, :, 1]
        m[:, 1, 2] = m[:, 2, 1] = -0.5 * a * ar2 * s[2, :, 2]
        m[:, 2, 2] = ar2 * ar2 * s[4, :, 2]
        g[:, 2] = ar2 * s[3, :, 1]
    return cost, m, g


def _inverse_small(m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched inverse and determinant of 1x1, 2x2 or 3x3 matrices (adjugate formulas)."""
    k = m.shape[-1]
    if k == 1:
        det = m[:, 0, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            return (1.0 / det)[:, None, None], det
    if k == 2:
        det = m[:, 0, 0] * m[:, 1, 1] - m[:, 0, 1] * m[:, 1, 0]
        adj = np.empty_like(m)
        adj[:, 0, 0] = m[:, 1, 1]
        adj[:, 1, 1] = m[:, 0, 0]
        adj[:, 0, 1] = -m[:, 0, 1]
        adj[:, 1, 0] = -m[:, 1, 0]
    elif k == 3:
        adj = np.empty_like(m)
        for i in range(3):
            for j in range(3):
                r = [x for x in range(3) if x != j]
                c = [x for x in range(3) if x != i]
                minor = m[:, r[0], c[0]] * m[:, r[1], c[1]] - m[:, r[0], c[1]] * m[:, r[1], c[0]]
                adj[:, i, j] = (-1) ** (i + j) * minor
        det = np.einsum("bj,bj->b", m[:, 0, :], adj[:, :, 0])
    else:
        raise ValueError("only 1 to 3 parameters")
    with np.errstate(divide="ignore", invalid="ignore"):
        return adj / det[:, None, None], det


def _safe_inverse(m: np.ndarray) -> np.ndarray:
    """Batched inverse through Jacobi scaling; singular or non-finite -> inf."""
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.sqrt(np.diagonal(m, axis1=1, axis2=2))
        good = np.all((d > 0) & np.isfinite(d), axis=1)
        d = np.where(good[:, None], d, 1.0)
        ms = m / (d[:, :, None] * d[:, None, :])
        ms = np.where(np.isfinite(ms), ms, 0.0)
        inv, det = _inverse_small(ms)
        # det of the scaled matrix is 1 - rho^2 for two parameters: below 1e-13 the
        # parameters are not separately determined
        good &= np.isfinite(det) & (det > 1e-13)
        out = inv / (d[:, :, None] * d[:, None, :])
    out[~good] = np.inf
    return out


# --------------------------------------------------------------------------- windows
def window_grid(abs_p, min_points: int, max_windows: int) -> np.ndarray:
    """Candidate window half-widths p_max (ascending) for the p_max scan.

    Parameters
    ----------
    abs_p : ndarray, shape (n_p,)
        |p| of the (merged) sample points, s/m.
    min_points : int
        Points the smallest window must hold.
    max_windows : int
        Largest number of windows kept (evenly thinned, always keeping the widest).

    Returns
    -------
    ndarray of float, shape (n_window,); empty if no window holds ``min_points``.
    """
    levels = np.unique(abs_p)
    counts = np.searchsorted(np.sort(abs_p), levels, side="right")
    cand = levels[counts >= min_points]
    if len(cand) > max_windows:
        # the smallest windows are kept one by one (where a plateau can be short),
        # the rest thinned evenly
        head = min(3, max_windows - 1)
        rest = np.round(np.linspace(head, len(cand) - 1, max_windows - head)).astype(int)
        cand = cand[np.unique(np.r_[np.arange(head), rest])]
    return cand


def plateau_index(values, errors, *, n_sigma: float = 4.0, rel_tol: float = 0.01,
                  abs_tol: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Widest window whose fitted value stays consistent with every smaller window's.

    Parameters
    ----------
    values, errors : ndarray, shape (n_batch, n_window)
        Fitted variance and its (noise-only) standard error per window, windows
        nested and ascending.
    n_sigma : float
        Consistency threshold in standard errors of the difference.
    rel_tol, abs_tol : float
        Differences below ``max(n_sigma sd, rel_tol |V_i|) + abs_tol`` count as
        consistent (``rel_tol`` matters for noise-free data only).

    Returns
    -------
    index : ndarray of int, shape (n_batch,)
        Last window of the unbroken run of consistent windows from the first.
    consistent : ndarray of bool, shape (n_batch, n_window)
        Window j agrees with all windows i < j.

    Notes
    -----
    For nested windows the wider fit is the more efficient estimator of the same
    quantity, so var(V_i - V_j) = var(V_i) - var(V_j) for i < j (Hausman); window
    j is consistent when |V_j - V_i| <= max(n_sigma sqrt(var(V_i) - var(V_j)),
    rel_tol |V_i|) + abs_tol for every smaller window i. Comparing with every smaller
    window, not only the smallest, detects a drift with the precision of the windows
    just before it.
    Non-finite entries break the run.
    """
    vi, vj = values[:, :, None], values[:, None, :]
    ei, ej = errors[:, :, None], errors[:, None, :]
    with np.errstate(invalid="ignore"):
        sd = np.sqrt(np.maximum(ei**2 - ej**2, 0.0))
        tol = np.maximum(n_sigma * sd, rel_tol * np.abs(vi)) + abs_tol
        pair = np.abs(vj - vi) <= tol
    n_w = values.shape[1]
    lower = np.tril(np.ones((n_w, n_w), dtype=bool), k=-1).T   # [i, j] with i < j
    pair = pair | ~lower[None]
    consistent = np.all(pair, axis=1) & np.isfinite(values) & np.isfinite(errors)
    consistent[:, 0] = np.isfinite(values[:, 0])
    run = np.cumprod(consistent, axis=1).astype(bool)
    index = np.maximum(np.sum(run, axis=1) - 1, 0)
    return index, consistent
