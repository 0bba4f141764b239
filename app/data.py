"""Files the dashboard may open, uploads, and the data sets read from them (no Panel).

- :class:`FileCatalog` lists the data files of the served folders and resolves
  a picked name to a path that cannot leave them (no ``..``, no absolute
  paths, no symlinks pointing out).
- :func:`save_upload` validates an uploaded file (size cap, name, content
  signature) and stores it in a private folder.
- :func:`load_dataset` reads a signal file, a trajectory file or a profile CSV
  into a :class:`DataSet`; every failure is a
  :class:`~granmri_core.errors.FileFormatError` naming the file and field.
"""

from __future__ import annotations

import itertools
import os
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import pandas as pd

from granmri_core._atomic import atomic_path
from granmri_core.errors import FileFormatError, InputError
from granmri_core.formats import hdf5 as gio
from granmri_core.formats import tables
from granmri_core.units import MIB

__all__ = [
    "DATA_SUFFIXES",
    "LAB_SUFFIXES",
    "HDF5_SUFFIXES",
    "is_mrd",
    "is_instrument_folder",
    "DEFAULT_MAX_UPLOAD_BYTES",
    "CASE_ROLES",
    "ROLES",
    "DEM_TRANSLATIONAL",
    "PROFILE_COLUMNS",
    "FileCatalog",
    "DataSet",
    "signal_role",
    "load_dataset",
    "read_profile_table",
    "save_upload",
    "safe_name",
    "scene_of",
]

#: Suffixes of the files the dashboard can load: granmri HDF5 (signals, trajectories),
#: profile CSVs, and lab exports of measured signals (:mod:`granmri_core.formats.lab_exports`).
DATA_SUFFIXES = (".h5", ".hdf5", ".mrd", ".csv", ".npz", ".mat")
#: HDF5 suffixes: granmri signal / trajectory files, or ISMRMRD raw data (read with
#: :func:`granmri_core.formats.mrd.read_mrd`).
HDF5_SUFFIXES = (".h5", ".hdf5", ".mrd")
#: Lab-export suffixes (read with :func:`granmri_core.formats.lab_exports.read_signal_export`).
LAB_SUFFIXES = (".npz", ".mat")
#: Default upload cap, bytes (200 MiB).
DEFAULT_MAX_UPLOAD_BYTES = 200 * MIB
#: Simulated case -> legend role (the paper's cases 1-3).
CASE_ROLES = {"translation": "case 1 (translation)", "rotation": "case 2 (rotation)",
              "both": "case 3 (both)"}
#: The translational part <u^2> of a DEM average, drawn beside its apparent kappa_2 in the
#: variance panel (not a data set of its own: :func:`app.plotdata.profile_table` adds it).
DEM_TRANSLATIONAL = "DEM translational ⟨u²⟩"
ROLES = ("experiment", *CASE_ROLES.values(), "simulation", "DEM average", "profile",
         DEM_TRANSLATIONAL)
#: Profile columns the dashboard plots (display units, as in the CSVs).
PROFILE_COLUMNS = ("position_mm", "velocity_mm_per_s", "velocity_err_mm_per_s",
                   "variance_mm2_per_s2", "variance_err_mm2_per_s2",
                   "omega_variance_rad2_per_s2", "omega_variance_err_rad2_per_s2")

#: Files listed per served folder at most (a huge tree must not stall the page).
_MAX_LISTED = 5000
_MAX_CSV_ROWS = 1_000_000
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]+")
_VERSIONS = itertools.count(1)


def scene_of(key: str) -> str:
    """The scene of a served-file key: the folder holding the file
    (``example_experiments/d060_U41_mu05/experiment.h5`` -> ``d060_U41_mu05``; a file
    directly in a served folder: that folder's label; a file served alone: "")."""
    parts = [p for p in str(key).replace("\\", "/").split("/") if p]
    return parts[-2] if len(parts) >= 2 else ""


