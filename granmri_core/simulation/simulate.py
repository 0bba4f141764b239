"""Simulated MRI acquisition from particle trajectories (the paper's Section 3.3).

Turns DEM trajectories (:class:`~granmri_core.formats.hdf5.Trajectories`) into the
1D-resolved PFG signal S(q, p) an experiment would record, by two methods:

``method="exact"`` (default)
    For a rigid uniform sphere the x-coordinate of body point r0 is
    x_c(t) + (R(t)^T e_x).r0, so its phase is a + b.r0 with
    a = gamma int g x_c dt and b = gamma int g R(t)^T e_x dt, linear in r0 for
    any rotation history (SPEC section 4). The sphere's signal is
    exp(i a) F(|b| R); the part of a sphere inside a voxel is the ball-slab
    integral of :mod:`~granmri_core.simulation.sphere` (and, at the paper bar's x/z
    faces, the segment and corner integrals of :mod:`~granmri_core.simulation.bar_faces`).
    a and b are computed once per particle and sample at unit amplitude
    (:mod:`~granmri_core.simulation.rotation`) and scaled to every gradient amplitude.
``method="satellites"``
    The paper's reference: N points uniform in each sphere, rotated frame by
    frame with its Eq. 18, phases summed to first order (gamma g(t_k) x(t_k) dt),
    binned by each point's position at the frame nearest the end. A Monte-Carlo
    estimate (error ~ N^-1/2) plus the paper's first-order time discretisation.

Cases (the paper's 1-3): ``translation`` (centres move, orientation frozen),
``rotation`` (centres frozen at their binning position, spheres rotate), ``both``;
``case="all"`` returns a dict of the three. Every particle-sample is rotated
about the cell axis into the canonical encoding frame of :mod:`~granmri_core.geometry.roi`
(encoding along x) by the angle of its end position, and binned by its end
position (time ``sequence.end``). The signal at -A is the conjugate of the
signal at +A, so only |A| is simulated.

Signals are sums over particle-samples, so the work is a map-reduce:
:func:`plan_simulation` validates the settings (one :class:`SimulationOptions` record,
:mod:`~granmri_core.simulation.settings`) and fixes what every chunk shares (ROI,
amplitudes, satellite key), :func:`simulate_partial` turns one chunk of samples and
particles into mergeable sums, :func:`merge` adds two, and :func:`finalise` makes the
signal files (noise added once, after the reduction). :func:`simulate` is the in-memory
path (one chunk); :mod:`granmri_core.scale` runs files chunk-wise, serially or on Dask.

Modelling choices of the exact method (recorded in the output attrs)
---------------------------------------------------------------------
- Centres are linear between frames; the phase integral is exact for that
  (a particle at constant velocity gets exactly p v).
- omega is piecewise constant between frames: the mean of the two frames
  (``omega_model="mean"``, second order) or the earlier frame (``"left"``, the
  paper's Eq. 18 convention). Orientation increments are exact rotations
  (Rodrigues) and the b integral is exact for that model, for any angle.
- ``time_model="paper"`` instead integrates the satellites' own discretisation
  exactly (their N -> infinity limit), to separate Monte Carlo from time-step error.
- ROI ``box`` and ``paper`` have planar voxels: exact. The ``paper`` bar's x/z
  faces are exact too (``faces="exact"``: ball ∩ slab ∩ bar by inclusion-exclusion
  of circular segments and corners; worst error ~3e-5 of a sphere, median 3e-7),
  or weighted by the volume fraction inside (``faces="volume"``: several times
  faster on those spheres, unbiased for scenes homogeneous across the faces but
  ~2 % per voxel for a single sample; see ``benchmarks/simulate.py``).
- ``annulus`` voxels are cylindrical shells, treated as planes normal to the
  radius at the sphere centre (boundary error <= R^2 / (2 r), 2.8 um for
  R = 0.3 mm at the inner wall).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import sparse
from tqdm.auto import tqdm

from .._validate import number
from .._validate import rng as check_rng
from ..errors import InputError
from ..formats.hdf5 import CASES, Geometry, PFGSignal, Trajectories
from ..geometry.roi import (
    DEFAULT_VOXEL_SIZE,
    ROI,
    frame_angles,
    particle_z_range,
    profile_coordinate,
    rotate_about_z,
    slab_volume_fraction,
    voxel_overlaps,
)
from ..signal.models import GAMMA_PROTON
from .bar_faces import _requests, face_correction, face_volume_correction
from .rotation import OMEGA_MODELS, RotationPlan, _rotation_moment, _satellite_rotation
from .satellites import satellite_chunk, uniform_ball
from .sequence import Sequence
from .settings import (
    DEFAULT_SATELLITES,
    FACE_MODELS,
    METHODS,
    TIME_MODELS,
    WEIGHT_MODELS,
    SimulationOptions,
)
from .sphere import DEFAULT_QUAD_TOL, _slab_pieces, ball_factor, nodes_for, phasors

__all__ = [
    "CASES",
    "METHODS",
    "TIME_MODELS",
    "FACE_MODELS",
    "WEIGHT_MODELS",
    "OMEGA_MODELS",
    "DEFAULT_SATELLITES",
    "simulate",
    "SimulationOptions",
    "SimulationPlan",
    "SimulationPartial",
    "plan_simulation",
    "simulate_partial",
    "merge",
    "finalise",
]

# Particle-samples per chunk of the exact method, and complex values per chunk
# of the satellite method: bounds memory to a few tens of MB.
_EXACT_CHUNK = 2048
_SATELLITE_CHUNK_VALUES = 2_000_000
# Target error of the bar-face terms per sphere (they are 2-D integrals; 1e-8 of a
# sphere is far below any Monte-Carlo or noise level and keeps them affordable).
_FACE_TOL = 1e-8
# Profile direction e_q in the canonical frame at the sphere centre.
_E_Q = {"paper": np.array([0.0, -1.0, 0.0]), "annulus": np.array([0.0, -1.0, 0.0]),
        "box": np.array([0.0, 1.0, 0.0])}


# --------------------------------------------------------------------------- public API
def simulate(trajectories: Trajectories, sequence: Sequence | None = None, case: str = "both",
             method: str = "exact", n_satellites: int = DEFAULT_SATELLITES,
             voxel_size: float = DEFAULT_VOXEL_SIZE, roi: ROI | str | None = None,
             snr: float | None = None, rng=None, *, quad_nodes: int | None = None,
             quad_tol: float = DEFAULT_QUAD_TOL, omega_model: str = "mean",
             time_model: str = "continuous", faces: str = "exact", weights: str = "sphere",
             store_samples: bool = False, progress: bool | None = None
             ) -> PFGSignal | dict[str, PFGSignal]:
    """Simulate the 1D-resolved PFG signal of a trajectory file.

    Parameters
    ----------
    trajectories : Trajectories
        Samples of frames; each sample's frames (times from its first frame)
        must cover ``sequence.end``.
    sequence : Sequence, optional
        Gradient waveform and amplitudes; default :meth:`Sequence.bipolar`
        (delta 1 ms, Delta 3.5 ms, 64 amplitudes over +-0.34 T/m).
    case : {"both", "translation", "rotation", "all"}
    method : {"exact", "satellites"}
    n_satellites : int
        Points per sphere for ``method="satellites"``.
    voxel_size : float
        Voxel size along the profile axis, m (ignored when ``roi`` is an ROI).
    roi : ROI or {"paper", "annulus", "box"}, optional
        Default from :func:`~granmri_core.geometry.roi.make_roi` (``paper`` for a Couette
        cell, ``box`` for a box).
    snr : float, optional
        Add complex Gaussian noise, standard deviation per channel (real and
        imaginary) sigma = max(s0) / snr, drawn from ``rng``.
    rng : numpy.random.Generator or int or None
        Satellite positions (one key drawn from it names a stream per particle-sample,
        so the points do not depend on chunking) and noise.
    quad_nodes : int, optional
        Even Gauss-Legendre node count of the ball-slab integrals; default
        automatic per sphere for ``quad_tol``.
    quad_tol : float
        Target absolute error per sphere of the automatic node rule.
    omega_model : {"mean", "left"}
        omega between frames (exact method; the satellites always use "left").
    time_model : {"continuous", "paper"}
        Exact method only. ``"continuous"``: the integrals above. ``"paper"``:
        the exact ball integrals of the satellites' own discretisation (Eq. 18
        rotations, first-order phase sum, binning at the frame nearest the end),
        i.e. the limit of ``method="satellites"`` as N -> infinity; for measuring
        their Monte-Carlo and time-step errors.
    faces : {"exact", "volume"}
        Exact method, ``roi="paper"``: spheres cut by the bar's x/z faces are
        integrated exactly over ball ∩ slab ∩ bar (:mod:`~granmri_core.simulation.bar_faces`),
        or (``"volume"``, several times faster on those spheres) their voxel pieces
        are weighted by the fraction of their volume inside the bar (error measured
        in ``benchmarks/simulate.py``).
    weights : {"sphere", "volume"}
        ``"sphere"``: every whole sphere contributes 1 (the paper's satellites: the same
        number of points per sphere whatever its size). ``"volume"`` (exact method): every
        spin counts, a sphere weighs (R / R_mean)^3, as in a real MRI of a polydisperse bed;
        ``s0`` is then the spin volume in units of a sphere of the mean radius.
    store_samples : bool
        Also return the signal of each sample (encoding window) separately, summed over its
        particles: ``PFGSignal.samples`` (n_sample, n_voxel, n_p) and ``s0_samples``
        (n_sample, n_voxel), with ``signal`` and ``s0`` their sums over samples, so the
        ensemble error of the simulated signal can be had by a jackknife over samples
        (leave-one-out replicates ``signal - samples[i]``). With ``snr``, ``signal`` has the
        same noise as without ``store_samples`` (same ``rng``), split over the samples into
        independent parts of sigma / sqrt(n_sample) per channel that sum to it.
    progress : bool, optional
        tqdm progress bar (default: only on a terminal).

    Returns
    -------
    PFGSignal or dict of str to PFGSignal
        ``signal`` (n_voxel, n_p) complex: sum over particle-samples of the
        volume-normalised signal (unit: one sphere); ``s0`` the sum of volume
        fractions per voxel; ``p`` from the waveform; ``position`` the voxel
        centres along q, m. Settings are recorded in ``attrs``. A dict
        ``{"translation": ..., "rotation": ..., "both": ...}`` for ``case="all"``.

    Raises
    ------
    InputError
        On a bad argument, or frames that do not cover the waveform.

    Notes
    -----
    Phase of body point r0: gamma int g(t) [x_c(t) + (R(t)^T e_x).r0] dt = a + b.r0
    (SPEC section 4). Whole sphere: exp(i a) F(|b| R), F(q) = 3 (sin q - q cos q)/q^3.
    Sphere across a voxel face (normal n = R_end^T e_q in body axes):
    exp(i a) int_{eta1}^{eta2} exp(i b_par eta) pi rho^2 2 J1(k rho)/(k rho) d eta / V.
    The signal at -A is the conjugate of that at +A, so only |A| is computed.
    The satellites follow the paper: Eq. 18 rotations, first-order phase sum,
    binning of every point by its position at the frame nearest the end.
    """
    traj = _check_trajectories(trajectories)
    gen = check_rng(rng)

    def z_range() -> tuple[float, float]:
        return particle_z_range(traj.position)

    options = SimulationOptions(
        sequence=sequence, case=case, method=method, n_satellites=n_satellites,
        voxel_size=voxel_size, roi=roi, snr=snr, quad_nodes=quad_nodes, quad_tol=quad_tol,
        omega_model=omega_model, time_model=time_model, faces=faces, weights=weights,
        store_samples=store_samples)
    plan = plan_simulation(traj.geometry, traj.radius, traj.n_sample, options, gen,
                           z_range=z_range)
    return finalise(simulate_partial(traj, plan, progress=progress), plan, gen)


# --------------------------------------------------------------------------- map-reduce seam
@dataclass
class SimulationPlan:
    """What every chunk of a simulation shares, fixed (and validated) before any chunk runs.

    Built by :func:`plan_simulation`; small and picklable, so it can be shipped to Dask
    workers (:mod:`granmri_core.scale`). Attributes are read-only by convention.
    """

    ctx: _Context
    case: str  # as requested: one of CASES or "all"
    method: str
    snr: float | None
    pad: int  # accumulator padding (candidate voxels of the largest sphere)
    max_radius: float
    inverse: np.ndarray  # amplitude -> index into the distinct magnitudes
    negative: np.ndarray  # amplitudes < 0: conjugate
    n_sample: int
    n_particle: int
    mean_radius: float
    satellite_key: np.ndarray | None  # (2,) uint64 Philox key of the satellite streams
    store_samples: bool = False  # keep the per-sample sums (PFGSignal.samples)

    @property
    def roi(self) -> ROI:
        return self.ctx.roi

    @property
    def sequence(self) -> Sequence:
        return self.ctx.seq

    @property
    def cases(self) -> tuple[str, ...]:
        return self.ctx.cases


@dataclass
class SimulationPartial:
    """Mergeable sums of a chunk of particle-samples (:func:`simulate_partial`).

    Attributes
    ----------
    signal : ndarray, complex128, shape (n_voxel, n_case, n_mag)
        Sum of the volume-normalised signals at the distinct gradient magnitudes.
    s0 : ndarray, float64, shape (n_case, n_voxel)
        Sum of volume fractions.
    n_rows : int
        Particle-samples whose end sphere meets the ROI.
    sample_ids : ndarray of int, shape (m,), optional
        Global indices of the samples of ``samples`` (``store_samples`` plans only).
    samples : ndarray, complex128, shape (m, n_voxel, n_case, n_mag), optional
        ``signal`` split by sample.
    s0_samples : ndarray, float64, shape (m, n_case, n_voxel), optional
        ``s0`` split by sample.
    """

    signal: np.ndarray
    s0: np.ndarray
    n_rows: int
    sample_ids: np.ndarray | None = None
    samples: np.ndarray | None = None
    s0_samples: np.ndarray | None = None


def plan_simulation(geometry: Geometry, radius: np.ndarray, n_sample: int,
                    options: SimulationOptions | None = None, rng=None, *,
                    z_range=None) -> SimulationPlan:
    """Validate the settings of a simulation and fix what all its chunks share.

    Parameters
    ----------
    geometry : Geometry
        Geometry of the whole data set.
    radius : ndarray, shape (n_particle,)
        Radii of all particles, m.
    n_sample : int
        Samples in the whole data set (recorded in the output).
    options : SimulationOptions, optional
        The settings (the keywords of :func:`simulate`); default ``SimulationOptions()``.
        Checked here (:meth:`SimulationOptions.checked`) unless already checked.
    rng : numpy.random.Generator or int or None
        ``method="satellites"``: one 128-bit key for the satellite streams is drawn from it.
        Pass the same Generator to :func:`finalise` for the noise (:func:`simulate` does).
    z_range : (float, float) or callable returning one
        Extent of the particle centres along z over all samples and frames, m (the default
        paper-bar centre is its middle). Evaluated only when ``roi`` is not an ROI, where it
        is required.

    Returns
    -------
    SimulationPlan

    Raises
    ------
    InputError
        On a bad argument.
    """
    if not isinstance(geometry, Geometry):
        raise InputError("geometry", type(geometry).__name__, "a granmri_core.Geometry")
    radius = np.asarray(radius, dtype=np.float64)
    if radius.ndim != 1 or radius.size == 0 or not np.all(np.isfinite(radius) & (radius > 0)):
        raise InputError("radius", f"shape {radius.shape}", "positive finite radii (m), 1-D")
    number("n_sample", n_sample, positive=True, integer=True)
    if options is None:
        options = SimulationOptions()
    elif not isinstance(options, SimulationOptions):
        raise InputError("options", type(options).__name__, "a SimulationOptions or None")
    o = options.checked()
    method = o.method
    roi_ = o.region(geometry, z_range)
    mags, inverse, negative = _amplitude_map(o.resolved_sequence.amplitudes)
    discrete = method == "satellites" or o.time_model == "paper"
    ctx = _Context(o.resolved_sequence, roi_, mags, o.cases, o.quad_nodes, o.quad_tol,
                   o.omega_model, int(o.n_satellites) if method == "satellites" else 0, discrete,
                   o.faces, o.weights, float(np.mean(radius)))
    key = None
    if method == "satellites":
        key = np.random.default_rng(rng).integers(0, np.iinfo(np.uint64).max, size=2,
                                                  dtype=np.uint64, endpoint=True)
    return SimulationPlan(ctx=ctx, case=o.case, method=method,
                          snr=None if o.snr is None else float(o.snr), pad=_pad(radius, roi_),
                          max_radius=float(radius.max()), inverse=inverse, negative=negative,
                          n_sample=int(n_sample), n_particle=int(radius.size),
                          mean_radius=float(np.mean(radius)), satellite_key=key,
                          store_samples=bool(o.store_samples))


def simulate_partial(trajectories: Trajectories, plan: SimulationPlan, *, sample_offset: int = 0,
                     particle_offset: int = 0, progress: bool | None = None
                     ) -> SimulationPartial:
    """Partial sums of one chunk of samples and particles of the data set of ``plan``.

    Parameters
    ----------
    trajectories : Trajectories
        The chunk: any subset of samples (a contiguous slice) and of particles (a slice).
    plan : SimulationPlan
    sample_offset, particle_offset : int
        Index of the chunk's first sample and particle in the whole data set: they name the
        satellite streams, so the satellite points do not depend on the chunking.
    progress : bool, optional
        tqdm progress bar (default: only on a terminal).

    Returns
    -------
    SimulationPartial
        Combine chunks with :func:`merge` (any order, any grouping), then :func:`finalise`.

    Raises
    ------
    InputError
        Trajectories not of the plan's data set, or frames that do not cover the waveform.
    """
    traj = _check_trajectories(trajectories)
    ctx, pad = plan.ctx, plan.pad
    if traj.geometry != ctx.roi.geometry:
        raise InputError("trajectories", traj.geometry, f"the plan's geometry {ctx.roi.geometry}")
    for name, offset, n, total in (("sample_offset", sample_offset, traj.n_sample, plan.n_sample),
                                   ("particle_offset", particle_offset, traj.n_particle,
                                    plan.n_particle)):
        if not (isinstance(offset, (int, np.integer)) and 0 <= offset <= total - n):
            raise InputError(name, offset, f"an integer in [0, {total - n}] (chunk of {n} "
                             f"within the plan's {total})")
    if float(traj.radius.max()) > plan.max_radius:
        raise InputError("trajectories.radius", float(traj.radius.max()),
                         f"at most the plan's largest radius {plan.max_radius:g} m")
    seq, roi_, mags = ctx.seq, ctx.roi, ctx.mags
    seq.check_frames(traj.time, source=None if sample_offset == 0 else
                     f"chunk starting at sample {sample_offset}")
    groups = _select_rows(traj, seq, roi_, ctx.discrete)
    # one accumulator for all cases (voxel, case, |A|), so each chunk adds with one product;
    # with store_samples one block of voxels per sample (rows offset by sample * stride)
    stride = roi_.n_voxel + 2 * pad
    n_block = traj.n_sample if plan.store_samples else 1
    acc = np.zeros((n_block * stride, len(ctx.cases), mags.size), dtype=np.complex128)
    s0 = {c: np.zeros(n_block * stride) for c in ctx.cases}
    n_rows = sum(g.rows.shape[0] for g in groups)
    chunk = (_EXACT_CHUNK if plan.method == "exact"
             else max(1, _SATELLITE_CHUNK_VALUES // (ctx.n_satellites * mags.size)))
    flat = (_flat3(traj.position), _flat3(traj.omega) if ctx.rotates else None)
    with tqdm(total=n_rows, desc=f"simulate ({plan.method})", unit="particle-sample",
              disable=None if progress is None else not progress, leave=False) as bar:
        for group in groups:
            for start in range(0, group.rows.shape[0], chunk):
                sel = slice(start, start + chunk)
                data = _gather(traj, flat, group, sel, ctx)
                rows = group.rows[sel]
                if plan.method == "exact":
                    shift = rows[:, 0] * stride if plan.store_samples else None
                    _exact_chunk(data, group, ctx, acc, s0, pad, shift)
                else:
                    r0 = _satellite_points(data.radius, ctx.n_satellites, plan.satellite_key,
                                           rows[:, 0] + sample_offset, rows[:, 1] + particle_offset)
                    blocks = (np.unique(rows[:, 0]) if plan.store_samples else [None])
                    for smp in blocks:  # per sample (not per particle): views of its block
                        if smp is None:
                            pick, view, s0v = slice(None), acc, s0
                        else:
                            pick = rows[:, 0] == smp
                            block = slice(smp * stride, (smp + 1) * stride)
                            view, s0v = acc[block], {c: v[block] for c, v in s0.items()}
                        satellite_chunk(data.radius[pick], data.end[:, pick], data.a_move[pick],
                                        None if data.omega is None else data.omega[..., pick],
                                        group.plan, group.m0, ctx.cases, roi_, mags,
                                        ctx.n_satellites, view, s0v, pad, None, r0=r0[pick])
                bar.update(min(chunk, group.rows.shape[0] - start))
    keep = slice(pad, pad + roi_.n_voxel)  # the padding holds pieces outside the ROI
    if not plan.store_samples:
        return SimulationPartial(signal=acc[keep].copy(),
                                 s0=np.stack([s0[c][keep] for c in ctx.cases]),
                                 n_rows=int(n_rows))
    per = acc.reshape(n_block, stride, len(ctx.cases), mags.size)[:, keep]
    per_s0 = np.stack([s0[c].reshape(n_block, stride)[:, keep] for c in ctx.cases], axis=1)
    return SimulationPartial(signal=per.sum(axis=0), s0=per_s0.sum(axis=0), n_rows=int(n_rows),
                             sample_ids=np.arange(n_block, dtype=np.int64) + int(sample_offset),
                             samples=np.ascontiguousarray(per), s0_samples=per_s0)


def merge(a: SimulationPartial, b: SimulationPartial) -> SimulationPartial:
    """Sum of two partials of the same plan (exact up to rounding; associative, commutative)."""
    if a.signal.shape != b.signal.shape or a.s0.shape != b.s0.shape:
        raise InputError("partial", f"shapes {b.signal.shape}, {b.s0.shape}",
                         f"partials of one plan: {a.signal.shape}, {a.s0.shape}")
    if (a.samples is None) != (b.samples is None):
        raise InputError("partial", "with and without per-sample sums",
                         "partials of one plan (store_samples)")
    out = SimulationPartial(signal=a.signal + b.signal, s0=a.s0 + b.s0,
                            n_rows=a.n_rows + b.n_rows)
    if a.samples is not None:  # union by sample index; particle chunks of one sample add
        ids = np.union1d(a.sample_ids, b.sample_ids)
        samples = np.zeros((ids.size,) + a.samples.shape[1:], dtype=np.complex128)
        s0s = np.zeros((ids.size,) + a.s0_samples.shape[1:])
        for part in (a, b):
            at = np.searchsorted(ids, part.sample_ids)
            np.add.at(samples, at, part.samples)
            np.add.at(s0s, at, part.s0_samples)
        out.sample_ids, out.samples, out.s0_samples = ids, samples, s0s
    return out


def finalise(partial: SimulationPartial, plan: SimulationPlan, rng=None
             ) -> PFGSignal | dict[str, PFGSignal]:
    """Signals of the merged partial sums of a whole data set; noise is added here, once.

    Parameters
    ----------
    partial : SimulationPartial
        All chunks merged.
    plan : SimulationPlan
    rng : numpy.random.Generator or int or None
        Noise (``plan.snr``); :func:`simulate` passes the Generator it gave the plan.

    Returns
    -------
    PFGSignal or dict of str to PFGSignal
        As :func:`simulate`.
    """
    gen = np.random.default_rng(rng)
    attrs = _attrs(plan, partial.n_rows)
    out = {}
    per = partial.samples
    if plan.store_samples and per is None:
        raise InputError("partial", "without per-sample sums", "the partials of a "
                         "store_samples plan")
    made = []
    for i, c in enumerate(plan.cases):  # the noise of signal: the same draws with or without
        vol = partial.s0[i]
        a = dict(attrs, case=c)
        sigma = 0.0 if plan.snr is None else float(vol.max()) / plan.snr
        full = partial.signal[:, i][:, plan.inverse]
        full[:, plan.negative] = np.conj(full[:, plan.negative])
        noise = None
        if plan.snr is not None:
            noise = sigma * (gen.standard_normal(full.shape)
                             + 1j * gen.standard_normal(full.shape))
            full = full + noise
            a.update(snr=plan.snr,
                     noise_definition="complex Gaussian, sigma per channel = max(s0) / snr")
        a["noise_sigma"] = sigma
        made.append((i, c, full, vol, a, noise, sigma))
    for i, c, full, vol, a, noise, sigma in made:
        extra = {}
        if per is not None:
            each = per[:, :, i][:, :, plan.inverse]
            each[:, :, plan.negative] = np.conj(each[:, :, plan.negative])
            n_s = each.shape[0]
            if noise is not None:
                # split the drawn total into n_s independent parts of sigma / sqrt(n_s) each:
                # noise / n_s + (sigma / sqrt(n_s)) (e_i - mean e) sums to it, and its parts
                # are iid N(0, sigma^2 / n_s) per channel
                e = gen.standard_normal(each.shape) + 1j * gen.standard_normal(each.shape)
                each = each + noise / n_s + (sigma / math.sqrt(n_s)) * (e - e.mean(axis=0))
                a["noise_definition"] += ("; split over the samples into independent parts "
                                          "of sigma / sqrt(n_sample) that sum to it")
            s0s = partial.s0_samples[:, i]
            vol = s0s.sum(axis=0)
            full = each.sum(axis=0)
            extra = {"samples": each, "s0_samples": s0s.copy()}
            a["samples"] = ("per-sample signals (sum over each sample's particles) in dataset "
                            "samples, their p = 0 volumes in s0_samples; signal and s0 are "
                            "their sums over samples")
        out[c] = PFGSignal(signal=full, p=plan.sequence.p.copy(),
                           position=plan.roi.centres.copy(), s0=vol.copy(), attrs=a, **extra)
    return out if plan.case == "all" else out[plan.cases[0]]


def _satellite_points(radius: np.ndarray, n_points: int, key: np.ndarray, samples: np.ndarray,
                      particles: np.ndarray) -> np.ndarray:
    """Satellite offsets (n, n_points, 3), m, each particle-sample from its own stream.

    The stream of particle p in sample s is Philox with the run's key and counter
    (0, 0, s, p): disjoint for every (s, p) (a stream uses the low 128 counter bits), so the
    points do not depend on how particle-samples are grouped into chunks, tasks or workers.
    The loop is per particle-sample, but each pass draws 4 n_points numbers, and creating
    a stream (~7 us) is small against the points' phasors at every gradient amplitude.
    """
    out = np.empty((radius.size, n_points, 3))
    for i in range(radius.size):
        gen = np.random.Generator(np.random.Philox(
            key=key, counter=np.array([0, 0, samples[i], particles[i]], dtype=np.uint64)))
        out[i] = uniform_ball(radius[i:i + 1], n_points, gen)[0]
    return out


# --------------------------------------------------------------------------- validation
def _check_trajectories(traj) -> Trajectories:
    if not isinstance(traj, Trajectories):
        raise InputError("trajectories", type(traj).__name__, "a granmri_core.Trajectories")
    traj.validate()
    return traj


def _amplitude_map(amplitudes: np.ndarray):
    """Distinct |amplitude| values and how to rebuild every amplitude from them.

    The signal at -A is the complex conjugate of the signal at +A (a and b flip
    sign), so only magnitudes are simulated. Magnitudes equal to 1e-12 of the
    largest are merged (linspace(-g, g, n) is symmetric only to rounding).
    """
    mag = np.abs(amplitudes)
    order = np.argsort(mag, kind="stable")
    new = np.diff(mag[order]) > 1e-12 * mag.max()
    group = np.concatenate([[0], np.cumsum(new)])
    inverse = np.empty(mag.size, dtype=np.int64)
    inverse[order] = group
    first = np.concatenate([[0], np.nonzero(new)[0] + 1])
    return mag[order][first], inverse, amplitudes < 0


# --------------------------------------------------------------------------- row selection
@dataclass
class _Context:
    seq: Sequence
    roi: ROI
    mags: np.ndarray
    cases: tuple[str, ...]
    quad_nodes: int | None
    quad_tol: float
    omega_model: str
    n_satellites: int
    discrete: bool  # the paper's time discretisation (satellites, time_model="paper")
    faces: str  # treatment of the paper bar's x/z faces (exact method)
    weights: str = "sphere"  # WEIGHT_MODELS
    radius_ref: float = 1.0  # "volume" weights: (R / radius_ref)^3

    @property
    def rotates(self) -> bool:
        return "rotation" in self.cases or "both" in self.cases


@dataclass
class _Group:
    """Samples sharing one relative frame grid, and their in-ROI rows."""

    plan: RotationPlan
    rows: np.ndarray  # (n_rows, 2): sample, particle
    beta: np.ndarray  # (n_rows,) canonical-frame angle
    end: np.ndarray  # (3, n_rows) canonical binning position of the centre
    end_index: int  # first frame at or after the end of the waveform
    weights: np.ndarray  # translation weights over the frames used (exact or left-point)
    m0: float  # the rule's integral of the unit waveform, s (0: balanced)


@dataclass
class _Chunk:
    radius: np.ndarray  # (n,)
    end: np.ndarray  # (3, n) canonical binning position
    a_move: np.ndarray  # (n,) gamma int shape x_c dt (canonical x) by the rule, per T/m
    omega: np.ndarray | None  # (n_frame_used, 3, n) canonical


def _first_voxel(q_c: np.ndarray, radius: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """First candidate voxel of each sphere, as in :func:`roi.voxel_overlaps`."""
    return np.floor((q_c - radius - edges[0]) / float(edges[1] - edges[0])).astype(np.int64)


def _pad(radius: np.ndarray, roi: ROI) -> int:
    """Candidate voxels per sphere (k of voxel_overlaps): accumulator padding."""
    return int(math.ceil(2.0 * float(radius.max()) / roi.voxel_size)) + 1


def _select_rows(traj: Trajectories, seq: Sequence, roi: ROI, discrete: bool) -> list[_Group]:
    """Group samples by frame grid; keep particle-samples whose end sphere meets the ROI.

    The binning position is the centre at ``sequence.end`` (linear between
    frames), or at the frame nearest to it for the paper's discretisation.
    """
    rel = traj.time - traj.time[:, :1]
    groups: list[_Group] = []
    assigned = np.zeros(traj.n_sample, dtype=bool)
    for s in range(traj.n_sample):
        if assigned[s]:
            continue
        same = ~assigned & np.all(np.abs(rel - rel[s]) <= 1e-9 * seq.end, axis=1)
        assigned |= same
        t = rel[s]
        e = int(np.searchsorted(t, seq.end * (1.0 - 1e-12), side="left"))
        e = min(max(e, 1), t.size - 1)
        used = t[: e + 1]
        plan = RotationPlan(used, seq)
        samples = np.nonzero(same)[0]
        if discrete:
            end = traj.position[samples, plan.near]
            weights = plan.left
            m0 = float(plan.left.sum())
            if abs(m0) <= 1e-12 * float(np.abs(plan.left).sum()):
                m0 = 0.0
        else:
            frac = float(np.clip((seq.end - t[e - 1]) / (t[e] - t[e - 1]), 0.0, 1.0))
            end = (1.0 - frac) * traj.position[samples, e - 1] + frac * traj.position[samples, e]
            weights = seq.frame_weights(used)
            m0 = seq.moment0
        beta = frame_angles(end, roi)  # (n_s, n_pt)
        local = rotate_about_z(end, beta)
        radius = np.broadcast_to(traj.radius, beta.shape)
        q_c = profile_coordinate(local, roi)
        inside = (q_c + radius > roi.edges[0]) & (q_c - radius < roi.edges[-1])
        if roi.kind == "paper":
            inside &= np.abs(local[..., 0]) < 0.5 * roi.bar_width + radius
            inside &= np.abs(local[..., 2] - roi.z_center) < 0.5 * roi.bar_height + radius
        si, pi = np.nonzero(inside)
        groups.append(_Group(plan=plan, rows=np.stack([samples[si], pi], axis=1),
                             beta=beta[si, pi], end=np.ascontiguousarray(local[si, pi].T),
                             end_index=e, weights=weights, m0=m0))
    return groups


def _gather(traj: Trajectories, flat3: tuple, group: _Group, sel: slice, ctx: _Context
            ) -> _Chunk:
    """Trajectory data of a chunk of rows, in the canonical frame, component-first.

    ``flat3``: positions and angular velocities as rows of 3-vectors (:func:`_flat3`).
    """
    rows = group.rows[sel]
    s, p = rows[:, 0], rows[:, 1]
    beta = group.beta[sel]
    n_s, n_f, n_p, _ = traj.position.shape
    cb, sb = np.cos(beta), np.sin(beta)
    # flat (sample, frame, particle) index: np.take of whole 3-vectors is a
    # plain gather, unlike multi-array fancy indexing of the 4-D array
    moving = np.nonzero(group.weights)[0]
    flat = (s[:, None] * n_f + moving[None, :]) * n_p + p[:, None]
    pos = np.take(flat3[0], flat, axis=0)  # (n, F_moving, 3)
    w = group.weights[moving]
    a_move = GAMMA_PROTON * (cb * (pos[:, :, 0] @ w) - sb * (pos[:, :, 1] @ w))
    omega = None
    if ctx.rotates:
        frames = np.arange(group.end_index + 1)
        flat = (s[:, None] * n_f + frames[None, :]) * n_p + p[:, None]
        om = np.take(flat3[1], flat, axis=0)
        omega = np.empty((frames.size, 3, s.size))
        omega[:, 0] = cb * om[:, :, 0].T - sb * om[:, :, 1].T
        omega[:, 1] = sb * om[:, :, 0].T + cb * om[:, :, 1].T
        omega[:, 2] = om[:, :, 2].T
    return _Chunk(radius=traj.radius[p], end=group.end[:, sel], a_move=a_move, omega=omega)


def _flat3(arr: np.ndarray) -> np.ndarray:
    """(n_sample, n_frame, n_particle, 3) as rows of 3-vectors (a view when contiguous)."""
    return np.ascontiguousarray(arr).reshape(-1, 3)


# --------------------------------------------------------------------------- exact
def _face_distances(end: np.ndarray, radius: np.ndarray, roi: ROI) -> np.ndarray | None:
    """Outward distances of the paper bar's faces +x, -x, +z, -z in units of R: (4, n)."""
    if roi.kind != "paper":
        return None
    hx, hz = 0.5 * roi.bar_width, 0.5 * roi.bar_height
    dz = end[2] - roi.z_center
    return np.stack([hx - end[0], hx + end[0], hz - dz, hz + dz]) / radius


