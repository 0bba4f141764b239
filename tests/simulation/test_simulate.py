"""Simulated acquisition: exact sphere integrals, rotation moments, satellites."""

from __future__ import annotations

import math

import mpmath as mp
import numpy as np
import pytest
from scipy import integrate
from scipy.spatial.transform import Rotation

from granmri_core.errors import InputError
from granmri_core.formats.hdf5 import Geometry, Trajectories
from granmri_core.geometry.roi import make_roi
from granmri_core.signal.models import GAMMA_PROTON
from granmri_core.simulation.rotation import rotation_moment, satellite_moment
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.simulate import simulate
from granmri_core.simulation.sphere import (
    _slab_pieces,
    ball_factor,
    ball_slab_signal,
    disk_factor,
    nodes_for,
)

BOX = Geometry("box", box_min=(0.0, 0.0, 0.0), box_max=(10e-3, 10e-3, 10e-3))
DT = 1e-4
T46 = np.arange(46) * DT


def scene(x0, v=None, omega=None, radius=0.3e-3, t=T46, geometry=BOX):
    """One-sample scene: straight paths x0 + v t, omega per frame (n, F, 3) or constant (n, 3)."""
    x0 = np.atleast_2d(np.asarray(x0, float))
    n = x0.shape[0]
    v = np.zeros((n, 3)) if v is None else np.atleast_2d(v)
    pos = x0[None] + t[:, None, None] * v[None]
    if omega is None:
        om = np.zeros_like(pos)
    else:
        omega = np.asarray(omega, float)
        om = (np.broadcast_to(omega[None], pos.shape) if omega.ndim == 2
              else np.moveaxis(omega, 1, 0))
    return Trajectories(time=t[None], position=pos[None], omega=np.ascontiguousarray(om)[None],
                        radius=np.broadcast_to(np.asarray(radius, float), (n,)).copy(),
                        geometry=geometry)


def b_reference(omega_frames, t, seq, model="left"):
    """Independent b_end: scipy rotations composed per frame, quad_vec inside each interval."""
    om = np.asarray(omega_frames, float)
    w = 0.5 * (om[:-1] + om[1:]) if model == "mean" else om[:-1]
    rot = Rotation.identity()
    total = np.zeros(3)
    for k in range(t.size - 1):
        lo, hi = t[k], min(t[k + 1], seq.end)
        if hi <= lo:
            break
        for a, b, g in zip(seq.times[:-1], seq.times[1:], seq.shape, strict=True):
            a, b = max(a, lo), min(b, hi)
            if b > a and g != 0:
                val, _ = integrate.quad_vec(
                    lambda s, r=rot, k=k: (Rotation.from_rotvec(w[k] * (s - t[k])) * r
                                           ).inv().apply([1.0, 0.0, 0.0]), a, b, epsrel=1e-13)
                total += g * val
        rot = Rotation.from_rotvec(w[k] * (hi - lo)) * rot
    return GAMMA_PROTON * rot.apply(total)


# ----------------------------------------------------------------------------- ball integrals
@pytest.mark.parametrize("q", [0.0, 1e-8, 1e-4, 0.3, 0.99, 1.01, 2.0, 4.493409457909064, 10.0,
                               123.4])
def test_ball_factor_against_mpmath(q):
    mp.mp.dps = 40
    ref = 1.0 if q == 0 else 3 * (mp.sin(q) - q * mp.cos(q)) / mp.mpf(q) ** 3
    assert float(ball_factor(q)) == pytest.approx(float(ref), rel=1e-13, abs=1e-16)


@pytest.mark.parametrize("x", [0.0, 1e-9, 5e-4, 2e-3, 0.7, 3.8317, 25.0])
def test_disk_factor_against_mpmath(x):
    mp.mp.dps = 30
    ref = 1.0 if x == 0 else 2 * mp.besselj(1, x) / x
    assert float(disk_factor(x)) == pytest.approx(float(ref), rel=1e-13, abs=1e-16)