def safe_name(text: str, default: str = "granmri") -> str:
    """``text`` reduced to a harmless file-name stem."""
    return _UNSAFE.sub("_", str(text)).strip("._") or default


# --------------------------------------------------------------------------- catalog
class FileCatalog:
    """The data files the dashboard may open: served folders and named files.

    Parameters
    ----------
    paths : iterable of path-like
        Folders (searched recursively, symlinked folders not followed) and
        single files. A missing path raises :class:`InputError`.

    Notes
    -----
    Files are addressed by *keys*: ``<folder name>/<relative path>`` for files
    under a served folder, the bare file name for files given one by one.
    :meth:`resolve` accepts only such keys and re-checks on every call that the
    real path (symlinks resolved) lies inside its served folder, so a key cannot
    reach anything else even if the folder changes after listing.
    """

    def __init__(self, paths: Iterable[str | os.PathLike] = ()):
        self.roots: dict[str, Path] = {}
        self.files: dict[str, Path] = {}
        for raw in paths:
            path = Path(raw).expanduser()
            if not path.exists():
                raise InputError("path", str(raw), "an existing file or folder to serve")
            real = path.resolve()
            if real.is_dir():
                self.roots[self._unique(real.name or "root", self.roots)] = real
            elif real.suffix.lower() in DATA_SUFFIXES:
                self.files[self._unique(real.name, self.files)] = real
            else:
                raise InputError("path", str(raw), f"a folder or a {'/'.join(DATA_SUFFIXES)} file")

    @staticmethod
    def _unique(name: str, taken: dict) -> str:
        key, n = name, 2
        while key in taken:
            key, n = f"{name}~{n}", n + 1
        return key

    @property
    def description(self) -> str:
        """Human-readable list of what is served."""
        parts = [str(p) for p in self.roots.values()] + [str(p) for p in self.files.values()]
        return ", ".join(parts) if parts else "nothing"

    def keys(self) -> list[str]:
        """Keys of every loadable file, sorted (folders scanned now)."""
        out = [k for k, p in self.files.items() if p.is_file()]
        for label, root in self.roots.items():
            found = []
            for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
                if Path(dirpath) != root and is_instrument_folder(dirpath):
                    if _inside(Path(dirpath), root):  # a scan folder is one entry
                        found.append(f"{label}/{Path(dirpath).relative_to(root).as_posix()}")
                    dirnames[:] = []
                    continue
                dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
                for fname in sorted(filenames):
                    if fname.startswith(".") or Path(fname).suffix.lower() not in DATA_SUFFIXES:
                        continue
                    full = Path(dirpath) / fname
                    if _inside(full, root) and full.resolve().is_file():
                        found.append(f"{label}/{full.relative_to(root).as_posix()}")
                if len(found) >= _MAX_LISTED:
                    break
            out.extend(found[:_MAX_LISTED])
        return sorted(out)

    def resolve(self, key: str) -> Path:
        """Real path of a listed file.

        Raises
        ------
        InputError
            For an absolute path, a ``..`` component, a key outside every served
            folder, a symlink resolving outside its folder, a missing file or an
            unsupported suffix.
        """
        expected = "a file inside the served folders"
        if not isinstance(key, str) or not key or "\x00" in key:
            raise InputError("file", key, expected)
        if key.startswith(("/", "\\", "~")) or re.match(r"^[A-Za-z]:", key):
            raise InputError("file", key, f"{expected} (absolute paths are refused)")
        parts = key.replace("\\", "/").split("/")
        if ".." in parts:
            raise InputError("file", key, f"{expected} ('..' is refused)")
        if key in self.files:
            path = self.files[key]
            if not path.is_file():
                raise InputError("file", key, "an existing file (it was removed)")
            return path
        label, rel = parts[0], [p for p in parts[1:] if p not in ("", ".")]
        if label not in self.roots or not rel:
            raise InputError("file", key, expected)
        root = self.roots[label]
        candidate = root.joinpath(*rel)
        if not _inside(candidate, root):
            raise InputError("file", key, f"{expected} (a link points outside)")
        real = candidate.resolve()
        if real.is_dir() and is_instrument_folder(real):
            return real
        if not real.is_file():
            raise InputError("file", key, "an existing file or instrument scan folder")
        if real.suffix.lower() not in DATA_SUFFIXES:
            raise InputError("file", key, f"a {'/'.join(DATA_SUFFIXES)} file")
        return real


