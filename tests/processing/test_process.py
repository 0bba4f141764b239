"""process(): synthetic signals with known truth from granmri_core.signal.models.signal."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from granmri_core.errors import FileFormatError, InputError
from granmri_core.formats.hdf5 import PFGSignal
from granmri_core.processing.decompose import (
    TranslationalProfile,
    interpolate_translational,
    read_translational_profile,
)
from granmri_core.processing.process import FLAGS, process, read_profile_csv
from granmri_core.signal import models

P64 = np.linspace(-318.0, 318.0, 64)          # 64 steps "about 0": misses p = 0
P65 = np.linspace(-318.0, 318.0, 65)          # includes p = 0
R = 0.25e-3
NAN_FLAGS = {"empty", "low_snr", "too_few_points", "fit_failed"}


def make(p, v, var, *, s0=100.0, sigma=0.0, rng=0, phase=0.7, radius=0.0, w=0.0, **kw):
    v, var, w = (np.atleast_1d(np.asarray(x, dtype=float)) for x in (v, var, w))
    n = max(len(v), len(var), len(w))
    s = models.signal(p, v[:, None], var[:, None], radius, w[:, None]) * s0 * np.exp(1j * phase)
    s = np.broadcast_to(s, (n, len(p))).copy()
    if sigma:
        g = np.random.default_rng(rng)
        s = s + sigma * (g.normal(size=s.shape) + 1j * g.normal(size=s.shape))
    return PFGSignal(signal=s, p=np.asarray(p, float), position=np.arange(n) * 1e-4, **kw)


def assert_nan_flagged(prof):
    """No NaN in the main columns without a flag saying why."""
    for name in ("velocity", "variance", "variance_err", "velocity_err"):
        bad = ~np.isfinite(getattr(prof, name))
        for f in prof.flag[bad]:
            assert set(f.split(";")) & NAN_FLAGS, (name, f)


def test_noise_free_recovery_with_wrapping_and_missing_p0():
    v = np.array([0.041, -0.041, 0.0, 0.012])
    var = np.array([4e-5, 1e-5, 2e-5, 3e-6])
    prof = process(make(P64, v, var))
    assert np.max(np.abs(v)) * P64.max() > 13          # 13 rad of phase: wrapping needed
    assert np.allclose(prof.velocity, v, rtol=1e-9, atol=1e-12)
    assert np.allclose(prof.variance, var, rtol=1e-8)
    assert np.allclose(prof.s0, 100.0, rtol=1e-9)      # S0 estimated without a p = 0 sample
    assert np.allclose(np.angle(np.exp(1j * (prof.phase_offset - 0.7))), 0, atol=1e-9)
    assert (prof.flag == "ok").all()
    assert "lowest-|p|" in prof.settings["s0_method"]
    # Eq. 19 point-wise velocities (display) agree too
    assert np.allclose(prof.velocity_pointwise, v[:, None], rtol=1e-8, atol=1e-12)


def test_s0_estimate_without_p0_is_unbiased_on_noisy_data():
    n = 300
    prof = process(make(P64, 0.03 * np.ones(n), 3e-5, sigma=2.0, rng=7))
    rel = prof.s0 / 100.0 - 1
    # unbiased within 4 standard errors of the mean of 300 voxels
    assert abs(rel.mean()) < 4 * rel.std() / np.sqrt(n)
    assert rel.std() < 0.02


def test_s0_sources_priority():
    sig = make(P65, 0.01, 2e-5)
    assert "p = 0 scans" in process(sig).settings["s0_method"]
    sig = make(P64, 0.01, 2e-5, s0=10.0)
    sig = sig.replace(s0=np.full(sig.n_voxel, 10.0))
    prof = process(sig)
    assert prof.settings["s0_method"] == "file s0"
    assert np.allclose(prof.s0, 10.0)


def test_unsorted_duplicated_p_equals_sorted():
    rng = np.random.default_rng(1)
    order = rng.permutation(65)
    p_dup = np.r_[P65[order], P65[:5], 0.0, 0.0]
    v, var = np.array([0.041, 0.02]), np.array([4e-5, 1e-5])
    prof_a = process(make(P65, v, var))
    prof_b = process(make(p_dup, v, var))
    assert len(prof_b.p) == 65 and np.all(np.diff(prof_b.p) > 0)
    assert np.allclose(prof_a.velocity, prof_b.velocity, rtol=1e-10)
    assert np.allclose(prof_a.variance, prof_b.variance, rtol=1e-10)


@pytest.mark.parametrize("kwargs", [dict(), dict(p_max=150.0), dict(fit_on="magnitude"),
                                    dict(model="parabola", p_max=60.0), dict(noise_sigma=1.0),
                                    dict(model="cumulant"), dict(model="cumulant", p_max=150.0),
                                    dict(model="cumulant", noise_sigma=1.0)])
def test_errors_are_calibrated(kwargs):
    """z-scores over 300 realisations (voxels): |mean| < 0.22, std within 0.88..1.12.

    The bounds are 3.8 and 3 standard errors of a 300-sample mean and std.
    """
    rng = np.random.default_rng(5)
    n = 300
    v = rng.uniform(-0.041, 0.041, n)
    var = rng.uniform(1e-6, 4e-5, n)
    kwargs = {"model": "gaussian", **kwargs}
    prof = process(make(P64, v, var, s0=50.0, sigma=1.0, rng=6), **kwargs)
    zv = (prof.velocity - v) / prof.velocity_err
    zvar = (prof.variance - var) / prof.variance_err
    for z in (zv, zvar):
        assert abs(z.mean()) < 0.22
        assert 0.88 < z.std() < 1.12
    # low variances in small windows are honestly "consistent with zero"; nothing else
    benign = [set(f.split(";")) <= {"ok", "zero_variance", "beyond_plateau"} for f in prof.flag]
    assert np.mean(benign) > 0.97


def test_noisy_voxel_at_13_rad_is_unwrapped():
    n = 300
    prof = process(make(P64, 0.041 * np.ones(n), 4e-5, s0=8.0, sigma=1.0, rng=3))
    z = (prof.velocity - 0.041) / prof.velocity_err
    assert np.all(np.abs(z) < 5)                       # no 2 pi slips anywhere
    assert 0.85 < z.std() < 1.15


def test_real_part_has_no_rician_bias_but_magnitude_does():
    n = 300
    sig = make(P64, 0.02 * np.ones(n), 8e-5, s0=10.0, sigma=1.0, rng=9)
    real = process(sig, p_max=318.0, model="gaussian")
    mag = process(sig, p_max=318.0, fit_on="magnitude", model="gaussian")
    z_real = (real.variance - 8e-5) / real.variance_err
    z_mag = (mag.variance - 8e-5) / mag.variance_err
    assert abs(z_real.mean()) < 0.22
    assert z_mag.mean() < -1.5          # the Rician floor flattens |S|: variance too low


def test_p_max_scan_and_automatic_window_on_drifting_signal():
    # Gaussian model on a rotating-particle signal: the variance drifts with p_max
    prof = process(make(P64, 0.0, 1e-5, radius=R, w=2000.0), radius=R, model="gaussian")
    assert prof.scan_variance.shape == (1, len(prof.scan_p_max))
    assert np.all(np.diff(prof.scan_p_max) > 0)
    assert prof.p_max[0] < prof.scan_p_max[-1]
    small = prof.scan_variance[0, 0]
    assert abs(prof.variance[0] / small - 1) <= 0.01 + 1e-9
    total = 1e-5 + 0.4 * R**2 * 2000.0
    assert abs(prof.variance[0] / total - 1) < 0.02
    fixed = process(make(P64, 0.0, 1e-5, radius=R, w=2000.0), p_max=318.0, model="gaussian")
    assert fixed.flagged("beyond_plateau")[0]
    assert fixed.p_max[0] == 318.0


def test_hard_cases_are_flagged_not_hidden():
    p = P65
    s = models.signal(p, np.array([[0.02], [0.0], [0.0], [0.03], [0.0]]),
                      np.array([[2e-5], [0.0], [0.0], [3e-4], [2e-5]])) * 100
    rng = np.random.default_rng(0)
    noise = rng.normal(size=s.shape) + 1j * rng.normal(size=s.shape)
    s[4] = noise[4]                                  # signal lost in noise
    s[:4] += 0.01 * noise[:4]
    s[1] = 0.0                                       # empty voxel
    prof = process(PFGSignal(signal=s, p=p, position=np.arange(5) * 1e-4))
    assert prof.flagged("empty")[1] and np.isnan(prof.variance[1])
    assert prof.flagged("zero_variance")[2]          # glued wall particles: all velocities equal
    assert abs(prof.variance[2]) < 3 * prof.variance_err[2]
    assert prof.flagged("low_snr")[4]
    # near-total attenuation (3e-4 m^2/s^2: |S| < noise beyond 150 s/m) still fitted
    assert prof.variance[3] == pytest.approx(3e-4, rel=0.01)
    assert_nan_flagged(prof)
    assert prof.flag[0] == "ok"


def test_too_few_points_and_non_parabolic_flags():
    prof = process(make(np.array([-20.0, 0.0, 20.0]), 0.01, 2e-5, sigma=0.5), model="gaussian")
    assert prof.flagged("too_few_points")[0]
    par = process(make(P64, 0.0, 4e-5), model="parabola", p_max=318.0)
    assert par.flagged("non_parabolic")[0]
    assert_nan_flagged(par)


def test_nan_and_inf_input_rejected():
    s = models.signal(P64, 0.0, 1e-5)[None].repeat(2, 0)
    s[1, 3] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        PFGSignal(signal=s, p=P64, position=[0.0, 1e-4])
    with pytest.raises(InputError, match="non-finite"):
        PFGSignal(signal=s[:1], p=np.where(P64 > 300, np.inf, P64), position=[0.0])


@pytest.mark.parametrize("kwargs,match", [
    (dict(model="cubic"), "model"), (dict(p_max=-1.0), "p_max"), (dict(p_max=2.0), "p_max"),
    (dict(fit_on="phase"), "fit_on"), (dict(model="rotation"), "radius"),
    (dict(joint=True), "joint"), (dict(noise_sigma=-1.0), "noise_sigma"),
    (dict(amplitude="loose"), "amplitude"), (dict(translational=3), "translational"),
    (dict(truncation_pool=-1), "truncation_pool.*integer >= 0"),
    (dict(truncation_pool=1.5), "truncation_pool"),
])
def test_bad_arguments(kwargs, match):
    with pytest.raises(InputError, match=match):
        process(make(P64, 0.0, 1e-5), **kwargs)


# --------------------------------------------------------------------------- decomposition
def test_linear_decomposition_from_translational_profile():
    w, var = 1000.0, 1e-5
    sig = make(P64, 0.01, var, radius=R, w=w)
    tp = TranslationalProfile(sig.position, np.full(sig.n_voxel, var), np.full(sig.n_voxel, 1e-7))
    prof = process(sig, radius=R, translational=tp, p_max=40.0, model="gaussian")
    # truncated (p^2) model on a small window: close to the truth
    assert prof.omega_variance[0] == pytest.approx(w, rel=0.02)
    assert prof.rotational_variance[0] == pytest.approx(0.4 * R**2 * prof.omega_variance[0])
    assert prof.omega_variance_err[0] >= 1e-7 / (0.4 * R**2)
    assert "linear" in prof.settings["decomposition"]


def test_exact_rotation_with_translational_prior_is_calibrated():
    rng = np.random.default_rng(8)
    n, w = 300, 1000.0
    var = rng.uniform(5e-6, 3e-5, n)
    sig = make(P64, 0.02, var, radius=R, w=w, s0=100.0, sigma=1.0, rng=2)
    err_t = 1e-6
    tp = TranslationalProfile(sig.position, var + rng.normal(0, err_t, n), np.full(n, err_t))
    prof = process(sig, model="rotation", radius=R, translational=tp)
    z = (prof.omega_variance - w) / prof.omega_variance_err
    assert abs(z.mean()) < 0.22 and 0.88 < z.std() < 1.12
    zt = (prof.variance - (var + 0.4 * R**2 * w)) / prof.variance_err
    assert 0.85 < zt.std() < 1.15
    assert np.all(np.abs(prof.u_omega_correlation) <= 1)


def test_translational_profile_is_data_not_a_prior_the_signal_overrides():
    """Audit: the DEM's standard error was the prior width, so the signal's p^4 structure moved
    <u^2> (posterior 3.96 against DEM 4.99 +- 0.14). Now <u^2> is held at the profile's value,
    its error propagated into <omega^2> through the fit's own sensitivity (measured
    d<omega^2>/d<u^2> ~ -1.4 / (0.4 R^2) here, not the second-cumulant -1 / (0.4 R^2))."""
    rng = np.random.default_rng(11)
    n, w, u2 = 200, 1000.0, 5e-6
    sig = make(P64, 0.02, u2, radius=R, w=w, s0=100.0)
    sig = PFGSignal(signal=np.repeat(sig.signal, n, axis=0)
                    + (rng.standard_normal((n, 64)) + 1j * rng.standard_normal((n, 64))),
                    p=sig.p, position=np.arange(n) * 1e-4, attrs=sig.attrs)
    err_u = 0.14e-6
    dem = u2 + rng.normal(0.0, err_u, n)
    prof = process(sig, model="rotation", radius=R,
                   translational=TranslationalProfile(sig.position, dem, np.full(n, err_u)))
    np.testing.assert_array_equal(prof.translational_variance, dem)
    np.testing.assert_array_equal(prof.translational_variance_err, np.full(n, err_u))
    z = (prof.omega_variance - w) / prof.omega_variance_err
    assert abs(z.mean()) < 0.25 and 0.8 < z.std() < 1.15
    assert np.all(prof.u_omega_correlation < 0)
    assert "data, not a prior" in prof.settings["decomposition"]


def test_rot_shape_against_heterogeneous_agitation_is_flagged():
    """Correlated agitation (log-sd 1): the exact Rot shape reads <omega^2> ~ -20 % low; the
    model-free decomposition of the same signal disagrees, so some voxels are flagged
    shape_mismatch and the difference is in the error (mean z -1.7, was ~ -10 for Rot)."""
    from granmri_core.signal.models import heterogeneous_signal

    n, u2, w = 200, 20e-6, 1000.0
    clean = heterogeneous_signal(P64, 0.0, u2, R, w, 1.0)
    gen = np.random.default_rng(4)
    s = 100.0 * clean[None, :] + (gen.standard_normal((n, 64)) + 1j * gen.standard_normal((n, 64)))
    sig = PFGSignal(signal=s / 3.0, p=P64, position=np.arange(n) * 1e-4,
                    attrs={"particle_radius_m": R})
    prof = process(sig, model="rotation", radius=R, translational=TranslationalProfile(
        sig.position, np.full(n, u2), np.full(n, 0.3e-6)))
    z = (prof.omega_variance - w) / prof.omega_variance_err
    assert np.mean(prof.flagged("shape_mismatch")) > 0.1
    assert abs(np.mean(z)) < 2.5


def test_translational_signal_ratio_isolates_rotation():
    w = np.array([500.0, 1500.0])
    var = np.array([2e-5, 1e-5])
    sig = make(P64, 0.03, var, radius=R, w=w, s0=100.0)
    trans = make(P64, 0.03, var, s0=80.0, phase=-0.2)
    for model in ("rotation", "gaussian"):
        prof = process(sig, model=model, radius=R, translational=trans)
        assert np.allclose(prof.translational_variance, var, rtol=1e-6)
        rel = 1e-6 if model == "rotation" else 0.02
        assert np.allclose(prof.omega_variance, w, rtol=rel)
        assert "ratio" in prof.settings["decomposition"]


def test_joint_fit_separates_when_the_p4_signature_is_resolved():
    w, var = 1500.0, 2e-5
    prof = process(make(P64, 0.0, var, radius=R, w=w), model="rotation", radius=R)
    assert prof.settings["translation_term"].startswith("joint")
    assert prof.omega_variance[0] == pytest.approx(w, rel=1e-5)
    assert prof.translational_variance[0] == pytest.approx(var, rel=1e-5)
    assert -1 <= prof.u_omega_correlation[0] < -0.5
    # rotation-only file: <u^2> = 0 without a joint fit
    rot = process(make(P64, 0.0, 0.0, radius=R, w=w, attrs={"case": "rotation"}),
                  model="rotation", radius=R)
    assert rot.omega_variance[0] == pytest.approx(w, rel=1e-6)
    assert rot.translational_variance[0] == 0.0


def test_joint_fit_flags_unseparated_voxels():
    n = 100
    prof = process(make(P64, 0.0, 2e-5 * np.ones(n), s0=100.0, sigma=1.0, rng=4, radius=R),
                   model="rotation", radius=R, joint=True)
    assert prof.flagged("unseparated").mean() > 0.5   # no rotation: nothing to separate
    z = (prof.variance - 2e-5) / prof.variance_err   # the sum stays well determined
    # measured z mean +0.39 ... +0.44, sd 0.63 ... 0.74 (seeds 4-6): W enters at second order,
    # so noise with a positive p^4 curvature is taken up by W > 0 (and T with it) while the
    # opposite sign ends at W = 0; the error (W free) covers it. (Before the nested check the
    # iteration often stopped above the Gaussian fit's chi^2, nearer its start: 0.07 ... 0.24.)
    assert abs(z.mean()) < 0.5 and 0.5 < z.std() < 1.2
    assert np.mean(np.abs(z) < 2) > 0.95


def test_read_translational_profile_and_interpolation(tmp_path):
    path = tmp_path / "avg.csv"
    pd.DataFrame({"position_mm": [0.0, 1.0, 2.0], "variance_mm2_per_s2": [10.0, 20.0, 30.0],
                  "variance_err_mm2_per_s2": [1.0, 1.0, 2.0]}).to_csv(path, index=False)
    tp = read_translational_profile(path)
    assert np.allclose(tp.position, [0, 1e-3, 2e-3]) and np.allclose(tp.variance[1], 2e-5)
    var, err, covered = interpolate_translational(tp, np.array([0.5e-3, 1.5e-3, 5e-3]))
    assert np.allclose(var[:2], [1.5e-5, 2.5e-5]) and np.allclose(err[1], 1.5e-6)
    assert covered.tolist() == [True, True, False] and np.isnan(var[2])
    other = tmp_path / "other.csv"
    pd.DataFrame({"position_from_wall_mm": [0.0, 1.0], "u_variance_mm2_per_s2": [1.0, 2.0]}
                 ).to_csv(other, index=False)
    assert read_translational_profile(other).variance_err is None


@pytest.mark.parametrize("frame,match", [
    ({"x": [1.0], "variance_mm2_per_s2": [1.0]}, "position"),
    ({"position_mm": [1.0], "speed": [1.0]}, "variance"),
    ({"position_mm": [0.0, 1.0], "variance_mm2_per_s2": [1.0, "bad"]}, "finite"),
    ({"position_mm": [0.0, 0.0], "variance_mm2_per_s2": [1.0, 2.0]}, "distinct"),
])
def test_bad_translational_csv(tmp_path, frame, match):
    path = tmp_path / "t.csv"
    pd.DataFrame(frame).to_csv(path, index=False)
    with pytest.raises(FileFormatError, match=match):
        read_translational_profile(path)
    with pytest.raises(FileFormatError, match="not found"):
        read_translational_profile(tmp_path / "missing.csv")


def test_profile_outside_translational_range_is_flagged():
    sig = make(P64, 0.0, 1e-5 * np.ones(3), radius=R, w=500.0)
    tp = TranslationalProfile(np.array([0.0, 1e-4]), np.array([1e-5, 1e-5]))
    prof = process(sig, radius=R, translational=tp)
    assert prof.flagged("no_translational").tolist() == [False, False, True]
    assert np.isnan(prof.omega_variance[2]) and np.isfinite(prof.variance[2])


# --------------------------------------------------------------------------- output
def test_csv_and_settings_sidecar(tmp_path):
    sig = make(P64, 0.02, np.array([1e-5, 2e-5]), radius=R, w=500.0,
               attrs={"particle_radius_m": R})
    tp = TranslationalProfile(sig.position, np.full(2, 1e-5), np.full(2, 1e-7))
    prof = process(sig, translational=tp, model="gaussian")
    out = prof.to_csv(tmp_path / "prof.csv")
    lines = out.read_text().splitlines()
    assert len(lines) == 3 and not lines[0].startswith("#")
    df, settings = read_profile_csv(out)
    for col in ("position_mm", "velocity_mm_per_s", "velocity_err_mm_per_s",
                "variance_mm2_per_s2", "variance_err_mm2_per_s2", "p_max_s_per_m", "n_points",
                "flag", "omega_variance_rad2_per_s2", "omega_variance_err_rad2_per_s2",
                "rotational_variance_mm2_per_s2", "rotational_variance_err_mm2_per_s2"):
        assert col in df.columns
    assert np.allclose(df["variance_mm2_per_s2"], prof.variance * 1e6)
    assert settings["model"] == "gaussian" and settings["radius_source"].startswith("file")
    assert settings["flags"] == FLAGS
    json.loads((tmp_path / "prof.csv.json").read_text())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["prof.csv", "prof.csv.json"]
    with pytest.raises(InputError, match="existing directory"):
        prof.to_csv(tmp_path / "nope" / "x.csv")
    long = prof.scan_dataframe()
    assert len(long) == 2 * len(prof.scan_p_max)


def test_app_sized_problem_is_fast():
    import time
    sig = make(P64, np.linspace(0, 0.041, 512), np.linspace(1e-6, 4e-5, 512), sigma=1.0)
    process(sig)
    t0 = time.perf_counter()
    process(sig)
    # target 150 ms on an idle core; generous bound for a loaded CI machine
    assert time.perf_counter() - t0 < 1.5


def test_translational_csv_with_flagged_gaps_is_read_and_not_bridged(tmp_path):
    """An average CSV with NaN in flagged rows is accepted; the gap stays uncovered."""
    from granmri_core.processing.decompose import (
        interpolate_translational,
        read_translational_profile,
    )

    path = tmp_path / "dem.csv"
    path.write_text(
        "position_mm,variance_mm2_per_s2,variance_err_mm2_per_s2,flag\n"
        "0.0,nan,nan,empty\n"
        "1.0,4.0,0.4,ok\n"
        "2.0,nan,nan,single\n"
        "3.0,2.0,0.2,ok\n"
    )
    prof = read_translational_profile(path)
    np.testing.assert_allclose(prof.position, [1e-3, 3e-3])
    var, _, covered = interpolate_translational(prof, np.array([1e-3, 2e-3, 3e-3]))
    assert covered.tolist() == [True, False, True]
    np.testing.assert_allclose(var[[0, 2]], [4e-6, 2e-6])
    assert np.isnan(var[1])


def test_translational_csv_nan_in_ok_row_is_an_error(tmp_path):
    from granmri_core.errors import FileFormatError
    from granmri_core.processing.decompose import read_translational_profile

    path = tmp_path / "dem.csv"
    path.write_text("position_mm,variance_mm2_per_s2,flag\n0.0,1.0,ok\n1.0,nan,ok\n")
    with pytest.raises(FileFormatError, match=r"dem.csv:3"):
        read_translational_profile(path)


def test_isotropic_rot_on_anisotropic_rotation_carries_its_model_error():
    """Audit item 4: synth --omega-var 200 --omega-var-z 1800, rotation-only, --model rotation:
    the isotropic Rot read <omega^2> 6-13 % low at SNR 200 with z to -20. The fit is now checked
    against the model-free k2 / (0.4 R^2) of the same signal (exact for any anisotropy): the
    difference is in the error (measured mean z -1.35, sd 1.5 at SNR 200; -1.2 / 1.4 at 1000)
    and the voxels where it exceeds 3 sd are flagged shape_mismatch."""
    from granmri_core.signal.models import signal as exact_signal

    radius, n = 0.3e-3, 100
    clean = exact_signal(P64, 0.0, 0.0, radius, 200.0, 1800.0)
    gen = np.random.default_rng(4)
    s = 1000.0 * clean[None, :] + 1000.0 / 1000 * (gen.standard_normal((n, 64))
                                                   + 1j * gen.standard_normal((n, 64)))
    sig = PFGSignal(signal=s, p=P64, position=np.arange(n) * 1e-4,
                    attrs={"particle_radius_m": radius, "case": "rotation"})
    prof = process(sig, model="rotation")
    z = (prof.omega_variance - 1000.0) / prof.omega_variance_err
    assert abs(np.mean(z)) < 2.0 and np.std(z) < 2.0
    assert np.mean(prof.flagged("shape_mismatch")) > 0.2
    assert "isotropic exact Rot checked" in prof.settings["decomposition"]


@pytest.mark.parametrize("model", ["gaussian", "rotation"])
def test_fixed_window_is_the_automatic_scan_at_that_window(model):
    """A fixed window fits only the windows up to it (the plateau test of a window looks at
    the smaller ones only): value, error and the beyond-plateau flag are the automatic scan's
    at that window; the scan beyond it is not computed (NaN)."""
    var = np.linspace(5e-6, 4e-5, 40)
    sig = make(P64, 0.01, var, sigma=1.0, radius=R, w=np.linspace(300.0, 1500.0, 40), rng=3,
               attrs={"particle_radius_m": R})
    auto = process(sig, model=model)
    j = 6
    p_max = float(auto.scan_p_max[j])
    fixed = process(sig, model=model, p_max=p_max)
    np.testing.assert_allclose(fixed.variance, auto.scan_variance[:, j], rtol=1e-12)
    np.testing.assert_allclose(fixed.scan_variance[:, : j + 1], auto.scan_variance[:, : j + 1],
                               rtol=1e-12)
    assert np.all(np.isnan(fixed.scan_variance[:, j + 1:]))
    plateau = np.searchsorted(auto.scan_p_max, auto.p_max)
    beyond = np.array(["beyond_plateau" in f for f in fixed.flag])
    ok = np.isfinite(fixed.variance)
    np.testing.assert_array_equal(beyond[ok], (plateau < j)[ok])
