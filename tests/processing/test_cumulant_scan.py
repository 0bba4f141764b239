"""The cumulant estimator (the default model) where the paper's models are not exact.

Truth is independent of the code under test: the exact ensemble signal of heterogeneous
agitation (Gauss-Hermite over the temperature, itself checked against adaptive quadrature in
tests/signal/test_cumulants.py), and low-p polynomial fits of ln S written out here for the
bundled noise-free DEM signals.
"""

import numpy as np
import pytest
from conftest import EXAMPLES

from granmri_core import PFGSignal, process, read_signal
from granmri_core.signal.models import heterogeneous_signal, signal

P = np.linspace(-318.0, 318.0, 64)
SCENES = ("d060_U41_mu05", "d044_U17_mu01")


def noisy(clean, snr, n, rng, radius=0.3e-3):
    gen = np.random.default_rng(rng)
    s = 1000.0 * np.broadcast_to(clean, (n, len(P)))
    s = s + 1000.0 / snr * (gen.standard_normal(s.shape) + 1j * gen.standard_normal(s.shape))
    return PFGSignal(signal=s * np.exp(0.3j), p=P, position=np.arange(n) * 1e-4,
                     attrs={"particle_radius_m": radius})


def low_p_cumulants(sig, p_max=60.0):
    """k1 and k2 of each voxel from ln(S/S0) at |p| <= p_max (exact S0 of a simulation).

    Real part: -k2 p^2/2 + k4 p^4/24 - k6 p^6/720; phase: k1 p - k3 p^3/6 + k5 p^5/120.
    """
    keep = np.abs(sig.p) <= p_max
    p = sig.p[keep]
    ln = np.log(sig.signal[:, keep] / sig.s0[:, None])
    phase = np.unwrap(np.angle(sig.signal[:, keep][:, np.argsort(p)]), axis=1)
    p_sorted = np.sort(p)
    mid = np.argmin(np.abs(p_sorted))
    phase = phase - 2 * np.pi * np.round(phase[:, [mid]] / (2 * np.pi))
    even = np.stack([-p**2 / 2, p**4 / 24, -(p**6) / 720], axis=1)
    odd = np.stack([p_sorted, -(p_sorted**3) / 6, p_sorted**5 / 120], axis=1)
    k2 = np.linalg.lstsq(even, ln.real.T, rcond=None)[0][0]
    k1 = np.linalg.lstsq(odd, phase.T, rcond=None)[0][0]
    return k1, k2


# --------------------------------------------------------------------------- heterogeneous
@pytest.mark.parametrize("log_sd,omega_var,max_bias",
                         [(0.5, 1000.0, 0.02), (1.0, 0.0, 0.025), (1.0, 1000.0, 0.04),
                          (1.2, 1000.0, 0.06)])
def test_cumulant_is_far_less_biased_than_gaussian_on_heterogeneous_agitation(log_sd, omega_var,
                                                                               max_bias):
    """Measured (SNR 300, 200 realisations): cumulant bias +0.2 / -1.3 / -2.8 / -4.5 %, mean z
    0.0 ... -0.7, z-sd 1.14 ... 1.19; Gaussian -7 ... -17 % at |mean z| ~ 10 (before the
    neighbourhood truncation error and the geometric tail: -2 ... -6 %, z-sd 1.4 ... 2.0)."""
    u2, radius = 40e-6, 0.3e-3
    truth = u2 + 0.4 * radius**2 * omega_var
    sig = noisy(heterogeneous_signal(P, 0.03, u2, radius, omega_var, log_sd), 300, 200, rng=1)
    cum = process(sig)
    gau = process(sig, model="gaussian")
    bias_c = np.median(cum.variance / truth - 1)
    bias_g = np.median(gau.variance / truth - 1)
    z = (cum.variance - truth) / cum.variance_err
    assert abs(bias_c) < 0.35 * abs(bias_g)
    assert abs(bias_c) < max_bias
    assert abs(np.mean(z)) < 1.0 and np.std(z) < 1.35
    zg = (gau.variance - truth) / gau.variance_err
    assert abs(np.mean(zg)) > 3 * abs(np.mean(z))          # the old default's error bars lie
    # the excess kurtosis is reported and positive (heterogeneity)
    assert np.median(cum.kurtosis) > 0.3
    assert np.all(cum.cumulant_order[np.isfinite(cum.variance)] >= 1)


