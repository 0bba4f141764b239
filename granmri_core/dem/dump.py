"""LAMMPS / LIGGGHTS text dumps to granmri trajectory files (streaming).

Frames come from :func:`granmri_core.dem.dump_reader.read_dump_frames` (gzip accepted, several
files read in order of their first timestep); atoms are sorted by id. Time is ``ITEM: TIME``
when the dump has it, else ``ITEM: TIMESTEP`` x ``timestep_s`` (default 1e-6 s, the paper's).

Frames are grouped into encoding windows ("samples", Eq. 15): a window is a run of
consecutive frames from its first frame t0 to the first frame at or after t0 + window
(to 1e-6 of the window). Windows start

- with ``every``: at the first frame at or after t_first + k * every (k = 0, 1, ...);
  frames between windows are skipped without parsing their atom rows;
- without it (automatic): at the first frame, then at the frame after each completed window,
  so a run that dumps bursts of frames (the paper's 4.5 ms every 0.1 s) gives one window per
  burst.

A window breaks at an irregular interval: one longer than the window itself, or one off the
window's first interval by more than a factor 1.5. Automatic grouping then restarts the window
at the frame before (so a window never spans a gap between bursts); with ``every`` the
window is dropped. Dropped frames are counted in the file's attributes; all windows must end
up with the same number of frames.

Wall-glued particles (``fixed``) are given by atom type, or found by motion: a particle is
glued if it stays within one diameter of a wall and never moves relative to a wall frame by
more than a tolerance over all windows read. In a Couette cell: its distance from the axis
is constant and its azimuth linear in time within every window, with one rate for all
windows (a resting or rigidly rotating wall; z is not tested, since a barostat may dilate it).
In a box: every coordinate linear in time with one velocity. The tolerance defaults to 4
quanta of the printed positions (from their significant digits; LAMMPS's default ``%g``
prints 6) or 1e-12 of the coordinate scale. The rule used is recorded in the attributes.

Windows are written one at a time into a temporary HDF5 file renamed onto the output at the
end (:func:`import_dump`): memory is bounded by one window, and no partial output is left.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
from tqdm.auto import tqdm

from .._atomic import atomic_path
from .._validate import choice, number
from ..errors import FileFormatError, InputError
from ..formats.hdf5 import SCHEMA_VERSION, TRAJECTORY_KIND, Geometry, Trajectories, trajectory_info
from .dump_reader import DumpFrame, first_timestep, read_dump_frames

__all__ = [
    "DEFAULT_TIMESTEP",
    "DumpFrame",
    "DumpWindow",
    "read_dump_frames",
    "iter_windows",
    "read_dump",
    "import_dump",
]

#: The paper's DEM time step, s (converts LAMMPS step counts to time).
DEFAULT_TIMESTEP = 1e-6
_WINDOW_RTOL = 1e-6
_GAP_FACTOR = 1.5
_POSITION_SETS = (("xu", "yu", "zu"), ("x", "y", "z"))
_OMEGA = ("omegax", "omegay", "omegaz")
_VELOCITY = ("vx", "vy", "vz")


# --------------------------------------------------------------------------- windows
@dataclass
class DumpWindow:
    """One encoding window: frames sorted by atom id.

    Attributes
    ----------
    time : ndarray, shape (n_frame,)
        s.
    position, omega : ndarray, shape (n_frame, n_atom, 3)
        m, rad/s.
    velocity : ndarray, shape (n_frame, n_atom, 3), or None
    radius : ndarray, shape (n_atom,)
    ids, types : ndarray of int, shape (n_atom,) (``types`` None without a type column)
    box : ndarray
        Box bounds of the last frame.
    source : str
        ``file:line`` of the first frame.
    """

    time: np.ndarray
    position: np.ndarray
    omega: np.ndarray
    velocity: np.ndarray | None
    radius: np.ndarray
    ids: np.ndarray
    types: np.ndarray | None
    box: np.ndarray
    source: str


@dataclass
class _Layout:
    """Column indices of one dump's ATOMS block."""

    columns: tuple[str, ...]
    position: tuple[int, int, int]
    position_names: str
    omega: tuple[int, int, int]
    velocity: tuple[int, int, int] | None
    radius: int
    radius_name: str
    id: int
    type: int | None

    @classmethod
    def from_columns(cls, columns, source, need_type) -> _Layout:
        def idx(names):
            return tuple(columns.index(n) for n in names)

        missing = [n for n in ("id",) + _OMEGA if n not in columns]
        pos = next((s for s in _POSITION_SETS if all(n in columns for n in s)), None)
        if pos is None:
            missing.append("x y z (or xu yu zu)")
        rad = next((n for n in ("radius", "diameter") if n in columns), None)
        if rad is None:
            missing.append("radius (or diameter)")
        if need_type and "type" not in columns:
            missing.append("type (for fixed_types)")
        if missing:
            raise FileFormatError("ITEM: ATOMS", " ".join(columns),
                                  f"columns {', '.join(missing)} as well", source=source)
        vel = idx(_VELOCITY) if all(n in columns for n in _VELOCITY) else None
        return cls(columns, idx(pos), " ".join(pos), idx(_OMEGA), vel, columns.index(rad), rad,
                   columns.index("id"), columns.index("type") if "type" in columns else None)


