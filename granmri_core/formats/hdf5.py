"""granmri's HDF5 file formats: PFG signal files and DEM trajectory files.

Both formats are documented in the README ("File formats"). Readers validate
everything and raise :class:`~granmri_core.errors.FileFormatError` naming the
file, the field and what was expected; writers are atomic (temporary file in
the target directory, then rename) and never leave partial output.
"""

from __future__ import annotations

import dataclasses
import os
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .._atomic import atomic_path
from .._validate import choice, number
from ..errors import FileFormatError, GranmriError, InputError

__all__ = [
    "SCHEMA_VERSION",
    "PFGSignal",
    "Geometry",
    "Trajectories",
    "read_signal",
    "write_signal",
    "read_trajectories",
    "write_trajectories",
    "trajectory_info",
]

SCHEMA_VERSION = 1
SIGNAL_KIND = "pfg_signal"
TRAJECTORY_KIND = "dem_trajectories"
SOURCES = ("experiment", "simulation")
CASES = ("translation", "rotation", "both")
GEOMETRY_KINDS = ("couette", "box")
#: Refuse to load datasets declaring more elements than this (a corrupt or
#: hostile header must not exhaust memory): 2**31 complex values is 32 GiB.
MAX_ELEMENTS = 2**31
_FLOAT_ATTRS = ("delta_s", "Delta_s", "particle_radius_m", "noise_sigma")


def _fail(source, field_name, value, expected):
    raise FileFormatError(field_name, value, expected, source=source)


def _check_finite(name: str, arr: np.ndarray, source: str | None) -> None:
    bad = ~np.isfinite(arr)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InputError(
            name, f"{int(bad.sum())} non-finite value(s), first at index {first}",
            "finite numbers only", source=source,
        )


