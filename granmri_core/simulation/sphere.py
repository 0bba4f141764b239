"""Exact signal integrals of a uniform ball: whole ball and ball cut by a slab.

For a rigid sphere of uniform spin density the phase of body point r is
a + b.r for ANY motion (SPEC section 4), so the signal of the sphere, or of the
part of it inside a voxel, is a Fourier integral of a ball region at the
wave-vector b. All integrals here are normalised by the ball volume 4/3 pi R^3
(they equal the volume fraction at b = 0).

- Whole ball: F(q) = 3 (sin q - q cos q) / q^3, q = |b| R (Taylor series below
  q = 1, where the closed form cancels).
- Ball cut by a slab {lo <= n.r <= hi}: with eta = n.r, b_par = b.n and
  k = |b - b_par n|, slicing perpendicular to n gives disks of radius
  rho = sqrt(R^2 - eta^2) whose 2D Fourier transform is pi rho^2 2 J1(k rho)/(k rho):

      I = (1/V) int_lo^hi exp(i b_par eta) pi rho^2 Lambda(k rho) d eta,
      Lambda(x) = 2 J1(x) / x.

  The integrand is an entire function of eta (Lambda is a power series in
  rho^2 = R^2 - eta^2), so Gauss-Legendre converges exponentially. The
  nodes are shared by every slab a sphere touches: with M Gauss-Legendre nodes on
  [-R, R], each slab integral is the exact integral of the degree M-1
  interpolant through the nodes (cumulative "interpolatory" weights from the
  Legendre expansion). The slab pieces of a sphere therefore add up exactly
  to the M-node Gauss-Legendre value of the whole ball, and the cost is
  M evaluations per amplitude however many voxels the sphere spans.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy import special

from ..errors import InputError

__all__ = [
    "QUAD_LADDER",
    "DEFAULT_QUAD_TOL",
    "ball_factor",
    "disk_factor",
    "nodes_for",
    "cumulative_weights",
    "ball_slab_signal",
    "phasors",
]

#: Node counts the automatic rule chooses from (even, so nodes pair up as +-t).
QUAD_LADDER = (8, 10, 12, 14, 16, 18, 20, 22, 24, 28, 32, 36, 40, 48, 56, 64, 72, 80, 96, 112,
               128, 160, 192, 256, 320, 384, 512)
#: Target absolute error of the automatic node rule (units of one whole sphere).
DEFAULT_QUAD_TOL = 1e-10

# Taylor coefficients of F(q) = sum_m (-1)^m 6 (m + 1) q^(2m) / (2m + 3)!; below
# q = 1 the closed form loses up to ~1/q^2 digits, the series (16 terms) none.
_F_SERIES = tuple((-1.0) ** m * 6.0 * (m + 1) / math.factorial(2 * m + 3) for m in range(16))
_F_SERIES_LIMIT = 1.0
# Lambda(x) = 1 - x^2/8 + x^4/192 - x^6/9216 below this (remainder < 1e-22).
_DISK_SERIES_LIMIT = 1e-3


def ball_factor(q) -> np.ndarray:
    """Normalised Fourier transform of a uniform ball, F(q) = 3 (sin q - q cos q)/q^3.

    Parameters
    ----------
    q : array_like
        |b| R, dimensionless (any sign; F is even).

    Returns
    -------
    ndarray
        F(q), real, F(0) = 1; shape of ``q``.
    """
    q = np.abs(np.asarray(q, dtype=np.float64))
    if q.ndim == 0:
        return ball_factor(q.reshape(1)).reshape(())
    out = np.empty_like(q)
    small = q < _F_SERIES_LIMIT
    if small.any():
        q2 = q[small] ** 2
        acc = np.full_like(q2, _F_SERIES[-1])
        for coeff in _F_SERIES[-2::-1]:
            acc = acc * q2 + coeff
        out[small] = acc
    big = ~small
    if big.any():
        qb = q[big]
        out[big] = 3.0 * (np.sin(qb) - qb * np.cos(qb)) / qb**3
    return out


def disk_factor(x) -> np.ndarray:
    """Normalised Fourier transform of a uniform disk, Lambda(x) = 2 J1(x)/x, Lambda(0) = 1."""
    x = np.abs(np.asarray(x, dtype=np.float64))
    if x.ndim == 0:
        return disk_factor(x.reshape(1)).reshape(())
    small = x < _DISK_SERIES_LIMIT
    with np.errstate(invalid="ignore", divide="ignore"):
        out = special.j1(x)
        out /= x
        out *= 2.0
    if small.any():
        x2 = x[small] ** 2
        out[small] = 1.0 - x2 / 8.0 + x2 * x2 / 192.0 - x2**3 / 9216.0
    return out


def nodes_for(q_max, tol: float = DEFAULT_QUAD_TOL) -> np.ndarray:
    """Gauss-Legendre node count the slab integral needs for |b| R <= q_max.

    The rule M >= q + 3.2 sqrt(q) + 9 + (log10(1/tol) - 10), rounded up to the
    next entry of :data:`QUAD_LADDER`, was calibrated against 256-node
    references over random slabs and directions for q = 0.1 ... 150 and
    tol = 1e-6 ... 1e-12 (the smallest sufficient M was 8, 12, 16, 20, 30, 42,
    54, 76, 110, 154, 184 at q = 0.1, 1, 3, 5, 12, 20, 30, 50, 80, 120, 150 for
    tol = 1e-10); the rule and the rounding leave a margin of 2 or more nodes.

    Parameters
    ----------
    q_max : array_like
        Largest |b| R over the amplitudes, dimensionless.
    tol : float
        Target absolute error per sphere (units of one whole sphere).

    Returns
    -------
    ndarray of int, shape of ``q_max``.
    """
    q = np.abs(np.asarray(q_max, dtype=np.float64))
    if not (math.isfinite(tol) and 0 < tol < 1):
        raise InputError("quad_tol", tol, "a tolerance between 0 and 1")
    need = q + 3.2 * np.sqrt(q) + 9.0 + (math.log10(1.0 / tol) - 10.0)
    ladder = np.asarray(QUAD_LADDER)
    idx = np.searchsorted(ladder, need, side="left")
    if np.any(idx >= ladder.size):
        raise InputError("|b| R", float(q.max()), "at most ~420 (rotation moment beyond the "
                         "quadrature ladder: lower the gradient or pass n_nodes)")
    return ladder[idx]


@lru_cache(maxsize=32)
def _rule(n_nodes: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on [-1, 1], and cumulative-weight matrices.

    ``g`` (M, M) maps L(t) = [(t+1)/2, (P_2 - P_0)/2, ..., (P_M - P_{M-2})/2] to
    the integrals Q_m(t) = int_{-1}^t l_m of the Lagrange basis: Q = L @ g.
    ``g_pair`` (M, M) gives instead [Q_+ + Q_-, Q_+ - Q_-] over the node pairs
    (+x_m, -x_m), m over the positive nodes, which multiply cos and sin of an
    odd phase.
    """
    x, w = np.polynomial.legendre.leggauss(n_nodes)
    # Discrete orthogonality: l_m = w_m sum_n (2n+1)/2 P_n(x_m) P_n, exact for n < M.
    basis = _legendre_table(x, n_nodes - 1)  # (M, M): P_n(x_m)
    g = (basis * w[:, None]).T.copy()  # (n, m)
    half = n_nodes // 2
    plus, minus = g[:, half:], g[:, half - 1::-1]
    g_pair = np.concatenate([plus + minus, plus - minus], axis=1)
    return x, w, g, g_pair