def test_kurtosis_of_heterogeneous_translation_comes_back():
    """Translation only, log-sd 0.5: excess kurtosis 3 (e^0.25 - 1) = 0.852 at SNR 1000.

    Measured 0.69 +- 0.20 (median), z mean -0.77, sd 1.44: the shift to the order-4 fit, averaged
    over the neighbourhood, is within its noise here and counts as truncation error (before:
    0.67 with error bars ~5x too small, z ~ -1.8, sd 2.7); a Gaussian ensemble gives 0 within its
    error bars."""
    sig = noisy(heterogeneous_signal(P, 0.0, 40e-6, 0.0, 0.0, 0.5), 1000, 100, rng=2)
    prof = process(sig)
    truth = 3 * (np.exp(0.25) - 1)
    assert np.median(prof.kurtosis) == pytest.approx(truth, rel=0.25)
    z = (prof.kurtosis - truth) / prof.kurtosis_err
    assert abs(np.mean(z)) < 1.0 and 0.7 < np.std(z) < 1.6
    assert np.median(prof.kurtosis / prof.kurtosis_err) > 3
    gauss = process(noisy(signal(P, 0.0, 40e-6), 1000, 100, rng=2))
    z0 = gauss.kurtosis / gauss.kurtosis_err
    assert abs(np.median(z0)) < 0.5 and np.std(z0) < 1.3


def test_gaussian_voxels_are_fitted_as_gaussians_with_little_precision_lost():
    """Homogeneous Gaussian data: the rule picks order 1 in most voxels; error bars within
    20 % of the Gaussian model's (measured +11 % at SNR 300; +29 ... +33 % with each voxel's
    own shift, truncation_pool=0) and a robust scatter within 30 % (measured +17 %)."""
    sig = noisy(signal(P, 0.02, 40e-6), 300, 200, rng=3)
    cum = process(sig)
    gau = process(sig, model="gaussian")
    assert np.mean(cum.cumulant_order == 1) > 0.9
    assert np.median(cum.variance_err) < 1.2 * np.median(gau.variance_err)

    def mad(a):
        return np.median(np.abs(a - np.median(a)))

    assert mad(cum.variance) < 1.3 * mad(gau.variance)
    z = (cum.variance - 40e-6) / cum.variance_err
    assert abs(z.mean()) < 0.25 and 0.8 < z.std() < 1.3


def test_anisotropic_rotation_gives_the_mean_omega_variance():
    """k2 of a rotation-only signal is (2/5) R^2 (<w_y^2> + <w_z^2>)/2 whatever the anisotropy
    (the isotropic Rot fit was 2-5 % low on 200 / 1800 rad^2/s^2)."""
    radius = 0.3e-3
    clean = signal(P, 0.0, 0.0, radius, 200.0, 1800.0)
    prof = process(noisy(clean, 1000, 50, rng=4, radius=radius))
    omega = prof.variance / (0.4 * radius**2)
    z = (omega - 1000.0) / (prof.variance_err / (0.4 * radius**2))
    assert np.median(omega) == pytest.approx(1000.0, rel=0.02)
    assert abs(np.mean(z)) < 1.5


def test_joint_fit_on_heterogeneous_data_is_never_ok():
    radius = 0.3e-3
    sig = noisy(heterogeneous_signal(P, 0.0, 20e-6, radius, 1500.0, 0.8), 300, 100, rng=5,
                radius=radius)
    prof = process(sig, model="rotation", joint=True)
    assert not np.any(prof.flag == "ok")
    assert np.all(prof.flagged("unseparated") | ~np.isfinite(prof.variance))
    trusted = process(sig, model="rotation", joint=True, homogeneous_translation=True)
    ok = trusted.flag == "ok"
    assert np.all(trusted.translational_variance[ok] >= 0)
    assert np.all(trusted.omega_variance[ok] >= 0)