def _bar_fraction(end: np.ndarray, radius: np.ndarray, roi: ROI) -> np.ndarray:
    """Volume fraction inside the paper bar's x and z extent (product of two slabs)."""
    fx = slab_volume_fraction(end[0], radius, -0.5 * roi.bar_width, 0.5 * roi.bar_width)
    fz = slab_volume_fraction(end[2], radius, roi.z_center - 0.5 * roi.bar_height,
                              roi.z_center + 0.5 * roi.bar_height)
    return fx * fz


def _faces(b_end: np.ndarray, radius: np.ndarray, t_edges: np.ndarray, full: np.ndarray,
           dist: np.ndarray, cut: np.ndarray, ctx: _Context, end: np.ndarray,
           requests=None) -> None:
    """Restrict the pieces ``full`` (n, k, n_mag) of rows ``cut`` to the bar, in place.

    ``requests``: the face terms of those rows (``bar_faces._requests``), computed once per chunk.
    """
    r = np.nonzero(cut)[0]
    if ctx.faces == "volume":  # approximation: weight by the volume fraction inside
        full[r] *= _bar_fraction(end[:, r], radius[r], ctx.roi)[:, None, None]
        return
    bq = (_E_Q[ctx.roi.kind] @ b_end[:, r]) * radius[r]
    sub = full[r]  # gathered once
    sub += face_correction(bq, b_end[0, r] * radius[r], b_end[2, r] * radius[r], dist[:, r],
                           t_edges[r], sub, ctx.mags, ctx.quad_nodes,
                           max(ctx.quad_tol, _FACE_TOL), requests=requests)
    full[r] = sub


