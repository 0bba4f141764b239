"""Read Bruker TopSpin PFG data (``acqus``, ``acqu2s``, ``ser``, ``difflist``) with a profile.

Spectrometer-based rheo-NMR: each row of ``ser`` is one gradient step, a readout acquired under
a read gradient (so its Fourier transform is the 1D profile). Parameter files and the binary
``ser`` are read by nmrglue (``nmrglue.bruker.read``, which knows TopSpin's ``(0..n)`` arrays,
``BYTORDA`` and ``DTYPA``); granmri checks the sizes, the file length (each FID starts on a
1024-byte boundary) and the gradient list itself, and turns readouts into profiles with the
convention of :mod:`._instrument`.

Parameter -> SI mapping
    TD (acqus) = real + imaginary points per readout; TD (acqu2s) = gradient steps.
    delta = 2 * P[30] (us), Delta = D[20] (s) for the usual bipolar (DOSY-type) programs;
    override with ``delta`` / ``Delta``. Gradients: ``difflist`` (one per line, G/cm;
    1 G/cm = 0.01 T/m), or ``grad_file`` in ``grad_units``; p = gamma g delta Delta.
    Digital-filter group delay ``GRPDLY`` (points; else nmrglue's ``DECIM``/``DSPFVS`` table):
    the echo centre is TD/4 + GRPDLY complex points, divided out as a phase ramp.
    Position: TopSpin records no field of view: give ``fov`` (m), or ``read_gradient`` (T/m),
    then FOV = 2 pi SW_h / (gamma G_read); x_n = offset + (n - N // 2) FOV / N.
"""

from __future__ import annotations

import math
import os
import warnings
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
    provenance_json,
    read_number_list,
    read_positions,
    require,
)
from .hdf5 import PFGSignal

__all__ = ["is_topspin_folder", "read_topspin", "topspin_folder"]

_DTYPA = {0: ("i4", 4), 2: ("f8", 8)}


def topspin_folder(path: str | os.PathLike) -> Path:
    """The experiment folder of ``path`` (the folder, or the folder of its ser/acqus)."""
    path = Path(path)
    if path.is_file() and path.name in ("ser", "acqus", "acqu2s", "difflist"):
        return path.parent
    return path


def is_topspin_folder(path: str | os.PathLike) -> bool:
    """Whether ``path`` is (a file inside) a TopSpin experiment folder with a ``ser`` file."""
    folder = topspin_folder(path)
    return folder.is_dir() and (folder / "acqus").is_file() and (folder / "ser").is_file()