class _Windower:
    """Online grouping of frame times into encoding windows (rules in the module docstring)."""

    def __init__(self, window_s: float, every_s: float | None):
        self.window = window_s
        self.every = every_s
        self.tol = _WINDOW_RTOL * window_s
        self.times: list[float] = []
        self.t_first: float | None = None
        self.t_prev: float | None = None
        self.next_start = -math.inf
        self.dropped = 0
        self.skipped = 0

    def wants(self, t: float) -> bool:
        """Whether a frame at time t would belong to a window (decided before parsing it)."""
        if self.times or self.every is None or self.t_first is None:
            return True
        return t >= self.next_start - self.tol

    def push(self, t: float) -> tuple[str, bool]:
        """Register frame time t.

        Returns (action, complete): action 'skip' (in no window), 'new' (starts a window),
        'keep_last' (the open window broke: it restarts at its last frame, then this one) or
        'append'; complete when the window now spans the encoding time.
        """
        dt = math.inf if self.t_prev is None else t - self.t_prev
        self.t_prev = t
        if self.t_first is None:
            self.t_first = t
        action = "append"
        if self.times:
            if len(self.times) == 1:
                broken = dt >= self.window - self.tol  # no window fits across this interval
            else:
                first = self.times[1] - self.times[0]
                broken = dt > _GAP_FACTOR * first or dt * _GAP_FACTOR < first
            fits = dt < self.window - self.tol
            if broken and self.every is None and len(self.times) > 1 and fits:
                self.dropped += len(self.times) - 1
                self.times = self.times[-1:]
                action = "keep_last"
            elif broken:
                self.dropped += len(self.times)
                self.times = []
        if not self.times:
            if not self.wants(t):
                self.skipped += 1
                return "skip", False
            self._open(t)
            return "new", False
        self.times.append(t)
        if t - self.times[0] >= self.window - self.tol:
            self.times = []
            return action, True
        return action, False

    def _open(self, t: float) -> None:
        self.times = [t]
        if self.every is not None:
            k = math.floor((t - self.t_first) / self.every + 1e-6)
            self.next_start = self.t_first + (k + 1) * self.every


def _check_window_args(window_s, every_s, timestep_s):
    number("window_s", window_s, positive=True,
           expected="a positive encoding window in s (e.g. 4.5e-3)")
    number("every_s", every_s, minimum=window_s, allow_none=True,
           expected=f"a window spacing in s >= window_s ({window_s:g})")
    number("timestep_s", timestep_s, positive=True, expected="a positive DEM time step in s")


def _ordered_paths(paths) -> list[str]:
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [str(p) for p in paths]
    if not paths:
        raise InputError("paths", paths, "at least one dump file")
    if len(set(paths)) != len(paths):
        raise InputError("paths", paths, "each dump file once")
    firsts = [first_timestep(p) for p in paths]
    return [p for _, p in sorted(zip(firsts, paths, strict=True), key=lambda fp: fp[0])]