def _piece_limits(q_c: np.ndarray, radius: np.ndarray, first: np.ndarray, k: int,
                  edges: np.ndarray) -> np.ndarray:
    """Voxel edges of each sphere's k candidate pieces, in units of R: (n, k + 1).

    Edges outside the grid are clipped onto it, so pieces outside have zero width.
    """
    idx = np.clip(first[:, None] + np.arange(k + 1)[None, :], 0, edges.size - 1)
    return np.clip((edges[idx] - q_c[:, None]) / radius[:, None], -1.0, 1.0)


def _ball_pieces(b_end: np.ndarray, radius: np.ndarray, t_edges: np.ndarray,
                 frac: np.ndarray, ctx: _Context, e_q: np.ndarray) -> np.ndarray:
    """Normalised signal of each sphere piece at every amplitude magnitude: (n, k, n_mag).

    ``b_end`` (3, n): b in lab axes at the end of the window (b_end . r for the
    end offset r of a body point), unit amplitude.
    """
    n, k = frac.shape
    mags = ctx.mags
    b_par = e_q @ b_end
    b_perp = np.sqrt(np.maximum(np.einsum("in,in->n", b_end, b_end) - b_par * b_par, 0.0))
    u, v = b_par * radius, b_perp * radius
    qabs = np.hypot(u, v)
    lo, hi = t_edges[:, :-1], t_edges[:, 1:]
    whole = np.any((lo <= -1.0) & (hi >= 1.0), axis=1)
    still = qabs == 0.0
    cut = ~(still | whole)
    if ctx.quad_nodes is not None:
        m = np.full(n, int(ctx.quad_nodes))
    else:
        m = nodes_for(qabs * mags.max(), ctx.quad_tol)
    if cut.all() and np.all(m == m[0]):  # the common case: no copies
        return _slab_pieces(u, v, t_edges, mags, int(m[0]))
    out = np.zeros((n, k, mags.size), dtype=np.complex128)
    if still.any():
        out[still] = frac[still][:, :, None]
    closed = whole & ~still  # one voxel holds the sphere: closed form
    if closed.any():
        rows = np.nonzero(closed)[0]
        j = np.argmax(hi[rows] - lo[rows], axis=1)
        out[rows, j] = ball_factor(qabs[rows, None] * mags[None, :])
    if cut.any():
        for n_m in np.unique(m[cut]):
            r = np.nonzero(cut & (m == n_m))[0]
            out[r] = _slab_pieces(u[r], v[r], t_edges[r], mags, int(n_m))
    return out