def read_topspin(path: str | os.PathLike, *, fov: float | None = None,
                 read_gradient: float | None = None, offset: float = 0.0,
                 grad_file: str | os.PathLike | None = None, grad_units: str = "G/cm",
                 delta: float | None = None, Delta: float | None = None,
                 echo_centre: float | None = None, flip_velocity: bool = False,
                 attrs: dict[str, Any] | None = None) -> PFGSignal:
    """Read a TopSpin PFG experiment folder into a :class:`PFGSignal` (SI units).

    Parameters
    ----------
    path : path-like
        Experiment folder (or its ``ser`` / ``acqus``). Read only.
    fov : float, optional
        Field of view along the read direction, m.
    read_gradient : float, optional
        Read gradient, T/m (FOV = 2 pi SW_h / (gamma G)); one of ``fov`` or this is required.
    offset : float
        Position of the FOV centre, m.
    grad_file : path-like, optional
        Gradient list (one value per line) instead of the folder's ``difflist``.
    grad_units : str
        Unit of the gradient list (default G/cm, TopSpin's); "s/m" means the list holds p.
    delta, Delta : float, optional
        Gradient pulse duration and separation, s (default 2 P[30] and D[20]).
    echo_centre : float, optional
        Index (complex points) of the echo centre before the group delay (default TD/4).
    flip_velocity : bool
        Negate p.
    attrs : dict, optional
        Extra metadata.

    Returns
    -------
    PFGSignal
        ``attrs`` record the provenance (``import_parameters``: parameter -> raw value).

    Raises
    ------
    InputError, FileFormatError
        Naming the parameter or file that cannot be interpreted.
    """
    folder = topspin_folder(path)
    src = str(folder)
    if not is_topspin_folder(folder):
        raise FileFormatError("ser", "missing", "a TopSpin experiment folder with acqus, "
                              "acqu2s and ser", src)
    if grad_units not in GRADIENT_UNITS or grad_units in ("%", "fraction"):
        raise InputError("grad_units", grad_units, "T/m, mT/m, G/cm or s/m")
    if (fov is None) == (read_gradient is None):
        raise InputError("fov", fov, "either the field of view (--fov-mm) or the read "
                         "gradient (--read-gradient-mT-per-m): TopSpin records neither")
    for name, value in (("fov", fov), ("read_gradient", read_gradient), ("delta", delta),
                        ("Delta", Delta)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise InputError(name, value, "a finite positive number")
    ng = require("nmrglue", "TopSpin data")
    used: dict[str, Any] = {}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # nmrglue warns for absent optional files
            dic = ng.bruker.read_acqus_file(str(folder))
    except Exception as err:
        raise FileFormatError("acqus", f"unparsable ({_reason(err)})", "TopSpin JCAMP-DX "
                              "parameter files", src) from None
    acqus, acqu2s = dic.get("acqus"), dic.get("acqu2s")
    if acqus is None or acqu2s is None:
        raise FileFormatError("acqu2s" if acqus else "acqus", "missing", "acqus and acqu2s "
                              "(a 2D PFG series)", src)

    def par(table: dict, name: str, key: str, expected: str):
        if key not in table:
            raise FileFormatError(f"{name}:{key}", "missing", expected, src)
        used[f"{name}:{key}"] = table[key]
        return table[key]

    td = _int(par(acqus, "acqus", "TD", "points per readout"), "acqus:TD", src)
    n_step = _int(par(acqu2s, "acqu2s", "TD", "the number of gradient steps"), "acqu2s:TD", src)
    aq_mod = acqus.get("AQ_mod", 3)
    used["acqus:AQ_mod"] = aq_mod
    if aq_mod not in (1, 3):
        raise FileFormatError("acqus:AQ_mod", aq_mod, "1 (qsim) or 3 (DQD): complex "
                              "readouts (qf and qseq data are real)", src)
    dtypa = acqus.get("DTYPA", 0)
    used["acqus:DTYPA"] = dtypa
    if dtypa not in _DTYPA:
        raise FileFormatError("DTYPA", dtypa, "0 (int32) or 2 (float64)", src)
    bytorda = acqus.get("BYTORDA", 0)
    used["acqus:BYTORDA"] = bytorda
    if bytorda not in (0, 1):
        raise FileFormatError("BYTORDA", bytorda, "0 (little endian) or 1 (big endian)", src)
    if td < 2 or td % 2:
        raise FileFormatError("acqus:TD", td, "an even number of real + imaginary points", src)
    code, item = _DTYPA[dtypa]
    block = -(-td * item // 1024) * 1024
    expected = n_step * block
    size = (folder / "ser").stat().st_size
    if size != expected:
        what = "truncated" if size < expected else "longer than the parameters say"
        raise FileFormatError("ser", f"{size} bytes ({what})", f"{expected} bytes = "
                              f"{n_step} FIDs (acqu2s TD) x {block} bytes (acqus TD = {td}, "
                              "1024-byte blocks)", src)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _, data = ng.bruker.read(str(folder), read_pulseprogram=False, read_procs=False)
    except Exception as err:
        raise FileFormatError("ser", f"unreadable ({_reason(err)})", "TopSpin binary data",
                              src) from None
    data = np.asarray(data).reshape(n_step, -1)[:, :td // 2].astype(np.complex128)
    # gradient list
    if grad_file is None:
        gpath, gname = folder / "difflist", "difflist"
    else:
        gpath, gname = Path(grad_file), Path(grad_file).name
    if not gpath.is_file():
        raise FileFormatError(gname, "missing", "the gradient list (one value per line, "
                              f"{grad_units}); or give --grad-file", src)
    gvalues = read_number_list(gpath, gname, src)
    used[gname] = gvalues
    if gvalues.size != n_step:
        raise FileFormatError(gname, f"{gvalues.size} values", f"{n_step} = acqu2s TD, the "
                              "number of FIDs in ser", src)
    if delta is None and grad_units != "s/m":
        p30 = _array_item(acqus, "P", 30, "acqus:P[30]", src)
        used["acqus:P[30]"] = p30
        delta = 2 * p30 * 1e-6 if p30 > 0 else None
        if delta is None:
            raise FileFormatError("acqus:P[30]", p30, "a positive gradient pulse length (us; "
                                  "delta = 2 P30), or --delta-ms", src)
    if Delta is None and grad_units != "s/m":
        d20 = _array_item(acqus, "D", 20, "acqus:D[20]", src)
        used["acqus:D[20]"] = d20
        Delta = d20 if d20 > 0 else None
        if Delta is None:
            raise FileFormatError("acqus:D[20]", d20, "a positive diffusion time (s; "
                                  "Delta = D20), or --Delta-ms", src)
    p, gradient = gradient_to_p(gvalues, grad_units, g_max=None, delta=delta, Delta=Delta,
                                field=gname, src=src)
    # digital filter group delay
    grpdly = float(acqus.get("GRPDLY", -1) or -1)
    if grpdly < 0:
        dspfvs, decim = acqus.get("DSPFVS"), acqus.get("DECIM")
        table = getattr(ng.bruker, "bruker_dsp_table", {})
        grpdly = float(table.get(dspfvs, {}).get(decim, 0.0)) if dspfvs is not None and \
            dspfvs < 14 else 0.0
        used["acqus:DSPFVS"], used["acqus:DECIM"] = dspfvs, decim
    else:
        used["acqus:GRPDLY"] = grpdly
    n = data.shape[1]
    centre = (n // 2 if echo_centre is None else echo_centre) + grpdly
    if fov is None:
        sw = float(par(acqus, "acqus", "SW_h", "the spectral width (Hz)"))
        fov = 2 * math.pi * sw / (GAMMA_PROTON * read_gradient)
    profile = kspace_to_profile(data, centre)
    position = read_positions(n, fov, offset)
    if flip_velocity:
        p = -p
    out = dict(attrs or {})
    if delta is not None:
        out.setdefault("delta_s", delta)
        out.setdefault("Delta_s", Delta)
    out.update(imported_from=folder.name, import_format="topspin",
               import_pulse_program=str(acqus.get("PULPROG", "")),
               import_p_rule=(f"p = {gname} [s/m]" if grad_units == "s/m" else
                              f"p = gamma * {gname} [{grad_units}] * delta * Delta, "
                              "delta = 2 P30, Delta = D20 unless given"),
               import_fov_m=fov, import_read_offset_m=offset, import_group_delay=grpdly,
               import_echo_index=centre, import_flip_velocity=bool(flip_velocity),
               import_word_type=f"DTYPA={dtypa}, BYTORDA={bytorda}",
               import_profile_convention="rho = fftshift(ifft(ifftshift(s))) along read; "
               "x = offset + (n - N//2) FOV/N",
               import_parameters=provenance_json(used))
    if gradient is not None:
        out["import_gradient_T_per_m"] = gradient
    return finish_signal(profile, p, position, out, src)


def _reason(err: Exception) -> str:
    return str(err).splitlines()[0] if str(err) else type(err).__name__


def _int(value, name: str, src: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise FileFormatError(name, value, "a positive integer", src)
    return int(value)


def _array_item(table: dict, key: str, index: int, name: str, src: str) -> float:
    values = table.get(key)
    try:
        return float(values[index])
    except (TypeError, ValueError, IndexError):
        raise FileFormatError(name, "missing", "a number", src) from None
