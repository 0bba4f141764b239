"""Noise estimation of prepare_signal on mixture voxels (audit item: the imaginary part absorbs
a mixture's non-linear phase and counts it as noise)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import EXAMPLES

from granmri_core import process
from granmri_core.formats.hdf5 import PFGSignal, read_signal
from granmri_core.processing.prepare import MIN_NOISE_PAIRS, pair_noise, prepare_signal

P = np.linspace(-330.0, 330.0, 64)  # the bundled experiment's grid: symmetric, misses p = 0


def mixture(p, n_voxel, rng, *, glued=0.3, v=0.04, var=60e-6, phase=0.9):
    """Glued grains at rest + free grains moving at v: exact signal, phase non-linear in p."""
    gen = np.random.default_rng(rng)
    vv = v * gen.uniform(0.5, 1.5, n_voxel)[:, None]
    s = glued + (1 - glued) * np.exp(1j * p * vv - 0.5 * p**2 * var)
    return 1000.0 * s * np.exp(1j * phase)


def test_pair_estimate_is_unbiased_on_mixtures_where_the_imaginary_part_is_not():
    sigma, n_vox = 2.0, 400
    gen = np.random.default_rng(5)
    clean = mixture(P, n_vox, 1)
    noisy = clean + sigma * (gen.standard_normal(clean.shape)
                             + 1j * gen.standard_normal(clean.shape))
    prep = prepare_signal(P, noisy)
    assert "Hermitian" in prep.noise_method and prep.noise_dof == 63
    # E[sigma_hat^2] = sigma^2; over 400 voxels of 63 dof the mean has a relative sd of 0.9 %
    assert np.mean(prep.sigma**2) / sigma**2 == pytest.approx(1.0, abs=0.04)
    # the one-sided grid (no -p) falls back to the imaginary part, which counts the
    # mixture's phase as noise
    half = P > 0
    old = prepare_signal(P[half], noisy[:, half])
    assert "imaginary part" in old.noise_method and old.noise_dof == half.sum() - 2
    assert np.median(old.sigma) > 3 * sigma


def test_pair_estimate_weights_repeated_scans():
    # p = +-100 scanned 3 times (a mean of 3 scans has a third of the variance)
    gen = np.random.default_rng(2)
    p = np.r_[P, [100.0] * 3, [-100.0] * 3]
    sigma = 1.5
    clean = mixture(p, 300, 3)
    noisy = clean + sigma * (gen.standard_normal(clean.shape)
                             + 1j * gen.standard_normal(clean.shape))
    prep = prepare_signal(p, noisy)
    assert prep.mult.max() == 3
    assert np.mean(prep.sigma**2) / sigma**2 == pytest.approx(1.0, abs=0.05)


@pytest.mark.parametrize("case", ["translation", "rotation", "both"])
@pytest.mark.parametrize("scene", ["d060_U41_mu05", "d044_U17_mu01"])
def test_noise_free_bundled_files_estimate_no_noise(scene, case):
    # the file records noise_sigma = 0; without it (as for an instrument file) the estimate
    # must still find none: <= 1e-6 of S0 (audit: 0.2-11 % from the imaginary part)
    sig = read_signal(EXAMPLES / scene / f"simulated_{case}.h5")
    prep = prepare_signal(sig.p, sig.signal)
    full = sig.s0 > 0.05 * sig.s0.max()
    assert np.all(prep.sigma[full] <= 1e-6 * sig.s0[full])


def test_process_of_an_unrecorded_noise_file_uses_the_pair_estimate():
    sig = read_signal(EXAMPLES / "d060_U41_mu05" / "experiment.h5")
    recorded = np.asarray(sig.attrs["noise_sigma"])
    attrs = {k: v for k, v in sig.attrs.items() if k != "noise_sigma"}
    bare = PFGSignal(signal=sig.signal, p=sig.p, position=sig.position, s0=sig.s0, attrs=attrs)
    prof = process(bare)
    assert "Hermitian" in prof.settings["noise_method"]
    assert np.median(prof.noise_sigma) / np.median(recorded) == pytest.approx(1.0, abs=0.05)


def test_too_few_pairs_returns_none():
    p = np.r_[-np.arange(1, MIN_NOISE_PAIRS) * 10.0, np.arange(1, 20) * 10.0]
    sigma, dof = pair_noise(np.sort(p), np.ones(p.size, dtype=int),
                            np.ones((2, p.size), dtype=complex))
    assert sigma is None and dof is None
