"""Writers of instrument datasets built at test time (no real instrument data can be shipped).

Independent of the readers under test: JCAMP-DX text is written by hand as ParaVision writes it
(``##$NAME=( n )`` then values on lines of at most 80 characters, a wrapped line ending with a
space; strings ``( len )`` then ``<text>``; structs in parentheses), binary data with numpy,
and k-space by the explicit signal-equation sum s_m = sum_v S_v exp(-2 pi i k_m x_v) (no FFT).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from granmri_core.signal.models import GAMMA_PROTON

__all__ = ["Enum", "Struct", "analytic_kspace", "dw_grad", "flowmap_grad", "jcamp_text", "write_jcamp",
           "write_scan"]

GAMMA_BAR = GAMMA_PROTON / (2 * math.pi)


class Enum(str):
    """A bare ParaVision enum value (written without <>)."""


class Struct(tuple):
    """A ParaVision struct ``(a, b, <c>)``."""


def _scalar(value) -> str:
    if isinstance(value, Enum):
        return str(value)
    if isinstance(value, str):
        return f"<{value}>"
    if isinstance(value, (bool, np.bool_)):
        return "Yes" if value else "No"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    return f"{float(value):.15g}"


def _wrap(tokens: list[str], width: int = 80) -> str:
    lines, line = [], ""
    for tok in tokens:
        if line and len(line) + len(tok) + 1 > width:
            lines.append(line + " ")  # ParaVision keeps the space before the line break
            line = tok
        else:
            line = f"{line} {tok}" if line else tok
    lines.append(line)
    return "\n".join(lines)


def _record(name: str, value) -> str:
    key = f"##${name}="
    if isinstance(value, Struct):
        return key + "(" + ", ".join(_scalar(v) for v in value) + ")"
    if isinstance(value, list) and value and isinstance(value[0], Struct):
        body = " ".join("(" + ", ".join(_scalar(v) for v in s) + ")" for s in value)
        return f"{key}( {len(value)} )\n" + body
    if isinstance(value, str) and not isinstance(value, Enum):
        return f"{key}( {len(value) + 1} )\n<{value}>"
    if isinstance(value, (list, tuple, np.ndarray)):
        arr = np.asarray(value)
        size = ", ".join(str(n) for n in arr.shape)
        if arr.dtype.kind == "U":
            tokens = [str(v) for v in arr.ravel()]
        else:
            tokens = [_scalar(v) for v in arr.ravel().tolist()]
        return f"{key}( {size} )\n" + _wrap(tokens)
    return key + _scalar(value)


def jcamp_text(params: dict, title: str = "Parameter List", version: str = "PV 6.0.1") -> str:
    """A JCAMP-DX parameter file's text in ParaVision's layout."""
    head = [f"##TITLE={title}, ParaVision {version}", "##JCAMPDX=4.24",
            "##DATATYPE=Parameter Values", "##ORIGIN=Bruker BioSpin MRI GmbH",
            "##OWNER=nmrsu", "$$ Fri Dec 18 08:00:00 2026 UTC (UT+0h)  nmrsu",
            "$$ /opt/PV-6.0.1/data/nmrsu/nmr/granular.1/3/acqp"]
    body = [_record(k, v) for k, v in params.items()]
    return "\n".join(head + body + ["##END=", ""])


def write_jcamp(path: Path, params: dict, **kw) -> None:
    Path(path).write_text(jcamp_text(params, **kw), encoding="utf-8")


def analytic_kspace(voxel_signal: np.ndarray, x_rel: np.ndarray, n_read: int, fov: float,
                    centre: int | None = None) -> np.ndarray:
    """Readouts (n_step, n_read) of voxels at x_rel (m from the FOV centre), signal (n_vox, n_step).

    s_m = sum_v S_v exp(-2 pi i k_m x_v), k_m = (m - centre) / FOV: the MRI signal equation.
    """
    centre = n_read // 2 if centre is None else centre
    k = (np.arange(n_read) - centre) / fov
    kernel = np.exp(-2j * np.pi * np.outer(k, x_rel))  # (n_read, n_vox)
    return (kernel @ voxel_signal).T


def _raw_words(kspace: np.ndarray, dtype: str, scale: float) -> np.ndarray:
    words = np.empty(kspace.shape[:-1] + (2 * kspace.shape[-1],))
    words[..., 0::2] = kspace.real * scale
    words[..., 1::2] = kspace.imag * scale
    if np.dtype(dtype).kind == "i":
        words = np.round(words)
    return words.astype(dtype)


def write_scan(folder: Path, voxel_signal: np.ndarray, position: np.ndarray, *,
               method: str = "dw", pv: str = "6", word: str = "int32", order: str = "little",
               n_read: int | None = None, voxel: float = 127e-6, loop: str = "NI",
               qsim: bool = False, scale: float | None = None, grad: dict | None = None,
               kblock: bool = True, extra_acqp: dict | None = None,
               extra_method: dict | None = None, obj_order=None) -> dict:
    """Write a ParaVision scan folder holding ``voxel_signal`` (n_vox, n_step) at ``position``.

    The voxels are placed in the central ``n_vox`` points of an ``n_read`` readout (anti-alias
    oversampling); the read offset is chosen so that the voxel centres are ``position``
    (uniform, spacing ``voxel``). ``grad`` carries the method's gradient parameters. Returns
    what was written (``scale``, ``n_read``, ...).
    """
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    n_vox, n_step = voxel_signal.shape
    n_read = n_read or n_vox
    fov = n_read * voxel
    start = (n_read - n_vox) // 2
    offset = position[0] - (start - n_read // 2) * voxel
    x_rel = position - offset
    kspace = analytic_kspace(voxel_signal, x_rel, n_read, fov)  # (n_step, n_read)
    if obj_order is not None:  # file position j holds object obj_order[j]
        kspace = kspace[np.asarray(obj_order)]
    if qsim:
        kspace = np.conj(kspace)
    dtype = {"int32": "i4", "int16": "i2", "float32": "f4"}[word]
    if scale is None:
        top = float(np.max(np.abs(np.r_[kspace.real.ravel(), kspace.imag.ravel()])))
        scale = {"i4": 2.0**28, "i2": 2.0**14, "f4": 1.0}[dtype] / (top if dtype != "f4"
                                                                       else 1.0)
    words = _raw_words(kspace, ("<" if order == "little" else ">") + dtype, scale)
    n_words = 2 * n_read
    if pv == "6" and kblock:
        block = -(-n_words * words.itemsize // 1024) * 1024 // words.itemsize
    else:
        block = n_words
    padded = np.zeros((n_step, block), dtype=words.dtype)
    padded[:, :n_words] = words
    loops = {"dim1": 1, "NI": 1, "NR": 1}
    loops[loop] = n_step
    acq_size = [n_words] if loops["dim1"] == 1 else [n_words, n_step]
    acqp = {"ACQ_sw_version": "PV 6.0.1" if pv == "6" else "PV-360.3.5",
            "ACQ_method": f"User:{method}" if method not in ("FLOWMAP", "DtiStandard")
            else f"Bruker:{method}", "PULPROG": f"{method}.ppg",
            "ACQ_dim": np.int64(len(acq_size)), "ACQ_size": np.asarray(acq_size),
            "NI": np.int64(loops["NI"]), "NR": np.int64(loops["NR"]), "NA": np.int64(1),
            "AQ_mod": Enum("qsim" if qsim else "qdig"),
            "BYTORDA": Enum(order), "ACQ_fov": np.asarray([fov * 100.0]),
            "ACQ_ReceiverSelect": np.asarray(["Yes"]),
            "ACQ_word_size": Enum("_32_BIT" if dtype in ("i4", "f4") else "_16_BIT")}
    if obj_order is not None:
        acqp["ACQ_obj_order"] = np.asarray(obj_order)
    if pv == "6":
        acqp["GO_raw_data_format"] = Enum({"i4": "GO_32BIT_SGN_INT", "i2": "GO_16BIT_SGN_INT",
                                           "f4": "GO_32BIT_FLOAT"}[dtype])
        acqp["GO_block_size"] = Enum("Standard_KBlock_Format" if kblock else "continuous")
        raw_name = "fid"
    else:
        acqp["ACQ_jobs"] = [Struct((n_words, 1, n_step, n_step, 1, 100000.0, n_step, 1,
                                    "job0"))]
        raw_name = "rawdata.job0"
    acqp.update(extra_acqp or {})
    meth = {"Method": f"User:{method}" if method not in ("FLOWMAP", "DtiStandard")
            else f"Bruker:{method}",
            "PVM_Fov": np.asarray([n_vox * voxel * 1e3]),
            "PVM_AntiAlias": np.asarray([n_read / n_vox]),
            "PVM_Matrix": np.asarray([n_vox]), "PVM_ReadOffset": np.asarray([offset * 1e3]),
            "PVM_EchoPosition": 50.0, "PVM_EncNReceivers": np.int64(1)}
    meth.update(grad or {})
    meth.update(extra_method or {})
    write_jcamp(folder / "acqp", acqp)
    write_jcamp(folder / "method", meth)
    padded.tofile(folder / raw_name)
    return {"scale": scale, "n_read": n_read, "fov": fov, "offset": offset,
            "raw": folder / raw_name}


def dw_grad(p: np.ndarray, delta: float, Delta: float, cal_hz_per_mm: float = 41856.5) -> dict:
    """PVM_Dw* parameters giving the signed p list (% of the g_max of the calibration)."""
    g_max = cal_hz_per_mm * 1e3 / GAMMA_BAR
    amp = p / (GAMMA_PROTON * delta * Delta) / g_max * 100.0
    return {"PVM_DwGradDur": np.asarray([delta * 1e3]), "PVM_DwGradSep": np.asarray([Delta * 1e3]),
            "PVM_DwGradAmp": amp, "PVM_DwNDiffExp": np.int64(p.size),
            "PVM_GradCalConst": cal_hz_per_mm}


def flowmap_grad(n_step: int, resolution: float, direction: int = 0) -> tuple[dict, np.ndarray]:
    """FLOWMAP Fourier-flow parameters (fractions -1 + 2i/N) and their p (s/m)."""
    frac = -1.0 + 2.0 * np.arange(n_step) / n_step
    matrix = np.zeros((n_step, 3))
    matrix[:, direction] = frac
    res = np.zeros(3) + 10.0
    res[direction] = resolution * 100.0
    params = {"FlowMode": Enum("FourierFlowImaging"), "FlowEncLoop": np.int64(n_step),
              "FlowEncGradMatrix": matrix, "FlowResolution": res,
              "FlowRange": res * n_step / 2, "FlowEncGradientAmp": 50.0}
    return params, frac * np.pi / resolution
