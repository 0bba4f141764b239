"""The window scan of the exact-Rot model: fitted in R^2 <omega^2>, kept between calls.

Truth is the model's own structure: Rot and the translational factor depend on the radius R
and W = <omega^2> only through R^2 W (tested against model_curve here), so fits at two radii
are one fit; and the scan at unit radius must equal the scan fitted at the radius itself.
"""

import numpy as np
import pytest

from granmri_core.processing import _memo, process, reuse_fits, windows
from granmri_core.processing.settings import ProcessSettings
from granmri_core.signal import fitting
from granmri_core.signal.models import signal as model_signal

P = np.linspace(-318.0, 318.0, 64)
R1, R2 = 0.22e-3, 0.30e-3


@pytest.fixture(autouse=True)
def _fresh_memo():
    was = reuse_fits(False)
    yield
    reuse_fits(was)


def rot_curves(n=30, rng=0, translation=True):
    gen = np.random.default_rng(rng)
    v = np.linspace(2e-6, 3e-5, n)[:, None] * translation
    w = np.linspace(300.0, 2000.0, n)[:, None]
    y = model_signal(P, 0.0, v, R1, w).real + gen.normal(0, 0.004, (n, len(P)))
    return y, np.full(y.shape, 0.004**-2)


def test_rot_model_depends_on_radius_and_omega_only_through_their_product():
    w = np.array([10.0, 800.0, 5000.0])
    for total in (False, True):
        a = fitting.model_curve("rotation", P, 1.0, 2e-5, w, R1, total=total)
        b = fitting.model_curve("rotation", P, 1.0, 2e-5, w * R1**2 / R2**2, R2, total=total)
        assert np.allclose(a, b, rtol=1e-13, atol=1e-15)


@pytest.mark.parametrize("v_mode,free", [("joint", (True, True, True)),
                                         ("zero", (True, False, True))])
def test_unit_radius_scan_equals_the_scan_at_the_radius(v_mode, free):
    y, w = rot_curves()
    cfg = ProcessSettings(model="rotation", v_mode=v_mode, radius=R1)
    grid, fixed_index = windows.scan_grid(P, cfg, sum(free))
    fixed = np.tile([1.0, 0.0, 0.0], (len(y), 1))
    radius = np.full(len(y), R1)
    unit = windows.fit_windows(cfg, P, y, w, grid, fixed_index, radius, free, fixed)
    direct = windows._fit_windows(cfg, P, y, w, grid, fixed_index, radius, free, fixed, None,
                                  None, "rotation")
    err = np.sqrt(np.diagonal(direct.cov, axis1=1, axis2=2))
    for k in np.flatnonzero(free):
        good = np.isfinite(err[:, k]) & (err[:, k] > 0)
        assert np.all(np.abs(unit.params[good, k] - direct.params[good, k])
                      <= 1e-5 * err[good, k])
    assert np.array_equal(unit.index, direct.index)
    assert np.array_equal(unit.ok, direct.ok) and np.array_equal(unit.separated,
                                                                 direct.separated)
    assert np.allclose(unit.total, direct.total, rtol=1e-9, equal_nan=True)


def test_profiles_at_two_radii_are_one_fit_rescaled():
    y, _ = rot_curves(translation=False)
    sig_s = 1000.0 * (y + 0j)
    from granmri_core import PFGSignal

    sig = PFGSignal(signal=sig_s, p=P, position=np.arange(len(y)) * 1e-4,
                    attrs={"case": "rotation"})
    a = process(sig, model="rotation", radius=R1)
    b = process(sig, model="rotation", radius=R2)
    assert np.array_equal(a.flag, b.flag)
    ok = a.flag == "ok"
    assert ok.sum() >= 20
    assert np.allclose(a.variance, b.variance, rtol=1e-9)
    assert np.all(np.abs(a.omega_variance * R1**2 - b.omega_variance * R2**2)[ok]
                  <= 1e-6 * (a.omega_variance_err * R1**2)[ok])


def test_kept_fits_give_the_same_numbers_and_are_never_modified(monkeypatch):
    y, _ = rot_curves()
    from granmri_core import PFGSignal

    sig = PFGSignal(signal=1000.0 * (y + 0j), p=P, position=np.arange(len(y)) * 1e-4)
    fresh = process(sig, model="rotation", radius=R2, p_max=200.0)
    reuse_fits(True)
    calls = []
    real = windows._fit_windows
    monkeypatch.setattr(windows, "_fit_windows", lambda *a, **k: calls.append(1) or real(*a, **k))
    first = process(sig, model="rotation", radius=R1, p_max=200.0)
    assert len(calls) == 1
    first.omega_variance[:] = -1.0       # a caller scribbling on its result
    first.variance[:] = -1.0
    kept = process(sig, model="rotation", radius=R2, p_max=200.0)
    assert len(calls) == 1               # the radius change re-used the fit
    for col in ("variance", "variance_err", "omega_variance", "omega_variance_err"):
        x, ref = getattr(kept, col), getattr(fresh, col)
        assert np.allclose(x, ref, rtol=1e-12, equal_nan=True), col
    assert np.array_equal(kept.flag, fresh.flag)
    process(sig, model="rotation", radius=R2, p_max=190.0)
    assert len(calls) == 2               # another window is another fit
    reuse_fits(False)
    assert _memo.lookup(next(iter(_memo._entries), b"")) is None
    process(sig, model="rotation", radius=R2, p_max=200.0)
    assert len(calls) == 3


def test_kept_cumulant_check_of_a_decomposition_gives_fresh_numbers(monkeypatch):
    """Ratio route with the exact Rot: its model-free cumulant check is kept across a radius
    change, and the decomposition equals a fresh call's."""
    import importlib

    from granmri_core import PFGSignal

    process_module = importlib.import_module("granmri_core.processing.process")
    gen = np.random.default_rng(4)
    n = 24
    v = np.linspace(2e-6, 3e-5, n)[:, None]
    w = np.linspace(300.0, 2000.0, n)[:, None]

    def noisy(clean):
        return 1000.0 * clean + 2.0 * (gen.standard_normal(clean.shape)
                                       + 1j * gen.standard_normal(clean.shape))

    pos = np.arange(n) * 1e-4
    tot = PFGSignal(signal=noisy(model_signal(P, 0.0, v, R1, w)), p=P, position=pos)
    tra = PFGSignal(signal=noisy(model_signal(P, 0.0, v) + 0 * w), p=P, position=pos)
    fresh = process(tot, model="rotation", radius=R2, translational=tra)
    reuse_fits(True)
    scans = []
    real = process_module.scan_cumulants
    monkeypatch.setattr(process_module, "scan_cumulants",
                        lambda *a, **k: scans.append(1) or real(*a, **k))
    process(tot, model="rotation", radius=R1, translational=tra)
    n_first = len(scans)
    kept = process(tot, model="rotation", radius=R2, translational=tra)
    assert len(scans) == n_first
    for col in ("omega_variance", "omega_variance_err", "translational_variance"):
        assert np.allclose(getattr(kept, col), getattr(fresh, col), rtol=1e-12,
                           equal_nan=True), col
    assert np.array_equal(kept.flag, fresh.flag)
