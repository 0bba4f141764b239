"""Tests of granmri_core.signal.models against independent truth.

Truth comes from mpmath at high precision computed here (1F1 for the isotropic
closed form, adaptive quadrature of SPEC's Bessel-I0 integral for the
anisotropic one), from analytic limits and Taylor coefficients derived by hand
(ball moments <z^2> = 1/5, <z^4> = 3/35, <y^2 z^2> = 1/35), and from the
numbers SPEC section 2 quotes for the paper's series.
"""

from __future__ import annotations

import math

import mpmath as mp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from granmri_core.errors import InputError
from granmri_core.signal import models

ISO_RTOL = 1e-12
ANISO_RTOL = 1e-10


# --------------------------------------------------------------------------- mpmath truth
def mp_iso(c: float) -> float:
    """1F1(1; 5/2; -c), the closed form of the isotropic factor (x^2 = c)."""
    with mp.workdps(30):
        return float(mp.hyp1f1(1, mp.mpf(5) / 2, -mp.mpf(c)))


def mp_iso_dawson(c: float) -> float:
    """SPEC's 3/(2x^2) (1 - D(x)/x) with D(x) = sqrt(pi)/2 exp(-x^2) erfi(x)."""
    # 1 - D/x cancels ~log10(1/c) digits as c -> 0: carry plenty.
    with mp.workdps(60):
        x = mp.sqrt(mp.mpf(c))
        dawson = mp.sqrt(mp.pi) / 2 * mp.exp(-x * x) * mp.erfi(x)
        return float(mp.mpf(3) / (2 * x * x) * (1 - dawson / x))


def mp_aniso(a: float, b: float) -> float:
    """(3/2) int_0^1 sqrt(1-u) exp(-u(a+b)/2) I0(u(a-b)/2) du (SPEC section 2).

    a = p^2 R^2 <w_z^2>/2, b = p^2 R^2 <w_y^2>/2. exp(-u(a+b)/2) I0(u|a-b|/2) is
    rewritten as exp(-u min) * exp(-z) I0(z) so nothing overflows; geometric
    breakpoints at 1/max and 1/min resolve the boundary layers of width 1/x^2.
    """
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


def mp_one_axis(a: float) -> float:
    """Rot with one variance zero: the integral equals 1F1(1/2; 5/2; -a) (series term by term)."""
    with mp.workdps(30):
        return float(mp.hyp1f1(mp.mpf(1) / 2, mp.mpf(5) / 2, -mp.mpf(a)))


def rot_iso(c):
    """Isotropic factor at x^2 = c exactly (p = R = 1, <w^2> = 2c)."""
    return models.rotation_attenuation(1.0, 1.0, 2.0 * np.asarray(c, dtype=float))


def rot_aniso(a, b, **kw):
    """Anisotropic factor at a = x_z^2, b = x_y^2 exactly."""
    return models.rotation_attenuation(1.0, 1.0, 2.0 * np.asarray(b, dtype=float),
                                       2.0 * np.asarray(a, dtype=float), **kw)


def rel_err(got, want):
    got, want = np.asarray(got, dtype=float), np.asarray(want, dtype=float)
    return np.abs(got - want) / np.abs(want)


@pytest.fixture(autouse=True)
def _strict_float():
    # No overflow, division by zero or invalid operation anywhere in the models.
    with np.errstate(over="raise", divide="raise", invalid="raise"):
        yield


# --------------------------------------------------------------------------- the truth itself
def test_truths_agree_with_each_other():
    """1F1(1;5/2;-c) = SPEC's Dawson form; the quadrature reproduces both closed forms."""
    for c in (1e-6, 1e-3, 0.3, 0.5, 2.0, 30.0, 1e3, 1e6, 1e8):
        assert mp_iso_dawson(c) == pytest.approx(mp_iso(c), rel=1e-15)
    for c in (1e-4, 0.7, 40.0, 1e5):
        assert mp_aniso(c, c) == pytest.approx(mp_iso(c), rel=1e-15)
        assert mp_aniso(c, 0.0) == pytest.approx(mp_one_axis(c), rel=1e-15)
        assert mp_aniso(0.0, c) == pytest.approx(mp_one_axis(c), rel=1e-15)