def _legendre_table(t: np.ndarray, n_max: int) -> np.ndarray:
    """P_0..P_n_max at ``t``, shape t.shape + (n_max + 1,)."""
    out = np.empty(t.shape + (n_max + 1,))
    out[..., 0] = 1.0
    if n_max >= 1:
        out[..., 1] = t
    for n in range(1, n_max):
        out[..., n + 1] = ((2 * n + 1) * t * out[..., n] - n * out[..., n - 1]) / (n + 1)
    return out


def cumulative_weights(t, n_nodes: int) -> np.ndarray:
    """Integrals of the Gauss-Legendre Lagrange basis from -1 to ``t``.

    Parameters
    ----------
    t : array_like
        Upper limits in [-1, 1] (clipped).
    n_nodes : int

    Returns
    -------
    ndarray, shape t.shape + (n_nodes,)
        Q_m(t) = int_{-1}^t l_m(s) ds; Q(1) are the Gauss-Legendre weights and
        sum_m Q_m(t) f(x_m) integrates the interpolant of f exactly.
    """
    t = np.asarray(t, dtype=np.float64)
    return np.moveaxis(_cumulative_weights_first(t.ravel(), n_nodes), 0, -1).reshape(
        t.shape + (n_nodes,))


def _legendre_integrals(t: np.ndarray, n_nodes: int) -> np.ndarray:
    """L_0 = (t+1)/2, L_n = (P_{n+1} - P_{n-1})/2 for n < M: shape (M, t.size)."""
    t = np.clip(t, -1.0, 1.0)
    lvec = np.empty((n_nodes, t.size))
    p_prev, p_cur = np.ones_like(t), t.copy()
    lvec[0] = 0.5 * (t + 1.0)
    for n in range(1, n_nodes):
        p_next = ((2 * n + 1) * t * p_cur - n * p_prev) / (n + 1)
        np.subtract(p_next, p_prev, out=lvec[n])
        lvec[n] *= 0.5
        p_prev, p_cur = p_cur, p_next
    return lvec


