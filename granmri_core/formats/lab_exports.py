"""Read PFG signals exported by spectrometer software (``.npz``, ``.mat``, CSV).

The result is a validated :class:`~granmri_core.formats.hdf5.PFGSignal` in SI units, ready
for :func:`~granmri_core.formats.hdf5.write_signal`. Supported exports:

``.npz`` (``numpy.savez``) and ``.mat`` (MATLAB v4-v7.2, ``scipy.io.loadmat``)
    Arrays ``signal`` (complex, shape (n_voxel, n_p); a 1-D array is one voxel)
    *or* ``real`` and ``imag`` (same shape), ``p`` (n_p,) and ``position``
    (n_voxel,); optional ``s0`` (n_voxel,). Units of ``p`` and ``position`` are
    given by the caller (``p_units``, ``position_units``; default s/m and m).
    MATLAB row or column vectors are accepted for ``p``, ``position``, ``s0``.

CSV, long format (one row per voxel and p value; comment lines start with ``#``)
    Columns ``position_m`` or ``position_mm``, ``p_s_per_m`` or ``p_s_per_mm``,
    ``real``, ``imag``; other columns are ignored. The column names carry the
    units. Voxels are the distinct positions in order of first appearance; each
    voxel's rows, in file order, give its p sequence, which must be the same for
    every voxel (any order, repeats allowed).

The paper labels p in "s mm^-1" but its numbers are s/m (p = gamma g delta Delta:
g = 0.34 T/m, delta = 1 ms, Delta = 3.5 ms give 318 s/m), so choose the unit by
the numbers, not the label. When ``delta_s`` and ``Delta_s`` are known the
gradient implied by the largest |p| is recorded (``implied_g_max_T_per_m``) as a
check.
"""

from __future__ import annotations

import math
import os
import struct
import warnings
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from .._validate import choice
from ..errors import FileFormatError, InputError
from ..units import GAMMA_PROTON, MM
from .hdf5 import PFGSignal

__all__ = ["ALL_FORMATS", "FORMATS", "INSTRUMENT_FORMATS", "P_UNITS", "POSITION_UNITS",
           "detect_format", "read_lab_signal", "read_signal_export"]

#: Supported export formats (also the file extensions recognised).
FORMATS = ("npz", "mat", "csv")
#: Instrument formats: Bruker ParaVision scan folders, Bruker TopSpin experiment folders,
#: ISMRMRD / MRD files (:mod:`.paravision`, :mod:`.topspin`, :mod:`.mrd`).
INSTRUMENT_FORMATS = ("paravision", "topspin", "mrd")
ALL_FORMATS = FORMATS + INSTRUMENT_FORMATS
#: Accepted units of p and their factor to s/m.
P_UNITS = {"s/m": 1.0, "s/mm": 1 / MM}
#: Accepted units of position and their factor to m.
POSITION_UNITS = {"m": 1.0, "mm": MM}

_CSV_P = {"p_s_per_m": "s/m", "p_s_per_mm": "s/mm"}
_CSV_POSITION = {"position_m": "m", "position_mm": "mm"}


