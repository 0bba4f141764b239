"""The paper's idealised test (its Section 4.1): simulated scenes against the exact models."""

from __future__ import annotations

import numpy as np
import pytest

from granmri_core.errors import InputError
from granmri_core.signal import models
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.simulate import simulate
from granmri_core.simulation.synth import idealised_scene

P = Sequence.bipolar().p
R = 0.3e-3


def batch_means(n_batches=12, n_per=2500, **kwargs):
    """Normalised total signal of independent scenes: mean and standard error per p.

    The tolerance comes from the spread of the batch means (batch-means Monte Carlo),
    not from the code under test.
    """
    vals = []
    for seed in range(n_batches):
        sig = simulate(idealised_scene(n_per, rng=1000 + seed, **kwargs), case="both")
        vals.append(sig.signal.sum(axis=0) / sig.s0.sum())
    vals = np.array(vals)
    mean = vals.mean(axis=0)
    se = np.hypot(vals.real.std(axis=0, ddof=1), vals.imag.std(axis=0, ddof=1)) / np.sqrt(
        n_batches)
    return mean, se


@pytest.mark.parametrize("var_u_mm2", [0.0, 5.0, 20.0])
def test_isotropic_scene_matches_exact_model(var_u_mm2):
    mean, se = batch_means(variance=var_u_mm2 * 1e-6, omega_var=500.0)
    model = models.signal(P, 0.0, var_u_mm2 * 1e-6, R, 500.0)
    assert np.all(np.abs(mean - model) < 5 * se + 1e-12)
    assert se.max() < 0.02  # the test has power


def test_anisotropic_scene_matches_exact_model():
    mean, se = batch_means(variance=2e-6, omega_var=1500.0, omega_var_z=100.0)
    model = models.signal(P, 0.0, 2e-6, R, 1500.0, 100.0)
    assert np.all(np.abs(mean - model) < 5 * se + 1e-12)
    # and it is not the isotropic model with the mean variance
    iso = models.signal(P, 0.0, 2e-6, R, 800.0)
    assert np.max(np.abs(mean - iso) / (se + 1e-300)) > 10


def test_correlated_rotation_breaks_the_model():
    # omega_y = omega_z violates the independence the model assumes (the paper's Fig. 4b)
    mean, se = batch_means(omega_var=500.0, correlated=True)
    model = models.signal(P, 0.0, 0.0, R, 500.0)
    assert np.max(np.abs(mean - model) / (se + 1e-300)) > 10
    assert np.max(np.abs(mean - model)) > 0.05


def test_scene_layout():
    trj = idealised_scene(500, variance=5e-6, omega_var=500.0, omega_var_x=10.0, n_samples=2,
                          rng=4)
    assert trj.position.shape == (2, 46, 500, 3) and trj.geometry.kind == "box"
    assert trj.time[0, -1] == pytest.approx(4.5e-3)
    v = np.diff(trj.position, axis=1) / 1e-4
    assert np.allclose(v, v[:, :1], atol=1e-12)  # constant velocity, along x only
    assert np.all(v[..., 1:] == 0)
    assert np.all(trj.omega == trj.omega[:, :1])
    start = trj.position[:, 0]
    assert start.min() >= R and start.max() <= 10e-3 - R  # whole spheres inside the box
    assert trj.attrs["seed"] == 4 and trj.attrs["omega_var_x_rad2_per_s2"] == 10.0
    corr = idealised_scene(200, omega_var=100.0, omega_var_z=400.0, correlated=True, rng=1)
    np.testing.assert_allclose(corr.omega[0, 0, :, 2], 2.0 * corr.omega[0, 0, :, 1])


@pytest.mark.parametrize("kwargs, match", [
    ({"n_particles": 0}, "n_particles"), ({"variance": -1.0}, "variance"),
    ({"omega_var": np.nan}, "omega_var"), ({"radius": 0.0}, "radius"),
    ({"box_size": 0.5e-3}, "box_size"), ({"n_frames": 1}, "n_frames"),
    ({"omega_var": 0.0, "omega_var_z": 5.0, "correlated": True}, "omega_var"),
])
def test_scene_errors(kwargs, match):
    with pytest.raises(InputError, match=match):
        idealised_scene(**kwargs)


