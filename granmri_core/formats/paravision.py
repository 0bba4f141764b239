"""Read a Bruker ParaVision scan folder (PV 5-7 ``fid``, PV 360 ``rawdata.job0``).

A scan folder holds the JCAMP-DX parameter files ``acqp`` and ``method`` and the raw data.
Parameters are parsed by brukerapi's JCAMP-DX parser (``brukerapi.jcampdx``: it reads
ParaVision's ``( n )`` arrays wrapped at 80 columns, ``<...>`` strings and structs; nmrglue's
``read_jcamp`` drops those arrays with a warning). The binary data are read with numpy, because
brukerapi picks the ``fid`` layout from the pulse-program name and has none for a 1D profile
per gradient step nor for custom methods.

Raw data
    Word type ``GO_raw_data_format`` (``GO_32BIT_SGN_INT``, ``GO_16BIT_SGN_INT``,
    ``GO_32BIT_FLOAT``); for ``rawdata.jobN`` first the ``ACQ_ScanPipeJobSettings`` storage type;
    PV 360 (no GO_* parameters) else ``ACQ_word_size`` (``_32_BIT``, ``_16_BIT``), the order
    brukerapi's ``properties_rawdata_core.json`` uses. Byte order ``BYTORDA``.
    Interleaved real/imaginary words, ``ACQ_size[0]`` of them per scan (PV 360: ``ACQ_jobs[0][0]``);
    with ``GO_block_size = Standard_KBlock_Format`` each scan is padded to a multiple of
    1024 bytes. Scans = prod(``ACQ_size[1:]``) x ``NI`` x ``NR`` (PV 360: checked against the
    stored-scan count of ``ACQ_jobs``); the file size must be exactly that.
    ``AQ_mod = qsim`` data are conjugated (otherwise velocity and position come out mirrored).

Gradient steps (one 1D profile per step; the step loop is the one of ``ACQ_size[1]``
(``dim1``), ``NI`` or ``NR`` whose length is the number of steps, all others 1)
    FLOWMAP, ``FlowMode = FourierFlowImaging``
        p_i = f_i pi / ``FlowResolution`` (cm/s), f_i the non-zero column of
        ``FlowEncGradMatrix`` (one row per step of ``FlowEncLoop``).
    Diffusion-weighted methods (``PVM_DwGradAmp``)
        g_i = ``PVM_DwGradAmp``_i / 100 * g_max, g_max [T/m] = ``PVM_GradCalConst`` [Hz/mm]
        * 1e3 / (gamma / 2 pi); delta = ``PVM_DwGradDur``, Delta = ``PVM_DwGradSep`` (ms);
        p = gamma g delta Delta.
    Custom methods
        ``grad_param`` names the gradient list (in ``method`` or ``acqp``) and ``grad_units``
        its unit; delta and Delta from ``delta_param`` / ``Delta_param`` (ms) or given.

Profile
    Module :mod:`._instrument` convention: centred inverse FFT along read, echo centre from
    ``PVM_EchoPosition`` (%, default 50), x_n = offset + (n - N // 2) FOV / N with FOV =
    ``ACQ_fov[0]`` (cm; else ``PVM_Fov[0] * PVM_AntiAlias[0]``, mm) and offset
    ``PVM_ReadOffset[0]`` (mm; else ``ACQ_read_offset[0]``, else 0). Anti-alias oversampling is
    cropped to the central ``PVM_Matrix[0]`` voxels. Positions are along the scanner's read
    direction: subtract the inner wall's position to get the Couette profile axis.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FileFormatError, InputError
from ..units import GAMMA_PROTON
from ._instrument import (
    GRADIENT_UNITS,
    finish_signal,
    gradient_to_p,
    kspace_to_profile,
    positive_scalar,
    provenance_json,
    read_positions,
    require,
)
from .hdf5 import PFGSignal

__all__ = ["Q_LOOPS", "is_scan_folder", "read_paravision", "scan_folder"]

#: Where the gradient-step loop can be: ACQ_size[1], NI or NR.
Q_LOOPS = ("dim1", "NI", "NR")
_GO_TYPES = {"GO_32BIT_SGN_INT": "i4", "GO_16BIT_SGN_INT": "i2", "GO_32BIT_FLOAT": "f4"}
_WORD_SIZES = {"_32_BIT": "i4", "_16_BIT": "i2"}
_STORE_TYPES = {"STORE_32bit_signed": "i4", "STORE_64bit_float": "f8"}
_BYTE_ORDERS = {"little": "<", "big": ">"}
#: gamma / 2 pi in Hz/T: PVM_GradCalConst (Hz/mm) / this * 1e3 is g_max in T/m.
_GAMMA_BAR = GAMMA_PROTON / (2 * math.pi)


def is_scan_folder(path: str | os.PathLike) -> bool:
    """Whether ``path`` is (a file inside) a ParaVision scan folder."""
    try:
        folder = scan_folder(path)
    except InputError:
        return False
    return (folder / "acqp").is_file() and (folder / "method").is_file()


def scan_folder(path: str | os.PathLike) -> Path:
    """The scan folder of ``path`` (the folder itself, or the folder of its acqp/method/fid)."""
    path = Path(path)
    if path.is_dir():
        return path
    if path.is_file() and (path.name in ("acqp", "method", "fid")
                           or path.name.startswith("rawdata.job")):
        return path.parent
    raise InputError("input", str(path), "a ParaVision scan folder (with acqp, method and fid "
                     "or rawdata.job0)")


class _Params:
    """Parameters of one JCAMP-DX file, values parsed on demand; errors name the parameter."""

    def __init__(self, path: Path, src: str):
        jcampdx = require("brukerapi.jcampdx", "ParaVision parameter files")
        self.name = path.name
        self.src = src
        if not path.is_file():
            raise FileFormatError(path.name, "missing", "a ParaVision scan folder with acqp "
                                  "and method", src)
        try:
            self.params = jcampdx.JCAMPDX.read_jcampdx(path)
        except Exception as err:  # any failure on an untrusted file means "not JCAMP-DX"
            reason = str(err).splitlines()[0] if str(err) else type(err).__name__
            raise FileFormatError(path.name, f"unparsable ({reason})",
                                  "a JCAMP-DX parameter file as ParaVision writes it",
                                  src) from None

    def __contains__(self, key: str) -> bool:
        return key in self.params

    def get(self, key: str, default: Any = None) -> Any:
        if key not in self.params:
            return default
        try:
            return self.params[key].value
        except Exception:
            raise FileFormatError(f"{self.name}:{key}", self.raw(key),
                                  "a value as its size bracket declares", self.src) from None

    def raw(self, key: str) -> str:
        par = self.params[key]
        text = f"{par.size_str} {par.val_str}".strip()
        return " ".join(text.split())


class _Scan:
    """acqp and method of a scan folder, looked up together (method first)."""

    def __init__(self, folder: Path, src: str):
        self.acqp = _Params(folder / "acqp", src)
        self.method = _Params(folder / "method", src)
        self.src = src
        self.used: dict[str, str] = {}

    def where(self, key: str) -> _Params | None:
        for params in (self.method, self.acqp):
            if key in params:
                return params
        return None

    def get(self, key: str, default: Any = None) -> Any:
        params = self.where(key)
        if params is None:
            return default
        self.used[f"{params.name}:{key}"] = params.raw(key)
        return params.get(key)

    def need(self, key: str, expected: str) -> Any:
        if self.where(key) is None:
            raise FileFormatError(key, "missing", expected, self.src)
        return self.get(key)

    def text(self, key: str, default: str | None = None) -> str | None:
        value = self.get(key)
        return default if value is None else str(value).strip()

    def int_list(self, key: str, default=None) -> list[int] | None:
        value = self.get(key)
        if value is None:
            return default
        arr = np.atleast_1d(np.asarray(value))
        try:
            out = arr.astype(np.float64).ravel()
        except (TypeError, ValueError):
            raise FileFormatError(key, self.raw(key), "integers", self.src) from None
        if not np.all(np.isfinite(out)) or np.any(out != np.round(out)) or np.any(out < 0):
            raise FileFormatError(key, self.raw(key), "non-negative integers", self.src)
        return [int(v) for v in out]

    def floats(self, key: str) -> np.ndarray | None:
        value = self.get(key)
        if value is None:
            return None
        try:
            arr = np.atleast_1d(np.asarray(value)).astype(np.float64)
        except (TypeError, ValueError):
            raise FileFormatError(key, self.raw(key), "numbers", self.src) from None
        if not np.all(np.isfinite(arr)):
            raise FileFormatError(key, self.raw(key), "finite numbers", self.src)
        return arr

    def raw(self, key: str) -> str:
        params = self.where(key)
        return "missing" if params is None else params.raw(key)


def read_paravision(path: str | os.PathLike, *, grad_param: str | None = None,
                    grad_units: str | None = None, g_max: float | None = None,
                    delta: float | None = None, Delta: float | None = None,
                    delta_param: str | None = None, Delta_param: str | None = None,
                    q_loop: str | None = None, flip_velocity: bool = False,
                    attrs: dict[str, Any] | None = None) -> PFGSignal:
    """Read a ParaVision scan folder into a :class:`PFGSignal` (SI units).

    Parameters
    ----------
    path : path-like
        The scan folder (or its ``acqp``, ``method``, ``fid`` or ``rawdata.job0``). Read only.
    grad_param : str, optional
        Parameter holding the signed gradient list of a custom method (one value per step).
    grad_units : {"T/m", "mT/m", "G/cm", "%", "fraction", "s/m"}, optional
        Unit of ``grad_param`` (required with it); "%" and "fraction" are of g_max,
        "s/m" means the list holds p.
    g_max : float, optional
        Maximum gradient, T/m (default from ``PVM_GradCalConst``).
    delta, Delta : float, optional
        Gradient pulse duration and separation, s; override the file's.
    delta_param, Delta_param : str, optional
        Parameters holding delta and Delta in ms (custom methods).
    q_loop : {"dim1", "NI", "NR"}, optional
        The loop over gradient steps, when it cannot be inferred.
    flip_velocity : bool
        Negate p (escape for the opposite gradient polarity convention).
    attrs : dict, optional
        Extra metadata for the signal.

    Returns
    -------
    PFGSignal
        ``signal`` (n_voxel, n_step), ``p`` s/m, ``position`` m; ``attrs`` holds the
        provenance: ``import_parameters`` (JSON: parameter -> raw value), ``import_p_rule``,
        ``import_raw_file``, ``import_word_type``, ``import_qsim_conjugated``,
        ``import_q_loop``, ``implied_g_max_T_per_m`` (when delta and Delta are known).

    Raises
    ------
    InputError
        For a bad argument or a missing library (naming the ``instruments`` extra).
    FileFormatError
        Naming the parameter it cannot interpret: unknown word type or byte order, truncated
        or over-long data, a gradient list whose length is not the number of scans, missing
        delta/Delta, several receivers or profiles per step.
    """
    folder = scan_folder(path)
    src = str(folder)
    if grad_param is not None and grad_units is None:
        raise InputError("grad_units", None, "the unit of --grad-param: one of "
                         + ", ".join(GRADIENT_UNITS))
    if grad_units is not None and grad_units not in GRADIENT_UNITS:
        raise InputError("grad_units", grad_units, "one of " + ", ".join(GRADIENT_UNITS))
    if q_loop is not None and q_loop not in Q_LOOPS:
        raise InputError("q_loop", q_loop, "one of " + ", ".join(Q_LOOPS))
    for name, value in (("g_max", g_max), ("delta", delta), ("Delta", Delta)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise InputError(name, value, "a finite positive number")
    scan = _Scan(folder, src)
    method_name = scan.text("Method") or scan.text("ACQ_method") or "unknown"
    p, gradient, meta = _p_values(scan, method_name, grad_param, grad_units, g_max, delta, Delta,
                                  delta_param, Delta_param)
    raw_file, kspace, scans_meta = _read_raw(folder, scan, len(p), meta["field"], q_loop,
                                             src)
    if scan.text("AQ_mod") == "qsim":
        kspace = np.conj(kspace)
    profile, position, pos_meta = _profile(scan, kspace)
    if flip_velocity:
        p = -p
    out = dict(attrs or {})
    for key in ("delta_s", "Delta_s"):
        if meta.get(key) is not None:
            out.setdefault(key, meta[key])
    out.update(imported_from=folder.name, import_format="paravision",
               import_method=method_name, import_raw_file=raw_file,
               import_p_rule=meta["rule"], import_qsim_conjugated=scan.text("AQ_mod") == "qsim",
               import_flip_velocity=bool(flip_velocity),
               import_profile_convention="rho = fftshift(ifft(ifftshift(s))) along read; "
               "x = offset + (n - N//2) FOV/N", **scans_meta, **pos_meta)
    if gradient is not None:
        out["import_gradient_T_per_m"] = gradient
    if meta.get("g_max") is not None:
        out["import_g_max_T_per_m"] = meta["g_max"]
    out["import_parameters"] = provenance_json(scan.used)
    return finish_signal(profile, p, position, out, src)


# --------------------------------------------------------------------------- gradients
def _one_column(scan: _Scan, key: str, values: np.ndarray) -> np.ndarray:
    """A gradient list given per step (n,) or per step and axis (n, 3): the one used axis."""
    if values.ndim == 1:
        return values
    values = values.reshape(values.shape[0], -1)
    used = np.flatnonzero(np.any(values != 0, axis=0))
    if used.size != 1:
        raise FileFormatError(key, scan.raw(key), "gradients along one axis only (one "
                              "non-zero column)", scan.src)
    return values[:, used[0]]


def _duration(scan: _Scan, given: float | None, param: str | None, default_param: str | None,
              name: str) -> float | None:
    """delta or Delta in s: given, else the named parameter (ms), else the method's."""
    if given is not None:
        return given
    key = param or default_param
    if key is None:
        return None
    if scan.where(key) is None:
        if param is None:
            return None
        raise FileFormatError(key, "missing", f"the parameter holding {name} (ms)", scan.src)
    return positive_scalar(key, scan.get(key), scan.src, 1e-3)


