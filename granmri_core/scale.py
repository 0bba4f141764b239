"""Scale-out: simulate and average trajectory files larger than memory, serially or on Dask.

Simulated signals and direct averages are sums over particle-samples, so both are
map-reduce computations over chunks of (samples x particles) of a trajectory file:

1. a cheap scan gathers what every chunk must share (radii, the particles' z extent),
2. each chunk is read from the file *by the task that processes it*
   (``read_trajectories(path, samples=..., particles=...)``) and turned into mergeable
   partial sums by the same science code as the in-memory path
   (:func:`granmri_core.simulation.simulate.simulate_partial`,
   :func:`granmri_core.dem.average.average_partial`),
3. partials are merged in a tree (:func:`granmri_core.simulation.simulate.merge`,
   :func:`granmri_core.dem.average.merge`) and finalised once on the caller's side (noise of
   ``snr`` is drawn there, after the reduction).

Memory is bounded by the chunk size (``chunk_bytes``, or ``chunk_samples`` x
``chunk_particles``), never by the file size: no array larger than a chunk exists anywhere,
and only small partial sums (a few hundred kB) travel between tasks. The results equal the
in-memory :func:`~granmri_core.simulate` / :func:`~granmri_core.average`
to rounding (the sums are only reordered); satellite points are drawn from one stream per
particle-sample, so they do not depend on the chunking either.

Settings travel as frozen records: :class:`~granmri_core.simulation.settings.SimulationOptions`
or :class:`~granmri_core.dem.settings.AverageOptions` (what to compute) and :class:`ChunkOptions`
(how to split and run it), validated once before the file is opened; :func:`run_simulation` and
:func:`run_average` do the work, and :func:`simulate_file` / :func:`average_file` are their thin
keyword wrappers.

Schedulers (``scheduler=``): ``None`` runs the chunks one after the other in this process;
``"threads"``, ``"processes"`` and ``"synchronous"`` use Dask's local schedulers; any other
string is the address of a ``distributed`` scheduler (``tcp://host:port``); or pass a
``distributed.Client`` as ``client=``. Dask is optional (``pip install 'granmri[dask]'``)
and imported only when a scheduler is asked for. Workers must be able to open ``path``.
"""

from __future__ import annotations

import contextlib
import functools
import os
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from ._validate import number
from .dem.average import AverageOptions, average_partial, needs_z_span, plan_average
from .dem.average import finalise as finalise_average
from .dem.average import merge as merge_average
from .errors import InputError
from .formats.hdf5 import read_trajectories, trajectory_info
from .geometry.roi import DEFAULT_VOXEL_SIZE, QUADRATURE_TOL, ROI
from .simulation.settings import SimulationOptions
from .simulation.simulate import DEFAULT_SATELLITES, plan_simulation, simulate_partial
from .simulation.simulate import finalise as finalise_simulation
from .simulation.simulate import merge as merge_simulation
from .simulation.sphere import DEFAULT_QUAD_TOL
from .units import MIB

__all__ = ["DEFAULT_CHUNK_BYTES", "DEFAULT_CONNECT_TIMEOUT", "LOCAL_SCHEDULERS", "ChunkOptions",
           "chunk_grid", "simulate_file", "average_file", "run_simulation", "run_average"]

#: Default budget of one chunk's trajectory arrays (position, omega and velocity if stored).
DEFAULT_CHUNK_BYTES = 64 * MIB
#: Seconds to wait for a scheduler address to answer (distributed's own default is 30 s).
DEFAULT_CONNECT_TIMEOUT = 10.0
#: Dask's local schedulers accepted by ``scheduler=``.
LOCAL_SCHEDULERS = ("threads", "processes", "synchronous")
# Partials merged per reduction task: a shallow tree, few tasks.
_FAN_IN = 8
# Particles per HDF5 chunk of write_trajectories: automatic particle chunks are multiples.
_H5_PARTICLES = 4096