def is_instrument_folder(path: str | os.PathLike) -> bool:
    """Whether ``path`` is itself an instrument scan folder the core reads: a Bruker
    ParaVision scan (``acqp``, ``method``) or a TopSpin experiment (``acqus``, ``ser``)."""
    path = Path(path)
    if not path.is_dir():
        return False
    from granmri_core.formats.paravision import is_scan_folder
    from granmri_core.formats.topspin import is_topspin_folder

    return ((path / "acqp").is_file() and is_scan_folder(path)) or (
        (path / "acqus").is_file() and is_topspin_folder(path))


def _inside(path: Path, root: Path) -> bool:
    """True if ``path`` with every symlink resolved lies inside ``root`` (resolved)."""
    try:
        return path.resolve().is_relative_to(root)
    except (OSError, RuntimeError):  # symlink loop
        return False


# --------------------------------------------------------------------------- data sets
@dataclass
class DataSet:
    """One loaded file (or a product computed from one).

    Attributes
    ----------
    name : str
        Unique display name.
    kind : {"signal", "trajectories", "profile"}
    role : str
        Legend role: one of :data:`ROLES`.
    path : Path or None
        Where it was read from (``None`` for computed products).
    signal : PFGSignal, optional
        ``kind == "signal"``.
    frame : pandas.DataFrame, optional
        ``kind == "profile"``: the CSV, columns in display units (``position_mm``, ...).
    info : dict, optional
        ``kind == "trajectories"``: :func:`granmri_core.formats.hdf5.trajectory_info`.
    scene : str
        The scene (experiment folder) it belongs to, e.g. ``d060_U41_mu05`` ("" if
        unknown: an upload); products inherit their source's.
    key : str
        Where it came from in the user's terms: the served-file key, the uploaded
        file's name, or what it was computed from (never a server path).
    """

    name: str
    kind: str
    role: str
    path: Path | None = None
    signal: gio.PFGSignal | None = None
    frame: pd.DataFrame | None = None
    info: dict[str, Any] | None = None
    scene: str = ""
    key: str = ""
    version: int = field(default_factory=lambda: next(_VERSIONS))

    @property
    def radius_m(self) -> float | None:
        """Particle radius recorded with the data, m (``None`` if unknown)."""
        if self.signal is not None:
            r = self.signal.attrs.get("particle_radius_m")
            return float(r) if r else None
        if self.info is not None:
            radius = self.info.get("attrs", {}).get("particle_radius_m")
            return float(radius) if radius else None
        return None


def signal_role(signal: gio.PFGSignal) -> str:
    """Legend role of a signal from its ``source``/``case`` attributes."""
    if signal.attrs.get("source") == "simulation":
        return CASE_ROLES.get(signal.attrs.get("case"), "simulation")
    return "experiment"