def _accumulate(acc: np.ndarray, first: np.ndarray, values: np.ndarray, pad: int) -> None:
    """acc[pad + first[i] + j] += values[i, j] (values complex, shape (n, k, ...)).

    A sparse one-hot matrix over the pieces times the real view of the values:
    scipy's real sparse product is several times faster than the complex one.
    """
    n, k = values.shape[:2]
    voxel = (first[:, None] + pad + np.arange(k)[None, :]).ravel()
    one_hot = sparse.csr_matrix((np.ones(n * k), (voxel, np.arange(n * k))),
                                shape=(acc.shape[0], n * k))
    real = np.ascontiguousarray(values).view(np.float64).reshape(n * k, -1)
    acc += (one_hot @ real).view(np.complex128).reshape(acc.shape)


def _exact_chunk(data: _Chunk, group: _Group, ctx: _Context, acc: np.ndarray, s0: dict,
                 pad: int, shift: np.ndarray | None = None) -> None:
    """Add the exact signals of a chunk of rows; ``shift`` (n,) offsets their accumulator rows
    (one block of voxels per sample for ``store_samples``)."""
    roi, mags = ctx.roi, ctx.mags
    radius = data.radius
    q_c = profile_coordinate(data.end.T, roi)
    first = _first_voxel(q_c, radius, roi.edges)
    _, frac = voxel_overlaps(q_c, radius, roi.edges)
    n, k = frac.shape
    m0, e_q = group.m0, _E_Q[roi.kind]
    t_edges = _piece_limits(q_c, radius, first, k, roi.edges)
    dist = _face_distances(data.end, radius, roi)
    cut = None if dist is None else np.any(dist < 1.0, axis=0)  # spheres the bar faces cut
    if cut is not None and not cut.any():
        cut = None
    vol = frac
    requests = None  # the face terms of the cut rows, shared by volumes and signals
    if cut is not None and ctx.faces == "exact":  # exact volumes inside the bar
        requests = _requests(dist[:, cut])
        vol = frac.copy()
        vol[cut] += face_volume_correction(dist[:, cut], t_edges[cut], requests=requests)
        np.maximum(vol, 0.0, out=vol)  # empty pieces: rounding below zero
    elif cut is not None:
        vol = frac * _bar_fraction(data.end, radius, roi)[:, None]
    wgt = (radius / ctx.radius_ref) ** 3 if ctx.weights == "volume" else None
    slot0 = first if shift is None else first + shift  # accumulator rows of the pieces
    _accumulate_volume(s0, ctx.cases, slot0, vol if wgt is None else vol * wgt[:, None], pad)
    values = np.empty((n, k, len(ctx.cases), mags.size), dtype=np.complex128)
    slot = {c: i for i, c in enumerate(ctx.cases)}
    ph_move = phasors(data.a_move, mags)[:, None, :]
    if "translation" in slot:
        out = values[:, :, slot["translation"]]
        if m0 == 0.0:  # balanced waveform: b = 0, the pieces carry their volume
            np.multiply(vol[:, :, None], ph_move, out=out)
        else:  # orientation frozen (R = I): b = gamma m0 e_x in body = lab axes
            b_t = np.zeros((3, n))
            b_t[0] = GAMMA_PROTON * m0
            ball_t = _ball_pieces(b_t, radius, t_edges, frac, ctx, e_q)
            if cut is not None:
                _faces(b_t, radius, t_edges, ball_t, dist, cut, ctx, data.end, requests)
            np.multiply(ball_t, ph_move, out=out)
    if ctx.rotates:
        if ctx.discrete:
            b_body, m_end = _satellite_rotation(data.omega, group.plan)
            b_end = np.einsum("ijn,jn->in", m_end, b_body)
        else:
            b_end = _rotation_moment(data.omega, group.plan, ctx.omega_model)
        ball = _ball_pieces(b_end, radius, t_edges, frac, ctx, e_q)
        if cut is not None:
            _faces(b_end, radius, t_edges, ball, dist, cut, ctx, data.end, requests)
        if "rotation" in slot:
            out = values[:, :, slot["rotation"]]
            if m0 != 0.0:  # centre frozen at its binning position
                np.multiply(ball, phasors(GAMMA_PROTON * m0 * data.end[0], mags)[:, None, :],
                            out=out)
            else:
                out[...] = ball
        if "both" in slot:
            np.multiply(ball, ph_move, out=values[:, :, slot["both"]])
    if wgt is not None:
        values *= wgt[:, None, None, None]
    _accumulate(acc, slot0, values, pad)


