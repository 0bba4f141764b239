"""Long computations of the dashboard, chunk by chunk, that a Cancel button can stop (no Panel).

The core's :func:`~granmri_core.simulation.simulate.simulate` and
:func:`~granmri_core.dem.average.average` run to the end once called. Both are built on
the core's own map-reduce seam (``plan_*`` -> ``*_partial`` per chunk of samples ->
``merge`` -> ``finalise``, the path of ``granmri_core.scale``), so the dashboard runs
that seam itself, one chunk of samples at a time, and between two chunks

- reports the fraction done (a determinate progress bar), and
- checks a :class:`threading.Event`: once set, :class:`Cancelled` is raised before the next
  chunk starts (cooperative: the chunk running finishes, nothing is kept).

Results equal the core's one-call functions to rounding (the same sums, in another order),
as ``granmri_core.scale`` documents for its chunked runs.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Iterable
from dataclasses import replace
from typing import Any

# the core's: granmri_core.compare raises the same one for a cancelled comparison
from granmri_core.errors import Cancelled

__all__ = ["Cancelled", "simulate_chunked", "average_chunked", "DEFAULT_CHUNKS"]

#: Chunks a computation is split into at most (each a Cancel check and a progress step).
DEFAULT_CHUNKS = 10

Progress = Callable[[float, str], None]


def _check(cancel: threading.Event | None, what: str) -> None:
    if cancel is not None and cancel.is_set():
        raise Cancelled(what)


def _slices(n: int, chunks: int) -> list[slice]:
    size = max(1, math.ceil(n / max(1, chunks)))
    return [slice(start, min(start + size, n)) for start in range(0, n, size)]


def simulate_chunked(trajectories, cases: Iterable[str], *, cancel=None,
                     report: Progress | None = None, chunks: int = DEFAULT_CHUNKS,
                     rng=None, **options) -> dict[str, Any]:
    """Simulated signals of in-memory ``trajectories``: case name -> PFGSignal.

    ``options``: those of :func:`~granmri_core.simulation.simulate.simulate` (``sequence``,
    ``method``, ``roi``, ``snr``, ...). All three cases come from one pass when all are
    wanted (``case="all"``), else one pass per case.

    Raises
    ------
    Cancelled
        ``cancel`` was set; checked before every chunk of samples.
    """
    from granmri_core.geometry.roi import particle_z_range
    from granmri_core.simulation.settings import SimulationOptions
    from granmri_core.simulation.simulate import (
        finalise,
        merge,
        plan_simulation,
        simulate_partial,
    )

    report = report or (lambda f, t: None)
    cases = list(cases)
    passes = ["all"] if sorted(cases) == sorted(("translation", "rotation", "both")) \
        else cases
    parts = _slices(trajectories.n_sample, chunks)
    steps, done, out = len(parts) * len(passes), 0, {}
    for case in passes:
        _check(cancel, "simulation")
        gen = _rng(rng)
        plan = plan_simulation(trajectories.geometry, trajectories.radius,
                               trajectories.n_sample, SimulationOptions(case=case, **options),
                               gen, z_range=lambda: particle_z_range(trajectories.position))
        total = None
        for sl in parts:
            _check(cancel, "simulation")
            chunk = _sample_chunk(trajectories, sl)
            part = simulate_partial(chunk, plan, sample_offset=sl.start, progress=False)
            total = part if total is None else merge(total, part)
            done += 1
            report(done / steps, f"simulating case {case}: samples {sl.stop} of "
                                 f"{trajectories.n_sample}")
        _check(cancel, "simulation")
        result = finalise(total, plan, gen)
        out.update(result if isinstance(result, dict) else {case: result})
    return {c: out[c] for c in cases}


def average_chunked(path, *, cancel=None, report: Progress | None = None,
                    chunks: int = DEFAULT_CHUNKS, **options):
    """DEM direct averages of the trajectory file ``path`` (as
    :func:`~granmri_core.dem.average.average` of the path, read chunk by chunk).

    Raises
    ------
    Cancelled
        ``cancel`` was set; checked before every chunk of samples.
    """
    from granmri_core.dem.average import (
        average_partial,
        finalise,
        merge,
        needs_z_span,
        plan_average,
    )
    from granmri_core.dem.settings import AverageOptions
    from granmri_core.formats.hdf5 import read_trajectories, trajectory_info
    from granmri_core.geometry.roi import particle_z_range

    report = report or (lambda f, t: None)
    info = trajectory_info(path)
    opts = AverageOptions(**options).checked()
    n_s = info["n_sample"]
    parts = _slices(n_s, chunks)
    _check(cancel, "average")
    first = read_trajectories(path, samples=parts[0])
    z_end = first.position[0, -1, :, 2]
    z_span = None
    if needs_z_span(info["geometry"], opts.roi, opts.z_center):
        spans = [particle_z_range(first.position)]
        for sl in parts[1:]:
            _check(cancel, "average")
            spans.append(particle_z_range(read_trajectories(path, samples=sl).position))
        z_span = (min(a for a, _ in spans), max(b for _, b in spans))
    plan = plan_average(info["geometry"], first.radius, (float(z_end.min()), float(z_end.max())),
                        opts, fixed=first.fixed, attrs=info["attrs"], source=str(path),
                        z_span=z_span)
    sums = None
    for k, sl in enumerate(parts):
        _check(cancel, "average")
        chunk = first if k == 0 else read_trajectories(path, samples=sl)
        part = average_partial(chunk, plan, sample_offset=sl.start)
        sums = part if sums is None else merge(sums, part)
        report((k + 1) / len(parts), f"averaging: samples {sl.stop} of {n_s}")
    _check(cancel, "average")
    return finalise(sums, plan)


def _sample_chunk(traj, sl: slice):
    """Samples ``sl`` of in-memory trajectories (every particle)."""
    return replace(traj, time=traj.time[sl], position=traj.position[sl], omega=traj.omega[sl],
                   velocity=None if traj.velocity is None else traj.velocity[sl])


def _rng(rng):
    from granmri_core._validate import rng as check_rng  # as simulate() checks its rng

    return check_rng(rng)