def read_signal_export(path: str | os.PathLike, *, fmt: str | None = None,
                       p_units: str | None = None, position_units: str | None = None,
                       attrs: dict[str, Any] | None = None) -> PFGSignal:
    """Read a spectrometer export into a :class:`PFGSignal` (SI units).

    Parameters
    ----------
    path : path-like
        The export file (read only; never modified).
    fmt : {"npz", "mat", "csv"}, optional
        Format; by default taken from the file extension.
    p_units : {"s/m", "s/mm"}, optional
        Unit of ``p`` in ``.npz``/``.mat`` files (default s/m). For CSV the column
        name gives the unit; a ``p_units`` that contradicts it is an error.
    position_units : {"m", "mm"}, optional
        Unit of ``position`` (default m), with the same CSV rule.
    attrs : dict, optional
        Metadata for the signal (``source``, ``delta_s``, ``Delta_s``,
        ``particle_radius_m``, ``noise_sigma``, ``description``, ...).

    Returns
    -------
    PFGSignal
        ``signal`` complex128 (n_voxel, n_p), ``p`` in s/m, ``position`` in m;
        ``attrs`` holds ``attrs`` plus the provenance of the import
        (``imported_from``, ``import_format``, ``import_p_units``,
        ``import_position_units``, and ``implied_g_max_T_per_m`` when
        ``delta_s`` and ``Delta_s`` are given).

    Raises
    ------
    InputError
        For a bad argument (unknown format or unit, unit contradicting a CSV header).
    FileFormatError
        If the file is missing or unreadable, or an array or column is missing,
        mistyped, mis-shaped, non-finite or inconsistent.
    """
    src = str(path)
    fmt = _format_of(Path(path), fmt)
    _check_choice("p_units", p_units, P_UNITS)
    _check_choice("position_units", position_units, POSITION_UNITS)
    if not Path(path).is_file():
        raise FileFormatError("file", "not found", f"an existing .{fmt} file", src)
    if fmt == "csv":
        data, p_units, position_units = _read_csv(Path(path), src, p_units, position_units)
    else:
        arrays = _load_npz(path, src) if fmt == "npz" else _load_mat(path, src)
        data = _assemble(arrays, src)
        p_units = p_units or "s/m"
        position_units = position_units or "m"
    meta = dict(attrs or {})
    meta.update(imported_from=Path(path).name, import_format=fmt, import_p_units=p_units,
                import_position_units=position_units)
    p = data["p"] * P_UNITS[p_units]
    position = data["position"] * POSITION_UNITS[position_units]
    try:
        signal = PFGSignal(signal=data["signal"], p=p, position=position, s0=data.get("s0"),
                           attrs=meta)
    except InputError as err:
        if err.field.startswith("attrs."):  # the caller's metadata, not the file, is at fault
            raise
        raise FileFormatError(err.field, err.value, err.expected, source=src) from None
    if "delta_s" in meta and "Delta_s" in meta:
        signal.attrs["implied_g_max_T_per_m"] = float(
            np.max(np.abs(signal.p)) / (GAMMA_PROTON * meta["delta_s"] * meta["Delta_s"]))
    return signal


def detect_format(path: str | os.PathLike) -> str:
    """The format of ``path``: an instrument folder or file by its content, else the extension.

    Raises
    ------
    InputError
        For a folder that is neither a ParaVision nor a TopSpin folder, or an unknown
        extension.
    """
    from .mrd import is_mrd_file
    from .paravision import is_scan_folder
    from .topspin import is_topspin_folder

    path = Path(path)
    if is_scan_folder(path):
        return "paravision"
    if is_topspin_folder(path):
        return "topspin"
    if path.suffix.lower() in (".h5", ".hdf5", ".mrd") and is_mrd_file(path):
        return "mrd"
    if path.is_dir():
        raise InputError("input", str(path), "a ParaVision scan folder (acqp, method, fid or "
                         "rawdata.job0) or a TopSpin experiment folder (acqus, acqu2s, ser)")
    return _format_of(path, None)


def read_lab_signal(path: str | os.PathLike, *, fmt: str | None = None,
                    attrs: dict[str, Any] | None = None, **options) -> PFGSignal:
    """Read any supported lab file (exports and instrument data) into a :class:`PFGSignal`.

    Parameters
    ----------
    path : path-like
        Export file, ParaVision scan folder, TopSpin folder or ISMRMRD file (read only).
    fmt : str, optional
        One of :data:`ALL_FORMATS`; default :func:`detect_format`.
    attrs : dict, optional
        Metadata for the signal.
    **options
        Keyword arguments of the reader: :func:`read_signal_export` (``p_units``,
        ``position_units``), :func:`~.paravision.read_paravision`,
        :func:`~.topspin.read_topspin` or :func:`~.mrd.read_mrd`.

    Raises
    ------
    InputError, FileFormatError
        As the reader does; an option the format does not take is an InputError.
    """
    if fmt is not None and fmt not in ALL_FORMATS:
        raise InputError("format", fmt, "one of " + ", ".join(ALL_FORMATS))
    fmt = fmt or detect_format(path)
    if fmt in FORMATS:
        reader = read_signal_export
        options = {"fmt": fmt, **options}
    elif fmt == "paravision":
        from .paravision import read_paravision as reader
    elif fmt == "topspin":
        from .topspin import read_topspin as reader
    else:
        from .mrd import read_mrd as reader
    import inspect

    accepted = inspect.signature(reader).parameters
    for key, value in options.items():
        if key not in accepted and value not in (None, False):
            raise InputError(key, value, f"an option of another format (not read by {fmt})")
    options = {k: v for k, v in options.items() if k in accepted}
    return reader(path, attrs=attrs, **options)


