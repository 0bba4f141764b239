"""The peer adapter's inputs (benchmarks.peers): granmri's own satellites and their motion.

No peer is needed, except for the two adapter tests (each skipped unless its peer,
MRzeroCore or cmrsim, is importable).
"""

from __future__ import annotations

import importlib
import sys

import numpy as np
import pytest
from conftest import REPO

from granmri_core.formats.hdf5 import Trajectories
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.simulate import simulate

N = 300


def _benchmark():
    """benchmarks.peers (the benchmarks are not installed: import them from the tree)."""
    if str(REPO) not in sys.path:
        sys.path.insert(0, str(REPO))
    return importlib.import_module("benchmarks.peers")


peers = _benchmark()
peer_inputs, peer_scene, reference_signal = (peers.peer_inputs, peers.peer_scene,
                                             peers.reference_signal)


def _scene(spin_z_only: bool) -> Trajectories:
    traj = peer_scene(5, seed=3)
    if not spin_z_only:
        return traj
    omega = traj.omega.copy()
    omega[..., :2] = 0.0  # Eq. 18 is then an exact rotation, as the adapter's steps
    return Trajectories(time=traj.time, position=traj.position, omega=omega,
                        radius=traj.radius, geometry=traj.geometry)


def _rel(a, b, s0):
    return float(np.abs(a - b).max() / s0.max())


def test_inputs_are_the_satellites_points_and_motion():
    """Spin about z only: the satellites' left-point sum over the adapter's arrays is
    simulate(method="satellites") to rounding (same points, centres, motion, binning)."""
    traj = _scene(spin_z_only=True)
    inputs = peer_inputs(traj, N, rng=1)
    sat = simulate(traj, case="rotation", method="satellites", n_satellites=N, rng=1)
    assert inputs.positions.shape == (46, 5 * N, 3)
    s0 = np.bincount(inputs.voxel[inputs.voxel >= 0], minlength=inputs.n_voxel) / N
    np.testing.assert_array_equal(s0, sat.s0)
    left = reference_signal(inputs, Sequence.bipolar().left_point_weights(inputs.frame_times))
    assert _rel(left, sat.signal, sat.s0) < 1e-12
    # the points are rigid: every point keeps its distance from its sphere's centre
    centre = traj.position[0, -1]
    d = np.linalg.norm(inputs.positions.reshape(46, 5, N, 3) - centre[:, None], axis=-1)
    np.testing.assert_allclose(d, np.broadcast_to(d[0], d.shape), rtol=0, atol=1e-15)
    assert d.max() <= traj.radius[0]


def test_events_midpoint_rule_is_the_exact_frame_rule():
    """A peer sampling each event at its middle integrates the waveform exactly against
    positions linear between frames; with any spin its sum is the satellites' up to their
    first-order rules, and as close to the truth."""
    traj = _scene(spin_z_only=False)
    inputs = peer_inputs(traj, N, rng=1)
    seq = Sequence.bipolar()
    np.testing.assert_allclose(inputs.frame_weights(), seq.frame_weights(inputs.frame_times),
                               rtol=0, atol=1e-18)
    np.testing.assert_allclose(np.diff(inputs.event_edges), 1e-4, rtol=1e-9)
    assert inputs.event_moment.sum() == pytest.approx(0.0, abs=1e-18)
    ref = reference_signal(inputs)
    sat = simulate(traj, case="rotation", method="satellites", n_satellites=N, rng=1)
    truth = simulate(traj, case="rotation", quad_tol=1e-14)
    assert _rel(ref, sat.signal, sat.s0) < 5e-3
    err_ref = np.sqrt(np.mean(np.abs(ref - truth.signal) ** 2))
    err_sat = np.sqrt(np.mean(np.abs(sat.signal - truth.signal) ** 2))
    assert err_ref == pytest.approx(err_sat, rel=0.1)


def test_mrzero_adapter_matches_the_float64_sum():
    pytest.importorskip("MRzeroCore")
    traj = _scene(spin_z_only=False)
    inputs = peer_inputs(traj, 40, rng=1)
    ref = reference_signal(inputs)
    got = peers.mrzero_signal(inputs)
    assert _rel(got, ref, np.abs(ref[:, 0])) < 1e-5  # MRzero computes in float32