# --------------------------------------------------------------------------- signal
@dataclass
class PFGSignal:
    """A 1D-resolved PFG signal S(y, p).

    Attributes
    ----------
    signal : ndarray, complex128, shape (n_voxel, n_p)
        Complex signal (arbitrary units) per voxel and p value.
    p : ndarray, float64, shape (n_p,)
        Inverse variable p = gamma * integral g(t) t dt, in s/m.
    position : ndarray, float64, shape (n_voxel,)
        Voxel centres along the profile axis, m (Couette: distance from the inner wall).
    s0 : ndarray, float64, shape (n_voxel,), optional
        Known p = 0 signal per voxel (simulations: sum of volume fractions).
    attrs : dict
        Metadata: ``source``, ``case``, ``delta_s``, ``Delta_s``, ``particle_radius_m``,
        ``noise_sigma``, ``description`` and any provenance the producer recorded.
    samples : ndarray, complex128, shape (n_sample, n_voxel, n_p), optional
        Simulations: the signal of each sample (encoding window), summed over its particles;
        ``signal`` is their sum over samples (to rounding), so leave-one-sample-out
        replicates ``signal - samples[i]`` give a jackknife ensemble error.
    s0_samples : ndarray, float64, shape (n_sample, n_voxel), optional
        The p = 0 volumes of each sample (required with ``samples``, and ``s0`` their sum).
    """

    signal: np.ndarray
    p: np.ndarray
    position: np.ndarray
    s0: np.ndarray | None = None
    attrs: dict[str, Any] = field(default_factory=dict)
    samples: np.ndarray | None = None
    s0_samples: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.validate()

    @property
    def n_voxel(self) -> int:
        return self.signal.shape[0]

    @property
    def n_p(self) -> int:
        return self.signal.shape[1]

    def validate(self, source: str | None = None) -> None:
        """Check shapes, dtypes, finiteness and metadata; raise :class:`InputError`."""
        sig = np.asarray(self.signal)
        if not np.iscomplexobj(sig):
            raise InputError("signal", f"dtype {sig.dtype}", "complex values (complex128)", source)
        if sig.ndim != 2 or sig.shape[0] < 1 or sig.shape[1] < 3:
            raise InputError("signal", f"shape {sig.shape}",
                             "2-D (n_voxel >= 1, n_p >= 3)", source)
        self.signal = sig.astype(np.complex128, copy=False)
        n_voxel, n_p = self.signal.shape
        self.p = _real_vector("p", self.p, n_p, source)
        self.position = _real_vector("position", self.position, n_voxel, source)
        _check_finite("signal", self.signal, source)
        if not np.any(self.p != 0):
            raise InputError("p", "all zero", "at least one non-zero p value (s/m)", source)
        if self.s0 is not None:
            self.s0 = _real_vector("s0", self.s0, n_voxel, source)
            if np.any(self.s0 < 0):
                raise InputError("s0", f"min {self.s0.min():g}", "non-negative values", source)
        self._validate_samples(source)
        _check_signal_attrs(self.attrs, source)

    def _validate_samples(self, source: str | None) -> None:
        if self.samples is None and self.s0_samples is None:
            return
        if self.samples is None or self.s0_samples is None or self.s0 is None:
            raise InputError("samples", "incomplete", "samples, s0_samples and s0 together",
                             source)
        per = np.asarray(self.samples)
        n_voxel, n_p = self.signal.shape
        if not np.iscomplexobj(per):
            raise InputError("samples", f"dtype {per.dtype}", "complex values (complex128)",
                             source)
        if per.ndim != 3 or per.shape[1:] != (n_voxel, n_p) or per.shape[0] < 1:
            raise InputError("samples", f"shape {per.shape}",
                             f"(n_sample >= 1, {n_voxel}, {n_p})", source)
        self.samples = per.astype(np.complex128, copy=False)
        _check_finite("samples", self.samples, source)
        s0s = np.asarray(self.s0_samples)
        if np.iscomplexobj(s0s) or not np.issubdtype(s0s.dtype, np.number):
            raise InputError("s0_samples", f"dtype {s0s.dtype}", "real numbers (float64)", source)
        if s0s.shape != (per.shape[0], n_voxel):
            raise InputError("s0_samples", f"shape {s0s.shape}",
                             f"({per.shape[0]}, {n_voxel})", source)
        self.s0_samples = s0s.astype(np.float64, copy=False)
        _check_finite("s0_samples", self.s0_samples, source)
        if np.any(self.s0_samples < 0):
            raise InputError("s0_samples", f"min {self.s0_samples.min():g}",
                             "non-negative values", source)
        # the samples must add up to the signal (different summation order: rounding only)
        for name, total, parts in (("samples", self.signal, self.samples),
                                   ("s0_samples", self.s0, self.s0_samples)):
            tol = 1e-9 * max(float(np.max(np.abs(total), initial=0.0)),
                             float(np.max(np.abs(parts), initial=0.0)), 1e-300)
            dev = float(np.max(np.abs(parts.sum(axis=0) - total), initial=0.0))
            if dev > tol:
                raise InputError(name, f"sum over samples off by {dev:g}",
                                 f"samples that sum to {'signal' if name == 'samples' else 's0'}",
                                 source)

    def replace(self, **changes) -> PFGSignal:
        """Return a copy with some fields replaced (validated again)."""
        return dataclasses.replace(self, **changes)


def _real_vector(name: str, values, length: int, source: str | None) -> np.ndarray:
    arr = np.asarray(values)
    if np.iscomplexobj(arr) or not np.issubdtype(arr.dtype, np.number):
        raise InputError(name, f"dtype {arr.dtype}", "real numbers (float64)", source)
    arr = arr.astype(np.float64, copy=False)
    if arr.shape != (length,):
        raise InputError(name, f"shape {arr.shape}", f"shape ({length},)", source)
    _check_finite(name, arr, source)
    return arr


def _check_signal_attrs(attrs: dict, source: str | None) -> None:
    if "source" in attrs:
        choice("attrs.source", attrs["source"], SOURCES, source=source)
    if "case" in attrs:
        choice("attrs.case", attrs["case"], CASES, source=source)
    for key in _FLOAT_ATTRS:
        if key in attrs:
            number(f"attrs.{key}", attrs[key], positive=key != "noise_sigma", minimum=0,
                   expected="a finite positive number", source=source)