def load_dataset(path: str | os.PathLike, name: str | None = None,
                 instrument: dict[str, Any] | None = None,
                 mrd: dict[str, Any] | None = None) -> DataSet:
    """Read a signal file, a trajectory file, a profile CSV, an ISMRMRD file or an
    instrument scan folder.

    ``instrument``: keyword arguments of the core's instrument reader
    (:func:`granmri_core.formats.lab_exports.read_lab_signal`, e.g. ``grad_param``,
    ``grad_units``, ``delta_param``, ``Delta_param``) for a scan folder; ``mrd``: those
    of :func:`granmri_core.formats.mrd.read_mrd` (``counter``, ``p_user_float`` or
    ``p_list``) for an ISMRMRD file (an HDF5 file without granmri's ``granmri_kind``).

    Raises
    ------
    FileFormatError
        The file is not one of the supported kinds or fails its reader's validation.
    """
    path = Path(path)
    src = str(path)
    name = name or path.stem
    suffix = path.suffix.lower()
    if path.is_dir():
        from granmri_core.formats.lab_exports import read_lab_signal

        if not is_instrument_folder(path):
            raise FileFormatError("folder", path.name, "a ParaVision scan folder (acqp, method, "
                                  "fid or rawdata.job0) or a TopSpin folder (acqus, ser)",
                                  source=src)
        sig = read_lab_signal(path, attrs={"source": "experiment",
                                           "description": f"instrument folder {path.name}"},
                              **(instrument or {}))
        return DataSet(name=name, kind="signal", role="experiment", path=path, signal=sig)
    if suffix in HDF5_SUFFIXES:
        if is_mrd(path):
            from granmri_core.formats.lab_exports import read_lab_signal

            sig = read_lab_signal(path, fmt="mrd", attrs={
                "source": "experiment", "description": f"ISMRMRD file {path.name}"},
                **(mrd if mrd is not None else {"p_user_float": 0}))
            return DataSet(name=name, kind="signal", role="experiment", path=path, signal=sig)
        kind = _hdf5_kind(path)
        if kind == gio.SIGNAL_KIND:
            sig = gio.read_signal(path)
            return DataSet(name=name, kind="signal", role=signal_role(sig), path=path, signal=sig)
        info = gio.trajectory_info(path)
        return DataSet(name=name, kind="trajectories", role="simulation", path=path, info=info)
    if suffix in LAB_SUFFIXES:
        from granmri_core.formats.lab_exports import read_signal_export

        sig = read_signal_export(path, attrs={"source": "experiment",
                                              "description": f"lab export {path.name}"})
        return DataSet(name=name, kind="signal", role="experiment", path=path, signal=sig)
    if suffix == ".csv":
        frame = read_profile_table(path)
        return DataSet(name=name, kind="profile", role=_profile_role(frame), path=path, frame=frame)
    raise FileFormatError("file", path.name, f"a {'/'.join(DATA_SUFFIXES)} file", source=src)


def is_mrd(path: str | os.PathLike) -> bool:
    """Whether ``path`` is an ISMRMRD file (an HDF5 file with a ``dataset`` group holding
    ``xml`` and ``data``, and no granmri ``granmri_kind``)."""
    path = Path(path)
    if path.suffix.lower() not in HDF5_SUFFIXES or not path.is_file():
        return False
    from granmri_core.formats.mrd import is_mrd_file

    try:
        with h5py.File(path, "r") as h5:
            if h5.attrs.get("granmri_kind") is not None:
                return False
    except OSError:
        return False
    return is_mrd_file(path)


def _hdf5_kind(path: Path) -> str:
    src = str(path)
    if not path.is_file():
        raise FileFormatError("file", "not found", "an existing HDF5 file", source=src)
    try:
        with h5py.File(path, "r") as h5:
            kind = gio._py(h5.attrs.get("granmri_kind"))
    except OSError:
        raise FileFormatError("file", "unreadable", "an HDF5 file (it is truncated or "
                              "another format)", source=src) from None
    if kind not in (gio.SIGNAL_KIND, gio.TRAJECTORY_KIND):
        raise FileFormatError("attrs.granmri_kind", kind,
                              f"'{gio.SIGNAL_KIND}' (signal) or '{gio.TRAJECTORY_KIND}' "
                              "(trajectories)", source=src)
    return kind