# --------------------------------------------------------------------------- bundled scenes
@pytest.mark.parametrize("scene", SCENES)
@pytest.mark.parametrize("case", ["translation", "rotation", "both"])
def test_bundled_noise_free_cases_match_the_low_p_cumulants(scene, case):
    """Issue evidence: variance within 2 % (noise-free: no standard error to speak of) of the
    low-p k2, velocity within 0.3 mm/s of the first cumulant, in >= 90 % of populated voxels;
    the recorded noise (none) is used, not an estimate that counts mixture phase as noise."""
    sig = read_signal(EXAMPLES / scene / f"simulated_{case}.h5")
    prof = process(sig)
    k1, k2 = low_p_cumulants(sig)
    populated = sig.s0 > 0.3 * np.max(sig.s0)
    assert populated.sum() > 20
    rel = np.abs(prof.variance / k2 - 1)[populated]
    assert np.mean(rel < 0.02) >= 0.9
    dv = np.abs(prof.velocity - k1)[populated]
    assert np.mean(dv < 3e-4) >= 0.9
    assert np.all(prof.noise_sigma <= 1e-6 * np.max(sig.s0))
    assert "recorded" in prof.settings["noise_method"]


def test_bundled_decomposition_routes_agree_with_the_rotation_only_signal():
    """d060: both k2-difference routes give <omega^2> within 10 % of the rotation-only signal's
    k2 / (0.4 R^2) in >= 80 % of the populated shear-band voxels (main: 35-40 % low)."""
    folder = EXAMPLES / "d060_U41_mu05"
    both = read_signal(folder / "simulated_both.h5")
    radius = float(both.attrs["particle_radius_m"])
    rot = process(folder / "simulated_rotation.h5")
    ratio = process(both, translational=folder / "simulated_translation.h5")
    band = (both.position > 1.0e-3) & (both.position < 3.5e-3) & (both.s0 > 0.3 * both.s0.max())
    ref = rot.variance / (0.4 * radius**2)
    rel = np.abs(ratio.omega_variance / ref - 1)[band]
    assert np.mean(rel < 0.10) >= 0.8
    assert "cross term" in ratio.settings["decomposition"]


def test_dem_route_uses_the_spin_resolved_translational_kappa2_and_its_cross_term(tmp_path):
    """A DEM CSV with spin-resolved columns: k2_translational and the DEM's own cross term are
    what the decomposition subtracts (the free-grain variance is ignored), and it says so."""
    import pandas as pd

    radius, w = 0.3e-3, 1200.0
    u2, cross = 30e-6, -4e-6
    pos = np.arange(20) * 1e-4
    total = signal(P, 0.02, u2 + cross, radius, w)          # k2 = u2 + cross + 0.4 R^2 w
    sig = PFGSignal(signal=1000 * np.broadcast_to(total, (20, P.size)), p=P, position=pos,
                    attrs={"particle_radius_m": radius, "noise_sigma": 0.0})
    csv = tmp_path / "dem.csv"
    pd.DataFrame({"position_mm": pos * 1e3, "variance_mm2_per_s2": 99.0,
                  "variance_err_mm2_per_s2": 1.0,
                  "kappa2_translational_mm2_per_s2": u2 * 1e6,
                  "kappa2_translational_err_mm2_per_s2": 0.1,
                  "kappa2_cross_mm2_per_s2": cross * 1e6,
                  "kappa2_cross_err_mm2_per_s2": 0.05, "flag": "ok"}).to_csv(csv, index=False)
    prof = process(sig, translational=csv)
    assert np.allclose(prof.omega_variance, w, rtol=2e-3)
    assert np.allclose(prof.translational_variance, u2, rtol=1e-9)
    assert "DEM's own" in prof.settings["decomposition"]
    assert "spin-resolved" in prof.settings["decomposition"]