def _cumulative_weights_first(t: np.ndarray, n_nodes: int) -> np.ndarray:
    """Node-first cumulative weights, shape (n_nodes, t.size), for 1-D ``t``."""
    return _rule(n_nodes)[2].T @ _legendre_integrals(t, n_nodes)


def _is_arithmetic(mags: np.ndarray) -> bool:
    if mags.size < 3:
        return False
    step = np.diff(mags)
    return bool(np.all(np.abs(step - step[0]) <= 1e-12 * np.abs(mags).max()) and step[0] != 0)


def phasors(phase, mags, *, mags_first: bool = False) -> np.ndarray:
    """exp(i phase * mags) for every phase and magnitude.

    Parameters
    ----------
    phase : array_like, any shape
    mags : array_like, shape (n,)
    mags_first : bool
        Return shape (n,) + phase.shape (contiguous per magnitude) instead of
        phase.shape + (n,).

    Notes
    -----
    For an arithmetic progression of ``mags`` (the usual linspace grid) the
    powers are built by repeated multiplication, 2 complex exponentials per
    phase instead of n; the rounding error grows like n * 1e-16.
    """
    phase = np.asarray(phase, dtype=np.float64)
    mags = np.asarray(mags, dtype=np.float64)
    if not _is_arithmetic(mags):
        out = np.exp(1j * np.multiply.outer(mags, phase))
    else:
        out = np.empty((mags.size,) + phase.shape, dtype=np.complex128)
        out[0] = np.exp(1j * mags[0] * phase)
        step = np.exp(1j * (mags[1] - mags[0]) * phase)
        for k in range(1, mags.size):
            np.multiply(out[k - 1], step, out=out[k])
    return out if mags_first else np.moveaxis(out, 0, -1)


