"""Tests of granmri_core.formats.mrd: ISMRMRD files written with the ismrmrd library, k-space
from the signal equation (instrument_writer), readout oversampling 2x."""

from __future__ import annotations

import numpy as np
import pytest
from instrument_writer import write_mrd

from granmri_core.cli import main
from granmri_core.errors import FileFormatError, InputError
from granmri_core.formats.hdf5 import read_signal
from granmri_core.formats.lab_exports import detect_format
from granmri_core.formats.mrd import read_mrd
from granmri_core.signal.models import signal as model_signal

pytest.importorskip("ismrmrd")

N_VOX, N_STEP, N_READ, N_RECON = 20, 12, 64, 32
VOXEL = 127e-6
FOV = N_READ * VOXEL
X_REL = (np.arange(N_VOX) - N_VOX // 2) * VOXEL
INDEX = np.arange(N_VOX) - N_VOX // 2 + N_RECON // 2  # in the cropped (recon) profile
P = np.linspace(-250.0, 250.0, N_STEP)
SIG = 1000.0 * model_signal(P[None, :], np.linspace(0, 0.02, N_VOX)[:, None], 1e-5)


@pytest.mark.parametrize("counter", ["repetition", "user2", "contrast"])
def test_round_trip(tmp_path, counter):
    path = tmp_path / "scan.h5"
    order = np.random.default_rng(1).permutation(N_STEP)
    write_mrd(path, SIG, X_REL, fov=FOV, n_read=N_READ, n_recon=N_RECON, p=P, offset=1.5e-3,
              counter=counter, order=order)
    out = read_mrd(path, counter=counter, p_user_float=0)
    assert out.n_voxel == N_RECON
    np.testing.assert_allclose(out.p, P.astype(np.float32), rtol=0)  # user floats are float32
    np.testing.assert_allclose(out.position[INDEX], 1.5e-3 + X_REL, atol=1e-9)
    np.testing.assert_allclose(out.signal[INDEX], SIG, atol=1e-6 * np.abs(SIG).max() * N_VOX)
    listed = read_mrd(path, counter=counter, p_list=2 * P)
    np.testing.assert_allclose(listed.p, 2 * P)


def test_refusals(tmp_path):
    path = tmp_path / "scan.h5"
    write_mrd(path, SIG, X_REL, fov=FOV, n_read=N_READ, n_recon=N_RECON, p=P)
    with pytest.raises(FileFormatError, match=r"idx.average = '0 0 0.*each step 0 \.\.\. 11"):
        read_mrd(path, counter="average", p_user_float=0)
    with pytest.raises(FileFormatError, match=r"p list = '11 values'.*12 = the number"):
        read_mrd(path, p_list=P[:-1])
    with pytest.raises(InputError, match=r"p = 'missing'"):
        read_mrd(path)
    with pytest.raises(InputError, match=r"counter = 'echo'"):
        read_mrd(path, counter="echo", p_user_float=0)
    other = tmp_path / "other.h5"
    import h5py

    with h5py.File(other, "w") as h5:
        h5["x"] = 1
    with pytest.raises(FileFormatError, match=r"dataset = 'no ISMRMRD dataset'"):
        read_mrd(other, p_user_float=0)


def test_cli(tmp_path, capsys):
    path = tmp_path / "scan.h5"
    write_mrd(path, SIG, X_REL, fov=FOV, n_read=N_READ, n_recon=N_RECON, p=P)
    assert detect_format(path) == "mrd"
    plist = tmp_path / "p.txt"
    plist.write_text("\n".join(f"{v / 1000:.12g}" for v in P))
    out = tmp_path / "s.h5"
    assert main(["import-signal", str(path), "-o", str(out), "--p-list", str(plist),
                 "--p-units", "s/mm", "--delta-ms", "1", "--Delta-ms", "3"]) == 0
    back = read_signal(out)
    np.testing.assert_allclose(back.p, P, rtol=1e-10)
    assert back.attrs["implied_g_max_T_per_m"] == pytest.approx(250 / (2.6752218708e8 * 3e-6))
    out2 = tmp_path / "s2.h5"
    assert main(["import-signal", str(path), "-o", str(out2), "--mrd-p-user-float", "0"]) == 0
    assert read_signal(out2).attrs["import_format"] == "mrd"