# --------------------------------------------------------------------------- arguments
def _format_of(path: Path, fmt: str | None) -> str:
    if fmt is not None:
        _check_choice("fmt", fmt, FORMATS)
        return fmt
    suffix = path.suffix.lower().lstrip(".")
    if suffix not in FORMATS:
        raise InputError("format", path.suffix or "(no extension)",
                         "a .npz, .mat or .csv file, or an explicit format", str(path))
    return suffix


def _check_choice(name: str, value, choices) -> None:
    choice(name, value, choices, allow_none=True,
           expected="one of " + ", ".join(repr(c) for c in choices))


# --------------------------------------------------------------------------- npz / mat
def _load_npz(path, src: str) -> dict[str, np.ndarray]:
    # np.load is given an open file: on a corrupt archive it leaks a handle it opened itself.
    with open(path, "rb") as fh:
        try:
            archive = np.load(fh, allow_pickle=False)
        except Exception:  # any parse failure of an untrusted file means "not an npz"
            raise FileFormatError("file", "unreadable",
                                  "an .npz archive (numpy.savez); truncated or another format?",
                                  src) from None
        if not isinstance(archive, np.lib.npyio.NpzFile):
            raise FileFormatError("file", "a single .npy array",
                                  "an .npz archive of named arrays", src)
        with archive:
            arrays = {}
            for name in archive.files:
                try:
                    arrays[name] = archive[name]
                except ValueError:  # object arrays need pickle: refused
                    raise FileFormatError(name, "object (pickled) array", "a numeric array",
                                          src) from None
                except Exception:
                    raise FileFormatError(name, "unreadable data",
                                          "a readable array (file truncated?)", src) from None
            return arrays


#: MAT v5 data types (MATLAB "MAT-File Format", table 1-1) and their item sizes (0: variable).
_MAT_TYPES = {1: 1, 2: 1, 3: 2, 4: 2, 5: 4, 6: 4, 7: 4, 9: 8, 12: 8, 13: 8, 14: 0, 15: 0,
              16: 0, 17: 2, 18: 4}
_MI_MATRIX, _MI_COMPRESSED = 14, 15
#: Array classes holding numbers (mxDOUBLE_CLASS ... mxUINT64_CLASS) and characters.
_MX_NUMERIC, _MX_CHAR = range(6, 16), 4
_MAT_MAX_INFLATED = 2**31


