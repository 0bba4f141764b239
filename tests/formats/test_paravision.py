"""Tests of granmri_core.formats.paravision (and `granmri import-signal` on scan folders).

Datasets are built at test time by ``instrument_writer`` (JCAMP-DX text as ParaVision writes
it, binary fid / rawdata.job0, k-space from the signal equation without an FFT), from voxel
signals of known velocity and variance (granmri_core.signal.models.signal).
"""

from __future__ import annotations

import importlib
import re

import numpy as np
import pytest
from conftest import digest
from instrument_writer import GAMMA_BAR, dw_grad, flowmap_grad, write_scan

from granmri_core.cli import main
from granmri_core.errors import FileFormatError, InputError
from granmri_core.formats.hdf5 import read_signal
from granmri_core.formats.lab_exports import detect_format, read_lab_signal
from granmri_core.formats.paravision import read_paravision
from granmri_core.processing.process import process
from granmri_core.signal.models import GAMMA_PROTON
from granmri_core.signal.models import signal as model_signal

pytest.importorskip("brukerapi")

N_VOX, N_STEP = 24, 16
VOXEL = 127e-6
POS = 0.4e-3 + VOXEL * np.arange(N_VOX)
VEL = 0.03 * np.exp(-(POS - POS[0]) / 1.5e-3)          # m/s
VAR = 30e-6 * np.exp(-(POS - POS[0]) / 1.2e-3) + 2e-6  # m^2/s^2
DELTA, BIG_DELTA = 1e-3, 3e-3
P_LIST = np.linspace(-280.0, 280.0, N_STEP)


def truth(p, n_vox=N_VOX, phase=0.3):
    vel = np.interp(np.arange(n_vox), np.arange(N_VOX), VEL)
    var = np.interp(np.arange(n_vox), np.arange(N_VOX), VAR)
    return 1000.0 * model_signal(p[None, :], vel[:, None], var[:, None]) * np.exp(1j * phase)


def tolerance(info, word):
    """Of signal / scale: an integer word is off by <= 0.5 (the 1/N inverse FFT does not
    amplify that); float32 words by their rounding."""
    return 1.0 / info["scale"] if word != "float32" else 2e-6 * 1000.0 * N_VOX


def scaled(out, info):
    """The imported signal in the units of the truth (raw words = truth x scale)."""
    return out.signal / info["scale"]


def custom_grad(p):
    return {"GranGradList": p / (GAMMA_PROTON * DELTA * BIG_DELTA) * 1e3,  # mT/m
            "GranDelta": DELTA * 1e3, "GranDELTA": BIG_DELTA * 1e3}


CASES = {
    "pv6-int32-le-dw-NI": dict(pv="6", word="int32", order="little", method="dw", loop="NI"),
    "pv6-int16-be-flowmap-dim1": dict(pv="6", word="int16", order="big", method="FLOWMAP",
                                      loop="dim1"),
    "pv6-float32-be-custom-NR": dict(pv="6", word="float32", order="big", method="GranPFG",
                                     loop="NR"),
    "pv6-float32-le-dw-continuous": dict(pv="6", word="float32", order="little",
                                         method="dw", loop="NI", kblock=False),
    "pv6-int32-le-dw-oddread-padded": dict(pv="6", word="int32", order="little",
                                           method="dw", loop="NI", n_read=50),
    "pv360-int32-le-dw-NR": dict(pv="360", word="int32", order="little", method="dw",
                                 loop="NR"),
    "pv360-int32-be-custom-dim1": dict(pv="360", word="int32", order="big",
                                       method="GranPFG", loop="dim1"),
    "pv6-int32-le-dw-qsim": dict(pv="6", word="int32", order="little", method="dw",
                                 loop="NI", qsim=True),
}


def build(tmp_path, case, p=P_LIST, **over):
    kw = dict(CASES[case], **over)
    kw.setdefault("n_read", 32)
    if kw["method"] == "FLOWMAP":
        grad, p = flowmap_grad(p.size, resolution=0.004)
    elif kw["method"] == "dw":
        grad = dw_grad(p, DELTA, BIG_DELTA)
    else:
        grad = custom_grad(p)
    folder = tmp_path / "scan" / "5"
    sig = truth(p)
    info = write_scan(folder, sig, POS, grad=grad, **kw)
    opts = {}
    if kw["method"] == "GranPFG":
        opts = dict(grad_param="GranGradList", grad_units="mT/m", delta_param="GranDelta",
                    Delta_param="GranDELTA")
    return folder, sig, p, info, opts


