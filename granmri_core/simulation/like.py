"""The acquisition of a signal file, for simulating a DEM scene like with like.

An experiment's signal file records how it was acquired: its p values (and, when granmri wrote
it, the gradient waveform and amplitudes), the lobe timing delta / Delta, the voxel centres and
size and the ROI. :func:`acquisition_like` turns those into the :class:`Sequence` and
:class:`ROI` with which a DEM scene must be simulated so that its signal lies on the
experiment's grid: same p values, same waveform, same voxels, same ROI kind and bar. What cannot
be matched is an :class:`~granmri_core.errors.InputError` naming the attribute at fault.

What is taken from where:

- **p and waveform**: ``waveform_times_s``, ``waveform_shape`` and
  ``gradient_amplitudes_T_per_m`` when recorded (checked against ``p``); otherwise a bipolar
  pair from ``delta_s`` and ``Delta_s`` with amplitudes A = -p / (gamma delta Delta), one per p.
- **voxels**: the file's ``position`` (distance from the inner wall, m) and ``voxel_size_m``
  (else the spacing of ``position``); the voxels may be any contiguous run of the scene's gap
  (a cropped field of view), the last one cut at the outer wall as granmri's ROIs are.
- **ROI**: ``roi`` (``paper`` / ``annulus`` / ``box``) and, for ``paper``, ``bar_width_m`` and
  ``bar_height_m``. The bar's z centre is the scene's own (the middle of its particles): a DEM
  slice is periodic in z, the experiment's bar height in its cell has no counterpart there.
- **geometry**: where the file records ``inner_radius_m`` / ``outer_radius_m`` they must equal
  the scene's (1 um); otherwise only the field of view is checked (every voxel inside the gap).
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..formats.hdf5 import Geometry, PFGSignal, read_signal, read_trajectories, trajectory_info
from ..geometry.roi import ROI, ROI_KINDS, make_roi, particle_z_range
from ..units import GAMMA_PROTON, MM
from .sequence import Sequence

__all__ = ["acquisition_like", "acquisition_like_files", "check_trimmed", "file_z_range",
           "like_attrs", "GEOMETRY_TOL"]

#: Largest difference of a recorded radius from the scene's that still counts as equal, m.
GEOMETRY_TOL = 1e-6
# relative tolerance of the p check and of the voxel grid (fraction of a voxel)
_P_RTOL = 1e-6
_GRID_TOL = 1e-3


def acquisition_like(experiment: PFGSignal, geometry: Geometry,
                     z_range: tuple[float, float] | None = None, *, roi: str | None = None,
                     source: str | None = None) -> tuple[Sequence, ROI]:
    """The sequence and ROI that simulate a scene on ``experiment``'s acquisition grid.

    Parameters
    ----------
    experiment : PFGSignal
        The signal whose acquisition is copied (its ``p``, ``position`` and ``attrs``).
    geometry : Geometry
        The scene's geometry (of its trajectory file).
    z_range : (float, float), optional
        The scene's particle z extent, m; required for a ``paper`` ROI (the bar's z centre is
        its middle).
    roi : {"paper", "annulus", "box"}, optional
        ROI kind for a file that records none (a measured signal); must agree with a recorded
        one.
    source : str, optional
        Name of the experiment file, for error messages.

    Returns
    -------
    sequence : Sequence
        Waveform and amplitudes; ``sequence.p`` equals ``experiment.p`` (to 1e-6 of max |p|).
    roi : ROI
        Voxel edges, shape (experiment.n_voxel + 1,), whose centres are ``experiment.position``.

    Raises
    ------
    InputError
        Missing acquisition attributes, p values that disagree with the recorded amplitudes, a
        geometry different from the scene's, voxels outside the scene's gap (field of view), an
        irregular voxel grid, or an ROI kind that does not fit the geometry.
    """
    if not isinstance(experiment, PFGSignal):
        raise InputError("experiment", type(experiment).__name__, "a granmri_core.PFGSignal",
                         source)
    if not isinstance(geometry, Geometry):
        raise InputError("geometry", type(geometry).__name__, "a granmri_core.Geometry", source)
    seq = _sequence(experiment, source)
    return seq, _roi(experiment, geometry, z_range, roi, source)


def acquisition_like_files(experiment: str | os.PathLike, trajectories: str | os.PathLike, *,
                           roi: str | None = None) -> tuple[Sequence, ROI]:
    """:func:`acquisition_like` of an experiment file for a trajectory file.

    Reads only the experiment and, for a ``paper`` ROI, the trajectories' z extent (one sample
    at a time).
    """
    src = str(experiment)
    signal = read_signal(experiment)
    info = trajectory_info(trajectories)
    kind = signal.attrs.get("roi", roi)
    check_trimmed(info["attrs"], kind, str(trajectories))
    z_range = file_z_range(trajectories, info["n_sample"]) if kind == "paper" else None
    return acquisition_like(signal, info["geometry"], z_range, roi=roi, source=src)


def check_trimmed(traj_attrs: dict, kind: str | None, source: str | None = None) -> None:
    """Refuse a trajectory file trimmed to the paper bars for any other ROI.

    ``build_examples.py`` keeps only the spheres near the paper ROI's bars
    (``attrs["trimmed"]``); simulated through an annulus they would be a silent subsample.
    """
    trimmed = str(traj_attrs.get("trimmed", ""))
    if "paper ROI" in trimmed and kind not in (None, "paper"):
        raise InputError("roi", kind, "'paper': the trajectory file is trimmed to the spheres "
                         f"near the paper ROI bars ({trimmed[:60]}...); use the full "
                         "trajectories for this ROI", source)


def file_z_range(path: str | os.PathLike, n_sample: int) -> tuple[float, float]:
    """Particle z extent over all samples and frames of a trajectory file, m (sample-wise)."""
    lo, hi = np.inf, -np.inf
    for s in range(int(n_sample)):
        z = particle_z_range(read_trajectories(path, samples=slice(s, s + 1)).position)
        lo, hi = min(lo, z[0]), max(hi, z[1])
    return float(lo), float(hi)


def like_attrs(experiment: str | os.PathLike | None, roi: ROI) -> dict[str, Any]:
    """Attributes recording that a simulation copied an experiment's acquisition."""
    g = roi.geometry
    out: dict[str, Any] = {
        "acquisition_like": "in memory" if experiment is None else str(Path(experiment)),
        "acquisition_like_matched": (
            "p values and gradient waveform (delta, Delta), voxel centres and size, ROI kind "
            "and bar size of the experiment; bar z centre = middle of the scene's particles"),
    }
    if g.kind == "couette":
        out.update(inner_radius_m=float(g.inner_radius), outer_radius_m=float(g.outer_radius))
    return out