# --------------------------------------------------------------------------- isotropic accuracy
ISO_GRID = np.logspace(-6, 8, 200)


def test_isotropic_matches_mpmath_on_grid():
    got = rot_iso(ISO_GRID)
    want = np.array([mp_iso(c) for c in ISO_GRID])
    assert np.all(np.isfinite(got))
    assert rel_err(got, want).max() <= ISO_RTOL


def test_isotropic_around_series_switch():
    # Both branches meet at x^2 = 0.5 without a step.
    cs = 0.5 * (1.0 + np.array([-1e-3, -1e-9, -1e-15, 0.0, 1e-15, 1e-9, 1e-3]))
    assert rel_err(rot_iso(cs), [mp_iso(c) for c in cs]).max() <= ISO_RTOL


@settings(max_examples=150, deadline=None)
@given(log_c=st.floats(-10.0, 8.0), log_p=st.floats(-1.0, 3.0), log_r=st.floats(-4.5, -3.0))
def test_isotropic_matches_mpmath_random(log_c, log_p, log_r):
    p, radius = 10.0**log_p, 10.0**log_r
    c = 10.0**log_c
    omega_var = 2.0 * c / (p * radius) ** 2
    x2 = 0.5 * (p * radius) ** 2 * omega_var  # the x^2 the model sees (rounded)
    got = models.rotation_attenuation(p, radius, omega_var)
    assert rel_err(got, mp_iso(x2)) <= ISO_RTOL


def test_isotropic_limits():
    assert rot_iso(0.0) == 1.0
    assert models.rotation_attenuation(0.0, 3e-4, 2000.0) == 1.0
    # x -> 0: 1 - 2c/5 + 4c^2/35 - 8c^3/315 + c^4/(2.5*3.5*4.5*5.5) - ...
    c = np.logspace(-8, -1, 30)
    taylor = 1 - 2 * c / 5 + 4 * c**2 / 35 - 8 * c**3 / 315
    assert np.all(np.abs(rot_iso(c) - taylor) <= c**4 / (2.5 * 3.5 * 4.5 * 5.5) + 4.5e-16)
    # x -> oo: Rot x^2 = (3/2)(1 - D(x)/x) -> 3/2 - 3/(4x^2) + O(x^-4).
    big = np.array([1e3, 1e4, 1e6, 1e8])
    assert np.all(np.abs(rot_iso(big) * big - 1.5) <= 1.0 / big)
    assert np.all(np.abs(rot_iso(big) * big - (1.5 - 0.75 / big)) <= 2.0 / big**2 + 1e-15)


# --------------------------------------------------------------------------- anisotropic accuracy
_ANISO_VALUES = (0.0, 1e-6, 1e-2, 0.5, 3.0, 1e2, 1e4, 1e6, 1e8)
ANISO_PAIRS = [(a, b) for i, a in enumerate(_ANISO_VALUES) for b in _ANISO_VALUES[:i]
               if a / 1e6 <= b or b == 0 or a <= 1e4]
ANISO_PAIRS += [(b, a) for a, b in ANISO_PAIRS[::3]]  # both orientations
ANISO_PAIRS += [(1e8, 1e7), (1e8, 1.0), (2.0, 1.0), (0.6, 0.4), (1e5, 1e5 * (1 - 1e-6))]


def test_anisotropic_matches_mpmath_on_grid():
    a, b = np.array(ANISO_PAIRS).T
    got = rot_aniso(a, b)
    want = np.array([mp_aniso(ai, bi) for ai, bi in ANISO_PAIRS])
    assert np.all(np.isfinite(got))
    err = rel_err(got, want)
    assert err.max() <= ANISO_RTOL, ANISO_PAIRS[int(err.argmax())]