def _check_mat_tags(path, src: str) -> None:
    """Walk every data element of a MAT v5 file (compressed ones inflated) before scipy does.

    scipy's compiled v5 reader trusts the file: a damaged type code indexes past its tables,
    and a complex flag without imaginary part or a data size that disagrees with the
    dimensions makes it read past its buffers; either kills the process (SIGSEGV, SIGBUS)
    instead of raising. Type codes, sizes and numeric arrays' element counts are checked
    here. v4 and v7.3 files (and non-MAT files) are left to scipy, which refuses them cleanly.
    """
    with open(path, "rb") as fh:
        data = fh.read()
    if len(data) < 128 or 0 in data[:4] or data[126:128] not in (b"IM", b"MI"):
        return
    big = data[126:128] == b"MI"
    if data[124 if big else 125] != 1:  # not version 0x0100 (v7.3 is HDF5 and 0x0200)
        return
    order = ">" if big else "<"

    def fail(what: str, where: int):
        raise FileFormatError("file", f"{what} at byte {where}",
                              "a MATLAB .mat file (damaged data element?)", src)

    def elements(buf: bytes, pos: int, end: int, top: bool):
        """(type, start, size) of the data elements in buf[pos:end]."""
        out = []
        while pos < end:
            if end - pos < 8:
                if top:
                    break  # trailing bytes after the last element: scipy ignores them
                fail("truncated data element tag", pos)
            word, nbytes = struct.unpack_from(order + "II", buf, pos)
            if word >> 16:  # small data element: type and size packed into one word
                mtype, size, start, step = word & 0xFFFF, word >> 16, pos + 4, 8
                if size > 4:
                    fail(f"small data element of {size} bytes", pos)
            else:
                mtype, size, start = word, nbytes, pos + 8
                step = 8 + size + (0 if mtype == _MI_COMPRESSED else (-size) % 8)
            if mtype not in _MAT_TYPES:
                fail(f"data type {mtype}", pos)
            if start + size > end:
                fail(f"data element of {size} bytes past the end", pos)
            out.append((mtype, start, size))
            pos += step
        return out

    def matrix(buf: bytes, start: int, size: int, depth: int) -> None:
        sub = elements(buf, start, start + size, False)
        if not sub:
            return  # an empty matrix
        if len(sub) < 3 or sub[0][0] != 6 or sub[0][2] != 8 or sub[1][0] != 5 \
                or sub[1][2] % 4:
            fail("array without flags, dimensions and name", start)
        flags = struct.unpack_from(order + "I", buf, sub[0][1])[0]
        cls, is_complex = flags & 0xFF, bool(flags & 0x800)
        dims = struct.unpack_from(f"{order}{sub[1][2] // 4}i", buf, sub[1][1])
        if any(d < 0 for d in dims):
            fail(f"negative dimension {dims}", sub[1][1])
        count = math.prod(dims)
        if cls in _MX_NUMERIC or cls == _MX_CHAR:
            parts = sub[3:]
            if len(parts) != 1 + (is_complex and cls != _MX_CHAR):
                fail(f"{len(parts)} data part(s) of a {'complex' if is_complex else 'real'} "
                     "array", start)
            for mtype, at, nbytes in parts:
                item = _MAT_TYPES[mtype]
                if item and nbytes != count * item:
                    fail(f"{nbytes} bytes of data for dimensions {dims}", at)
        for mtype, at, nbytes in sub[3:]:
            if mtype == _MI_MATRIX and depth < 64:  # cells, struct fields, objects
                matrix(buf, at, nbytes, depth + 1)

    def top_level(buf: bytes, top: bool, depth: int) -> None:
        for mtype, at, nbytes in elements(buf, 128 if top else 0, len(buf), top):
            if mtype == _MI_MATRIX:
                matrix(buf, at, nbytes, depth)
            elif mtype == _MI_COMPRESSED and depth < 64:
                inflater = zlib.decompressobj()
                try:
                    inner = inflater.decompress(buf[at:at + nbytes], _MAT_MAX_INFLATED)
                except zlib.error:
                    fail("corrupt compressed data element", at)
                if inflater.unconsumed_tail:
                    fail(f"compressed element inflating past {_MAT_MAX_INFLATED} bytes", at)
                top_level(inner, False, depth + 1)

    top_level(data, True, 0)


def _load_mat(path, src: str) -> dict[str, np.ndarray]:
    from scipy import io as sio

    _check_mat_tags(path, src)
    try:
        raw = sio.loadmat(path, squeeze_me=False, mat_dtype=False)
    except NotImplementedError:  # scipy reads v7.3 (HDF5) files not at all
        raise FileFormatError("file", "MATLAB v7.3 (HDF5)",
                              "a MATLAB v4-v7.2 .mat file (save with -v7) or an .npz export",
                              src) from None
    except Exception:
        raise FileFormatError("file", "unreadable",
                              "a MATLAB .mat file; truncated or another format?", src) from None
    return {k: v for k, v in raw.items() if not k.startswith("__")}


def _numeric(name: str, arr, src: str) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype.kind not in "fciu":
        raise FileFormatError(name, f"dtype {arr.dtype}", "a numeric array", src)
    if arr.size == 0:
        raise FileFormatError(name, f"shape {arr.shape}", "a non-empty array", src)
    return arr