def test_simulated_signals_carry_their_ensemble_error():
    """Noise-free simulated signal of a finite idealised ensemble (8 samples x 2500 spheres,
    1 mm voxels): without samples the fit error is ~0 and z-scores against the nominal k2
    are huge; with the jackknife over samples they are of order one (bound: |z| < 4 in >= 90 %
    of voxels, rms z < 2.5)."""
    from granmri_core import idealised_scene, simulate

    u2, w2, radius = 20e-6, 1000.0, 0.3e-3
    traj = idealised_scene(n_particles=2500, variance=u2, omega_var=w2, radius=radius,
                           box_size=8e-3, n_samples=8, rng=11)
    sig = simulate(traj, case="both", voxel_size=1e-3, store_samples=True, progress=False)
    truth = u2 + 0.4 * radius**2 * w2
    inner = slice(1, -1)                      # the box faces cut the outer voxels' spheres
    with_jack = process(sig)
    plain = process(sig, ensemble_errors=False)
    z = ((with_jack.variance - truth) / with_jack.variance_err)[inner]
    z_plain = ((plain.variance - truth) / plain.variance_err)[inner]
    assert np.mean(np.abs(z) < 4) >= 0.9 and np.sqrt(np.mean(z**2)) < 2.5
    assert np.median(np.abs(z_plain)) > 10
    assert "jackknife" in with_jack.settings["ensemble_errors"]
    zv = (with_jack.velocity / with_jack.velocity_err)[inner]
    assert np.sqrt(np.mean(zv**2)) < 2.5


# --------------------------------------------------------------------------- spin-resolved DEM
def _spin_resolved_scenes():
    """Bundled scenes whose DEM average has the spin-resolved columns (full-run averages)."""
    out = []
    for folder in sorted(p for p in EXAMPLES.iterdir() if (p / "dem_profile.csv").is_file()):
        with open(folder / "dem_profile.csv") as fh:
            if "kappa2_mm2_per_s2" in fh.readline().split(","):
                out.append(folder)
    return out


SPIN_SCENES = _spin_resolved_scenes()


@pytest.mark.parametrize("scene", SPIN_SCENES, ids=lambda p: p.name)
@pytest.mark.parametrize("case,column", [("translation", "kappa2_translational"),
                                         ("rotation", "kappa2_rotational"),
                                         ("both", "kappa2")])
def test_simulated_kappa2_equals_the_spin_resolved_dem_kappa2(scene, case, column):
    """Issue evidence (an exact identity at small rotation angles, so a failure is a bug): the
    k2 of each simulated case equals the spin-resolved DEM k2 of the same part (computed from
    the trajectories without simulating a signal) within 2 combined standard errors or 3 % in
    >= 90 % of well-populated voxels (DEM flag ok, n_eff >= 1000). Measured: 100 % of 52,
    median differences +0.2 / +0.7 / +0.4 %."""
    from granmri_core.dem.average import read_dem_profile

    dem = read_dem_profile(scene / "dem_profile.csv")
    prof = process(scene / f"simulated_{case}.h5")
    good = (np.asarray(dem.flag) == "ok") & (dem.n_eff >= 1000)
    assert good.sum() >= 40
    ref, ref_e = getattr(dem, column), getattr(dem, column + "_err")
    comb = np.sqrt(prof.variance_err**2 + ref_e**2)
    agree = (np.abs(prof.variance - ref) <= 2 * comb) | (np.abs(prof.variance / ref - 1) <= 0.03)
    assert np.mean(agree[good]) >= 0.9


@pytest.mark.parametrize("scene", SPIN_SCENES, ids=lambda p: p.name)
@pytest.mark.parametrize("route", ["simulated_translation.h5", "dem_profile.csv"])
def test_every_route_gives_the_dem_omega_variance(scene, route):
    """Issue evidence: the ratio route (translational signal) and the DEM route (spin-resolved
    kappa2_translational and the DEM's cross term) give <omega^2> within 2 combined standard
    errors or 10 % of the DEM's kappa2_rotational / (0.4 R^2) in >= 90 % of well-populated
    voxels. Measured: 94 % (ratio, median -2.3 %) and 100 % (DEM, +1.2 %)."""
    from granmri_core.dem.average import read_dem_profile

    dem = read_dem_profile(scene / "dem_profile.csv")
    both = read_signal(scene / "simulated_both.h5")
    scale = 0.4 * float(both.attrs["particle_radius_m"]) ** 2
    prof = process(both, translational=scene / route)
    good = (np.asarray(dem.flag) == "ok") & (dem.n_eff >= 1000)
    ref, ref_e = dem.kappa2_rotational / scale, dem.kappa2_rotational_err / scale
    comb = np.sqrt(prof.omega_variance_err**2 + ref_e**2)
    agree = (np.abs(prof.omega_variance - ref) <= 2 * comb) \
        | (np.abs(prof.omega_variance / ref - 1) <= 0.10)
    assert np.mean(agree[good]) >= 0.9
    assert "second cumulants" in prof.settings["decomposition"]


