"""The bundled example data load through the public readers and process as expected."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from granmri_core.dem.average import average
from granmri_core.formats.hdf5 import read_signal, read_trajectories
from granmri_core.processing.decompose import read_translational_profile
from granmri_core.processing.process import process, read_profile_csv
from granmri_core.simulation.simulate import simulate

ROOT = Path(__file__).resolve().parents[1] / "example_experiments"
SCENES = sorted(p for p in ROOT.iterdir() if (p / "provenance.json").is_file())
SIGNALS = ("experiment", "simulated_translation", "simulated_rotation", "simulated_both")


def test_examples_present_and_small():
    assert len(SCENES) >= 2
    total = sum(f.stat().st_size for f in ROOT.rglob("*") if f.is_file())
    assert total <= 40 * 2**20
    for scene in SCENES:
        assert (scene / "trajectories_trimmed.h5").stat().st_size <= 10 * 2**20


@pytest.mark.parametrize("scene", SCENES, ids=lambda p: p.name)
def test_every_shipped_file_reads(scene):
    prov = json.loads((scene / "provenance.json").read_text())
    for name in SIGNALS:
        sig = read_signal(scene / f"{name}.h5")
        assert sig.n_p == 64 and not np.any(sig.p == 0)
    exp = read_signal(scene / "experiment.h5")
    assert exp.attrs["source"] == "experiment"
    assert exp.attrs["description"].startswith("SYNTHETIC")
    assert read_signal(scene / "simulated_both.h5").attrs["source"] == "simulation"
    read_translational_profile(scene / "dem_profile.csv")
    for name in SIGNALS[:1] + ("translation", "rotation", "both"):
        read_profile_csv(scene / f"profile_{name}.csv")
    traj = read_trajectories(scene / "trajectories_trimmed.h5")
    assert traj.n_frame == 46 and traj.geometry.kind == "couette"
    assert prov["roi"] == "annulus"


@pytest.mark.parametrize("scene", SCENES, ids=lambda p: p.name)
def test_experiment_wall_voxel_moves_with_the_wall(scene):
    """Glued inner-wall spheres spin with the wall: voxel 0 moves at Omega (R_i + y_0)."""
    prov = json.loads((scene / "provenance.json").read_text())
    params = prov["dem"]["parameters"]
    omega_wall = params["vwall"] / params["Ri"]
    prof = process(read_signal(scene / "experiment.h5"))
    expected = omega_wall * (params["Ri"] + prof.position[0])
    assert prof.velocity[0] == pytest.approx(expected, rel=5e-3)
    # sheared bed: the velocity falls across the gap, the variance peaks near the inner wall
    assert prof.velocity[-5] < 0.05 * prof.velocity[0]
    peak = np.nanargmax(np.where(prof.flag == "ok", prof.variance, np.nan))
    assert prof.position[peak] < 3e-3


@pytest.mark.parametrize("scene", SCENES, ids=lambda p: p.name)
def test_trimmed_trajectories_simulate_and_average(scene):
    traj = read_trajectories(scene / "trajectories_trimmed.h5", samples=slice(0, 2))
    dem = average(traj, roi="paper")
    sim = simulate(traj, case="translation", roi="paper")
    assert sim.n_voxel == dem.position.size
    # both weight spheres by their exact volume in each voxel: s0 is the sum of dem's fractions
    ok = np.isfinite(dem.velocity) & (dem.n_eff > 5)
    prof = process(sim)
    good = ok & (prof.flag == "ok")
    assert good.sum() > 10
    err = np.hypot(prof.velocity_err[good], dem.velocity_err[good])
    z = (prof.velocity[good] - dem.velocity[good]) / err
    assert np.median(np.abs(z)) < 3
