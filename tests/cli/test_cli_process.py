"""`granmri process`: outputs, and one-line exit-2 errors without partial output."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from granmri_core.cli import main
from granmri_core.formats.hdf5 import PFGSignal, write_signal
from granmri_core.signal import models

P64 = np.linspace(-318.0, 318.0, 64)
R = 0.22e-3


def _signal(tmp_path, name="sig.h5", w=800.0, attrs=None, seed=0):
    rng = np.random.default_rng(seed)
    n = 8
    pos = np.linspace(0.2e-3, 3e-3, n)
    var = np.linspace(3e-5, 5e-6, n)
    s = models.signal(P64, 0.041 * np.exp(-pos / 1e-3)[:, None], var[:, None], R, w) * 50
    s = s + rng.normal(size=s.shape) + 1j * rng.normal(size=s.shape)
    path = tmp_path / name
    write_signal(path, PFGSignal(signal=s, p=P64, position=pos,
                                 attrs=attrs if attrs is not None else {"particle_radius_m": R}))
    return path, pos, var


def _run(capsys, *argv):
    code = main(["process", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_default_run_writes_csv_and_sidecar(tmp_path, capsys):
    sig, pos, _ = _signal(tmp_path)
    out = tmp_path / "prof.csv"
    code, stdout, err = _run(capsys, sig, "-o", out, "--model", "gaussian")
    assert code == 0 and err == ""
    assert "wrote" in stdout
    df = pd.read_csv(out)
    for col in ("position_mm", "velocity_mm_per_s", "velocity_err_mm_per_s",
                "variance_mm2_per_s2", "variance_err_mm2_per_s2", "p_max_s_per_m",
                "n_points", "flag"):
        assert col in df.columns
    assert np.allclose(df["position_mm"], pos * 1e3)
    settings = json.loads((tmp_path / "prof.csv.json").read_text())
    assert settings["model"] == "gaussian" and settings["source"] == str(sig)
    assert settings["window_rule"].startswith("auto")


def test_rotation_with_translational_csv_and_radius_from_attrs(tmp_path, capsys):
    sig, pos, var = _signal(tmp_path)
    tcsv = tmp_path / "avg.csv"
    pd.DataFrame({"position_mm": pos * 1e3, "variance_mm2_per_s2": var * 1e6,
                  "variance_err_mm2_per_s2": np.full(len(pos), 0.05)}).to_csv(tcsv, index=False)
    out = tmp_path / "rot.csv"
    code, _, err = _run(capsys, sig, "-o", out, "--model", "rotation", "--translational", tcsv,
                        "--p-max", "250")
    assert code == 0, err
    df = pd.read_csv(out)
    assert {"omega_variance_rad2_per_s2", "omega_variance_err_rad2_per_s2",
            "rotational_variance_mm2_per_s2", "rotational_variance_err_mm2_per_s2"} <= set(df)
    z = (df["omega_variance_rad2_per_s2"] - 800.0) / df["omega_variance_err_rad2_per_s2"]
    assert np.all(np.abs(z) < 5)
    assert (df["p_max_s_per_m"] == 250).all()


def test_joint_and_magnitude_and_translational_signal(tmp_path, capsys):
    sig, _, _ = _signal(tmp_path, w=1500.0)
    code, _, err = _run(capsys, sig, "-o", tmp_path / "j.csv", "--model", "rotation", "--joint",
                        "--radius-mm", "0.22", "--fit-on", "magnitude")
    assert code == 0, err
    assert "u_omega_correlation" in pd.read_csv(tmp_path / "j.csv").columns
    trans, _, _ = _signal(tmp_path, "trans.h5", w=0.0, seed=1)
    code, _, err = _run(capsys, sig, "-o", tmp_path / "r.csv", "--translational", trans,
                        "--model", "gaussian")
    assert code == 0, err
    assert "ratio" in json.loads((tmp_path / "r.csv.json").read_text())["decomposition"]
    # the default (cumulant) decomposes second cumulants, with the cross term stated
    code, _, err = _run(capsys, sig, "-o", tmp_path / "c.csv", "--translational", trans)
    assert code == 0, err
    settings = json.loads((tmp_path / "c.csv.json").read_text())
    assert settings["model"] == "cumulant"
    assert "second cumulants" in settings["decomposition"]
    assert "cross term" in settings["decomposition"]
    cols = pd.read_csv(tmp_path / "c.csv").columns
    assert {"kurtosis", "kurtosis_err", "cumulant_order",
            "variance_truncation_err_mm2_per_s2"} <= set(cols)


def _bad_h5(tmp_path):
    path = tmp_path / "bad.h5"
    path.write_bytes(b"not an hdf5 file")
    return path


@pytest.mark.parametrize("case", ["missing", "not_hdf5", "p_max_text", "p_max_negative",
                                  "p_max_nan", "no_radius", "joint_gaussian", "bad_csv",
                                  "no_dir", "noise_text"])
def test_bad_input_exit_2_one_line_no_output(tmp_path, capsys, case):
    sig, _, _ = _signal(tmp_path, attrs={})
    out = tmp_path / "out.csv"
    args = {
        "missing": [tmp_path / "none.h5", "-o", out],
        "not_hdf5": [_bad_h5(tmp_path), "-o", out],
        "p_max_text": [sig, "-o", out, "--p-max", "abc"],
        "p_max_negative": [sig, "-o", out, "--p-max", "-5"],
        "p_max_nan": [sig, "-o", out, "--p-max", "nan"],
        "no_radius": [sig, "-o", out, "--model", "rotation"],
        "joint_gaussian": [sig, "-o", out, "--joint"],
        "bad_csv": [sig, "-o", out, "--radius-mm", "0.2", "--translational",
                    _write(tmp_path / "t.csv", "a,b\n1,2\n")],
        "no_dir": [sig, "-o", tmp_path / "missing_dir" / "out.csv"],
        "noise_text": [sig, "-o", out, "--noise-sigma", "loud"],
    }[case]
    code, stdout, err = _run(capsys, *args)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and err.startswith("granmri process: error:")
    assert stdout == ""
    assert not out.exists() and not (tmp_path / "out.csv.json").exists()
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())


def _write(path, text):
    path.write_text(text)
    return path