def test_one_variance_zero_matches_closed_form():
    """Extreme anisotropy both ways across the whole range: Rot(a, 0) = 1F1(1/2; 5/2; -a)."""
    want = np.array([mp_one_axis(c) for c in ISO_GRID])
    assert rel_err(rot_aniso(ISO_GRID, 0.0), want).max() <= ANISO_RTOL
    assert rel_err(rot_aniso(0.0, ISO_GRID), want).max() <= ANISO_RTOL
    # x -> oo with one axis frozen: Rot -> Gamma(5/2)/Gamma(2) a^(-1/2) = 3 sqrt(pi)/(4 sqrt(a)).
    assert rot_aniso(1e8, 0.0) * 1e4 == pytest.approx(0.75 * math.sqrt(math.pi), rel=1e-7)


@settings(max_examples=15, deadline=None)
@given(log_big=st.floats(-6.0, 8.0), log_ratio=st.floats(-16.0, 0.0),
       zero=st.booleans(), swap=st.booleans())
def test_anisotropic_matches_mpmath_random(log_big, log_ratio, zero, swap):
    big = 10.0**log_big
    small = 0.0 if zero else big * 10.0**log_ratio
    a, b = (small, big) if swap else (big, small)
    assert rel_err(rot_aniso(a, b), mp_aniso(a, b)) <= ANISO_RTOL


def test_anisotropic_large_x_limit():
    """Both x^2 large: Rot -> (3/2) int_0^oo exp(-u(a+b)/2) I0(u(a-b)/2) du = 3/(2 sqrt(ab))."""
    for a, b in ((1e8, 1e6), (1e6, 1e8), (1e8, 1e4), (3e7, 2e7)):
        assert rot_aniso(a, b) * math.sqrt(a * b) == pytest.approx(1.5, rel=3.0 / min(a, b))


def test_isotropic_limit_of_anisotropic_path():
    c = np.logspace(-6, 8, 60)
    iso = rot_iso(c)
    near = rot_aniso(c * (1 + 1e-9), c)
    # d ln Rot / d ln c lies in [-1, 0]: a 1e-9 change of one axis moves Rot by < 1e-9.
    assert np.all(rel_err(near, iso) <= 1e-9)
    assert np.all(near <= iso)
    assert np.array_equal(rot_aniso(c, c), iso)


def test_anisotropic_small_x_taylor():
    """Rot = 1 - (c_y + c_z)/5 + (3 c_y^2 + 3 c_z^2 + 2 c_y c_z)/70 + O(c^3)."""
    cy, cz = 3e-4, 1e-4
    got = rot_aniso(cz, cy)
    taylor = 1 - (cy + cz) / 5 + (3 * cy**2 + 3 * cz**2 + 2 * cy * cz) / 70
    assert got == pytest.approx(taylor, abs=1e-11)


def test_nan_propagates_and_infinite_x_gives_zero():
    p = np.array([0.0, np.nan, np.inf])
    for var_z in (None, 10.0):
        out = models.rotation_attenuation(p, 3e-4, 2000.0, var_z)
        assert out[0] == 1.0 and np.isnan(out[1]) and out[2] == 0.0
    out = rot_aniso(np.array([np.inf, 1.0, np.inf, np.inf]), np.array([1.0, np.inf, np.inf, 0.0]))
    assert np.array_equal(out, np.zeros(4))
    sig = models.signal(np.array([np.nan, 100.0]), 0.01, 1e-5, 3e-4, 2000.0, 500.0)
    assert np.isnan(sig[0]) and np.isfinite(sig[1])


def test_negative_variance_rejected():
    with pytest.raises(InputError, match="omega_var_y.*non-negative"):
        models.rotation_attenuation(100.0, 3e-4, -1.0)
    with pytest.raises(InputError, match="omega_var_z.*non-negative"):
        models.rotation_attenuation(100.0, 3e-4, 1.0, np.array([1.0, -2.0]))


