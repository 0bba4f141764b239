"""Exact volumes of spheres inside boxes and cylindrical shells.

Boxes: a 1D integral of closed-form cross-section areas (a disk inside a rectangle, four
quadrant areas). The integrand is analytic except where the section changes topology, so the
integral is split there and taken by vectorised adaptive Gauss-Kronrod (see
:func:`_section_pieces`); :data:`QUADRATURE_TOL` sets the accuracy.

Cylinders and shells: closed form, complete elliptic integrals (:func:`cylinder_volume`),
exact to a few ulp of the sphere volume. The previous quadrature (a disk inside a straight
strip, sectioned perpendicular to the tangential direction) stays as ``method="quadrature"``,
the reference. ``tests/geometry`` measures both against mpmath, independent nested quadrature
and Monte-Carlo. Used by :func:`granmri_core.geometry.roi.roi_overlaps`.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import special

from ..errors import InputError

__all__ = [
    "QUADRATURE_TOL",
    "disk_rectangle_area",
    "sphere_box_volume_fraction",
    "sphere_shell_volume_fraction",
    "prism_slices",
    "cylinder_volume",
]

#: Target absolute error of every exact volume fraction, as a fraction of the sphere volume.
#: The test |K15 - G7| <= tol is conservative: measured errors are ~1000x smaller
#: (max 1.4e-11 for paper-bar voxels, < 1e-15 for shells; tests/test_roi.py).
QUADRATURE_TOL = 1e-8
# Spheres per block of the vectorised quadrature (bounds temporaries to ~100 MB).
_BLOCK = 4096
# Bisection levels of the adaptive quadrature (a piece is accepted at the last level anyway).
_MAX_LEVEL = 30
# Gauss-Kronrod 7/15 rule on [-1, 1] (QUADPACK constants); the Gauss nodes are _GK_X[1::2].
_GK_X = np.array([
    -0.991455371120812639206854697526329, -0.949107912342758524526189684047851,
    -0.864864423359769072789712788640926, -0.741531185599394439863864773280788,
    -0.586087235467691130294144838258730, -0.405845151377397166906606412076961,
    -0.207784955007898467600689403773245, 0.0,
    0.207784955007898467600689403773245, 0.405845151377397166906606412076961,
    0.586087235467691130294144838258730, 0.741531185599394439863864773280788,
    0.864864423359769072789712788640926, 0.949107912342758524526189684047851,
    0.991455371120812639206854697526329])
_GK_K = np.array([
    0.022935322010529224963732008058970, 0.063092092629978553290700663189204,
    0.104790010322250183839876322541518, 0.140653259715525918745189590510238,
    0.169004726639267902826583426598550, 0.190350578064785409913256402421014,
    0.204432940075298892414161999234649, 0.209482141084727828012999174891714,
    0.204432940075298892414161999234649, 0.190350578064785409913256402421014,
    0.169004726639267902826583426598550, 0.140653259715525918745189590510238,
    0.104790010322250183839876322541518, 0.063092092629978553290700663189204,
    0.022935322010529224963732008058970])
_GK_G = np.zeros(15)
_GK_G[1::2] = [0.129484966168869693270611432679082, 0.279705391489276667901467771423780,
               0.381830050505118944950369775488975, 0.417959183673469387755102040816327,
               0.381830050505118944950369775488975, 0.279705391489276667901467771423780,
               0.129484966168869693270611432679082]


def _seg_s(u: np.ndarray) -> np.ndarray:
    """Area of the unit disk right of the line x = u (u clipped to [-1, 1])."""
    u = np.clip(u, -1.0, 1.0)
    return np.arccos(u) - u * np.sqrt(1.0 - u * u)


def _quad_q(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Area of the unit disk in the quadrant {x >= u, y >= v} (any signs, +-inf allowed)."""
    va = np.minimum(np.abs(v), 1.0)
    half = np.sqrt(1.0 - va * va)
    lo = np.clip(u, -half, half)
    prim = (half * va + np.arcsin(half)) - (lo * np.sqrt(1.0 - lo * lo) + np.arcsin(lo))
    upper = 0.5 * prim - va * (half - lo)  # the quadrant when v >= 0
    # for v < 0, {y >= v} is the strip {x >= u} minus the mirror image of {y >= -v}
    return np.where(v >= 0.0, upper, _seg_s(u) - upper)


