"""Tests of granmri_core.geometry.volume: the closed-form sphere-cylinder and sphere-shell volumes.

Independent truth: mpmath integrals of circle-circle lens areas (elementary) over the axis
coordinate, split where the lens changes topology (another decomposition than the code's
Green's-theorem / elliptic-integral one and than the old quadrature's strip sections).
The old adaptive quadrature (``method="quadrature"``) is compared as well: both are measured
against the truth, and against each other only at a tolerance where the quadrature is exact.
"""

from __future__ import annotations

import math

import mpmath as mp
import numpy as np
import pytest

from granmri_core.errors import InputError
from granmri_core.geometry import volume

# absolute error allowed, as a fraction of the sphere volume (measured worst ~3e-15)
CLOSED_TOL = 2e-14


def _lens(rho, c, d):
    """Area of the intersection of disks of radii rho and c with centres d apart (mpmath)."""
    if rho <= 0 or c <= 0 or d >= rho + c:
        return mp.mpf(0)
    if d <= abs(rho - c):
        return mp.pi * min(rho, c) ** 2
    a1 = rho**2 * mp.acos((d * d + rho * rho - c * c) / (2 * d * rho))
    a2 = c**2 * mp.acos((d * d + c * c - rho * rho) / (2 * d * c))
    return a1 + a2 - mp.sqrt((-d + rho + c) * (d + rho - c) * (d - rho + c) * (d + rho + c)) / 2


def _mp_fraction(d, radius, c, dps=30):
    """Fraction of the sphere inside the cylinder r <= c: 2 int_0^R lens(sqrt(R^2 - z^2)) dz."""
    with mp.workdps(dps):
        d, radius, c = mp.mpf(d), mp.mpf(radius), mp.mpf(c)
        pts = {mp.mpf(0), radius}
        for rho in (abs(c - d), c + d):  # the section radius where the lens changes topology
            if 0 < rho < radius:
                pts.add(mp.sqrt(radius**2 - rho**2))
        vol = 2 * mp.quad(lambda z: _lens(mp.sqrt(max(radius**2 - z * z, 0)), c, d), sorted(pts))
        return vol / (mp.mpf(4) / 3 * mp.pi * radius**3)


def _closed_fraction(d, radius, c):
    got = volume.cylinder_volume(np.array([d]), np.array([radius]), np.array([c]))[0]
    return got / (4.0 / 3.0 * math.pi * radius**3)


R = 3e-4
RI = 0.016
HARD_CASES = {
    # sphere tangent to the cylinder from inside and from outside, exactly and nearly
    "tangent inside": (RI - R, R, RI),
    "tangent outside": (RI + R, R, RI),
    "nearly tangent inside": (RI - R * (1 - 1e-9), R, RI),
    "tiny overlap outside": (RI + R * (1 - 1e-9), R, RI),
    "small overlap outside": (RI + R * (1 - 1e-4), R, RI),
    # centre on the cylinder (the pole term's jump), exactly and 1 ulp-ish off
    "centre on the radius": (RI, R, RI),
    "centre 1e-13 inside": (RI - 1e-13, R, RI),
    "centre 1e-12 outside": (RI + 1e-12, R, RI),
    # sphere larger than the cylinder / shell
    "thin cylinder through the sphere": (1e-4, R, 2e-5),
    "thin cylinder near the surface": (2.5e-4, R, 1e-5),
    "cylinder inside the shadow, internally tangent (m = 1)": (R - 1e-4, R, 1e-4),
    "centre on a small cylinder, internally tangent": (0.5 * R, R, 0.5 * R),
    "centre on a small cylinder": (0.4 * R, R, 0.4 * R),
    # centre on the axis
    "centre on the axis, cylinder inside": (0.0, R, 0.6 * R),
    "centre on the axis, cylinder nearly R": (0.0, R, R * (1 - 1e-8)),
    "centre near the axis, cylinder nearly R": (1e-9, R, R * (1 - 1e-8)),
    "centre near the axis, cylinder nearly R (closed form)": (1e-7, R, R - 5e-8),
    "cylinder of R/3e5 at the surface (quadrature fallback)": (R * (1 - 1e-9), R, 1e-9),
    # a cylinder radius of 1e5 sphere radii (nearly a plane)
    "large cylinder": (1e5 * R + 0.3 * R, R, 1e5 * R),
}


@pytest.mark.parametrize("case", list(HARD_CASES))
def test_closed_form_matches_mpmath_on_hard_cases(case):
    d, radius, c = HARD_CASES[case]
    want = _mp_fraction(d, radius, c)
    got = _closed_fraction(d, radius, c)
    assert abs(got - float(want)) <= CLOSED_TOL


