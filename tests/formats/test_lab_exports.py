"""Tests of granmri_core.formats.lab_exports and `granmri import-signal`."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import scipy.io as sio
from conftest import digest

from granmri_core.cli import main
from granmri_core.errors import FileFormatError, InputError
from granmri_core.formats.hdf5 import read_signal
from granmri_core.formats.lab_exports import read_signal_export
from granmri_core.signal.models import GAMMA_PROTON

# Known arrays: p unsorted, with a repeat and a zero; 3 voxels; a non-trivial signal.
P = np.array([-200.0, 0.0, 100.0, 300.0, 0.0, -50.5, 318.25])
POSITION = np.array([0.125e-3, 0.5e-3, 2.75e-3])
SIGNAL = (np.arange(21.0).reshape(3, 7) - 7.5) + 1j * (np.arange(21.0).reshape(3, 7)[::-1] / 3)
S0 = np.array([1.0, 2.5, 0.0])


def write_csv(path: Path, rows, header="position_mm,p_s_per_m,real,imag", comment=True):
    lines = (["# exported by the spectrometer", "# units in the column names"] if comment
             else [])
    lines += [header] + [",".join(repr(float(v)) if not isinstance(v, str) else v for v in r)
                         for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return path


def long_rows(position_scale=1e3, interleave=False):
    """(position, p, real, imag) rows of the known arrays, position in m * scale."""
    idx = [(i, j) for j in range(P.size) for i in range(POSITION.size)] if interleave else \
        [(i, j) for i in range(POSITION.size) for j in range(P.size)]
    return [(POSITION[i] * position_scale, P[j], SIGNAL[i, j].real, SIGNAL[i, j].imag)
            for i, j in idx]


# --------------------------------------------------------------------------- npz
def test_npz_complex_roundtrip(tmp_path):
    path = tmp_path / "lab.npz"
    np.savez(path, signal=SIGNAL, p=P, position=POSITION, s0=S0)
    before = digest(path)
    sig = read_signal_export(path)
    assert np.array_equal(sig.signal, SIGNAL)
    assert sig.signal.dtype == np.complex128
    assert np.array_equal(sig.p, P)
    assert np.array_equal(sig.position, POSITION)
    assert np.array_equal(sig.s0, S0)
    assert sig.attrs["import_format"] == "npz"
    assert sig.attrs["imported_from"] == "lab.npz"
    assert digest(path) == before


def test_npz_real_imag_and_units(tmp_path):
    path = tmp_path / "lab.npz"
    np.savez(path, real=SIGNAL.real.astype(np.float32), imag=SIGNAL.imag, p=P / 1000.0,
             position=POSITION * 1000.0)
    sig = read_signal_export(path, p_units="s/mm", position_units="mm")
    assert np.array_equal(sig.signal, SIGNAL.real.astype(np.float32) + 1j * SIGNAL.imag)
    np.testing.assert_allclose(sig.p, P, rtol=1e-15)
    np.testing.assert_allclose(sig.position, POSITION, rtol=1e-15)
    assert sig.attrs["import_p_units"] == "s/mm"
    assert sig.attrs["import_position_units"] == "mm"


def test_npz_single_voxel_and_implied_gradient(tmp_path):
    path = tmp_path / "one.dat"
    with open(path, "wb") as fh:  # np.savez would append .npz to a path
        np.savez(fh, signal=SIGNAL[0], p=P, position=np.float64(1e-3))
    delta, Delta = 1e-3, 3.5e-3
    sig = read_signal_export(path, fmt="npz", attrs={"delta_s": delta, "Delta_s": Delta})
    assert sig.signal.shape == (1, 7)
    assert np.array_equal(sig.signal[0], SIGNAL[0])
    # p = gamma g delta Delta (SPEC 1): 318.25 s/m with 1 ms / 3.5 ms means g = 0.34 T/m.
    assert sig.attrs["implied_g_max_T_per_m"] == pytest.approx(
        318.25 / (GAMMA_PROTON * delta * Delta), rel=1e-14)
    assert sig.attrs["implied_g_max_T_per_m"] == pytest.approx(0.34, abs=1e-3)


@pytest.mark.parametrize(
    ("arrays", "match"),
    [
        ({"p": P, "position": POSITION}, r"signal = 'missing'.*found: p, position"),
        ({"signal": SIGNAL, "position": POSITION}, r"p = 'missing'"),
        ({"signal": SIGNAL, "p": P}, r"position = 'missing'"),
        ({"signal": SIGNAL.real, "p": P, "position": POSITION},
         r"signal = 'dtype float64'.*complex"),
        ({"real": SIGNAL.real, "p": P, "position": POSITION}, r"imag = 'missing'"),
        ({"signal": SIGNAL, "real": SIGNAL.real, "imag": SIGNAL.imag, "p": P,
          "position": POSITION}, r"either a complex 'signal' or 'real' and 'imag'"),
        ({"real": SIGNAL.real, "imag": SIGNAL.imag[:, :3], "p": P, "position": POSITION},
         r"imag = 'shape \(3, 3\)'.*shape of 'real' \(3, 7\)"),
        ({"real": SIGNAL, "imag": SIGNAL.imag, "p": P, "position": POSITION},
         r"real = 'dtype complex128'.*real numbers"),
        ({"signal": SIGNAL[:, :5], "p": P, "position": POSITION},
         r"signal = 'shape \(3, 5\)'.*\(n_voxel, n_p\) = \(3, 7\)"),
        ({"signal": SIGNAL.T, "p": P, "position": POSITION}, r"looks transposed"),
        ({"signal": SIGNAL[None], "p": P, "position": POSITION}, r"signal = 'shape \(1, 3, 7\)'"),
        ({"signal": SIGNAL, "p": P + 0j, "position": POSITION}, r"p = 'dtype complex128'"),
        ({"signal": SIGNAL, "p": np.array(["a"] * 7), "position": POSITION},
         r"p = 'dtype <U1'.*numeric"),
        ({"signal": SIGNAL, "p": np.zeros((0,)), "position": POSITION}, r"p = .*non-empty"),
        ({"signal": SIGNAL, "p": P.reshape(7, 1, 1), "position": POSITION}, r"p = .*a vector"),
        ({"signal": SIGNAL, "p": np.zeros(7), "position": POSITION}, r"p = 'all zero'"),
        ({"signal": np.where(SIGNAL == SIGNAL[1, 2], np.nan, SIGNAL), "p": P,
          "position": POSITION}, r"signal = '1 non-finite value\(s\), first at index \(1, 2\)'"),
        ({"signal": SIGNAL, "p": np.where(P == 100.0, np.inf, P), "position": POSITION},
         r"p = '1 non-finite"),
        ({"signal": SIGNAL, "p": P, "position": POSITION, "s0": -S0 - 1},
         r"s0 = 'min -3.5'.*non-negative"),
    ],
)
def test_npz_bad_content(tmp_path, arrays, match):
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(FileFormatError, match=match) as info:
        read_signal_export(path)
    assert str(path) in str(info.value)


def test_npz_unreadable(tmp_path):
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"this is not a zip archive at all")
    with pytest.raises(FileFormatError, match=r"garbage.npz: file = 'unreadable'.*npz"):
        read_signal_export(garbage)
    good = tmp_path / "good.npz"
    np.savez(good, signal=SIGNAL, p=P, position=POSITION)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(FileFormatError, match=r"truncated.npz: (file|signal|p|position) = "):
        read_signal_export(truncated)
    single = tmp_path / "single.npz"
    with open(single, "wb") as fh:
        np.save(fh, SIGNAL)
    with pytest.raises(FileFormatError, match=r"single .npy array"):
        read_signal_export(single)
    pickled = tmp_path / "pickled.npz"
    np.savez(pickled, signal=np.array([{"a": 1}], dtype=object), p=P, position=POSITION)
    with pytest.raises(FileFormatError, match=r"signal = 'object \(pickled\) array'"):
        read_signal_export(pickled)


def test_bad_arguments(tmp_path):
    path = tmp_path / "lab.npz"
    np.savez(path, signal=SIGNAL, p=P, position=POSITION)
    with pytest.raises(FileFormatError, match=r"missing.npz: file = 'not found'"):
        read_signal_export(tmp_path / "missing.npz")
    with pytest.raises(InputError, match=r"format = '.txt'.*\.npz, \.mat or \.csv"):
        read_signal_export(tmp_path / "lab.txt")
    with pytest.raises(InputError, match=r"fmt = 'hdf5'.*one of 'npz', 'mat', 'csv'"):
        read_signal_export(path, fmt="hdf5")
    with pytest.raises(InputError, match=r"p_units = 's/cm'.*'s/m', 's/mm'"):
        read_signal_export(path, p_units="s/cm")
    with pytest.raises(InputError, match=r"position_units = 'um'"):
        read_signal_export(path, position_units="um")
    with pytest.raises(InputError, match=r"attrs.source = 'lab'") as info:
        read_signal_export(path, attrs={"source": "lab"})
    assert not isinstance(info.value, FileFormatError)
    with pytest.raises(InputError, match=r"attrs.delta_s = -1"):
        read_signal_export(path, attrs={"delta_s": -1.0})


# --------------------------------------------------------------------------- mat
def test_mat_roundtrip(tmp_path):
    path = tmp_path / "lab.mat"
    sio.savemat(path, {"signal": SIGNAL, "p": P, "position": POSITION})  # vectors become (1, n)
    sig = read_signal_export(path)
    assert np.array_equal(sig.signal, SIGNAL)
    assert np.array_equal(sig.p, P)
    assert np.array_equal(sig.position, POSITION)
    col = tmp_path / "col.mat"
    sio.savemat(col, {"real": SIGNAL.real, "imag": SIGNAL.imag, "p": P[:, None] / 1000.0,
                      "position": POSITION[:, None] * 1000.0, "s0": S0[:, None]})
    sig = read_signal_export(col, p_units="s/mm", position_units="mm")
    assert np.array_equal(sig.signal, SIGNAL)
    np.testing.assert_allclose(sig.p, P, rtol=1e-15)
    np.testing.assert_allclose(sig.position, POSITION, rtol=1e-15)
    assert np.array_equal(sig.s0, S0)


def test_mat_errors(tmp_path):
    garbage = tmp_path / "garbage.mat"
    garbage.write_bytes(b"\x00" * 10)
    with pytest.raises(FileFormatError, match=r"garbage.mat: file = 'unreadable'.*MATLAB"):
        read_signal_export(garbage)
    # A MATLAB v7.3 file is HDF5 behind a 128-byte header declaring version 0x0200.
    v73 = tmp_path / "v73.mat"
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64".ljust(116, b" ") + b"\x00" * 8
    v73.write_bytes(header + b"\x00\x02IM" + b"\x00" * 384)
    with pytest.raises(FileFormatError, match=r"v7.3.*save with -v7"):
        read_signal_export(v73)
    missing = tmp_path / "missing_p.mat"
    sio.savemat(missing, {"signal": SIGNAL, "position": POSITION})
    with pytest.raises(FileFormatError, match=r"p = 'missing'"):
        read_signal_export(missing)
    cell = tmp_path / "cell.mat"
    sio.savemat(cell, {"signal": SIGNAL, "p": np.array(["x"], dtype=object),
                       "position": POSITION})
    with pytest.raises(FileFormatError, match=r"p = 'dtype object'.*numeric"):
        read_signal_export(cell)


# --------------------------------------------------------------------------- csv
@pytest.mark.parametrize("interleave", [False, True])
def test_csv_roundtrip(tmp_path, interleave):
    path = write_csv(tmp_path / "lab.csv", long_rows(1e3, interleave))
    before = digest(path)
    sig = read_signal_export(path)
    assert np.array_equal(sig.signal, SIGNAL)
    assert np.array_equal(sig.p, P)
    np.testing.assert_allclose(sig.position, POSITION, rtol=1e-15)
    assert sig.attrs["import_position_units"] == "mm"
    assert sig.attrs["import_p_units"] == "s/m"
    assert digest(path) == before


def test_csv_units_extra_columns_and_order(tmp_path):
    # Metres, p in s/mm, an extra column, spaces after commas, voxels not sorted.
    order = [2, 0, 1]
    rows = [(str(k), repr(float(POSITION[i])), repr(float(P[j] / 1000.0)),
             repr(float(SIGNAL[i, j].real)), repr(float(SIGNAL[i, j].imag)))
            for k, i in enumerate(order) for j in range(P.size)]
    text = "voxel, position_m, p_s_per_mm, real, imag\n" + "\n".join(", ".join(r) for r in rows)
    path = tmp_path / "lab.CSV"
    path.write_text(text + "\n")
    sig = read_signal_export(path, p_units="s/mm", position_units="m")
    assert np.array_equal(sig.position, POSITION[order])
    assert np.array_equal(sig.signal, SIGNAL[order])
    np.testing.assert_allclose(sig.p, P, rtol=1e-15)


@pytest.mark.parametrize(
    ("header", "rows", "match"),
    [
        ("position_mm,p_s_per_m,real", None, r"column imag = 'missing'"),
        ("position_mm,p_s_per_m,imag,re", None, r"column real = 'missing'"),
        ("pos,p_s_per_m,real,imag", None,
         r"column position = 'missing'.*exactly one of 'position_m', 'position_mm'"),
        ("position_mm,p,real,imag", None, r"column p = 'missing'.*'p_s_per_m', 'p_s_per_mm'"),
        ("position_mm,position_m,p_s_per_m,real,imag", None,
         r"column position = \"both 'position_m' and 'position_mm'\""),
        ("position_mm,p_s_per_m,real,imag", [], r"file = 'no data rows'"),
        ("position_mm,p_s_per_m,real,imag",
         [("0.1", "0", "1", "0"), ("0.1", "1O0", "1", "0")],
         r"column p_s_per_m = '1O0'.*finite number \(data row 2\)"),
        ("position_mm,p_s_per_m,real,imag",
         [("0.1", "0", "1", "0"), ("0.1", "100", "1", "")],
         r"column imag = '\(empty\)'.*data row 2"),
        ("position_mm,p_s_per_m,real,imag",
         [("0.1", "0", "1", "0"), ("0.1", "100", "nan", "0"), ("0.1", "50", "1", "0")],
         r"column real = 'nan'.*data row 2"),
        ("position_mm,p_s_per_m,real,imag",
         [("0.1", "0", "1", "0"), ("0.1", "100", "1", "0"), ("0.1", "50", "1", "0"),
          ("0.2", "0", "1", "0"), ("0.2", "100", "1", "0")],
         r"'2 rows at position_mm = 0.2'.*3 rows per voxel"),
        ("position_mm,p_s_per_m,real,imag",
         [("0.1", "0", "1", "0"), ("0.1", "100", "1", "0"), ("0.1", "50", "1", "0"),
          ("0.2", "0", "1", "0"), ("0.2", "100", "1", "0"), ("0.2", "60", "1", "0")],
         r"'60 at position_mm = 0.2 \(its p value 3\)'.*50: the same p sequence"),
        ("position_mm,p_s_per_m,real,imag",
         [("0.1", "0", "1", "0"), ("0.1", "0", "1", "0"), ("0.1", "0", "1", "0")],
         r"p = 'all zero'"),
        ("position_mm,p_s_per_m,real,imag",
         [("0.1", "0", "1", "0"), ("0.1", "100", "1", "0")],
         r"signal = 'shape \(1, 2\)'.*n_p >= 3"),
    ],
)
def test_csv_bad_content(tmp_path, header, rows, match):
    rows = [("0.1", "0", "1", "0"), ("0.1", "100", "1", "0"),
            ("0.1", "200", "1", "0")] if rows is None else rows
    path = tmp_path / "bad.csv"
    path.write_text(header + "\n" + "".join(",".join(r) + "\n" for r in rows))
    with pytest.raises(FileFormatError, match=match) as info:
        read_signal_export(path)
    assert str(path) in str(info.value)


def test_csv_empty_unparsable_and_unit_conflict(tmp_path):
    empty = tmp_path / "empty.csv"
    empty.write_text("")
    with pytest.raises(FileFormatError, match=r"empty.csv: file = 'empty'"):
        read_signal_export(empty)
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"\xff\xfe\x00\x81position_mm\x00\x9c\n\xff\x00")
    with pytest.raises(FileFormatError, match=r"binary.csv: file = .unparsable"):
        read_signal_export(binary)
    path = write_csv(tmp_path / "lab.csv", long_rows(1e3))
    with pytest.raises(InputError, match=r"p_units = 's/mm'.*'s/m', the unit of column "
                                         r"'p_s_per_m'"):
        read_signal_export(path, p_units="s/mm")
    with pytest.raises(InputError, match=r"position_units = 'm'.*'position_mm'"):
        read_signal_export(path, position_units="m")


# --------------------------------------------------------------------------- CLI
def test_cli_import_signal(tmp_path, capsys):
    src = tmp_path / "lab.npz"
    np.savez(src, signal=SIGNAL, p=P / 1000.0, position=POSITION * 1000.0)
    before = digest(src)
    out = tmp_path / "signal.h5"
    status = main(["import-signal", str(src), "-o", str(out), "--p-units", "s/mm",
                   "--position-units", "mm", "--delta-ms", "1", "--Delta-ms", "3.5",
                   "--particle-radius-mm", "0.3", "--description", "bead pack, run 7"])
    assert status == 0
    assert "3 voxel(s) x 7 p values" in capsys.readouterr().out
    sig = read_signal(out)
    assert np.array_equal(sig.signal, SIGNAL)
    np.testing.assert_allclose(sig.p, P, rtol=1e-15)
    np.testing.assert_allclose(sig.position, POSITION, rtol=1e-15)
    assert sig.attrs["source"] == "experiment"
    assert sig.attrs["delta_s"] == pytest.approx(1e-3, rel=1e-15)
    assert sig.attrs["Delta_s"] == pytest.approx(3.5e-3, rel=1e-15)
    assert sig.attrs["particle_radius_m"] == pytest.approx(0.3e-3, rel=1e-15)
    assert sig.attrs["description"] == "bead pack, run 7"
    assert sig.attrs["import_p_units"] == "s/mm"
    assert sig.attrs["implied_g_max_T_per_m"] == pytest.approx(0.34, abs=1e-3)
    assert digest(src) == before
    csv = write_csv(tmp_path / "lab.csv", long_rows(1e3))
    out2 = tmp_path / "from_csv.h5"
    assert main(["import-signal", str(csv), "-o", str(out2), "--source", "simulation"]) == 0
    sig = read_signal(out2)
    assert np.array_equal(sig.signal, SIGNAL)
    assert sig.attrs["source"] == "simulation"


@pytest.mark.parametrize(
    ("make", "extra", "match"),
    [
        ("bad", [], r"p = 'missing'"),
        ("good", ["--delta-ms", "-1"], r"--delta-ms = -1.0: expected a finite positive"),
        ("good", ["--Delta-ms", "nan"], r"--Delta-ms = nan"),
        ("good", ["--particle-radius-mm", "0"], r"--particle-radius-mm = 0.0"),
        ("good", ["--format", "csv"], r"column position = 'missing'|file = "),
        ("csv", ["--p-units", "s/mm"], r"p_units = 's/mm'"),
    ],
)
def test_cli_errors_leave_nothing(tmp_path, capsys, make, extra, match):
    src = tmp_path / "in.npz"
    if make == "bad":
        np.savez(src, signal=SIGNAL, position=POSITION)
    elif make == "csv":
        src = write_csv(tmp_path / "in.csv", long_rows(1e3))
    else:
        np.savez(src, signal=SIGNAL, p=P, position=POSITION)
    before = digest(src)
    out = tmp_path / "out.h5"
    assert main(["import-signal", str(src), "-o", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("granmri import-signal: error: ")
    assert re.search(match, err)
    assert sorted(p.name for p in tmp_path.iterdir()) == [src.name]
    assert digest(src) == before


def test_cli_refuses_bad_output(tmp_path, capsys):
    src = tmp_path / "in.npz"
    np.savez(src, signal=SIGNAL, p=P, position=POSITION)
    before = digest(src)
    assert main(["import-signal", str(src), "-o", str(src)]) == 2
    assert "--output" in capsys.readouterr().err
    assert digest(src) == before
    assert main(["import-signal", str(src), "-o", str(tmp_path / "no" / "such" / "o.h5")]) == 2
    assert "existing directory" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.npz"]