def test_velocity_errors_cover_a_skewed_mixture_at_experiment_snr():
    """The bundled d060 case 3 with noise at the experiment's S0/sigma = 150 (8 realisations):
    the velocity is the first cumulant within its error (z sd measured 1.20; 2.31 when a line
    the cubic does not move significantly was taken at its own precision, audit item 3)."""
    sig = read_signal(EXAMPLES / "d060_U41_mu05" / "simulated_both.h5")
    k1, _ = low_p_cumulants(sig)
    band = sig.s0 > 0.3 * sig.s0.max()
    sigma = sig.s0.max() / 150
    gen = np.random.default_rng(5)
    z = []
    for _ in range(8):
        noise = gen.standard_normal(sig.signal.shape) + 1j * gen.standard_normal(sig.signal.shape)
        prof = process(PFGSignal(signal=sig.signal + sigma * noise, p=sig.p,
                                 position=sig.position, s0=sig.s0,
                                 attrs={**sig.attrs, "noise_sigma": sigma}),
                       ensemble_errors=False)
        z.append(((prof.velocity - k1) / prof.velocity_err)[band])
    z = np.concatenate(z)
    assert abs(np.mean(z)) < 0.3 and 0.8 < np.std(z) < 1.45


# the heterogeneous grid: (<u^2> m^2/s^2, <omega^2> rad^2/s^2, R m)
GRID = ((5e-6, 200.0, 0.22e-3), (5e-6, 2500.0, 0.30e-3), (20e-6, 1000.0, 0.30e-3),
        (20e-6, 2500.0, 0.22e-3), (100e-6, 200.0, 0.30e-3), (100e-6, 2500.0, 0.22e-3))


@pytest.mark.parametrize("log_sd", [0.5, 1.0, 1.2])
def test_omega_routes_on_the_heterogeneous_grid(log_sd):
    """<omega^2> by the ratio route (translation-only signal) and the DEM route (known <u^2>)
    on the issue's grid (6 scenes x S0/sigma 100, 300, 1000 x 40 realisations, exact ensemble
    signals): median |relative error| <= 10 % and z-score sd <= 1.5 for both; the kappa2 of
    the total signal with z-score sd in 0.8 ... 1.3. Measured (benchmarks/accuracy.py, 120
    realisations): median |rel. error| 2.6 / 6.4 / 8.8 % (ratio) and 2.5 / 6.0 / 8.7 % (DEM),
    z-sd 0.96 ... 1.05; the median |rel. error| is largest at S0/sigma 100 (13.9 / 15.1 % at
    log-sd 1.2), where the pooled value has its margin from the higher SNRs."""
    from granmri_core.processing import TranslationalProfile

    gen = np.random.default_rng(17)
    n = 40
    rel = {"ratio": [], "DEM": []}
    z = {"ratio": [], "DEM": [], "kappa2": []}
    for u2, w2, r in GRID:
        tot_c = heterogeneous_signal(P, 0.02, u2, r, w2, log_sd)
        tra_c = heterogeneous_signal(P, 0.02, u2, r, 0.0, log_sd)
        for snr in (100.0, 300.0, 1000.0):
            def make(clean):
                s = clean[None, :] + (gen.standard_normal((n, len(P)))
                                      + 1j * gen.standard_normal((n, len(P)))) / snr
                return PFGSignal(signal=s, p=P, position=np.arange(n) * 1e-2,
                                 attrs={"particle_radius_m": r})
            tot, tra = make(tot_c), make(tra_c)
            known = TranslationalProfile(tot.position, np.full(n, u2), np.zeros(n),
                                         source="known")
            cum = process(tot)
            z["kappa2"].append((cum.variance - (u2 + 0.4 * r * r * w2)) / cum.variance_err)
            for route, trans in (("ratio", tra), ("DEM", known)):
                prof = process(tot, translational=trans)
                rel[route].append(prof.omega_variance / w2 - 1)
                z[route].append((prof.omega_variance - w2) / prof.omega_variance_err)
    for route in ("ratio", "DEM"):
        r_all, z_all = np.concatenate(rel[route]), np.concatenate(z[route])
        assert np.all(np.isfinite(r_all))
        assert np.median(np.abs(r_all)) <= 0.10, route
        assert np.std(z_all) <= 1.5, route
    zk = np.concatenate(z["kappa2"])
    assert 0.8 <= np.std(zk) <= 1.3