def read_profile_table(path: str | os.PathLike) -> pd.DataFrame:
    """Read a profile CSV (``granmri process`` or ``granmri average`` output) for plotting.

    Unlike :func:`granmri_core.processing.profile.read_profile_csv` (one exact format, and its
    settings) this takes any table with a ``position_mm`` column and at least one of
    ``velocity_mm_per_s``, ``variance_mm2_per_s2``, ``omega_variance_rad2_per_s2`` (``#``
    comment lines allowed); every column the dashboard plots must be numeric and finite (NaN
    allowed: a voxel without a value).

    Raises
    ------
    FileFormatError
    """
    src = str(path)
    frame = tables.read_csv(path, comment="#", max_rows=_MAX_CSV_ROWS)
    if "position_mm" not in frame.columns:
        raise FileFormatError("columns", list(frame.columns)[:6], "a 'position_mm' column", src)
    plotted = [c for c in _READ_COLUMNS if c in frame.columns]
    if len(plotted) < 2:
        raise FileFormatError("columns", list(frame.columns)[:6],
                              "velocity_mm_per_s, variance_mm2_per_s2 or "
                              "omega_variance_rad2_per_s2 besides position_mm", src)
    if len(frame) == 0:
        raise FileFormatError("rows", 0, "at least one data row", src)
    for col in plotted:
        frame[col] = tables.column_values(frame, col, src, allow_nan=col != "position_mm")
    return frame


_READ_COLUMNS = (*PROFILE_COLUMNS, "rotational_variance_mm2_per_s2",
                 "rotational_variance_err_mm2_per_s2")


def _profile_role(frame: pd.DataFrame) -> str:
    # A fitted profile records its window; a direct average has none.
    return "profile" if "p_max_s_per_m" in frame.columns else "DEM average"


def save_upload(filename: str, data: bytes | str, directory: str | os.PathLike, *,
                max_bytes: int = DEFAULT_MAX_UPLOAD_BYTES) -> Path:
    """Validate an uploaded file and store it in ``directory``; return its path.

    Parameters
    ----------
    filename : str
        The name the browser sent (only its final component is used).
    data : bytes or str
        File content (browsers deliver text files as ``str``).
    directory : path-like
        Private upload folder (created if needed).
    max_bytes : int
        Size cap.

    Raises
    ------
    InputError
        Empty or over-size content, a name without a supported suffix, an HDF5
        name whose content has no HDF5 signature, or a CSV that is not UTF-8 text.
    """
    if isinstance(data, str):
        data = data.encode("utf-8")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise InputError("upload", type(data).__name__, "file content (bytes)")
    data = bytes(data)
    if len(data) > max_bytes:
        raise InputError("upload size", f"{len(data)} bytes",
                         f"at most {max_bytes} bytes ({max_bytes / MIB:g} MB)", source=filename)
    if len(data) == 0:
        raise InputError("upload size", "0 bytes", "a non-empty file", source=filename)
    base = Path(str(filename).replace("\\", "/")).name
    stem, suffix = Path(base).stem, Path(base).suffix.lower()
    if suffix not in DATA_SUFFIXES:
        raise InputError("upload name", base or filename,
                         f"a {'/'.join(DATA_SUFFIXES)} file", source=filename)
    if suffix in HDF5_SUFFIXES and not _has_hdf5_signature(data):
        raise FileFormatError("file", "no HDF5 signature",
                              "an HDF5 file (signal, trajectories or ISMRMRD)", source=base)
    if suffix == ".npz" and not data.startswith(b"PK"):
        raise FileFormatError("file", "not a zip archive", "a numpy .npz export (numpy.savez)",
                              source=base)
    if suffix == ".csv":
        try:
            data[:65536].decode("utf-8")
        except UnicodeDecodeError as err:
            if err.start < 65536 - 4:  # not just a character cut at the boundary
                raise FileFormatError("file", "binary content", "a UTF-8 text CSV",
                                      source=base) from None
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    safe = safe_name(stem, "upload")
    target = directory / f"{safe}{suffix}"
    n = 2
    while target.exists():
        target = directory / f"{safe}-{n}{suffix}"
        n += 1
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)
    return target


def _has_hdf5_signature(data: bytes) -> bool:
    # The superblock sits at 0, 512, 1024, 2048, ... (after an optional user block).
    offset = 0
    while offset + 8 <= len(data):
        if data[offset:offset + 8] == _HDF5_SIGNATURE:
            return True
        offset = 512 if offset == 0 else 2 * offset
    return False