def write_signal(path: str | os.PathLike, signal: PFGSignal) -> Path:
    """Write a :class:`PFGSignal` to ``path`` atomically; return the path."""
    signal.validate()
    path = _output_path(path)
    _check_reserved(signal.attrs, _SIGNAL_RESERVED)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as h5:
        h5.attrs["granmri_kind"] = SIGNAL_KIND
        h5.attrs["schema_version"] = SCHEMA_VERSION
        h5.create_dataset("signal", data=signal.signal)
        h5.create_dataset("p", data=signal.p).attrs["units"] = "s/m"
        h5.create_dataset("position", data=signal.position).attrs["units"] = "m"
        if signal.s0 is not None:
            h5.create_dataset("s0", data=signal.s0)
        if signal.samples is not None:
            h5.create_dataset("samples", data=signal.samples)
            h5.create_dataset("s0_samples", data=signal.s0_samples)
        _set_attrs(h5, signal.attrs)
    return path


def read_signal(path: str | os.PathLike) -> PFGSignal:
    """Read and validate a PFG signal file.

    Raises
    ------
    FileFormatError
        If the file is missing, not HDF5, of another kind or schema, or any
        dataset or attribute is missing, mistyped, mis-shaped or non-finite.
    """
    src = str(path)
    with _open_h5(path) as h5:
        file_attrs = _read_attrs(h5, src)
        _check_kind(file_attrs, SIGNAL_KIND, src)
        n_voxel, n_p = _shape(h5, "signal", src, ndim=2)
        if n_p < 3:
            _fail(src, "signal", f"shape {(n_voxel, n_p)}", "2-D (n_voxel >= 1, n_p >= 3)")
        if h5["signal"].dtype.kind != "c":  # checked before reading: the array may be large
            _fail(src, "signal", f"dtype {h5['signal'].dtype}",
                  "complex128 (real and imaginary parts)")
        for name, length in (("p", n_p), ("position", n_voxel), ("s0", n_voxel)):
            if name in h5 or name != "s0":
                _expect_shape(h5, name, src, (length,))
        sig = _read_dataset(h5, "signal", src, ndim=2)
        p = _read_dataset(h5, "p", src, ndim=1)
        _check_units(h5["p"], "s/m", "p", src)
        position = _read_dataset(h5, "position", src, ndim=1)
        _check_units(h5["position"], "m", "position", src)
        s0 = _read_dataset(h5, "s0", src, ndim=1) if "s0" in h5 else None
        per = s0s = None
        if "samples" in h5 or "s0_samples" in h5:
            per_shape = _shape(h5, "samples", src, ndim=3)
            if h5["samples"].dtype.kind != "c":
                _fail(src, "samples", f"dtype {h5['samples'].dtype}",
                      "complex128 (real and imaginary parts)")
            if per_shape[1:] != (n_voxel, n_p):
                _fail(src, "samples", f"shape {per_shape}", f"(n_sample, {n_voxel}, {n_p})")
            _expect_shape(h5, "s0_samples", src, (per_shape[0], n_voxel))
            per = _read_dataset(h5, "samples", src, ndim=3)
            s0s = _read_dataset(h5, "s0_samples", src, ndim=2)
        attrs = {k: v for k, v in file_attrs.items() if k not in _SIGNAL_RESERVED}
    try:
        return PFGSignal(signal=sig, p=p, position=position, s0=s0, attrs=attrs, samples=per,
                         s0_samples=s0s)
    except InputError as err:
        raise FileFormatError(err.field, err.value, err.expected, source=src) from None