def iter_windows(paths, window_s: float, every_s: float | None = None, *,
                 timestep_s: float = DEFAULT_TIMESTEP, need_type: bool = False,
                 stats: dict | None = None, progress: bool | None = None) -> Iterator[DumpWindow]:
    """Encoding windows of one or more dump files, in time order (rules: module docstring).

    Parameters
    ----------
    paths : path or sequence of paths
        Dump files (read in order of their first timestep).
    window_s : float
        Encoding window, s (Eq. 15: delta + Delta).
    every_s : float, optional
        Window spacing, s (>= window_s); None: automatic (bursts).
    timestep_s : float
        DEM time step converting ``ITEM: TIMESTEP`` to time when there is no ``ITEM: TIME``.
    need_type : bool
        Require a ``type`` column.
    stats : dict, optional
        Filled with counts and settings (recorded by :func:`import_dump`).

    Raises
    ------
    FileFormatError
        Everything :func:`read_dump_frames` raises, and: missing columns, columns changing
        between frames, timesteps not increasing, atoms appearing or disappearing, duplicate
        ids, radii or types changing, windows with different frame counts.
    InputError
        Bad arguments, or no complete window.
    """
    _check_window_args(window_s, every_s, timestep_s)
    ordered = _ordered_paths(paths)
    stats = {} if stats is None else stats
    win = _Windower(float(window_s), None if every_s is None else float(every_s))
    atoms = _Atoms(need_type)
    prev = None  # (timestep, time, source)
    time_source = None
    frames: list = []
    n_frame = None
    spans: list[float] = []
    n_read = 0
    bar = tqdm(desc="dump frames", unit="frame", disable=None if progress is None else not progress)

    def frame_time(timestep, time):
        return float(time) if time is not None else timestep * timestep_s

    def wants(timestep, time):
        return win.wants(frame_time(timestep, time))

    try:
        for path in ordered:
            for fr in read_dump_frames(path, parse=wants):
                n_read += 1
                bar.update()
                where = f"{fr.source}:{fr.line}"
                src_now = "ITEM: TIME" if fr.time is not None else "timestep * timestep_s"
                if time_source is None:
                    time_source = src_now
                elif src_now != time_source:
                    raise FileFormatError("ITEM: TIME", "present in some frames only",
                                          "every frame with ITEM: TIME or none", source=where)
                t = frame_time(fr.timestep, fr.time)
                if prev is not None and (fr.timestep <= prev[0] or t <= prev[1]):
                    raise FileFormatError("ITEM: TIMESTEP", fr.timestep,
                                          f"a timestep after the previous frame's {prev[0]} "
                                          f"({prev[2]}): timesteps must increase", source=where)
                prev = (fr.timestep, t, where)
                if atoms.ids is not None and fr.n_atoms != atoms.ids.size:
                    raise FileFormatError("ITEM: NUMBER OF ATOMS", fr.n_atoms,
                                          f"{atoms.ids.size} like the first frame (atoms must "
                                          "not appear or disappear)", source=where)
                action, complete = win.push(t)
                if action == "skip":
                    frames = []
                    continue
                if fr.data is None:  # pragma: no cover - wants() and push() agree
                    raise AssertionError("frame selected after it was skipped")
                data = atoms.check(fr, where)
                item = (t, data, fr.box, where)
                if action == "new":
                    frames = [item]
                elif action == "keep_last":
                    frames = frames[-1:] + [item]
                else:
                    frames.append(item)
                if complete:
                    if n_frame is None:
                        n_frame = len(frames)
                    elif len(frames) != n_frame:
                        raise FileFormatError("window", f"{len(frames)} frames",
                                              f"{n_frame} like the first window (frame output "
                                              "must be regular inside windows)",
                                              source=frames[0][3])
                    spans.append(frames[-1][0] - frames[0][0])
                    yield atoms.assemble(frames)
                    frames = []
    finally:
        bar.close()
    layout = atoms.layout
    stats.update(
        n_frames_read=n_read, n_frames_skipped=win.skipped,
        n_frames_dropped=win.dropped + len(frames),
        n_windows=len(spans), time_source=time_source or "", timestep_s=float(timestep_s),
        window_s=float(window_s), every_s=-1.0 if every_s is None else float(every_s),
        window_grouping="every" if every_s is not None else "auto",
        window_span_s_min=min(spans) if spans else math.nan,
        window_span_s_max=max(spans) if spans else math.nan,
        source_files=json.dumps(ordered), columns=" ".join(layout.columns) if layout else "",
        position_columns=layout.position_names if layout else "",
        radius_column=layout.radius_name if layout else "",
    )
    if not spans:
        raise InputError("window_s", window_s, f"a window covered by the frames: no run of "
                         f"{n_read} frame(s) spans it (check window/every and the dump "
                         "interval)", source=", ".join(ordered))


