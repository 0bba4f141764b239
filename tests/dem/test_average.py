"""Tests of granmri_core.dem.average: direct DEM averages with exact volume fractions.

Truths: small scenes worked out by hand below, rigid motions with closed-form window
velocities, the statistics of a uniformly sheared random bed (the phi-weighted spread of
centres in a voxel is analytic: Delta^2/12 + R^2/5), and a layered wall packing whose
slab-averaged solid fraction is exactly pi/6.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from granmri_core.dem.average import _finalise, _merge, _partial_sums, average
from granmri_core.errors import InputError
from granmri_core.formats.hdf5 import Geometry, Trajectories, write_trajectories
from granmri_core.geometry.roi import make_roi

T = 4.5e-3
R = 1e-4
V_P = 4.0 / 3.0 * math.pi * R**3
BOX = Geometry("box", box_min=(0.0, 0.0, 0.0), box_max=(4e-3, 4e-3, 4e-3))
COUETTE = Geometry("couette", inner_radius=0.016, outer_radius=0.02365)


def _traj(start, end, omega0, omega1, geometry=BOX, radius=R, fixed=None):
    """One sample of two frames (t = 0, T) from per-particle start/end positions and spins."""
    pos = np.stack([start, end])[None]
    om = np.stack([omega0, omega1])[None]
    n = pos.shape[2]
    return Trajectories(time=np.array([[0.0, T]]), position=pos, omega=om,
                        radius=np.full(n, radius), geometry=geometry, fixed=fixed)


def _hand_scene(fixed=None):
    # box voxels (2 mm): [0, 2), [2, 4] mm along y. A, B inside voxel 0; C inside voxel 1;
    # D centred on the boundary (phi = 1/2 in each)
    y = np.array([0.5e-3, 1.0e-3, 3.0e-3, 2.0e-3])
    v = np.array([1e-3, 3e-3, 5e-3, 7e-3])
    start = np.c_[np.full(4, 2e-3), y, np.full(4, 2e-3)]
    end = start + np.c_[v * T, np.zeros(4), np.zeros(4)]
    wy0, wy1 = np.array([1.0, 4.0, 2.0, 0.0]), np.array([3.0, 4.0, 2.0, 2.0])  # means 2 4 2 1
    wz = np.array([1.0, 1.0, 6.0, 1.0])
    om0 = np.c_[np.zeros(4), wy0, wz]
    om1 = np.c_[np.zeros(4), wy1, wz]
    return _traj(start, end, om0, om1, fixed=fixed)


def test_hand_computed_three_and_a_half_particles():
    prof = average(_hand_scene(), voxel_size=2e-3)
    # voxel 0: weights A 1, B 1, D 1/2; velocities 1, 3, 7 mm/s
    assert prof.velocity[0] == pytest.approx((1 + 3 + 3.5) / 2.5 * 1e-3, rel=1e-9)
    assert prof.variance[0] == pytest.approx((4 + 0 + 0.5 * 16) / 2.5 * 1e-6, rel=1e-9)
    n_eff = 2.5**2 / 2.25
    assert prof.n_eff[0] == pytest.approx(n_eff, rel=1e-12)
    assert prof.variance_err[0] == pytest.approx(4.8e-6 * math.sqrt(2 / (n_eff - 1)), rel=1e-9)
    assert prof.velocity_err[0] == pytest.approx(math.sqrt(4.8e-6 / n_eff), rel=1e-9)
    # omega_y window means 2, 4, 1: mean 6.5/2.5, variance (0.36 + 1.96 + 0.5 * 2.56) / 2.5
    assert prof.omega_y_mean[0] == pytest.approx(2.6, rel=1e-12)
    assert prof.omega_y_variance[0] == pytest.approx(1.44, rel=1e-12)
    assert prof.omega_z_variance[0] == pytest.approx(0.0, abs=1e-12)
    assert prof.omega_variance[0] == pytest.approx(0.72, rel=1e-12)
    assert prof.rotational_variance[0] == pytest.approx(0.4 * R**2 * 0.72, rel=1e-12)
    assert prof.omega_variance_err[0] == pytest.approx(0.72 * math.sqrt(2 / (n_eff - 1)), rel=1e-9)
    # voxel 1: C 1 (5 mm/s), D 1/2 (7 mm/s)
    m1 = 8.5 / 1.5
    assert prof.velocity[1] == pytest.approx(m1 * 1e-3, rel=1e-9)
    assert prof.variance[1] == pytest.approx(((5 - m1) ** 2 + 0.5 * (7 - m1) ** 2) / 1.5 * 1e-6,
                                             rel=1e-9)
    assert prof.n_eff[1] == pytest.approx(2.25 / 1.25, rel=1e-12)
    # omega_z: C 6, D 1
    assert prof.omega_z_variance[1] == pytest.approx((1 * (6 - 13 / 3) ** 2 + 0.5 * (1 - 13 / 3)
                                                      ** 2) / 1.5, rel=1e-12)
    # volume fractions: 2.5 and 1.5 spheres in 4 mm x 4 mm x 2 mm
    np.testing.assert_allclose(prof.volume_fraction, np.array([2.5, 1.5]) * V_P / 32e-9, rtol=1e-12)
    assert list(prof.flag) == ["ok", "ok"]
    np.testing.assert_allclose(prof.position, [1e-3, 3e-3])


def test_fixed_particles_excluded_by_default():
    fixed = np.array([False, True, False, False])  # B is glued
    prof = average(_hand_scene(fixed), voxel_size=2e-3)
    assert prof.velocity[0] == pytest.approx((1 + 3.5) / 1.5 * 1e-3, rel=1e-9)
    assert prof.n_eff[0] == pytest.approx(1.5**2 / 1.25, rel=1e-12)
    np.testing.assert_allclose(prof.volume_fraction, np.array([2.5, 1.5]) * V_P / 32e-9, rtol=1e-12)
    np.testing.assert_allclose(prof.volume_fraction_fixed, [V_P / 32e-9, 0.0], atol=1e-18)
    assert "excluded" in prof.settings["fixed_particles"]
    incl = average(_hand_scene(fixed), voxel_size=2e-3, include_fixed=True)
    assert incl.velocity[0] == pytest.approx(3e-3, rel=1e-9)
    assert incl.settings["include_fixed"] is True


def test_flags_empty_single_fixed_only_and_zero_variance():
    # four 1 mm voxels: 0 empty, 1 one particle, 2 a glued particle only, 3 two equal velocities
    y = np.array([1.5e-3, 2.5e-3, 3.4e-3, 3.6e-3])
    start = np.c_[np.full(4, 2e-3), y, np.full(4, 2e-3)]
    end = start + np.c_[np.full(4, 2e-3 * T), np.zeros(4), np.zeros(4)]
    om = np.zeros((4, 3))
    traj = _traj(start, end, om, om, fixed=np.array([False, True, False, False]))
    prof = average(traj, voxel_size=1e-3)
    assert list(prof.flag) == ["empty", "single;zero_variance;zero_omega_variance",
                               "fixed_only", "zero_variance;zero_omega_variance"]
    assert np.isnan(prof.velocity[0]) and prof.n_eff[0] == 0.0
    assert prof.variance[1] == 0.0 and np.isnan(prof.variance_err[1])
    assert np.isnan(prof.velocity[2]) and prof.volume_fraction[2] > 0
    assert prof.variance[3] == 0.0 and prof.variance_err[3] == 0.0
    assert prof.velocity[3] == pytest.approx(2e-3, rel=1e-9)


# --------------------------------------------------------------------------- Couette frames
def _rigid(omega_wall, radius_pos, end_angle, z=0.0, spin=(0.0, 0.0, 0.0)):
    """Particles rotating rigidly about the axis, given their end azimuths."""
    a1 = np.asarray(end_angle, float)
    a0 = a1 - omega_wall * T
    r = np.broadcast_to(radius_pos, a1.shape)
    zz = np.full(a1.shape, z)
    end = np.c_[r * np.cos(a1), r * np.sin(a1), zz]
    start = np.c_[r * np.cos(a0), r * np.sin(a0), zz]
    om = np.broadcast_to(np.asarray(spin, float), end.shape).copy()
    return _traj(start, end, om, om, geometry=COUETTE, radius=3e-4)


@pytest.mark.parametrize("omega_wall", [2.5, -2.5])
def test_both_sides_fold_with_the_same_sign(omega_wall):
    r = 0.0185
    # one particle on each side of the cell, on the bar
    traj = _rigid(omega_wall, r, [-0.5 * math.pi, 0.5 * math.pi], spin=(0.3, 2.0, 5.0))
    prof = average(traj, "paper", voxel_size=127e-6, z_center=0.0)
    want = r * math.sin(omega_wall * T) / T  # chord velocity, + for counter-clockwise
    used = prof.n_eff > 0
    np.testing.assert_allclose(prof.velocity[used], want, rtol=1e-9)
    # lab spin (0.3, 2, 5) on the +y side turns to (-0.3, -2, 5) in the canonical frame
    np.testing.assert_allclose(prof.omega_y_mean[used], 0.0, atol=1e-12)
    np.testing.assert_allclose(prof.omega_y_variance[used], 4.0, rtol=1e-12)
    np.testing.assert_allclose(prof.omega_z_mean[used], 5.0, rtol=1e-12)
    assert all("zero_variance" in f for f in prof.flag[used])
    # each side alone gives the same profile
    for side in (0, 1):
        one = Trajectories(time=traj.time, position=traj.position[:, :, side:side + 1],
                           omega=traj.omega[:, :, side:side + 1], radius=traj.radius[:1],
                           geometry=COUETTE)
        p1 = average(one, "paper", z_center=0.0)
        np.testing.assert_allclose(p1.velocity[used], want, rtol=1e-9)


def test_annulus_rotates_every_particle_onto_the_bar():
    rng = np.random.default_rng(0)
    r, omega_wall = 0.0190, 1.7
    traj = _rigid(omega_wall, r, rng.uniform(0, 2 * np.pi, 400))
    prof = average(traj, "annulus", height=1e-3)
    used = prof.n_eff > 0
    assert used.sum() >= 5
    np.testing.assert_allclose(prof.velocity[used], r * math.sin(omega_wall * T) / T, rtol=1e-9)
    assert all("zero_variance" in f for f in prof.flag[used])
    # 400 spheres in a 1 mm high annulus
    vol = math.pi * (0.02365**2 - 0.016**2) * 1e-3
    total = np.sum(prof.volume_fraction * np.diff(np.pi * (0.016 + prof.edges) ** 2) * 1e-3)
    assert total / vol == pytest.approx(400 * 4 / 3 * math.pi * 3e-4**3 / vol, rel=1e-9)


# --------------------------------------------------------------------------- statistics
def _sheared_bed(rng, n, n_sample, rate, sigma):
    """Uniform random centres in BOX; v = rate * y + sigma * N(0, 1) along x."""
    lo, hi = np.array(BOX.box_min), np.array(BOX.box_max)
    start = rng.uniform(lo, hi, (n_sample, n, 3))
    v = rate * start[..., 1] + sigma * rng.normal(size=(n_sample, n))
    end = start.copy()
    end[..., 0] += v * T
    pos = np.stack([start, end], axis=1)
    om = np.zeros_like(pos)
    om[..., 1] = rng.normal(0, 30.0, (n_sample, n))[:, None]
    om[..., 2] = rng.normal(0, 10.0, (n_sample, n))[:, None]
    return Trajectories(time=np.tile([0.0, T], (n_sample, 1)), position=pos, omega=om,
                        radius=np.full(n, R), geometry=BOX)


def test_uniformly_sheared_bed_gives_the_imposed_profile_and_variance():
    rng = np.random.default_rng(1)
    rate, sigma, dq = 10.0, 2e-3, 0.5e-3
    traj = _sheared_bed(rng, 8000, 4, rate, sigma)
    prof = average(traj, voxel_size=dq)
    inner = (prof.edges[:-1] >= R) & (prof.edges[1:] <= 4e-3 - R)
    # phi spreads the centres of a voxel over Delta^2/12 (box) + R^2/5 (sphere kernel)
    want_var = sigma**2 + rate**2 * (dq**2 / 12 + R**2 / 5)
    for i in np.flatnonzero(inner):
        tol_v = 5 * math.sqrt(want_var / prof.n_eff[i])
        assert abs(prof.velocity[i] - rate * prof.position[i]) < tol_v
        assert abs(prof.variance[i] - want_var) < 5 * want_var * math.sqrt(2 / prof.n_eff[i])
        assert abs(prof.omega_y_variance[i] - 900.0) < 5 * 900 * math.sqrt(2 / prof.n_eff[i])
    # the mean solid fraction of the interior equals the bed's
    bed = 8000 * V_P / 64e-9
    assert np.mean(prof.volume_fraction[inner]) == pytest.approx(bed, rel=0.03)


def test_chunked_partial_sums_merge_exactly():
    rng = np.random.default_rng(2)
    traj = _sheared_bed(rng, 500, 5, 20.0, 1e-3)
    whole = average(traj, voxel_size=0.4e-3)
    chunked = average(traj, voxel_size=0.4e-3, chunk_samples=2)
    for name in ("velocity", "variance", "omega_y_variance", "n_eff", "volume_fraction"):
        np.testing.assert_allclose(getattr(chunked, name), getattr(whole, name), rtol=1e-11)
    # a sample by itself, merged in another order, gives the same sums
    region = make_roi(BOX, "box", 0.4e-3)
    parts = [_partial_sums(Trajectories(time=traj.time[i:i + 1],
                                            position=traj.position[i:i + 1],
                                            omega=traj.omega[i:i + 1], radius=traj.radius,
                                            geometry=BOX), region, False) for i in range(5)]
    merged = parts[4]
    for p in parts[3::-1]:
        merged = _merge(merged, p)
    again = _finalise(merged, region, {})
    np.testing.assert_allclose(again.variance, whole.variance, rtol=1e-11)


def test_wall_layers_do_not_alternate_like_centre_binning():
    # simple-cubic layers against the wall y = 0: centres at y = R, 3R, 5R, ...
    nx = nz = 20
    layers = 9
    g = Geometry("box", box_min=(0.0, 0.0, 0.0), box_max=(2 * R * nx, 2 * R * layers, 2 * R * nz))
    ix, iy, iz = np.meshgrid(np.arange(nx), np.arange(layers), np.arange(nz), indexing="ij")
    c = np.c_[R * (2 * ix.ravel() + 1), R * (2 * iy.ravel() + 1), R * (2 * iz.ravel() + 1)]
    om = np.zeros_like(c)
    traj = Trajectories(time=np.array([[0.0, T]]), position=np.stack([c, c])[None],
                        omega=np.stack([om, om])[None], radius=np.full(len(c), R), geometry=g)
    prof = average(traj, voxel_size=R)  # half-diameter bins
    np.testing.assert_allclose(prof.volume_fraction, math.pi / 6, rtol=1e-12)
    # centre binning puts each layer in one bin: pi/3 and 0 alternate
    counts = np.bincount(np.floor(c[:, 1] / R + 1e-9).astype(int), minlength=2 * layers)
    centre = counts * V_P / (2 * R * nx * 2 * R * nz * R)
    assert centre[1] == pytest.approx(math.pi / 3) and centre[0] == 0.0


# --------------------------------------------------------------------------- I/O
def test_to_csv_columns_and_sidecar(tmp_path):
    prof = average(_hand_scene(), voxel_size=1e-3)
    path = prof.to_csv(tmp_path / "p.csv")
    df = pd.read_csv(path)
    for col in ("position_mm", "n_particles_eff", "volume_fraction", "velocity_mm_per_s",
                "variance_mm2_per_s2", "variance_err_mm2_per_s2", "omega_y_variance_rad2_per_s2",
                "omega_z_variance_rad2_per_s2", "omega_variance_rad2_per_s2",
                "omega_variance_err_rad2_per_s2", "rotational_variance_mm2_per_s2", "flag"):
        assert col in df.columns
    np.testing.assert_allclose(df["position_mm"], [0.5, 1.5, 2.5, 3.5])
    assert df["velocity_mm_per_s"][0] == pytest.approx((1 + 0.5 * 3) / 1.5, rel=1e-9)  # A, B/2
    assert df["flag"][3].startswith("single") and np.isnan(df["variance_err_mm2_per_s2"][3])
    assert "nan" in path.read_text()  # NaNs are written explicitly, never blank
    meta = json.loads((tmp_path / "p.csv.json").read_text())
    assert meta["roi"] == "box" and meta["voxel_size_m"] == 1e-3
    assert "excluded" in meta["fixed_particles"] and "flag" in meta["columns"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.csv", "p.csv.json"]


def test_file_input_is_chunked_like_memory(tmp_path):
    rng = np.random.default_rng(3)
    traj = _sheared_bed(rng, 300, 3, 5.0, 1e-3)
    write_trajectories(tmp_path / "t.h5", traj)
    a = average(tmp_path / "t.h5", voxel_size=0.5e-3, chunk_samples=1)
    b = average(traj, voxel_size=0.5e-3)
    np.testing.assert_allclose(a.variance, b.variance, rtol=1e-11)
    assert a.settings["source"] == str(tmp_path / "t.h5")


def test_input_errors():
    traj = _hand_scene()
    with pytest.raises(InputError, match="roi"):
        average(traj, "paper")
    with pytest.raises(InputError, match="roi"):
        average(traj, make_roi(COUETTE, "paper"))
    with pytest.raises(InputError, match="trajectories"):
        average(42)
    with pytest.raises(InputError, match="chunk_samples"):
        average(traj, chunk_samples=0)
    with pytest.raises(InputError, match="voxel_size"):
        average(traj, voxel_size=-1.0)


def test_paper_and_annulus_volume_fractions_agree_for_uniform_spheres():
    """Spheres placed uniformly at random fill both ROIs to the same mean solid fraction.

    The paper ROI is two 1 mm x 1 mm bars (one each side); its voxel volume must count both.
    Expected: n V_p / V_annulus, Monte-Carlo tolerance from the count per paper voxel.
    """
    from granmri_core.formats.hdf5 import Geometry, Trajectories

    rng = np.random.default_rng(11)
    ri, ro, height, r_p, n = 0.016, 0.02365, 2e-3, 2e-4, 60000
    r = np.sqrt(rng.uniform((ri + r_p) ** 2, (ro - r_p) ** 2, n))
    th = rng.uniform(0, 2 * np.pi, n)
    z = rng.uniform(0, height, n)
    pos = np.stack([r * np.cos(th), r * np.sin(th), z], axis=-1)
    frames = np.broadcast_to(pos, (1, 2, n, 3)).copy()
    traj = Trajectories(time=np.array([[0.0, 1e-3]]), position=frames,
                        omega=np.zeros_like(frames), radius=np.full(n, r_p),
                        geometry=Geometry("couette", inner_radius=ri, outer_radius=ro))
    expected = n * (4 / 3) * np.pi * r_p**3 / (np.pi * (ro**2 - ri**2) * height)
    paper = average(traj, roi="paper", voxel_size=1e-3, z_center=height / 2)
    inner = slice(1, 6)  # away from the walls, where no sphere centre may sit
    # ~ expected * 2 mm^3 / V_p spheres per paper voxel: relative scatter ~ 1/sqrt(count)
    count = expected * 2e-9 / ((4 / 3) * np.pi * r_p**3)
    tol = 4 / np.sqrt(count * 5)
    assert np.mean(paper.volume_fraction[inner]) == pytest.approx(expected, rel=tol)