# --------------------------------------------------------------------------- sequence
def _sequence(sig: PFGSignal, source: str | None) -> Sequence:
    a = sig.attrs
    p = np.asarray(sig.p, dtype=np.float64)
    p_scale = float(np.max(np.abs(p)))
    waveform = ("waveform_times_s", "waveform_shape", "gradient_amplitudes_T_per_m")
    delta, Delta = a.get("delta_s"), a.get("Delta_s")
    if all(k in a for k in waveform):
        try:
            seq = Sequence(np.asarray(a["waveform_times_s"], dtype=np.float64),
                           np.asarray(a["waveform_shape"], dtype=np.float64),
                           np.asarray(a["gradient_amplitudes_T_per_m"], dtype=np.float64),
                           None if delta is None else float(delta),
                           None if Delta is None else float(Delta))
        except (TypeError, ValueError) as err:
            raise InputError("attrs.waveform_times_s", "unusable waveform",
                             f"a valid recorded gradient waveform ({err})", source) from None
        if seq.p.shape != p.shape or np.any(np.abs(seq.p - p) > _P_RTOL * p_scale):
            raise InputError("p", f"{p.size} values, max |p| {p_scale:.6g} s/m",
                             "the p values of the recorded gradient amplitudes and waveform "
                             f"(max |p| {float(np.max(np.abs(seq.p))):.6g} s/m)", source)
        return seq
    if delta is None or Delta is None:
        missing = [k for k in ("delta_s", "Delta_s") if a.get(k) is None]
        raise InputError(f"attrs.{missing[0]}", "missing",
                         "the experiment's lobe timing delta_s and Delta_s (or its waveform_* "
                         "and gradient_amplitudes_T_per_m attributes) to simulate like it",
                         source)
    base = Sequence.bipolar(delta=float(delta), Delta=float(Delta), g_max=1.0, n_steps=3)
    per_tesla = base.moment1 * GAMMA_PROTON  # p of an amplitude of 1 T/m
    return dataclasses.replace(base, amplitudes=p / per_tesla)


