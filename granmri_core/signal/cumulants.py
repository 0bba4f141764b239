"""Cumulant fits of PFG signals: even cumulants from the attenuation, odd ones from the phase.

The normalised signal of a voxel is the characteristic function of the spin displacements
(per unit encoding, a velocity): S(p)/S0 = E[exp(i p v)]. Its logarithm is the cumulant series

    ln S/S0 = i k1 p - k2 p^2/2 - i k3 p^3/6 + k4 p^4/24 + ... ,

exact for any velocity distribution as p -> 0 (SPEC section 8): k1 is the volume-weighted
mean spin velocity, k2 its variance (translation, rotation and their cross term together) and
k4/k2^2 the excess kurtosis, which measures how heterogeneous the agitation in the voxel is
(a Gaussian ensemble has 0, homogeneous isotropic rotation 9/7, a mixture of Gaussians
3 Var(tau)/E[tau]^2 for variances proportional to tau).

Vectorised over a batch of curves, arrays ``(n_batch, n_p)``; weights are inverse variances and
a weight of 0 removes a point (that is how fit windows are expressed):

- :func:`fit_even` - y = exp(c0 + sum_k c_k (p/s)^(2k)), k = 1..order, on the phase-corrected
  real part, by Gauss-Newton from the log-linear solution (no Python loop over curves);
- :func:`fit_odd` - phase(p) = b0 + sum_k b_k (p/s)^(2k-1), linear weighted least squares.

``s`` is each curve's largest weighted |p|, so the coefficients are O(1) whatever the window.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from .._blas import serial_blas

__all__ = ["EvenFit", "OddFit", "abs_groups", "sum_by_abs", "fit_even", "fit_odd",
           "excess_kurtosis", "solve_normal"]

#: Signal-to-noise ratio below which a point does not enter the log-linear starting value.
_START_SNR = 3.0
_ITERATIONS = 12
#: Gauss-Newton steps below this (scaled coefficients) end a curve's iterations.
STEP_TOL = 1e-11
#: ... or below this fraction of the parameters' standard errors, for an accepted step whose
#: Levenberg damping was at most STEP_REL_DAMPING: it saves the last 2-3 iterations of curves
#: that would only polish rounding (k2 stays within 1e-4 of its standard error of the full
#: minimum: tests/signal/test_cumulants.py against scipy's least_squares).
STEP_REL = 1e-4
STEP_REL_DAMPING = 1e-2
#: Curves per block of :func:`fit_even` (its per-iteration arrays stay in cache).
FIT_BLOCK = 4096


@dataclass(frozen=True)
class EvenFit:
    """Result of :func:`fit_even` (arrays of shape (n_batch,) unless noted).

    Attributes
    ----------
    amplitude : ndarray
        exp(c0): the fitted S/S0 at p = 0.
    k2, k2_err : ndarray
        Second cumulant (variance of the spin velocities), m^2/s^2, and its standard error.
    k4, k4_err, cov24 : ndarray
        Fourth cumulant, m^4/s^4 (NaN for order 1), its error and cov(k2, k4).
    chi2 : ndarray
        Weighted residual sum of squares.
    dof : ndarray of int
        Points used minus parameters.
    ok : ndarray of bool
        Finite parameters and covariance, enough points.
    """

    amplitude: np.ndarray
    k2: np.ndarray
    k2_err: np.ndarray
    k4: np.ndarray
    k4_err: np.ndarray
    cov24: np.ndarray
    chi2: np.ndarray
    dof: np.ndarray
    ok: np.ndarray


@dataclass(frozen=True)
class OddFit:
    """Result of :func:`fit_odd` (arrays of shape (n_batch,)).

    Attributes
    ----------
    offset : ndarray
        b0, rad.
    k1, k1_err : ndarray
        First cumulant (mean spin velocity), m/s, and its standard error.
    k3 : ndarray
        Third cumulant, m^3/s^3 (NaN for order 1).
    chi2 : ndarray
    dof : ndarray of int
    ok : ndarray of bool
    """

    offset: np.ndarray
    k1: np.ndarray
    k1_err: np.ndarray
    k3: np.ndarray
    chi2: np.ndarray
    dof: np.ndarray
    ok: np.ndarray


def abs_groups(p):
    """Distinct |p| (to 1e-9 of the largest) and each point's group: ``(values, inverse)``.

    A grid symmetric about 0 built in floating point (``linspace(-a, a, n)``) has +p and -p
    that differ in the last bits; they are one |p|.
    """
    ap = np.abs(np.asarray(p, dtype=np.float64))
    top = float(ap.max()) if ap.size else 1.0
    key = np.round(ap / (top if top > 0 else 1.0) * 1e9)
    _, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    return ap[first], inverse


def sum_by_abs(p, *arrays):
    """Sums of each array's last axis (the points ``p``) over the groups of equal |p|.

    Returns the distinct |p| (:func:`abs_groups`) and the summed arrays, last axis n_groups.
    Groups of one or two points (+p and -p: every merged grid) are two gathers and an add,
    the same sums in the same order as a ``reduceat`` over the columns ordered by group, which
    serves larger groups (~7x slower on (4096, 64) rows: it works across the fast axis).
    """
    values, inverse = abs_groups(p)
    order = np.argsort(inverse, kind="stable")
    starts = np.flatnonzero(np.r_[True, np.diff(inverse[order]) != 0])
    sizes = np.diff(np.r_[starts, len(order)])
    pair = np.flatnonzero(sizes == 2)
    # the pairs as one slice of groups (a symmetric grid: all of them, or all but |p| = 0)
    if sizes.size and sizes.max() <= 2 and (len(pair) == 0 or pair[-1] - pair[0] + 1 == len(pair)):
        first = order[starts]
        second = order[starts[pair] + 1]
        cols = slice(pair[0], pair[-1] + 1) if len(pair) else slice(0, 0)
        out = []
        for a in arrays:
            a = np.asarray(a)
            if a.dtype == bool:   # counts, as reduceat gives
                a = a.astype(np.intp)
            if len(pair) == len(first):
                total = np.take(a, first, axis=-1)
                total += np.take(a, second, axis=-1)
            else:
                total = np.take(a, first, axis=-1)
                total[..., cols] += np.take(a, second, axis=-1)
            out.append(total)
        return values, out
    return values, [np.add.reduceat(np.asarray(a)[..., order], starts, axis=-1)
                    for a in arrays]


def _scale(p, w):
    """Largest |p| with weight > 0 per curve (1 where none)."""
    s = np.max(np.where(w > 0, np.abs(p)[None, :], 0.0), axis=1)
    return np.where(s > 0, s, 1.0)


def _normal(w, jac, r):
    """Normal equations J^T W J and J^T W r of a batch: (n, k, k) and (n, k)."""
    wj = jac * w[..., None]
    return np.matmul(wj.transpose(0, 2, 1), jac), np.matmul(wj.transpose(0, 2, 1),
                                                            r[..., None])[..., 0]


def _spd_inverse(a):
    """Inverse and determinant of a batch of symmetric positive definite matrices.

    ``a`` is laid out (k, k, B), the batch last and contiguous, and so is the inverse: the
    Cholesky factorisation is written out over the (tiny) k, every operation a contiguous
    pass over the batch (for k <= 5 ~4x faster than LAPACK's per-matrix ``inv`` + ``det``
    on large batches). Pivots <= 0 (singular or indefinite) give det 0 and a garbage inverse
    (masked by the caller).
    """
    k = a.shape[0]
    low = np.zeros_like(a)
    det = np.ones(a.shape[2:])
    for j in range(k):
        piv = a[j, j] - np.sum(low[j, :j] ** 2, axis=0)
        det = det * np.where(piv > 0, piv, 0.0)
        d = np.sqrt(np.where(piv > 0, piv, 1.0))
        low[j, j] = d
        for i in range(j + 1, k):
            low[i, j] = (a[i, j] - np.sum(low[i, :j] * low[j, :j], axis=0)) / d
    li = np.zeros_like(low)
    for i in range(k):
        li[i, i] = 1.0 / low[i, i]
        for j in range(i):
            li[i, j] = -np.sum(low[i, j:i] * li[j:i, j], axis=0) / low[i, i]
    inv = np.empty_like(a)
    for i in range(k):
        for j in range(i + 1):
            # (L^-1)^T L^-1: only rows >= max(i, j) of L^-1 are non-zero in columns i, j
            inv[i, j] = np.sum(li[i:, i] * li[i:, j], axis=0)
            inv[j, i] = inv[i, j]
    return inv, det


def solve_normal(m, g):
    """Batched solve of the normal equations m x = g with Jacobi scaling.

    ``m`` (B, k, k) must be symmetric positive semi-definite (a J^T W J with W >= 0);
    singular systems (determinant of the unit-diagonal scaled matrix <= 1e-14) give NaN.
    Returns x (B, k) and m^-1 (B, k, k).

    Notes
    -----
    Everything runs in the (k, k, B) layout (one transposed copy in, one out), so each step
    is a contiguous pass over the batch rather than a strided one over k.
    """
    k = m.shape[-1]
    # copies (scaled in place below): a (1, k, k) batch moved would still be contiguous, and
    # the caller's arrays must not change
    a = np.array(np.moveaxis(m, 0, -1), dtype=np.float64, order="C")    # (k, k, B)
    gs = np.array(np.asarray(g).T, dtype=np.float64, order="C")         # (k, B)
    d = np.sqrt(np.abs(a[np.arange(k), np.arange(k)]))                  # (k, B)
    good = np.all((d > 0) & np.isfinite(d), axis=0)
    d = np.where(good, d, 1.0)
    a /= d[:, None, :] * d[None, :, :]
    gs /= d
    good &= np.all(np.isfinite(a), axis=(0, 1)) & np.all(np.isfinite(gs), axis=0)
    if not good.all():
        bad = ~good
        a[:, :, bad] = np.eye(k)[:, :, None]
        gs[:, bad] = 0.0
    inv, det = _spd_inverse(a)
    ok = good & (det > 1e-14)
    x = np.einsum("ijb,jb->ib", inv, gs) / d
    inv /= d[:, None, :] * d[None, :, :]
    x[:, ~ok] = np.nan
    inv[:, :, ~ok] = np.nan
    return x.T, np.moveaxis(inv, -1, 0)


@serial_blas
def fit_even(p, y, w, order: int, *, start=None, scale=None,
             iterations: int = _ITERATIONS) -> EvenFit:
    """Fit y = a exp(-k2 p^2/2 + k4 p^4/24 - k6 p^6/720 ...) up to p^(2 order).

    Parameters
    ----------
    p : ndarray, shape (n_p,)
        s/m.
    y : ndarray, shape (n_batch, n_p)
        Phase-corrected real part of S/S0.
    w : ndarray, shape (n_batch, n_p)
        Inverse variances of ``y`` (0 excludes a point).
    order : {1, 2, 3, 4}
        Highest even cumulant order / 2 (1: Gaussian, 2: with k4, 3: with k6).
    start : ndarray, shape (n_batch, order + 1), optional
        Starting coefficients c0..c_order for the basis (p/scale)^(2k); default: the
        weighted log-linear fit.
    scale : float or ndarray (n_batch,), optional
        The p scale of the basis (default: each curve's largest weighted |p|).
    iterations : int
        Gauss-Newton (Levenberg) iterations.

    Returns
    -------
    EvenFit

    Notes
    -----
    The starting value is the weighted log-linear fit of ln y (weights w y^2, points above
    3 noise standard deviations); Gauss-Newton with Levenberg damping then fits y itself, so
    points near the noise floor carry their proper weight and no log bias remains.

    The model depends on p only through p^2, so the points at +p and -p are one point of
    weight w+ + w- at their weighted mean (the normal equations, and so every iterate, are
    the same; chi^2 differs by a constant that is added back), and every curve shares one
    basis in (p / max scale)^2 (a reparametrisation: the solves are Jacobi-scaled and the
    convergence test is made in each curve's own scale). The iterations are then two matrix
    products over the distinct |p| per step, with no per-curve basis.
    """
    p = np.asarray(p, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    n = y.shape[0]
    s = _scale(p, np.where(np.isfinite(y), np.asarray(w, dtype=np.float64), 0.0)) \
        if scale is None else np.broadcast_to(np.asarray(scale, float), (n,))
    w = np.broadcast_to(np.asarray(w, dtype=np.float64), y.shape)
    if start is not None:
        start = np.asarray(start, dtype=np.float64)
    if n <= FIT_BLOCK:
        return _fit_even_block(p, y, w, order, start, s, iterations)
    # blocks of curves keep the (block, n_p) arrays of every iteration in cache
    parts = [_fit_even_block(p, y[sl], w[sl], order, None if start is None else start[sl],
                             s[sl], iterations)
             for sl in (slice(i, i + FIT_BLOCK) for i in range(0, n, FIT_BLOCK))]
    return EvenFit(**{f.name: np.concatenate([getattr(x, f.name) for x in parts])
                      for f in dataclasses.fields(EvenFit)})


def _fit_even_block(p, y, w, order, start, s, iterations):
    """:func:`fit_even` of one block of curves (``s``: their basis scales, (n,))."""
    p = np.asarray(p, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    w = np.where(np.isfinite(y), np.asarray(w, dtype=np.float64), 0.0)
    y = np.where(w > 0, y, 0.0)
    n, n_p = y.shape
    k = order + 1
    big = float(np.max(s)) if n else 1.0
    powers = np.arange(k)
    # coefficients in each curve's own scale = shared ones * fac (fac <= 1)
    fac = (s[:, None] / big) ** (2 * powers[None, :])
    # distinct |p| with any weight: the merged points (columns grouped by |p|, then summed
    # per group: a reduceat, cheaper than a product with the one-hot matrix)
    wy = w * y
    uniq, (wsum, wysum) = sum_by_abs(p, w, wy)
    keep = np.any(wsum > 0, axis=0)
    if not keep.all():
        wsum, wysum, uniq = wsum[:, keep], wysum[:, keep], uniq[keep]
    ybar = np.divide(wysum, wsum, out=np.zeros_like(wsum), where=wsum > 0)
    # chi^2 = sum w (y - f)^2 = sum W (ybar - f)^2 + const
    const = np.einsum("ij,ij->i", wy, y) - np.einsum("ij,ij->i", wysum, ybar)
    basis = ((uniq / big) ** 2)[:, None] ** powers[None, :]            # (n_u, k)
    outer = (basis[:, :, None] * basis[:, None, :]).reshape(len(uniq), k * k)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        if start is None:
            # the log-linear start on the merged points (SNR cut on the merged point)
            use = (wsum > 0) & (ybar * np.sqrt(wsum) > _START_SNR)
            wl = np.where(use, wsum * ybar * ybar, 0.0)
            z = np.log(np.where(use, ybar, 1.0))
            theta, _ = solve_normal((wl @ outer).reshape(n, k, k), (wl * z) @ basis)
        else:
            theta = np.array(start, dtype=np.float64) / fac
        theta = np.where(np.isfinite(theta), theta, 0.0)
        lam = np.full(n, 1e-3)
        eye = np.eye(k)
        f = np.exp(np.clip(theta @ basis.T, -700, 700))
        res = ybar - f
        cost = np.einsum("ij,ij->i", wsum * res, res)
        # only curves still moving are iterated: a step below STEP_TOL (coefficients are O(1)
        # in each curve's scaled basis) changes k2 by less than ~1e-11 relative
        active = np.ones(n, bool)
        for _ in range(iterations):
            a = np.flatnonzero(active)
            if a.size == 0:
                break
            every = a.size == n
            wa, ya, fa, ra, tha, la = ((x if every else x[a])
                                       for x in (wsum, ybar, f, res, theta, lam))
            wf = wa * fa
            g = (wf * ra) @ basis
            wf *= fa
            m = (wf @ outer).reshape(-1, k, k)
            damp = m + la[:, None, None] * np.diagonal(m, axis1=1, axis2=2)[:, :, None] * eye
            step, inv = solve_normal(damp, g)
            step = np.where(np.isfinite(step), step, 0.0)
            trial = tha + step
            f_new = np.exp(np.clip(trial @ basis.T, -700, 700))
            r_new = ya - f_new
            c_new = np.einsum("ij,ij->i", wa * r_new, r_new)
            better = np.isfinite(c_new) & (c_new <= cost[a])
            theta[a] = np.where(better[:, None], trial, tha)
            f[a] = np.where(better[:, None], f_new, fa)
            res[a] = np.where(better[:, None], r_new, ra)
            cost[a] = np.where(better, c_new, cost[a])
            lam[a] = np.where(better, la * 0.3, la * 10.0)
            small = np.all(np.abs(step * (fac if every else fac[a])) <= STEP_TOL, axis=1)
            # an accepted, barely damped step this far below the standard errors leaves the
            # remaining distance to the minimum ~lam times smaller still
            sd = np.sqrt(np.abs(np.diagonal(inv, axis1=1, axis2=2)))
            small |= better & (la <= STEP_REL_DAMPING) & np.all(
                np.abs(step) <= STEP_REL * sd, axis=1)
            active[a[small]] = False
        m = ((wsum * f * f) @ outer).reshape(n, k, k)
        _, cov = solve_normal(m, np.zeros((n, k)))
        cost = cost + const
        n_pts = np.count_nonzero(w > 0, axis=1)
        dof = n_pts - k
        ok = np.all(np.isfinite(theta), axis=1) & np.all(np.isfinite(cov), axis=(1, 2)) \
            & (dof >= 0) & np.isfinite(cost)
        s2 = big * big
        k2 = -2.0 * theta[:, 1] / s2
        k2_err = 2.0 * np.sqrt(np.maximum(cov[:, 1, 1], 0.0)) / s2
        if order >= 2:
            k4 = 24.0 * theta[:, 2] / s2**2
            k4_err = 24.0 * np.sqrt(np.maximum(cov[:, 2, 2], 0.0)) / s2**2
            cov24 = -48.0 * cov[:, 1, 2] / s2**3
        else:
            k4 = k4_err = cov24 = np.full(n, np.nan)
        amp = np.exp(theta[:, 0])
    bad = ~ok
    for arr in (amp, k2, k2_err, k4, k4_err, cov24):
        arr[bad] = np.nan
    return EvenFit(amplitude=amp, k2=k2, k2_err=k2_err, k4=k4, k4_err=k4_err, cov24=cov24,
                   chi2=cost, dof=dof, ok=ok)


def fit_odd(p, phase, w, order: int) -> OddFit:
    """Weighted least squares phase = b0 + k1 p - k3 p^3/6 (order 2) or b0 + k1 p (order 1).

    Parameters
    ----------
    p : ndarray, shape (n_p,)
        s/m.
    phase : ndarray, shape (n_batch, n_p)
        Unwrapped phase, rad.
    w : ndarray, shape (n_batch, n_p)
        Inverse variances of the phase (|S|^2 / sigma^2 per point; 0 excludes).
    order : {1, 2}

    Returns
    -------
    OddFit
    """
    p = np.asarray(p, dtype=np.float64)
    w = np.where(np.isfinite(phase), np.asarray(w, dtype=np.float64), 0.0)
    phase = np.where(w > 0, phase, 0.0)
    n = phase.shape[0]
    s = _scale(p, w)
    x = p[None, :] / s[:, None]
    cols = [np.ones_like(x), x] + ([x**3] if order >= 2 else [])
    basis = np.stack(cols, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        m, g = _normal(w, basis, phase)
        b, cov = solve_normal(m, g)
        res = phase - np.einsum("bjk,bk->bj", basis, b)
        chi2 = np.sum(w * res * res, axis=1)
        dof = np.count_nonzero(w > 0, axis=1) - basis.shape[-1]
        ok = np.all(np.isfinite(b), axis=1) & (dof >= 0)
        k1 = b[:, 1] / s
        k1_err = np.sqrt(np.maximum(cov[:, 1, 1], 0.0)) / s
        k3 = -6.0 * b[:, 2] / s**3 if order >= 2 else np.full(n, np.nan)
    return OddFit(offset=b[:, 0], k1=np.where(ok, k1, np.nan), k1_err=np.where(ok, k1_err, np.nan),
                  k3=np.where(ok, k3, np.nan), chi2=chi2, dof=dof, ok=ok)


def excess_kurtosis(k2, k2_err, k4, k4_err, cov24):
    """k4 / k2^2 and its standard error (first-order propagation).

    Parameters
    ----------
    k2, k2_err, k4, k4_err, cov24 : ndarray
        As in :class:`EvenFit`.

    Returns
    -------
    kurtosis, kurtosis_err : ndarray
        Dimensionless.
    """
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        kurt = k4 / k2**2
        d2 = -2.0 * k4 / k2**3
        d4 = 1.0 / k2**2
        var = d2**2 * k2_err**2 + d4**2 * k4_err**2 + 2.0 * d2 * d4 * cov24
        return kurt, np.sqrt(np.maximum(var, 0.0))
