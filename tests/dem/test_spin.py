"""Tests of the spin-resolved (MRI-consistent) DEM averages, granmri_core.dem.spin.

Truths: mpmath quadrature of the disk-slice integrals (ball ∩ slab moments); the low-p
cumulants of noise-free simulated signals of the bundled LAMMPS scenes, fitted here by
polynomials in p (independent of granmri's processing); the sampling variance of a Gaussian
ensemble's variance, 2 sigma^4 / N, for the jackknife errors.
"""

from __future__ import annotations

import math
from pathlib import Path

import mpmath
import numpy as np
import pytest

from granmri_core.dem.average import average
from granmri_core.dem.spin import slab_moments, spin_partial, spin_statistics
from granmri_core.errors import InputError
from granmri_core.formats.hdf5 import Geometry, Trajectories, read_trajectories
from granmri_core.geometry.roi import make_roi
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.simulate import simulate

EXAMPLES = Path(__file__).resolve().parents[2] / "example_experiments"
SCENES = ("d060_U41_mu05", "d044_U17_mu01")
# p_max = 20 s/m: kappa2 p^2 / 2 <= 0.02 for kappa2 <= 100 mm^2/s^2, so a p^6 polynomial of
# ln|S| leaves a truncation far below 1e-4 (checked below by the change of fit order)
SEQ = Sequence.bipolar(g_max=0.34 * 20.0 / 318.0, n_steps=21)


# --------------------------------------------------------------------------- closed forms
@pytest.mark.parametrize(("lo", "hi"), [(-1.0, 1.0), (-0.3, 0.45), (0.7, 1.4), (-2.0, -0.95)])
def test_slab_moments_match_mpmath_quadrature(lo, hi):
    radius = 3e-4
    got = slab_moments(lo * radius, hi * radius, radius)
    a, b = max(lo, -1.0), min(hi, 1.0)  # in units of R (mpmath's tolerance is absolute)
    fs = (lambda t: mpmath.pi * (1 - t * t), lambda t: t * mpmath.pi * (1 - t * t),
          lambda t: t * t * mpmath.pi * (1 - t * t), lambda t: mpmath.pi * (1 - t * t) ** 2 / 4)
    powers = (3, 4, 5, 5)
    for g, f, n in zip(got, fs, powers, strict=True):
        w = float(mpmath.quad(f, [a, b])) * radius**n if b > a else 0.0
        assert float(g) == pytest.approx(w, rel=1e-12, abs=1e-14 * radius**n)
    if (lo, hi) == (-1.0, 1.0):  # whole ball: V, 0, V R^2/5, V R^2/5
        vol = 4 / 3 * math.pi * radius**3
        np.testing.assert_allclose(np.array(got, dtype=float),
                                   [vol, 0.0, vol * radius**2 / 5, vol * radius**2 / 5],
                                   rtol=1e-13, atol=1e-30)


# --------------------------------------------------------------------------- vs simulate
def _low_p_cumulants(sig):
    """First and second cumulants per voxel from polynomial fits in p (p >= 0 half).

    ln|S/S0| = -k2 p^2/2 + k4 p^4/24 - ...: even polynomial to p^6 (and to p^4 for the
    truncation error); unwrapped phase = v p - k3 p^3/6 + ...: odd polynomial to p^5.
    """
    keep = sig.p >= 0
    p = sig.p[keep]
    s = sig.signal[:, keep] / sig.s0[:, None]
    ln = np.log(np.abs(s))
    phase = np.unwrap(np.angle(s), axis=1)
    k2 = []
    for order in (3, 2):
        basis = np.stack([p ** (2 * j) for j in range(order + 1)], axis=1)
        k2.append(-2.0 * np.linalg.lstsq(basis, ln.T, rcond=None)[0][1])
    odd = np.stack([p, p**3, p**5], axis=1)
    v = np.linalg.lstsq(odd, phase.T, rcond=None)[0][0]
    return v, k2[0], np.abs(k2[0] - k2[1])


@pytest.fixture(scope="module", params=SCENES)
def scene(request):
    traj = read_trajectories(EXAMPLES / request.param / "trajectories_trimmed.h5")
    roi = make_roi(traj.geometry, "annulus")
    dem = average(traj, roi, sequence=SEQ, progress=False)
    sims = simulate(traj, SEQ, case="all", roi=roi, weights="volume", progress=False)
    return request.param, traj, roi, dem, sims