@pytest.mark.parametrize("b_par, b_perp, lo, hi", [(1.3, 2.1, -0.35, 0.52), (7.0, 4.0, -2.0, 0.1),
                                                   (0.0, 9.0, 0.6, 1.5), (-5.5, 0.0, -0.9, -0.2)])
def test_ball_slab_against_mpmath_2d(b_par, b_perp, lo, hi):
    # cylindrical shells about the slab normal: the azimuth gives 2 pi J0(k r), then a 2-D
    # mpmath quadrature over (eta, r) -- independent of the disk transform 2 J1(x)/x
    mp.mp.dps = 20
    radius = 1.0
    a, b = max(lo, -radius), min(hi, radius)

    def inner(eta):
        rho = mp.sqrt(radius**2 - eta**2)
        return mp.exp(1j * b_par * eta) * mp.quad(
            lambda r: 2 * mp.pi * mp.besselj(0, b_perp * r) * r, [0, rho])

    ref = complex(mp.quad(inner, [a, b]) / (4 * mp.pi / 3))
    got = complex(ball_slab_signal(b_par, b_perp, lo, hi, radius))
    assert abs(got - ref) < 1e-12


def test_ball_slab_scales_with_radius_and_counts_volume():
    r = 0.22e-3
    # b = 0: the exact slab volume fraction pi [R^2 eta - eta^3/3] / V
    lo, hi = -0.1e-3, 0.15e-3
    frac = (math.pi * (r**2 * hi - hi**3 / 3 - r**2 * lo + lo**3 / 3)) / (4 / 3 * math.pi * r**3)
    assert ball_slab_signal(0.0, 0.0, lo, hi, r).real == pytest.approx(frac, rel=1e-13)
    # a slab holding the whole ball: F(|b| R)
    assert complex(ball_slab_signal(3e3, 4e3, -1.0, 1.0, r)) == pytest.approx(
        float(ball_factor(5e3 * r)), abs=1e-13)


def test_node_rule_meets_its_tolerance():
    rng = np.random.default_rng(11)
    for tol in (1e-8, 1e-10, 1e-12):
        worst = 0.0
        for q in np.r_[rng.uniform(0, 4, 6), rng.uniform(4, 60, 6)]:
            th = rng.uniform(0, math.pi, 40)
            u, v = q * np.cos(th), q * np.sin(th)
            edges = np.sort(np.clip(rng.uniform(-1.2, 1.2, (40, 5)), -1, 1), axis=1)
            m = int(nodes_for(q, tol))
            got = _slab_pieces(u, v, edges, np.array([1.0]), m)
            ref = _slab_pieces(u, v, edges, np.array([1.0]), 256)
            worst = max(worst, float(np.abs(got - ref).max()))
        assert worst < tol, (tol, worst)


def test_amplitude_interpolation_matches_direct_evaluation():
    # the Chebyshev-in-amplitude path against per-amplitude direct quadrature
    rng = np.random.default_rng(5)
    mags = np.abs(np.linspace(-0.34, 0.34, 64))[32:]
    u, v = rng.normal(0, 8, 30), np.abs(rng.normal(0, 8, 30))
    edges = np.sort(np.clip(rng.uniform(-1.2, 1.2, (30, 6)), -1, 1), axis=1)
    m = int(nodes_for(np.hypot(u, v).max() * mags.max()))
    got = _slab_pieces(u, v, edges, mags, m)
    ref = np.stack([_slab_pieces(u * s, v * s, edges, np.ones(1), 256)[..., 0] for s in mags], -1)
    assert np.abs(got - ref).max() < 1e-10