def _vector(name: str, arr, src: str) -> np.ndarray:
    """1-D view of a vector given as (n,), (1, n), (n, 1) or a scalar."""
    arr = _numeric(name, arr, src)
    if (arr.ndim == 2 and 1 in arr.shape) or arr.ndim == 0:
        arr = arr.reshape(-1)
    if arr.ndim != 1:
        raise FileFormatError(name, f"shape {arr.shape}", "a vector", src)
    if np.iscomplexobj(arr):
        raise FileFormatError(name, f"dtype {arr.dtype}", "real numbers", src)
    return arr.astype(np.float64)


def _assemble(arrays: dict[str, np.ndarray], src: str) -> dict[str, np.ndarray]:
    has_signal = "signal" in arrays
    has_parts = "real" in arrays or "imag" in arrays
    if has_signal and has_parts:
        raise FileFormatError("signal", "both 'signal' and 'real'/'imag' present",
                              "either a complex 'signal' or 'real' and 'imag'", src)
    if has_signal:
        sig = _numeric("signal", arrays["signal"], src)
        if not np.iscomplexobj(sig):
            raise FileFormatError("signal", f"dtype {sig.dtype}",
                                  "complex values (or give 'real' and 'imag' arrays)", src)
    elif has_parts:
        for part in ("real", "imag"):
            if part not in arrays:
                raise FileFormatError(part, "missing", "'real' and 'imag' arrays together", src)
        re_, im_ = (_numeric(k, arrays[k], src) for k in ("real", "imag"))
        for name, part in (("real", re_), ("imag", im_)):
            if np.iscomplexobj(part):
                raise FileFormatError(name, f"dtype {part.dtype}", "real numbers", src)
        if re_.shape != im_.shape:
            raise FileFormatError("imag", f"shape {im_.shape}",
                                  f"the shape of 'real' {re_.shape}", src)
        sig = np.empty(re_.shape, np.complex128)  # not re + 1j * im: 1j * inf is nan + inf j
        sig.real, sig.imag = re_, im_
    else:
        raise FileFormatError("signal", "missing", "a complex array 'signal', or 'real' and "
                              f"'imag' (found: {', '.join(sorted(arrays)) or 'nothing'})", src)
    for name in ("p", "position"):
        if name not in arrays:
            raise FileFormatError(name, "missing", f"an array '{name}' "
                                  f"(found: {', '.join(sorted(arrays))})", src)
    p = _vector("p", arrays["p"], src)
    position = _vector("position", arrays["position"], src)
    if sig.ndim == 1 and position.size == 1:
        sig = sig.reshape(1, -1)
    if sig.ndim != 2:
        raise FileFormatError("signal", f"shape {sig.shape}", "(n_voxel, n_p)", src)
    expected = (position.size, p.size)
    if sig.shape != expected:
        hint = " (the file looks transposed)" if sig.shape == expected[::-1] else ""
        raise FileFormatError("signal", f"shape {sig.shape}",
                              f"(n_voxel, n_p) = {expected} from 'position' and 'p'{hint}", src)
    out = {"signal": sig.astype(np.complex128), "p": p, "position": position}
    if "s0" in arrays:
        out["s0"] = _vector("s0", arrays["s0"], src)
    return out


# --------------------------------------------------------------------------- csv
def _pick_column(columns, options: dict[str, str], given: str | None, kind: str,
                 src: str) -> tuple[str, str]:
    found = [c for c in options if c in columns]
    if len(found) != 1:
        value = "missing" if not found else f"both {found[0]!r} and {found[1]!r}"
        raise FileFormatError(f"column {kind}", value,
                              f"exactly one of {', '.join(map(repr, options))} "
                              f"(header: {', '.join(map(str, columns))})", src)
    unit = options[found[0]]
    if given is not None and given != unit:
        raise InputError(f"{kind}_units", given,
                         f"{unit!r}, the unit of column {found[0]!r} (or leave it unset)", src)
    return found[0], unit