def _integers(name: str, values: np.ndarray, where: str) -> np.ndarray:
    """An integer column (parsed as float64) as int64; non-integers are an error, not a cast."""
    bad = ~(np.isfinite(values) & (values == np.round(values)) & (np.abs(values) < 2.0**53))
    if bad.any():
        raise FileFormatError(name, float(values[np.argmax(bad)]),
                              f"integer atom {name}s (below 2^53)", source=where)
    return values.astype(np.int64)


class _Atoms:
    """The atoms of the first parsed frame, against which every later frame is checked."""

    def __init__(self, need_type: bool):
        self.need_type = need_type
        self.layout: _Layout | None = None
        self.ids = self.radius = self.types = None

    def check(self, fr: DumpFrame, where: str) -> np.ndarray:
        """Sort a frame by id, check it against the first; return its kinematic columns
        (position, omega[, velocity]) as an (n_atom, 6 or 9) array."""
        if self.layout is None:
            self.layout = _Layout.from_columns(fr.columns, where, self.need_type)
        elif fr.columns != self.layout.columns:
            raise FileFormatError("ITEM: ATOMS", " ".join(fr.columns), "the columns of the first "
                                  f"frame ({' '.join(self.layout.columns)})", source=where)
        lay = self.layout
        order = np.argsort(fr.data[:, lay.id], kind="stable")
        data = fr.data[order]
        ids = _integers("id", data[:, lay.id], where)
        if self.ids is None:
            dup = np.flatnonzero(np.diff(ids) == 0)
            if dup.size:
                raise FileFormatError("id", int(ids[dup[0]]), "unique atom ids", source=where)
            self.ids = ids
        elif not np.array_equal(ids, self.ids):
            new, gone = np.setdiff1d(ids, self.ids), np.setdiff1d(self.ids, ids)
            what = (f"id {int(new[0])} not in the first frame" if new.size else
                    f"id {int(gone[0])} missing" if gone.size else "duplicate ids")
            raise FileFormatError("id", what, "the same atoms in every frame (atoms must not "
                                  "appear or disappear)", source=where)
        radius = data[:, lay.radius] * (0.5 if lay.radius_name == "diameter" else 1.0)
        if self.radius is None:
            self.radius = radius
        elif not np.allclose(radius, self.radius, rtol=1e-12, atol=0.0):
            i = int(np.argmax(~np.isclose(radius, self.radius, rtol=1e-12, atol=0.0)))
            raise FileFormatError(lay.radius_name, f"id {int(ids[i])}: {radius[i]:g}",
                                  f"the first frame's {self.radius[i]:g} (radii must be "
                                  "constant)", source=where)
        if lay.type is not None:
            types = _integers("type", data[:, lay.type], where)
            if self.types is None:
                self.types = types
            elif not np.array_equal(types, self.types):
                i = int(np.argmax(types != self.types))
                raise FileFormatError("type", f"id {int(ids[i])}: {types[i]}",
                                      f"the first frame's {self.types[i]} (types must be "
                                      "constant)", source=where)
        cols = lay.position + lay.omega + (lay.velocity or ())
        return data[:, list(cols)]

    def assemble(self, frames) -> DumpWindow:
        """A window from its (time, kinematics, box, source) frames."""
        stack = np.stack([f[1] for f in frames])
        return DumpWindow(time=np.array([f[0] for f in frames]), position=stack[:, :, 0:3],
                          omega=stack[:, :, 3:6],
                          velocity=stack[:, :, 6:9] if stack.shape[2] == 9 else None,
                          radius=self.radius.copy(), ids=self.ids, types=self.types,
                          box=frames[-1][2], source=frames[0][3])