# ----------------------------------------------------------------------------- rotation moments
@pytest.mark.parametrize("model", ["left", "mean"])
def test_rotation_moment_against_scipy(model):
    seq = Sequence.bipolar(1.03e-3, 3.41e-3)  # switching times off the frames
    rng = np.random.default_rng(2)
    t = np.arange(47) * DT
    # large, varying rotation: |omega| Delta >> 0.5 rad (up to ~10 rad)
    omega = rng.normal(0, 1500, (2, 47, 3)) + rng.normal(0, 800, (2, 1, 3))
    got = rotation_moment(t, omega, seq, model)
    for i in range(2):
        ref = b_reference(omega[i], t, seq, model)
        np.testing.assert_allclose(got[i], ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_rotation_moment_without_rotation_is_the_gradient_area():
    seq = Sequence.from_waveform([0, 1e-3, 2.5e-3], [1.0, -0.3], [0.1, 0.2, 0.3])
    got = rotation_moment(T46, np.zeros((1, 46, 3)), seq)
    assert got[0] == pytest.approx([GAMMA_PROTON * (1e-3 - 0.3 * 1.5e-3), 0, 0], rel=1e-12)


def test_satellite_moment_is_the_paper_discretisation():
    # Eq. 18 with omega about z only is an exact rotation: a hand-rolled satellite loop
    seq = Sequence.bipolar()
    w = np.array([[0.0, 0.0, 900.0]])
    b, m_end = satellite_moment(T46, np.broadcast_to(w[:, None], (1, 46, 3)), seq)
    r0 = np.array([1e-4, 2e-4, -5e-5])
    phase, r = 0.0, r0.copy()
    left = seq.left_point_weights(T46)
    for k in range(46):
        phase += GAMMA_PROTON * left[k] * r[0]
        if k < 45:
            r = Rotation.from_rotvec(w[0] * DT).apply(r)
    assert b[0] @ r0 == pytest.approx(phase, rel=1e-12)
    np.testing.assert_allclose(m_end[0] @ r0, r, atol=1e-18)


# ----------------------------------------------------------------------------- exact signals
def test_constant_velocity_gets_phase_p_v_exactly():
    seq = Sequence.bipolar(1.07e-3, 3.33e-3)  # switching times off the 0.1 ms frames
    v = np.array([[0.043, -0.011, 0.007]])
    x0 = np.array([[5e-3, 5e-3, 5e-3]])
    sig = simulate(scene(x0, v), seq, case="translation", voxel_size=10e-3)
    assert sig.n_voxel == 1
    np.testing.assert_allclose(sig.signal[0], np.exp(1j * seq.p * v[0, 0]), rtol=0, atol=1e-12)


def test_rotation_never_changes_the_phase():
    rng = np.random.default_rng(8)
    seq = Sequence.bipolar()
    x0 = np.array([[5e-3, 5e-3, 5e-3], [5e-3, 5.05e-3, 5e-3]])
    v = np.array([[0.03, 0, 0], [-0.02, 0, 0]])
    omega = rng.normal(0, 800, (2, 46, 3))
    # one sphere wholly inside one 10 mm voxel: closed form; then straddling 127 um voxels
    for voxel in (10e-3, 127e-6):
        out = simulate(scene(x0, v, omega), seq, case="all", voxel_size=voxel)
        total_rot = out["rotation"].signal.sum(axis=0)
        assert np.abs(total_rot.imag).max() < 1e-12
        assert np.abs(total_rot.real).min() < 2.0  # two spheres
        # both = exp(i p v) x real factor, sphere by sphere
        one = simulate(scene(x0[:1], v[:1], omega[:1]), seq, case="both", voxel_size=voxel)
        ratio = one.signal.sum(axis=0) / np.exp(1j * seq.p * v[0, 0])
        assert np.abs(ratio.imag).max() < 1e-12


def test_straddling_spheres_conserve_the_whole_ball_signal():
    rng = np.random.default_rng(3)
    seq = Sequence.bipolar()
    n = 6
    x0 = np.c_[rng.uniform(2e-3, 8e-3, n), rng.uniform(2e-3, 8e-3, n), np.full(n, 5e-3)]
    omega = rng.normal(0, 600, (n, 46, 3))
    radius = rng.uniform(0.2e-3, 0.3e-3, n)
    trj = scene(x0, None, omega, radius)
    sig = simulate(trj, seq, case="rotation", voxel_size=127e-6)
    assert sig.s0.sum() == pytest.approx(n, rel=1e-13)
    b = np.stack([b_reference(omega[i], T46, seq, "mean") for i in range(n)])
    whole = ball_factor(np.abs(seq.amplitudes)[None, :] * np.linalg.norm(b, axis=1)[:, None]
                        * radius[:, None]).sum(axis=0)
    np.testing.assert_allclose(sig.signal.sum(axis=0), whole, rtol=0, atol=1e-9)
    assert np.count_nonzero(sig.s0) >= 4 * n // 2  # the spheres span several voxels


def test_product_design_factorises_exactly():
    # every velocity paired with every angular velocity at one centre: S_b S0 = S_t S_r
    rng = np.random.default_rng(1)
    vs = rng.normal(0, 0.004, 12)
    ws = rng.normal(0, 40, (9, 3))
    x0 = np.tile([5e-3, 5e-3, 5e-3], (108, 1))
    v = np.zeros((108, 3))
    v[:, 0] = np.repeat(vs, 9)
    om = np.tile(ws, (12, 1))
    out = simulate(scene(x0, v, om), case="all", voxel_size=127e-6)
    s0 = out["both"].s0[:, None]
    lhs = out["both"].signal * s0
    rhs = out["translation"].signal * out["rotation"].signal
    assert np.abs(lhs - rhs).max() < 1e-10 * np.abs(rhs).max()


def test_independent_motions_factorise_per_voxel_within_monte_carlo():
    rng = np.random.default_rng(21)
    n = 20000
    x0 = rng.uniform(0.5e-3, 9.5e-3, (n, 3))
    v = np.zeros((n, 3))
    v[:, 0] = rng.normal(0, math.sqrt(5e-6), n)
    om = np.c_[np.zeros(n), rng.normal(0, math.sqrt(500), (n, 2))]
    out = simulate(scene(x0, v, om), case="all", voxel_size=2.5e-3)
    s0 = out["both"].s0[:, None]
    diff = out["both"].signal / s0 - out["translation"].signal * out["rotation"].signal / s0**2
    # per-voxel estimates of means of unit-bounded variables: 5 sigma with sigma <= 1/sqrt(N_v)
    assert np.all(np.abs(diff) < 5.0 / np.sqrt(s0))


def test_rotating_sphere_signal_is_F_of_the_rotation_moment():
    seq = Sequence.bipolar()
    om = np.random.default_rng(4).normal(0, 300, (1, 46, 3))
    sig = simulate(scene([[5e-3, 5e-3, 5e-3]], None, om, 0.25e-3), seq, case="rotation",
                   voxel_size=10e-3)
    b = np.linalg.norm(b_reference(om[0], T46, seq, "mean"))
    np.testing.assert_allclose(sig.signal[0], ball_factor(np.abs(seq.amplitudes) * b * 0.25e-3),
                               atol=1e-12)


# ----------------------------------------------------------------------------- satellites
def _rot_scene(n, rng, scale=150.0):
    x0 = np.c_[rng.uniform(3e-3, 7e-3, n), rng.uniform(3e-3, 7e-3, n), np.full(n, 5e-3)]
    v = np.c_[rng.normal(0, 0.01, n), rng.normal(0, 0.005, n), np.zeros(n)]
    return scene(x0, v, rng.normal(0, scale, (n, 3)), 0.25e-3)


def test_satellites_converge_like_inverse_sqrt_n():
    rng = np.random.default_rng(9)
    trj = _rot_scene(12, rng)
    limit = simulate(trj, case="all", time_model="paper")
    ns = np.array([200, 800, 3200])
    err = []
    for n_sat in ns:
        e = [np.sqrt(np.mean([np.mean(np.abs(s.signal - limit[c].signal) ** 2)
                              for c, s in simulate(trj, case="all", method="satellites",
                                                   n_satellites=int(n_sat), rng=seed).items()]))
             for seed in range(3)]
        err.append(np.mean(e))
    slope = np.polyfit(np.log(ns), np.log(err), 1)[0]
    assert -0.7 < slope < -0.3, (slope, err)


def test_paper_discretisation_error_is_first_order_in_the_frame_step():
    # same motion sampled at 0.1 ms and 0.05 ms frames: the paper's first-order phase sum and
    # Eq. 18 steps converge to the continuous integrals, the error halving with the step
    rng = np.random.default_rng(2)
    n = 8
    x0 = np.c_[rng.uniform(3e-3, 7e-3, n), rng.uniform(3e-3, 7e-3, n), np.full(n, 5e-3)]
    v = np.c_[rng.normal(0, 0.01, n), np.zeros(n), np.zeros(n)]
    om = rng.normal(0, 60.0, (n, 3))
    errs = []
    for dt in (1e-4, 5e-5):
        trj = scene(x0, v, om, 0.25e-3, t=np.arange(round(4.5e-3 / dt) + 1) * dt)
        a = simulate(trj, case="both")
        b = simulate(trj, case="both", time_model="paper")
        errs.append(np.abs(a.signal - b.signal).max() / a.s0.max())
    assert 1e-5 < errs[0] < 1e-2
    assert 1.7 < errs[0] / errs[1] < 2.3


def test_large_rotation_matches_satellites_at_large_n():
    # omega Delta ~ 5 rad; 10 us frames so the paper's first-order rule is fine too
    rng = np.random.default_rng(6)
    t = np.arange(451) * 1e-5
    n = 6
    x0 = np.c_[rng.uniform(4e-3, 6e-3, n), np.full(n, 5e-3), np.full(n, 5e-3)]
    om = rng.normal(0, 1500, (n, 3))
    trj = scene(x0, None, om, 0.25e-3, t=t)
    exact = simulate(trj, case="rotation", voxel_size=10e-3).signal.sum(axis=0) / n
    sat = simulate(trj, case="rotation", method="satellites", n_satellites=20000,
                   rng=1, voxel_size=10e-3).signal.sum(axis=0) / n
    # Monte Carlo: 5 sigma of a mean of n * N unit-bounded points, plus the time step
    assert np.abs(sat - exact).max() < 5.0 / math.sqrt(n * 20000) + 2e-3


# ----------------------------------------------------------------------------- ROI and options
def test_paper_roi_folds_both_sides_and_weights_faces():
    geo = Geometry("couette", inner_radius=16e-3, outer_radius=23.65e-3)
    r = 19e-3
    x0 = np.array([[0.0, -r, 0.0], [0.0, r, 0.0], [0.35e-3, -r, 0.0], [5e-3, -r, 0.0]])
    v = np.array([[0.02, 0, 0], [-0.02, 0, 0], [0.02, 0, 0], [0.02, 0, 0]])
    trj = scene(x0, v, None, 0.25e-3, geometry=geo)
    roi = make_roi(geo, "paper", 127e-6)
    one = simulate(scene(x0[:1], v[:1], None, 0.25e-3, geometry=geo), roi=roi)
    mirror = simulate(scene(x0[1:2], v[1:2], None, 0.25e-3, geometry=geo), roi=roi)
    np.testing.assert_allclose(mirror.signal, one.signal, atol=1e-12)  # canonical frame
    full = simulate(trj, roi=roi)
    assert full.attrs["n_particle_samples"] == 3  # the particle at x = 5 mm never enters
    # the sphere straddling the x face (centre 60 um inside it at the end) counts its inside
    # volume fraction
    frac = _cap_fraction(0.5e-3 - (0.35e-3 + 0.02 * 4.5e-3), 0.25e-3)  # at the end position
    assert 0.5 < frac < 1.0
    assert full.s0.sum() == pytest.approx(2 + frac, rel=1e-12)


def _cap_fraction(h_below, radius):
    """Fraction of a ball on the centre's side of a plane at distance h_below."""
    e = min(h_below, radius)
    return (math.pi * (radius**2 * e - e**3 / 3) + 2 / 3 * math.pi * radius**3) / (
        4 / 3 * math.pi * radius**3)


def test_attrs_noise_and_zero_amplitude():
    trj = _rot_scene(5, np.random.default_rng(0))
    seq = Sequence.bipolar(n_steps=65)  # includes A = 0
    sig = simulate(trj, seq, case="both", snr=50.0, rng=3)
    a = sig.attrs
    assert a["source"] == "simulation" and a["case"] == "both" and a["method"] == "exact"
    assert a["delta_s"] == 1e-3 and a["Delta_s"] == 3.5e-3 and a["g_max"] == 0.34
    assert a["n_steps"] == 65 and a["quad_nodes"] == "auto" and a["roi"] == "box"
    assert a["particle_radius_m"] == pytest.approx(0.25e-3)
    assert a["noise_sigma"] == pytest.approx(sig.s0.max() / 50.0)
    clean = simulate(trj, seq, case="both")
    resid = (sig.signal - clean.signal).ravel()
    assert np.std(resid.real) == pytest.approx(a["noise_sigma"], rel=0.1)
    zero = np.argmin(np.abs(seq.amplitudes))
    np.testing.assert_allclose(clean.signal[:, zero].real, clean.s0, atol=1e-12)
    sat = simulate(trj, seq, method="satellites", n_satellites=50, rng=1)
    assert sat.attrs["n_satellites"] == 50 and "quad_nodes" not in sat.attrs


def test_case_all_and_fixed_nodes_agree_with_single_runs():
    trj = _rot_scene(5, np.random.default_rng(7))
    allc = simulate(trj, case="all")
    assert set(allc) == {"translation", "rotation", "both"}
    np.testing.assert_allclose(simulate(trj, case="rotation").signal, allc["rotation"].signal,
                               atol=1e-13)
    fixed = simulate(trj, case="both", quad_nodes=64)
    np.testing.assert_allclose(fixed.signal, allc["both"].signal, atol=1e-9)
    assert fixed.attrs["quad_nodes"] == 64


@pytest.mark.parametrize("kwargs, match", [
    ({"case": "spin"}, "case"), ({"method": "mc"}, "method"),
    ({"method": "satellites", "n_satellites": 0}, "n_satellites"),
    ({"quad_nodes": 7}, "quad_nodes"), ({"snr": -1.0}, "snr"), ({"snr": math.nan}, "snr"),
    ({"omega_model": "right"}, "omega_model"), ({"time_model": "euler"}, "time_model"),
    ({"roi": "paper"}, "roi"), ({"voxel_size": -1.0}, "voxel_size"),
    ({"quad_tol": 2.0}, "quad_tol"), ({"sequence": "bipolar"}, "sequence"),
])
def test_errors(kwargs, match):
    trj = _rot_scene(2, np.random.default_rng(0))
    with pytest.raises(InputError, match=match):
        simulate(trj, **kwargs)


def test_frames_must_cover_the_sequence_and_input_is_checked():
    trj = scene([[5e-3, 5e-3, 5e-3]], t=np.arange(30) * DT)
    with pytest.raises(InputError, match="time"):
        simulate(trj)
    with pytest.raises(InputError, match="trajectories"):
        simulate({"position": 1})


# ----------------------------------------------------------------------------- paper bar faces
def _sobol_ball(log2n, seed):
    from scipy.stats import qmc

    pts = qmc.Sobol(3, scramble=True, seed=seed).random_base2(log2n) * 2 - 1
    return pts[(pts**2).sum(axis=1) <= 1], 1.0 / (pts.shape[0] * (math.pi / 6))


def test_bar_faces_against_quasi_monte_carlo():
    # ball ∩ slab ∩ bar pieces (unit ball; coordinates eta along e_q, x, z): exact terms
    # against 2^20 scrambled-Sobol points (QMC error of these indicators ~1e-4)
    from granmri_core.simulation.bar_faces import face_correction
    pts, weight = _sobol_ball(20, 5)
    rng = np.random.default_rng(12)
    mags = np.array([0.0, 0.6, 1.0])
    for _ in range(4):
        b = rng.normal(0, 1.5, 3)
        faces = np.array([rng.uniform(-0.5, 1.2), rng.uniform(0.3, 1.5), rng.uniform(-0.3, 1.1),
                          rng.uniform(0.2, 1.6)])
        edges = np.sort(np.r_[-1.0, rng.uniform(-1, 1, 3), 1.0])[None, :]
        full = _slab_pieces(b[:1], np.hypot(b[1:2], b[2:]), edges, mags, 24)
        got = (full + face_correction(b[:1], b[1:2], b[2:], faces[:, None], edges, full,
                                      mags))[0]
        inside = ((pts[:, 1] <= faces[0]) & (-pts[:, 1] <= faces[1]) & (pts[:, 2] <= faces[2])
                  & (-pts[:, 2] <= faces[3]))
        phase = pts @ b
        for j in range(edges.shape[1] - 1):
            sel = inside & (pts[:, 0] >= edges[0, j]) & (pts[:, 0] < edges[0, j + 1])
            ref = np.exp(1j * np.outer(phase[sel], mags)).sum(axis=0) * weight
            assert np.abs(got[j] - ref).max() < 3e-4


def test_bar_face_volume_matches_closed_forms():
    from granmri_core.simulation.bar_faces import face_volume_correction
    # one face, one voxel holding the sphere: the cap formula (fraction on the inner side)
    d = np.array([0.37, -0.42])
    faces = np.stack([d, np.full(2, 5.0), np.full(2, 5.0), np.full(2, 5.0)])
    edges = np.tile([-1.0, 1.0], (2, 1))
    vol = 1.0 + face_volume_correction(faces, edges)[:, 0]
    np.testing.assert_allclose(vol, 0.5 + 0.75 * (d - d**3 / 3), atol=1e-12)
    # one face and a voxel limit: mpmath over eta of the disk area inside x <= d
    mp.mp.dps = 20
    dd, lo, hi = 0.3, -0.2, 0.65

    def area(eta):
        rho = mp.sqrt(1 - eta**2)
        if rho <= dd:
            return mp.pi * rho**2
        return mp.pi * rho**2 - (rho**2 * mp.acos(dd / rho) - dd * mp.sqrt(rho**2 - dd**2))

    brk = [lo, -math.sqrt(1 - dd**2), math.sqrt(1 - dd**2), hi]
    ref = float(mp.quad(area, sorted(x for x in brk if lo <= x <= hi)) / (4 * mp.pi / 3))
    faces = np.array([[dd], [5.0], [5.0], [5.0]])
    full = 0.75 * ((hi - hi**3 / 3) - (lo - lo**3 / 3))
    got = full + face_volume_correction(faces, np.array([[lo, hi]]))[0, 0]
    assert got == pytest.approx(ref, abs=1e-10)


def test_exact_faces_match_satellites_and_beat_volume_weighting():
    # spheres around the bar's faces and corners; both methods with the paper's time model,
    # so that only Monte Carlo (5 sigma, unit-bounded points) and the face treatment differ
    geo = Geometry("couette", inner_radius=16e-3, outer_radius=23.65e-3)
    rng = np.random.default_rng(31)
    n = 10
    x0 = np.c_[rng.uniform(0.3e-3, 0.7e-3, n) * rng.choice([-1, 1], n),
               -(19e-3 + rng.uniform(-2e-3, 2e-3, n)),
               rng.uniform(0.3e-3, 0.7e-3, n) * rng.choice([-1, 1], n)]
    trj = scene(x0, None, rng.normal(0, 300, (n, 3)), 0.25e-3, geometry=geo)
    roi = make_roi(geo, "paper", 127e-6)
    exact = simulate(trj, case="rotation", roi=roi, time_model="paper")
    volume = simulate(trj, case="rotation", roi=roi, time_model="paper", faces="volume")
    n_sat = 40000
    sat = simulate(trj, case="rotation", roi=roi, method="satellites", n_satellites=n_sat, rng=3)
    tol = 5.0 * np.sqrt(n * np.maximum(exact.s0, 1e-3)[:, None] / n_sat)
    assert np.all(np.abs(sat.signal - exact.signal) < tol)
    assert np.abs(sat.s0 - exact.s0).max() < 5.0 * np.sqrt(n / n_sat)
    assert np.abs(volume.signal - exact.signal).max() > 10 * np.abs(sat.signal
                                                                    - exact.signal).max() / 5
    assert exact.attrs["bar_face_treatment"].startswith("exact")
    assert volume.attrs["bar_face_treatment"].startswith("volume")