# --------------------------------------------------------------------------- p^4 signature
def _taylor_in(values_of, degree=7):
    """Coefficients of f(s) = values_of(s) in powers of s from a Chebyshev-node fit on [0, 0.1]."""
    s = 0.05 * (1 - np.cos(np.linspace(0, np.pi, 41)))
    return np.polynomial.Polynomial.fit(s, values_of(s), degree, domain=[0, 0.1]).convert().coef


def test_fourth_order_signature():
    radius, omega_var, variance = 0.3e-3, 2000.0, 4e-6
    a_coef, b_coef = variance / 2, radius**2 * omega_var / 5
    # Work in q = p^2 scaled so s = B q (rotation) or s = A q (translation).
    rot = _taylor_in(lambda s: models.rotation_attenuation(np.sqrt(s / b_coef), radius,
                                                          omega_var))
    assert rot[1] == pytest.approx(-1.0, abs=1e-9)
    assert rot[2] == pytest.approx(5 / 7, abs=1e-7)
    tra = _taylor_in(lambda s: models.translation_attenuation(np.sqrt(s / a_coef), variance))
    assert tra[1] == pytest.approx(-1.0, abs=1e-9)
    assert tra[2] == pytest.approx(1 / 2, abs=1e-7)
    # Both: the p^2 coefficient only gives A + B; the p^4 one is A^2/2 + A B + (5/7) B^2.
    total = _taylor_in(lambda s: models.signal(np.sqrt(s / b_coef), 0.0, variance, radius,
                                               omega_var).real)
    r = a_coef / b_coef
    assert total[1] == pytest.approx(-(r + 1), abs=1e-9)
    assert total[2] == pytest.approx(r**2 / 2 + r + 5 / 7, abs=1e-7)


def test_truncated_forms():
    p = np.linspace(0, 50, 11)
    radius, omega_var, variance = 0.22e-3, 1500.0, 2e-5
    assert np.allclose(models.rotation_truncated(p, radius, omega_var),
                       1 - p**2 * radius**2 * omega_var / 5, rtol=0, atol=1e-15)
    assert np.allclose(models.translation_attenuation(p, variance, truncated=True),
                       1 - p**2 * variance / 2, rtol=0, atol=1e-15)
    # Eq. 14: rotation truncates to a translation with <u^2> = (2/5) R^2 <w^2>.
    apparent = models.apparent_rotational_variance(radius, omega_var)
    assert apparent == pytest.approx(0.4 * radius**2 * omega_var, rel=1e-15)
    assert np.allclose(models.translation_attenuation(p, apparent, truncated=True),
                       models.rotation_truncated(p, radius, omega_var), rtol=0, atol=1e-15)
    assert np.allclose(models.translation_attenuation(p, variance),
                       np.exp(-p**2 * variance / 2), rtol=1e-15, atol=0)


# --------------------------------------------------------------------------- signal structure
def test_signal_is_product_of_factors():
    p = np.linspace(-318.0, 318.0, 64)
    v, var, radius, w2 = 0.041, 3e-5, 0.3e-3, 2000.0
    s1 = models.signal(p, v, var)                               # translation only
    s2 = models.signal(p, 0.0, 0.0, radius, w2)                 # rotation only
    s3 = models.signal(p, v, var, radius, w2)                   # both
    assert np.allclose(s3, s1 * s2, rtol=1e-14, atol=0)
    want = np.array([complex(mp.exp(1j * pi * v) * mp.exp(-pi**2 * var / 2))
                     * mp_iso(0.5 * (pi * radius) ** 2 * w2) for pi in p])
    assert np.allclose(s3, want, rtol=1e-12, atol=0)
    assert models.signal(0.0, v, var, radius, w2) == 1.0


