"""Cumulant fits and the heterogeneous ensemble signal, against independent truth."""

import numpy as np
import pytest
from scipy import integrate

from granmri_core.signal.cumulants import excess_kurtosis, fit_even, fit_odd, solve_normal
from granmri_core.signal.models import heterogeneous_signal, rotation_attenuation

P = np.linspace(-318.0, 318.0, 64)


# --------------------------------------------------------------------------- ensemble signal
@pytest.mark.parametrize("log_sd,omega_var", [(0.0, 1000.0), (0.7, 0.0), (1.2, 1500.0)])
def test_heterogeneous_signal_matches_adaptive_quadrature(log_sd, omega_var):
    """Gauss-Hermite over ln tau against scipy's adaptive quadrature of the same integral."""
    u2, radius = 40e-6, 0.3e-3
    got = heterogeneous_signal(P[::7], 0.0, u2, radius, omega_var, log_sd)
    for p, value in zip(P[::7], got, strict=True):
        def integrand(z, p=p):
            tau = np.exp(log_sd * z - 0.5 * log_sd**2)
            rot = float(rotation_attenuation(p, radius, tau * omega_var))
            return np.exp(-0.5 * z * z) / np.sqrt(2 * np.pi) * np.exp(-0.5 * p * p * tau * u2) * rot
        ref = integrate.quad(integrand, -14, 14, limit=400, epsabs=1e-13, epsrel=1e-12)[0]
        # 48 Gauss-Hermite nodes: ~1e-9 at log-sd 1.2 (the integrand widens with log-sd)
        assert value.real == pytest.approx(ref, abs=5e-9)
        assert value.imag == pytest.approx(0.0, abs=1e-15)


def test_heterogeneous_signal_cumulants_are_the_analytic_ones():
    """ln S at small p: k2 = <u^2> + 0.4 R^2 <omega^2>; kurtosis 3 (e^{s^2} - 1), no rotation."""
    u2, radius, w2, s = 30e-6, 0.25e-3, 800.0, 0.8
    p = np.array([2.0, 4.0])
    ln = np.log(np.abs(heterogeneous_signal(p, 0.01, u2, radius, w2, s)))
    # two-point solve of ln S = -k2 p^2/2 + k4 p^4/24 (the p^6 term is < 1e-12 relative here)
    a = np.stack([-p**2 / 2, p**4 / 24], axis=1)
    k2, _ = np.linalg.solve(a, ln)
    assert k2 == pytest.approx(u2 + 0.4 * radius**2 * w2, rel=1e-6)
    p = np.array([10.0, 20.0])
    ln = np.log(heterogeneous_signal(p, 0.0, u2, 0.0, 0.0, s).real)
    k2, k4 = np.linalg.solve(np.stack([-p**2 / 2, p**4 / 24], axis=1), ln)
    assert k2 == pytest.approx(u2, rel=1e-4)
    assert k4 / k2**2 == pytest.approx(3 * (np.exp(s * s) - 1), rel=2e-2)
    phase = np.angle(heterogeneous_signal(np.array([50.0]), 0.02, u2, radius, w2, s))
    assert phase[0] == pytest.approx(50.0 * 0.02)


# --------------------------------------------------------------------------- fits
def test_fit_even_recovers_exact_coefficients():
    k2 = np.array([20e-6, 60e-6])
    k4 = np.array([2e-10, 9e-10])
    y = np.exp(-k2[:, None] * P**2 / 2 + k4[:, None] * P**4 / 24) * np.array([[1.0], [0.9]])
    w = np.where(np.abs(P) <= 120, 1e6, 0.0)[None, :].repeat(2, axis=0)
    fit = fit_even(P, y, w, 2)
    assert np.allclose(fit.k2, k2, rtol=1e-8)
    assert np.allclose(fit.k4, k4, rtol=1e-6)
    assert np.allclose(fit.amplitude, [1.0, 0.9], rtol=1e-10)
    assert np.all(fit.ok)
    gauss = fit_even(P, y, w, 1)
    assert np.all(np.isnan(gauss.k4))
    # a Gaussian fit of a signal with positive k4 underestimates k2
    assert np.all(gauss.k2 < k2)


