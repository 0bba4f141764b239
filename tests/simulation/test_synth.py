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