# --------------------------------------------------------------------------- trajectories
@dataclass(frozen=True)
class Geometry:
    """Scene geometry: a Couette cell (axis z through the origin) or a box.

    Attributes
    ----------
    kind : {"couette", "box"}
    inner_radius, outer_radius : float
        Couette radii, m.
    box_min, box_max : tuple of 3 float
        Box corners, m (region of interest is the whole box; profile axis y).
    """

    kind: str
    inner_radius: float | None = None
    outer_radius: float | None = None
    box_min: tuple[float, float, float] | None = None
    box_max: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if self.kind == "couette":
            ri, ro = self.inner_radius, self.outer_radius
            if ri is None or ro is None or not (np.isfinite(ri) and np.isfinite(ro)):
                raise InputError("geometry radii", (ri, ro),
                                 "finite inner_radius_m and outer_radius_m")
            if not 0 < ri < ro:
                raise InputError("geometry radii", (ri, ro), "0 < inner_radius_m < outer_radius_m")
        elif self.kind == "box":
            lo, hi = self.box_min, self.box_max
            if lo is None or hi is None or len(lo) != 3 or len(hi) != 3:
                raise InputError("geometry box", (lo, hi), "box_min_m and box_max_m as 3-vectors")
            lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
            finite = np.all(np.isfinite(lo_a)) and np.all(np.isfinite(hi_a))
            if not (finite and np.all(hi_a > lo_a)):
                raise InputError("geometry box", (lo, hi),
                                 "finite corners with box_max_m > box_min_m")
            object.__setattr__(self, "box_min", tuple(float(v) for v in lo_a))
            object.__setattr__(self, "box_max", tuple(float(v) for v in hi_a))
        else:
            raise InputError("geometry", self.kind, "'couette' or 'box'")

    def to_attrs(self) -> dict[str, Any]:
        if self.kind == "couette":
            return {"geometry": "couette", "inner_radius_m": float(self.inner_radius),
                    "outer_radius_m": float(self.outer_radius)}
        return {"geometry": "box", "box_min_m": np.asarray(self.box_min),
                "box_max_m": np.asarray(self.box_max)}

    @classmethod
    def from_attrs(cls, attrs, source: str | None = None) -> Geometry:
        kind = _py(attrs.get("geometry"))
        if not isinstance(kind, str) or kind not in _GEOMETRY_KEYS:
            raise FileFormatError("attrs.geometry", kind, "'couette' or 'box'", source)
        values = {}
        for key in _GEOMETRY_KEYS[kind]:
            if key not in attrs:
                raise FileFormatError(f"attrs.{key}", "missing", f"present for geometry '{kind}'",
                                      source)
            shape, expected = ((), "a number (m)") if kind == "couette" else ((3,), "3 numbers (m)")
            try:
                arr = np.asarray(attrs[key], dtype=np.float64)
            except (TypeError, ValueError):  # strings, nested objects: not a geometry
                arr = None
            if arr is None or arr.shape != shape:
                raise FileFormatError(f"attrs.{key}", _py(attrs[key]), expected, source)
            values[key] = float(arr) if kind == "couette" else tuple(arr.tolist())
        try:
            if kind == "couette":
                return cls("couette", inner_radius=values["inner_radius_m"],
                           outer_radius=values["outer_radius_m"])
            return cls("box", box_min=values["box_min_m"], box_max=values["box_max_m"])
        except InputError as err:
            raise FileFormatError(err.field, err.value, err.expected, source) from None


_GEOMETRY_KEYS = {"couette": ("inner_radius_m", "outer_radius_m"),
                  "box": ("box_min_m", "box_max_m")}