@lru_cache(maxsize=64)
def _sigma_rule(n_nodes: int, targets: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Chebyshev points in sigma and the interpolation matrix to ``targets``.

    Returns the positive points (h,) with h = n_nodes/2, and a real matrix
    (2h, 2 n_target) that maps [Re values at the points, Im values at the points]
    to interleaved (Re, Im) values at the targets, interpolating the real part
    as an even function and the imaginary part as an odd one.
    """
    n = n_nodes
    theta = (2 * np.arange(n) + 1) * math.pi / (2 * n)
    pts = np.cos(theta)  # descending, pts[n-1-i] = -pts[i]
    bary = (-1.0) ** np.arange(n) * np.sin(theta)
    tgt = np.asarray(targets)
    diff = tgt[:, None] - pts[None, :]
    hit = np.abs(diff) < 1e-14
    with np.errstate(divide="ignore", invalid="ignore"):
        c = bary[None, :] / diff
        mat = c / c.sum(axis=1, keepdims=True)
    rows = hit.any(axis=1)
    mat[rows] = hit[rows].astype(float)
    half = n // 2
    pos = mat[:, :half]
    neg = mat[:, n - 1:half - 1:-1]  # neg[:, i] multiplies the value at -pts[i]
    fold = np.zeros((2 * half, 2 * tgt.size))
    fold[:half, 0::2] = (pos + neg).T
    fold[half:, 1::2] = (pos - neg).T
    return pts[:half].copy(), fold


def _slab_pieces(u: np.ndarray, v: np.ndarray, t_edges: np.ndarray, mags: np.ndarray,
                 n_nodes: int) -> np.ndarray:
    """Slab integrals of many spheres at many amplitudes (hot path).

    Parameters
    ----------
    u, v : ndarray, shape (n,)
        b_par R and |b_perp| R at unit amplitude.
    t_edges : ndarray, shape (n, k + 1)
        Non-decreasing limits of k adjacent slabs along the normal, in units of
        R, within [-1, 1].
    mags : ndarray, shape (n_s,)
        Amplitude magnitudes (>= 0) multiplying u and v.
    n_nodes : int
        Even Gauss-Legendre node count, chosen for q_max = max(mags) |(u, v)|.

    Returns
    -------
    ndarray, complex, shape (n, k, n_s)
        Normalised integrals; slabs tiling [-1, 1] add up to the M-node
        Gauss-Legendre value of the whole ball.

    Notes
    -----
    Each slab integral is an entire function of the amplitude s of exponential
    type q_max, even in s for its real part and odd for its imaginary part.
    When there are more magnitudes than M/2 it is evaluated at the M/2 positive
    Chebyshev points of s/s_max in [-1, 1] and interpolated to ``mags`` (the
    same polynomial-approximation bound as the M-node quadrature in eta): the
    cost per sphere is (M/2)^2 instead of (M/2) n_s disk factors.
    """
    x, _, _, g_pair = _rule(n_nodes)
    n, k1 = t_edges.shape
    k = k1 - 1
    half = n_nodes // 2
    xp = x[half:]  # positive nodes; x[half - 1 - m] = -xp[m]
    # cumulative [even | odd] pair weights at every edge, then per slab: (n, k, M)
    # batched per sphere (small GEMMs, single-threaded: see the fold product below)
    lvec = _legendre_integrals(t_edges.ravel(), n_nodes).T.reshape(n, k1, n_nodes)
    q = np.matmul(lvec, g_pair)
    dq = q[:, 1:] - q[:, :-1]
    even, odd = dq[..., :half], dq[..., half:]  # multiply cos(s u x) and sin(s u x)
    rho = np.sqrt(1.0 - xp * xp)
    s_max = float(mags.max()) if mags.size else 0.0
    interpolate = half < mags.size and s_max > 0
    if interpolate:
        sig, fold = _sigma_rule(n_nodes, tuple(mags / s_max))
        svals = s_max * sig
    else:
        svals = mags
    # (n, half, n_s'): 3/4 (1 - x^2) Lambda(s v rho), and the phase s u x
    amp = disk_factor(v[:, None, None] * (rho[None, :, None] * svals[None, None, :]))
    amp *= (0.75 * rho * rho)[None, :, None]
    arg = u[:, None, None] * (xp[:, None] * svals[None, :])[None]
    ns = svals.size
    nodes = np.empty((n, k, 2 * ns))
    np.matmul(even, amp * np.cos(arg), out=nodes[:, :, :ns])
    np.matmul(odd, amp * np.sin(arg), out=nodes[:, :, ns:])
    if interpolate:
        # batched (not one large) product: small per-sphere GEMMs stay single-threaded
        out = np.matmul(nodes, fold)  # (n, k, 2 n_mag): interleaved (Re, Im)
    else:
        out = np.empty((n, k, 2 * mags.size))
        out[..., 0::2] = nodes[..., :ns]
        out[..., 1::2] = nodes[..., ns:]
    return out.view(np.complex128)


def ball_slab_signal(b_par, b_perp, lo, hi, radius=1.0, n_nodes: int | None = None,
                     tol: float = DEFAULT_QUAD_TOL) -> np.ndarray:
    """Normalised Fourier integral of a ball cut by a slab.

    (3 / (4 pi R^3)) * integral over {|r| <= R, lo <= n.r <= hi} of exp(i b.r) d^3r.

    Parameters
    ----------
    b_par : array_like
        Component of b along the slab normal n, rad/m.
    b_perp : array_like
        Magnitude of the component of b perpendicular to n, rad/m.
    lo, hi : array_like
        Slab limits along n measured from the ball centre, m (any values; the
        slab is clipped to the ball).
    radius : array_like
        Ball radius R, m.
    n_nodes : int, optional
        Gauss-Legendre nodes (even); default from :func:`nodes_for` for ``tol``.
    tol : float

    Returns
    -------
    ndarray of complex128, broadcast shape of the inputs.
        Equals the slab volume fraction at b = 0 and ``ball_factor(|b| R)`` for
        a slab containing the ball.
    """
    arrays = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64)
                                   for a in (b_par, b_perp, lo, hi, radius)))
    shape = arrays[0].shape
    bp, bq, lo_, hi_, r = (a.ravel() for a in arrays)
    if np.any(r <= 0) or not all(np.all(np.isfinite(a)) for a in (bp, bq, lo_, hi_, r)):
        raise InputError("ball_slab_signal", "non-finite input or radius <= 0",
                         "finite values and positive radius")
    u, v = bp * r, np.abs(bq) * r
    t_edges = np.clip(np.stack([np.minimum(lo_, hi_), np.maximum(lo_, hi_)], axis=1)
                      / r[:, None], -1.0, 1.0)
    out = np.empty(bp.size, dtype=np.complex128)
    m = (np.full(bp.size, int(n_nodes)) if n_nodes is not None
         else nodes_for(np.hypot(u, v), tol))
    if np.any(m % 2):
        raise InputError("n_nodes", n_nodes, "an even number of Gauss-Legendre nodes")
    for n_m in np.unique(m):
        sel = m == n_m
        out[sel] = _slab_pieces(u[sel], v[sel], t_edges[sel], np.ones(1), int(n_m))[:, 0, 0]
    return out.reshape(shape)
