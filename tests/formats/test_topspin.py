"""Tests of granmri_core.formats.topspin: TopSpin folders written with nmrglue's writer (FIDs
padded by hand to 1024-byte blocks), k-space from the signal equation (instrument_writer)."""

from __future__ import annotations

import re

import numpy as np
import pytest
from conftest import digest
from instrument_writer import write_topspin

from granmri_core.cli import main
from granmri_core.errors import FileFormatError, InputError
from granmri_core.formats.hdf5 import read_signal
from granmri_core.formats.lab_exports import detect_format
from granmri_core.formats.topspin import read_topspin
from granmri_core.processing.process import process
from granmri_core.signal.models import GAMMA_PROTON
from granmri_core.signal.models import signal as model_signal

pytest.importorskip("nmrglue")

N_VOX, N_STEP, N_READ = 20, 24, 100
VOXEL = 127e-6
FOV = N_READ * VOXEL
X_REL = (np.arange(N_VOX) - N_VOX // 2) * VOXEL      # on the FOV grid, about its centre
INDEX = np.arange(N_VOX) - N_VOX // 2 + N_READ // 2  # where those voxels land in the profile
P30_US, D20 = 500.0, 3e-3                             # delta = 2 P30 = 1 ms
P = np.linspace(-300.0, 300.0, N_STEP)
G_CM = P / (GAMMA_PROTON * 2 * P30_US * 1e-6 * D20) * 100.0  # G/cm (1 G/cm = 0.01 T/m)
VEL = np.linspace(0.0, 0.025, N_VOX)
VAR = np.full(N_VOX, 12e-6)


def truth(noise=0.0, rng=0):
    sig = 1000.0 * model_signal(P[None, :], VEL[:, None], VAR[:, None]) * np.exp(0.5j)
    gen = np.random.default_rng(rng)
    return sig + noise * (gen.standard_normal(sig.shape) + 1j * gen.standard_normal(sig.shape))


@pytest.mark.parametrize(("dtypa", "big", "grpdly"),
                         [(0, False, 0.0), (2, True, 67.984), (0, True, 12.0)],
                         ids=["int32-le", "float64-be-grpdly", "int32-be-grpdly"])
def test_round_trip(tmp_path, dtypa, big, grpdly):
    sig = truth()
    folder = tmp_path / "7"
    info = write_topspin(folder, sig, X_REL, fov=FOV, grad_G_per_cm=G_CM, p30_us=P30_US,
                         d20_s=D20, n_read=N_READ, dtypa=dtypa, big=big, grpdly=grpdly)
    assert (folder / "ser").stat().st_size == N_STEP * 1024 * (1 if dtypa == 0 else 2)
    before = {f.name: digest(f) for f in folder.iterdir()}
    out = read_topspin(folder, fov=FOV, offset=2e-3)
    np.testing.assert_allclose(out.p, P, rtol=1e-7)
    np.testing.assert_allclose(out.position[INDEX], 2e-3 + X_REL, atol=1e-12)
    tol = 1.0 / info["scale"] if dtypa == 0 else 1e-9
    np.testing.assert_allclose(out.signal[INDEX] / info["scale"], sig, atol=tol)
    assert out.attrs["delta_s"] == pytest.approx(1e-3) and out.attrs["Delta_s"] == D20
    assert out.attrs["import_group_delay"] == pytest.approx(grpdly)
    assert "acqus:P[30]" in out.attrs["import_parameters"]
    assert {f.name: digest(f) for f in folder.iterdir()} == before


def test_fov_from_read_gradient_and_process(tmp_path):
    sig = truth(noise=4.0)
    folder = tmp_path / "7"
    sw = 100000.0
    write_topspin(folder, sig, X_REL, fov=FOV, grad_G_per_cm=G_CM, p30_us=P30_US, d20_s=D20,
                  n_read=N_READ, sw_h=sw)
    g_read = 2 * np.pi * sw / (GAMMA_PROTON * FOV)  # the gradient whose bandwidth is the FOV
    out = read_topspin(folder, read_gradient=g_read)
    np.testing.assert_allclose(out.position[INDEX], X_REL, atol=1e-12)
    prof = process(out.replace(signal=out.signal[INDEX], position=out.position[INDEX]))
    ok = prof.flag == "ok"
    assert ok.mean() > 0.9
    assert np.all(np.abs(prof.velocity - VEL)[ok] < 4.5 * prof.velocity_err[ok])
    assert np.all(np.abs(prof.variance - VAR)[ok] < 4.5 * prof.variance_err[ok])


def _folder(tmp_path, **kw):
    folder = tmp_path / "7"
    write_topspin(folder, truth(), X_REL, fov=FOV, grad_G_per_cm=kw.pop("g", G_CM),
                  p30_us=kw.pop("p30", P30_US), d20_s=D20, n_read=N_READ, **kw)
    return folder


def test_refusals(tmp_path):
    folder = _folder(tmp_path, g=G_CM[:-1])
    with pytest.raises(FileFormatError, match=r"difflist = '23 values'.*24 = acqu2s TD"):
        read_topspin(folder, fov=FOV)
    folder = _folder(tmp_path / "b", p30=0.0)
    with pytest.raises(FileFormatError, match=r"acqus:P\[30\] = 0.0"):
        read_topspin(folder, fov=FOV)
    assert read_topspin(folder, fov=FOV, delta=1e-3).attrs["delta_s"] == 1e-3
    ser = folder / "ser"
    ser.write_bytes(ser.read_bytes()[:-8])
    with pytest.raises(FileFormatError, match=r"ser = '\d+ bytes \(truncated\)'"):
        read_topspin(folder, fov=FOV, delta=1e-3)
    folder = _folder(tmp_path / "c")
    acqus = folder / "acqus"
    acqus.write_text(acqus.read_text().replace("##$DTYPA= 0", "##$DTYPA= 1"))
    with pytest.raises(FileFormatError, match=r"DTYPA = 1: expected 0 \(int32\) or 2"):
        read_topspin(folder, fov=FOV)
    with pytest.raises(InputError, match=r"fov = None.*TopSpin records neither"):
        read_topspin(folder)
    (folder / "difflist").unlink()
    with pytest.raises(FileFormatError, match=r"difflist = 'missing'"):
        read_topspin(_folder(tmp_path / "d", difflist=False), fov=FOV)


def test_cli(tmp_path, capsys):
    folder = _folder(tmp_path)
    assert detect_format(folder) == "topspin" and detect_format(folder / "ser") == "topspin"
    out = tmp_path / "s.h5"
    assert main(["import-signal", str(folder), "-o", str(out), "--fov-mm",
                 str(FOV * 1e3)]) == 0
    assert f"{N_READ} voxel(s) x {N_STEP} p values" in capsys.readouterr().out
    np.testing.assert_allclose(read_signal(out).p, P, rtol=1e-7)
    bad = tmp_path / "bad.h5"
    assert main(["import-signal", str(folder), "-o", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and re.search(r"--fov-mm", err) and not bad.exists()
    assert main(["import-signal", str(folder), "-o", str(bad), "--fov-mm", "12",
                 "--grad-param", "X"]) == 2
    assert "grad_param = 'X': expected an option of another format" in capsys.readouterr().err