@dataclass
class Trajectories:
    """DEM trajectories grouped into encoding windows ("samples").

    Attributes
    ----------
    time : ndarray, shape (n_sample, n_frame)
        Frame times, s; strictly increasing within each sample.
    position : ndarray, shape (n_sample, n_frame, n_particle, 3)
        Particle centres, m.
    omega : ndarray, shape (n_sample, n_frame, n_particle, 3)
        Angular velocities, rad/s (lab frame).
    radius : ndarray, shape (n_particle,)
        Particle radii, m (> 0).
    geometry : Geometry
    velocity : ndarray, shape like ``position``, optional
        Translational velocities, m/s.
    fixed : ndarray of bool, shape (n_particle,), optional
        Wall-glued particles.
    attrs : dict
        Provenance (engine, parameters, how ``fixed`` was decided, ...).
    """

    time: np.ndarray
    position: np.ndarray
    omega: np.ndarray
    radius: np.ndarray
    geometry: Geometry
    velocity: np.ndarray | None = None
    fixed: np.ndarray | None = None
    attrs: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.validate()

    @property
    def n_sample(self) -> int:
        return self.position.shape[0]

    @property
    def n_frame(self) -> int:
        return self.position.shape[1]

    @property
    def n_particle(self) -> int:
        return self.position.shape[2]

    def validate(self, source: str | None = None) -> None:
        """Check shapes, dtypes and values; raise :class:`InputError`."""
        pos = _float_array("position", self.position, 4, source)
        if pos.shape[-1] != 3 or pos.shape[0] < 1 or pos.shape[1] < 2 or pos.shape[2] < 1:
            raise InputError("position", f"shape {pos.shape}",
                             "(n_sample >= 1, n_frame >= 2, n_particle >= 1, 3)", source)
        n_s, n_f, n_pt, _ = pos.shape
        self.position = pos
        self.time = _float_array("time", self.time, 2, source)
        if self.time.shape != (n_s, n_f):
            raise InputError("time", f"shape {self.time.shape}", f"shape ({n_s}, {n_f})", source)
        self.omega = _float_array("omega", self.omega, 4, source)
        if self.omega.shape != pos.shape:
            raise InputError("omega", f"shape {self.omega.shape}", f"shape {pos.shape}", source)
        self.radius = _float_array("radius", self.radius, 1, source)
        if self.radius.shape != (n_pt,):
            raise InputError("radius", f"shape {self.radius.shape}", f"shape ({n_pt},)", source)
        if self.velocity is not None:
            self.velocity = _float_array("velocity", self.velocity, 4, source)
            if self.velocity.shape != pos.shape:
                raise InputError("velocity", f"shape {self.velocity.shape}",
                                 f"shape {pos.shape}", source)
        if self.fixed is not None:
            fixed = np.asarray(self.fixed)
            if fixed.dtype != bool or fixed.shape != (n_pt,):
                raise InputError("fixed", f"dtype {fixed.dtype}, shape {fixed.shape}",
                                 f"bool of shape ({n_pt},)", source)
            self.fixed = fixed
        for name in ("time", "position", "omega", "radius", "velocity"):
            arr = getattr(self, name)
            if arr is not None:
                _check_finite(name, arr, source)
        if np.any(self.radius <= 0):
            raise InputError("radius", f"min {self.radius.min():g}", "positive radii (m)", source)
        if np.any(np.diff(self.time, axis=1) <= 0):
            raise InputError("time", "not strictly increasing within a sample",
                             "strictly increasing frame times per sample", source)
        if not isinstance(self.geometry, Geometry):
            raise InputError("geometry", type(self.geometry).__name__, "a Geometry", source)


def _float_array(name: str, values, ndim: int, source: str | None) -> np.ndarray:
    arr = np.asarray(values)
    if np.iscomplexobj(arr) or not np.issubdtype(arr.dtype, np.number):
        raise InputError(name, f"dtype {arr.dtype}", "real numbers (float64)", source)
    if arr.ndim != ndim:
        raise InputError(name, f"{arr.ndim}-D array of shape {arr.shape}", f"a {ndim}-D array",
                         source)
    return arr.astype(np.float64, copy=False)


def write_trajectories(path: str | os.PathLike, traj: Trajectories, *,
                       compression: str | None = "gzip") -> Path:
    """Write :class:`Trajectories` atomically (chunked per sample, compressed)."""
    traj.validate()
    path = _output_path(path)
    _check_reserved(traj.attrs, _TRAJECTORY_RESERVED)
    n_s, n_f, n_pt, _ = traj.position.shape
    chunks = (1, n_f, min(n_pt, 4096), 3)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as h5:
        h5.attrs["granmri_kind"] = TRAJECTORY_KIND
        h5.attrs["schema_version"] = SCHEMA_VERSION
        for key, value in traj.geometry.to_attrs().items():
            h5.attrs[key] = value
        _set_attrs(h5, traj.attrs)
        h5.create_dataset("time", data=traj.time).attrs["units"] = "s"
        for name, units in (("position", "m"), ("omega", "rad/s"), ("velocity", "m/s")):
            arr = getattr(traj, name)
            if arr is not None:
                ds = h5.create_dataset(name, data=arr, chunks=chunks, compression=compression,
                                       shuffle=compression is not None)
                ds.attrs["units"] = units
        h5.create_dataset("radius", data=traj.radius).attrs["units"] = "m"
        if traj.fixed is not None:
            h5.create_dataset("fixed", data=traj.fixed)
    return path