# --------------------------------------------------------------------------- glued particles
def _position_quantum(values: np.ndarray) -> float:
    """Spacing of the printed positions: from the significant digits of a sample of values."""
    sample = np.asarray(values, dtype=np.float64).ravel()
    sample = sample[np.isfinite(sample) & (sample != 0.0)]
    if sample.size == 0:
        return 0.0
    sample = sample[:: max(1, sample.size // 512)]
    digits = 1
    for v in sample:  # a few hundred values: cheap, and only once per import
        while digits < 17 and float(f"{v:.{digits}g}") != v:
            digits += 1
    scale = float(np.max(np.abs(sample)))
    return 10.0 ** (math.floor(math.log10(scale)) - digits + 1)


class _GluedDetector:
    """Accumulates, per particle, how far its motion departs from a rigid wall motion."""

    def __init__(self, geometry: Geometry, tolerance: float | None):
        self.geometry = geometry
        self.tolerance = tolerance
        self.r_min = self.r_max = None
        self.residual = None
        self.rate_min = self.rate_max = None
        self.span = 0.0
        self.near_wall = None

    @staticmethod
    def _linear_fit(t, y):
        """Slope and max |residual| of least-squares lines y(t), y shape (n_f, n, k)."""
        tc = t - t.mean()
        slope = np.tensordot(tc, y - y.mean(axis=0), axes=(0, 0)) / np.dot(tc, tc)
        resid = y - y.mean(axis=0) - tc[:, None, None] * slope
        return slope, np.max(np.abs(resid), axis=0)

    def add(self, win: DumpWindow) -> None:
        g = self.geometry
        pos, t = win.position, win.time
        if self.tolerance is None:
            scale = float(np.max(np.abs(pos[0])))
            self.tolerance = max(4.0 * _position_quantum(pos[0, :, 0]), 1e-12 * scale)
        if g.kind == "couette":
            r = np.hypot(pos[..., 0], pos[..., 1])
            theta = np.unwrap(np.arctan2(pos[..., 1], pos[..., 0]), axis=0)
            rate, resid = self._linear_fit(t, theta[..., None])
            resid = resid[:, 0] * r.mean(axis=0)
            rate = rate[:, 0] * r.mean(axis=0)  # wall speed at the particle, m/s
            lo, hi = r.min(axis=0), r.max(axis=0)
            near = np.minimum(lo - g.inner_radius, g.outer_radius - hi) <= 2.0 * win.radius
        else:
            rate, resid = self._linear_fit(t, pos)
            resid = resid.max(axis=1)
            lo = hi = None
            bmin, bmax = np.asarray(g.box_min), np.asarray(g.box_max)
            gap = np.minimum(pos.min(axis=0) - bmin, bmax - pos.max(axis=0)).min(axis=1)
            near = gap <= 2.0 * win.radius
        self.span = max(self.span, float(t[-1] - t[0]))
        if self.residual is None:
            self.residual, self.rate_min, self.rate_max, self.near_wall = resid, rate, rate, near
            self.r_min, self.r_max = lo, hi
            return
        self.residual = np.maximum(self.residual, resid)
        self.rate_min = np.minimum(self.rate_min, rate)
        self.rate_max = np.maximum(self.rate_max, rate)
        self.near_wall &= near
        if lo is not None:
            self.r_min = np.minimum(self.r_min, lo)
            self.r_max = np.maximum(self.r_max, hi)

    def result(self) -> np.ndarray:
        tol = self.tolerance
        drift = np.max(np.abs(self.rate_max - self.rate_min), axis=-1) if self.rate_max.ndim > 1 \
            else np.abs(self.rate_max - self.rate_min)
        glued = (self.residual <= tol) & (drift * self.span <= tol) & self.near_wall
        if self.r_min is not None:
            glued &= self.r_max - self.r_min <= tol
        return glued


def _fixed_rule_text(kind: str, geometry: Geometry, tol: float | None, types) -> str:
    if kind == "type":
        return f"atom type in {sorted(types)}"
    if kind == "none":
        return "none marked"
    if geometry.kind == "couette":
        return (f"never moving relative to a wall by more than {tol:.3g} m over all windows: "
                "constant distance from the axis, azimuth linear in time with one rate, "
                "within one diameter of a wall (z not tested)")
    return (f"never moving relative to a wall by more than {tol:.3g} m over all windows: "
            "every coordinate linear in time with one velocity, within one diameter of a face")


# --------------------------------------------------------------------------- writing
class _TrajectoryAppender:
    """Trajectory file written one sample at a time (same layout as io.write_trajectories)."""

    def __init__(self, h5: h5py.File, geometry: Geometry, compression: str | None):
        self.h5 = h5
        self.compression = compression
        self.n = 0
        h5.attrs["granmri_kind"] = TRAJECTORY_KIND
        h5.attrs["schema_version"] = SCHEMA_VERSION
        for key, value in geometry.to_attrs().items():
            h5.attrs[key] = value

    def _create(self, win: DumpWindow) -> None:
        n_f, n_pt, _ = win.position.shape
        opts = {"compression": self.compression, "shuffle": self.compression is not None}
        chunks = (1, n_f, min(n_pt, 4096), 3)
        shape = (0, n_f, n_pt, 3)
        self.h5.create_dataset("time", shape=(0, n_f), maxshape=(None, n_f),
                               dtype="f8").attrs["units"] = "s"
        names = [("position", "m"), ("omega", "rad/s")]
        if win.velocity is not None:
            names.append(("velocity", "m/s"))
        for name, units in names:
            ds = self.h5.create_dataset(name, shape=shape, maxshape=(None,) + shape[1:],
                                        chunks=chunks, dtype="f8", **opts)
            ds.attrs["units"] = units

    def append(self, win: DumpWindow) -> None:
        if self.n == 0:
            self._create(win)
        self.n += 1
        for name in ("time", "position", "omega", "velocity"):
            arr = getattr(win, name)
            if arr is None:
                continue
            ds = self.h5[name]
            ds.resize(self.n, axis=0)
            ds[self.n - 1] = arr

    def finish(self, radius, fixed, ids, types, attrs) -> None:
        self.h5.create_dataset("radius", data=radius).attrs["units"] = "m"
        if fixed is not None:
            self.h5.create_dataset("fixed", data=fixed)
        self.h5.create_dataset("particle_id", data=ids)
        if types is not None:
            self.h5.create_dataset("particle_type", data=types)
        for key, value in attrs.items():
            self.h5.attrs[key] = value


def _check_window(win: DumpWindow, geometry: Geometry) -> None:
    """Validate one window through the Trajectories checks (finite, increasing times)."""
    try:
        Trajectories(time=win.time[None], position=win.position[None], omega=win.omega[None],
                     radius=win.radius, geometry=geometry,
                     velocity=None if win.velocity is None else win.velocity[None])
    except InputError as err:
        raise FileFormatError(err.field, err.value, err.expected, source=win.source) from None


def _process(paths, geometry, window_s, every_s, timestep_s, fixed_types, detect_fixed,
             fixed_tolerance, progress, sink):
    """Run the import, calling sink(window) per window.

    Returns (radius, fixed, ids, types, attrs).
    """
    if not isinstance(geometry, Geometry):
        raise InputError("geometry", type(geometry).__name__, "a granmri_core.Geometry")
    number("fixed_tolerance", fixed_tolerance, minimum=0, allow_none=True,
           expected="a non-negative length in m")
    types_set = None
    if fixed_types is not None:
        types_set = sorted({int(t) for t in fixed_types})
        if not types_set:
            raise InputError("fixed_types", fixed_types, "at least one atom type")
    stats: dict = {}
    detector = _GluedDetector(geometry, fixed_tolerance) if (detect_fixed and types_set is None) \
        else None
    last = None
    box_heights = []
    for win in iter_windows(paths, window_s, every_s, timestep_s=timestep_s,
                            need_type=types_set is not None, stats=stats, progress=progress):
        _check_window(win, geometry)
        if detector is not None:
            detector.add(win)
        if np.all(np.isfinite(win.box[:, :2])):
            box_heights.append(float(win.box[2, 1] - win.box[2, 0]))
        sink(win)
        last = win
    if types_set is not None:
        fixed = np.isin(last.types, types_set)
        rule, tol = "type", None
    elif detector is not None:
        fixed = detector.result()
        rule, tol = "motion", detector.tolerance
    else:
        fixed, rule, tol = None, "none", None
    attrs = dict(stats)
    attrs.update(
        engine="LAMMPS/LIGGGHTS text dump", created_by="granmri import-dump",
        fixed_rule=rule, fixed_rule_text=_fixed_rule_text(rule, geometry, tol, types_set),
        fixed_types=json.dumps(types_set) if types_set is not None else "[]",
        fixed_tolerance_m=float(tol) if tol is not None else -1.0,
        n_fixed=int(fixed.sum()) if fixed is not None else 0,
        dump_box_bounds_m=np.asarray(last.box, dtype=np.float64),
    )
    if box_heights:
        attrs["box_height_m"] = float(np.mean(box_heights))
    return last.radius, fixed, last.ids, last.types, attrs


def import_dump(paths, output: str | os.PathLike, *, window_s: float, geometry: Geometry,
                every_s: float | None = None, timestep_s: float = DEFAULT_TIMESTEP,
                fixed_types: Sequence[int] | None = None, detect_fixed: bool = True,
                fixed_tolerance: float | None = None, compression: str | None = "gzip",
                progress: bool | None = None) -> Path:
    """Convert LAMMPS/LIGGGHTS text dumps to a granmri trajectory file, streaming.

    Windows are written one at a time into a temporary HDF5 file beside ``output`` which is
    renamed onto it only when everything succeeded, so memory is bounded by one window and
    no partial output is ever left.

    Parameters
    ----------
    paths : path or sequence of paths
        ``dump custom`` text files (gzip accepted) with columns ``id``, ``x y z`` (or
        ``xu yu zu``), ``omegax omegay omegaz``, ``radius`` (or ``diameter``); ``vx vy vz``
        and ``type`` are used when present; other columns are ignored; any order.
    output : path
        Trajectory file to write.
    window_s : float
        Encoding window, s (the paper: 4.5e-3).
    geometry : Geometry
        Couette cell or box (m).
    every_s : float, optional
        Window spacing, s; None: windows start at gaps between bursts of frames.
    timestep_s : float
        DEM time step converting ``ITEM: TIMESTEP`` to s when the dump has no ``ITEM: TIME``.
    fixed_types : sequence of int, optional
        Atom types of wall-glued particles; without it they are found by motion (see the
        module docstring) unless ``detect_fixed`` is False.
    fixed_tolerance : float, optional
        Motion tolerance of the glued-particle test, m (default: from the printed precision).
    compression : {"gzip", "lzf", None}

    Returns
    -------
    Path

    Raises
    ------
    FileFormatError, InputError
        See :func:`iter_windows` and :func:`read_dump_frames`.
    """
    choice("compression", compression, ("gzip", "lzf", None), expected="'gzip', 'lzf' or None")
    output = Path(output)
    paths = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    for src in paths:
        if output.exists() and Path(src).exists() and os.path.samefile(output, src):
            raise InputError("output", str(output), f"a path other than the input {src} "
                             "(inputs are never modified)")
    with atomic_path(output) as tmp:
        with h5py.File(tmp, "w") as h5:
            app = _TrajectoryAppender(h5, geometry, compression)
            radius, fixed, ids, types, attrs = _process(
                paths, geometry, window_s, every_s, timestep_s, fixed_types, detect_fixed,
                fixed_tolerance, progress, app.append)
            app.finish(radius, fixed, ids, types, attrs)
        trajectory_info(tmp)  # the reader's own checks, without loading the arrays
    return output


def read_dump(paths, *, window_s: float, geometry: Geometry, every_s: float | None = None,
              timestep_s: float = DEFAULT_TIMESTEP, fixed_types: Sequence[int] | None = None,
              detect_fixed: bool = True, fixed_tolerance: float | None = None,
              progress: bool | None = None) -> Trajectories:
    """Like :func:`import_dump`, but return the :class:`Trajectories` in memory."""
    wins: list[DumpWindow] = []
    radius, fixed, _ids, _types, attrs = _process(
        paths, geometry, window_s, every_s, timestep_s, fixed_types, detect_fixed,
        fixed_tolerance, progress, wins.append)
    has_v = wins[0].velocity is not None
    return Trajectories(time=np.stack([w.time for w in wins]),
                        position=np.stack([w.position for w in wins]),
                        omega=np.stack([w.omega for w in wins]), radius=radius,
                        geometry=geometry, fixed=fixed, attrs=attrs,
                        velocity=np.stack([w.velocity for w in wins]) if has_v else None)
