"""Spin-resolved (MRI-consistent) DEM averages: the second cumulant an MRI voxel measures.

An MRI voxel sees every spin of every grain slice inside it (SPEC section 8). For a rigid
uniform sphere the phase per unit p of body point r0 (offset from the centre at the end of
the encoding window, canonical frame of :mod:`granmri_core.geometry.roi`) is affine,

    phi(r0) = u + w . r0,   u = a / (gamma m1),  w = b / (gamma m1),

with a = gamma int g x_c dt and b = gamma int g R(t)^T e_x dt at unit amplitude (SPEC
section 4), m1 = int shape(t) t dt the waveform's first moment (p = gamma A m1). u is the
sequence-weighted window velocity (Eq. 15 for a bipolar pair) and w ~ e_x x omega, so
w . r0 = (omega x r0)_x. The voxel signal is S(p) = sum_g int_{ball_g ∩ voxel} exp(i p phi) dV,
so its cumulants are the volume-weighted moments of phi over the grain slices:

    first cumulant  v   = E_V[u + w.r0]
    second cumulant k2  = E_V[(u + w.r0)^2] - v^2
                        = Var_V(u) + {E_V[(w.r0)^2] - E_V[w.r0]^2} + 2 Cov_V(u, w.r0).

Each slice needs only its volume and the first and second moments of r0 over ball ∩ slab,
in closed form (eta = e_q . r0 along the profile normal e_q, between the clipped limits):

    V          = pi [R^2 eta - eta^3/3]
    int eta dV = pi [R^2 eta^2/2 - eta^4/4]
    int eta^2 dV = pi [R^2 eta^3/3 - eta^5/5]
    int x^2 dV = int z^2 dV = (pi/4) [R^4 eta - 2 R^2 eta^3/3 + eta^5/5]   (x, z normal to e_q)

(off-diagonal moments vanish by symmetry about the normal).

The three simulated cases of :func:`granmri_core.simulation.simulate.simulate` are affine
phases too, and are reproduced exactly: ``translation`` (orientation frozen:
a = a_move, b = gamma m0 e_x), ``rotation`` (centre frozen at its binning position:
a = gamma m0 x_end, b = b_end), ``both`` (a_move, b_end); m0 = int shape dt (0 for the
balanced bipolar pair, when the three parts are exactly Var(u), the rotational term and the
cross term above). The same frame weights (:meth:`Sequence.frame_weights`), rotation moments
(:mod:`granmri_core.simulation.rotation`), canonical frames, binning position (centre at
``sequence.end``, linear between frames), row selection and planar pieces as ``simulate``
are used. Treatments that match ``simulate`` exactly: ``box``; ``annulus`` (planar slabs
normal to the radius at the centre, as simulate); ``paper`` with ``faces="volume"``
(pieces weighted by the sphere's volume fraction inside the bar's x and z extent; against
``faces="exact"`` the difference is the bar-face truncation of the moments).

Glued wall grains are included: they are spins. All sums are kept per sample (mergeable by
sample index) so that the ensemble standard error is a jackknife over samples.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from ..errors import InputError
from ..formats.hdf5 import Trajectories
from ..geometry.roi import (
    ROI,
    frame_angles,
    profile_coordinate,
    rotate_about_z,
    slab_volume_fraction,
)
from ..signal.models import GAMMA_PROTON
from ..simulation.rotation import RotationPlan, _rotation_moment
from ..simulation.sequence import Sequence

__all__ = ["SPIN_SUMS", "SPIN_STATISTICS", "SPIN_WEIGHTS", "slab_moments", "covers", "window_ends",
           "spin_partial", "merge_spin", "spin_statistics"]

#: Per-sample, per-voxel sums: volume, and for each simulated case the volume integrals of
#: phi and phi^2 (phi per unit p, m/s); and the volume integral of (w_y^2 + w_z^2) / 2.
SPIN_SUMS = ("vol", "y_translation", "z_translation", "y_rotation", "z_rotation", "y_both",
             "z_both", "omega2")
#: Statistics of :func:`spin_statistics` (SI).
SPIN_STATISTICS = ("velocity_spin", "kappa2", "kappa2_translational", "kappa2_rotational",
                   "kappa2_cross", "omega2_raw")
#: Weightings of grain slices (:func:`spin_partial`).
SPIN_WEIGHTS = ("volume", "sphere")
# Profile direction e_q in the canonical frame (the sign of e_q . e_y), as in simulate.
_E_Q_Y = {"paper": -1.0, "annulus": -1.0, "box": 1.0}
# rows per block (bounds the (frames, 3, rows) angular-velocity temporaries)
_BLOCK = 65536


def slab_moments(lo, hi, radius) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Volume and moments of a ball cut by a slab, in closed form.

    Parameters
    ----------
    lo, hi : array_like
        Slab limits along the normal, measured from the ball centre, m (clipped to the ball).
    radius : array_like
        Ball radius R, m (broadcast).

    Returns
    -------
    vol, first, second, perp : ndarray
        V = int dV (m^3), int eta dV (m^4), int eta^2 dV (m^5) with eta the coordinate along
        the normal, and int x^2 dV = int z^2 dV (m^5) along either direction normal to it.

    Notes
    -----
    Slices normal to the slab are disks of radius rho^2 = R^2 - eta^2, area pi rho^2 and
    second moment pi rho^4 / 4 per axis; the antiderivatives are polynomials in eta (SPEC
    section 5 for V). Evaluated in units of R so the differences keep their digits.
    """
    r = np.asarray(radius, dtype=np.float64)
    t1 = np.clip(np.asarray(hi, dtype=np.float64) / r, -1.0, 1.0)
    t0 = np.clip(np.asarray(lo, dtype=np.float64) / r, -1.0, 1.0)
    t0 = np.minimum(t0, t1)

    def diff(f):
        return f(t1) - f(t0)

    vol = math.pi * r**3 * diff(lambda t: t - t**3 / 3.0)
    first = math.pi * r**4 * diff(lambda t: t**2 / 2.0 - t**4 / 4.0)
    second = math.pi * r**5 * diff(lambda t: t**3 / 3.0 - t**5 / 5.0)
    perp = 0.25 * math.pi * r**5 * diff(lambda t: t - 2.0 * t**3 / 3.0 + t**5 / 5.0)
    return vol, first, second, perp


