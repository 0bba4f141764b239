"""Vectorised fits: models against mpmath / finite differences, LM against truth."""

from __future__ import annotations

import mpmath as mp
import numpy as np
import pytest

from granmri_core.processing.prepare import fit_line, merge_p, phase_slope_estimate, wrap
from granmri_core.signal import fitting, models

P64 = np.linspace(-318.0, 318.0, 64)
R = 0.25e-3


@pytest.mark.parametrize("c", [-40.0, -3.0, -0.6, -0.4, -1e-4, 0.0, 1e-9, 0.3, 0.49, 0.51,
                               2.0, 30.0, 1e3, 1e6, 1e8])
def test_rotation_factor_matches_mpmath(c):
    f, df = fitting.rotation_factor(np.array([c]), derivative=True)
    with mp.workdps(40):
        ref = float(mp.hyp1f1(1, mp.mpf(5) / 2, -mp.mpf(c)))
        dref = float(-mp.mpf(2) / 5 * mp.hyp1f1(2, mp.mpf(7) / 2, -mp.mpf(c)))
    assert f[0] == pytest.approx(ref, rel=1e-13)
    assert df[0] == pytest.approx(dref, rel=1e-10 if c < 1e6 else 1e-7)


def test_rotation_factor_equals_models_for_positive_c():
    c = np.logspace(-6, 8, 300)
    radius = 1.0
    p = np.sqrt(2 * c)
    assert np.allclose(fitting.rotation_factor(c), models.rotation_attenuation(p, radius, 1.0),
                       rtol=1e-13, atol=0)


@pytest.mark.parametrize("model,total", [("parabola", False), ("gaussian", False),
                                         ("rotation", False), ("rotation", True)])
def test_jacobian_matches_finite_differences(model, total):
    theta = np.array([[1.3, 2.1e-5, 800.0], [0.7, 4e-6, 20.0]])
    f, jac = fitting.model_curve(model, P64, *theta.T, R, jacobian=True, total=total)
    steps = (1e-6, 1e-11, 1e-3)
    for k in range(3 if model == "rotation" else 2):
        up, dn = theta.copy(), theta.copy()
        up[:, k] += steps[k]
        dn[:, k] -= steps[k]
        num = (fitting.model_curve(model, P64, *up.T, R, total=total)
               - fitting.model_curve(model, P64, *dn.T, R, total=total)) / (2 * steps[k])
        assert np.allclose(jac[k], num, rtol=1e-5, atol=1e-9 * np.max(np.abs(num)))


def test_rotation_curve_matches_models_signal():
    f = fitting.model_curve("rotation", P64, 1.0, 2e-5, 1500.0, R)
    assert np.allclose(f[0] if f.ndim > 1 else f, models.signal(P64, 0.0, 2e-5, R, 1500.0).real,
                       rtol=1e-12)