@pytest.mark.parametrize("case", list(CASES))
def test_round_trip(tmp_path, case):
    folder, sig, p, info, opts = build(tmp_path, case)
    digests = {f.name: digest(f) for f in folder.iterdir()}
    out = read_paravision(folder, **opts)
    np.testing.assert_allclose(out.position, POS, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.p, p, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(scaled(out, info), sig, rtol=0,
                               atol=tolerance(info, CASES[case]["word"]))
    assert {f.name: digest(f) for f in folder.iterdir()} == digests  # inputs untouched
    attrs = out.attrs
    assert attrs["import_format"] == "paravision"
    assert attrs["import_raw_file"] == ("rawdata.job0" if CASES[case]["pv"] == "360" else "fid")
    assert attrs["import_qsim_conjugated"] is CASES[case].get("qsim", False)
    assert attrs["import_q_loop"] == {"dim1": "ACQ_size[1]"}.get(CASES[case]["loop"],
                                                                  CASES[case]["loop"])
    params = attrs["import_parameters"]
    assert "BYTORDA" in params and "ACQ_size" in params
    if CASES[case]["method"] != "FLOWMAP":
        assert attrs["delta_s"] == pytest.approx(DELTA, rel=1e-12)
        assert attrs["Delta_s"] == pytest.approx(BIG_DELTA, rel=1e-12)
        assert attrs["implied_g_max_T_per_m"] == pytest.approx(
            280.0 / (GAMMA_PROTON * DELTA * BIG_DELTA), rel=1e-9)


def test_dw_gradient_scale_is_the_calibration():
    # PVM_GradCalConst 41856.5 Hz/mm is a 0.983 T/m gradient system: gamma/2pi = 42.577 MHz/T
    assert 41856.5e3 / GAMMA_BAR == pytest.approx(0.98307, rel=1e-4)


def test_flowmap_p_is_pi_at_the_resolution(tmp_path):
    folder, sig, p, info, _ = build(tmp_path, "pv6-int16-be-flowmap-dim1")
    out = read_paravision(folder)
    # fraction f_i = -1 + 2 i / N; a velocity of FlowResolution (4 mm/s) dephases pi at f = 1
    frac = -1 + 2 * np.arange(N_STEP) / N_STEP
    np.testing.assert_allclose(out.p * 0.004, frac * np.pi, rtol=1e-12)


def test_qsim_conjugation_is_what_makes_it_right(tmp_path):
    folder, sig, p, info, _ = build(tmp_path, "pv6-int32-le-dw-qsim", n_read=N_VOX)
    right = read_paravision(folder)
    np.testing.assert_allclose(scaled(right, info), sig, atol=tolerance(info, "int32"))
    acqp = folder / "acqp"
    acqp.write_text(acqp.read_text().replace("##$AQ_mod=qsim", "##$AQ_mod=qdig"))
    wrong = read_paravision(folder)
    # without the conjugation the profile is mirrored about the FOV centre and conjugated
    mirror = (N_VOX - np.arange(N_VOX)) % N_VOX
    np.testing.assert_allclose(scaled(wrong, info), np.conj(sig[mirror]),
                               atol=tolerance(info, "int32"))


def test_flip_velocity_negates_p(tmp_path):
    folder, sig, p, info, _ = build(tmp_path, "pv6-int32-le-dw-NI")
    out = read_paravision(folder, flip_velocity=True)
    np.testing.assert_allclose(out.p, -p, rtol=1e-9)
    assert out.attrs["import_flip_velocity"] is True


def test_object_order_of_NI_loop(tmp_path):
    order = np.random.default_rng(3).permutation(N_STEP)
    folder, sig, p, info, _ = build(tmp_path, "pv6-int32-le-dw-NI", obj_order=order)
    out = read_paravision(folder)
    np.testing.assert_allclose(scaled(out, info), sig, atol=tolerance(info, "int32"))


def test_anti_alias_crop_and_offset(tmp_path):
    folder, sig, p, info, _ = build(tmp_path, "pv6-float32-le-dw-continuous", n_read=64)
    out = read_paravision(folder)
    assert out.n_voxel == N_VOX and out.attrs["import_read_points"] == 64
    assert out.attrs["import_fov_m"] == pytest.approx(64 * VOXEL, rel=1e-12)
    np.testing.assert_allclose(out.position, POS, atol=1e-12)


def test_velocity_and_variance_come_back_from_process(tmp_path):
    n_vox, n_step = 40, 64
    rng = np.random.default_rng(20191)
    p = np.linspace(-300.0, 300.0, n_step)
    sig = truth(p, n_vox=n_vox)
    pos = POS[0] + VOXEL * np.arange(n_vox)
    sigma = 5.0
    noisy = sig + sigma * (rng.standard_normal(sig.shape) + 1j * rng.standard_normal(sig.shape))
    folder = tmp_path / "scan"
    write_scan(folder, noisy, pos, grad=dw_grad(p, DELTA, BIG_DELTA), n_read=64, word="int32",
               loop="NI")
    prof = process(read_paravision(folder))
    vel = np.interp(np.arange(n_vox), np.arange(N_VOX), VEL)
    var = np.interp(np.arange(n_vox), np.arange(N_VOX), VAR)
    ok = prof.flag == "ok"
    assert ok.mean() > 0.9
    z_v = (prof.velocity - vel)[ok] / prof.velocity_err[ok]
    z_var = (prof.variance - var)[ok] / prof.variance_err[ok]
    assert np.all(np.abs(z_v) < 4.5) and np.all(np.abs(z_var) < 4.5)
    assert np.sqrt(np.mean(z_v**2)) < 2.0 and np.sqrt(np.mean(z_var**2)) < 2.0
    assert np.all(prof.velocity_err[ok] < 0.05 * vel.max())


# --------------------------------------------------------------------------- refusals
def _edit(path, old, new):
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new))