def _g_max(scan: _Scan, given: float | None) -> float | None:
    if given is not None:
        return given
    if scan.where("PVM_GradCalConst") is None:
        return None
    return positive_scalar("PVM_GradCalConst", scan.get("PVM_GradCalConst"), scan.src,
                           1e3 / _GAMMA_BAR)


def _p_values(scan: _Scan, method_name: str, grad_param, grad_units, g_max, delta, Delta,
              delta_param, Delta_param):
    src = scan.src
    meta: dict[str, Any] = {}
    if grad_param is not None:
        if scan.where(grad_param) is None:
            raise FileFormatError(grad_param, "missing", "the gradient list named by "
                                  "--grad-param (in method or acqp)", src)
        values = _one_column(scan, grad_param, scan.floats(grad_param))
        d = _duration(scan, delta, delta_param, None, "delta")
        D = _duration(scan, Delta, Delta_param, None, "Delta")
        gm = _g_max(scan, g_max) if grad_units in ("%", "fraction") else g_max
        p, gradient = gradient_to_p(values, grad_units, g_max=gm, delta=d, Delta=D,
                                    field=grad_param, src=src)
        rule = (f"p = {grad_param} [s/m]" if grad_units == "s/m" else
                f"p = gamma * {grad_param} [{grad_units}] * delta * Delta")
        meta.update(delta_s=d, Delta_s=D, g_max=gm, rule=rule, field=grad_param)
        return p, gradient, meta
    if method_name.split(":")[-1].upper() == "FLOWMAP":
        mode = scan.text("FlowMode")
        if mode != "FourierFlowImaging":
            raise FileFormatError("FlowMode", mode or "missing", "FourierFlowImaging (one "
                                  "profile per flow-encoding step)", src)
        frac = scan.floats("FlowEncGradMatrix")
        if frac is None:
            raise FileFormatError("FlowEncGradMatrix", "missing", "the flow-encoding "
                                  "gradient fractions of FLOWMAP", src)
        frac = frac.reshape(-1, 1) if frac.ndim <= 1 else frac.reshape(frac.shape[0], -1)
        used = np.flatnonzero(np.any(frac != 0, axis=0))
        if used.size != 1:
            raise FileFormatError("FlowEncGradMatrix", scan.raw("FlowEncGradMatrix"),
                                  "flow encoding along one direction (one non-zero column)",
                                  src)
        col = int(used[0])
        fractions = frac[:, col]
        n_loop = scan.int_list("FlowEncLoop")
        if n_loop is not None and n_loop[0] != fractions.size:
            raise FileFormatError("FlowEncLoop", n_loop[0], f"{fractions.size}, the rows of "
                                  "FlowEncGradMatrix", src)
        res = scan.floats("FlowResolution")
        if res is None:
            raise FileFormatError("FlowResolution", "missing", "the velocity resolution "
                                  "(cm/s) of FLOWMAP", src)
        res_v = res[col] if res.size == frac.shape[1] and res.size > 1 else res[0]
        resolution = positive_scalar("FlowResolution", res_v, src, 1e-2)
        p = fractions * math.pi / resolution
        meta.update(delta_s=delta, Delta_s=Delta, field="FlowEncGradMatrix",
                    rule="p = FlowEncGradMatrix[:, dir] * pi / FlowResolution")
        return p, None, meta
    if scan.where("PVM_DwGradAmp") is not None:
        amp = _one_column(scan, "PVM_DwGradAmp", scan.floats("PVM_DwGradAmp"))
        d = _duration(scan, delta, None, "PVM_DwGradDur", "delta")
        D = _duration(scan, Delta, None, "PVM_DwGradSep", "Delta")
        for name, value, key in (("delta", d, "PVM_DwGradDur"), ("Delta", D, "PVM_DwGradSep")):
            if value is None:
                raise FileFormatError(key, "missing", f"the diffusion gradient {name} (ms)", src)
        gm = _g_max(scan, g_max)
        if gm is None:
            raise FileFormatError("PVM_GradCalConst", "missing", "the gradient calibration "
                                  "(Hz/mm) giving g_max, or --gmax-mT-per-m", src)
        p, gradient = gradient_to_p(amp, "%", g_max=gm, delta=d, Delta=D,
                                    field="PVM_DwGradAmp", src=src)
        meta.update(delta_s=d, Delta_s=D, g_max=gm, field="PVM_DwGradAmp",
                    rule="p = gamma * PVM_DwGradAmp/100 * g_max * PVM_DwGradDur * "
                    "PVM_DwGradSep, g_max = PVM_GradCalConst / (gamma/2pi)")
        return p, gradient, meta
    raise FileFormatError("method", method_name, "FLOWMAP (FourierFlowImaging), a diffusion "
                          "method (PVM_DwGradAmp) or --grad-param NAME naming the gradient "
                          "list", src)


