"""`granmri synth` and `granmri simulate` on the command line."""

from __future__ import annotations

import numpy as np
import pytest

from granmri_core.cli import main
from granmri_core.cli.simulate import case_paths
from granmri_core.formats.hdf5 import read_signal, read_trajectories
from granmri_core.signal import models


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("cli") / "scene.h5"
    assert main(["synth", "idealised", "-o", str(path), "--particles", "3000",
                 "--variance-mm2", "5", "--omega-var", "500", "--seed", "7"]) == 0
    return path


def test_synth_writes_the_scene(scene_file):
    trj = read_trajectories(scene_file)
    assert trj.n_particle == 3000 and trj.n_frame == 46 and trj.geometry.kind == "box"
    assert trj.attrs["variance_m2_per_s2"] == pytest.approx(5e-6)
    assert trj.attrs["omega_var_z_rad2_per_s2"] == 500.0 and trj.attrs["seed"] == 7


def test_simulate_all_cases_and_compare_with_model(scene_file, tmp_path, capsys):
    out = tmp_path / "sig.h5"
    assert main(["simulate", str(scene_file), "-o", str(out), "--case", "all",
                 "--voxel-mm", "1"]) == 0
    paths = case_paths(out)
    assert [p.name for p in paths.values()] == ["sig_translation.h5", "sig_rotation.h5",
                                                "sig_both.h5"]
    assert "wrote" in capsys.readouterr().out
    both = read_signal(paths["both"])
    assert both.attrs["case"] == "both" and both.attrs["method"] == "exact"
    assert both.attrs["voxel_size_m"] == pytest.approx(1e-3)
    assert both.attrs["trajectory_file"] == str(scene_file)
    total = both.signal.sum(axis=0) / both.s0.sum()
    model = models.signal(both.p, 0.0, 5e-6, 0.3e-3, 500.0)
    assert np.abs(total - model).max() < 5 / np.sqrt(3000)  # mean of unit-bounded values
    trans = read_signal(paths["translation"])
    np.testing.assert_allclose(trans.s0, both.s0)


@pytest.mark.parametrize("error, code", [(OSError(28, "No space left on device"), 1),
                                         (KeyboardInterrupt(), 130)], ids=["disk-full", "ctrl-c"])
def test_simulate_all_writes_its_three_files_as_one_set(scene_file, tmp_path, monkeypatch,
                                                         error, code):
    """A failure while writing the third file leaves the previous set untouched, no temp."""
    from granmri_core.formats import hdf5

    out = tmp_path / "sig.h5"
    argv = ["simulate", str(scene_file), "-o", str(out), "--case", "all", "--voxel-mm", "2",
            "--steps", "8"]
    assert main(argv) == 0
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    assert sorted(before) == sorted(p.name for p in case_paths(out).values())
    real, calls = hdf5.write_signal, []

    def third_fails(path, sig):
        calls.append(path)
        if len(calls) == 3:
            raise error
        return real(path, sig)

    monkeypatch.setattr(hdf5, "write_signal", third_fails)
    assert main([*argv, "--seed", "1", "--snr", "20"]) == code  # different contents
    assert len(calls) == 3
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before
    monkeypatch.undo()
    for p in case_paths(out).values():
        p.unlink()
    monkeypatch.setattr(hdf5, "write_signal", third_fails)
    calls.clear()
    assert main(argv) == code
    assert list(tmp_path.iterdir()) == []  # none of the three, no temporary file


def test_simulate_satellites_sequence_and_noise(scene_file, tmp_path):
    out = tmp_path / "sat.h5"
    assert main(["simulate", str(scene_file), "-o", str(out), "--method", "satellites",
                 "--satellites", "20", "--case", "rotation", "--snr", "30", "--seed", "2",
                 "--delta-ms", "0.8", "--Delta-ms", "3", "--g-max", "0.2", "--steps", "16"]) == 0
    sig = read_signal(out)
    assert sig.n_p == 16 and sig.attrs["n_satellites"] == 20 and sig.attrs["seed"] == 2
    assert sig.attrs["delta_s"] == pytest.approx(0.8e-3) and sig.attrs["g_max"] == 0.2
    assert np.max(np.abs(sig.p)) == pytest.approx(models.GAMMA_PROTON * 0.2 * 0.8e-3 * 3e-3)
    assert sig.attrs["noise_sigma"] == pytest.approx(sig.s0.max() / 30)


@pytest.mark.parametrize("extra, match", [
    (["--snr", "-1"], "--snr"), (["--satellites", "2.5"], "--satellites"),
    (["--steps", "2"], "n_steps"), (["--Delta-ms", "0.5"], "Delta"),
    (["--voxel-mm", "abc"], "--voxel-mm"), (["--seed", "x"], "--seed"),
    (["--quad-nodes", "7"], "--quad-nodes"), (["--roi", "paper"], "roi"),
])
def test_simulate_bad_input_exits_2_with_one_line(scene_file, tmp_path, capsys, extra, match):
    out = tmp_path / "bad.h5"
    assert main(["simulate", str(scene_file), "-o", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err and err.startswith("granmri simulate")
    assert not out.exists()


def test_simulate_missing_or_wrong_files_exit_2(scene_file, tmp_path, capsys):
    assert main(["simulate", str(tmp_path / "none.h5"), "-o", str(tmp_path / "x.h5")]) == 2
    assert "not found" in capsys.readouterr().err
    sig = tmp_path / "s.h5"
    assert main(["simulate", str(scene_file), "-o", str(sig), "--steps", "5"]) == 0
    assert main(["simulate", str(sig), "-o", str(tmp_path / "y.h5")]) == 2  # a signal file
    assert "granmri_kind" in capsys.readouterr().err
    assert main(["simulate", str(scene_file), "-o", str(scene_file)]) == 2
    assert main(["simulate", str(scene_file), "-o", str(tmp_path / "no" / "x.h5")]) == 2


@pytest.mark.parametrize("extra, match", [
    (["--particles", "0"], "--particles"), (["--variance-mm2", "-2"], "--variance-mm2"),
    (["--radius-mm", "nan"], "--radius-mm"), (["--box-mm", "0.1"], "box_size"),
])
def test_synth_bad_input(tmp_path, capsys, extra, match):
    out = tmp_path / "scene.h5"
    assert main(["synth", "idealised", "-o", str(out), *extra]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and match in err
    assert not out.exists()


def test_synth_temperature_flag(tmp_path):
    path = tmp_path / "hot.h5"
    assert main(["synth", "idealised", "-o", str(path), "--particles", "50",
                 "--variance-mm2", "5", "--temperature-log-sd", "0.7", "--seed", "1"]) == 0
    trj = read_trajectories(path)
    assert trj.attrs["temperature_log_sd"] == pytest.approx(0.7)
    assert main(["synth", "idealised", "-o", str(tmp_path / "x.h5"),
                 "--temperature-log-sd", "-1"]) == 2
