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

__all__ = ["Enum", "Struct", "analytic_kspace", "dw_grad", "flowmap_grad", "jcamp_text",
           "write_jcamp", "write_mrd", "write_scan", "write_topspin"]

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


def write_topspin(folder: Path, voxel_signal: np.ndarray, x_rel: np.ndarray, *, fov: float,
                  grad_G_per_cm: np.ndarray, p30_us: float, d20_s: float, n_read: int,
                  dtypa: int = 0, big: bool = False, grpdly: float = 0.0,
                  sw_h: float = 100000.0, difflist: bool = True) -> dict:
    """A TopSpin experiment folder written with nmrglue's writer, FIDs padded to 1024 bytes.

    The digital filter is imitated by delaying the echo by ``grpdly`` points.
    """
    import nmrglue as ng

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    n_step = voxel_signal.shape[1]
    kspace = analytic_kspace(voxel_signal, x_rel, n_read, fov, centre=n_read // 2 + grpdly)
    item = 8 if dtypa == 2 else 4
    per_block = 1024 // (2 * item)  # complex points per 1024-byte block
    n_pad = -(-n_read // per_block) * per_block
    scale = 1.0 if dtypa == 2 else 2.0**28 / float(np.max(np.abs(kspace)))
    data = np.zeros((n_step, n_pad), dtype=np.complex128)
    data[:, :n_read] = kspace * scale
    if dtypa != 2:
        data = np.round(data.real) + 1j * np.round(data.imag)
    p_list = [0.0] * 64
    p_list[30] = p30_us
    d_list = [0.0] * 64
    d_list[20] = d20_s
    core = ["##TITLE= Parameter file, TOPSPIN\t\tVersion 4.1.4", "##JCAMPDX= 5.0",
            "##DATATYPE= Parameter Values", "##NPOINTS= 0", "##ORIGIN= Bruker BioSpin GmbH",
            "##OWNER= nmrsu"]
    acqus = {"_coreheader": core, "_comments": ["$$ 2026-12-18 08:00:00.000 +0000  nmrsu"],
             "TD": 2 * n_read, "AQ_mod": 3, "BYTORDA": int(big), "DTYPA": dtypa,
             "P": p_list, "D": d_list, "SW_h": sw_h, "GRPDLY": grpdly if grpdly else -1,
             "DECIM": 1, "DSPFVS": 20, "PULPROG": "dstebpgp3s", "GPZ": [0.0] * 32,
             "NS": 8, "RG": 101.0}
    acqu2s = {"_coreheader": core, "_comments": [], "TD": n_step, "AQ_mod": 0,
              "BYTORDA": int(big), "DTYPA": dtypa}
    dic = {"acqus": acqus, "acqu2s": acqu2s}
    ng.bruker.write(str(folder), dic, data, overwrite=True, write_prog=False,
                    big=big, isfloat=dtypa == 2)
    if difflist:
        (folder / "difflist").write_text("".join(f"{g:.8g}\n" for g in grad_G_per_cm))
    return {"scale": scale, "n_pad": n_pad}


def write_mrd(path: Path, voxel_signal: np.ndarray, x_rel: np.ndarray, *, fov: float,
              n_read: int, n_recon: int, p: np.ndarray, offset: float = 0.0,
              counter: str = "repetition", order=None, noise_scan: bool = True) -> None:
    """An ISMRMRD file written with the ismrmrd library: one acquisition per step, p in
    user_float[0], the step index in ``counter``; a noise acquisition first."""
    import ismrmrd
    import ismrmrd.xsd as xsd

    n_step = voxel_signal.shape[1]
    kspace = analytic_kspace(voxel_signal, x_rel, n_read, fov).astype(np.complex64)
    fov_mm = fov * 1e3
    enc = xsd.encodingType(
        encodedSpace=xsd.encodingSpaceType(
            matrixSize=xsd.matrixSizeType(x=n_read, y=1, z=1),
            fieldOfView_mm=xsd.fieldOfViewMm(x=fov_mm, y=10.0, z=10.0)),
        reconSpace=xsd.encodingSpaceType(
            matrixSize=xsd.matrixSizeType(x=n_recon, y=1, z=1),
            fieldOfView_mm=xsd.fieldOfViewMm(x=fov_mm * n_recon / n_read, y=10.0, z=10.0)),
        encodingLimits=xsd.encodingLimitsType(
            repetition=xsd.limitType(minimum=0, maximum=n_step - 1, center=0)),
        trajectory=xsd.trajectoryType.CARTESIAN)
    header = xsd.ismrmrdHeader(
        experimentalConditions=xsd.experimentalConditionsType(H1resonanceFrequency_Hz=300000000),
        encoding=[enc])
    dset = ismrmrd.Dataset(str(path), "dataset", create_if_needed=True)
    dset.write_xml_header(xsd.ToXML(header))
    if noise_scan:
        noise = ismrmrd.Acquisition.from_array(np.zeros((1, n_read), dtype=np.complex64))
        noise.set_flag(ismrmrd.ACQ_IS_NOISE_MEASUREMENT)
        dset.append_acquisition(noise)
    steps = range(n_step) if order is None else order
    for i in steps:
        acq = ismrmrd.Acquisition.from_array(kspace[i][None, :])
        acq.center_sample = n_read // 2
        acq.read_dir[:] = (0.0, 1.0, 0.0)
        acq.position[:] = (5.0, offset * 1e3, 0.0)
        if counter.startswith("user"):
            acq.idx.user[int(counter[4:])] = i
        else:
            setattr(acq.idx, counter, i)
        acq.user_float[0] = p[i]
        dset.append_acquisition(acq)
    dset.close()