# --------------------------------------------------------------------------- raw data
def _word_type(scan: _Scan, raw_name: str) -> tuple[np.dtype, str]:
    src = scan.src
    order_text = scan.text("BYTORDA")
    if order_text not in _BYTE_ORDERS:
        raise FileFormatError("BYTORDA", order_text or "missing", "little or big", src)
    order = _BYTE_ORDERS[order_text]
    if raw_name.startswith("rawdata.job") and scan.where("ACQ_ScanPipeJobSettings") is not None:
        settings = scan.get("ACQ_ScanPipeJobSettings")
        first = settings[0] if isinstance(settings, list) and settings and \
            isinstance(settings[0], list) else settings
        key, table = "ACQ_ScanPipeJobSettings", _STORE_TYPES
        value = str(first[1]) if isinstance(first, list) and len(first) > 1 else str(first)
    elif scan.where("GO_raw_data_format") is not None:
        key, table = "GO_raw_data_format", _GO_TYPES
        value = scan.text(key)
    else:
        key, table = "ACQ_word_size", _WORD_SIZES
        value = scan.text(key)
    if value not in table:
        raise FileFormatError(key, value or "missing", "one of " + ", ".join(table), src)
    return np.dtype(order + table[value]), f"{key}={value}, BYTORDA={order_text}"