def test_rotation_is_real():
    p = np.linspace(-400.0, 400.0, 33)
    rot = models.rotation_attenuation(p, 0.3e-3, 2000.0, 500.0)
    assert rot.dtype == np.float64
    assert np.all((rot > 0) & (rot <= 1))
    s = models.signal(p, 0.0, 1e-5, 0.3e-3, 2000.0, 500.0)
    assert s.dtype == np.complex128
    assert np.all(s.imag == 0.0)
    # The phase is exactly that of the mean velocity.
    s = models.signal(p, 0.02, 1e-5, 0.3e-3, 2000.0, 500.0)
    assert np.allclose(np.angle(s * np.exp(-1j * p * 0.02)), 0.0, atol=1e-13)


def test_broadcasting_shapes():
    p = np.linspace(-300, 300, 7)
    var_y = np.array([[100.0], [2000.0], [0.0]])                # (n_voxel, 1)
    out = models.rotation_attenuation(p, 0.3e-3, var_y)
    assert out.shape == (3, 7)
    for i in range(3):
        for j in range(7):
            x2 = 0.5 * (p[j] * 0.3e-3) ** 2 * var_y[i, 0]
            assert out[i, j] == pytest.approx(mp_iso(x2), rel=ISO_RTOL)
    aniso = models.rotation_attenuation(p, 0.3e-3, 100.0, var_y)
    assert aniso.shape == (3, 7)
    radius = np.array([0.22e-3, 0.3e-3])[:, None, None]         # (2, 1, 1)
    assert models.rotation_attenuation(p, radius, var_y, var_y * 2).shape == (2, 3, 7)
    sig = models.signal(p, np.array([[0.01], [0.02], [0.0]]), 1e-5, 0.3e-3, var_y)
    assert sig.shape == (3, 7)
    assert np.ndim(models.rotation_attenuation(100.0, 3e-4, 2000.0)) == 0
    assert np.ndim(models.rotation_attenuation(100.0, 3e-4, 2000.0, 10.0)) == 0
    assert models.rotation_attenuation(np.empty((0, 4)), 3e-4, 2000.0).shape == (0, 4)
    assert models.rotation_attenuation(np.empty((0, 4)), 3e-4, 2000.0, 1.0).shape == (0, 4)


# --------------------------------------------------------------------------- paper's series
def test_series_reproduces_spec_numbers():
    radius, w2 = 0.30e-3, 2000.0
    assert models.rotation_series(330.0, radius, w2) == pytest.approx(0.259, abs=5e-4)
    assert models.rotation_series(400.0, radius, w2) == pytest.approx(323.0, abs=0.5)
    # ... where the exact values are 0.1448 and 0.100 (and mpmath agrees).
    for p, exact in ((330.0, 0.1448), (400.0, 0.100)):
        x2 = 0.5 * (p * radius) ** 2 * w2
        assert models.rotation_attenuation(p, radius, w2) == pytest.approx(exact, abs=5e-4)
        assert models.rotation_attenuation(p, radius, w2) == pytest.approx(mp_iso(x2),
                                                                           rel=ISO_RTOL)


def test_series_agrees_with_exact_at_small_x():
    c = np.logspace(-6, 0, 25)
    assert rel_err(models.rotation_series(1.0, 1.0, 2 * c), [mp_iso(ci) for ci in c]).max() \
        <= 1e-13
    pairs = [(0.3, 0.1), (1.0, 0.0), (0.0, 0.5), (1e-3, 2e-3)]
    for a, b in pairs:
        got = models.rotation_series(1.0, 1.0, 2 * b, 2 * a)
        assert got == pytest.approx(mp_aniso(a, b), rel=1e-12)
    # Order 2 is exactly the truncated form 1 - p^2 R^2 (<w_y^2> + <w_z^2>)/10 (Eq. 13).
    p = np.linspace(0, 300, 9)
    assert np.allclose(models.rotation_series(p, 3e-4, 2000.0, order=2),
                       models.rotation_truncated(p, 3e-4, 2000.0), rtol=0, atol=1e-14)
    assert np.allclose(models.rotation_series(p, 3e-4, 1000.0, 3000.0, order=2),
                       1 - p**2 * 9e-8 * 4000.0 / 10, rtol=0, atol=1e-14)