def trajectory_info(path: str | os.PathLike) -> dict[str, Any]:
    """Shapes, geometry and attributes of a trajectory file, without loading arrays."""
    src = str(path)
    with _open_h5(path) as h5:
        attrs = _read_attrs(h5, src)
        _check_kind(attrs, TRAJECTORY_KIND, src)
        for name in ("time", "position", "omega", "radius"):
            if name not in h5:
                _fail(src, name, "missing", "a dataset of the trajectory format")
        geometry = Geometry.from_attrs(attrs, src)
        n_s, n_f, n_pt, _ = _check_trajectory_shapes(h5, src)
        return {"n_sample": n_s, "n_frame": n_f, "n_particle": n_pt, "geometry": geometry,
                "has_velocity": "velocity" in h5, "has_fixed": "fixed" in h5,
                "attrs": attrs}


def _check_trajectory_shapes(h5: h5py.File, src: str) -> tuple[int, ...]:
    """Shapes, dtypes and storage of every dataset, without reading any (see _shape)."""
    shape = _shape(h5, "position", src, ndim=4)
    n_s, n_f, n_pt, three = shape
    if three != 3 or n_f < 2:
        _fail(src, "position", f"shape {shape}",
              "(n_sample >= 1, n_frame >= 2, n_particle >= 1, 3)")
    for name, want in (("time", (n_s, n_f)), ("omega", shape), ("velocity", shape),
                       ("radius", (n_pt,))):
        if name in h5 or name != "velocity":
            _expect_shape(h5, name, src, want)
    if "fixed" in h5:
        found = _shape(h5, "fixed", src, 1)
        dtype = h5["fixed"].dtype
        if dtype.kind != "b" or found != (n_pt,):
            _fail(src, "fixed", f"dtype {dtype}, shape {found}", f"bool of shape ({n_pt},)")
    return shape


def read_trajectories(path: str | os.PathLike, samples: slice | None = None,
                      particles: slice | None = None) -> Trajectories:
    """Read and validate a trajectory file (optionally only ``samples`` and/or ``particles``,
    slices; a particle slice also selects ``radius`` and ``fixed``, and reads only the
    HDF5 chunks holding those particles).

    Raises
    ------
    FileFormatError
        On any deviation from the trajectory format.
    """
    src = str(path)
    if samples is not None and not isinstance(samples, slice):
        raise InputError("samples", samples, "a slice of sample indices, or None for all")
    sel = samples if samples is not None else slice(None)
    if particles is not None and not isinstance(particles, slice):
        raise InputError("particles", particles, "a slice of particle indices, or None for all")
    psel = particles if particles is not None else slice(None)
    with _open_h5(path) as h5:
        file_attrs = _read_attrs(h5, src)
        _check_kind(file_attrs, TRAJECTORY_KIND, src)
        geometry = Geometry.from_attrs(file_attrs, src)
        n_sample, _, n_particle, _ = _check_trajectory_shapes(h5, src)
        if len(range(n_sample)[sel]) == 0:
            raise InputError("samples", sel, f"a slice selecting at least one of the {n_sample} "
                             "samples", src)
        if len(range(n_particle)[psel]) == 0:
            raise InputError("particles", psel, "a slice selecting at least one of the "
                             f"{n_particle} particles", src)
        data = {}
        for name, ndim in (("time", 2), ("position", 4), ("omega", 4), ("velocity", 4)):
            if name == "velocity" and name not in h5:
                data[name] = None
                continue
            _shape(h5, name, src, ndim)
            try:
                data[name] = np.asarray(h5[name][sel] if ndim == 2 else h5[name][sel, :, psel])
            except _READ_ERRORS:  # e.g. a corrupt compressed chunk
                _fail(src, name, "unreadable data", "a readable dataset (file corrupt?)")
        data["radius"] = _read_dataset(h5, "radius", src, ndim=1)[psel]
        data["fixed"] = _read_dataset(h5, "fixed", src, ndim=1)[psel] if "fixed" in h5 else None
        attrs = {k: v for k, v in file_attrs.items() if k not in _TRAJECTORY_RESERVED}
    for name in ("time", "position", "omega", "velocity", "radius"):
        arr = data[name]
        if arr is not None and (np.iscomplexobj(arr) or not np.issubdtype(arr.dtype, np.number)):
            _fail(src, name, f"dtype {arr.dtype}", "float64")
    try:
        return Trajectories(geometry=geometry, attrs=attrs, **data)
    except InputError as err:
        raise FileFormatError(err.field, err.value, err.expected, source=src) from None


