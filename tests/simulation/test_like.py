"""The acquisition of a signal file (granmri_core.simulation.like) and ``simulate --like``."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import EXAMPLES

from granmri_core.cli import main
from granmri_core.errors import InputError
from granmri_core.formats.hdf5 import (
    Geometry,
    PFGSignal,
    read_signal,
    read_trajectories,
    write_signal,
    write_trajectories,
)
from granmri_core.geometry.roi import make_roi
from granmri_core.simulation.like import acquisition_like, acquisition_like_files, like_attrs
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.simulate import simulate
from granmri_core.units import GAMMA_PROTON

COUETTE = Geometry("couette", inner_radius=0.016, outer_radius=0.02365)
VOXEL = 127e-6


def _measured(position, p, **attrs) -> PFGSignal:
    """A signal as an instrument import leaves it: p, positions, a few attributes."""
    sig = np.ones((len(position), len(p)), dtype=complex)
    return PFGSignal(signal=sig, p=np.asarray(p, float), position=np.asarray(position, float),
                     attrs={"source": "experiment", **attrs})


def test_bipolar_from_delta_and_Delta_only():
    # p = gamma * int g t dt = -gamma A delta Delta for the bipolar pair (SPEC section 1)
    p = np.array([250.0, 100.0, -30.0, 0.0, -260.0])
    sig = _measured([0.5 * VOXEL, 1.5 * VOXEL], p, delta_s=1e-3, Delta_s=3e-3, roi="annulus",
                    voxel_size_m=VOXEL)
    seq, roi = acquisition_like(sig, COUETTE)
    assert np.allclose(seq.amplitudes, -p / (GAMMA_PROTON * 1e-3 * 3e-3), rtol=1e-12)
    assert np.allclose(seq.p, p, rtol=0, atol=1e-9)
    assert (seq.delta, seq.Delta) == (1e-3, 3e-3)
    assert np.allclose(roi.edges, [0.0, VOXEL, 2 * VOXEL]) and roi.kind == "annulus"


def test_recorded_waveform_is_used_and_checked():
    seq0 = Sequence.bipolar(delta=1.2e-3, Delta=2.5e-3, g_max=0.3, n_steps=9)
    sig = _measured([0.5 * VOXEL], seq0.p, roi="annulus", voxel_size_m=VOXEL, **seq0.describe())
    seq, _ = acquisition_like(sig, COUETTE)
    assert np.array_equal(seq.amplitudes, seq0.amplitudes)
    assert np.array_equal(seq.times, seq0.times)
    bad = _measured([0.5 * VOXEL], seq0.p * 1.01, roi="annulus", voxel_size_m=VOXEL,
                    **seq0.describe())
    with pytest.raises(InputError, match="p values of the recorded gradient amplitudes"):
        acquisition_like(bad, COUETTE)


def test_cropped_and_offset_field_of_view():
    p = np.linspace(-200, 200, 5)
    full = make_roi(COUETTE, "annulus", VOXEL)
    # a contiguous run of the full grid, and a grid shifted by 40 um (not on granmri's grid)
    for centres in (full.centres[5:20], full.centres[:10] + 40e-6, full.centres[-4:]):
        sig = _measured(centres, p, delta_s=1e-3, Delta_s=3e-3, roi="annulus",
                        voxel_size_m=VOXEL)
        _, roi = acquisition_like(sig, COUETTE)
        assert np.allclose(roi.centres, centres, rtol=0, atol=1e-12)
        assert roi.edges[-1] <= 0.02365 - 0.016 + 1e-15
    # the last voxel cut at the outer wall is that of make_roi
    sig = _measured(full.centres, p, delta_s=1e-3, Delta_s=3e-3, roi="annulus")
    _, roi = acquisition_like(sig, COUETTE)
    assert np.allclose(roi.edges, full.edges, rtol=0, atol=1e-15)


@pytest.mark.parametrize("position, attrs, match", [
    ([1e-3, 9e-3], {}, "field of view"),
    ([-0.2e-3, 0.1e-3], {}, "field of view"),
    ([0.5e-3, 0.627e-3, 0.9e-3], {}, "apart"),
    ([0.5e-3], {"inner_radius_m": 0.015}, "different geometry"),
    ([0.5e-3], {"outer_radius_m": 0.025}, "different geometry"),
    ([0.5e-3], {"roi": None}, "attrs.roi"),
    ([0.5e-3], {"delta_s": None}, "attrs.delta_s"),
])
def test_unmatchable_acquisitions_are_input_errors(position, attrs, match):
    base = {"delta_s": 1e-3, "Delta_s": 3e-3, "roi": "annulus", "voxel_size_m": VOXEL}
    base.update(attrs)
    sig = _measured(position, [-100.0, 0.0, 100.0],
                    **{k: v for k, v in base.items() if v is not None})
    with pytest.raises(InputError, match=match):
        acquisition_like(sig, COUETTE)


def test_roi_argument_only_for_files_without_one():
    sig = _measured([0.5e-3], [-100.0, 0.0, 100.0], delta_s=1e-3, Delta_s=3e-3,
                    voxel_size_m=VOXEL)
    assert acquisition_like(sig, COUETTE, roi="annulus")[1].kind == "annulus"
    sig.attrs["roi"] = "annulus"
    with pytest.raises(InputError, match="recorded ROI"):
        acquisition_like(sig, COUETTE, roi="paper")
    with pytest.raises(InputError, match="z extent"):
        acquisition_like(dataclasses.replace(sig, attrs={**sig.attrs, "roi": "paper"}), COUETTE)


@pytest.fixture(scope="module")
def small_scene(tmp_path_factory):
    """Two samples of the bundled d060 trimmed trajectories."""
    traj = read_trajectories(EXAMPLES / "d060_U41_mu05" / "trajectories_trimmed.h5",
                             samples=slice(0, 2))
    path = tmp_path_factory.mktemp("like") / "traj.h5"
    write_trajectories(path, traj)
    return path, traj


def test_simulation_like_an_experiment_is_on_its_grid(small_scene, tmp_path):
    path, traj = small_scene
    roi = make_roi(traj.geometry, "paper", VOXEL, z_range=(traj.position[..., 2].min(),
                                                          traj.position[..., 2].max()))
    roi = dataclasses.replace(roi, edges=roi.edges[3:12])
    seq = Sequence.bipolar(delta=1e-3, Delta=3e-3, g_max=0.3, n_steps=12)
    exp = simulate(traj, seq, roi=roi)
    exp.attrs["source"] = "experiment"
    exp_path = tmp_path / "exp.h5"
    write_signal(exp_path, exp)
    seq2, roi2 = acquisition_like_files(exp_path, path)
    assert np.array_equal(seq2.amplitudes, seq.amplitudes)
    assert np.allclose(roi2.edges, roi.edges, rtol=0, atol=1e-15)
    assert roi2.z_center == pytest.approx(roi.z_center, abs=1e-12)
    # the same simulation: identical signal
    again = simulate(traj, seq2, roi=roi2)
    assert np.allclose(again.signal, exp.signal, rtol=1e-12, atol=1e-12)
    assert like_attrs(exp_path, roi2)["inner_radius_m"] == 0.016


def test_cli_simulate_like(small_scene, tmp_path, capsys):
    path, _ = small_scene
    exp = read_signal(EXAMPLES / "d060_U41_mu05" / "experiment.h5")
    exp_path = tmp_path / "exp.h5"
    # the trimmed trajectories hold the spheres near the paper bars: a paper-ROI acquisition
    crop = PFGSignal(signal=exp.signal[2:10], p=exp.p, position=exp.position[2:10],
                     attrs={**exp.attrs, "roi": "paper", "bar_width_m": 1e-3,
                            "bar_height_m": 1e-3})
    write_signal(exp_path, crop)
    out = tmp_path / "sim.h5"
    assert main(["simulate", str(path), "--like", str(exp_path), "-o", str(out)]) == 0
    sim = read_signal(out)
    assert np.allclose(sim.p, exp.p, rtol=0, atol=1e-9)
    assert np.allclose(sim.position, exp.position[2:10], rtol=0, atol=1e-12)
    assert sim.attrs["Delta_s"] == 3e-3 and sim.attrs["roi"] == "paper"
    assert sim.attrs["acquisition_like"] == str(exp_path)
    assert sim.attrs["inner_radius_m"] == 0.016
    capsys.readouterr()
    # a different R: one line, exit 2, nothing written
    bad = PFGSignal(signal=crop.signal, p=crop.p, position=crop.position,
                    attrs={**crop.attrs, "outer_radius_m": 0.030})
    write_signal(tmp_path / "bad.h5", bad)
    out2 = tmp_path / "sim2.h5"
    assert main(["simulate", str(path), "--like", str(tmp_path / "bad.h5"), "-o",
                 str(out2)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "different geometry" in err
    assert not out2.exists()


def test_trimmed_trajectories_need_the_paper_roi(small_scene, tmp_path):
    path, _ = small_scene
    # the bundled experiment is an annulus acquisition; the trimmed file only holds the
    # spheres near the paper bars
    with pytest.raises(InputError, match="trimmed to the spheres near the paper ROI"):
        acquisition_like_files(EXAMPLES / "d060_U41_mu05" / "experiment.h5", path)