# --------------------------------------------------------------------------- heterogeneous
def _rot_isotropic(p, radius, omega2):
    """Exact isotropic rotation factor 3/(2x^2) (1 - D(x)/x), x^2 = p^2 R^2 <w^2>/2 (SPEC 2)."""
    from scipy.special import dawsn

    x = np.sqrt(0.5 * (p * radius) ** 2 * omega2)
    small = x < 0.05
    xs = np.where(small, 1.0, x)
    exact = 1.5 / xs**2 * (1.0 - dawsn(xs) / xs)
    series = 1.0 - 2.0 * x**2 / 5.0 + 4.0 * x**4 / 35.0
    return np.where(small, series, exact)


def _tau_mixture(p, var_u, omega2, sigma_tau, n_nodes=60):
    """E_tau[exp(-p^2 tau <u^2>/2) Rot(p; R, tau <w^2>)] by Gauss-Hermite over ln tau."""
    t, w = np.polynomial.hermite.hermgauss(n_nodes)
    tau = np.exp(np.sqrt(2.0) * sigma_tau * t - 0.5 * sigma_tau**2)
    vals = np.exp(-0.5 * p[:, None] ** 2 * tau * var_u) * _rot_isotropic(
        p[:, None], R, tau * omega2)
    return vals @ w / np.sqrt(np.pi)


def test_heterogeneous_scene_matches_the_temperature_mixture():
    """Whole grains (sum over voxels) of a sigma_tau = 0.8 scene: the tau mixture, not the
    homogeneous model. Tolerance: 5 batch-means standard errors (12 independent scenes)."""
    sigma_tau, var_u, omega2 = 0.8, 10e-6, 800.0
    mean, se = batch_means(variance=var_u, omega_var=omega2, temperature_log_sd=sigma_tau)
    want = _tau_mixture(P, var_u, omega2, sigma_tau)
    assert np.all(np.abs(mean - want) < 5 * se + 1e-12)
    assert se.max() < 0.02
    # the Gauss-Hermite mixture itself: converged, and 1 at p = 0
    np.testing.assert_allclose(_tau_mixture(P, var_u, omega2, sigma_tau, 120), want, atol=1e-12)
    homogeneous = models.signal(P, 0.0, var_u, R, omega2)
    assert np.max(np.abs(mean - homogeneous) / (se + 1e-300)) > 10


def test_temperature_scales_both_velocities_of_each_grain():
    """E[tau] = 1 keeps the variances; E[u^4]/E[u^2]^2 = 3 exp(sigma^2); u^2 and omega^2 correlate.

    Monte Carlo over 2e5 grains; tolerances ~5 standard errors of each moment.
    """
    sigma = 0.5
    traj = idealised_scene(200_000, variance=4e-6, omega_var=900.0, n_frames=2, rng=3,
                           temperature_log_sd=sigma)
    u = traj.velocity[0, 0, :, 0]
    wy, wz = traj.omega[0, 0, :, 1], traj.omega[0, 0, :, 2]
    assert np.mean(u**2) == pytest.approx(4e-6, rel=0.02)
    assert np.mean(wy**2) == pytest.approx(900.0, rel=0.02)
    kurt = np.mean(u**4) / np.mean(u**2) ** 2
    assert kurt == pytest.approx(3 * np.exp(sigma**2), rel=0.05)
    # corr(u^2, w_y^2) = Var(tau) / (E[u^4]/E[u^2]^2 - 1) with E[tau^2] = exp(sigma^2)
    var_tau = np.exp(sigma**2) - 1.0
    want = var_tau / (3 * np.exp(sigma**2) - 1.0)
    assert np.corrcoef(u**2, wy**2)[0, 1] == pytest.approx(want, abs=0.02)
    assert np.corrcoef(wy**2, wz**2)[0, 1] == pytest.approx(want, abs=0.02)
    assert traj.attrs["temperature_log_sd"] == sigma and "lognormal" in traj.attrs["temperature"]


def test_temperature_zero_is_the_homogeneous_scene():
    a = idealised_scene(500, variance=1e-6, omega_var=100.0, rng=4)
    b = idealised_scene(500, variance=1e-6, omega_var=100.0, rng=4, temperature_log_sd=0.0)
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.omega, b.omega)
    with pytest.raises(InputError, match="temperature_log_sd"):
        idealised_scene(10, temperature_log_sd=-0.1)