def _pick_raw(folder: Path, scan: _Scan) -> Path:
    fid, job0 = folder / "fid", folder / "rawdata.job0"
    if fid.is_file() and (scan.where("GO_raw_data_format") is not None or not job0.is_file()):
        return fid
    if job0.is_file():
        return job0
    raise FileFormatError("fid", "missing", "raw data: fid (PV 5-7) or rawdata.job0 (PV 360)",
                          scan.src)


def _read_raw(folder: Path, scan: _Scan, n_step: int, field: str, q_loop: str | None,
              src: str):
    raw = _pick_raw(folder, scan)
    dtype, word_meta = _word_type(scan, raw.name)
    acq_size = scan.int_list("ACQ_size")
    if not acq_size or acq_size[0] < 2 or acq_size[0] % 2:
        raise FileFormatError("ACQ_size", scan.raw("ACQ_size"), "an even number of real and "
                              "imaginary words first", src)
    receivers = scan.get("ACQ_ReceiverSelect")
    if receivers is not None:
        n_rx = sum(str(v).strip().lower() == "yes" for v in np.atleast_1d(receivers))
        if n_rx > 1:
            raise FileFormatError("ACQ_ReceiverSelect", scan.raw("ACQ_ReceiverSelect"),
                                  "one receiver channel (combine coils before import)", src)
    ni = scan.int_list("NI", [1])[0]
    nr = scan.int_list("NR", [1])[0]
    loops = {"dim1": acq_size[1] if len(acq_size) > 1 else 1, "NI": ni, "NR": nr}
    names = {"dim1": "ACQ_size[1]", "NI": "NI", "NR": "NR"}
    for k, extra in enumerate(acq_size[2:], start=2):
        if extra != 1:
            raise FileFormatError("ACQ_size", scan.raw("ACQ_size"), f"a 1D profile per step "
                                  f"(ACQ_size[{k}] = 1)", src)
    n_scan = math.prod(loops.values())
    if q_loop is None:
        found = [k for k, n in loops.items() if n == n_step]
        if not found:
            counts = ", ".join(f"{names[k]} = {n}" for k, n in loops.items())
            raise FileFormatError(field, f"{n_step} values",
                                  f"one value per scan of the step loop ({counts}; "
                                  f"{n_scan} scans)", src)
        q_loop = found[0] if len(found) == 1 else max(found, key=lambda k: loops[k])
    if loops[q_loop] != n_step:
        raise FileFormatError(field, f"{n_step} values",
                              f"{loops[q_loop]} = {names[q_loop]}, the number of scans in the "
                              "step loop", src)
    for k, n in loops.items():
        if k != q_loop and n != 1:
            raise FileFormatError(names[k], n, f"1: one profile per gradient step (the step "
                                  f"loop is {names[q_loop]})", src)
    words = acq_size[0]
    meta: dict[str, Any] = {}
    if raw.name.startswith("rawdata.job"):
        jobs = scan.get("ACQ_jobs")
        if jobs is None:
            raise FileFormatError("ACQ_jobs", "missing", "the PV 360 job description of "
                                  "rawdata.job0", src)
        job = jobs[0] if isinstance(jobs, list) and jobs and isinstance(jobs[0], list) \
            else jobs
        try:
            words = int(job[0])
            stored = int(job[6]) if len(job) == 9 else int(job[-1])
        except (TypeError, ValueError, IndexError):
            raise FileFormatError("ACQ_jobs", scan.raw("ACQ_jobs"), "a job struct (scanSize, "
                                  "..., nStoredScans, chan, <job0>)", src) from None
        if words < 2 or words % 2:
            raise FileFormatError("ACQ_jobs", scan.raw("ACQ_jobs"), "an even scan size",
                                  src)
        if stored != n_scan:
            raise FileFormatError("ACQ_jobs", scan.raw("ACQ_jobs"), f"{n_scan} stored scans "
                                  "(ACQ_size[1:] x NI x NR)", src)
        block_words = words
    elif scan.text("GO_block_size") == "Standard_KBlock_Format":
        block_words = -(-words * dtype.itemsize // 1024) * 1024 // dtype.itemsize
    else:
        block_words = words
    expected = n_scan * block_words * dtype.itemsize
    size = raw.stat().st_size
    if size != expected:
        what = "truncated" if size < expected else "longer than the parameters say"
        raise FileFormatError(raw.name, f"{size} bytes ({what})",
                              f"{expected} bytes = {n_scan} scans x {block_words} words of "
                              f"{dtype.itemsize} bytes (ACQ_size, NI, NR, GO_block_size)", src)
    data = np.fromfile(raw, dtype=dtype).reshape(n_scan, block_words)[:, :words]
    data = data.astype(np.float64)
    kspace = data[:, 0::2] + 1j * data[:, 1::2]
    if q_loop == "NI":
        order = scan.int_list("ACQ_obj_order")
        if order is not None and len(order) == ni and sorted(order) == list(range(ni)):
            steps = np.empty_like(kspace)
            steps[np.asarray(order)] = kspace
            kspace = steps
            meta["import_obj_order"] = np.asarray(order, dtype=np.int64)
    meta.update(import_word_type=word_meta, import_q_loop=names[q_loop],
                import_block_words=int(block_words), import_scans=int(n_scan))
    return raw.name, kspace, meta


# --------------------------------------------------------------------------- profile
def _profile(scan: _Scan, kspace: np.ndarray):
    src = scan.src
    n = kspace.shape[1]
    echo = scan.floats("PVM_EchoPosition")
    centre = n // 2 if echo is None else n * float(echo[0]) / 100.0
    if not 0 <= centre < n:
        raise FileFormatError("PVM_EchoPosition", scan.raw("PVM_EchoPosition"),
                              "a percentage in [0, 100)", src)
    acq_fov = scan.floats("ACQ_fov")
    if acq_fov is not None:
        fov = positive_scalar("ACQ_fov", acq_fov[0], src, 1e-2)
    else:
        pvm_fov = scan.floats("PVM_Fov")
        if pvm_fov is None:
            raise FileFormatError("ACQ_fov", "missing", "the field of view (ACQ_fov, cm, or "
                                  "PVM_Fov, mm)", src)
        anti = scan.floats("PVM_AntiAlias")
        fov = positive_scalar("PVM_Fov", pvm_fov[0], src, 1e-3) * (
            1.0 if anti is None else positive_scalar("PVM_AntiAlias", anti[0], src))
    offset_mm = scan.floats("PVM_ReadOffset")
    if offset_mm is None:
        offset_mm = scan.floats("ACQ_read_offset")
    offset = 0.0 if offset_mm is None else float(offset_mm[0]) * 1e-3
    profile = kspace_to_profile(kspace, centre)
    position = read_positions(n, fov, offset)
    matrix = scan.int_list("PVM_Matrix")
    keep = n
    if matrix is not None and 0 < matrix[0] < n:
        keep = matrix[0]
        start = (n - keep) // 2
        profile = profile[:, start:start + keep]
        position = position[start:start + keep]
    elif matrix is not None and matrix[0] > n:
        raise FileFormatError("PVM_Matrix", scan.raw("PVM_Matrix"), f"at most {n} read "
                              "points (the acquired readout)", src)
    meta = {"import_fov_m": fov, "import_read_offset_m": offset, "import_read_points": n,
            "import_echo_index": centre, "import_voxels_kept": keep}
    return profile, position, meta
