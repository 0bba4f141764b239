"""Read an ISMRMRD / MRD raw-data file (``.h5``): one readout per gradient step.

Read with the ``ismrmrd`` library (``ismrmrd.Dataset`` opened read-only, the XML header parsed by
``ismrmrd.xsd``). Noise, navigator, dummy-scan and calibration acquisitions are skipped.

Parameter -> SI mapping
    Step index: the encoding counter ``counter`` of each acquisition (``repetition`` by
    default; ``average``, ``contrast``, ``phase``, ``set``, ``segment``, ``slice`` or
    ``user0`` ... ``user7``); every step 0 ... n-1 exactly once.
    p (s/m): ``user_float[k]`` of each acquisition (``p_user_float = k``), or a list in step
    order (``p_list``). The header's diffusion element holds unsigned b-values only.
    Read axis: ``encoding[0].encodedSpace`` (matrixSize.x samples over fieldOfView_mm.x, mm),
    cropped to ``reconSpace`` (readout oversampling); k = 0 at the acquisitions'
    ``center_sample``; offset = position . read_dir (mm) of the first acquisition.
    Profile and position: :mod:`._instrument` convention (the ISMRMRD reconstructions'
    centred inverse FFT).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FileFormatError, InputError
from ._instrument import (
    finish_signal,
    kspace_to_profile,
    provenance_json,
    read_positions,
    require,
)
from .hdf5 import PFGSignal

__all__ = ["COUNTERS", "is_mrd_file", "read_mrd"]

#: Encoding counters that can hold the step index.
COUNTERS = ("repetition", "average", "contrast", "phase", "set", "segment", "slice") + tuple(
    f"user{k}" for k in range(8))
#: Acquisition flags (ISMRMRD bit numbers) of data that are not imaging readouts.
_SKIP_FLAGS = ("ACQ_IS_NOISE_MEASUREMENT", "ACQ_IS_NAVIGATION_DATA", "ACQ_IS_DUMMYSCAN_DATA",
               "ACQ_IS_PARALLEL_CALIBRATION", "ACQ_IS_PHASECORR_DATA",
               "ACQ_IS_RTFEEDBACK_DATA", "ACQ_IS_HPFEEDBACK_DATA")


def is_mrd_file(path: str | os.PathLike, dataset: str = "dataset") -> bool:
    """Whether ``path`` is an HDF5 file holding an ISMRMRD dataset (``xml`` and ``data``)."""
    import h5py

    path = Path(path)
    if not path.is_file():
        return False
    try:
        with h5py.File(path, "r") as h5:
            group = h5.get(dataset)
            return isinstance(group, h5py.Group) and "xml" in group and "data" in group
    except (OSError, ValueError):
        return False


def read_mrd(path: str | os.PathLike, *, counter: str = "repetition",
             p_user_float: int | None = None, p_list=None, dataset: str = "dataset",
             delta: float | None = None, Delta: float | None = None,
             flip_velocity: bool = False, attrs: dict[str, Any] | None = None) -> PFGSignal:
    """Read an ISMRMRD file into a :class:`PFGSignal` (SI units).

    Parameters
    ----------
    path : path-like
        The ``.h5`` file (opened read-only).
    counter : str
        Encoding counter holding the gradient-step index (:data:`COUNTERS`).
    p_user_float : int, optional
        Index k of ``user_float[k]`` holding p (s/m) in every acquisition.
    p_list : array-like, optional
        p per step (s/m), in step order; instead of ``p_user_float``.
    dataset : str
        Name of the dataset group.
    delta, Delta : float, optional
        Gradient duration and separation, s (recorded; gives the implied g_max).
    flip_velocity : bool
        Negate p.
    attrs : dict, optional
        Extra metadata.

    Returns
    -------
    PFGSignal

    Raises
    ------
    InputError, FileFormatError
        Naming the header field, counter or argument that cannot be interpreted.
    """
    src = str(path)
    if counter not in COUNTERS:
        raise InputError("counter", counter, "one of " + ", ".join(COUNTERS))
    if (p_user_float is None) == (p_list is None):
        raise InputError("p", "missing" if p_user_float is None else "given twice",
                         "either the user float holding p (--mrd-p-user-float K) or a p list "
                         "(--p-list FILE)")
    if p_user_float is not None and not (isinstance(p_user_float, int) and
                                         0 <= p_user_float < 8):
        raise InputError("p_user_float", p_user_float, "an index 0 ... 7")
    for name, value in (("delta", delta), ("Delta", Delta)):
        if value is not None and not (math.isfinite(value) and value > 0):
            raise InputError(name, value, "a finite positive number")
    ismrmrd = require("ismrmrd", "ISMRMRD files")
    if not Path(path).is_file():
        raise FileFormatError("file", "not found", "an existing ISMRMRD .h5 file", src)
    if not is_mrd_file(path, dataset):
        raise FileFormatError(dataset, "no ISMRMRD dataset", f"an HDF5 file with group "
                              f"'{dataset}' holding 'xml' and 'data'", src)
    try:
        dset = ismrmrd.Dataset(str(path), dataset, mode="r")
    except Exception as err:
        raise FileFormatError("file", f"unreadable ({_reason(err)})", "an ISMRMRD file",
                              src) from None
    with dset:
        try:
            xml = dset.read_xml_header()
            header = ismrmrd.xsd.CreateFromDocument(xml)
            enc = header.encoding[0]
            n_enc = int(enc.encodedSpace.matrixSize.x)
            fov_enc = float(enc.encodedSpace.fieldOfView_mm.x) * 1e-3
            n_rec = int(enc.reconSpace.matrixSize.x)
        except Exception as err:
            raise FileFormatError("xml", f"unparsable header ({_reason(err)})", "an ISMRMRD "
                                  "header with encoding[0] encodedSpace and reconSpace",
                                  src) from None
        try:
            acqs = _read_acquisitions(ismrmrd, path, dataset)
        except Exception as err:
            raise FileFormatError("data", f"unreadable ({_reason(err)})", "ISMRMRD "
                                  "acquisitions", src) from None
    skip = [getattr(ismrmrd, name) for name in _SKIP_FLAGS if hasattr(ismrmrd, name)]
    acqs = [a for a in acqs if not any(a.is_flag_set(f) for f in skip)]
    if len(acqs) < 3:
        raise FileFormatError("data", f"{len(acqs)} imaging acquisitions", "one per gradient "
                              "step (at least 3)", src)
    if not (fov_enc > 0 and math.isfinite(fov_enc)):
        raise FileFormatError("encodedSpace.fieldOfView_mm.x", fov_enc * 1e3, "a positive "
                              "field of view (mm)", src)
    steps = []
    for i, acq in enumerate(acqs):
        if acq.active_channels != 1:
            raise FileFormatError("active_channels", acq.active_channels, "one receiver "
                                  f"channel (acquisition {i}; combine coils first)", src)
        if acq.number_of_samples != n_enc:
            raise FileFormatError("number_of_samples", acq.number_of_samples,
                                  f"{n_enc} = encodedSpace.matrixSize.x (acquisition {i})", src)
        idx = acq.idx.user[int(counter[4:])] if counter.startswith("user") else \
            getattr(acq.idx, counter)
        steps.append(int(idx))
    steps = np.asarray(steps)
    n_step = len(acqs)
    if sorted(steps.tolist()) != list(range(n_step)):
        raise FileFormatError(f"idx.{counter}", _short(steps), f"each step 0 ... {n_step - 1} "
                              f"exactly once ({n_step} acquisitions)", src)
    order = np.argsort(steps)
    kspace = np.stack([acqs[j].data[0] for j in order]).astype(np.complex128)
    if p_user_float is not None:
        p = np.asarray([acqs[j].user_float[p_user_float] for j in order], dtype=np.float64)
        p_rule = f"p = user_float[{p_user_float}] [s/m]"
    else:
        p = np.asarray(p_list, dtype=np.float64).ravel()
        if p.size != n_step:
            raise FileFormatError("p list", f"{p.size} values", f"{n_step} = the number of "
                                  "acquisitions (gradient steps)", src)
        p_rule = "p from the given list (s/m), in step order"
    centre = int(acqs[order[0]].center_sample) or n_enc // 2
    first = acqs[order[0]]
    offset = float(np.dot(np.asarray(first.position, dtype=float),
                          np.asarray(first.read_dir, dtype=float))) * 1e-3
    profile = kspace_to_profile(kspace, centre)
    position = read_positions(n_enc, fov_enc, offset)
    keep = n_enc
    if 0 < n_rec < n_enc:
        keep = n_rec
        start = (n_enc - keep) // 2
        profile, position = profile[:, start:start + keep], position[start:start + keep]
    if flip_velocity:
        p = -p
    out = dict(attrs or {})
    if delta is not None:
        out.setdefault("delta_s", delta)
    if Delta is not None:
        out.setdefault("Delta_s", Delta)
    out.update(imported_from=Path(path).name, import_format="mrd", import_p_rule=p_rule,
               import_counter=counter, import_fov_m=fov_enc, import_read_offset_m=offset,
               import_echo_index=centre, import_voxels_kept=keep,
               import_flip_velocity=bool(flip_velocity),
               import_profile_convention="rho = fftshift(ifft(ifftshift(s))) along read; "
               "x = offset + (n - N//2) FOV/N",
               import_parameters=provenance_json({
                   "encodedSpace.matrixSize.x": n_enc,
                   "encodedSpace.fieldOfView_mm.x": fov_enc * 1e3,
                   "reconSpace.matrixSize.x": n_rec, "center_sample": centre,
                   "position": list(first.position), "read_dir": list(first.read_dir),
                   f"idx.{counter}": steps.tolist()}))
    return finish_signal(profile, p, position, out, src)


def _read_acquisitions(ismrmrd, path, dataset: str) -> list:
    """All acquisitions, read in one HDF5 call (``Dataset.read_acquisition`` reads the compound
    records one at a time, ~10 ms each); headers decoded by ``ismrmrd.Acquisition`` and data
    laid out as ``read_acquisition`` does (channels x samples, complex64)."""
    import h5py

    with h5py.File(path, "r") as h5:
        records = h5[dataset]["data"][()]
    acqs = []
    for rec in records:
        acq = ismrmrd.Acquisition(rec["head"])
        acq.data[:] = rec["data"].view(np.complex64).reshape(acq.active_channels,
                                                             acq.number_of_samples)
        acqs.append(acq)
    return acqs


def _reason(err: Exception) -> str:
    return str(err).splitlines()[0] if str(err) else type(err).__name__


def _short(values: np.ndarray) -> str:
    text = " ".join(str(v) for v in values[:10])
    return text + (" ..." if values.size > 10 else "")
