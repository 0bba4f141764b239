"""Pure PFG signal models of one voxel, normalised so that S/S0 = 1 at p = 0.

All functions broadcast over any array shapes and work in SI units:
p in s/m, velocities in m/s, velocity variances in m^2/s^2, radii in m,
angular-velocity variances in rad^2/s^2.

The signal of a voxel is the product (SPEC section 2)

    S/S0 = exp(i p v) * T(p) * Rot(p)

of a phase from the mean velocity, a translational attenuation and a
rotational attenuation. The rotational factor has an exact closed form
(isotropic) and an exact one-dimensional integral (anisotropic); the paper's
Eq. 12 series and its Eq. 13 truncation are kept for reproduction only.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy import special

__all__ = [
    "GAMMA_PROTON",
    "DEFAULT_ANISOTROPIC_NODES",
    "rotation_attenuation",
    "rotation_series",
    "rotation_truncated",
    "apparent_rotational_variance",
    "translation_attenuation",
    "signal",
]

#: Gyromagnetic ratio of 1H, rad s^-1 T^-1.
GAMMA_PROTON = 2.6752218708e8

#: Gauss-Legendre nodes of the anisotropic azimuthal integral (speed against error:
#: see benchmarks/models.py; 168 nodes meet 2e-12 relative error up to x^2 = 1e8,
#: including one variance zero).
DEFAULT_ANISOTROPIC_NODES = 168

# Below this x^2 the Taylor series of the isotropic factor is used: 1 - D(x)/x
# cancels catastrophically as x -> 0, while the series converges fast here.
_SERIES_LIMIT = 0.5
_SERIES_TERMS = 24
# The anisotropic azimuthal integral is mapped logarithmically: the rotational
# decay of a strongly anisotropic voxel sits in a sliver of width ~ 1/x around one
# axis, and panels of Gauss-Legendre in log-azimuth resolve every scale.
_NODES_PER_PANEL = 12


def _isotropic_factor(c: np.ndarray) -> np.ndarray:
    """Exact isotropic factor 1F1(1; 5/2; -c) for c = x^2 >= 0 (any shape)."""
    c = np.asarray(c, dtype=np.float64)
    out = np.empty_like(c)
    small = c < _SERIES_LIMIT
    if np.any(small):
        cs = c[small]
        # term_{n+1} / term_n = -c / (n + 5/2); Horner from the highest term.
        acc = np.ones_like(cs)
        for n in range(_SERIES_TERMS - 1, -1, -1):
            acc = 1.0 - cs * acc / (n + 2.5)
        out[small] = acc
    big = ~small
    if np.any(big):
        cb = c[big]
        x = np.sqrt(cb)
        out[big] = 1.5 / cb * (1.0 - special.dawsn(x) / x)
    return out


@lru_cache(maxsize=8)
def _panel_nodes(n_nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """Composite Gauss-Legendre nodes and weights on [0, 1]."""
    n_panels = max(1, n_nodes // _NODES_PER_PANEL)
    t, w = np.polynomial.legendre.leggauss(_NODES_PER_PANEL)
    left = np.arange(n_panels)[:, None] / n_panels
    nodes = (left + 0.5 * (t + 1.0) / n_panels).ravel()
    weights = np.tile(0.5 * w / n_panels, n_panels)
    return nodes, weights


def _anisotropic_factor(c_big: np.ndarray, c_small: np.ndarray, n_nodes: int) -> np.ndarray:
    """Exact anisotropic factor: azimuthal average of the isotropic one.

    ``c_big >= c_small >= 0`` (1-D) are x^2 about the two axes. With the
    cylindrical angle psi measured from the low-variance axis,
    Rot = (2/pi) int_0^{pi/2} F(c_small + (c_big - c_small) sin^2 psi) d psi,
    equivalent to SPEC's Bessel-I0 integral. The decay is concentrated in
    psi < ~1/sqrt(c_big - c_small), so psi = (pi/2) exp(-tau) is integrated
    with composite Gauss-Legendre in tau down to psi_lo, 1e-6 of that scale;
    below psi_lo the integrand equals F(c_small) to ~1e-12.
    """
    nodes, weights = _panel_nodes(n_nodes)
    spread = (c_big - c_small)[:, None]
    psi_lo = np.minimum(1e-6 / np.sqrt(1.0 + spread), 0.5)
    tau_max = np.log(0.5 * math.pi / psi_lo)
    psi = 0.5 * math.pi * np.exp(-tau_max * nodes)
    values = _isotropic_factor(c_small[:, None] + spread * np.sin(psi) ** 2)
    total = np.sum(values * psi * weights, axis=1) * tau_max[:, 0]
    total += psi_lo[:, 0] * _isotropic_factor(c_small)
    return (2.0 / math.pi) * total


def rotation_attenuation(p, radius, omega_var_y, omega_var_z=None, *,
                         n_nodes: int = DEFAULT_ANISOTROPIC_NODES) -> np.ndarray:
    """Exact rotational attenuation Rot(p) of uniform spheres.

    Parameters
    ----------
    p : array_like
        Inverse variable, s/m.
    radius : array_like
        Sphere radius R, m.
    omega_var_y : array_like
        Angular-velocity variance about y, rad^2/s^2.
    omega_var_z : array_like, optional
        Variance about z; ``None`` means isotropic (equal to ``omega_var_y``).
    n_nodes : int
        Quadrature nodes of the anisotropic path (speed against error).

    Returns
    -------
    ndarray
        Real factor in (0, 1], broadcast shape of the inputs.

    Notes
    -----
    Averaging exp(i p (z w_y + y w_z)) over Gaussian angular velocities and over
    the ball (the paper's Eq. 11) gives, with a = p^2 R^2 <w_z^2>/2 and
    b = p^2 R^2 <w_y^2>/2,

        Rot = (3/2) int_0^1 sqrt(1-u) exp(-u (a+b)/2) I0(u (a-b)/2) du.

    For a = b = x^2 this is Rot = 3/(2x^2) (1 - D(x)/x) with Dawson's integral D
    (the closed form of the paper's Eq. 12), evaluated by its Taylor series
    1 - 2x^2/5 + 4x^4/35 - ... for x^2 < 0.5. The anisotropic case is computed as
    the azimuthal average of the isotropic closed form (Gauss-Legendre on a
    logarithmic map of the azimuth), which needs no Bessel function and never
    overflows.
    """
    p, radius, var_y = np.broadcast_arrays(*(np.asarray(v, dtype=np.float64)
                                              for v in (p, radius, omega_var_y)))
    scale = 0.5 * (p * radius) ** 2
    c_y = scale * var_y
    if omega_var_z is None:
        return _isotropic_factor(c_y)
    c_y, c_z = np.broadcast_arrays(c_y, scale * np.asarray(omega_var_z, dtype=np.float64))
    c_big = np.maximum(c_y, c_z)
    c_small = np.minimum(c_y, c_z)
    out = np.empty(c_big.shape)
    iso = c_big - c_small <= 1e-14 * c_big
    out[iso] = _isotropic_factor(c_big[iso])
    if not np.all(iso):
        aniso = ~iso
        out[aniso] = _anisotropic_factor(c_big[aniso].ravel(), c_small[aniso].ravel(), n_nodes)
    return out


@lru_cache(maxsize=64)
def _ball_moment(a: int, b: int) -> float:
    """c_{a,b} / c_{0,0}: mean of z^a y^b over the unit ball (0 if a or b is odd)."""
    if a % 2 or b % 2:
        return 0.0
    # int_ball z^a y^b dV = 2 G((a+1)/2) G((b+1)/2) G(1/2) / (G((a+b+3)/2) (a+b+3)), over 4pi/3.
    g = math.gamma
    integral = 2.0 * g((a + 1) / 2) * g((b + 1) / 2) * g(0.5) / (g((a + b + 3) / 2) * (a + b + 3))
    return integral / (4.0 * math.pi / 3.0)


def _double_factorial(n: int) -> int:
    return 1 if n <= 0 else math.prod(range(n, 0, -2))


def rotation_series(p, radius, omega_var_y, omega_var_z=None, order: int = 40) -> np.ndarray:
    """The paper's Eq. 12 series for Rot(p), summed in float64 as printed.

    For reproduction and comparison only: the alternating series loses all
    accuracy beyond x ~ 3 (x^2 = p^2 R^2 <w^2>/2). At p = 330 s/m,
    R = 0.30 mm, <w^2> = 2000 rad^2/s^2 it gives 0.259 (exact 0.1448); at
    p = 400 s/m it gives 323 (exact 0.100). Use :func:`rotation_attenuation`.

    Parameters
    ----------
    order : int
        Highest total power m of p kept (the paper used 40).

    Notes
    -----
    Eq. 12: sum_m sum_l i^m (l-1)!! (m-l-1)!! / (l! (m-l)!) c_{l,m-l}/c_{0,0}
    p^m R^m <w_y^2>^{l/2} <w_z^2>^{(m-l)/2}; only even l and m-l contribute.
    """
    p = np.asarray(p, dtype=np.float64)
    var_y = np.asarray(omega_var_y, dtype=np.float64)
    var_z = var_y if omega_var_z is None else np.asarray(omega_var_z, dtype=np.float64)
    pr = p * np.asarray(radius, dtype=np.float64)
    total = np.zeros(np.broadcast_shapes(pr.shape, var_y.shape, var_z.shape))
    for m in range(0, order + 1, 2):
        sign = (-1) ** (m // 2)
        for l_pow in range(0, m + 1, 2):
            k = m - l_pow
            coef = (sign * _double_factorial(l_pow - 1) * _double_factorial(k - 1)
                    / (math.factorial(l_pow) * math.factorial(k)) * _ball_moment(l_pow, k))
            total = total + coef * pr**m * var_y ** (l_pow / 2) * var_z ** (k / 2)
    return total


def rotation_truncated(p, radius, omega_var) -> np.ndarray:
    """The paper's truncated rotational factor 1 - p^2 R^2 <w^2>/5 (Eq. 13)."""
    p = np.asarray(p, dtype=np.float64)
    return 1.0 - p**2 * np.asarray(radius, dtype=np.float64) ** 2 * np.asarray(omega_var) / 5.0


def apparent_rotational_variance(radius, omega_var) -> np.ndarray:
    """Apparent velocity variance of rotation, (2/5) R^2 <w^2> in m^2/s^2 (Eq. 14)."""
    return 0.4 * np.asarray(radius, dtype=np.float64) ** 2 * np.asarray(omega_var, dtype=np.float64)


def translation_attenuation(p, variance, truncated: bool = False) -> np.ndarray:
    """Translational attenuation exp(-p^2 <u^2>/2), or 1 - p^2 <u^2>/2 if ``truncated``.

    Parameters
    ----------
    p : array_like
        s/m.
    variance : array_like
        Velocity variance <u^2>, m^2/s^2.

    Notes
    -----
    Eqs. 6-7 (Gaussian velocity distribution; the prefactor of Eq. 6 is a
    normalisation slip and is dropped) and the truncation of Eq. 13.
    """
    arg = 0.5 * np.asarray(p, dtype=np.float64) ** 2 * np.asarray(variance, dtype=np.float64)
    return 1.0 - arg if truncated else np.exp(-arg)


def signal(p, velocity=0.0, variance=0.0, radius=0.0, omega_var_y=0.0, omega_var_z=None,
           *, n_nodes: int = DEFAULT_ANISOTROPIC_NODES) -> np.ndarray:
    """Normalised complex signal S/S0 of one voxel (any broadcast shape).

    Parameters
    ----------
    p : array_like
        s/m.
    velocity : array_like
        Mean velocity along the encoding axis, m/s.
    variance : array_like
        Translational velocity variance, m^2/s^2.
    radius : array_like
        Particle radius, m (0: no rotational attenuation).
    omega_var_y, omega_var_z : array_like
        Angular-velocity variances about y and z, rad^2/s^2 (``omega_var_z=None``: isotropic).

    Returns
    -------
    ndarray of complex128

    Notes
    -----
    S/S0 = exp(i p v) exp(-p^2 <u^2>/2) Rot(p) (Eqs. 6, 11-12 with SPEC's exact Rot).
    Rotation is real (Appendix A): it never shifts the phase.
    """
    p = np.asarray(p, dtype=np.float64)
    phase = np.exp(1j * p * np.asarray(velocity, dtype=np.float64))
    rot = rotation_attenuation(p, radius, omega_var_y, omega_var_z, n_nodes=n_nodes)
    return phase * translation_attenuation(p, variance) * rot