def _bad(tmp_path, kind):
    case = "pv6-float32-be-custom-NR" if kind in ("list-length", "no-delta") else \
        "pv6-int32-le-dw-NI"
    folder, sig, p, info, opts = build(tmp_path, case)
    if kind == "list-length":
        folder2, *_ = build(tmp_path / "other", case, p=P_LIST[:-1])
        (folder / "method").write_bytes((folder2 / "method").read_bytes())
        match = r"GranGradList = '15 values'.*NR = 16"
    elif kind == "no-delta":
        opts.pop("delta_param")
        match = r"delta = 'missing'"
    elif kind == "truncated":
        raw = info["raw"]
        raw.write_bytes(raw.read_bytes()[:-100])
        match = r"fid = '\d+ bytes \(truncated\)'"
    elif kind == "longer":
        raw = info["raw"]
        raw.write_bytes(raw.read_bytes() + bytes(1024))
        match = r"fid = '\d+ bytes \(longer than the parameters say\)'"
    elif kind == "word-type":
        _edit(folder / "acqp", "GO_32BIT_SGN_INT", "GO_64BIT_FLOAT")
        match = r"GO_raw_data_format = 'GO_64BIT_FLOAT'"
    elif kind == "byte-order":
        _edit(folder / "acqp", "##$BYTORDA=little", "##$BYTORDA=middle")
        match = r"BYTORDA = 'middle'"
    elif kind == "two-loops":
        _edit(folder / "acqp", "##$NR=1", "##$NR=2")
        match = r"NR = 2: expected 1: one profile per gradient step"
    elif kind == "no-sep":
        _edit(folder / "method", "##$PVM_DwGradSep=", "##$PVM_DwGradSepX=")
        match = r"PVM_DwGradSep = 'missing'"
    elif kind == "unknown-method":
        _edit(folder / "method", "##$PVM_DwGradAmp=", "##$XPVM_DwGradAmp=")
        match = r"method = 'User:dw'.*--grad-param"
    return folder, opts, match


BAD = ["list-length", "no-delta", "truncated", "longer", "word-type", "byte-order",
       "two-loops", "no-sep", "unknown-method"]


@pytest.mark.parametrize("kind", BAD)
def test_refusals_name_the_parameter(tmp_path, kind):
    folder, opts, match = _bad(tmp_path, kind)
    with pytest.raises(FileFormatError, match=match):
        read_paravision(folder, **opts)