# --------------------------------------------------------------------------- helpers
_SIGNAL_RESERVED = ("granmri_kind", "schema_version")
_TRAJECTORY_RESERVED = _SIGNAL_RESERVED + ("geometry",) + sum(_GEOMETRY_KEYS.values(), ())


def _output_path(path: str | os.PathLike) -> Path:
    path = Path(path)
    parent = path.parent if str(path.parent) else Path(".")
    if not parent.is_dir() or path.is_dir():
        raise InputError("path", str(path), "a file path in an existing directory")
    return path


def _check_reserved(attrs: dict, reserved: tuple[str, ...]) -> None:
    for key in attrs:
        if key in reserved:
            raise InputError(f"attrs.{key}", attrs[key], "no such key: it is set by the file "
                             "format itself")


def _set_attrs(h5: h5py.File, attrs: dict) -> None:
    for key, value in attrs.items():
        if not isinstance(key, str) or not key or "\x00" in key:
            raise InputError("attrs key", key, "a non-empty string without NUL characters")
        try:
            h5.attrs[key] = value
        except (TypeError, ValueError, OverflowError, RuntimeError):
            # None, dicts, objects, ints beyond 64 bits, strings with NUL: no HDF5 equivalent
            raise InputError(f"attrs.{key}", value, "a number, string, bool or numeric array "
                             "(storable as an HDF5 attribute)") from None


class _open_h5:
    """Open an HDF5 file read-only, turning every failure into FileFormatError."""

    def __init__(self, path):
        self.path = path

    def __enter__(self) -> h5py.File:
        src = str(self.path)
        if not Path(self.path).is_file():
            _fail(src, "file", "not found", "an existing HDF5 file")
        try:
            self.h5 = h5py.File(self.path, "r")
        except (OSError, ValueError):
            _fail(src, "file", "unreadable", "an HDF5 file (it is truncated or another format)")
        return self.h5

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            self.h5.close()
        except _READ_ERRORS:
            pass  # a damaged file may fail to close cleanly; it was opened read-only
        if (isinstance(exc, _READ_ERRORS) and not isinstance(exc, GranmriError)
                and _raised_in_h5py(tb)):
            # Damaged metadata surfaces anywhere in h5py (link lookups, dtypes, attributes)
            # as OSError, RuntimeError, KeyError or ValueError: one clear error for all.
            reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
            raise FileFormatError("file", f"corrupt HDF5 structure ({reason})",
                                  "an intact HDF5 file", str(self.path)) from None
        return False


def _raised_in_h5py(tb) -> bool:
    frames = traceback.extract_tb(tb)
    return bool(frames) and "h5py" in Path(frames[-1].filename).parts


#: What h5py raises when stored data or metadata cannot be decoded (corrupt chunks,
#: missing filters, types without a NumPy equivalent).
_READ_ERRORS = (OSError, ValueError, TypeError, KeyError, RuntimeError)
_ATTR_EXPECTED = "a number, string, bool or numeric array"


def _read_attrs(obj, src: str, names=None) -> dict[str, Any]:
    """Attributes of ``obj`` (all, or those of ``names`` present) as plain Python values.

    An attribute h5py cannot decode (references, null dataspaces, opaque or bit-field
    types, ...) is a FileFormatError naming it, not a crash later when it is used.
    """
    prefix = "attrs." if isinstance(obj, h5py.File) else f"{obj.name.lstrip('/')}.attrs."
    try:
        keys = list(obj.attrs.keys()) if names is None else [n for n in names if n in obj.attrs]
    except _READ_ERRORS:
        _fail(src, prefix.rstrip("."), "unreadable", "readable HDF5 attributes (file corrupt?)")
    out = {}
    for key in keys:
        try:
            value = _py(obj.attrs[key])
        except _READ_ERRORS:
            _fail(src, prefix + key, "unreadable (an HDF5 type without a NumPy equivalent)",
                  _ATTR_EXPECTED)
        if not _plain(value):
            _fail(src, prefix + key, value, _ATTR_EXPECTED)
        out[key] = value
    return out