# --------------------------------------------------------------------------- chunking
def chunk_grid(info: dict[str, Any], chunk_samples: int | None = None,
               chunk_particles: int | None = None,
               chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> list[tuple[slice, slice]]:
    """Split a trajectory file into chunks of (samples, particles).

    Parameters
    ----------
    info : dict
        :func:`granmri_core.formats.hdf5.trajectory_info` of the file.
    chunk_samples, chunk_particles : int, optional
        Chunk extent; by default all particles and as many samples as fit in ``chunk_bytes``
        (particles are split only when one sample alone exceeds it).
    chunk_bytes : int
        Budget of one chunk's trajectory arrays, bytes.

    Returns
    -------
    list of (slice, slice)
        Sample and particle slices, sample-major; they partition the file.
    """
    return _grid(info, *_check_chunks(chunk_samples, chunk_particles, chunk_bytes))


def _check_chunks(chunk_samples, chunk_particles, chunk_bytes) -> tuple:
    return tuple(number(name, value, positive=True, integer=True, allow_none=True,
                        expected="a positive integer")
                 for name, value in (("chunk_samples", chunk_samples),
                                     ("chunk_particles", chunk_particles),
                                     ("chunk_bytes", chunk_bytes)))


def _grid(info: dict[str, Any], chunk_samples: int | None, chunk_particles: int | None,
          chunk_bytes: int) -> list[tuple[slice, slice]]:
    """:func:`chunk_grid` of checked chunk sizes."""
    n_s, n_f, n_p = info["n_sample"], info["n_frame"], info["n_particle"]
    per_particle_sample = n_f * 3 * 8 * (3 if info["has_velocity"] else 2)
    if chunk_particles is None:
        fit = max(1, chunk_bytes // per_particle_sample // (chunk_samples or 1))
        if fit >= n_p:
            chunk_particles = n_p
        else:  # whole HDF5 chunks where possible, so none is decompressed twice
            chunk_particles = fit // _H5_PARTICLES * _H5_PARTICLES or fit
    if chunk_samples is None:
        chunk_samples = max(1, chunk_bytes // (per_particle_sample * chunk_particles))
    cs, cp = int(min(chunk_samples, n_s)), int(min(chunk_particles, n_p))
    return [(slice(s, min(s + cs, n_s)), slice(p, min(p + cp, n_p)))
            for s in range(0, n_s, cs) for p in range(0, n_p, cp)]


def _describe(grid: list[tuple[slice, slice]], scheduler, client) -> str:
    cs = max(s.stop - s.start for s, _ in grid)
    cp = max(p.stop - p.start for _, p in grid)
    where = ("serial (one chunk at a time)" if scheduler is None and client is None
             else f"Dask scheduler {scheduler!s}" if client is None else "Dask client")
    return (f"map-reduce over {len(grid)} chunk(s) of <= {cs} samples x {cp} particles, "
            f"{where}; partial sums merged exactly")


# --------------------------------------------------------------------------- tasks
# Module-level functions: Dask ships them to workers by reference. Each reads its own chunk.
def _read(path: str, samples: slice, particles: slice):
    return read_trajectories(path, samples=samples, particles=particles)


def _simulate_task(path: str, samples: slice, particles: slice, plan):
    chunk = _read(path, samples, particles)
    return simulate_partial(chunk, plan, sample_offset=samples.start,
                            particle_offset=particles.start, progress=False)


def _average_task(path: str, samples: slice, particles: slice, plan):
    chunk = _read(path, samples, particles)
    # a sample split into several particle chunks counts once in the volume fractions
    return average_partial(chunk, plan, count_samples=particles.start == 0,
                           sample_offset=samples.start)


def _scan_task(path: str, samples: slice, particles: slice, all_z: bool) -> dict[str, Any]:
    """Radii, glued flags and z extents of one chunk (what the plans need)."""
    chunk = _read(path, samples, particles)
    out: dict[str, Any] = {"pieces": [], "z_end0": None, "z": None}
    if samples.start == 0:
        z_end = chunk.position[0, -1, :, 2]
        out["z_end0"] = (float(z_end.min()), float(z_end.max()))
        out["pieces"] = [(particles.start, chunk.radius.copy(),
                          None if chunk.fixed is None else chunk.fixed.copy())]
    if all_z:
        z = chunk.position[..., 2]
        out["z"] = (float(z.min()), float(z.max()))
    return out


def _span(a, b):
    if a is None or b is None:
        return a if b is None else b
    return min(a[0], b[0]), max(a[1], b[1])


def _merge_scan(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    return {"pieces": a["pieces"] + b["pieces"], "z_end0": _span(a["z_end0"], b["z_end0"]),
            "z": _span(a["z"], b["z"])}


def _merge_all(parts: list, merge: Callable):
    return functools.reduce(merge, parts)


# --------------------------------------------------------------------------- execution
def _check_scheduler(scheduler, client, n_workers, connect_timeout=DEFAULT_CONNECT_TIMEOUT
                     ) -> None:
    number("connect_timeout", connect_timeout, positive=True,
           expected="a positive number of seconds")
    number("n_workers", n_workers, positive=True, integer=True, allow_none=True,
           expected="a positive integer or None")
    if scheduler is not None and client is not None:
        raise InputError("scheduler", scheduler, "None when a client is given")
    if scheduler is not None and not (isinstance(scheduler, str) and scheduler.strip()):
        raise InputError("scheduler", scheduler, f"one of {LOCAL_SCHEDULERS}, a scheduler "
                         "address such as tcp://host:8786, or None (serial)")
    if scheduler is not None and scheduler not in LOCAL_SCHEDULERS and ":" not in scheduler:
        raise InputError("scheduler", scheduler, f"one of {LOCAL_SCHEDULERS} or a scheduler "
                         "address host:port (tcp://host:8786)")
    if scheduler is not None or client is not None:
        try:
            import dask  # noqa: F401
            if scheduler not in LOCAL_SCHEDULERS:
                import distributed  # noqa: F401
        except ImportError:
            raise InputError("scheduler", scheduler if client is None else "client",
                             "Dask installed (pip install 'granmri[dask]')") from None


def _map_reduce(task: Callable, path: str, grid: list[tuple[slice, slice]], extra,
                merge: Callable, *, scheduler, client, n_workers, progress, desc: str):
    """merge(task(path, s, p, extra) for (s, p) in grid), serially or on Dask."""
    disable = None if progress is None else not progress
    if scheduler is None and client is None:
        total = None
        with tqdm(total=len(grid), desc=desc, unit="chunk", disable=disable) as bar:
            for samples, particles in grid:
                part = task(path, samples, particles, extra)
                total = part if total is None else merge(total, part)
                bar.update(1)
        return total
    if client is None:  # addresses were turned into clients by _session
        return _local_dask(task, path, grid, extra, merge, scheduler, n_workers, disable, desc)
    return _distributed(task, path, grid, extra, merge, client, disable, desc)


@contextlib.contextmanager
def _session(scheduler, client, connect_timeout: float = DEFAULT_CONNECT_TIMEOUT):
    """The (scheduler, client) to run on: one client per call for a scheduler address."""
    if client is not None or scheduler is None or scheduler in LOCAL_SCHEDULERS:
        yield scheduler, client
        return
    from distributed import Client

    try:
        own = Client(scheduler, set_as_default=False, timeout=float(connect_timeout))
    except (OSError, TimeoutError) as err:  # unreachable, refused, wrong protocol
        raise InputError("scheduler", scheduler, f"a reachable Dask scheduler address ({err})"
                         ) from None
    with own:
        yield None, own


def _local_dask(task, path, grid, extra, merge, scheduler, n_workers, disable, desc):
    import dask
    from dask.callbacks import Callback

    token = uuid.uuid4().hex[:12]
    name = f"granmri-{desc}-{token}"
    leaves = [dask.delayed(task, pure=False)(path, s, p, extra, dask_key_name=f"{name}-{i}")
              for i, (s, p) in enumerate(grid)]
    leaf_keys = {f"{name}-{i}" for i in range(len(grid))}
    total = _tree(leaves, lambda group, level, j: dask.delayed(_merge_all, pure=False)(
        group, merge, dask_key_name=f"{name}-merge-{level}-{j}"))
    bar = tqdm(total=len(grid), desc=desc, unit="chunk", disable=disable)

    class _Progress(Callback):
        def _posttask(self, key, result, dsk, state, worker_id):
            if key in leaf_keys:
                bar.update(1)

    kwargs = {} if n_workers is None else {"num_workers": int(n_workers)}
    try:
        with _Progress():
            (result,) = dask.compute(total, scheduler=scheduler, **kwargs)
    finally:
        bar.close()
    return result


def _distributed(task, path, grid, extra, merge, client, disable, desc):
    from distributed import as_completed

    token = uuid.uuid4().hex[:12]
    name = f"granmri-{desc}-{token}"
    leaves = client.map(task, [path] * len(grid), [s for s, _ in grid], [p for _, p in grid],
                        [extra] * len(grid), key=[f"{name}-{i}" for i in range(len(grid))],
                        pure=False)
    futures = list(leaves)

    def submit(group, level, j):
        fut = client.submit(_merge_all, group, merge, key=f"{name}-merge-{level}-{j}",
                            pure=False)
        futures.append(fut)
        return fut

    try:
        total = _tree(leaves, submit)
        with tqdm(total=len(grid), desc=desc, unit="chunk", disable=disable) as bar:
            for fut in as_completed(leaves):
                if fut.status == "error":
                    fut.result()  # re-raises the task's exception here
                bar.update(1)
        return total.result()
    finally:
        client.cancel(futures)  # on error, stop what is still queued; else releases results


def _tree(items: list, combine: Callable):
    """Reduce ``items`` in groups of _FAN_IN with ``combine(group, level, index)``."""
    level = 0
    while len(items) > 1:
        items = [combine(items[i:i + _FAN_IN], level, j)
                 for j, i in enumerate(range(0, len(items), _FAN_IN))]
        level += 1
    return items[0]


def _scan(grid, all_z: bool, run: Callable) -> dict[str, Any]:
    """Radii and glued flags of all particles; z extents (end of sample 0; all frames)."""
    rows = grid if all_z else [(slice(0, 1), p) for s, p in grid if s.start == 0]
    found = run(_scan_task, rows, all_z, _merge_scan, "scan")
    pieces = sorted(found["pieces"], key=lambda piece: piece[0])
    radius = np.concatenate([r for _, r, _ in pieces])
    fixed = None if pieces[0][2] is None else np.concatenate([f for _, _, f in pieces])
    return {"radius": radius, "fixed": fixed, "z_end0": found["z_end0"], "z": found["z"]}


def _source(path) -> str:
    if not isinstance(path, (str, os.PathLike)):
        raise InputError("path", type(path).__name__, "a trajectory file path")
    return str(path)


def _task_path(path: str) -> str:
    # absolute, for workers started in another directory (a cluster's shared file system)
    return os.path.abspath(path)


# --------------------------------------------------------------------------- settings
@dataclass(frozen=True)
class ChunkOptions:
    """How a file is split into chunks and where they run (see :func:`simulate_file`).

    Building a record does not validate it; :meth:`checked` does (once: a checked record
    remembers it). Derive variants with :func:`dataclasses.replace`.

    Attributes
    ----------
    chunk_samples, chunk_particles : int or None
        Chunk extent (:func:`chunk_grid`).
    chunk_bytes : int
        Budget of one chunk's trajectory arrays, bytes.
    scheduler : {None, "threads", "processes", "synchronous"} or str
        None: serial in this process; a Dask local scheduler; or a scheduler address.
    client : distributed.Client, optional
        Run on this client instead (not closed).
    n_workers : int or None
        Workers of the local ``threads``/``processes`` schedulers.
    progress : bool or None
        tqdm progress over chunks (default: only on a terminal).
    connect_timeout : float
        Seconds to wait for a scheduler address to answer.
    """

    chunk_samples: int | None = None
    chunk_particles: int | None = None
    chunk_bytes: int = DEFAULT_CHUNK_BYTES
    scheduler: str | None = None
    client: Any = None
    n_workers: int | None = None
    progress: bool | None = None
    connect_timeout: float = DEFAULT_CONNECT_TIMEOUT
    # set by checked(): the record is immutable, so it stays valid
    _valid: bool = field(default=False, init=False, repr=False, compare=False)

    def checked(self) -> ChunkOptions:
        """This record validated, chunk sizes as ``int`` (scheduler and Dask availability too).

        Raises
        ------
        InputError
            Bad chunk size, scheduler, client or timeout; Dask missing for a scheduler.
        """
        if self._valid:
            return self
        _check_scheduler(self.scheduler, self.client, self.n_workers, self.connect_timeout)
        samples, particles, size = _check_chunks(self.chunk_samples, self.chunk_particles,
                                                 self.chunk_bytes)
        out = replace(self, chunk_samples=samples, chunk_particles=particles, chunk_bytes=size)
        object.__setattr__(out, "_valid", True)
        return out

    def grid(self, info: dict[str, Any]) -> list[tuple[slice, slice]]:
        """:func:`chunk_grid` of a file's ``info`` with these chunk sizes."""
        c = self.checked()
        return _grid(info, c.chunk_samples, c.chunk_particles, c.chunk_bytes)


def _record(name: str, value, kind: type):
    if value is None:
        return kind()
    if not isinstance(value, kind):
        raise InputError(name, type(value).__name__, f"a {kind.__name__} or None")
    return value


# --------------------------------------------------------------------------- record API
def run_simulation(path: str | os.PathLike, options: SimulationOptions | None = None,
                   chunking: ChunkOptions | None = None, rng=None):
    """:func:`simulate_file` of settings records (the work; :func:`simulate_file` wraps it).

    Parameters
    ----------
    path : str or path
        Trajectory file; with Dask, every worker must be able to open it.
    options : SimulationOptions, optional
        What to simulate (default ``SimulationOptions()``).
    chunking : ChunkOptions, optional
        How to split and run it (default ``ChunkOptions()``: serial, 64 MB chunks).
    rng : numpy.random.Generator or int or None
        Satellite streams and noise, as in :func:`~granmri_core.simulation.simulate.simulate`.

    Returns
    -------
    PFGSignal or dict of str to PFGSignal
        As :func:`simulate_file`.

    Raises
    ------
    InputError, FileFormatError
        As :func:`simulate_file`. Every argument is checked (once) before the file is opened,
        the ROI against the file's geometry before any chunk is read.
    """
    with _prepared(path, options, SimulationOptions, chunking) as (src, options, chunking,
                                                                   info, grid, run):
        scan = _scan(grid, not isinstance(options.roi, ROI), run)
        gen = np.random.default_rng(rng)
        plan = plan_simulation(info["geometry"], scan["radius"], info["n_sample"], options, gen,
                               z_range=scan["z"])
        total = run(_simulate_task, grid, plan, merge_simulation, "simulate")
    result = finalise_simulation(total, plan, gen)
    for sig in (result.values() if isinstance(result, dict) else (result,)):
        sig.attrs["trajectory_file"] = src
        sig.attrs["computation"] = _describe(grid, chunking.scheduler, chunking.client)
    return result


@contextlib.contextmanager
def _prepared(path, options, options_type, chunking):
    """Check the records (once, before the file is opened), read the file's layout, open the
    scheduler session: yields (source, options, chunking, info, grid, run)."""
    src = _source(path)
    chunking = _record("chunking", chunking, ChunkOptions).checked()
    options = _record("options", options, options_type).checked()
    info = trajectory_info(src)
    grid = chunking.grid(info)
    options.region(info["geometry"], (0.0, 0.0))  # stand-in z extent: the ROI is built later
    with _session(chunking.scheduler, chunking.client, chunking.connect_timeout) as (on, cl):
        run = functools.partial(_run, _task_path(src), scheduler=on, client=cl,
                                n_workers=chunking.n_workers, progress=chunking.progress)
        yield src, options, chunking, info, grid, run


def run_average(path: str | os.PathLike, options: AverageOptions | None = None,
                chunking: ChunkOptions | None = None):
    """:func:`average_file` of settings records (the work; :func:`average_file` wraps it).

    Parameters
    ----------
    path : str or path
        Trajectory file; with Dask, every worker must be able to open it.
    options : AverageOptions, optional
        What to average (default ``AverageOptions()``).
    chunking : ChunkOptions, optional
        How to split and run it (default ``ChunkOptions()``).

    Returns
    -------
    DEMProfile
        As :func:`average_file`.

    Raises
    ------
    InputError, FileFormatError
        As :func:`average_file`. Every argument is checked (once) before the file is opened,
        the ROI against the file's geometry before any chunk is read.
    """
    with _prepared(path, options, AverageOptions, chunking) as (src, options, chunking,
                                                                info, grid, run):
        # the default paper-bar centre: all samples and frames, as simulate_file
        scan = _scan(grid, needs_z_span(info["geometry"], options.roi, options.z_center), run)
        plan = plan_average(info["geometry"], scan["radius"], scan["z_end0"], options,
                            fixed=scan["fixed"], attrs=info["attrs"], source=src,
                            z_span=scan["z"])
        sums = run(_average_task, grid, plan, merge_average, "average")
    profile = finalise_average(sums, plan)
    profile.settings["computation"] = _describe(grid, chunking.scheduler, chunking.client)
    return profile


# --------------------------------------------------------------------------- public API
def simulate_file(path: str | os.PathLike, sequence=None, case: str = "both",
                  method: str = "exact", n_satellites: int = DEFAULT_SATELLITES,
                  voxel_size: float = DEFAULT_VOXEL_SIZE, roi: ROI | str | None = None,
                  snr: float | None = None, rng=None, *, quad_nodes: int | None = None,
                  quad_tol: float = DEFAULT_QUAD_TOL, omega_model: str = "mean",
                  time_model: str = "continuous", faces: str = "exact", weights: str = "sphere",
                  store_samples: bool = False, chunk_samples: int | None = None,
                  chunk_particles: int | None = None,
                  chunk_bytes: int = DEFAULT_CHUNK_BYTES, scheduler: str | None = None,
                  client=None, n_workers: int | None = None, progress: bool | None = None,
                  connect_timeout: float = DEFAULT_CONNECT_TIMEOUT):
    """:func:`granmri_core.simulation.simulate.simulate` of a trajectory file, chunk by chunk.

    Parameters
    ----------
    path : str or path
        Trajectory file; with Dask, every worker must be able to open it.
    sequence, case, method, n_satellites, voxel_size, roi, snr, rng, quad_nodes, quad_tol, \
omega_model, time_model, faces, weights, store_samples
        As in :func:`~granmri_core.simulation.simulate.simulate` (same results to rounding).
        With ``roi`` given as an ROI the scan for the particles' z extent is skipped.
    chunk_samples, chunk_particles, chunk_bytes
        Chunking (:func:`chunk_grid`); memory per task is bounded by the chunk.
    scheduler : {None, "threads", "processes", "synchronous"} or str
        None: serial in this process; a Dask local scheduler; or a ``distributed``
        scheduler address.
    client : distributed.Client, optional
        Run on this client instead (not closed).
    n_workers : int, optional
        Workers of the local ``threads``/``processes`` schedulers (default: CPU count).
    progress : bool, optional
        tqdm progress over chunks (default: only on a terminal).
    connect_timeout : float
        Seconds to wait for a scheduler address to answer before raising InputError.

    Returns
    -------
    PFGSignal or dict of str to PFGSignal
        With ``trajectory_file`` and ``computation`` (chunking) in ``attrs``.

    Raises
    ------
    InputError
        Bad argument (as :func:`simulate`, and chunking, scheduler, Dask missing); frames
        that do not cover the waveform (raised from the task that reads them).
    FileFormatError
        The file or one of its chunks is not a valid trajectory file.
    """
    options = SimulationOptions(
        sequence=sequence, case=case, method=method, n_satellites=n_satellites,
        voxel_size=voxel_size, roi=roi, snr=snr, quad_nodes=quad_nodes, quad_tol=quad_tol,
        omega_model=omega_model, time_model=time_model, faces=faces, weights=weights,
        store_samples=store_samples)
    chunking = ChunkOptions(chunk_samples=chunk_samples, chunk_particles=chunk_particles,
                            chunk_bytes=chunk_bytes, scheduler=scheduler, client=client,
                            n_workers=n_workers, progress=progress,
                            connect_timeout=connect_timeout)
    return run_simulation(path, options, chunking, rng)


def average_file(path: str | os.PathLike, roi: str | ROI | None = None,
                 voxel_size: float = DEFAULT_VOXEL_SIZE, include_fixed: bool = False, *,
                 z_center: float | None = None, height: float | None = None,
                 tol: float = QUADRATURE_TOL, sequence=None, omega_model: str = "mean",
                 spin_weights: str = "volume", chunk_samples: int | None = None,
                 chunk_particles: int | None = None, chunk_bytes: int = DEFAULT_CHUNK_BYTES,
                 scheduler: str | None = None, client=None, n_workers: int | None = None,
                 progress: bool | None = None, connect_timeout: float = DEFAULT_CONNECT_TIMEOUT):
    """:func:`granmri_core.dem.average.average` of a trajectory file, chunk by chunk.

    Parameters
    ----------
    path : str or path
        Trajectory file; with Dask, every worker must be able to open it.
    roi, voxel_size, include_fixed, z_center, height, tol, sequence, omega_model, spin_weights
        As in :func:`~granmri_core.dem.average.average` (same results to rounding).
    chunk_samples, chunk_particles, chunk_bytes, scheduler, client, n_workers, progress, \
connect_timeout
        As in :func:`simulate_file`.

    Returns
    -------
    DEMProfile
        ``settings["computation"]`` records the chunking.

    Raises
    ------
    InputError
        Bad argument (as :func:`average`, and chunking, scheduler, Dask missing).
    FileFormatError
        The file or one of its chunks is not a valid trajectory file.
    """
    options = AverageOptions(roi=roi, voxel_size=voxel_size, include_fixed=include_fixed,
                             z_center=z_center, height=height, tol=tol, sequence=sequence,
                             omega_model=omega_model, spin_weights=spin_weights)
    chunking = ChunkOptions(chunk_samples=chunk_samples, chunk_particles=chunk_particles,
                            chunk_bytes=chunk_bytes, scheduler=scheduler, client=client,
                            n_workers=n_workers, progress=progress,
                            connect_timeout=connect_timeout)
    return run_average(path, options, chunking)


def _run(path, task, grid, extra, merge, desc, *, scheduler, client, n_workers, progress):
    return _map_reduce(task, path, grid, extra, merge, scheduler=scheduler, client=client,
                       n_workers=n_workers, progress=progress, desc=desc)

