"""The paper's satellite method (its Section 3.3): the reference of the exact method.

Each sphere is N points drawn uniformly in its volume (via the caller's rng).
The points are rotated frame by frame with the paper's Eq. 18 (product of three
axis rotations, theta_i = omega_i dt, omega at the earlier frame), their phases are
the first-order sums gamma sum_k g(t_k) x(t_k) dt, and each point is binned by its
position at the frame nearest the end of the waveform. Because rotating every point
and summing its phase is linear in its initial offset r0, the accumulated Eq. 18
products (:func:`granmri_core.simulation.rotation.satellite_moment`) give the very same numbers
in O(frames) per sphere; the per-point work is the binning and one complex phasor
per gradient amplitude.

:func:`granmri_core.simulation.simulate.simulate` calls :func:`satellite_chunk` with
``method="satellites"``; ``time_model="paper"`` of the exact method is the
N -> infinity limit of these numbers.
"""

from __future__ import annotations

import numpy as np

from ..geometry.roi import ROI, profile_coordinate
from ..signal.models import GAMMA_PROTON
from .rotation import RotationPlan, _satellite_rotation
from .sphere import phasors

__all__ = ["uniform_ball", "satellite_chunk", "satellite_voxels"]


def uniform_ball(radius: np.ndarray, n_points: int, rng: np.random.Generator) -> np.ndarray:
    """Points uniform in balls of the given radii: shape (n, n_points, 3), m.

    An isotropic direction (normalised Gaussian) times R u^(1/3), u uniform.
    """
    n = radius.size
    r0 = rng.standard_normal((n, n_points, 3))
    r0 /= np.linalg.norm(r0, axis=2, keepdims=True)
    r0 *= (radius[:, None] * np.cbrt(rng.random((n, n_points))))[:, :, None]
    return r0


def satellite_voxels(points: np.ndarray, roi: ROI) -> np.ndarray:
    """Voxel index of each point (canonical frame), -1 outside the ROI."""
    q = profile_coordinate(points, roi)
    idx = np.searchsorted(roi.edges, q, side="right") - 1
    ok = (q >= roi.edges[0]) & (q < roi.edges[-1])
    if roi.kind == "paper":
        ok &= np.abs(points[..., 0]) <= 0.5 * roi.bar_width
        ok &= np.abs(points[..., 2] - roi.z_center) <= 0.5 * roi.bar_height
    return np.where(ok, np.clip(idx, 0, roi.n_voxel - 1), -1)


def satellite_chunk(radius: np.ndarray, end: np.ndarray, a_move: np.ndarray,
                    omega: np.ndarray | None, plan: RotationPlan, m0: float,
                    cases: tuple[str, ...], roi: ROI, mags: np.ndarray, n_satellites: int,
                    acc: np.ndarray, s0: dict, pad: int, rng: np.random.Generator | None,
                    r0: np.ndarray | None = None) -> None:
    """Add the satellites of a chunk of particle-samples to the accumulators.

    Parameters
    ----------
    radius : ndarray, shape (n,)
    end : ndarray, shape (3, n)
        Centres at the binning frame, canonical frame, m.
    a_move : ndarray, shape (n,)
        gamma sum_k w_k x_c(t_k) (first-order rule), rad per T/m.
    omega : ndarray, shape (n_frame, 3, n) or None
        Angular velocities, canonical frame (needed for rotation and both).
    plan : RotationPlan
    m0 : float
        The first-order sum of the unit waveform, s (0 for a balanced one).
    cases : tuple of str
    roi : ROI
    mags : ndarray, shape (n_mag,)
        Gradient amplitude magnitudes, T/m.
    n_satellites : int
    acc : ndarray, complex, shape (n_voxel + 2 pad, n_case, n_mag)
        Signal accumulator, one sphere = 1 (each point weighs 1/N).
    s0 : dict of str to ndarray, shape (n_voxel + 2 pad,)
        Volume accumulators per case.
    pad : int
        Offset of voxel 0 in the accumulators.
    rng : numpy.random.Generator or None
        Draws the points (unused when ``r0`` is given).
    r0 : ndarray, shape (n, n_satellites, 3), optional
        The points' offsets from the centres (body frame at the window start), m; e.g.
        drawn from one stream per particle-sample so that results do not depend on how
        the particle-samples are split into chunks (:func:`~granmri_core.simulate`).
    """
    if r0 is None:
        r0 = uniform_ball(radius, n_satellites, rng)
    if "rotation" in cases or "both" in cases:
        b_rot, m_end = _satellite_rotation(omega, plan)
        offset_rot = np.einsum("ijn,nsj->nsi", m_end, r0)
        phase_rot = np.einsum("in,nsi->ns", b_rot, r0)
    n_acc = acc.shape[0]
    for ci, c in enumerate(cases):
        if c == "translation":
            phase = a_move[:, None] + GAMMA_PROTON * m0 * r0[:, :, 0]
            offset = r0
        else:
            a = a_move if c == "both" else GAMMA_PROTON * m0 * end[0]
            phase = a[:, None] + phase_rot
            offset = offset_rot
        voxel = satellite_voxels(end.T[:, None, :] + offset, roi)
        keep = voxel >= 0
        vox = voxel[keep] + pad
        s0[c] += np.bincount(vox, minlength=n_acc) / n_satellites
        values = phasors(phase[keep], mags, mags_first=True)
        for j in range(mags.size):
            acc[:, ci, j] += (np.bincount(vox, weights=values[j].real, minlength=n_acc)
                             + 1j * np.bincount(vox, weights=values[j].imag,
                                                minlength=n_acc)) / n_satellites