def covers(time: np.ndarray, sequence: Sequence) -> bool:
    """Whether every sample's frames cover ``sequence.end``."""
    t = np.atleast_2d(np.asarray(time, dtype=np.float64))
    return bool(np.all(t[:, -1] - t[:, 0] >= sequence.end * (1.0 - 1e-9)))


def window_ends(chunk: Trajectories, sequence: Sequence
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centres at t = 0 and t = ``sequence.end`` and window-mean angular velocities (lab axes).

    The end position is linear between the frames around ``sequence.end`` (simulate's
    binning position); the mean angular velocity is over the frames with t <= end.

    Returns
    -------
    start, end, omega_mean : ndarray, shape (n_sample, n_particle, 3)
    """
    rel = chunk.time - chunk.time[:, :1]
    n_s, n_f = rel.shape
    end_t = sequence.end
    e = np.array([int(np.searchsorted(row, end_t * (1.0 - 1e-12), side="left")) for row in rel])
    e = np.clip(e, 1, n_f - 1)
    s = np.arange(n_s)
    t0, t1 = rel[s, e - 1], rel[s, e]
    frac = np.clip((end_t - t0) / (t1 - t0), 0.0, 1.0)[:, None, None]
    end = (1.0 - frac) * chunk.position[s, e - 1] + frac * chunk.position[s, e]
    mask = rel <= end_t * (1.0 + 1e-9)  # a prefix of the frames (times increase)
    counts = mask.sum(axis=1)
    if np.all(counts == counts[0]):  # the usual case: one frame grid
        omega = chunk.omega[:, : int(counts[0])].mean(axis=1)
    else:
        use = mask / counts[:, None]
        n_p = chunk.position.shape[2]
        omega = np.matmul(use[:, None, :],
                          np.ascontiguousarray(chunk.omega).reshape(n_s, n_f, -1))
        omega = omega.reshape(n_s, n_p, 3)
    return chunk.position[:, 0], end, omega


def spin_partial(chunk: Trajectories, roi: ROI, sequence: Sequence, omega_model: str = "mean",
                 sample_offset: int = 0, weights: str = "volume") -> dict[str, Any]:
    """Per-sample, per-voxel sums of the spin-resolved average of one chunk.

    Parameters
    ----------
    chunk : Trajectories
        Samples ``sample_offset ...`` of the data set (any subset of particles); every
        sample's frames must cover ``sequence.end``.
    roi : ROI
    sequence : Sequence
        The acquisition's gradient waveform (amplitudes are not used).
    omega_model : {"mean", "left"}
        Angular velocity between frames (:func:`~granmri_core.simulation.rotation.rotation_moment`).
    sample_offset : int
        Global index of the chunk's first sample (the jackknife unit).
    weights : {"volume", "sphere"}
        ``"volume"``: every spin counts, a grain slice weighs its volume (a real MRI of a
        polydisperse bed). ``"sphere"``: each sphere's slices weigh their fraction of *its*
        volume, every sphere counting once when whole (simulate's default, and the paper's
        satellites: 3500 points per sphere whatever its size).

    Returns
    -------
    dict
        ``ids`` (n_sample,) int64 global sample indices and ``sums`` (n_sample, 8, n_voxel):
        the :data:`SPIN_SUMS` in SI (m^3, m^4/s, m^5/s^2, ...).
    """
    if weights not in SPIN_WEIGHTS:
        raise InputError("spin_weights", weights, f"one of {SPIN_WEIGHTS}")
    sequence.check_frames(chunk.time)
    n_voxel = roi.n_voxel
    n_s, n_f, n_p, _ = chunk.position.shape
    sums = np.zeros((n_s, len(SPIN_SUMS), n_voxel))
    m0, m1 = sequence.moment0, sequence.moment1
    scale = 1.0 / (GAMMA_PROTON * m1)  # unit-amplitude phase -> phase per unit p
    s_q = _E_Q_Y[roi.kind]
    edges = roi.edges
    width = float(edges[1] - edges[0])
    k = int(math.ceil(2.0 * float(chunk.radius.max()) / width)) + 1
    rel = chunk.time - chunk.time[:, :1]
    done = np.zeros(n_s, dtype=bool)
    for s_first in range(n_s):  # one pass per distinct frame grid (usually one)
        if done[s_first]:
            continue
        same = ~done & np.all(np.abs(rel - rel[s_first]) <= 1e-9 * sequence.end, axis=1)
        done |= same
        samples = np.flatnonzero(same)
        t = rel[s_first]
        e = int(np.searchsorted(t, sequence.end * (1.0 - 1e-12), side="left"))
        e = min(max(e, 1), t.size - 1)
        used = t[: e + 1]
        plan = RotationPlan(used, sequence)
        frame_w = sequence.frame_weights(used)
        frac = float(np.clip((sequence.end - t[e - 1]) / (t[e] - t[e - 1]), 0.0, 1.0))
        pos = chunk.position if samples.size == n_s else chunk.position[samples]
        end = (1.0 - frac) * pos[:, e - 1] + frac * pos[:, e]
        beta = frame_angles(end, roi)
        local = rotate_about_z(end, beta)
        radius = np.broadcast_to(chunk.radius, beta.shape)
        q_c = profile_coordinate(local, roi)
        inside = (q_c + radius > edges[0]) & (q_c - radius < edges[-1])
        if roi.kind == "paper":
            inside &= np.abs(local[..., 0]) < 0.5 * roi.bar_width + radius
            inside &= np.abs(local[..., 2] - roi.z_center) < 0.5 * roi.bar_height + radius
        si, pi = np.nonzero(inside)
        # gather the rows' centres at the frames the weights use (a plain take of 3-vectors)
        moving = np.flatnonzero(frame_w)
        flat3 = np.ascontiguousarray(chunk.position).reshape(-1, 3)
        flat = (samples[si][:, None] * n_f + moving[None, :]) * n_p + pi[:, None]
        moved = np.einsum("nfc,f->nc", np.take(flat3, flat, axis=0)[:, :, :2], frame_w[moving])
        cb, sb = np.cos(beta[si, pi]), np.sin(beta[si, pi])
        a_move = GAMMA_PROTON * (cb * moved[:, 0] - sb * moved[:, 1])
        for start in range(0, si.size, _BLOCK):
            blk = slice(start, start + _BLOCK)
            s_i, p_i = si[blk], pi[blk]
            c, sn = cb[blk], sb[blk]
            # (n, F, 3): the rows' angular velocities over the frames used
            om = chunk.omega[samples[s_i][:, None], np.arange(e + 1)[None, :], p_i[:, None]]
            omega = np.empty((e + 1, 3, s_i.size))
            omega[:, 0] = (c * om[:, :, 0].T - sn * om[:, :, 1].T)
            omega[:, 1] = (sn * om[:, :, 0].T + c * om[:, :, 1].T)
            omega[:, 2] = om[:, :, 2].T
            b_end = _rotation_moment(omega, plan, omega_model)  # (3, n), lab end axes
            _add_pieces(sums, s_i, q_c[s_i, p_i], radius[s_i, p_i], local[s_i, p_i],
                        a_move[blk], b_end, m0, scale, s_q, roi, k, weights == "sphere")
    ids = np.arange(n_s, dtype=np.int64) + int(sample_offset)
    return {"ids": ids, "sums": sums}


def _add_pieces(sums: np.ndarray, sample: np.ndarray, q_c: np.ndarray, radius: np.ndarray,
                end: np.ndarray, a_move: np.ndarray, b_end: np.ndarray, m0: float, scale: float,
                s_q: float, roi: ROI, k: int, per_sphere: bool) -> None:
    """Add the slab pieces of a block of particle-samples to ``sums`` (in place)."""
    edges = roi.edges
    n_voxel = roi.n_voxel
    width = float(edges[1] - edges[0])
    first = np.floor((q_c - radius - edges[0]) / width).astype(np.int64)
    idx = np.clip(first[:, None] + np.arange(k + 1)[None, :], 0, edges.size - 1)
    eta = edges[idx] - q_c[:, None]
    r = radius[:, None]
    vol, mom1, mom2, perp = slab_moments(eta[:, :-1], eta[:, 1:], r)
    if roi.kind == "paper":  # simulate's faces="volume": weight by the fraction in the bar
        inbar = (slab_volume_fraction(end[:, 0], radius, -0.5 * roi.bar_width,
                                      0.5 * roi.bar_width)
                 * slab_volume_fraction(end[:, 2], radius, roi.z_center - 0.5 * roi.bar_height,
                                        roi.z_center + 0.5 * roi.bar_height))[:, None]
        vol, mom1, mom2, perp = vol * inbar, mom1 * inbar, mom2 * inbar, perp * inbar
    if per_sphere:
        unit = ((4.0 / 3.0) * math.pi * radius**3)[:, None]
        vol, mom1, mom2, perp = vol / unit, mom1 / unit, mom2 / unit, perp / unit
    mom1 = s_q * mom1  # int r0_y dV (r0_y = s_q eta)
    zeros = np.zeros_like(a_move)
    b_t = np.zeros_like(b_end)
    b_t[0] = GAMMA_PROTON * m0
    cases = ((a_move, b_t), (GAMMA_PROTON * m0 * end[:, 0] if m0 else zeros, b_end),
             (a_move, b_end))
    values = [vol]
    for a, b in cases:
        a_ = (a * scale)[:, None]
        bx, by, bz = (b * scale)[:, :, None]
        values.append(a_ * vol + by * mom1)
        values.append(a_ * a_ * vol + 2.0 * a_ * by * mom1 + by * by * mom2
                      + (bx * bx + bz * bz) * perp)
    bx, by, bz = (b_end * scale)[:, :, None]
    values.append(0.5 * (by * by + bz * bz) * vol)
    voxel = first[:, None] + np.arange(k)[None, :]
    ok = (voxel >= 0) & (voxel < n_voxel) & (vol > 0.0)
    flat = (sample[:, None] * n_voxel + voxel)[ok]
    size = sums.shape[0] * n_voxel
    for j, val in enumerate(values):
        sums[:, j] += np.bincount(flat, np.broadcast_to(val, ok.shape)[ok],
                                  minlength=size).reshape(sums.shape[0], n_voxel)


def merge_spin(a: dict[str, Any] | None, b: dict[str, Any] | None) -> dict[str, Any] | None:
    """Combine two per-sample sums: samples present in both are added (particle chunks)."""
    if a is None or b is None:
        return None
    if a["sums"].shape[1:] != b["sums"].shape[1:]:
        raise InputError("partial", f"spin sums of shape {b['sums'].shape[1:]}",
                         f"partials of one plan: {a['sums'].shape[1:]}")
    ids = np.union1d(a["ids"], b["ids"])
    out = np.zeros((ids.size,) + a["sums"].shape[1:])
    np.add.at(out, np.searchsorted(ids, a["ids"]), a["sums"])
    np.add.at(out, np.searchsorted(ids, b["ids"]), b["sums"])
    return {"ids": ids, "sums": out}


def _statistics(total: np.ndarray) -> np.ndarray:
    """The :data:`SPIN_STATISTICS` of summed ``total`` (..., 8, n_voxel): (..., 6, n_voxel)."""
    vol = total[..., 0, :]
    has = vol > 0.0
    safe = np.where(has, vol, 1.0)

    def cumulants(j):
        mean = total[..., j, :] / safe
        return mean, total[..., j + 1, :] / safe - mean * mean

    _, k_t = cumulants(1)
    _, k_r = cumulants(3)
    v_b, k_b = cumulants(5)
    out = np.stack([v_b, k_b, k_t, k_r, k_b - k_t - k_r, total[..., 7, :] / safe], axis=-2)
    return np.where(has[..., None, :], out, np.nan)


def spin_statistics(spin: dict[str, Any]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Spin-resolved statistics per voxel and their jackknife standard errors over samples.

    Parameters
    ----------
    spin : dict
        Merged sums of :func:`spin_partial` (``ids``, ``sums`` (n_sample, 8, n_voxel)).

    Returns
    -------
    values, errors : dict of str to ndarray, shape (n_voxel,)
        Keys :data:`SPIN_STATISTICS`: first cumulant of case ``both`` (m/s); its second
        cumulant and the translational, rotational and cross parts (m^2/s^2); the
        volume-weighted raw second moment of the sequence-weighted spin
        (<w_y^2> + <w_z^2>) / 2 (rad^2/s^2, mean spin included).

    Notes
    -----
    Leave-one-sample-out jackknife, var = (n - 1)/n sum_i (theta_(-i) - mean theta_(-i))^2 over
    the n samples: the samples (encoding windows, 0.1 s apart in the paper's scenes, several
    shear times) are the independent units of the ensemble, while grains within one
    sample share collective fluctuations a per-grain count would ignore. NaN with fewer
    than 2 samples, or where a replicate leaves the voxel empty.
    """
    sums = spin["sums"]
    total = sums.sum(axis=0)
    theta = _statistics(total)
    n = sums.shape[0]
    if n >= 2:
        reps = _statistics(total[None] - sums)
        err = np.sqrt((n - 1) / n * np.sum((reps - reps.mean(axis=0)) ** 2, axis=0))
    else:
        err = np.full_like(theta, np.nan)
    return ({k: theta[i] for i, k in enumerate(SPIN_STATISTICS)},
            {k: err[i] for i, k in enumerate(SPIN_STATISTICS)})
