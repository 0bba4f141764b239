"""`granmri average` and `granmri import-dump` end to end; one-line exit-2 errors, no output."""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest

from granmri_core.cli import main
from granmri_core.formats.hdf5 import Geometry, Trajectories, write_trajectories
from granmri_core.processing.decompose import read_translational_profile

COUETTE = Geometry("couette", inner_radius=0.016, outer_radius=0.02365)
T = 4.5e-3


def _couette_file(tmp_path, rng, n=600, n_sample=3):
    """Particles sheared azimuthally (rate falls off from the inner wall) with noise."""
    r = rng.uniform(0.0163, 0.0233, (n_sample, n))
    th = rng.uniform(0, 2 * np.pi, (n_sample, n))
    z = rng.uniform(0, 3e-3, (n_sample, n))
    speed = 0.041 * np.exp(-(r - 0.016) / 1.5e-3) + rng.normal(0, 2e-3, r.shape)
    th1 = th + speed / r * T
    start = np.stack([r * np.cos(th), r * np.sin(th), z], -1)
    end = np.stack([r * np.cos(th1), r * np.sin(th1), z], -1)
    pos = np.stack([start, end], axis=1)
    om = rng.normal(0, 20.0, pos.shape)
    traj = Trajectories(time=np.tile([0.0, T], (n_sample, 1)), position=pos, omega=om,
                        radius=np.full(n, 3e-4), geometry=COUETTE,
                        fixed=np.zeros(n, bool), attrs={"box_height_m": 3e-3})
    return write_trajectories(tmp_path / "t.h5", traj)


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_average_writes_csv_and_sidecar(tmp_path, capsys):
    path = _couette_file(tmp_path, np.random.default_rng(0))
    out = tmp_path / "dem.csv"
    code, stdout, err = _run(capsys, "average", path, "-o", out, "--roi", "annulus",
                             "--voxel-mm", "0.5")
    assert code == 0 and err == "" and "wrote" in stdout
    df = pd.read_csv(out)
    assert len(df) == math.ceil(7.65 / 0.5)
    for col in ("position_mm", "n_particles_eff", "volume_fraction", "velocity_mm_per_s",
                "variance_mm2_per_s2", "variance_err_mm2_per_s2", "omega_y_variance_rad2_per_s2",
                "omega_z_variance_rad2_per_s2", "omega_variance_rad2_per_s2",
                "omega_variance_err_rad2_per_s2", "rotational_variance_mm2_per_s2", "flag"):
        assert col in df.columns
    # the imposed speed profile, within the spread of a 0.5 mm voxel
    ok = df["flag"] == "ok"
    want = 41 * np.exp(-df["position_mm"][ok] / 1.5)
    assert np.all(np.abs(df["velocity_mm_per_s"][ok] - want) < 0.15 * want + 1.0)
    meta = json.loads((tmp_path / "dem.csv.json").read_text())
    assert meta["roi"] == "annulus" and meta["height_source"].startswith("trajectory attribute")
    assert meta["include_fixed"] is False


def test_finite_only_output_feeds_process_translational(tmp_path, capsys):
    path = _couette_file(tmp_path, np.random.default_rng(1))
    out = tmp_path / "dem.csv"
    code, _, err = _run(capsys, "average", path, "-o", out, "--finite-only")
    assert code == 0 and err == ""
    prof = read_translational_profile(out)
    df = pd.read_csv(out).sort_values("position_mm")
    assert np.all(df["flag"].str.startswith(("ok", "zero")))
    # the spin-resolved (MRI-consistent) kappa2_translational is what process subtracts
    spin = df.dropna(subset=["kappa2_translational_mm2_per_s2",
                             "kappa2_translational_err_mm2_per_s2"])
    np.testing.assert_allclose(prof.variance, spin["kappa2_translational_mm2_per_s2"] * 1e-6,
                               rtol=1e-9)
    np.testing.assert_allclose(prof.position, spin["position_mm"] * 1e-3, rtol=1e-12)
    assert prof.definition.startswith("spin-resolved")
    assert "finite only" in json.loads((tmp_path / "dem.csv.json").read_text())["rows"]


@pytest.mark.parametrize("argv,match", [
    (["missing.h5"], "file = 'not found'"),
    (["t.h5", "--roi", "box"], "roi = 'box'"),
    (["t.h5", "--voxel-mm", "-1"], "voxel_size"),
])
def test_average_errors_are_one_line_and_leave_no_output(tmp_path, capsys, argv, match):
    _couette_file(tmp_path, np.random.default_rng(2), n=50, n_sample=1)
    argv = [str(tmp_path / argv[0])] + argv[1:]
    code, stdout, err = _run(capsys, "average", *argv, "-o", tmp_path / "dem.csv")
    assert code == 2 and stdout == ""
    assert err.count("\n") == 1 and match in err and err.startswith("granmri average: error:")
    assert not (tmp_path / "dem.csv").exists() and not (tmp_path / "dem.csv.json").exists()


