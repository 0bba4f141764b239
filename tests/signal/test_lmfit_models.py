"""lmfit Model wrappers, and the per-voxel lmfit reference against the vectorised path."""

from __future__ import annotations

import numpy as np
import pytest

from granmri_core.signal import fitting, models
from granmri_core.signal.lmfit_models import (
    GaussianModel,
    ParabolaModel,
    PFGSignalModel,
    RotationModel,
    reference_fit,
)

P64 = np.linspace(-318.0, 318.0, 64)
R = 0.25e-3


def test_curves_are_the_models_formulas():
    g, par, rot = GaussianModel(), ParabolaModel(), RotationModel()
    assert np.allclose(g.eval(p=P64, amplitude=2.0, variance=3e-5),
                       2 * np.exp(-0.5 * P64**2 * 3e-5), rtol=1e-14)
    assert np.allclose(par.eval(p=P64, amplitude=1.0, variance=3e-5), 1 - 0.5 * P64**2 * 3e-5)
    assert np.allclose(rot.eval(p=P64, amplitude=1.0, variance=1e-5, omega_variance=900.0,
                                radius=R), models.signal(P64, 0, 1e-5, R, 900.0).real,
                       rtol=1e-13)


@pytest.mark.parametrize("cls,truth", [(GaussianModel, dict(amplitude=0.9, variance=3e-5)),
                                       (ParabolaModel, dict(amplitude=1.1, variance=1e-5))])
def test_guess_and_fit_recover_noise_free_truth(cls, truth):
    m = cls()
    y = m.eval(p=P64, **truth)
    res = m.fit(y, m.guess(y, p=P64), p=P64)
    for name, value in truth.items():
        assert res.params[name].value == pytest.approx(value, rel=1e-7)


def test_rotation_model_with_translation_fixed():
    m = RotationModel()
    y = m.eval(p=P64, amplitude=1.0, variance=1e-5, omega_variance=1500.0, radius=R)
    params = m.guess(y, p=P64, radius=R, translational=1e-5)
    assert not params["variance"].vary and not params["radius"].vary
    res = m.fit(y, params, p=P64)
    assert res.params["omega_variance"].value == pytest.approx(1500.0, rel=1e-6)


def test_complex_signal_model_recovers_velocity_beyond_pi():
    m = PFGSignalModel()
    truth = dict(amplitude=3.0, phase=0.8, velocity=0.041, variance=2e-5)
    y = m.eval(p=P64, radius=R, **truth)
    params = m.guess(y, p=P64, radius=R)
    res = m.fit(y, params, p=P64)
    assert 0.041 * P64.max() > 13
    for name, value in truth.items():
        assert res.params[name].value == pytest.approx(value, rel=1e-6)


@pytest.mark.parametrize("model,free,truth", [
    ("gaussian", (True, True, False), (1.0, 2e-5, 0.0)),
    ("parabola", (True, True, False), (1.0, 1e-5, 0.0)),
    ("rotation", (True, False, True), (1.0, 0.0, 1200.0)),
])
def test_reference_agrees_with_vectorised_path(model, free, truth):
    rng = np.random.default_rng(21)
    n, sigma = 12, 0.01
    a, v, w = truth
    clean = (1 - 0.5 * P64**2 * v) if model == "parabola" else models.signal(P64, 0, v, R, w).real
    y = a * clean + rng.normal(0, sigma, (n, 64))
    weights = np.where(np.abs(P64) <= (120 if model == "parabola" else 318), sigma**-2, 0.0)
    weights = np.broadcast_to(weights, y.shape)
    vec = fitting.fit_curves(model, P64, y, weights, radius=R, free=free, fixed=(1, 0, 0))
    ref = reference_fit(model, P64, y, weights, radius=R, free=free)
    for k in np.flatnonzero(free):
        assert np.allclose(vec.params[:, k], ref["params"][:, k], rtol=1e-6,
                           atol=1e-6 * np.abs(ref["errors"][:, k]).max())
        assert np.allclose(vec.errors[:, k], ref["errors"][:, k], rtol=1e-4)
    assert np.allclose(vec.chi2, ref["chi2"], rtol=1e-8)


@pytest.mark.parametrize("free,truth", [((True, False, True), (1.0, 0.0, 900.0)),
                                        ((True, True, True), (1.0, 1.5e-5, 1200.0))])
def test_rotation_fits_agree_with_lmfit_at_tight_tolerance(free, truth):
    """Rotation-only and joint fits (the T-parametrised one included) against per-voxel
    lmfit, both converged tightly: the same minimum to 1e-5 standard errors, and never a
    worse chi-square. (lmfit's MINPACK stops ~3e-6 standard errors from the minimum: a
    chi-square change of 1e-11 in 64, near float64 resolution of the cost; the vectorised
    fit is the closer one, its chi-square the lower.)"""
    rng = np.random.default_rng(23)
    n, sigma = 10, 0.005
    a, v, w = truth
    y = a * models.signal(P64, 0, v, R, w).real + rng.normal(0, sigma, (n, 64))
    weights = np.full(y.shape, sigma**-2)
    ref = reference_fit("rotation", P64, y, weights, radius=R, free=free,
                        fit_kws={"xtol": 1e-15, "ftol": 1e-15, "gtol": 1e-15})
    for total in ((False, True) if free[1] else (False,)):
        vec = fitting.fit_curves("rotation", P64, y, weights, radius=R, free=free,
                                 fixed=(1, 0, 0), tol=1e-7, max_iter=400, total=total)
        par = vec.params.copy()
        if total:
            par[:, 1] -= 0.4 * R**2 * par[:, 2]
        for k in np.flatnonzero(free):
            assert np.all(np.abs(par[:, k] - ref["params"][:, k]) <= 1e-5 * ref["errors"][:, k])
        if not total:
            assert np.allclose(vec.errors[:, free], ref["errors"][:, free], rtol=1e-4)
        assert np.allclose(vec.chi2, ref["chi2"], rtol=1e-9)
        assert np.all(vec.chi2 <= ref["chi2"] * (1 + 1e-14))