def _rect_area(rho, x0, x1, y0, y1) -> np.ndarray:
    """Area of the disk (origin, radius rho) in [x0, x1] x [y0, y1] (limits may be +-inf)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(rho > 0.0, rho, 1.0)
        u0, u1, v0, v1 = x0 / r, x1 / r, y0 / r, y1 / r
        a = (_quad_q(u0, v0) - _quad_q(u1, v0)) - (_quad_q(u0, v1) - _quad_q(u1, v1))
    return np.where(rho > 0.0, np.maximum(a, 0.0) * rho * rho, 0.0)


def disk_rectangle_area(centre_x, centre_y, rho, x0, x1, y0, y1) -> np.ndarray:
    """Area of a disk inside an axis-aligned rectangle (closed form, broadcast).

    Parameters
    ----------
    centre_x, centre_y, rho : array_like
        Disk centre and radius, m.
    x0, x1, y0, y1 : array_like
        Rectangle limits (x0 <= x1, y0 <= y1), m; +-inf allowed.

    Returns
    -------
    ndarray
        Area, m^2.
    """
    cx, cy = np.asarray(centre_x, float), np.asarray(centre_y, float)
    return _rect_area(np.asarray(rho, float), np.asarray(x0, float) - cx,
                      np.asarray(x1, float) - cx, np.asarray(y0, float) - cy,
                      np.asarray(y1, float) - cy)


def _section_pieces(radius, rho_star, cuts):
    """Split [-R, R] (section offset z from the centre) into pieces for the quadrature.

    The section area A depends on z only through rho = sqrt(R^2 - z^2) (prisms) or |z|
    (cylinders); it is analytic except at the breakpoints rho* (A ~ sqrt(rho - rho*)), their
    mirrors -rho*, and rho = 0, while dz/drho is singular at z = 0. Each side of the equator
    is split at every breakpoint, at the ``cuts`` and at |z| = rho = R/sqrt(2); below that
    point |z| is the variable (far from rho = 0), above it rho is (far from z = 0). On a piece
    starting at a breakpoint sigma of its variable, x = sigma cosh(tau) sends sigma, -sigma
    and 0 to tau = 0, i pi, i pi/2, off the piece, and the map s -> 3s^2 - 2s^3 of tau makes
    the endpoint behaviour analytic.

    Parameters
    ----------
    radius : ndarray, shape (m,)
    rho_star : ndarray, shape (m, k)
        Section radii where the topology changes (values outside (0, R) are ignored).
    cuts : ndarray, shape (m, c), or None
        Signed offsets where the piece labels change (voxel faces). None: the whole sphere,
        folded onto z >= 0 with weight 2.

    Returns
    -------
    dict of flat arrays, one entry per piece: ``row``, ``z_mid`` (signed midpoint), ``t_lo``,
    ``t_hi``, ``sigma`` (cosh anchor or 1), ``hyp``, ``use_rho``, ``weight``.
    """
    m = radius.size
    rr = radius[:, None]
    valid = (rho_star > 0.0) & (rho_star < rr)
    a_star = np.where(valid, np.sqrt(np.clip((rr - rho_star) * (rr + rho_star), 0.0, None)), 0.0)
    rho_bp = np.where(valid, rho_star, 0.0)
    split = radius * math.sqrt(0.5)
    base = [np.zeros((m, 1)), rr, split[:, None], a_star]
    sides = (1.0,) if cuts is None else (1.0, -1.0)
    out = {k: [] for k in ("row", "z_mid", "a_p", "a_q", "side")}
    for side in sides:
        extra = [] if cuts is None else [np.clip(side * cuts, 0.0, rr)]
        pts = np.sort(np.concatenate(base + extra, axis=1), axis=1)
        a_p, a_q = pts[:, :-1], pts[:, 1:]
        rows, cols = np.nonzero(a_q > a_p)
        out["row"].append(rows)
        out["a_p"].append(a_p[rows, cols])
        out["a_q"].append(a_q[rows, cols])
        out["side"].append(np.full(rows.size, side))
    row = np.concatenate(out["row"])
    a_p, a_q, side = (np.concatenate(out[k]) for k in ("a_p", "a_q", "side"))
    r = radius[row]
    mid = 0.5 * (a_p + a_q)
    use_rho = mid > split[row]

    def _other(a):
        return np.sqrt(np.clip((r - a) * (r + a), 0.0, None))

    x_lo = np.where(use_rho, _other(a_q), a_p)
    x_hi = np.where(use_rho, _other(a_p), a_q)
    bps = np.where(use_rho[:, None], rho_bp[row], a_star[row])
    sigma = np.max(np.where(bps <= x_lo[:, None] * (1.0 + 1e-14), bps, 0.0), axis=1)
    # the cosh map pays off only when the mirror -sigma is closer than a piece length
    hyp = (sigma > 0.0) & (x_lo + sigma < (x_hi - x_lo))
    sigma = np.where(hyp, sigma, 1.0)
    t_lo = np.where(hyp, np.arccosh(np.maximum(x_lo / sigma, 1.0)), x_lo)
    t_hi = np.where(hyp, np.arccosh(np.maximum(x_hi / sigma, 1.0)), x_hi)
    return {"row": row, "z_mid": side * mid, "t_lo": t_lo, "t_hi": t_hi, "sigma": sigma,
            "hyp": hyp, "use_rho": use_rho, "weight": np.full(row.size, 2.0 if cuts is None
                                                               else 1.0)}


def _integrate_pieces(pieces, radius, area, tol):
    """Integral of the section area over each piece (vectorised adaptive Gauss-Kronrod 7/15).

    ``area(rho, a, rows)`` gets (N, 15) arrays of section radii and |z| and the sphere index
    of each row. A piece is bisected in s until |K15 - G7| is below its share of
    ``tol`` x sphere volume. Returns the volume of each piece, m^3.
    """
    row, t_lo, t_hi = pieces["row"], pieces["t_lo"], pieces["t_hi"]
    sig, hyp, use_rho = pieces["sigma"], pieces["hyp"], pieces["use_rho"]
    weight = pieces["weight"] * (t_hi - t_lo)
    # below ~64 ulp the Kronrod-Gauss difference is rounding noise and would never pass
    budget = max(tol, 64.0 * np.finfo(float).eps) * (4.0 / 3.0) * math.pi * radius[row] ** 3
    out = np.zeros(row.size)
    piece = np.arange(row.size)
    s0, s1 = np.zeros(row.size), np.ones(row.size)
    for level in range(_MAX_LEVEL + 1):
        if piece.size == 0:
            break
        half = 0.5 * (s1 - s0)
        s = (s0 + half)[:, None] + half[:, None] * _GK_X
        tau = t_lo[piece, None] + (t_hi - t_lo)[piece, None] * (s * s * (3.0 - 2.0 * s))
        h2, g2 = hyp[piece, None], sig[piece, None]
        x = np.where(h2, g2 * np.cosh(tau), tau)
        dx = np.where(h2, g2 * np.sinh(tau), 1.0) * 6.0 * s * (1.0 - s)
        r2 = radius[row[piece], None]
        other = np.sqrt(np.clip((r2 - x) * (r2 + x), 0.0, None))
        u2 = use_rho[piece, None]
        rho, a = np.where(u2, x, other), np.where(u2, other, x)
        with np.errstate(divide="ignore", invalid="ignore"):
            dz = np.where(u2, np.where(other > 0.0, x / other, 0.0), 1.0) * dx
        f = area(rho, a, row[piece]) * dz
        scale = weight[piece] * half
        k15 = (f @ _GK_K) * scale
        err = np.abs(k15 - (f @ _GK_G) * scale)
        done = (err <= budget[piece] * (s1 - s0)) | (level == _MAX_LEVEL)
        np.add.at(out, piece[done], k15[done])
        keep = ~done
        mid_s = (s0 + half)[keep]
        piece = np.concatenate([piece[keep], piece[keep]])
        s0, s1 = np.concatenate([s0[keep], mid_s]), np.concatenate([mid_s, s1[keep]])
    return out


def prism_slices(centre_a, centre_b, radius, a0, a1, b0, b1, cuts, tol=QUADRATURE_TOL):
    """Volumes of spheres inside the prism [a0, a1] x [b0, b1], in slices along its axis.

    Parameters
    ----------
    centre_a, centre_b : ndarray, shape (m,)
        Sphere centres in the two cross-section axes, m.
    radius : ndarray, shape (m,)
    a0, a1, b0, b1 : array_like
        Prism limits (broadcast to (m,)), m.
    cuts : ndarray, shape (m, c)
        Offsets from each centre along the prism axis where slices must end (voxel faces).
    tol : float

    Returns
    -------
    row, z_mid, volume : ndarray, shape (n_piece,)
        For every integration piece: its sphere, the signed offset of its midpoint along the
        axis (which slice it belongs to) and its volume, m^3. Pieces never straddle a cut.
    """
    centre_a, centre_b = np.asarray(centre_a, float), np.asarray(centre_b, float)
    a0, a1, b0, b1 = (np.broadcast_to(np.asarray(v, float), centre_a.shape)
                      for v in (a0, a1, b0, b1))
    x0, x1, y0, y1 = a0 - centre_a, a1 - centre_a, b0 - centre_b, b1 - centre_b
    big = radius
    # reflect each axis so that its nearer face is the lower limit; drop faces the sphere
    # cannot reach (their breakpoints would only cost time)
    flip_x, flip_y = -x0 > x1, -y0 > y1
    x0, x1 = np.where(flip_x, -x1, x0), np.where(flip_x, -x0, x1)
    y0, y1 = np.where(flip_y, -y1, y0), np.where(flip_y, -y0, y1)
    x0 = np.where(x0 <= -big, -np.inf, x0)
    y0 = np.where(y0 <= -big, -np.inf, y0)
    x1 = np.where(x1 >= big, np.inf, x1)
    y1 = np.where(y1 >= big, np.inf, y1)
    one_face = bool(np.all(np.isinf(x1) & np.isinf(y1)))
    fin = [np.where(np.isfinite(v), v, np.inf) for v in (x0, x1, y0, y1)]
    corners = [np.hypot(fx, fy) for fx in fin[:2] for fy in fin[2:]]
    rho_star = np.stack([np.abs(v) for v in fin] + corners, axis=1)
    pieces = _section_pieces(radius, rho_star, cuts)

    def area(rho, _a, rows):
        if one_face:
            with np.errstate(divide="ignore", invalid="ignore"):
                r = np.where(rho > 0.0, rho, 1.0)
                q = _quad_q(x0[rows, None] / r, y0[rows, None] / r)
            return np.where(rho > 0.0, np.maximum(q, 0.0) * rho * rho, 0.0)
        return _rect_area(rho, x0[rows, None], x1[rows, None], y0[rows, None], y1[rows, None])

    return pieces["row"], pieces["z_mid"], _integrate_pieces(pieces, radius, area, tol)


def sphere_box_volume_fraction(centre, radius, lo, hi, *, tol: float = QUADRATURE_TOL,
                               ) -> np.ndarray:
    """Fraction of each sphere's volume inside an axis-aligned box.

    Parameters
    ----------
    centre : array_like, shape (m, 3)
        Sphere centres, m.
    radius : array_like, shape (m,) or scalar
        Radii, m (> 0).
    lo, hi : array_like, shape (m, 3) or (3,)
        Box corners, m (``lo <= hi``).
    tol : float
        Target absolute error, as a fraction of the sphere volume.

    Returns
    -------
    ndarray, shape (m,)

    Notes
    -----
    Sections perpendicular to y are disks in (x, z); their area inside the rectangle is
    closed form (four quadrant areas). The y integral runs over pieces split at every change
    of topology, by adaptive Gauss-Kronrod; the error is below ``tol`` (measured against an
    independent mpmath integral in tests/test_roi.py).
    """
    c = np.atleast_2d(np.asarray(centre, dtype=np.float64))
    r = np.broadcast_to(np.asarray(radius, dtype=np.float64), c.shape[:1])
    lo = np.broadcast_to(np.asarray(lo, dtype=np.float64), c.shape)
    hi = np.broadcast_to(np.asarray(hi, dtype=np.float64), c.shape)
    out = np.zeros(c.shape[0])
    for s in range(0, c.shape[0], _BLOCK):
        b = slice(s, s + _BLOCK)
        rb = np.ascontiguousarray(r[b])
        cuts = np.stack([lo[b, 1] - c[b, 1], hi[b, 1] - c[b, 1]], axis=1)
        row, z, vol = prism_slices(c[b, 0], c[b, 2], rb, lo[b, 0], hi[b, 0], lo[b, 2],
                                   hi[b, 2], cuts, tol)
        inside = (z >= cuts[row, 0]) & (z <= cuts[row, 1])
        out[b] = np.bincount(row[inside], vol[inside], minlength=rb.size) / (
            (4.0 / 3.0) * math.pi * rb**3)
    return np.clip(out, 0.0, 1.0)


# ----------------------------------------------------------------- sphere-cylinder, closed form
# Below this parameter m the moments J_n(m) come from their hypergeometric series: the K, E
# expressions divide by m^n and would lose digits (J_2 loses ~log10(8 / m^2)).
_SERIES_M = 0.1
# Series coefficients of J_n(m) / J_n(0) = 2F1(1/2, n + 1/2; n + 1; m), n = 0, 1, 2 (enough terms
# for 1e-17 at m = _SERIES_M); J_n(0) = pi/2, pi/4, 3 pi/16.
_SERIES = np.ones((3, 18))
for _n in range(3):
    for _j in range(1, 18):
        _SERIES[_n, _j] = _SERIES[_n, _j - 1] * (_j - 0.5) * (_n + _j - 0.5) / ((_n + _j) * _j)
_J_AT_0 = np.array([0.5 * math.pi, 0.25 * math.pi, 0.1875 * math.pi])
# 1 - m is floored here: at m = 1 (a sphere whose section is internally tangent to the far side
# of the cylinder) K diverges although the volume does not; with the floor the log-divergent
# terms stay ~35 and cancel to ~1e-15, and the floor itself changes the volume by ~1e-29.
_M1_FLOOR = 1e-30
# The closed form's rounding error grows like eps R / sqrt(y3 - y1) (see cylinder_volume); below
# this spread (y3 - y1) / R^2 (error ~1e-14 there) the quadrature, at _ILL_TOL, takes over.
_ILL_SPREAD = 1e-3
_ILL_TOL = 1e-12
# Spheres per block of the closed form (keeps its ~40 temporaries in cache).
_CLOSED_BLOCK = 8192


def _cel1(kc, p):
    """Bulirsch's complete elliptic integral cel(kc, p, 1, 1) for p > 0, vectorised.

    cel(kc, p, 1, 1) = int_0^{pi/2} dt / ((cos^2 t + p sin^2 t) sqrt(cos^2 t + kc^2 sin^2 t)).
    Gauss (AGM) transformations with all quantities positive, so no cancellation; quadratic
    convergence, ~3 steps for kc near 1, ~7 for kc = 1e-15. The steps needed depend on kc only
    (the AGM of 1 and kc) and grow as kc falls, so the smallest kc sets the count for all;
    steps after convergence leave the value unchanged.
    """
    kc = np.abs(kc)
    q, e_s, em_s = float(kc.min(initial=1.0)), float(kc.min(initial=1.0)), 1.0
    n_step = 1
    while abs(em_s - q) > em_s * 1e-9 and n_step < 40:  # error ~ (1e-9)^2
        em_s += q
        q = 2.0 * math.sqrt(e_s)
        e_s = q * em_s
        n_step += 1
    a = np.ones_like(p)
    p = np.sqrt(p)
    b = 1.0 / p
    e = kc.copy()
    em = np.ones_like(p)
    for step in range(n_step):
        f = a
        a = a + b / p
        g = e / p
        b = 2.0 * (b + f * g)
        p = g + p
        em = em + kc
        if step + 1 < n_step:
            kc = 2.0 * np.sqrt(e)
            e = kc * em
    return 0.5 * math.pi * (b + a * em) / (em * (em + p))


def _moments(m, m1):
    """J_n(m) = int_0^{pi/2} sin^(2n) t / sqrt(1 - m sin^2 t) dt, n = 0, 1, 2, each (k,).

    ``m1`` = 1 - m, formed by the caller without cancellation. Series for m < _SERIES_M,
    otherwise K = J_0, J_1 = (K - E) / m, J_2 = (2 (1 + m) J_1 - K) / (3 m).
    """
    small = m < _SERIES_M
    every = bool(np.all(small))
    ms = m if every else m[small]
    top = float(ms.max(initial=0.0))
    # terms for ~1e-17: top^n_term < 1e-17
    n_term = 1 if top == 0.0 else min(_SERIES.shape[1], 1 + int(-39.2 / math.log(top)))
    acc = np.broadcast_to(_SERIES[:, n_term - 1, None], (3, ms.size))
    for j in range(n_term - 2, -1, -1):  # Horner
        acc = acc * ms
        acc += _SERIES[:, j, None]
    acc = acc * _J_AT_0[:, None]
    if every:
        return acc
    out = np.empty((3, m.size))
    out[:, small] = acc
    big = ~small
    if np.any(big):
        mb = m[big]
        k = special.ellipkm1(np.maximum(m1[big], _M1_FLOOR))
        j1 = (k - special.ellipe(mb)) / mb
        out[0, big] = k
        out[1, big] = j1
        out[2, big] = (2.0 * (1.0 + mb) * j1 - k) / (3.0 * mb)
    return out


def _cylinder_volume_closed(d, radius, c):
    """Closed-form sphere volume inside the infinite cylinder r <= c, m^3 (see cylinder_volume).

    ``d``, ``radius``, ``c``: float arrays of the same shape (k,), only spheres cut by the
    cylinder surface (|c - d| < radius).
    """
    dl, sm = c - d, c + d
    a = dl * dl  # y1
    r2 = radius * radius
    g = (radius - dl) * (radius + dl)  # R^2 - y1
    gap = (sm - radius) * (sm + radius)  # (c + d)^2 - R^2
    inside = gap < 0.0  # the cylinder's section inside the sphere's equatorial disk
    if np.any(inside):
        span = np.where(inside, 4.0 * c * d, g)  # y2 - y1
        y2 = np.where(inside, sm * sm, r2)
        gap = np.abs(gap)  # y3 - y2
    else:
        span, y2 = g, r2
    inv_m = 1.0 / (span + gap)  # 1 / (y3 - y1)
    m = span * inv_m
    m1 = gap * inv_m
    j0, j1, j2 = _moments(m, m1)
    kc = np.sqrt(np.maximum(m1, _M1_FLOOR))
    on = dl == 0.0
    if np.any(on):  # centre on the cylinder: the pole term's two one-sided limits average to 0
        with np.errstate(divide="ignore", invalid="ignore"):
            pole = (r2 * r2) * (sm / dl) * _cel1(kc, np.where(on, 1.0, y2 / a))
        pole = np.where(on, 0.0, pole)
        winding = np.where(dl > 0.0, 1.0, np.where(on, 0.5, 0.0))
    else:
        pole = (r2 * r2) * (sm / dl) * _cel1(kc, y2 / a)
        winding = dl > 0.0
    integral = ((g * j0 - 2.0 * span * j1) * g + span * span * j2
                + (dl * sm) * ((a - 2.0 * r2) * j0 + span * j1) + pole) * (2.0 * np.sqrt(inv_m))
    return (4.0 / 3.0) * math.pi * r2 * radius * winding - (2.0 / 3.0) * integral


def cylinder_volume(d, radius, c, tol=QUADRATURE_TOL, *, method: str = "closed"):
    """Volume of each sphere inside the infinite cylinder r <= c, m^3.

    Parameters
    ----------
    d : ndarray, shape (m,)
        Distance of each sphere centre from the cylinder axis, m (>= 0).
    radius : ndarray, shape (m,)
        Sphere radii, m (> 0).
    c : ndarray, shape (m,)
        Cylinder radii, m (>= 0).
    tol : float
        Target absolute error of the ``"quadrature"`` method, as a fraction of the sphere
        volume (unused by ``"closed"``).
    method : {"closed", "quadrature"}
        ``"closed"`` (default): complete elliptic integrals, below ~1e-14 of the sphere volume
        everywhere (tests/geometry/test_volume.py, against mpmath). ``"quadrature"``: the
        previous adaptive Gauss-Kronrod integral of section areas, kept as a reference.

    Returns
    -------
    ndarray, shape (m,)

    Notes
    -----
    In the plane normal to the axis (sphere centre at distance d, section disk of the
    cylinder radius c), Green's theorem over the region inside both the cylinder and the
    sphere's shadow, with the polar angle about the centre's projection, leaves
    V = (4 pi / 3) R^3 H(c - d) - (2/3) int (R^2 - rho^2)^(3/2) (1 + (c^2 - d^2) / rho^2) dphi
    over the arc of the cylinder's section inside the shadow (rho: distance from the
    centre's projection, phi: azimuth on the cylinder; H(0) = 1/2). With u = rho^2 the integrand
    is (R^2 - u)^2 (u + e) / (u sqrt(Q(u))), Q = (u - y1)(y2 - u)(y3 - u), between the two
    lowest roots y1 = (c - d)^2 < y2 <= y3 of {(c + d)^2, R^2}: a complete elliptic integral.
    With u = y1 + (y2 - y1) sin^2 t it is 2/sqrt(y3 - y1) times moments J_0..2 of
    1/sqrt(1 - m sin^2 t), m = (y2 - y1)/(y3 - y1), plus e R^4 int dt / (u sqrt(...)), which is
    Bulirsch's cel(k_c, y2/y1, 1, 1) / y1 with k_c^2 = 1 - m: a sum of positive terms.

    Conditioning: the terms in the bracket are O(R^4) (the pole term's 1/y1 is cancelled by
    e = c^2 - d^2) and the prefactor is 2/sqrt(y3 - y1), so the error is ~eps R/sqrt(y3 - y1)
    of the sphere volume: a few ulp whenever y3 - y1 = max(R^2, (c + d)^2) - (c - d)^2 is
    comparable with R^2 (always in a Couette cell, where it is ~4 c^2). The moments are series
    at small m (where K - E differences would cancel), and at m = 1 (R = c + d, the shadow
    internally tangent to the far side of the cylinder) the log-divergent K terms cancel
    (1 - m floored at 1e-30). Only where y3 - y1 < 1e-3 R^2 (centre within ~R/2000 of the
    axis with c near R, or a cylinder thinner than ~R/2000 near the sphere's surface: tiny
    bracket, large prefactor) the closed form would lose digits (measured 2e-13 at
    y3 - y1 = 2e-8 R^2); those spheres take the quadrature at tol 1e-12.
    """
    if method == "quadrature":
        return _cylinder_volume_quadrature(d, radius, c, tol)
    if method != "closed":
        raise InputError("method", method, "'closed' or 'quadrature'")
    d, radius, c = (np.ravel(v) for v in np.broadcast_arrays(
        *(np.asarray(v, dtype=np.float64) for v in (d, radius, c))))
    shape = np.broadcast_shapes(np.shape(d), np.shape(radius), np.shape(c))
    out = np.where(d + radius <= c, (4.0 / 3.0) * math.pi * radius**3, 0.0)
    cut = np.flatnonzero((np.abs(c - d) < radius) & (c > 0.0))
    if cut.size == out.size:
        dc, rc, cc = d, radius, c
    else:
        dc, rc, cc = d[cut], radius[cut], c[cut]
    out[cut] = _cut_cylinder_volume(dc, rc, cc, tol)
    return out.reshape(shape)


def _cut_cylinder_volume(d, radius, c, tol=QUADRATURE_TOL):
    """:func:`cylinder_volume` (closed form) of spheres cut by the cylinder surface, m^3.

    ``d``, ``radius``, ``c``: float arrays of shape (k,) with |c - d| < radius and c > 0.
    """
    vol = np.empty(d.size)
    for s in range(0, d.size, _CLOSED_BLOCK):
        b = slice(s, s + _CLOSED_BLOCK)
        vol[b] = _cylinder_volume_closed(d[b], radius[b], c[b])
    # ill-conditioned: y3 - y1 << R^2 (see Notes); the few such spheres take the quadrature
    r2 = radius * radius
    ill = np.flatnonzero(np.maximum(r2, (c + d) ** 2) - (c - d) ** 2 < _ILL_SPREAD * r2)
    if ill.size:
        vol[ill] = _cylinder_volume_quadrature(d[ill], radius[ill], c[ill], min(tol, _ILL_TOL))
    return vol


def _cylinder_volume_quadrature(d, radius, c, tol=QUADRATURE_TOL):
    """Sphere volume inside r <= c by adaptive quadrature (the reference method), m^3.

    ``d``, ``radius``, ``c``: arrays of shape (m,).

    Sections are taken perpendicular to the tangential direction (the centre at (0, d)): at
    offset a the sphere gives a disk of radius sqrt(R^2 - a^2) about y = d and the cylinder
    the straight strip |y| <= sqrt(c^2 - a^2), so the section area is a closed-form difference
    of two circular segments. It changes topology where a strip edge is tangent to the disk,
    (sqrt(c^2 - a^2) -+ d)^2 = R^2 - a^2.
    """
    dd = np.where(d > 0.0, d, np.finfo(float).tiny)
    # centre on the axis (d -> 0): the breakpoints overflow to +-inf, which is their limit
    with np.errstate(over="ignore", invalid="ignore"):
        # tangency of y = +Y at a*^2 = c^2 - s^2, s = (d^2 + c^2 - R^2) / (2d); c - s equals
        # (R^2 - (d - c)^2) / (2d), formed without cancellation
        c_minus_s = (radius - (d - c)) * (radius + (d - c)) / (2.0 * dd)
        a_near = np.sqrt(np.clip(c_minus_s * (2.0 * c - c_minus_s), 0.0, None))
        # tangency of y = -Y (only when the sphere reaches across the axis)
        s_far = (radius**2 - d**2 - c**2) / (2.0 * dd)
        a_far = np.where(s_far >= 0.0, np.sqrt(np.clip(c**2 - s_far**2, 0.0, None)), np.inf)
    a_bp = np.stack([a_near, a_far], axis=1)
    ok = (a_bp < radius[:, None]) & (c_minus_s[:, None] > 0.0)
    rho_star = np.where(ok, np.sqrt(np.clip(radius[:, None] ** 2 - a_bp**2, 0.0, None)), -1.0)
    pieces = _section_pieces(radius, rho_star, None)

    def area(rho, a, rows):
        cc, d2 = c[rows, None], d[rows, None]
        a2 = a * a
        root = np.sqrt(np.clip(cc * cc - a2, 0.0, None))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(rho > 0.0, rho, 1.0)
            near = ((cc - d2) - a2 / (root + cc)) / r  # (Y - d) / rho without cancellation
            strip = _seg_s((-root - d2) / r) - _seg_s(near)
        return np.where((a2 < cc * cc) & (rho > 0.0), np.maximum(strip, 0.0) * rho * rho, 0.0)

    vol = _integrate_pieces(pieces, radius, area, tol)
    return np.bincount(pieces["row"], vol, minlength=d.size)


def sphere_shell_volume_fraction(axis_distance, radius, r_lo, r_hi, *,
                                 tol: float = QUADRATURE_TOL, method: str = "closed",
                                 ) -> np.ndarray:
    """Fraction of each sphere's volume between two coaxial cylinders r_lo <= r <= r_hi.

    Parameters
    ----------
    axis_distance : array_like, shape (m,)
        Distance of each sphere centre from the cylinder axis, m.
    radius : array_like, shape (m,) or scalar
    r_lo, r_hi : array_like, shape (m,) or scalar
        Shell radii, m (0 <= r_lo <= r_hi). The shell is unbounded along the axis.
    tol : float
        Target absolute error of ``method="quadrature"``, as a fraction of the sphere volume.
    method : {"closed", "quadrature"}
        See :func:`cylinder_volume`.

    Returns
    -------
    ndarray, shape (m,)

    Notes
    -----
    V(sphere in shell) = V(inside r_hi) - V(inside r_lo), each a closed-form complete elliptic
    integral (:func:`cylinder_volume`), exact to a few ulp of the sphere volume.
    """
    d = np.atleast_1d(np.asarray(axis_distance, dtype=np.float64))
    r = np.ascontiguousarray(np.broadcast_to(np.asarray(radius, dtype=np.float64), d.shape))
    lo = np.ascontiguousarray(np.broadcast_to(np.asarray(r_lo, dtype=np.float64), d.shape))
    hi = np.ascontiguousarray(np.broadcast_to(np.asarray(r_hi, dtype=np.float64), d.shape))
    out = np.empty(d.shape)
    vol = (4.0 / 3.0) * math.pi * r**3
    for s in range(0, d.size, _BLOCK):
        b = slice(s, s + _BLOCK)
        out[b] = (cylinder_volume(d[b], r[b], hi[b], tol, method=method)
                  - cylinder_volume(d[b], r[b], lo[b], tol, method=method)) / vol[b]
    return np.clip(out, 0.0, 1.0)