def test_spin_resolved_kappa2_equals_the_simulated_mri(scene):
    """kappa2 of cases translation / rotation / both from the DEM equals the simulated MRI's.

    Criterion (per well-populated voxel, s0 >= 20 % of the largest): within 2 combined
    standard errors (fit truncation and DEM ensemble error) or 3 %, in >= 90 % of the voxels;
    and, since both sides are the same sums over the same spins, the median relative
    difference below 1e-4.
    """
    name, _, _, dem, sims = scene
    parts = {"translation": (dem.kappa2_translational, dem.kappa2_translational_err),
             "rotation": (dem.kappa2_rotational, dem.kappa2_rotational_err),
             "both": (dem.kappa2, dem.kappa2_err)}
    for case, (k2_dem, err_dem) in parts.items():
        sig = sims[case]
        v, k2, fit_err = _low_p_cumulants(sig)
        good = sig.s0 >= 0.2 * sig.s0.max()
        assert good.sum() >= 15
        diff = np.abs(k2 - k2_dem)[good]
        comb = np.hypot(fit_err, err_dem)[good]
        scale = np.abs(k2_dem[good])
        passed = (diff <= 2 * comb) | (diff <= 0.03 * scale) | (diff <= 1e-12)
        assert passed.mean() >= 0.9, (name, case)
        moving = scale > 1e-9  # glued-only voxels have kappa2 = 0 exactly
        assert np.median(diff[moving] / scale[moving]) < 1e-4, (name, case)
        if case == "both":
            vd = np.abs(v - dem.velocity_spin)[good]
            assert np.all((vd <= 2 * np.hypot(dem.velocity_spin_err[good], 1e-9))
                          | (vd <= 1e-6 * np.abs(dem.velocity_spin[good]) + 1e-9)), name
    # the parts add up, and the cross term is what the product rule S3 = S1 S2 misses
    np.testing.assert_allclose(dem.kappa2_translational + dem.kappa2_rotational
                               + dem.kappa2_cross, dem.kappa2, rtol=1e-9, atol=1e-15)


def test_sphere_weighting_matches_simulate_default(scene):
    name, traj, roi, _, sims = scene
    if name != SCENES[0]:
        pytest.skip("one scene suffices")
    values, _ = spin_statistics(spin_partial(traj, roi, SEQ, weights="sphere"))
    sig = simulate(traj, SEQ, case="both", roi=roi, progress=False)  # weights="sphere"
    _, k2, _ = _low_p_cumulants(sig)
    good = (sig.s0 >= 0.2 * sig.s0.max()) & (values["kappa2"] > 1e-9)
    np.testing.assert_allclose(k2[good], values["kappa2"][good], rtol=1e-4)
    # the polydisperse bed (radii +-5 %) makes the two weightings differ, slightly
    _, k2_vol, _ = _low_p_cumulants(sims["both"])
    assert not np.allclose(k2_vol[good], k2[good], rtol=1e-5)


def test_glued_grains_count_and_columns_are_written(scene, tmp_path):
    name, _, _, dem, _ = scene
    wall = (dem.volume_fraction_fixed > 0.5 * dem.volume_fraction) & (dem.volume_fraction > 0)
    assert wall.any()
    # glued-dominated voxels: the spins move with the wall, kappa2 well below the free grains'
    assert np.all(np.nan_to_num(dem.kappa2[wall]) <= np.nan_to_num(dem.variance[wall],
                                                                  nan=np.inf))
    frame = dem.to_dataframe()
    for col in ("velocity_spin_mm_per_s", "kappa2_mm2_per_s2", "kappa2_translational_mm2_per_s2",
                "kappa2_rotational_mm2_per_s2", "kappa2_cross_mm2_per_s2",
                "omega2_raw_rad2_per_s2", "kappa2_err_mm2_per_s2"):
        assert col in frame
    assert dem.settings["sequence"]["window_end_s"] == pytest.approx(4.5e-3)
    assert "jackknife" in dem.settings["spin_resolved"]["errors"]


# --------------------------------------------------------------------------- errors, merging
BOX = Geometry("box", box_min=(0.0, 0.0, 0.0), box_max=(4e-3, 4e-3, 4e-3))


def _gaussian_bed(rng, n, n_sample, sigma, radius=1e-4):
    """Whole grains at constant velocity u ~ N(0, sigma^2) along x, no spin."""
    t = np.linspace(0.0, 4.5e-3, 4)
    start = rng.uniform([0.5e-3] * 3, [3.5e-3] * 3, (n_sample, n, 3))
    u = sigma * rng.standard_normal((n_sample, n))
    pos = np.repeat(start[:, None], t.size, axis=1)
    pos[..., 0] += u[:, None, :] * t[None, :, None]
    return Trajectories(time=np.tile(t, (n_sample, 1)), position=pos,
                        omega=np.zeros_like(pos), radius=np.full(n, radius), geometry=BOX)