def test_nonlinear_phase_of_a_finite_ensemble_is_tested_against_its_jackknife():
    """A noise-free finite ensemble of Gaussian grains (10 samples x 150 grains per voxel): its
    phase has the cubic term of the finite sample's skewness, which the fit resolves (noise
    free) but the ensemble does not support. With the per-sample sums (jackknife) the flag is
    rare (measured 0 %); from the summed signal alone it is on most voxels (80 %). (Bundled
    rotation-only cases, d060 / d044: 53 / 61 and 29 / 61 flagged before, 6 and 2 after.)"""
    gen = np.random.default_rng(21)
    n_vox, n_s, k = 40, 10, 150
    # no mean flow, as in a rotation-only case: the line's relative tolerance gives no room
    v = 0.003 * gen.standard_normal((n_s, n_vox, k))        # m/s
    samples = np.exp(1j * P[None, None, None, :] * v[..., None]).sum(axis=2)
    s0s = np.full((n_s, n_vox), float(k))
    sig = PFGSignal(signal=samples.sum(axis=0), p=P, position=np.arange(n_vox) * 1e-3,
                    samples=samples, s0_samples=s0s, s0=s0s.sum(axis=0),
                    attrs={"noise_sigma": 0.0})
    with_jack = process(sig)
    alone = process(sig, ensemble_errors=False)
    assert alone.flagged("nonlinear_phase").mean() > 0.5
    assert with_jack.flagged("nonlinear_phase").mean() <= 0.1
    assert "cleared" in with_jack.settings["ensemble_errors"]
    # the velocity is unchanged by the flag decision and its error covers the ensemble mean
    assert np.array_equal(with_jack.velocity, alone.velocity)
    z = (with_jack.velocity - v.mean(axis=(0, 2))) / with_jack.velocity_err
    assert np.all(np.abs(z) < 4)


def test_model_free_check_at_a_fixed_window_needs_no_wider_windows():
    """The k2 of the cumulant rule at a fixed window looks at the smaller windows only: fitted
    without the windows beyond it (the exact-Rot decomposition's model-free check), window,
    order, value and error are those of the full scan (to the basis scale's rounding)."""
    import dataclasses
    import importlib

    from granmri_core.processing.prepare import prepare_signal

    proc = importlib.import_module("granmri_core.processing.process")
    sig = noisy(heterogeneous_signal(P, 0.02, 30e-6, 0.25e-3, 1200.0, 0.8), 300, 60, rng=9)
    prep = prepare_signal(sig.p, sig.signal, s0=sig.s0, noise_sigma=None, min_snr=3.0,
                          s0_points=4)
    cfg = dataclasses.replace(proc.ProcessSettings(model="cumulant", p_max=180.0),
                              noise_dof=prep.noise_dof)
    full = proc._analyse_cumulant(prep, cfg)
    cut = proc._analyse_cumulant(prep, cfg, beyond_fixed=False)
    assert len(cut.grid) < len(full.grid)
    assert np.all(np.abs(cut.variance - full.variance) <= 1e-6 * full.variance_err)
    assert np.allclose(cut.variance_err, full.variance_err, rtol=1e-6)
    assert np.array_equal(cut.cumulant_order, full.cumulant_order)
    assert np.array_equal(cut.p_max, full.p_max)