def test_fit_even_errors_match_monte_carlo():
    rng = np.random.default_rng(4)
    n, sigma = 4000, 0.01
    clean = np.exp(-40e-6 * P**2 / 2)
    y = clean + sigma * rng.standard_normal((n, P.size))
    w = np.where(np.abs(P) <= 200, 1 / sigma**2, 0.0)[None, :].repeat(n, axis=0)
    fit = fit_even(P, y, w, 2)
    z = (fit.k2 - 40e-6) / fit.k2_err
    # 4000 draws: std of z known to +-0.035 (3 se)
    assert abs(z.mean()) < 0.06
    assert abs(z.std() - 1) < 0.035


@pytest.mark.parametrize("order", [1, 2, 3])
def test_fit_even_is_the_least_squares_minimum(order):
    """Against scipy's least_squares on the points themselves (no merging of +-p, no shared
    basis): noisy curves, uneven weights, one-sided and asymmetric windows, per-curve scales.
    chi^2 equals the independent minimum to 1e-9 relative, k2 to 1e-4 of its error."""
    from scipy.optimize import least_squares

    rng = np.random.default_rng(11)
    n = 6
    k2 = rng.uniform(10e-6, 60e-6, n)
    k4 = rng.uniform(0.0, 1.0, n) * k2**2
    clean = np.exp(-k2[:, None] * P**2 / 2 + k4[:, None] * P**4 / 24)
    y = clean + 0.003 * rng.standard_normal(clean.shape)
    w = rng.uniform(0.5, 2.0, clean.shape) / 0.003**2
    cuts = [(-318, 318), (-150, 200), (0, 250), (-250, 90), (-120, 120), (-318, 0)]
    for i, (lo, hi) in enumerate(cuts):
        w[i, (P < lo) | (P > hi)] = 0.0
    fit = fit_even(P, y, w, order)
    for i in range(n):
        use = w[i] > 0
        s = np.abs(P[use]).max()
        u = (P[use] / s) ** 2

        def resid(c, i=i, use=use, u=u):
            return np.sqrt(w[i, use]) * (y[i, use] - np.exp(np.polyval(c[::-1], u)))

        x0 = np.zeros(order + 1)
        x0[1] = -k2[i] * s**2 / 2
        ref = least_squares(resid, x0, xtol=1e-15, ftol=1e-15, gtol=1e-15, method="lm")
        chi2 = np.sum(ref.fun**2)
        assert fit.chi2[i] == pytest.approx(chi2, rel=1e-9)
        assert abs(fit.k2[i] - (-2 * ref.x[1] / s**2)) < 1e-4 * fit.k2_err[i]
        assert fit.dof[i] == use.sum() - (order + 1)


def test_fit_even_merges_plus_and_minus_p_that_differ_in_the_last_bits():
    """A grid symmetric about 0 in floating point (linspace) and the exactly mirrored grid
    give the same fit: +-p are one |p| either way."""
    rng = np.random.default_rng(2)
    y = np.exp(-30e-6 * P**2 / 2) + 0.01 * rng.standard_normal((50, P.size))
    w = np.full(y.shape, 1e4)
    mirrored = np.concatenate([-P[32:][::-1], P[32:]])
    assert not np.array_equal(np.abs(P[:32][::-1]), P[32:]) or np.array_equal(P, mirrored)
    a = fit_even(P, y, w, 2)
    b = fit_even(mirrored, y, w, 2)
    np.testing.assert_allclose(a.k2, b.k2, rtol=1e-10)
    np.testing.assert_allclose(a.chi2, b.chi2, rtol=1e-10)


def test_fit_odd_recovers_a_cubic_phase():
    k1, k3 = 0.03, 4e-8
    phase = 0.4 + k1 * P - k3 * P**3 / 6
    w = np.ones((1, P.size))
    fit = fit_odd(P, phase[None, :], w, 2)
    assert fit.k1[0] == pytest.approx(k1, rel=1e-10)
    assert fit.k3[0] == pytest.approx(k3, rel=1e-8)
    assert fit.offset[0] == pytest.approx(0.4, abs=1e-12)
    line = fit_odd(P, phase[None, :], w, 1)
    assert abs(line.k1[0] - k1) > 1e-4          # the cubic term biases a straight line


