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

from ..errors import InputError
from ..units import EQ14_FACTOR, GAMMA_PROTON

__all__ = [
    "GAMMA_PROTON",
    "DEFAULT_ANISOTROPIC_NODES",
    "rotation_attenuation",
    "rotation_series",
    "rotation_truncated",
    "apparent_rotational_variance",
    "translation_attenuation",
    "signal",
    "heterogeneous_signal",
]

# Gyromagnetic ratio of 1H, rad s^-1 T^-1: defined in granmri_core.units, re-exported here.

#: Gauss-Legendre nodes of the anisotropic azimuthal integral (speed against error:
#: see benchmarks/models.py; 168 nodes meet 1e-11 relative error up to x^2 = 1e8,
#: including one variance zero).
DEFAULT_ANISOTROPIC_NODES = 168

# Below this x^2 the Taylor series of the isotropic factor is used: 1 - D(x)/x
# cancels catastrophically as x -> 0, while the series converges fast here.
_SERIES_LIMIT = 0.5
# Taylor coefficients of 1F1(1; 5/2; -c): a_n = (-1)^n / prod_{k<n} (k + 5/2).
_SERIES_COEFFS = tuple((-1.0) ** n / math.prod(k + 2.5 for k in range(n)) for n in range(24))
# The anisotropic azimuthal integral is mapped logarithmically: the rotational
# decay of a strongly anisotropic voxel sits in a sliver of width ~ 1/x around one
# axis, and panels of Gauss-Legendre in log-azimuth resolve every scale.
_NODES_PER_PANEL = 12


def _series_terms(c_max: float) -> int:
    """Number of Taylor terms whose remainder is below 1e-17 for 0 <= c <= c_max."""
    n = 1
    while n < len(_SERIES_COEFFS) and abs(_SERIES_COEFFS[n]) * c_max**n >= 1e-17:
        n += 1
    return n


def _isotropic_series(c: np.ndarray) -> np.ndarray:
    """Taylor series of 1F1(1; 5/2; -c), for 0 <= c < _SERIES_LIMIT (new array)."""
    n = _series_terms(float(c.max())) if c.size else 1
    if n == 1:
        return np.ones_like(c)
    # Horner, in place: only as many terms as the largest c needs (3 at c ~ 1e-6).
    acc = c * _SERIES_COEFFS[n - 1]
    for coeff in _SERIES_COEFFS[n - 2:0:-1]:
        acc += coeff
        acc *= c
    acc += 1.0
    return acc


def _isotropic_closed(c: np.ndarray) -> np.ndarray:
    """3/(2c) (1 - D(x)/x), x = sqrt(c), for c >= _SERIES_LIMIT (new array)."""
    x = np.sqrt(c)
    d = special.dawsn(x)
    d /= x
    np.subtract(1.0, d, out=d)
    d *= 1.5
    d /= c
    return d


def _isotropic_factor(c: np.ndarray) -> np.ndarray:
    """Exact isotropic factor 1F1(1; 5/2; -c) for c = x^2 >= 0 (any shape).

    Most arrays lie on one branch (a p grid of one voxel rarely straddles
    x^2 = 0.5 for every voxel at once), so the branch masks and the gather and
    scatter copies they cost are skipped whenever all elements share a branch.
    """
    c = np.asarray(c, dtype=np.float64)
    if c.ndim == 0:  # ufuncs return scalars for 0-d input; the in-place steps need arrays
        return _isotropic_factor(c.reshape(1)).reshape(())
    if c.size == 0:
        return np.empty_like(c)
    small = c < _SERIES_LIMIT
    n_small = np.count_nonzero(small)
    if n_small == c.size:
        return _isotropic_series(c)
    if n_small == 0:
        return _isotropic_closed(c)
    out = np.empty_like(c)
    out[small] = _isotropic_series(c[small])
    big = ~small
    out[big] = _isotropic_closed(c[big])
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
    infinite = np.isinf(c_big)
    if infinite.any():  # Rot -> 0 as x -> oo; the quadrature map would form 0 * inf
        out = np.zeros(c_big.shape)
        finite = ~infinite
        out[finite] = _anisotropic_factor(c_big[finite], c_small[finite], n_nodes)
        return out
    nodes, weights = _panel_nodes(n_nodes)
    spread = (c_big - c_small)[:, None]
    psi_lo = np.minimum(1e-6 / np.sqrt(1.0 + spread), 0.5)
    tau_max = np.log(0.5 * math.pi / psi_lo)
    psi = 0.5 * math.pi * np.exp(-tau_max * nodes)
    values = _isotropic_factor(c_small[:, None] + spread * np.sin(psi) ** 2)
    total = np.sum(values * psi * weights, axis=1) * tau_max[:, 0]
    total += psi_lo[:, 0] * _isotropic_factor(c_small)
    return (2.0 / math.pi) * total