def test_jackknife_error_matches_the_sampling_variance_of_a_gaussian_ensemble():
    """One 4 mm voxel of whole grains: kappa2 = Var(u), its sampling sd sqrt(2/N) sigma^2.

    The jackknife over 16 samples of 200 grains estimates it; the estimate itself scatters
    by ~1/sqrt(2 (16 - 1)) = 18 %, so its mean over 12 repeats must lie within 15 %.
    """
    rng = np.random.default_rng(5)
    sigma, n, n_s = 0.01, 200, 16
    region = make_roi(BOX, "box", 4e-3)
    errs, vals = [], []
    for _ in range(12):
        prof = average(_gaussian_bed(rng, n, n_s, sigma), region, progress=False)
        errs.append(prof.kappa2_err[0])
        vals.append(prof.kappa2[0])
    want = sigma**2 * math.sqrt(2.0 / (n * n_s))
    assert np.mean(errs) == pytest.approx(want, rel=0.15)
    assert np.mean(vals) == pytest.approx(sigma**2, rel=4 * want / sigma**2 / math.sqrt(12))
    # no spin: the rotational and cross parts vanish (to rounding of sums of ~1e-4 m^2/s^2)
    assert abs(prof.kappa2_rotational[0]) < 1e-18 and abs(prof.kappa2_cross[0]) < 1e-18


def test_chunked_and_particle_split_sums_merge_exactly():
    from granmri_core.dem.average import (
        AverageOptions,
        average_partial,
        finalise,
        merge,
        plan_average,
    )

    rng = np.random.default_rng(6)
    traj = _gaussian_bed(rng, 120, 5, 0.01)
    traj.omega[...] = rng.normal(0, 30.0, traj.omega.shape)
    region = make_roi(BOX, "box", 0.5e-3)
    whole = average(traj, region, progress=False)
    plan = plan_average(BOX, traj.radius, (0.0, 4e-3), AverageOptions(roi=region))
    parts = []
    for s in range(0, 5, 2):  # samples in chunks, each split into two particle chunks
        for lo, hi in ((0, 70), (70, 120)):
            sl = slice(s, min(s + 2, 5))
            chunk = Trajectories(time=traj.time[sl], position=traj.position[sl, :, lo:hi],
                                 omega=traj.omega[sl, :, lo:hi], radius=traj.radius[lo:hi],
                                 geometry=BOX)
            parts.append(average_partial(chunk, plan, count_samples=lo == 0, sample_offset=s))
    total = parts[-1]
    for p in parts[-2::-1]:
        total = merge(total, p)
    again = finalise(total, plan)
    for name in ("kappa2", "kappa2_err", "kappa2_rotational", "kappa2_cross", "velocity_spin",
                 "omega2_raw"):
        np.testing.assert_allclose(getattr(again, name), getattr(whole, name), rtol=1e-10,
                                   atol=1e-18)


def test_short_frames_and_bad_arguments():
    rng = np.random.default_rng(7)
    traj = _gaussian_bed(rng, 20, 2, 0.01)
    short = Trajectories(time=traj.time * 0.5, position=traj.position, omega=traj.omega,
                         radius=traj.radius, geometry=BOX)
    prof = average(short, progress=False)  # default sequence: no spin-resolved columns
    assert np.all(np.isnan(prof.kappa2))
    assert prof.settings["spin_resolved"]["computed"].startswith("no")
    with pytest.raises(InputError, match="frames covering"):
        average(short, sequence=Sequence.bipolar(), progress=False)
    with pytest.raises(InputError, match="spin_weights"):
        average(traj, spin_weights="mass", progress=False)
    with pytest.raises(InputError, match="omega_model"):
        average(traj, omega_model="right", progress=False)
    with pytest.raises(InputError, match="spin_weights"):
        spin_partial(traj, make_roi(BOX, "box"), SEQ, weights="mass")


def test_paper_bar_centre_is_the_same_in_average_and_simulate(tmp_path):
    """Both default to the middle of the centres' z range over all samples and frames."""
    from granmri_core.formats.hdf5 import write_trajectories
    from granmri_core.scale import average_file

    rng = np.random.default_rng(8)
    g = Geometry("couette", inner_radius=0.016, outer_radius=0.02365)
    n, n_s, t = 40, 3, np.linspace(0.0, 4.5e-3, 3)
    r = rng.uniform(0.017, 0.022, n)
    th = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0.0, 2e-3, (n_s, n)) + np.array([0.0, 1e-3, -0.5e-3])[:, None]
    pos = np.empty((n_s, t.size, n, 3))
    pos[..., 0], pos[..., 1] = r * np.cos(th), r * np.sin(th)
    pos[..., 2] = z[:, None, :] + 1e-3 * t[None, :, None]
    traj = Trajectories(time=np.tile(t, (n_s, 1)), position=pos, omega=np.zeros_like(pos),
                        radius=np.full(n, 2e-4), geometry=g)
    want = 0.5 * (pos[..., 2].min() + pos[..., 2].max())
    prof = average(traj, "paper", progress=False)
    sig = simulate(traj, SEQ, roi="paper", progress=False)
    write_trajectories(tmp_path / "t.h5", traj)
    chunked = average_file(tmp_path / "t.h5", "paper", chunk_samples=1)
    assert prof.settings["bar_z_center_m"] == pytest.approx(want, rel=1e-14)
    assert sig.attrs["bar_z_center_m"] == pytest.approx(want, rel=1e-14)
    assert chunked.settings["bar_z_center_m"] == pytest.approx(want, rel=1e-14)
    assert "all samples and frames" in prof.settings["z_center_source"]