@pytest.mark.parametrize("kind", ["list-length", "truncated", "word-type", "no-delta"])
def test_cli_refusals_are_one_line_and_write_nothing(tmp_path, capsys, kind):
    folder, opts, match = _bad(tmp_path, kind)
    flags = []
    for key, flag in (("grad_param", "--grad-param"), ("grad_units", "--grad-units"),
                      ("delta_param", "--delta-param"), ("Delta_param", "--Delta-param")):
        if key in opts:
            flags += [flag, opts[key]]
    before = {f.name: digest(f) for f in folder.iterdir()}
    out = tmp_path / "out.h5"
    assert main(["import-signal", str(folder), "-o", str(out), *flags]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("granmri import-signal: error: ")
    assert re.search(match, err)
    assert not out.exists() and not list(tmp_path.glob(".out.h5*"))
    assert {f.name: digest(f) for f in folder.iterdir()} == before


def test_argument_errors(tmp_path):
    folder, sig, p, info, opts = build(tmp_path, "pv6-float32-be-custom-NR")
    with pytest.raises(InputError, match=r"grad_units = None"):
        read_paravision(folder, grad_param="GranGradList")
    with pytest.raises(InputError, match=r"grad_units = 'kG'"):
        read_paravision(folder, grad_param="GranGradList", grad_units="kG")
    with pytest.raises(InputError, match=r"q_loop = 'NS'"):
        read_paravision(folder, q_loop="NS", **opts)
    with pytest.raises(FileFormatError, match=r"GranGradLst = 'missing'"):
        read_paravision(folder, **dict(opts, grad_param="GranGradLst"))
    with pytest.raises(FileFormatError, match=r"16 = ACQ_size\[1\]|1 = ACQ_size\[1\]"):
        read_paravision(folder, q_loop="dim1", **opts)
    with pytest.raises(InputError, match=r"fov = 0.01: expected an option of another format"):
        read_lab_signal(folder, fov=0.01)


def test_missing_library_names_the_extra(tmp_path, monkeypatch):
    folder, *_ = build(tmp_path, "pv6-int32-le-dw-NI")
    real = importlib.import_module

    def fake(name, *args):
        if name.startswith("brukerapi"):
            raise ImportError(name)
        return real(name, *args)

    monkeypatch.setattr(importlib, "import_module", fake)
    with pytest.raises(InputError, match=r"granmri\[instruments\]"):
        read_paravision(folder)


def test_cli_custom_method_and_detection(tmp_path, capsys):
    folder, sig, p, info, opts = build(tmp_path, "pv6-float32-be-custom-NR")
    assert detect_format(folder) == "paravision"
    assert detect_format(folder / "fid") == "paravision"
    out = tmp_path / "s.h5"
    assert main(["import-signal", str(folder / "fid"), "-o", str(out), "--grad-param",
                 "GranGradList", "--grad-units", "mT/m", "--delta-param", "GranDelta",
                 "--Delta-param", "GranDELTA", "--particle-radius-mm", "0.3"]) == 0
    assert "24 voxel(s) x 16 p values" in capsys.readouterr().out
    back = read_signal(out)
    np.testing.assert_allclose(back.signal / info["scale"], sig, atol=tolerance(info, "float32"))
    assert back.attrs["import_format"] == "paravision"
    assert back.attrs["particle_radius_m"] == pytest.approx(3e-4)
    assert "method:GranGradList" in back.attrs["import_parameters"]
    # delta and Delta given on the command line override the named parameters
    out2 = tmp_path / "s2.h5"
    assert main(["import-signal", str(folder), "-o", str(out2), "--grad-param",
                 "GranGradList", "--grad-units", "mT/m", "--delta-ms", "2",
                 "--Delta-ms", "3"]) == 0
    np.testing.assert_allclose(read_signal(out2).p, 2 * p, rtol=1e-9)


@pytest.mark.parametrize("target", ["acqp", "method"])
def test_mutated_parameter_files_fail_cleanly(tmp_path, target):
    """Damaged parameter text: a clean GranmriError or a valid signal, never another exception."""
    from granmri_core.errors import GranmriError

    folder, sig, p, info, opts = build(tmp_path, "pv6-int32-le-dw-NI")
    path = folder / target
    text = path.read_text()
    rng = np.random.default_rng(7)
    junk = ["(", ")", "<", ">", "=", "##$", "\n", " ", "-1", "1e999", "nan", "@3*(", ",", "x"]
    outcomes = set()
    for _ in range(25):
        chars = list(text)
        for _ in range(rng.integers(1, 4)):
            at = int(rng.integers(0, len(chars)))
            chars[at:at + int(rng.integers(0, 6))] = junk[int(rng.integers(len(junk)))]
        path.write_text("".join(chars))
        try:
            read_paravision(folder)
            outcomes.add("ok")
        except GranmriError as err:
            assert "\n" not in str(err)
            outcomes.add("refused")
    assert "refused" in outcomes


def test_pv360_storage_type_of_the_job_settings_wins(tmp_path):
    # PV 360: ACQ_word_size is the acquisition word; the stored one is the job's storageDataType
    from instrument_writer import Enum, Struct

    settings = [Struct((Enum("STORE_raw"), Enum("STORE_32bit_signed"), 0, 0))]
    folder, sig, p, info, _ = build(tmp_path, "pv360-int32-le-dw-NR",
                                    extra_acqp={"ACQ_word_size": Enum("_16_BIT"),
                                                "ACQ_ScanPipeJobSettings": settings})
    out = read_paravision(folder)
    assert out.attrs["import_word_type"].startswith("ACQ_ScanPipeJobSettings=STORE_32bit")
    np.testing.assert_allclose(scaled(out, info), sig, atol=tolerance(info, "int32"))
