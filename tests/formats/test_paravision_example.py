"""The bundled ParaVision-style scan folder of the d060 synthetic experiment."""

from __future__ import annotations

import runpy

import numpy as np
import pytest
from conftest import EXAMPLES, digest

from granmri_core.cli import main
from granmri_core.formats.hdf5 import read_signal

pytest.importorskip("brukerapi")

SCENE = EXAMPLES / "d060_U41_mu05"
SCAN = SCENE / "paravision_scan"
FLAGS = ["--grad-param", "GranEncGrad", "--grad-units", "mT/m", "--delta-param", "GranDelta",
         "--Delta-param", "GranDELTA", "--particle-radius-mm", "0.3"]


def test_small_and_reproducible(tmp_path):
    assert sum(f.stat().st_size for f in SCAN.iterdir()) < 1.5e6
    script = runpy.run_path(str(EXAMPLES / "make_paravision_example.py"))
    again = script["main"](tmp_path / "scan")
    assert {f.name: digest(f) for f in again.iterdir()} == \
        {f.name: digest(f) for f in SCAN.iterdir()}


def test_imports_back_to_the_experiment(tmp_path):
    before = {f.name: digest(f) for f in SCAN.iterdir()}
    out = tmp_path / "signal.h5"
    assert main(["import-signal", str(SCAN), "-o", str(out), *FLAGS]) == 0
    got, ref = read_signal(out), read_signal(SCENE / "experiment.h5")
    # float32 words: rounding of k-space values up to ~61 x max|S|, spread back by the 1/N FFT
    np.testing.assert_allclose(got.signal, ref.signal, rtol=0, atol=1e-6 * np.abs(ref.signal).max())
    np.testing.assert_allclose(got.p, ref.p, rtol=1e-12)
    np.testing.assert_allclose(got.position[:-1], ref.position[:-1], rtol=0, atol=1e-12)
    # the uniform pixel grid: the partial last voxel at the outer wall sits at its pixel centre
    assert got.position[-1] == pytest.approx(ref.position[-2] + 127e-6, abs=1e-12)
    assert got.attrs["delta_s"] == ref.attrs["delta_s"]
    assert got.attrs["Delta_s"] == ref.attrs["Delta_s"]
    assert got.attrs["implied_g_max_T_per_m"] == pytest.approx(0.34, rel=1e-9)
    assert {f.name: digest(f) for f in SCAN.iterdir()} == before


def test_process_of_the_scan_is_process_of_the_experiment(tmp_path):
    from granmri_core.processing.process import process

    out = tmp_path / "signal.h5"
    assert main(["import-signal", str(SCAN), "-o", str(out), *FLAGS]) == 0
    # an instrument records no p = 0 signal: compare with the experiment without its s0. p is
    # equal to 1e-12 (test above) but not bitwise, and the automatic window of process() takes
    # |p| <= p_max, which splits a +-p pair that differs by an ulp: give both the same p.
    ref_sig = read_signal(SCENE / "experiment.h5").replace(s0=None)
    # nor the noise the synthetic acquisition recorded: both sides estimate it from the data
    ref_sig = ref_sig.replace(attrs={k: v for k, v in ref_sig.attrs.items() if k != "noise_sigma"})
    got = process(read_signal(out).replace(p=ref_sig.p))
    ref = process(ref_sig)
    # flags are thresholds (e.g. nonlinear_phase: a cubic phase term beyond 3 sd): float32
    # rounding may tip a voxel that sits on one
    assert np.sum(got.flag != ref.flag) <= 2
    ok = np.isfinite(ref.velocity_err) & np.isfinite(ref.variance_err) & (got.flag == ref.flag)
    assert ok.sum() > 50
    # float32 rounding of the raw words moves the results by far less than their error bars
    assert np.all(np.abs(got.velocity - ref.velocity)[ok] < 0.01 * ref.velocity_err[ok])
    assert np.all(np.abs(got.variance - ref.variance)[ok] < 0.01 * ref.variance_err[ok])