# --------------------------------------------------------------------------- voxels, ROI
def _roi(sig: PFGSignal, geometry: Geometry, z_range, roi, source) -> ROI:
    a = sig.attrs
    kind = a.get("roi")
    if kind is None:
        if roi is None:
            raise InputError("attrs.roi", "missing", f"the experiment's ROI kind, or an ROI "
                             f"given for it (one of {ROI_KINDS})", source)
        kind = roi
    elif roi is not None and roi != kind:
        raise InputError("roi", roi, f"the experiment's recorded ROI {kind!r}", source)
    if kind not in ROI_KINDS:
        raise InputError("attrs.roi", kind, f"one of {ROI_KINDS}", source)
    _check_geometry(a, geometry, source)
    pos = np.asarray(sig.position, dtype=np.float64)
    voxel = a.get("voxel_size_m")
    if voxel is None:
        if pos.size < 2:
            raise InputError("attrs.voxel_size_m", "missing",
                             "the voxel size (a single-voxel file must record it)", source)
        voxel = float(np.median(np.diff(pos)))
    voxel = float(voxel)
    if not voxel > 0:
        raise InputError("attrs.voxel_size_m", voxel, "a positive voxel size in m", source)
    z_center = None
    if kind == "paper":
        if z_range is None:
            raise InputError("z_range", None, "the scene's particle z extent (paper ROI)", source)
        z_center = 0.5 * (float(z_range[0]) + float(z_range[1]))
    bar = {k: float(a[f"bar_{k}_m"]) for k in ("width", "height") if f"bar_{k}_m" in a}
    full = make_roi(geometry, kind, voxel, z_center=z_center,
                    **{f"bar_{k}": v for k, v in bar.items()})
    edges = _edges(pos, voxel, float(full.edges[-1]), source)
    return dataclasses.replace(full, edges=edges)


def _check_geometry(a: dict, geometry: Geometry, source) -> None:
    if geometry.kind != "couette":
        return
    for key, value in (("inner_radius_m", geometry.inner_radius),
                       ("outer_radius_m", geometry.outer_radius)):
        if key in a and abs(float(a[key]) - float(value)) > GEOMETRY_TOL:
            raise InputError(f"attrs.{key}", float(a[key]),
                             f"the scene's {key.split('_')[0]} radius {value / MM:.6g} mm "
                             "(different geometry: the scene cannot be simulated like this "
                             "experiment)", source)


def _edges(pos: np.ndarray, voxel: float, extent: float, source) -> np.ndarray:
    """Voxel edges with centres ``pos``: uniform ``voxel``, the last voxel cut at ``extent``."""
    tol = _GRID_TOL * voxel
    lo, hi = float(pos.min()) - 0.5 * voxel, float(pos.max())
    if lo < -tol or hi > extent + tol:
        raise InputError("position", f"{pos.min() / MM:.4g} to {pos.max() / MM:.4g} mm",
                         f"voxel centres inside the scene's field of view (its gap, 0 to "
                         f"{extent / MM:.4g} mm from the inner wall)", source)
    if pos.size > 1 and np.any(np.diff(pos) <= 0):
        raise InputError("position", "not increasing", "strictly increasing voxel centres",
                         source)
    n = pos.size
    edges = np.empty(n + 1)
    edges[:n] = pos[0] - 0.5 * voxel + np.arange(n) * voxel
    edges[n] = 2.0 * pos[-1] - edges[n - 1]
    if np.any(np.abs(0.5 * (edges[1:] + edges[:-1]) - pos) > tol) or (
            edges[n] - edges[n - 1] > voxel + tol):
        raise InputError("position", "irregular spacing",
                         f"voxel centres {voxel / MM:.6g} mm apart", source)
    if edges[n] - edges[n - 1] < voxel - tol and abs(edges[n] - extent) > tol:
        raise InputError("position", "irregular last voxel",
                         f"voxel centres {voxel / MM:.6g} mm apart (only the last voxel may be "
                         "narrower, cut at the outer wall)", source)
    edges = np.clip(edges, 0.0, extent)
    if edges[n] > extent - tol:
        edges[n] = extent
    return edges
