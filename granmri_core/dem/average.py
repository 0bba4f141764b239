"""Direct averages of DEM trajectories per voxel, weighted by exact volume fractions.

For every particle p and encoding window (sample) i, in the canonical encoding frame of
:mod:`granmri_core.geometry.roi` (rotation about the cell axis chosen by the particle's position at
the end of the window; positions, velocities and angular velocities all rotate):

- window velocity along the encoding axis (Eq. 15): v = (x(t_end) - x(t_0)) / (t_end - t_0);
- window-mean angular velocities omega_y, omega_z about the local y and z axes: the mean of
  the instantaneous values over the window's frames (text after Eq. 21);
- the exact volume fraction phi of the sphere in each voxel at the end of the window
  (:func:`granmri_core.geometry.roi.roi_overlaps`: sphere-box for the paper bar, sphere-shell for
  annulus voxels, sphere-slab for a box).

Per voxel, with sums over all (p, i):

- mean velocity (Eq. 16)            v_bar = sum(phi v) / sum(phi)
- translational variance (Eq. 17)   <u^2> = sum(phi (v - v_bar)^2) / sum(phi)
- angular variances (Eqs. 21-22)    <omega_y^2>, <omega_z^2> about their phi-weighted means,
  <omega^2> = (<omega_y^2> + <omega_z^2>) / 2
- apparent rotational variance (Eq. 14)  (2/5) <R^2> <omega^2>, <R^2> phi-weighted
- effective count n_eff = (sum phi)^2 / sum phi^2
- standard errors: <u^2> sqrt(2 / (n_eff - 1)) (Eq. 20 with n_eff), the same for <omega^2>,
  and sqrt(<u^2> / n_eff) for v_bar
- volume fraction: sum(phi V_particle) / (V_voxel n_sample), every particle counted.

Spin-resolved (MRI-consistent) columns (SPEC section 8, :mod:`granmri_core.dem.spin`): per voxel
the first and second cumulants kappa2 an MRI measurement of the same run with the same
``sequence`` would give, from every spin of every grain slice in the voxel (glued grains
included; ball ∩ slab volumes and first and second moments of r0 in closed form; the same
sequence weights, rotation moments, frames and binning as
:func:`granmri_core.simulation.simulate.simulate`), with kappa2 split into translational,
rotational and cross parts, the raw second moment of the sequence-weighted spin, and
jackknife-over-samples standard errors. They are computed when every sample's frames cover
``sequence.end`` (else NaN, with the reason in the settings).

Windows: when the frames cover the sequence (default :meth:`Sequence.bipolar`, delta + Delta =
4.5 ms), every window runs from the sample's first frame to t = ``sequence.end`` (positions
linear between frames, as simulate's binning position); otherwise (shorter samples, default
sequence only) from the first to the last frame, as before.

Wall-glued particles (``Trajectories.fixed``) are by default excluded from the velocity and
angular-velocity statistics (means, variances, n_eff), since they carry no fluctuations; they
always count in the volume fraction (reported separately as ``volume_fraction_fixed``).

The work is chunked over samples: each chunk gives mergeable per-voxel partial sums
(:func:`_partial_sums`: weights, squared weights, and per quantity a weighted mean and sum of
squared deviations, combined exactly by :func:`_merge`), so memory is bounded and chunks
could be processed anywhere; :func:`_finalise` turns the sums into a :class:`DEMProfile`.
The public seam: :func:`plan_average` (ROI, height, settings from one :class:`AverageOptions`
record, :mod:`~granmri_core.dem.settings`), :func:`average_partial` per
chunk of samples and particles, :func:`merge`, :func:`finalise`; :func:`average` runs it in
one process, :mod:`granmri_core.scale` chunk-wise from a file, serially or on Dask.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from tqdm.auto import tqdm

from .._validate import is_number, number
from ..errors import InputError
from ..formats import tables
from ..formats.hdf5 import Geometry, Trajectories, read_trajectories, trajectory_info
from ..formats.tables import Column
from ..geometry.roi import (
    DEFAULT_VOXEL_SIZE,
    QUADRATURE_TOL,
    ROI,
    frame_angles,
    particle_z_range,
    roi_overlaps,
    rotate_about_z,
    voxel_volumes,
)
from ..simulation.sequence import Sequence
from ..units import MM, MM2_PER_S2, MM_PER_S
from .settings import AverageOptions
from .spin import (
    SPIN_STATISTICS,
    covers,
    merge_spin,
    spin_partial,
    spin_statistics,
    window_ends,
)

__all__ = ["DEMProfile", "average", "CSV_COLUMNS", "FLAGS", "AverageOptions", "AveragePlan",
           "plan_average", "average_partial", "merge", "finalise", "read_dem_profile",
           "needs_z_span"]

#: Voxel flags (joined with ";", :data:`~granmri_core.formats.tables.FLAG_SEPARATOR`).
FLAGS = {
    "ok": "statistics from more than one effective particle",
    "empty": "no particle overlaps the voxel: statistics NaN",
    "fixed_only": "only excluded wall-glued particles overlap the voxel: statistics NaN",
    "single": "n_eff <= 1: standard errors NaN",
    "zero_variance": "all velocities equal (e.g. glued particles): variance 0",
    "zero_omega_variance": "all angular velocities equal: angular variances 0",
}
_MM, _MM_S, _MM2_S2 = 1 / MM, 1 / MM_PER_S, 1 / MM2_PER_S2
#: CSV columns, in order: name, attribute, factor from SI, unit, description.
CSV_COLUMNS = (
    Column("position_mm", "position", _MM, "mm",
           "voxel centre along the profile axis (Couette: distance from the inner wall)"),
    Column("n_particles_eff", "n_eff", 1.0, "",
           "(sum phi)^2 / sum phi^2 over the particle-samples in the statistics"),
    Column("n_contributions", "n_contributions", kind="int",
           description="particle-samples with phi > 0 in the statistics"),
    Column("volume_fraction", "volume_fraction", 1.0, "",
           "sum(phi V_particle) / (V_voxel n_sample), all particles"),
    Column("volume_fraction_fixed", "volume_fraction_fixed", 1.0, "",
           "the same for wall-glued particles only"),
    Column("velocity_mm_per_s", "velocity", _MM_S, "mm/s",
           "Eq. 16 phi-weighted mean window velocity (Eq. 15), encoding axis"),
    Column("velocity_err_mm_per_s", "velocity_err", _MM_S, "mm/s", "sqrt(variance / n_eff)"),
    Column("variance_mm2_per_s2", "variance", _MM2_S2, "mm^2/s^2",
           "Eq. 17 phi-weighted translational velocity variance"),
    Column("variance_err_mm2_per_s2", "variance_err", _MM2_S2, "mm^2/s^2",
           "Eq. 20: variance sqrt(2 / (n_eff - 1))"),
    Column("omega_y_mean_rad_per_s", "omega_y_mean", 1.0, "rad/s",
           "Eq. 21 phi-weighted mean of the window-mean omega_y"),
    Column("omega_z_mean_rad_per_s", "omega_z_mean", 1.0, "rad/s",
           "Eq. 21 phi-weighted mean of the window-mean omega_z"),
    Column("omega_y_variance_rad2_per_s2", "omega_y_variance", 1.0, "rad^2/s^2",
           "Eq. 22 <omega_y^2>"),
    Column("omega_z_variance_rad2_per_s2", "omega_z_variance", 1.0, "rad^2/s^2",
           "Eq. 22 <omega_z^2>"),
    Column("omega_variance_rad2_per_s2", "omega_variance", 1.0, "rad^2/s^2",
           "(<omega_y^2> + <omega_z^2>) / 2"),
    Column("omega_variance_err_rad2_per_s2", "omega_variance_err", 1.0, "rad^2/s^2",
           "<omega^2> sqrt(2 / (n_eff - 1))"),
    Column("radius_rms_mm", "radius_rms", _MM, "mm", "sqrt(phi-weighted mean R^2)"),
    Column("rotational_variance_mm2_per_s2", "rotational_variance", _MM2_S2, "mm^2/s^2",
           "Eq. 14 (2/5) R^2 <omega^2>"),
    Column("rotational_variance_err_mm2_per_s2", "rotational_variance_err", _MM2_S2,
           "mm^2/s^2", "(2/5) R^2 x omega_variance_err"),
    Column("velocity_spin_mm_per_s", "velocity_spin", _MM_S, "mm/s",
           "spin-resolved first cumulant E_V[u + w.r0] over every spin of every grain "
           "slice in the voxel, glued grains included (what the MRI phase slope "
           "measures)", optional=True),
    Column("velocity_spin_err_mm_per_s", "velocity_spin_err", _MM_S, "mm/s",
           "jackknife over samples", optional=True),
    Column("kappa2_mm2_per_s2", "kappa2", _MM2_S2, "mm^2/s^2",
           "spin-resolved second cumulant E_V[(u + w.r0)^2] - mean^2 (SPEC section 8; "
           "equals the low-p kappa2 of simulate case both)", optional=True),
    Column("kappa2_err_mm2_per_s2", "kappa2_err", _MM2_S2, "mm^2/s^2",
           "jackknife over samples", optional=True),
    Column("kappa2_translational_mm2_per_s2", "kappa2_translational", _MM2_S2, "mm^2/s^2",
           "Var_V(u): kappa2 of simulate case translation", optional=True),
    Column("kappa2_translational_err_mm2_per_s2", "kappa2_translational_err", _MM2_S2, "mm^2/s^2",
           "jackknife over samples", optional=True),
    Column("kappa2_rotational_mm2_per_s2", "kappa2_rotational", _MM2_S2, "mm^2/s^2",
           "E_V[(w.r0)^2] - E_V[w.r0]^2: kappa2 of simulate case rotation", optional=True),
    Column("kappa2_rotational_err_mm2_per_s2", "kappa2_rotational_err", _MM2_S2, "mm^2/s^2",
           "jackknife over samples", optional=True),
    Column("kappa2_cross_mm2_per_s2", "kappa2_cross", _MM2_S2, "mm^2/s^2",
           "kappa2 - translational - rotational = 2 Cov_V(u, w.r0)", optional=True),
    Column("kappa2_cross_err_mm2_per_s2", "kappa2_cross_err", _MM2_S2, "mm^2/s^2",
           "jackknife over samples", optional=True),
    Column("omega2_raw_rad2_per_s2", "omega2_raw", 1.0, "rad^2/s^2",
           "volume-weighted raw second moment (<w_y^2> + <w_z^2>)/2 of the sequence- "
           "weighted spin w = e_x x omega (mean spin included), all grains", optional=True),
    Column("omega2_raw_err_rad2_per_s2", "omega2_raw_err", 1.0, "rad^2/s^2",
           "jackknife over samples", optional=True),
    Column("flag", "flag", kind="flag", description="voxel flags"),
)
_CSV_FLOAT_FORMAT = "%.10g"
_QUANTITIES = ("v", "wy", "wz")
_SPIN_FIELDS = tuple(n for s in SPIN_STATISTICS for n in (s, s + "_err"))
# A variance below (this x |mean|)^2 is rounding noise of equal values.
_ZERO_RTOL = 1e-12
_CHUNK_BYTES = 256 * 2**20


@dataclass
class DEMProfile:
    """Direct averages per voxel (SI units; arrays of shape (n_voxel,)).

    Attributes
    ----------
    position : ndarray
        Voxel centres along the profile axis, m (Couette: distance from the inner wall).
    edges : ndarray, shape (n_voxel + 1,)
    n_eff : ndarray
        Effective particle count (sum phi)^2 / sum phi^2 of the statistics.
    n_contributions : ndarray of int
        Particle-samples with phi > 0 in the statistics.
    volume_fraction, volume_fraction_fixed : ndarray
        Solid fraction of all particles, and of the glued ones.
    velocity, velocity_err : ndarray
        Eq. 16 mean and its standard error, m/s.
    variance, variance_err : ndarray
        Eq. 17 and Eq. 20 (with n_eff), m^2/s^2.
    omega_y_mean, omega_z_mean : ndarray
        Eq. 21, rad/s.
    omega_y_variance, omega_z_variance, omega_variance, omega_variance_err : ndarray
        Eq. 22 and the isotropic mean with its standard error, rad^2/s^2.
    radius_rms : ndarray
        sqrt of the phi-weighted R^2, m.
    rotational_variance, rotational_variance_err : ndarray
        (2/5) R^2 <omega^2> (Eq. 14) and its error, m^2/s^2.
    flag : ndarray of str
        Keys of :data:`FLAGS`, ";"-joined.
    settings : dict
        How the profile was made (recorded in the CSV's JSON sidecar).
    velocity_spin, velocity_spin_err : ndarray
        Spin-resolved first cumulant (what the MRI phase slope gives), m/s
        (:mod:`~granmri_core.dem.spin`; NaN when not computed).
    kappa2, kappa2_err : ndarray
        Spin-resolved second cumulant of case ``both``, m^2/s^2 (SPEC section 8).
    kappa2_translational, kappa2_rotational, kappa2_cross (and ``_err``) : ndarray
        Its parts, equal to the second cumulants of simulate's cases ``translation`` and
        ``rotation`` and the remainder (2 Cov(u, w.r0) for a balanced waveform), m^2/s^2.
    omega2_raw, omega2_raw_err : ndarray
        Volume-weighted raw second moment (<w_y^2> + <w_z^2>)/2 of the sequence-weighted spin
        (mean spin included), all grains, rad^2/s^2.
    """

    position: np.ndarray
    edges: np.ndarray
    n_eff: np.ndarray
    n_contributions: np.ndarray
    volume_fraction: np.ndarray
    volume_fraction_fixed: np.ndarray
    velocity: np.ndarray
    velocity_err: np.ndarray
    variance: np.ndarray
    variance_err: np.ndarray
    omega_y_mean: np.ndarray
    omega_z_mean: np.ndarray
    omega_y_variance: np.ndarray
    omega_z_variance: np.ndarray
    omega_variance: np.ndarray
    omega_variance_err: np.ndarray
    radius_rms: np.ndarray
    rotational_variance: np.ndarray
    rotational_variance_err: np.ndarray
    flag: np.ndarray
    settings: dict[str, Any] = field(default_factory=dict)
    velocity_spin: np.ndarray | None = None
    velocity_spin_err: np.ndarray | None = None
    kappa2: np.ndarray | None = None
    kappa2_err: np.ndarray | None = None
    kappa2_translational: np.ndarray | None = None
    kappa2_translational_err: np.ndarray | None = None
    kappa2_rotational: np.ndarray | None = None
    kappa2_rotational_err: np.ndarray | None = None
    kappa2_cross: np.ndarray | None = None
    kappa2_cross_err: np.ndarray | None = None
    omega2_raw: np.ndarray | None = None
    omega2_raw_err: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in _SPIN_FIELDS:  # not computed: NaN columns
            if getattr(self, name) is None:
                setattr(self, name, np.full(self.position.shape, np.nan))

    @property
    def n_voxel(self) -> int:
        return self.position.size

    def to_dataframe(self) -> pd.DataFrame:
        """The profile with the CSV's column names and units (:data:`CSV_COLUMNS`)."""
        return tables.frame(CSV_COLUMNS, self)

    def to_csv(self, path: str | os.PathLike, *, finite_only: bool = False) -> Path:
        """Write the CSV (one header row) and its settings sidecar ``path + ".json"``, atomically.

        NaN is written as ``nan``. With ``finite_only``, voxels whose velocity, variance or
        variance error is NaN (empty, glued-only and single-particle voxels) are left out, so
        that readers requiring finite rows (``granmri process --translational``) accept the file.
        """
        meta = dict(self.settings)
        keep = None
        if finite_only:
            keep = np.isfinite(self.velocity) & np.isfinite(self.variance) & np.isfinite(
                self.variance_err)
            meta["rows"] = (f"finite only: {int((~keep).sum())} of {self.n_voxel} voxels left out "
                            f"(flags {sorted(set(self.flag[~keep]))})")
        else:
            meta["rows"] = "every voxel"
        meta["columns"] = tables.describe(CSV_COLUMNS, FLAGS)
        return tables.write_table(path, CSV_COLUMNS, self, meta, keep=keep,
                                  float_format=_CSV_FLOAT_FORMAT)


def read_dem_profile(path: str | os.PathLike) -> DEMProfile:
    """Read a CSV written by :meth:`DEMProfile.to_csv` (and its sidecar) back into a profile.

    Voxel edges are rebuilt from the centres (midway between edges) and the first voxel's
    size (the sidecar's ``voxel_size_m``, else the first spacing); flags joined by ``|``
    (older files) come back ``;``-joined.

    Raises
    ------
    FileFormatError
        Unreadable file or sidecar, a missing column, a value that is not a number.
    """
    table, settings = tables.read_table(path, CSV_COLUMNS, what="DEM profile CSV")
    values = tables.to_si(table, CSV_COLUMNS)
    position = values["position"]
    size = settings.get("voxel_size_m")
    if not (is_number(size) and size > 0):
        size = float(position[1] - position[0]) if position.size > 1 else 0.0
    edges = np.empty(position.size + 1)
    edges[0] = position[0] - 0.5 * size if position.size else 0.0
    for k, centre in enumerate(position):  # centres are midway between edges
        edges[k + 1] = 2.0 * centre - edges[k]
    values["flag"] = np.asarray(values["flag"], dtype=str)
    return DEMProfile(edges=edges, settings=settings, **values)


# --------------------------------------------------------------------------- partial sums
def _partial_sums(chunk: Trajectories, roi: ROI, include_fixed: bool,
                  tol: float = QUADRATURE_TOL, *, sequence: Sequence | None = None,
                  strict: bool = False, omega_model: str = "mean", sample_offset: int = 0,
                  spin_weights: str = "volume") -> dict[str, Any]:
    """Mergeable per-voxel sums of one chunk of samples.

    Parameters
    ----------
    chunk : Trajectories
    roi : ROI
    include_fixed : bool
    tol : float
    sequence : Sequence, optional
        Encoding waveform (default :meth:`Sequence.bipolar`): windows end at ``sequence.end``.
    strict : bool
        Raise (InputError) when frames do not cover ``sequence.end``; else (default sequence)
        fall back to whole-sample windows and leave out the spin-resolved sums.
    omega_model, spin_weights
        Of the spin-resolved sums (:func:`~granmri_core.dem.spin.spin_partial`).
    sample_offset : int
        Global index of the chunk's first sample.

    Returns
    -------
    dict
        ``n_sample`` (int); arrays of shape (n_voxel,): ``w`` = sum phi, ``w2`` = sum phi^2,
        ``count``, ``wr2`` = sum phi R^2, ``vol`` / ``vol_fixed`` = sum phi V_particle (all /
        glued particles), and per quantity q in v, wy, wz: ``mean_q`` (phi-weighted mean within
        the chunk) and ``m2_q`` = sum phi (q - mean_q)^2; ``spin``: per-sample spin-resolved
        sums (:func:`~granmri_core.dem.spin.spin_partial`) or None when not computed.
    """
    n_voxel = roi.n_voxel
    seq = Sequence.bipolar() if sequence is None else sequence
    spin = None
    if strict or covers(chunk.time, seq):
        seq.check_frames(chunk.time)
        pos0, pos1, omega_mean = window_ends(chunk, seq)
        span = np.full(chunk.n_sample, seq.end)
        spin = spin_partial(chunk, roi, seq, omega_model, sample_offset, spin_weights)
    else:  # frames shorter than the default sequence: whole-sample windows, as before
        pos0, pos1 = chunk.position[:, 0], chunk.position[:, -1]
        span = chunk.time[:, -1] - chunk.time[:, 0]
        omega_mean = chunk.omega.mean(axis=1)
    beta = frame_angles(pos1, roi)
    loc1 = rotate_about_z(pos1, beta)
    loc0 = rotate_about_z(pos0, beta)
    values = {"v": (loc1[..., 0] - loc0[..., 0]) / span[:, None]}
    omega = rotate_about_z(omega_mean, beta)
    values["wy"], values["wz"] = omega[..., 1], omega[..., 2]
    n_s, n_p = beta.shape
    radius = np.broadcast_to(chunk.radius, (n_s, n_p)).ravel()
    fixed = np.zeros(n_p, bool) if chunk.fixed is None else chunk.fixed
    fixed = np.broadcast_to(fixed, (n_s, n_p)).ravel()
    index, frac = roi_overlaps(loc1.reshape(-1, 3), radius, roi, tol=tol)
    rows, cols = np.nonzero(frac > 0.0)
    phi, vox = frac[rows, cols], index[rows, cols]
    vp = (4.0 / 3.0) * math.pi * radius[rows] ** 3
    out: dict[str, Any] = {
        "n_sample": n_s, "spin": spin,
        "vol": np.bincount(vox, phi * vp, minlength=n_voxel),
        "vol_fixed": np.bincount(vox[fixed[rows]], (phi * vp)[fixed[rows]], minlength=n_voxel),
    }
    use = np.ones(rows.size, bool) if include_fixed else ~fixed[rows]
    rows, phi, vox = rows[use], phi[use], vox[use]
    w = np.bincount(vox, phi, minlength=n_voxel)
    out.update(w=w, w2=np.bincount(vox, phi * phi, minlength=n_voxel),
               count=np.bincount(vox, minlength=n_voxel).astype(np.float64),
               wr2=np.bincount(vox, phi * radius[rows] ** 2, minlength=n_voxel))
    safe = np.where(w > 0.0, w, 1.0)
    for name in _QUANTITIES:
        y = values[name].ravel()[rows]
        mean = np.bincount(vox, phi * y, minlength=n_voxel) / safe
        out[f"mean_{name}"] = mean
        out[f"m2_{name}"] = np.bincount(vox, phi * (y - mean[vox]) ** 2, minlength=n_voxel)
    return out


def _merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Combine two partial sums exactly (weighted means and squared deviations: Chan et al.)."""
    out = {key: a[key] + b[key] for key in ("n_sample", "vol", "vol_fixed", "w", "w2", "count",
                                             "wr2")}
    out["spin"] = merge_spin(a.get("spin"), b.get("spin"))
    w = out["w"]
    safe = np.where(w > 0.0, w, 1.0)
    for name in _QUANTITIES:
        ma, mb = a[f"mean_{name}"], b[f"mean_{name}"]
        delta = mb - ma
        out[f"mean_{name}"] = np.where(w > 0.0, ma + delta * (b["w"] / safe), 0.0)
        out[f"m2_{name}"] = a[f"m2_{name}"] + b[f"m2_{name}"] + delta**2 * a["w"] * b["w"] / safe
    return out


def _finalise(sums: dict[str, Any], roi: ROI, settings: dict[str, Any],
              height: float | None = None) -> DEMProfile:
    """Per-voxel statistics, standard errors and flags from merged partial sums."""
    w, w2 = sums["w"], sums["w2"]
    has = w > 0.0
    safe = np.where(has, w, 1.0)
    nan = np.full(w.shape, np.nan)
    n_eff = np.where(has, w * w / np.where(w2 > 0.0, w2, 1.0), 0.0)
    many = n_eff > 1.0 + 1e-9
    rel_err = np.where(many, np.sqrt(2.0 / np.where(many, n_eff - 1.0, 1.0)), np.nan)

    def variance(name):
        var = np.where(has, sums[f"m2_{name}"] / safe, np.nan)
        mean = np.where(has, sums[f"mean_{name}"], np.nan)
        zero = has & (var <= (_ZERO_RTOL * np.abs(mean)) ** 2)
        return np.where(zero, 0.0, var), mean, zero

    var_v, mean_v, zero_v = variance("v")
    var_y, mean_y, zero_y = variance("wy")
    var_z, mean_z, zero_z = variance("wz")
    omega_var = 0.5 * (var_y + var_z)
    r2 = np.where(has, sums["wr2"] / safe, np.nan)
    vvox = voxel_volumes(roi, height)
    n_s = sums["n_sample"]
    flags = []
    for i in range(w.size):  # one string per voxel, not per particle
        parts = []
        if not has[i]:
            parts.append("fixed_only" if sums["vol_fixed"][i] > 0.0 else "empty")
        else:
            if not many[i]:
                parts.append("single")
            if zero_v[i]:
                parts.append("zero_variance")
            if zero_y[i] and zero_z[i]:
                parts.append("zero_omega_variance")
        flags.append(tables.join_flags(parts))
    omega_err = omega_var * rel_err
    spin_cols: dict[str, np.ndarray] = {}
    if sums.get("spin") is not None:
        values, errors = spin_statistics(sums["spin"])
        for name in SPIN_STATISTICS:
            spin_cols[name], spin_cols[name + "_err"] = values[name], errors[name]
    return DEMProfile(
        position=roi.centres, edges=roi.edges.copy(), n_eff=n_eff,
        n_contributions=sums["count"].astype(np.int64),
        volume_fraction=sums["vol"] / (vvox * n_s),
        volume_fraction_fixed=sums["vol_fixed"] / (vvox * n_s),
        velocity=mean_v, velocity_err=np.where(many, np.sqrt(var_v / np.where(many, n_eff, 1.0)),
                                               nan),
        variance=var_v, variance_err=var_v * rel_err,
        omega_y_mean=mean_y, omega_z_mean=mean_z, omega_y_variance=var_y, omega_z_variance=var_z,
        omega_variance=omega_var, omega_variance_err=omega_err,
        radius_rms=np.sqrt(r2), rotational_variance=0.4 * r2 * omega_var,
        rotational_variance_err=0.4 * r2 * omega_err, flag=np.array(flags), settings=settings,
        **spin_cols)


# --------------------------------------------------------------------------- driver
def _chunk_size(n_frame: int, n_particle: int, n_arrays: int) -> int:
    per_sample = n_frame * n_particle * 3 * 8 * n_arrays
    return max(1, _CHUNK_BYTES // max(per_sample, 1))


def average(trajectories: Trajectories | str | os.PathLike, roi: str | ROI | None = None,
            voxel_size: float = DEFAULT_VOXEL_SIZE, include_fixed: bool = False, *,
            z_center: float | None = None, height: float | None = None,
            chunk_samples: int | None = None, tol: float = QUADRATURE_TOL,
            sequence: Sequence | None = None, omega_model: str = "mean",
            spin_weights: str = "volume", progress: bool | None = None) -> DEMProfile:
    """Direct averages (Eqs. 15-17, 20-22) per voxel of a region of interest.

    Parameters
    ----------
    trajectories : Trajectories or path
        In memory, or a trajectory file (then read ``chunk_samples`` samples at a time).
    roi : {"paper", "annulus", "box"} or ROI, optional
        Default: ``paper`` for a Couette cell, ``box`` for a box
        (:mod:`~granmri_core.geometry.roi`).
    voxel_size : float
        Voxel size along the profile axis, m (ignored when ``roi`` is an ROI).
    include_fixed : bool
        Include wall-glued particles in the velocity and angular-velocity statistics.
    z_center : float, optional
        Paper bar centre along z, m; default the middle of the particle centres' z range over
        all samples and frames (:func:`~granmri_core.geometry.roi.particle_z_range`, as
        :func:`~granmri_core.simulation.simulate.simulate`).
    height : float, optional
        Bed height along z for annulus voxel volumes, m; default the trajectory attribute
        ``box_height_m`` (from the dump's box), else the first sample's z range + one diameter.
    chunk_samples : int, optional
        Samples per chunk; default so that a chunk's arrays take ~256 MB.
    tol : float
        Volume-fraction quadrature tolerance (fraction of a sphere volume).
    sequence : Sequence, optional
        The acquisition's gradient waveform (as simulate's; amplitudes unused): windows run to
        ``sequence.end`` and the spin-resolved columns use its weights. Default
        :meth:`Sequence.bipolar` (delta 1 ms, Delta 3.5 ms); with the default, samples shorter
        than 4.5 ms fall back to whole-sample windows without spin-resolved columns.
    omega_model : {"mean", "left"}
        Angular velocity between frames in the rotation moments (as simulate's).
    spin_weights : {"volume", "sphere"}
        Weight of a grain slice in the spin-resolved columns: its volume (every spin counts,
        as in a real MRI; default), or its fraction of its sphere (simulate's default
        ``weights="sphere"``, the paper's satellites). Equal for monodisperse beds.

    Returns
    -------
    DEMProfile

    Raises
    ------
    InputError
        Bad arguments (ROI kind, voxel size, chunk size, sequence), geometry/ROI mismatch,
        frames that do not cover a given ``sequence``.
    FileFormatError
        Unreadable trajectory file.
    """
    if isinstance(trajectories, Trajectories):
        info = {"n_sample": trajectories.n_sample, "n_frame": trajectories.n_frame,
                "n_particle": trajectories.n_particle, "geometry": trajectories.geometry,
                "has_velocity": trajectories.velocity is not None,
                "attrs": dict(trajectories.attrs)}
        source = "in-memory Trajectories"

        def load(sl: slice) -> Trajectories:
            t = trajectories
            return Trajectories(time=t.time[sl], position=t.position[sl], omega=t.omega[sl],
                                radius=t.radius, geometry=t.geometry, fixed=t.fixed)
    elif isinstance(trajectories, (str, os.PathLike)):
        info = trajectory_info(trajectories)
        source = str(trajectories)

        def load(sl: slice) -> Trajectories:
            return read_trajectories(trajectories, samples=sl)
    else:
        raise InputError("trajectories", type(trajectories).__name__,
                         "a Trajectories or a trajectory file path")
    if chunk_samples is None:
        chunk_samples = _chunk_size(info["n_frame"], info["n_particle"],
                                    3 if info["has_velocity"] else 2)
    chunk_samples = number("chunk_samples", chunk_samples, positive=True, integer=True)
    options = AverageOptions(roi=roi, voxel_size=voxel_size, include_fixed=include_fixed,
                             z_center=z_center, height=height, tol=tol, sequence=sequence,
                             omega_model=omega_model, spin_weights=spin_weights).checked()
    n_s = info["n_sample"]
    first = load(slice(0, min(chunk_samples, n_s)))
    z_end = first.position[0, -1, :, 2]
    z_span = None
    if needs_z_span(info["geometry"], roi, z_center):
        if isinstance(trajectories, Trajectories):
            z_span = particle_z_range(trajectories.position)
        else:  # one more pass over the file, positions only matter
            spans = [particle_z_range(first.position)]
            for start in range(first.n_sample, n_s, chunk_samples):
                spans.append(particle_z_range(
                    load(slice(start, min(start + chunk_samples, n_s))).position))
            z_span = (min(a for a, _ in spans), max(b for _, b in spans))
    plan = plan_average(info["geometry"], first.radius, (float(z_end.min()), float(z_end.max())),
                        options, fixed=first.fixed, attrs=info["attrs"], source=source,
                        z_span=z_span)
    sums = None
    bar = tqdm(total=n_s, desc="average", unit="sample",
               disable=None if progress is None else not progress)
    try:
        start = 0
        chunk = first
        while start < n_s:
            part = average_partial(chunk, plan, sample_offset=start)
            sums = part if sums is None else merge(sums, part)
            start += chunk.n_sample
            bar.update(chunk.n_sample)
            if start < n_s:
                chunk = load(slice(start, min(start + chunk_samples, n_s)))
    finally:
        bar.close()
    return finalise(sums, plan)


# --------------------------------------------------------------------------- map-reduce seam
@dataclass
class AveragePlan:
    """What every chunk of an average shares, fixed before any chunk runs.

    Built by :func:`plan_average`; small and picklable (shipped to Dask workers by
    :mod:`granmri_core.scale`).

    Attributes
    ----------
    roi : ROI
    include_fixed : bool
    tol : float
        Volume-fraction quadrature tolerance.
    height : float or None
        Bed height for annulus voxel volumes, m.
    settings : dict
        What the profile records (``n_sample`` is filled in by :func:`finalise`).
    sequence : Sequence
        Encoding waveform (windows, spin-resolved sums).
    strict : bool
        The sequence was given: frames must cover it.
    omega_model, spin_weights : str
        Of the spin-resolved sums.
    """

    roi: ROI
    include_fixed: bool
    tol: float
    height: float | None
    settings: dict[str, Any]
    sequence: Sequence = field(default_factory=Sequence.bipolar)
    strict: bool = False
    omega_model: str = "mean"
    spin_weights: str = "volume"


def needs_z_span(geometry: Geometry, roi, z_center) -> bool:
    """Whether the default paper-bar centre is needed (then pass ``z_span`` to the plan)."""
    if isinstance(roi, ROI) or z_center is not None:
        return False
    kind = roi or ("paper" if geometry.kind == "couette" else "box")
    return kind == "paper"


def plan_average(geometry: Geometry, radius: np.ndarray, z_range: tuple[float, float],
                 options: AverageOptions | None = None, *, fixed: np.ndarray | None = None,
                 attrs: dict[str, Any] | None = None, source: str = "in-memory Trajectories",
                 z_span: tuple[float, float] | None = None) -> AveragePlan:
    """Validate the settings of an average and fix its ROI and bed height.

    Parameters
    ----------
    geometry : Geometry
    radius : ndarray, shape (n_particle,)
        Radii of all particles, m.
    z_range : (float, float)
        Extent along z of the particle centres in the first sample's end frame, m: its middle
        is the default paper-bar centre, its extent + one mean diameter the default height.
    options : AverageOptions, optional
        The settings (the keywords of :func:`average`); default ``AverageOptions()``. Checked
        here (:meth:`AverageOptions.checked`) unless already checked.
    fixed : ndarray of bool, shape (n_particle,), optional
        Wall-glued particles (counted in the settings).
    attrs : dict, optional
        The trajectories' attributes (``box_height_m``, ``fixed_rule``, provenance).
    source : str
        Recorded in the settings (the file name).
    z_span : (float, float), optional
        Extent along z of the particle centres over all samples and frames
        (:func:`~granmri_core.geometry.roi.particle_z_range`): its middle is the default
        paper-bar centre, the same as simulate's. Without it, ``z_range`` is used.

    Returns
    -------
    AveragePlan

    Raises
    ------
    InputError
        Bad arguments (ROI kind, voxel size, tolerance), geometry/ROI mismatch.
    """
    if options is None:
        options = AverageOptions()
    elif not isinstance(options, AverageOptions):
        raise InputError("options", type(options).__name__, "an AverageOptions or None")
    o = options.checked()
    sequence, height, include_fixed = o.sequence, o.height, o.include_fixed
    tol, omega_model, spin_weights = o.tol, o.omega_model, o.spin_weights
    seq = o.resolved_sequence
    attrs = {} if attrs is None else attrs
    radius = np.asarray(radius, dtype=np.float64)
    region = o.region(geometry, z_range if z_span is None else z_span)
    if isinstance(o.roi, ROI):
        z_source = "ROI"
    elif o.z_center is None:
        z_source = ("middle of the particle centres' z range over all samples and frames "
                    "(roi.particle_z_range, as simulate)" if z_span is not None else
                    "middle of the first sample's particle z range")
    else:
        z_source = "argument"
    height_source = "not used"
    if region.kind == "annulus":
        if height is not None:
            height_source = "argument"
        elif "box_height_m" in attrs:
            height = float(attrs["box_height_m"])
            height_source = "trajectory attribute box_height_m (dump box)"
        else:
            height = float((z_range[1] - z_range[0]) + 2.0 * np.mean(radius))
            height_source = "first sample's z range of particle centres + one mean diameter"
    settings = {
        "created_by": "granmri average", "source": source, **region.describe(),
        "z_center_source": z_source, "height_m": height, "height_source": height_source,
        "n_sample": None, "n_particle": int(radius.size),
        "n_fixed": int(fixed.sum()) if fixed is not None else 0,
        "include_fixed": bool(include_fixed),
        "fixed_particles": ("included in all statistics" if include_fixed else
                            "excluded from the velocity and angular-velocity statistics (means, "
                            "variances, n_eff, errors): they have no fluctuations; included in "
                            "volume_fraction (and volume_fraction_fixed)"),
        "fixed_rule": attrs.get("fixed_rule_text", attrs.get("fixed_rule", "not recorded")),
        "velocity": "Eq. 15 window velocity (x(t_end) - x(t0)) / (t_end - t0), canonical frame",
        "angular_velocity": "mean of the instantaneous values over the window (Eq. 21 text)",
        "weights": ("exact volume fraction of each sphere in each voxel at the end of the "
                    "window (roi.roi_overlaps)"),
        "quadrature_tol": tol, "equations": "Eqs. 14-17, 20-22 of Clarke et al. (2019)",
        "trajectory_attrs": {k: v for k, v in attrs.items() if isinstance(v, (str, int, float))},
        "sequence": {"source": "argument" if sequence is not None else
                     "default Sequence.bipolar() (as simulate)", **seq.describe(),
                     "window_end_s": seq.end, "moment0_s": seq.moment0, "moment1_s2": seq.moment1},
        "windows": (f"first frame to t = sequence end = {seq.end:g} s (positions linear between "
                    "frames); samples shorter than that (default sequence only): first to last "
                    "frame"),
        "spin_resolved": {
            "definition": ("per voxel, phase per unit p of body point r0 phi = u + w.r0 "
                           "(u = a/(gamma m1), w = b/(gamma m1), a and b the unit-amplitude "
                           "moments of simulate); velocity_spin = E_V[phi], kappa2 = Var_V(phi) "
                           "over every spin of every grain slice in the voxel (SPEC section 8)"),
            "grains": "all, wall-glued included (they are spins)",
            "weights": ("grain-slice volume (every spin counts)" if spin_weights == "volume"
                        else "fraction of each sphere's volume (simulate weights='sphere')"),
            "slices": ("ball ∩ slab between the voxel's profile limits, planar normal to the "
                       "profile direction at the centre, closed-form volume and moments of r0"
                       + ("; paper bar x/z faces: weighted by the sphere's volume fraction "
                          "inside the bar (simulate faces='volume')" if region.kind == "paper"
                          else "")),
            "frames_binning": "as simulate: canonical frame and binning at t = sequence end",
            "omega_model": omega_model,
            "parts": ("translational = Var_V(u) (case translation), rotational = "
                      "Var_V(w.r0) (case rotation), cross = kappa2 - both"),
            "errors": "jackknife over samples (leave one sample out)",
        },
    }
    return AveragePlan(roi=region, include_fixed=bool(include_fixed), tol=tol, height=height,
                       settings=settings, sequence=seq, strict=sequence is not None,
                       omega_model=omega_model, spin_weights=spin_weights)


def average_partial(chunk: Trajectories, plan: AveragePlan, *, count_samples: bool = True,
                    sample_offset: int = 0) -> dict[str, Any]:
    """Mergeable per-voxel sums of one chunk of samples and particles.

    Parameters
    ----------
    chunk : Trajectories
        Any subset of samples and particles of the plan's data set.
    plan : AveragePlan
    count_samples : bool
        Whether the chunk's samples count in ``n_sample`` (the volume-fraction denominator):
        when one sample range is split into several particle chunks, only one of them counts.
    sample_offset : int
        Global index of the chunk's first sample (the unit of the jackknife errors).

    Returns
    -------
    dict
        Sums (see :func:`_partial_sums`); combine with :func:`merge`, then :func:`finalise`.
    """
    if chunk.geometry != plan.roi.geometry:
        raise InputError("chunk", chunk.geometry, f"the plan's geometry {plan.roi.geometry}")
    if not (isinstance(sample_offset, (int, np.integer)) and sample_offset >= 0):
        raise InputError("sample_offset", sample_offset, "a non-negative integer")
    sums = _partial_sums(chunk, plan.roi, plan.include_fixed, plan.tol, sequence=plan.sequence,
                         strict=plan.strict, omega_model=plan.omega_model,
                         sample_offset=int(sample_offset), spin_weights=plan.spin_weights)
    if not count_samples:
        sums["n_sample"] = 0
    return sums


def merge(a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    """Combine two partial sums exactly (weighted means and squared deviations: Chan et al.)."""
    return _merge(a, b)


def finalise(sums: dict[str, Any], plan: AveragePlan) -> DEMProfile:
    """The :class:`DEMProfile` of merged partial sums (statistics, errors, flags)."""
    settings = dict(plan.settings, n_sample=int(sums["n_sample"]))
    if sums.get("spin") is None:
        settings["spin_resolved"] = dict(settings["spin_resolved"], computed=(
            f"no: some samples' frames end before sequence end {plan.sequence.end:g} s"))
    return _finalise(sums, plan.roi, settings, plan.height)