def _dump(path, steps, pos, omega, radius):
    with open(path, "w") as fh:
        for k, step in enumerate(steps):
            fh.write(f"ITEM: TIMESTEP\n{step}\nITEM: NUMBER OF ATOMS\n{pos.shape[1]}\n"
                     "ITEM: BOX BOUNDS ff ff pp\n-0.024 0.024\n-0.024 0.024\n0 0.003\n"
                     "ITEM: ATOMS id type x y z omegax omegay omegaz radius\n")
            for i in range(pos.shape[1]):
                values = [*pos[k, i], *omega[k, i], radius[i]]
                fh.write(f"{i + 1} 1 " + " ".join(repr(float(v)) for v in values) + "\n")


def test_import_dump_then_average(tmp_path, capsys):
    rng = np.random.default_rng(3)
    n, omega_wall = 300, 2.0
    steps = np.r_[np.arange(0, 4501, 500), np.arange(100_000, 104_501, 500)]
    t = steps * 1e-6
    r = rng.uniform(0.0164, 0.0232, n)
    th = rng.uniform(0, 2 * np.pi, n)[None, :] + omega_wall * t[:, None]
    pos = np.stack([r * np.cos(th), r * np.sin(th), np.broadcast_to(rng.uniform(0, 3e-3, n),
                                                                    th.shape)], -1)
    om = np.zeros_like(pos)
    _dump(tmp_path / "a.dump", steps, pos, om, np.full(n, 3e-4))
    code, stdout, err = _run(capsys, "import-dump", tmp_path / "a.dump", "-o", tmp_path / "t.h5",
                             "--window-ms", "4.5", "--geometry", "couette", "--inner-radius-mm",
                             "16", "--outer-radius-mm", "23.65", "--no-fixed-detection")
    assert code == 0 and err == "" and "2 window(s) x 10 frames x 300 particles" in stdout
    code, _, err = _run(capsys, "average", tmp_path / "t.h5", "-o", tmp_path / "dem.csv",
                        "--roi", "annulus")
    assert code == 0
    df = pd.read_csv(tmp_path / "dem.csv")
    # rigid rotation: every particle's chord velocity r sin(omega T) / T, r = R_i + q (away from
    # the ends of the particle range, where a voxel's weights are one-sided)
    used = (df["position_mm"] > 1.0) & (df["position_mm"] < 6.5)
    want = (16 + df["position_mm"][used]) * math.sin(omega_wall * T) / T
    np.testing.assert_allclose(df["velocity_mm_per_s"][used], want, rtol=0.01)


@pytest.mark.parametrize("extra,match", [
    (["--geometry", "couette", "--inner-radius-mm", "16"], "both radii"),
    (["--geometry", "box", "--box-min-mm", "0", "0", "0"], "both corners"),
    (["--geometry", "couette", "--inner-radius-mm", "16", "--outer-radius-mm", "12"],
     "inner_radius_m < outer_radius_m"),
])
def test_import_dump_argument_errors(tmp_path, capsys, extra, match):
    _dump(tmp_path / "a.dump", [0, 4500], np.zeros((2, 1, 3)) + 0.02, np.zeros((2, 1, 3)), [3e-4])
    code, stdout, err = _run(capsys, "import-dump", tmp_path / "a.dump", "-o", tmp_path / "t.h5",
                             "--window-ms", "4.5", *extra)
    assert code == 2 and stdout == "" and err.count("\n") == 1 and match in err
    assert not (tmp_path / "t.h5").exists()


def test_import_dump_file_errors_are_one_line(tmp_path, capsys):
    _dump(tmp_path / "a.dump", [0, 500, 400], np.zeros((3, 2, 3)) + 0.02, np.zeros((3, 2, 3)),
          [3e-4, 3e-4])
    code, stdout, err = _run(capsys, "import-dump", tmp_path / "a.dump", "-o", tmp_path / "t.h5",
                             "--window-ms", "1", "--geometry", "couette", "--inner-radius-mm",
                             "16", "--outer-radius-mm", "23.65")
    assert code == 2 and stdout == "" and err.count("\n") == 1
    assert "a.dump:23: ITEM: TIMESTEP = 400" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.dump"]