def _replica_phase_tracking(inputs, grid):
    """cmrsim's PhaseTracking formula in float64 numpy: gamma sum_i dt_i (g.r_i + g.r_i+1)/2
    over the grid, positions linear between frames; binned per voxel as the adapter does."""
    from granmri_core.units import GAMMA_PROTON
    r = ((1.0 - grid.frac)[:, None] * inputs.positions[grid.frame, :, 0]
         + grid.frac[:, None] * inputs.positions[grid.frame + 1, :, 0])  # (T, M), x only
    gr = grid.gradient[:, None] * r
    dt = np.diff(grid.times)[:, None]
    phase1 = GAMMA_PROTON * np.sum(dt * (gr[1:] + gr[:-1]) / 2, axis=0)  # rad per T/m
    keep = inputs.voxel >= 0
    z = np.exp(1j * inputs.amplitudes[None, :] * phase1[keep, None])
    out = np.zeros((inputs.n_voxel, inputs.amplitudes.size), dtype=np.complex128)
    np.add.at(out, inputs.voxel[keep], z)
    return inputs.weight * out


@pytest.mark.parametrize("sequence", [None, Sequence.bipolar(delta=0.95e-3, Delta=3.37e-3)],
                         ids=["frames-aligned", "switching-off-frames"])
def test_cmrsim_grid_trapezoid_is_the_events_midpoint_rule(sequence):
    """The grid cmrsim is fed (both ends of every event, the unit waveform constant over
    each): its trapezoidal rule is the events' midpoint rule, so PhaseTracking's sum over
    it is reference_signal to rounding (float64), also with switching times between frames
    (events of unequal width, positions interpolated inside frame intervals)."""
    traj = _scene(spin_z_only=False)
    inputs = peer_inputs(traj, N, sequence=sequence, rng=1)
    grid = peers.cmrsim_grid(inputs)
    e = inputs.event_moment.size
    assert grid.times.shape == grid.gradient.shape == (2 * e,)
    np.testing.assert_array_equal(grid.times[0::2], inputs.event_edges[:-1])
    np.testing.assert_array_equal(grid.times[1::2], inputs.event_edges[1:])
    np.testing.assert_array_equal(grid.gradient[0::2], grid.gradient[1::2])
    seq = Sequence.bipolar() if sequence is None else sequence
    mid = 0.5 * (inputs.event_edges[:-1] + inputs.event_edges[1:])
    # the unit waveform over each event is the sequence's own there
    np.testing.assert_allclose(grid.gradient[0::2], seq.gradient(mid), rtol=1e-12, atol=1e-12)
    # positions at the grid times are inside the frame interval they are interpolated in
    assert np.all((grid.frac >= 0) & (grid.frac <= 1))
    np.testing.assert_allclose(
        inputs.frame_times[grid.frame] * (1 - grid.frac)
        + inputs.frame_times[grid.frame + 1] * grid.frac, grid.times, rtol=0, atol=1e-18)
    np.testing.assert_allclose(grid.phase_weights(), inputs.frame_weights(), rtol=0,
                               atol=1e-18)
    ref = reference_signal(inputs)
    assert _rel(_replica_phase_tracking(inputs, grid), ref, np.abs(ref[:, 0])) < 1e-12


@pytest.mark.parametrize(("sequence", "tol"),
                         [(None, 1e-5), (Sequence.bipolar(delta=0.95e-3, Delta=3.37e-3), 5e-5)],
                         ids=["frames-aligned", "switching-off-frames"])
def test_cmrsim_adapter_matches_the_float64_sum(sequence, tol):
    """cmrsim's phases and its wave form's times are float32: seen 7e-7 of s0 with the
    default lobes (their ends, 0, 1, 3.5 and 4.5 ms, exact in float32; the interior times'
    rounding cancels between events), 1.5e-5 with ends at 0.95, 3.37, 4.32 ms (float32
    spacing 2.4e-7 ms there: ~1e-5 rad at the largest amplitude)."""
    pytest.importorskip("cmrsim")
    traj = _scene(spin_z_only=False)
    inputs = peer_inputs(traj, 40, sequence=sequence, rng=1)
    ref = reference_signal(inputs)
    got = peers.cmrsim_signal(inputs, batch=64)  # several batches
    s0 = np.abs(ref[:, 0])
    assert _rel(got, ref, s0) < tol
    assert _rel(np.conj(got), ref, s0) > 0.1  # the sign is granmri's: no conjugate
