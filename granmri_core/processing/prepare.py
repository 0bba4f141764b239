"""Preparing a measured PFG signal for fitting: p order, phase, noise and S0.

The steps every voxel goes through before its attenuation is fitted
(SPEC section 3), vectorised over voxels:

1. sort p and merge duplicated values (complex mean; the multiplicity is kept
   as a weight, since a mean of m scans has 1/m of the noise variance);
2. the phase line phi(p) = phi_0 + v p: unwrapped outward from p = 0, then every
   point re-wrapped against the line (a noise-dominated point can then not
   shift the rest by 2 pi), fitted by weighted least squares with weights
   |S|^2 / sigma^2 (the inverse variance of the phase); phi_0 is the constant
   receiver phase offset;
3. the noise sigma (per real/imaginary component, signal units), unless given:
   from the Hermitian symmetry of the acquisition where p is sampled at +p and -p
   (the signal of any mixture of spins is E[exp(i p phi)] times the receiver phase
   exp(i phi_0), so S(p) - exp(2 i phi_0) conj S(-p) is noise alone, whatever the
   velocity distribution, glued grains, grain slices or mean spin), with phi_0 fitted
   in closed form; otherwise (fewer than ``MIN_NOISE_PAIRS`` pairs) from the imaginary
   part of the phase-corrected signal, which carries signal too when the voxel's
   phase is not linear in p (a mixture) and then over-estimates the noise;
4. S0: the p = 0 scans where sampled, else the file's ``s0``, else a
   parabola c0 + c2 p^2 fitted to the phase-corrected real part of the
   ``s0_points`` lowest-|p| points (S0 = c0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = [
    "PreparedSignal",
    "merge_p",
    "wrap",
    "fit_line",
    "phase_slope_estimate",
    "pair_noise",
    "prepare_signal",
    "unwrap_against_line",
]

#: Relative spacing (of max |p|) below which two p values count as one.
P_MERGE_TOL = 1e-9
#: Relative floor of the noise estimate (of the voxel's largest |S|): numerical precision.
SIGMA_FLOOR = 1e-12
#: Pairs of +p/-p values needed for the Hermitian noise estimate (else the imaginary part).
MIN_NOISE_PAIRS = 4
#: Voxels whose largest |S| is below this fraction of the profile's largest are empty.
EMPTY_TOL = 1e-9


@dataclass
class PreparedSignal:
    """A signal after :func:`prepare_signal` (merged p, n_u unique values).

    Attributes
    ----------
    p : ndarray, shape (n_u,)
        Sorted unique p, s/m.
    mult : ndarray of int, shape (n_u,)
        Scans merged into each p.
    data : ndarray, complex, shape (n_voxel, n_u)
        Merged complex signal (signal units).
    phase_offset, velocity : ndarray, shape (n_voxel,)
        Phase line phi_0 (rad) and slope (m/s) from all points above ``min_snr``.
    sigma : ndarray, shape (n_voxel,)
        Noise standard deviation per real/imaginary component of one scan (signal units).
    s0 : ndarray, shape (n_voxel,)
        Phase-corrected S0 (signal units); may be <= 0 for noise-only voxels.
    empty : ndarray of bool, shape (n_voxel,)
    s0_method, noise_method : str
    noise_dof : int or None
        Degrees of freedom of an estimated ``sigma`` (None: given, known exactly).
    """

    p: np.ndarray
    mult: np.ndarray
    data: np.ndarray
    phase_offset: np.ndarray
    velocity: np.ndarray
    sigma: np.ndarray
    s0: np.ndarray
    empty: np.ndarray
    s0_method: str
    noise_method: str
    noise_dof: int | None = None

    def corrected(self, phase_offset=None, velocity=None) -> np.ndarray:
        """Signal with the phase line removed, S e^{-i(phi_0 + v p)}, shape (n_voxel, n_u)."""
        phi0 = self.phase_offset if phase_offset is None else phase_offset
        v = self.velocity if velocity is None else velocity
        with np.errstate(invalid="ignore"):
            return self.data * np.exp(-1j * (phi0[:, None] + v[:, None] * self.p))


def merge_p(p, signal):
    """Sort p and average the signal over duplicated p values.

    Parameters
    ----------
    p : ndarray, shape (n_p,)
    signal : ndarray, complex, shape (n_voxel, n_p)

    Returns
    -------
    p_unique : ndarray, shape (n_u,), ascending (values within 1e-9 max|p| merged;
        a group containing 0 is set to exactly 0)
    mult : ndarray of int, shape (n_u,)
    merged : ndarray, complex, shape (n_voxel, n_u)
    """
    p = np.asarray(p, dtype=np.float64)
    order = np.argsort(p, kind="stable")
    ps = p[order]
    scale = np.max(np.abs(ps))
    new = np.r_[True, np.diff(ps) > P_MERGE_TOL * scale]
    starts = np.flatnonzero(new)
    mult = np.diff(np.r_[starts, len(ps)])
    pu = np.add.reduceat(ps, starts) / mult
    has_zero = np.add.reduceat((ps == 0).astype(int), starts) > 0
    pu[has_zero | (np.abs(pu) <= P_MERGE_TOL * scale)] = 0.0
    merged = np.add.reduceat(np.asarray(signal)[:, order], starts, axis=1) / mult
    return pu, mult, merged


def wrap(phase):
    """Wrap angles into [-pi, pi)."""
    return (np.asarray(phase) + np.pi) % (2.0 * np.pi) - np.pi


def fit_line(x, y, weights):
    """Weighted straight line y = b0 + b1 x over the last axis (closed form).

    Parameters
    ----------
    x : ndarray, shape (n,)
    y, weights : ndarray, shape (n_batch, n)
        ``weights`` are inverse variances (0 excludes).

    Returns
    -------
    b0, b1, var_b0, var_b1, cov01, chi2, n : ndarray, shape (n_batch,)
        Intercept, slope, their (co)variances from the weights, the weighted
        residual sum of squares and the number of points used.
    """
    w = np.asarray(weights, dtype=np.float64)
    s = np.sum(w, axis=-1)
    sx = np.einsum("...j,j->...", w, x)
    sxx = np.einsum("...j,j->...", w, x * x)
    wy = w * y
    sy = np.sum(wy, axis=-1)
    sxy = np.einsum("...j,j->...", wy, x)
    det = s * sxx - sx * sx
    with np.errstate(divide="ignore", invalid="ignore"):
        b1 = (s * sxy - sx * sy) / det
        b0 = (sxx * sy - sx * sxy) / det
        res = y - b0[..., None] - b1[..., None] * x
        chi2 = np.sum(np.where(w > 0, w * res * res, 0.0), axis=-1)
        var_b0 = sxx / det
        var_b1 = s / det
        cov01 = -sx / det
    return b0, b1, var_b0, var_b1, cov01, chi2, np.sum(w > 0, axis=-1)


def phase_slope_estimate(p, signal, use=None):
    """Initial slope and intercept of the phase by unwrapping outward from p = 0.

    The phase increments between neighbouring p values, arg(S_{k+1} S_k^*), are
    wrapped into (-pi, pi] - the step-by-step unwrapping outward from p = 0 in
    both directions - and averaged as slopes weighted by Delta p^2 |S_k S_{k+1}|^2
    (strongly favouring the high-signal pairs), which needs |v| Delta p < pi only. The intercept is
    the argument of the de-rotated signal sum, sum S e^{-i v p}.

    Parameters
    ----------
    p : ndarray, shape (n_p,), sorted increasing, no duplicates
    signal : ndarray, complex, shape (n_batch, n_p)
    use : ndarray of bool, shape (n_batch, n_p), optional
        Points allowed in the estimate.

    Returns
    -------
    intercept : ndarray, shape (n_batch,), rad
    slope : ndarray, shape (n_batch,), rad s^-1 m (a velocity, m/s)
    """
    s = np.asarray(signal)
    dp = np.diff(p)
    prod = s[:, 1:] * np.conj(s[:, :-1])
    # |S_k S_{k+1}|^2: the linearised inverse variance |S|^2 would let the many
    # noise-only pairs at high p (uniform phase, variance pi^2/3) weigh in
    wt = np.abs(prod) ** 2 * dp**2
    if use is not None:
        wt = wt * (use[:, 1:] & use[:, :-1])
    with np.errstate(divide="ignore", invalid="ignore"):
        slope = np.sum(wt * np.angle(prod) / dp, axis=1) / np.sum(wt, axis=1)
    slope = np.where(np.isfinite(slope), slope, 0.0)
    derot = s * np.exp(-1j * slope[:, None] * p)
    if use is not None:
        derot = np.where(use, derot, 0.0)
    return np.angle(np.sum(derot, axis=1)), slope


def unwrap_against_line(p, phase, phase_offset, velocity):
    """Unwrap ``phase`` (n_voxel, n_u) against the line phi_0 + v p, in rad.

    Each point is moved by the multiple of 2 pi that brings it closest to the
    line, so one noisy point cannot offset the points beyond it.
    """
    line = phase_offset[:, None] + velocity[:, None] * p
    with np.errstate(invalid="ignore"):
        return line + wrap(phase - line)


def prepare_signal(p, signal, *, s0=None, noise_sigma=None, min_snr: float = 3.0,
                   s0_points: int = 6, n_iter: int = 4) -> PreparedSignal:
    """Merge p, fit the phase line, estimate the noise and S0 (see module notes).

    Parameters
    ----------
    p : ndarray, shape (n_p,)
        s/m, any order, duplicates allowed.
    signal : ndarray, complex, shape (n_voxel, n_p)
    s0 : ndarray, shape (n_voxel,), optional
        The file's known p = 0 signal (used only if p = 0 was not sampled).
    noise_sigma : float or ndarray (n_voxel,), optional
        Known noise per component of one scan, signal units; default: estimated.
    min_snr : float
        Points whose |S| is below ``min_snr`` noise standard deviations do not
        enter the phase line.
    s0_points : int
        Lowest-|p| points of the S0 estimate when p = 0 is missing.
    n_iter : int
        Passes of unwrap-and-refit of the phase line.
    """
    pu, mult, data = merge_p(p, signal)
    n_vox, n_u = data.shape
    sq = np.sqrt(mult)
    mag = np.abs(data)
    peak = np.max(mag, axis=1)
    empty = (peak <= EMPTY_TOL * np.max(peak)) | (peak == 0)
    if s0 is not None:
        empty |= np.asarray(s0) <= EMPTY_TOL * max(float(np.max(s0)), 0.0)
    floor = np.maximum(SIGMA_FLOOR * peak, 1e-300)

    phi0, v = phase_slope_estimate(pu, data)
    noise_dof = None
    if noise_sigma is not None:
        sigma = np.broadcast_to(np.asarray(noise_sigma, dtype=np.float64), (n_vox,)).copy()
        sigma = np.maximum(sigma, floor)
        noise_method = "given (noise_sigma)"
    else:
        sigma, noise_dof = pair_noise(pu, mult, data)
        if sigma is not None:
            sigma = np.maximum(sigma, floor)
            noise_method = (f"Hermitian symmetry of the {(noise_dof + 1) // 2} +p/-p pairs: rms of "
                            "S(p) - exp(2i phi_0) conj S(-p), phi_0 fitted "
                            f"({noise_dof} dof; exact for any mixture of spin phases)")
        else:
            noise_dof = max(n_u - 2, 1)
            noise_method = ("imaginary part after phase correction (rms, n_u - 2 dof; fewer "
                            f"than {MIN_NOISE_PAIRS} +p/-p pairs sampled; over-estimates the "
                            "noise of voxels whose phase is not linear in p)")
    given = sigma is not None
    phase = np.angle(data)
    for _ in range(n_iter):
        # first pass: every point, weighted by |S|^2 (noise-only points weigh little);
        # later passes: only points above min_snr, whose phase noise is near Gaussian
        unw = unwrap_against_line(pu, phase, phi0, v)
        if sigma is None:
            wt = mult * mag**2
        else:
            use = mag * sq >= min_snr * sigma[:, None]
            wt = np.where(use, mult * (mag / sigma[:, None]) ** 2, 0.0)
        b0, b1, *_, n = fit_line(pu, unw, wt)
        good = (n >= 2) & np.isfinite(b0) & np.isfinite(b1)
        phi0 = np.where(good, b0, phi0)
        v = np.where(good, b1, v)
        if not given:
            im = np.imag(data * np.exp(-1j * (phi0[:, None] + v[:, None] * pu))) * sq
            sigma = np.maximum(np.sqrt(np.sum(im**2, axis=1) / max(n_u - 2, 1)), floor)
    determined = np.sum(mag * sq >= min_snr * sigma[:, None], axis=1) >= 2
    phi0 = np.where(determined, phi0, np.nan)
    v = np.where(determined, v, np.nan)

    zero = np.flatnonzero(pu == 0)
    with np.errstate(invalid="ignore"):
        if len(zero):
            s0_est = np.real(data[:, zero[0]] * np.exp(-1j * phi0))
            s0_method = f"mean of the p = 0 scans ({int(mult[zero[0]])})"
        elif s0 is not None:
            s0_est = np.asarray(s0, dtype=np.float64).copy()
            s0_method = "file s0"
        else:
            s0_est = _s0_low_p(pu, mult, data, phi0, v, s0_points)
            s0_method = (f"parabola c0 + c2 p^2 fitted to the phase-corrected real part of the "
                         f"{min(s0_points, n_u)} lowest-|p| points (S0 = c0)")
    return PreparedSignal(p=pu, mult=mult, data=data, phase_offset=phi0, velocity=v,
                          sigma=sigma, s0=s0_est, empty=empty, s0_method=s0_method,
                          noise_method=noise_method, noise_dof=noise_dof)


def pair_noise(p, mult, data):
    """Noise per component from the Hermitian symmetry of +p/-p pairs.

    Parameters
    ----------
    p : ndarray, shape (n_u,)
        Sorted unique p, s/m.
    mult : ndarray of int, shape (n_u,)
        Scans merged into each p.
    data : ndarray, complex, shape (n_voxel, n_u)

    Returns
    -------
    sigma : ndarray, shape (n_voxel,), or None
        Noise standard deviation per real/imaginary component of one scan; None when
        fewer than ``MIN_NOISE_PAIRS`` pairs are sampled.
    dof : int or None
        2 n_pairs - 1 (one phase fitted per voxel).

    Notes
    -----
    For any distribution of spin phase rates phi in the voxel, S(p) = exp(i phi_0)
    E[exp(i p phi)] and S(-p) = exp(i phi_0) conj E[exp(i p phi)], so
    r(p) = S(p) - exp(2 i phi_0) conj S(-p) = 0 without noise. With independent noise of
    variance sigma^2 / m per component, each component of r has variance sigma^2 c,
    c = 1/m(p) + 1/m(-p). exp(2 i phi_0) minimising sum |r|^2 / c is the phase of
    sum S(p) S(-p) / c, and sum |r|^2 / c has expectation sigma^2 (2 n_pairs - 1).
    """
    p = np.asarray(p, dtype=np.float64)
    if p.size < 2:
        return None, None
    tol = P_MERGE_TOL * float(np.max(np.abs(p)))
    pos = np.flatnonzero(p > tol)
    j = np.clip(np.searchsorted(p, -p[pos]), 1, p.size - 1)
    j = np.where(np.abs(p[j - 1] + p[pos]) < np.abs(p[j] + p[pos]), j - 1, j)
    match = np.abs(p[j] + p[pos]) <= max(tol, 1e-300)
    a_idx, b_idx = pos[match], j[match]
    n_pairs = a_idx.size
    if n_pairs < MIN_NOISE_PAIRS:
        return None, None
    c = 1.0 / mult[a_idx] + 1.0 / mult[b_idx]
    a = data[:, a_idx]
    b = np.conj(data[:, b_idx])
    rot = np.exp(1j * np.angle(np.sum(a * np.conj(b) / c, axis=1)))
    r2 = np.abs(a - rot[:, None] * b) ** 2 / c
    dof = 2 * n_pairs - 1
    return np.sqrt(np.sum(r2, axis=1) / dof), dof


def _s0_low_p(pu, mult, data, phi0, v, n_points):
    """S0 from the lowest-|p| points: intercept of c0 + c2 p^2 on the corrected real part."""
    low = np.argsort(np.abs(pu), kind="stable")[: max(min(n_points, len(pu)), 2)]
    pl = pu[low]
    y = np.real(data[:, low] * np.exp(-1j * (phi0[:, None] + v[:, None] * pl)))
    w = np.broadcast_to(mult[low].astype(np.float64), y.shape)
    if len(np.unique(pl**2)) < 2:        # cannot resolve curvature: plain mean
        return np.sum(w * y, axis=1) / np.sum(w, axis=1)
    p2 = pl**2
    s, s1, s2 = np.sum(w, axis=1), np.einsum("ij,j->i", w, p2), np.einsum("ij,j->i", w, p2**2)
    t0, t1 = np.sum(w * y, axis=1), np.einsum("ij,j->i", w * y, p2)
    return (s2 * t0 - s1 * t1) / (s * s2 - s1 * s1)