def _header_columns(columns, src: str, p_units: str | None, position_units: str | None):
    """The position and p columns and their units; FileFormatError for a missing column."""
    columns = [str(c).strip() for c in columns]
    pos_col, pos_unit = _pick_column(columns, _CSV_POSITION, position_units, "position", src)
    p_col, p_unit = _pick_column(columns, _CSV_P, p_units, "p", src)
    for col in ("real", "imag"):
        if col not in columns:
            raise FileFormatError(f"column {col}", "missing",
                                  f"a column {col!r} (header: {', '.join(columns)})", src)
    return pos_col, pos_unit, p_col, p_unit


def _read_csv(path: Path, src: str, p_units: str | None,
              position_units: str | None) -> tuple[dict[str, np.ndarray], str, str]:
    import pandas as pd

    options = {"comment": "#", "skipinitialspace": True, "dtype": str,
               "keep_default_na": False, "index_col": False}
    def read(**extra):
        with warnings.catch_warnings():
            # index_col=False: rows longer than the header must not silently turn their first
            # field into an index and shift every column; pandas warns instead, an error here.
            warnings.simplefilter("error", pd.errors.ParserWarning)
            return pd.read_csv(path, **options, **extra)

    try:
        try:
            frame = read()
        except pd.errors.ParserWarning:
            # pandas also warns for empty trailing fields (a delimiter ending every row) when
            # "" is not NA: with "" as NA only real extra values warn again
            frame = read(na_values=[""]).fillna("")
    except pd.errors.ParserWarning:
        # a header missing a column is the likelier cause: name it if so
        _header_columns(pd.read_csv(path, nrows=0, **options).columns, src, p_units,
                        position_units)
        raise FileFormatError("file", "rows with more fields than the header",
                              "a comma-separated table with one value per header column",
                              src) from None
    except pd.errors.EmptyDataError:
        raise FileFormatError("file", "empty", "a CSV file with a header and data rows",
                              src) from None
    except (pd.errors.ParserError, UnicodeDecodeError, ValueError) as err:
        raise FileFormatError("file", f"unparsable ({str(err).splitlines()[0]})",
                              "a comma-separated text file", src) from None
    frame.columns = [str(c).strip() for c in frame.columns]
    pos_col, pos_unit, p_col, p_unit = _header_columns(frame.columns, src, p_units,
                                                       position_units)
    if len(frame) == 0:
        raise FileFormatError("file", "no data rows", "one row per voxel and p value", src)
    values = {}
    for col in (pos_col, p_col, "real", "imag"):
        text = frame[col].str.strip()
        numbers = pd.to_numeric(text, errors="coerce").to_numpy(dtype=np.float64)
        bad = ~np.isfinite(numbers)
        if bad.any():
            row = int(np.argmax(bad))
            raise FileFormatError(f"column {col}", text.iloc[row] or "(empty)",
                                  f"a finite number (data row {row + 1})", src)
        values[col] = numbers
    positions, first, voxel = np.unique(values[pos_col], return_index=True,
                                        return_inverse=True)
    # Voxels in order of first appearance, not sorted: keep the file's order.
    order = np.argsort(first, kind="stable")
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    voxel = rank[voxel]
    positions = positions[order]
    counts = np.bincount(voxel, minlength=positions.size)
    if np.any(counts != counts[0]):
        k = int(np.argmax(counts != counts[0]))
        raise FileFormatError(f"column {p_col}", f"{counts[k]} rows at {pos_col} = "
                              f"{positions[k]:g}", f"{counts[0]} rows per voxel, like the "
                              f"first voxel ({pos_col} = {positions[0]:g})", src)
    rows = np.argsort(voxel, kind="stable").reshape(positions.size, counts[0])
    p_grid = values[p_col][rows]
    if np.any(p_grid != p_grid[0]):
        k = int(np.argmax(np.any(p_grid != p_grid[0], axis=1)))
        j = int(np.argmax(p_grid[k] != p_grid[0]))
        raise FileFormatError(f"column {p_col}", f"{p_grid[k, j]:g} at {pos_col} = "
                              f"{positions[k]:g} (its p value {j + 1})",
                              f"{p_grid[0, j]:g}: the same p sequence for every voxel", src)
    signal = values["real"][rows] + 1j * values["imag"][rows]
    return {"signal": signal, "p": p_grid[0].copy(), "position": positions}, p_unit, pos_unit
