"""`granmri compare` on the command line."""

from __future__ import annotations

import dataclasses

import pytest
from conftest import EXAMPLES, digest

from granmri_core.cli import main
from granmri_core.compare import COMPARISON_COLUMNS
from granmri_core.formats.hdf5 import PFGSignal, read_signal, read_trajectories, write_signal
from granmri_core.formats.tables import read_table
from granmri_core.geometry.roi import make_roi, particle_z_range
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.simulate import simulate

D060 = EXAMPLES / "d060_U41_mu05"
D044 = EXAMPLES / "d044_U17_mu01"


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    """d060 trimmed, paper ROI, 12 voxels (0-1.5 mm), 24 p steps, SNR 100."""
    traj = read_trajectories(D060 / "trajectories_trimmed.h5")
    roi = make_roi(traj.geometry, "paper", 127e-6, z_range=particle_z_range(traj.position))
    roi = dataclasses.replace(roi, edges=roi.edges[:13])
    exp = simulate(traj, Sequence.bipolar(delta=1e-3, Delta=3e-3, g_max=0.34, n_steps=24),
                   roi=roi, snr=100.0, rng=3)
    exp.attrs["source"] = "experiment"
    exp.attrs.pop("case", None)
    path = tmp_path_factory.mktemp("cli_compare") / "exp.h5"
    write_signal(path, exp)
    return path


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_compare_writes_table_residuals_and_plot(experiment, tmp_path, capsys):
    before = digest(experiment)
    out = tmp_path / "cmp.csv"
    code, stdout, err = _run(capsys, "compare", experiment, D044 / "trajectories_trimmed.h5",
                             D060, "-o", out, "--seed", "2")
    assert code == 0, err
    assert stdout.splitlines()[0].startswith("1. d060_U41_mu05: total chi2/dof")
    assert "simulate" in stdout and "average" in stdout and "process" in stdout
    table, sidecar = read_table(out, COMPARISON_COLUMNS)
    assert list(table["scene"]) == ["d060_U41_mu05", "trajectories_trimmed"]
    assert table["total_chi2_dof"][1] > 20 * table["total_chi2_dof"][0]
    assert sidecar["noise"] == "match" and sidecar["simulated_snr"] > 0
    assert (tmp_path / "cmp.residuals.json").is_file()
    assert (tmp_path / "cmp.png").read_bytes()[:4] == b"\x89PNG"
    assert digest(experiment) == before


def _bad(experiment, tmp_path, **attrs):
    exp = read_signal(experiment)
    position = attrs.pop("position", exp.position)
    path = tmp_path / "bad.h5"
    write_signal(path, PFGSignal(signal=exp.signal, p=exp.p, position=position,
                                 attrs={**exp.attrs, **attrs}))
    return path


@pytest.mark.parametrize("change, match", [
    ({"outer_radius_m": 0.030}, "different geometry"),
    ({"position": "shift"}, "field of view"),
])
def test_unmatchable_experiment_is_one_line_exit_2(experiment, tmp_path, capsys, change,
                                                     match):
    if change.get("position") == "shift":
        change = {"position": read_signal(experiment).position + 7e-3}
    bad = _bad(experiment, tmp_path, **change)
    out = tmp_path / "cmp.csv"
    code, stdout, err = _run(capsys, "compare", bad, D060, "-o", out)
    assert code == 2
    assert err.count("\n") == 1 and match in err
    assert not out.exists() and not (tmp_path / "cmp.png").exists()


def test_bad_scene_and_output(experiment, tmp_path, capsys):
    code, _, err = _run(capsys, "compare", experiment, tmp_path, "-o", tmp_path / "c.csv")
    assert code == 2 and "exactly one trajectory file" in err and err.count("\n") == 1
    code, _, err = _run(capsys, "compare", experiment, D060, "-o", experiment)
    assert code == 2 and "inputs are never modified" in err