def test_excess_kurtosis_error_matches_numerical_propagation():
    k2, k4 = 50e-6, 4e-9
    cov = np.array([[4e-14, 3e-18], [3e-18, 1e-18]])
    kurt, err = excess_kurtosis(np.array([k2]), np.array([np.sqrt(cov[0, 0])]), np.array([k4]),
                                np.array([np.sqrt(cov[1, 1])]), np.array([cov[0, 1]]))
    assert kurt[0] == pytest.approx(k4 / k2**2)
    h2, h4 = 1e-12, 1e-15
    grad = np.array([((k4 / (k2 + h2) ** 2) - (k4 / (k2 - h2) ** 2)) / (2 * h2),
                     (((k4 + h4) / k2**2) - ((k4 - h4) / k2**2)) / (2 * h4)])
    assert err[0] == pytest.approx(np.sqrt(grad @ cov @ grad), rel=1e-5)


@pytest.mark.parametrize("k", [2, 3, 4, 5])
def test_solve_normal_matches_lapack_and_refuses_singular(k):
    rng = np.random.default_rng(k)
    a = rng.normal(size=(200, 3 * k, k)) * np.exp(rng.normal(size=(200, 1, k)))
    m = np.einsum("bik,bil->bkl", a, a)
    g = rng.normal(size=(200, k))
    # singular (rank k-1) and non-finite systems must come back NaN, not as garbage
    m[0, :, -1] = m[0, :, 0]
    m[0, -1, :] = m[0, 0, :]
    m[1, 0, 0] = np.nan
    x, inv = solve_normal(m, g)
    assert np.all(np.isnan(x[:2])) and np.all(np.isnan(inv[:2]))
    np.testing.assert_allclose(x[2:], np.linalg.solve(m[2:], g[2:][..., None])[..., 0],
                               rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(inv[2:], np.linalg.inv(m[2:]), rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize("k", [1, 2, 4])
def test_solve_normal_leaves_its_inputs_unchanged(k):
    """One system (a batch of one stays contiguous when moved): the caller's matrix and
    right-hand side are not scaled in place; the solution is LAPACK's."""
    rng = np.random.default_rng(k)
    a = rng.normal(size=(1, 10, k))
    m = np.einsum("bij,bik->bjk", a, a) * 1e6
    g = rng.normal(size=(1, k))
    m0, g0 = m.copy(), g.copy()
    x, _ = solve_normal(m, g)
    np.testing.assert_array_equal(m, m0)
    np.testing.assert_array_equal(g, g0)
    np.testing.assert_allclose(x[0], np.linalg.solve(m0[0], g0[0]), rtol=1e-12)


@pytest.mark.parametrize("p", [np.linspace(-318.0, 318.0, 64), np.linspace(-318.0, 318.0, 63),
                               np.r_[np.linspace(-300.0, 0.0, 20), np.linspace(10.0, 200.0, 7)],
                               np.array([3.0, -3.0, 3.0, 1.0, -7.0])])
def test_sum_by_abs_sums_each_group_of_equal_abs_p(p):
    """Pairs (+p, -p), singletons and a group of three, on 3-D data and on booleans (counts),
    against a loop over the groups written here."""
    from granmri_core.signal.cumulants import abs_groups, sum_by_abs

    rng = np.random.default_rng(3)
    a = rng.random((4, 5, len(p)))
    b = rng.random((4, 5, len(p))) > 0.5
    values, inv = abs_groups(p)
    assert np.allclose(values, np.unique(np.round(np.abs(p), 9)))
    got_a, got_b = sum_by_abs(p, a, b)[1]
    for g in range(len(values)):
        assert np.allclose(got_a[..., g], a[..., inv == g].sum(axis=-1), rtol=1e-15)
        assert np.array_equal(got_b[..., g], b[..., inv == g].sum(axis=-1))
