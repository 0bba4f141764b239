"""The peer adapter's inputs (benchmarks.peers): granmri's own satellites and their motion.

No peer is needed, except for the last test (skipped unless MRzeroCore is importable).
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