def test_closed_form_matches_mpmath_on_random_cuts():
    rng = np.random.default_rng(11)
    # the annulus ROI's regime (cylinders of 16-24 mm, R = 0.2-0.3 mm) and a sphere comparable
    # with the cylinder
    for c_over_r in (60.0, 2.0, 0.7):
        for _ in range(6):
            radius = rng.uniform(2e-4, 3e-4)
            c = c_over_r * radius
            d = max(0.0, c + rng.uniform(-1, 1) * radius)
            assert abs(_closed_fraction(d, radius, c) - float(_mp_fraction(d, radius, c, 20))) \
                <= CLOSED_TOL


def test_limits_whole_sphere_nothing_and_on_axis_formula():
    got = volume.cylinder_volume(np.array([0.0, 0.02, 0.0, 1e-4]), R,
                                 np.array([1.0, 0.001, 0.0, 0.0]))
    np.testing.assert_array_equal(got, [4.0 / 3.0 * math.pi * R**3, 0.0, 0.0, 0.0])
    # centre on the axis: the sphere minus two caps, (4 pi/3)(R^3 - (R^2 - c^2)^(3/2))
    c = np.linspace(0.05, 0.95, 7) * R
    want = 1.0 - (1.0 - (c / R) ** 2) ** 1.5
    got = volume.cylinder_volume(np.zeros(7), R, c) / (4.0 / 3.0 * math.pi * R**3)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-15)


def test_closed_form_matches_the_old_quadrature():
    rng = np.random.default_rng(12)
    n = 1500
    c = RI + rng.integers(0, 60, n) * 127e-6
    d = c + rng.uniform(-R, R, n)
    radius = np.full(n, R)
    sphere = 4.0 / 3.0 * math.pi * R**3
    closed = volume.cylinder_volume(d, radius, c) / sphere
    # at the default tolerance the quadrature's own error reaches a few 1e-12 (it is bounded by
    # QUADRATURE_TOL = 1e-8); at tol = 1e-11 it is below 1e-13
    default = volume.cylinder_volume(d, radius, c, method="quadrature") / sphere
    tight = volume.cylinder_volume(d, radius, c, 1e-11, method="quadrature") / sphere
    assert np.max(np.abs(closed - default)) < 1e-11
    assert np.max(np.abs(closed - tight)) < 1e-13
    # the disagreement at the default tolerance is the quadrature's: check the worst against mpmath
    worst = int(np.argmax(np.abs(closed - default)))
    want = float(_mp_fraction(d[worst], R, c[worst], 20))
    assert abs(closed[worst] - want) <= CLOSED_TOL


def test_shell_fraction_methods_and_monte_carlo():
    rng = np.random.default_rng(13)
    d = rng.uniform(RI, RI + 7e-3, 200)
    lo = d + rng.uniform(-1.2 * R, 0.8 * R, 200)
    hi = lo + 127e-6
    closed = volume.sphere_shell_volume_fraction(d, R, lo, hi)
    tight = volume.sphere_shell_volume_fraction(d, R, lo, hi, tol=1e-11, method="quadrature")
    np.testing.assert_allclose(closed, tight, rtol=0, atol=2e-13)
    # one shell against Monte Carlo (5 sigma)
    n = 400_000
    v = rng.normal(size=(n, 3))
    pts = v / np.linalg.norm(v, axis=1)[:, None] * (R * rng.random(n) ** (1 / 3))[:, None]
    rr = np.hypot(pts[:, 0] + d[0], pts[:, 1])
    p = np.mean((rr >= lo[0]) & (rr <= hi[0]))
    assert abs(closed[0] - p) <= 5 * math.sqrt(max(p * (1 - p), 1 / n) / n)


def test_sphere_larger_than_the_shell():
    # a thin shell (width 0.1 R) at radius 0.5 R through a sphere centred 0.2 R off the axis
    d, lo, hi = 0.2 * R, 0.5 * R, 0.6 * R
    want = float(_mp_fraction(d, R, hi) - _mp_fraction(d, R, lo))
    got = volume.sphere_shell_volume_fraction(d, R, lo, hi)[0]
    assert abs(got - want) <= CLOSED_TOL


def test_cel_matches_mpmath():
    kc = np.array([1.0, 0.3, 1e-3, 1e-12])
    p = np.array([1.0, 1e4, 0.02, 3.0])
    got = volume._cel1(kc, p)
    for k, pp, g in zip(kc, p, got, strict=True):
        with mp.workdps(30):
            want = mp.quad(lambda t, k=k, pp=pp: 1 / ((mp.cos(t) ** 2 + pp * mp.sin(t) ** 2)
                                                      * mp.sqrt(mp.cos(t) ** 2
                                                                + k * k * mp.sin(t) ** 2)),
                           [0, mp.atan(1 / mp.sqrt(pp)), mp.pi / 2])
        assert abs(g / float(want) - 1) < 1e-14


def test_unknown_method_is_rejected():
    with pytest.raises(InputError, match="method"):
        volume.cylinder_volume(np.array([0.016]), R, np.array([0.016]), method="simpson")