def _accumulate_volume(s0: dict, cases, first: np.ndarray, frac: np.ndarray, pad: int) -> None:
    n, k = frac.shape
    idx = (first[:, None] + pad + np.arange(k)[None, :]).ravel()
    vol = np.bincount(idx, weights=frac.ravel(), minlength=s0[cases[0]].size)
    for c in cases:
        s0[c] += vol


# --------------------------------------------------------------------------- metadata
def _attrs(plan: SimulationPlan, n_rows: int) -> dict:
    ctx, method = plan.ctx, plan.method
    seq, roi = ctx.seq, ctx.roi
    a = {"source": "simulation", "method": method,
         "particle_radius_m": plan.mean_radius,
         "gamma_rad_per_s_T": GAMMA_PROTON, "encoding_axis": "x (canonical frame)",
         "binning": ("position at the frame nearest the sequence end" if ctx.discrete
                     else "position at t = sequence end (linear between frames)"),
         "n_samples": plan.n_sample, "n_particle_samples": int(n_rows),
         "weights": ("each whole sphere counts 1" if ctx.weights == "sphere" else
                     "by spin volume, (R / particle_radius_m)^3 per sphere")}
    a.update(seq.describe())
    a.update(roi.describe())
    if method == "exact":
        a.update(quad_nodes="auto" if ctx.quad_nodes is None else int(ctx.quad_nodes),
                 quad_tol=float(ctx.quad_tol),
                 time_model="paper" if ctx.discrete else "continuous")
        if ctx.discrete:
            a.update(omega_model="left (Eq. 18)", phase_rule="first order, gamma g(t_k) x(t_k) dt")
        else:
            a.update(omega_model=ctx.omega_model,
                     centre_model="linear between frames (exact phase integral)")
        if roi.kind == "paper":
            a["bar_face_treatment"] = (
                "exact (segment and corner integrals, error < 1e-4 of a sphere)"
                if ctx.faces == "exact" else "volume-weighted (fractions inside the bar)")
        if roi.kind == "annulus":
            a["shell_treatment"] = "planar slabs normal to the radius at the sphere centre"
    else:
        a.update(n_satellites=int(ctx.n_satellites), omega_model="left (Eq. 18)",
                 phase_rule="first order, gamma g(t_k) x(t_k) dt",
                 satellite_streams=("one Philox stream per particle-sample: key from rng, "
                                    "counter (0, 0, sample, particle)"))
    a["description"] = (f"simulated PFG signal ({method} method) from "
                        f"{plan.n_sample} samples of {plan.n_particle} particles")
    return a