def _check_variance(name: str, var: np.ndarray) -> None:
    # A negative x^2 would silently evaluate the series far outside its range.
    if np.any(var < 0):
        raise InputError(name, f"min {var.min():g}", "non-negative variances (rad^2/s^2)")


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

    Raises
    ------
    InputError
        If a variance is negative (NaN propagates to the output).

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
    p, radius, var_y = (np.asarray(v, dtype=np.float64) for v in (p, radius, omega_var_y))
    _check_variance("omega_var_y", var_y)
    # Broadcast only in the last product: a scalar p or R must not cost full-size passes.
    scale = 0.5 * (p * radius) ** 2
    c_y = scale * var_y
    if omega_var_z is None:
        return _isotropic_factor(c_y)
    var_z = np.asarray(omega_var_z, dtype=np.float64)
    _check_variance("omega_var_z", var_z)
    c_z = scale * var_z
    c_big = np.maximum(c_y, c_z)
    c_small = np.minimum(c_y, c_z)
    iso = c_small >= c_big * (1.0 - 1e-14)  # no inf - inf when both are infinite
    if np.all(iso):
        return _isotropic_factor(c_big)
    out = np.empty(c_big.shape)
    out[iso] = _isotropic_factor(c_big[iso])
    aniso = ~iso
    out[aniso] = _anisotropic_factor(c_big[aniso], c_small[aniso], n_nodes)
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
    return (EQ14_FACTOR * np.asarray(radius, dtype=np.float64) ** 2
            * np.asarray(omega_var, dtype=np.float64))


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
    Rot is real (Appendix A) for whole grains whose spins average to zero over the voxel:
    then rotation never shifts the phase. In voxels thinner than a grain, a grain slice
    spinning with a mean spin does shift it (its spins have a non-zero mean (omega x r0)_x;
    SPEC section 8) - this model, like the paper's, does not describe that case.
    """
    p = np.asarray(p, dtype=np.float64)
    phase = np.exp(1j * p * np.asarray(velocity, dtype=np.float64))
    rot = rotation_attenuation(p, radius, omega_var_y, omega_var_z, n_nodes=n_nodes)
    return phase * translation_attenuation(p, variance) * rot


def heterogeneous_signal(p, velocity=0.0, variance=0.0, radius=0.0, omega_var=0.0,
                         log_sd=0.0, *, n_nodes: int = 48) -> np.ndarray:
    """Exact ensemble signal of grains with lognormally distributed agitation.

    Each grain carries a 'temperature' tau, lognormal with E[tau] = 1 and standard deviation
    ``log_sd`` of ln tau; its translational and angular velocities are Gaussian with variances
    tau <u^2> and tau <omega^2> (isotropic), so translation and rotation are correlated
    through tau (SPEC section 8). The voxel holds whole grains.

    Parameters
    ----------
    p : array_like
        s/m.
    velocity : array_like
        Mean velocity, m/s.
    variance : array_like
        Ensemble-mean translational variance <u^2>, m^2/s^2.
    radius : array_like
        Grain radius, m.
    omega_var : array_like
        Ensemble-mean <omega^2>, rad^2/s^2.
    log_sd : float
        Standard deviation of ln tau (0: the homogeneous Gaussian ensemble).
    n_nodes : int
        Gauss-Hermite nodes of the quadrature over ln tau.

    Returns
    -------
    ndarray of complex128

    Notes
    -----
    S/S0 = exp(i p v) E_tau[exp(-p^2 tau <u^2>/2) Rot(p; R, tau <omega^2>)], with
    ln tau = log_sd z - log_sd^2/2, z standard normal, by Gauss-Hermite quadrature (no Monte
    Carlo). The second cumulant is <u^2> + (2/5) R^2 <omega^2> whatever ``log_sd``; for
    rotation-free grains the excess kurtosis is 3 (exp(log_sd^2) - 1).
    """
    z, wz = np.polynomial.hermite_e.hermegauss(int(n_nodes))
    wz = wz / wz.sum()
    tau = np.exp(float(log_sd) * z - 0.5 * float(log_sd) ** 2)
    p = np.asarray(p, dtype=np.float64)[..., None]
    v2 = np.asarray(variance, dtype=np.float64)[..., None]
    w2 = np.asarray(omega_var, dtype=np.float64)[..., None]
    r = np.asarray(radius, dtype=np.float64)[..., None]
    att = translation_attenuation(p, tau * v2) * rotation_attenuation(p, r, tau * w2)
    mix = np.sum(wz * att, axis=-1)
    return np.exp(1j * p[..., 0] * np.asarray(velocity, dtype=np.float64)) * mix
