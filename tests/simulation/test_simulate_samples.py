"""Per-sample simulated signals (store_samples): the data for ensemble errors by a jackknife.

Truths: the signal of one sample is what simulate gives for a trajectory file of that sample
alone, and a leave-one-out replicate what it gives without that sample (independent runs);
the sums over samples are the signal; the noise split over samples has the stated sigma
(Monte Carlo, tolerance from the chi-square spread).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from granmri_core.cli import main
from granmri_core.errors import InputError
from granmri_core.formats.hdf5 import (
    PFGSignal,
    Trajectories,
    read_signal,
    read_trajectories,
    write_signal,
    write_trajectories,
)
from granmri_core.scale import simulate_file
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.simulate import simulate

FILE = (Path(__file__).resolve().parents[2] / "example_experiments" / "d044_U17_mu01"
        / "trajectories_trimmed.h5")
SEQ = Sequence.bipolar(n_steps=12)


@pytest.fixture(scope="module")
def traj():
    full = read_trajectories(FILE)
    keep = slice(0, 300)  # 4 samples of 300 particles: fast, still every kind of voxel
    return Trajectories(time=full.time[:4], position=full.position[:4, :, keep],
                        omega=full.omega[:4, :, keep], radius=full.radius[keep],
                        geometry=full.geometry, fixed=full.fixed[keep])


def _subset(traj, samples):
    return Trajectories(time=traj.time[samples], position=traj.position[samples],
                        omega=traj.omega[samples], radius=traj.radius, geometry=traj.geometry)


def test_samples_sum_to_the_signal_and_leave_one_out_replicates_are_formable(traj):
    sims = simulate(traj, SEQ, case="all", roi="annulus", store_samples=True, progress=False)
    plain = simulate(traj, SEQ, case="all", roi="annulus", progress=False)
    for case, sig in sims.items():
        assert sig.samples.shape == (4, sig.n_voxel, sig.n_p)
        assert sig.s0_samples.shape == (4, sig.n_voxel)
        np.testing.assert_array_equal(sig.samples.sum(axis=0), sig.signal)
        np.testing.assert_array_equal(sig.s0_samples.sum(axis=0), sig.s0)
        scale = np.abs(plain[case].signal).max()
        np.testing.assert_allclose(sig.signal, plain[case].signal, rtol=0, atol=1e-12 * scale)
        assert plain[case].samples is None
    roi = "annulus"
    both = sims["both"]
    scale = np.abs(both.signal).max()
    # one sample alone, and all but one (the jackknife replicate), as independent runs
    alone = simulate(_subset(traj, [2]), SEQ, roi=roi, progress=False)
    np.testing.assert_allclose(both.samples[2], alone.signal, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(both.s0_samples[2], alone.s0, rtol=0, atol=1e-12 * scale)
    rest = simulate(_subset(traj, [0, 1, 3]), SEQ, roi=roi, progress=False)
    np.testing.assert_allclose(both.signal - both.samples[2], rest.signal, rtol=0,
                               atol=1e-12 * scale)
    np.testing.assert_allclose(both.s0 - both.s0_samples[2], rest.s0, rtol=0,
                               atol=1e-12 * scale)


def test_round_trip_and_validation(traj, tmp_path):
    sig = simulate(traj, SEQ, roi="annulus", store_samples=True, progress=False)
    path = write_signal(tmp_path / "s.h5", sig)
    back = read_signal(path)
    np.testing.assert_array_equal(back.samples, sig.samples)
    np.testing.assert_array_equal(back.s0_samples, sig.s0_samples)
    assert "samples" in back.attrs["samples"]
    bad = sig.samples.copy()
    bad[0, 0, 0] += 1.0
    with pytest.raises(InputError, match="samples that sum to signal"):
        sig.replace(samples=bad)
    with pytest.raises(InputError, match="samples"):
        sig.replace(samples=sig.samples[:, :-1])
    with pytest.raises(InputError, match="together"):
        sig.replace(s0_samples=None)
    with pytest.raises(InputError, match="complex"):
        sig.replace(samples=sig.samples.real)
    with pytest.raises(InputError, match="s0_samples"):
        PFGSignal(signal=sig.signal, p=sig.p, position=sig.position, s0=sig.s0,
                  samples=sig.samples, s0_samples=-sig.s0_samples)


def test_chunked_file_and_particle_split_merge_like_memory(traj, tmp_path):
    write_trajectories(tmp_path / "t.h5", traj)
    whole = simulate(traj, SEQ, roi="annulus", store_samples=True, progress=False)
    chunked = simulate_file(tmp_path / "t.h5", SEQ, roi="annulus", store_samples=True,
                            chunk_samples=3, chunk_particles=170, progress=False)
    scale = np.abs(whole.signal).max()
    np.testing.assert_allclose(chunked.samples, whole.samples, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(chunked.s0_samples, whole.s0_samples, rtol=0,
                               atol=1e-12 * scale)


def test_satellites_store_samples_too(traj):
    sig = simulate(_subset(traj, [0, 1]), SEQ, roi="annulus", method="satellites",
                   n_satellites=20, rng=3, store_samples=True, progress=False)
    np.testing.assert_array_equal(sig.samples.sum(axis=0), sig.signal)
    one = simulate(_subset(traj, [0]), SEQ, roi="annulus", method="satellites",
                   n_satellites=20, rng=3, progress=False)  # same streams for sample 0
    np.testing.assert_allclose(sig.samples[0], one.signal, rtol=0,
                               atol=1e-12 * np.abs(one.signal).max())


def test_noise_is_that_of_the_plain_run_split_into_independent_parts(traj):
    """signal has the same noise as without samples; its parts per sample are independent
    N(0, sigma^2 / n_sample) per channel (Monte Carlo: ~4 x 61 x 12 x 2 values, variance
    within 4 sqrt(2/n) = 10 %, correlation between samples within 4/sqrt(n))."""
    clean = simulate(traj, SEQ, roi="annulus", store_samples=True, progress=False)
    noisy = simulate(traj, SEQ, roi="annulus", store_samples=True, snr=50.0, rng=1,
                     progress=False)
    plain = simulate(traj, SEQ, roi="annulus", snr=50.0, rng=1, progress=False)
    np.testing.assert_allclose(noisy.signal, plain.signal, rtol=0,
                               atol=1e-12 * np.abs(plain.signal).max())
    np.testing.assert_array_equal(noisy.samples.sum(axis=0), noisy.signal)
    sigma = noisy.attrs["noise_sigma"]
    assert sigma == pytest.approx(clean.s0.max() / 50.0)
    parts = noisy.samples - clean.samples  # (4, n_voxel, n_p)
    flat = np.concatenate([parts.real.reshape(4, -1), parts.imag.reshape(4, -1)], axis=1)
    n = flat.size
    assert np.mean(flat**2) == pytest.approx(sigma**2 / 4, rel=4 * math.sqrt(2 / n))
    corr = np.corrcoef(flat)[np.triu_indices(4, 1)]
    assert np.all(np.abs(corr) < 4 / math.sqrt(flat.shape[1]))


def test_cli_stores_samples_by_default_and_not_with_the_flag(traj, tmp_path):
    src = write_trajectories(tmp_path / "t.h5", _subset(traj, [0, 1]))
    out, off = tmp_path / "a.h5", tmp_path / "b.h5"
    common = ["--roi", "annulus", "--steps", "8"]
    assert main(["simulate", str(src), "-o", str(out), *common]) == 0
    assert main(["simulate", str(src), "-o", str(off), "--no-samples", *common]) == 0
    assert read_signal(out).samples.shape[0] == 2
    assert read_signal(off).samples is None


def test_store_samples_must_be_a_bool(traj):
    with pytest.raises(InputError, match="store_samples"):
        simulate(traj, SEQ, roi="annulus", store_samples="yes", progress=False)