def _plain(value) -> bool:
    if isinstance(value, (str, bool, int, float)):
        return True
    return isinstance(value, list) and all(_plain(v) for v in value)


def _check_kind(attrs: dict, kind: str, src: str) -> None:
    found = attrs.get("granmri_kind")
    if found != kind:
        _fail(src, "attrs.granmri_kind", found, f"'{kind}'")
    version = attrs.get("schema_version")
    if isinstance(version, bool) or version != SCHEMA_VERSION:
        _fail(src, "attrs.schema_version", version, f"{SCHEMA_VERSION}")


def _shape(h5: h5py.File, name: str, src: str, ndim: int) -> tuple[int, ...]:
    """Check a dataset's presence, kind, rank, size, dtype and storage without reading it."""
    try:
        link = h5.get(name, getlink=True)
        obj = h5.get(name) if link is not None else None
    except _READ_ERRORS:
        _fail(src, name, "unreadable", "a dataset (file corrupt?)")
    if link is None or obj is None:
        _fail(src, name, "missing", "a dataset")
    if isinstance(link, h5py.ExternalLink):
        _fail(src, name, f"external link to {link.filename}", "a dataset stored in this file")
    if not isinstance(obj, h5py.Dataset):
        _fail(src, name, "a group", "a dataset")
    if obj.ndim != ndim:
        _fail(src, name, f"shape {obj.shape}", f"a {ndim}-D dataset")
    if int(np.prod(obj.shape, dtype=np.float64)) > MAX_ELEMENTS:
        _fail(src, name, f"shape {obj.shape}", f"at most {MAX_ELEMENTS} elements")
    if obj.size == 0:
        _fail(src, name, f"shape {obj.shape}", "a non-empty dataset")
    if obj.dtype.kind not in "fciub":
        _fail(src, name, f"dtype {obj.dtype}", "a numeric dataset")
    _check_stored(obj, name, src)
    return obj.shape


def _check_stored(ds: h5py.Dataset, name: str, src: str) -> None:
    """Refuse datasets whose data is not in this file: declared only (a huge shape with no
    chunk written would read as gigabytes of fill values), partly written, external or
    virtual (their bytes live in other files)."""
    expected = "data written for every element, stored in this file (file incomplete?)"
    if ds.is_virtual or ds.external:
        _fail(src, name, "virtual or external storage", expected)
    if ds.chunks is not None:
        n_chunks = 1
        for n, c in zip(ds.shape, ds.chunks, strict=True):
            n_chunks *= -(-n // c)
        try:
            stored = ds.id.get_num_chunks()
        except _READ_ERRORS:
            _fail(src, name, "unreadable chunk index", expected)
        if stored < n_chunks:
            _fail(src, name, f"{stored} of {n_chunks} chunks stored", expected)
    elif ds.id.get_storage_size() == 0:
        _fail(src, name, "no data stored (declared only)", expected)


def _expect_shape(h5: h5py.File, name: str, src: str, shape: tuple[int, ...]) -> None:
    found = _shape(h5, name, src, len(shape))
    if found != shape:
        _fail(src, name, f"shape {found}", f"shape {shape}")


def _read_dataset(h5: h5py.File, name: str, src: str, ndim: int) -> np.ndarray:
    _shape(h5, name, src, ndim)
    try:
        return np.asarray(h5[name][()])
    except _READ_ERRORS:
        _fail(src, name, "unreadable data", "a readable dataset (file truncated?)")


def _check_units(ds: h5py.Dataset, units: str, name: str, src: str) -> None:
    found = _read_attrs(ds, src, names=("units",)).get("units", units)
    if found != units:
        _fail(src, f"{name}.attrs.units", found, f"'{units}'")


def _py(value):
    """HDF5 attribute to a plain Python value (strings decoded, arrays as lists)."""
    if isinstance(value, bytes):
        return value.decode(errors="replace")
    if isinstance(value, np.ndarray):
        return _py(value.tolist() if value.ndim else value.item())
    if isinstance(value, np.generic):
        return _py(value.item())
    if isinstance(value, (list, tuple)):
        return [_py(v) for v in value]
    return value