@pytest.mark.parametrize("model,free,truth", [
    ("gaussian", (True, True, False), (1.0, 3e-5, 0.0)),
    ("parabola", (True, True, False), (0.9, 1e-5, 0.0)),
    ("rotation", (True, False, True), (1.1, 0.0, 1200.0)),
    ("rotation", (True, True, True), (1.0, 2e-5, 1500.0)),
])
def test_noise_free_fits_recover_truth(model, free, truth):
    a, v, w = truth
    if model == "parabola":
        y = a * (1 - 0.5 * P64**2 * v)
    else:
        y = a * models.signal(P64, 0.0, v, R, w).real
    y = np.tile(y, (3, 1))
    res = fitting.fit_curves(model, P64, y, np.full(y.shape, 1e10), radius=R, free=free)
    assert res.ok.all()
    assert np.allclose(res.params[:, 0], a, rtol=1e-8)
    assert np.allclose(res.params[:, 1], v, rtol=1e-7, atol=1e-15)
    assert np.allclose(res.params[:, 2], w, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("model,free,truth,total", [
    ("gaussian", (True, True, False), (1.0, 2e-5, 0.0), False),
    ("rotation", (True, False, True), (1.0, 0.0, 1000.0), False),
    ("rotation", (True, True, True), (1.0, 2e-5, 1000.0), True),
])
def test_fit_errors_are_calibrated(model, free, truth, total):
    """z-scores over 400 noise realisations: mean 0 and std 1 within 4 sigma of sampling."""
    rng = np.random.default_rng(11)
    a, v, w = truth
    n, sigma = 400, 0.01
    y = models.signal(P64, 0.0, v, R, w).real + rng.normal(0, sigma, (n, 64))
    res = fitting.fit_curves(model, P64, y, np.full(y.shape, sigma**-2), radius=R, free=free,
                             total=total)
    assert res.ok.all()
    target = np.array([a, v + (0.4 * R**2 * w if total else 0.0), w])
    z = (res.params - target) / np.where(res.errors > 0, res.errors, 1.0)
    for k in np.flatnonzero(free):
        assert abs(z[:, k].mean()) < 4 / np.sqrt(n)
        assert abs(z[:, k].std() - 1) < 4 / np.sqrt(2 * n)
    chi2_red = res.chi2 / res.dof
    assert abs(chi2_red.mean() - 1) < 0.03


def test_zero_weights_equal_fitting_the_subset():
    rng = np.random.default_rng(2)
    y = models.signal(P64, 0, 3e-5).real + rng.normal(0, 0.01, (5, 64))
    w = np.full(y.shape, 1e4)
    keep = np.abs(P64) <= 150
    wz = np.where(keep, w, 0.0)
    full = fitting.fit_curves("gaussian", P64, y, wz)
    sub = fitting.fit_curves("gaussian", P64[keep], y[:, keep], w[:, keep])
    assert np.allclose(full.params, sub.params, rtol=1e-9)
    assert np.allclose(full.cov, sub.cov, rtol=1e-7)
    assert (full.n_points == keep.sum()).all()


def test_prior_interpolates_between_fixed_and_free():
    rng = np.random.default_rng(3)
    y = models.signal(P64, 0, 2e-5, R, 800.0).real + rng.normal(0, 0.01, (4, 64))
    w = np.full(y.shape, 1e4)
    fixed = np.array([1.0, 2e-5, 0.0])
    r_fix = fitting.fit_curves("rotation", P64, y, w, radius=R, free=(True, False, True),
                               fixed=fixed)
    tight = fitting.fit_curves("rotation", P64, y, w, radius=R, free=(True, True, True),
                               prior_mean=fixed, prior_sd=np.array([np.inf, 1e-12, np.inf]))
    loose = fitting.fit_curves("rotation", P64, y, w, radius=R, free=(True, True, True),
                               prior_mean=fixed, prior_sd=np.array([np.inf, 1.0, np.inf]))
    free = fitting.fit_curves("rotation", P64, y, w, radius=R, free=(True, True, True),
                              total=False)
    assert np.allclose(tight.params[:, 2], r_fix.params[:, 2], rtol=1e-6)
    assert np.allclose(loose.params[:, 2], free.params[:, 2], rtol=1e-5)
    # one pseudo-observation: one more degree of freedom than the free fit
    assert (tight.dof == free.dof + 1).all()


def test_unresolved_parameter_is_reported_not_fatal():
    """Joint fit at W = 0: W is only resolved at second order; T stays determined."""
    y = np.tile(models.signal(P64, 0, 2e-5).real, (2, 1))
    res = fitting.fit_curves("rotation", P64, y, np.full(y.shape, 1e24), radius=R,
                             free=(True, True, True), total=True, max_iter=80)
    assert np.isfinite(res.cov[:, 1, 1]).all()
    assert np.allclose(res.params[:, 1], 2e-5, rtol=1e-6)


def test_inverse_small_matches_numpy():
    rng = np.random.default_rng(4)
    for k in (1, 2, 3):
        a = rng.normal(size=(50, k, k))
        m = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(k)
        inv, det = fitting._inverse_small(m)
        assert np.allclose(inv, np.linalg.inv(m), rtol=1e-9, atol=1e-12)
        assert np.allclose(det, np.linalg.det(m), rtol=1e-9)


def test_window_grid_keeps_small_windows_and_the_widest():
    absp = np.abs(P64)
    grid = fitting.window_grid(absp, 5, 16)
    levels = np.unique(absp)
    assert len(grid) <= 16 and grid[-1] == absp.max()
    assert np.count_nonzero(absp <= grid[0]) >= 5
    assert np.array_equal(grid[:3], levels[levels >= grid[0]][:3])
    assert np.all(np.diff(grid) > 0)
    assert fitting.window_grid(absp, 100, 16).size == 0


def test_plateau_index_stops_at_drift():
    n_w = 10
    err = np.linspace(1.0, 0.1, n_w)[None].repeat(3, 0)
    vals = np.zeros((3, n_w))
    vals[1, 6:] = np.array([5.0, 6.0, 7.0, 8.0])      # drift from window 6 on
    vals[2, 4] = np.nan                               # broken fit at window 4
    idx, cons = fitting.plateau_index(vals, err, n_sigma=3.0, rel_tol=0.0)
    assert idx.tolist() == [n_w - 1, 5, 3]
    assert cons[0].all()
    # noise-free: only rel_tol protects
    nf = np.array([[1.0, 1.001, 1.004, 1.02, 1.05]])
    idx, _ = fitting.plateau_index(nf, np.zeros_like(nf), rel_tol=0.01)
    assert idx[0] == 2


def test_fit_line_matches_polyfit():
    rng = np.random.default_rng(5)
    x = np.sort(rng.uniform(-300, 300, 40))
    y = 0.3 + 0.02 * x + rng.normal(0, 0.1, (2, 40))
    w = rng.uniform(0.5, 2.0, (2, 40))
    b0, b1, vb0, vb1, _, _, n = fit_line(x, y, w)
    for i in range(2):
        coef, cov = np.polyfit(x, y[i], 1, w=np.sqrt(w[i]), cov="unscaled")
        assert b1[i] == pytest.approx(coef[0], rel=1e-10)
        assert b0[i] == pytest.approx(coef[1], rel=1e-10)
        assert vb1[i] == pytest.approx(cov[0, 0], rel=1e-8)
    assert (n == 40).all()


def test_phase_slope_unwraps_13_rad():
    v = np.array([0.041, -0.041, 0.0, 0.02])
    s = np.exp(1j * (0.9 + np.outer(v, P64))) * models.translation_attenuation(P64, 2e-5)
    phi0, slope = phase_slope_estimate(P64, s)
    assert np.max(np.abs(v) * P64.max()) > 13
    assert np.allclose(slope, v, rtol=1e-12, atol=1e-15)
    assert np.allclose(wrap(phi0 - 0.9), 0, atol=1e-12)


def test_merge_p_sorts_and_averages_duplicates():
    p = np.array([30.0, -10.0, 10.0, 0.0, 30.0, -0.0, 10.0 + 1e-12])
    s = np.array([[1, 2, 3, 4, 5, 6, 7]], dtype=complex)
    pu, mult, merged = merge_p(p, s)
    assert np.allclose(pu, [-10.0, 0.0, 10.0, 30.0], rtol=1e-12, atol=0)
    assert pu[1] == 0.0
    assert mult.tolist() == [1, 2, 2, 2]
    assert np.allclose(merged[0], [2, 5, 5, 3])


def test_rotation_factor_dense_grid_matches_mpmath():
    """F and dF/dc within 1e-10 relative of mpmath over the whole range the fits reach."""
    c = np.r_[-np.logspace(np.log10(50), -6, 40), 0.0, np.logspace(-8, 8, 120),
              np.linspace(-4.05, 4.05, 163)]
    f, df = fitting.rotation_factor(c, derivative=True)
    with mp.workdps(40):
        ref = np.array([float(mp.hyp1f1(1, mp.mpf(5) / 2, -mp.mpf(x))) for x in c])
        dref = np.array([float(-mp.mpf(2) / 5 * mp.hyp1f1(2, mp.mpf(7) / 2, -mp.mpf(x)))
                         for x in c])
    assert np.max(np.abs(f / ref - 1)) < 1e-10
    assert np.max(np.abs(df / dref - 1)) < 1e-10


@pytest.mark.parametrize("model,total", [("gaussian", False), ("rotation", False),
                                         ("rotation", True)])
def test_fused_normal_equations_equal_the_jacobian_products(model, total):
    """_normal_sums gives J^T W J, J^T W r and the cost of model_curve's Jacobian."""
    rng = np.random.default_rng(5)
    n = 7
    th = np.c_[rng.uniform(0.8, 1.2, n), rng.uniform(1e-6, 3e-5, n), rng.uniform(0, 2000, n)]
    rad = np.full(n, R)
    y = rng.normal(0.5, 0.3, (n, 64))
    w = rng.uniform(0, 1e4, (n, 64))
    p2 = P64**2
    pmat = np.stack([np.ones_like(p2), p2, p2 * p2], axis=1)
    cost, m, g = fitting._normal_sums(model, p2, pmat, y, w, th, rad, total, True)
    f, jac = fitting.model_curve(model, P64, *th.T, rad, jacobian=True, total=total)
    k = 3 if model == "rotation" else 2
    r = y - f
    assert np.allclose(cost, np.sum(w * r * r, axis=1), rtol=1e-12, atol=0)
    for i in range(k):
        assert np.allclose(g[:, i], np.sum(w * jac[i] * r, axis=1), rtol=1e-10,
                           atol=1e-12 * np.max(np.abs(g[:, i])))
        for j in range(k):
            ref = np.sum(w * jac[i] * jac[j], axis=1)
            assert np.allclose(m[:, i, j], ref, rtol=1e-11, atol=1e-13 * np.max(np.abs(ref)))


def test_window_ordering_and_column_blocks_do_not_change_fits():
    """Nested windows in a scrambled order, fitted together in small blocks, give each
    curve's own full-grid fit (curves are independent; dropped columns only held zeros)."""
    rng = np.random.default_rng(8)
    n_vox, grid = 6, np.array([80.0, 150.0, 230.0, 318.0])
    y0 = models.signal(P64, 0, 1e-5, R, np.linspace(300, 1500, n_vox)[:, None]).real
    y0 = y0 + rng.normal(0, 0.01, y0.shape)
    masks = np.abs(P64)[None, :] <= grid[:, None]
    y = np.repeat(y0, len(grid), axis=0)
    w = (np.full((n_vox, 1, 64), 1e4) * masks[None]).reshape(-1, 64)
    perm = rng.permutation(len(y))
    kw = dict(radius=R, free=(True, True, True), total=True, max_iter=80)
    batch = fitting.fit_curves("rotation", P64, y[perm], w[perm], chunk=5, **kw)
    for i, j in enumerate(perm):
        one = fitting.fit_curves("rotation", P64, y[j:j + 1], w[j:j + 1], **kw)
        err = one.errors[0]
        assert np.all(np.abs(batch.params[i] - one.params[0]) <= 1e-9 * err)
        # the errors to rounding; W's (at 80 s/m barely determined: err/W up to ~1e3) comes
        # from an inverse whose condition number amplifies the summation order's rounding
        assert np.allclose(batch.errors[i, :2], err[:2], rtol=1e-9)
        assert np.allclose(batch.errors[i, 2], err[2], rtol=1e-7)
        assert batch.n_points[i] == one.n_points[0] and batch.ok[i] == one.ok[0]


@pytest.mark.parametrize("model,free,total", [("gaussian", (True, True, False), False),
                                              ("parabola", (True, True, False), False),
                                              ("rotation", (True, False, True), False),
                                              ("rotation", (True, True, True), True)])
def test_plus_and_minus_p_merged_fit_the_unmerged_points(model, free, total):
    """The points at +p and -p are merged into one (weights summed, data weighted-averaged;
    every model is even in p): the fit equals that of the same points kept apart (the -p
    side moved by 1e-8 of itself, so no two |p| coincide), with different data and weights
    on the two sides, to 1e-4 standard errors; chi^2 includes the spread between the sides.
    A NaN on either side still fails its curve."""
    rng = np.random.default_rng(31)
    n = 40
    y = models.signal(P64, 0, rng.uniform(5e-6, 3e-5, (n, 1)), R,
                      rng.uniform(200, 1500, (n, 1))).real + rng.normal(0, 0.01, (n, 64))
    w = rng.uniform(0.5e4, 2e4, (n, 64)) * (np.abs(P64) <= 250.0)
    apart = np.where(P64 < 0, P64 * (1 + 1e-8), P64)
    kw = dict(radius=R, free=free, fixed=(1, 0, 0), total=total, tol=1e-6, max_iter=200)
    merged = fitting.fit_curves(model, P64, y, w, **kw)
    alone = fitting.fit_curves(model, apart, y, w, **kw)
    assert merged.ok.all() and alone.ok.all()
    # (a joint fit whose W is not determined ends where the creep along its flat valley
    # stops, which depends on rounding: those curves are left out)
    det = alone.errors[:, 2] < np.abs(alone.params[:, 2]) if total else np.ones(n, bool)
    assert det.sum() >= 30
    for k in np.flatnonzero(free):
        assert np.all(np.abs(merged.params[det, k] - alone.params[det, k])
                      <= 1e-4 * alone.errors[det, k])
    assert np.allclose(merged.errors[det][:, free], alone.errors[det][:, free], rtol=1e-4)
    assert np.allclose(merged.chi2[det], alone.chi2[det], rtol=1e-6)
    assert np.array_equal(merged.dof, alone.dof)
    assert np.array_equal(merged.n_points, alone.n_points)
    y_nan = y.copy()
    y_nan[3, 2] = np.nan
    assert not fitting.fit_curves(model, P64, y_nan, w, **kw).ok[3]


def test_joint_fit_never_ends_above_the_gaussian_fit_it_contains():
    """The joint model at W = 0 is the Gaussian model with V = T: its least-squares minimum
    cannot have a larger chi^2. Before the nested check the iteration stopped above it in 44 %
    of the dashboard benchmark's window fits (by up to 66 in chi^2), creeping along W's flat
    valley. Checked here on rotation-free and rotating curves, against an independent
    optimiser (scipy least_squares, W >= 0, three starts) as well."""
    from scipy.optimize import least_squares

    rng = np.random.default_rng(41)
    n = 60
    w_true = np.r_[np.zeros(n // 2), rng.uniform(200, 1500, n - n // 2)][:, None]
    y = models.signal(P64, 0, rng.uniform(5e-6, 3e-5, (n, 1)), R, w_true).real
    y = y + rng.normal(0, 0.01, y.shape)
    w = np.full(y.shape, 1e4) * (np.abs(P64) <= rng.uniform(120, 318, (n, 1)))
    joint = fitting.fit_curves("rotation", P64, y, w, radius=R, free=(True, True, True),
                               total=True, max_iter=80)
    gauss = fitting.fit_curves("gaussian", P64, y, w)
    assert np.all(joint.chi2 <= gauss.chi2 + 1e-6)
    assert joint.ok.all()
    for i in range(0, n, 6):
        m = w[i] > 0

        def res(t, i=i, m=m):
            f = fitting.model_curve("rotation", P64[m], t[0], t[1] * 1e-5, t[2], R, total=True)
            return np.sqrt(w[i, m]) * (y[i, m] - f)

        best = np.inf
        for w0 in (1.0, 300.0, 1500.0):
            # W >= 0: the model is nearly even in W (it enters at second order), and the
            # continuation to W < 0 has a mirror minimum, unphysical
            sol = least_squares(res, [gauss.params[i, 0], gauss.params[i, 1] * 1e5, w0],
                                bounds=([-np.inf, -np.inf, 0.0], np.inf),
                                xtol=1e-14, ftol=1e-14, gtol=1e-14)
            best = min(best, 2 * sol.cost)
        assert joint.chi2[i] <= best + 1e-4


def test_joint_fit_at_the_w_boundary_reports_the_limit_covariance():
    """Where the joint minimum is the Gaussian one (W = 0), (a, T) get the covariance of the
    limit W -> 0+: the same as a joint fit held at a small W > 0 reports (its value does not
    depend on how small), not the smaller one with W held at 0. (4 of these 3000 rotation-free
    curves end at W = 0; the others at small W > 0.)"""
    rng = np.random.default_rng(43)
    n = 3000
    y = models.signal(P64, 0, 2e-5).real + rng.normal(0, 0.01, (n, 64))
    w = np.full(y.shape, 1e4)
    joint = fitting.fit_curves("rotation", P64, y, w, radius=R, free=(True, True, True),
                               total=True, max_iter=80)
    at_zero = np.flatnonzero(joint.params[:, 2] == 0.0)
    assert len(at_zero) >= 3
    assert not joint.resolved[at_zero].any()
    gauss = fitting.fit_curves("gaussian", P64, y, w)
    for w_small in (1e-2, 1.0):
        th = np.c_[joint.params[at_zero, :2], np.full(len(at_zero), w_small)]
        _, jac = fitting.model_curve("rotation", P64, *th.T, R, jacobian=True, total=True)
        jm = np.stack(jac, axis=-1)                                   # (n, n_p, 3)
        info = np.einsum("bpi,bp,bpj->bij", jm, w[at_zero], jm)
        limit = np.linalg.inv(info)[:, :2, :2]
        assert np.allclose(joint.cov[at_zero][:, :2, :2], limit, rtol=1e-3)
    # wider than the error with W held at 0 (the Gaussian fit's)
    assert np.all(joint.errors[at_zero, 1] > 1.5 * gauss.errors[at_zero, 1])
