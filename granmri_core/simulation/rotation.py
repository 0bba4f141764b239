"""Rotation moments of rigid spheres from sampled angular velocities.

The phase of a body point r0 of a rigid sphere under a gradient g(t) e_x is
a + b.r0 with b = gamma int g(t) R(t)^T e_x dt (SPEC section 4), R(t) the
orientation (body to lab). Two rules are provided:

:func:`rotation_moment` (exact method)
    omega piecewise constant between frames (``"mean"``: the average of the two
    frames, second order; ``"left"``: the earlier frame, the paper's Eq. 18
    convention). Every increment is an exact rotation and the integral of the
    piecewise-constant gradient against it is in closed form, so b is exact for
    that model, for any rotation angle. Returned in lab axes at the end of the
    waveform, b_end = R_end b, so that the phase of the point at end offset r
    is a + b_end.r.
:func:`satellite_moment` (the paper's satellites)
    Each frame step rotates by Eq. 18, Rx(w_x dt) Ry(w_y dt) Rz(w_z dt) with the
    earlier frame's omega, and the phase is the first-order sum
    gamma sum_k g(t_k) x(t_k) dt.

Arrays are component-first, (3, n) and (n_frame, 3, n), so that every
arithmetic step is a contiguous vector operation over the n spheres.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from ..signal.models import GAMMA_PROTON
from .sequence import Sequence

__all__ = ["OMEGA_MODELS", "RotationPlan", "rotation_moment", "satellite_moment"]

OMEGA_MODELS = ("mean", "left")

# Below theta^2 = 1/16 (theta = |omega| dt < 0.25: |omega| < 2500 rad/s at 0.1 ms
# frames) the trigonometric factors are 6-term Taylor series (remainder < 1e-19
# relative); above, the closed forms are used on those spheres only.
_SERIES_LIMIT = 0.0625
# sin(t)/t, (1 - cos t)/t^2, (t - sin t)/t^3 as series in z = t^2
_S_A = (1.0, -1 / 6, 1 / 120, -1 / 5040, 1 / 362880, -1 / 39916800)
_S_B = (1 / 2, -1 / 24, 1 / 720, -1 / 40320, 1 / 3628800, -1 / 479001600)
_S_C = (1 / 6, -1 / 120, 1 / 5040, -1 / 362880, 1 / 39916800, -1 / 6227020800)


def _horner(z: np.ndarray, coeffs: tuple[float, ...]) -> np.ndarray:
    acc = z * coeffs[-1]
    for c in coeffs[-2:0:-1]:
        acc += c
        acc *= z
    acc += coeffs[0]
    return acc


def _exact_a(t):
    return np.sin(t) / t


def _exact_b(t):
    return (1.0 - np.cos(t)) / (t * t)


def _exact_c(t):
    return (t - np.sin(t)) / t**3


def _factor(z: np.ndarray, coeffs, exact) -> np.ndarray:
    """Series in z = theta^2 with the closed form where theta is large."""
    out = _horner(z, coeffs)
    big = z >= _SERIES_LIMIT
    if big.any():
        out[big] = exact(np.sqrt(z[big]))
    return out


class RotationPlan:
    """Frame intervals of one frame grid and their overlaps with the gradient.

    Parameters
    ----------
    time : ndarray, shape (n_frame,)
        Frame times of a sample, s (origin: first frame).
    sequence : Sequence
    """

    def __init__(self, time: np.ndarray, sequence: Sequence):
        t = np.asarray(time, dtype=np.float64)
        t = t - t[0]
        sequence.check_frames(t)
        self.t = t
        self.h = np.diff(t)
        k, tau0, tau1, value = sequence.segment_overlaps(t)
        self.overlaps: dict[int, list[tuple[float, float, float]]] = {}
        for kk, a, b, v in zip(k, tau0, tau1, value, strict=True):
            self.overlaps.setdefault(int(kk), []).append((float(a), float(b), float(v)))
        # intervals to follow: up to the one holding the end of the waveform
        n = int(np.searchsorted(t, sequence.end * (1.0 - 1e-12), side="left"))
        self.n_interval = max(1, min(n, t.size - 1))
        self.tau_end = min(sequence.end - t[self.n_interval - 1], self.h[self.n_interval - 1])
        self.left = sequence.left_point_weights(t)
        self.near = int(np.argmin(np.abs(t - sequence.end)))


def _check_omega(omega, n_frame: int) -> np.ndarray:
    om = np.asarray(omega, dtype=np.float64)
    if om.ndim != 3 or om.shape[1:] != (n_frame, 3):
        raise InputError("omega", f"shape {om.shape}", f"(n, {n_frame}, 3) angular velocities")
    return np.ascontiguousarray(np.moveaxis(om, 0, 2))  # (F, 3, n)


def rotation_moment(time: np.ndarray, omega: np.ndarray, sequence: Sequence,
                    omega_model: str = "mean") -> np.ndarray:
    """Exact unit-amplitude rotation moment in end-of-window lab axes.

    Parameters
    ----------
    time : ndarray, shape (n_frame,)
        Frame times of one sample, s.
    omega : ndarray, shape (n, n_frame, 3)
        Angular velocities at the frames, rad/s (gradient along x).
    sequence : Sequence
    omega_model : {"mean", "left"}

    Returns
    -------
    ndarray, shape (n, 3)
        b_end = gamma int shape(t) R_end R(t)^T e_x dt, rad m^-1 per T/m.

    Notes
    -----
    On interval k, R(t) = E(w tau) R_k (tau = t - t_k, E the Rodrigues rotation),
    so R_end R(t)^T e_x = S_k E(-w tau) e_x with S_k = E_{K-1} ... E_k, and
    E(-w tau) e_x = e_x - s1(tau) w x e_x + s2(tau) w x (w x e_x),
    s1 = sin(|w| tau)/|w|, s2 = (1 - cos(|w| tau))/|w|^2, integrated in closed form
    over each gradient segment. The sum over k is accumulated Horner-fashion,
    x <- E_k (x + V_k), which needs one vector rotation per frame interval.
    """
    if omega_model not in OMEGA_MODELS:
        raise InputError("omega_model", omega_model, f"one of {OMEGA_MODELS}")
    plan = RotationPlan(time, sequence)
    return _rotation_moment(_check_omega(omega, plan.t.size), plan, omega_model).T


def _rotation_moment(omega: np.ndarray, plan: RotationPlan, omega_model: str) -> np.ndarray:
    """b_end (3, n) for omega (n_frame, 3, n)."""
    n = omega.shape[-1]
    x0, x1, x2 = np.zeros(n), np.zeros(n), np.zeros(n)
    for k in range(plan.n_interval):
        if omega_model == "mean":
            wx, wy, wz = 0.5 * (omega[k] + omega[k + 1])
        else:
            wx, wy, wz = omega[k]
        w2 = wx * wx + wy * wy + wz * wz
        h = plan.tau_end if k == plan.n_interval - 1 else plan.h[k]
        b_h = _factor(w2 * (h * h), _S_B, _exact_b)  # (1 - cos)/theta^2 at the full step
        pieces = plan.overlaps.get(k)
        if pieces:
            c0 = 0.0
            c1 = np.zeros(n)
            c2 = np.zeros(n)
            for tau0, tau1, value in pieces:
                c0 += value * (tau1 - tau0)
                for tau, sign in ((tau1, value), (tau0, -value)):
                    if tau != 0.0:
                        z = w2 * (tau * tau)
                        c1 += (sign * tau * tau) * (b_h if tau == h else _factor(z, _S_B, _exact_b))
                        c2 += (sign * tau**3) * _factor(z, _S_C, _exact_c)
            # V = c0 e_x - c1 (w x e_x) + c2 w x (w x e_x)
            x0 += c0 + c2 * (wx * wx - w2)
            x1 += c2 * wx * wy - c1 * wz
            x2 += c2 * wx * wz + c1 * wy
        a = h * _factor(w2 * (h * h), _S_A, _exact_a)
        b = (h * h) * b_h
        # x <- x + a (w x x) + b w x (w x x)
        cx = wy * x2 - wz * x1
        cy = wz * x0 - wx * x2
        cz = wx * x1 - wy * x0
        x0 += a * cx + b * (wy * cz - wz * cy)
        x1 += a * cy + b * (wz * cx - wx * cz)
        x2 += a * cz + b * (wx * cy - wy * cx)
    return GAMMA_PROTON * np.stack([x0, x1, x2])


def satellite_moment(time: np.ndarray, omega: np.ndarray, sequence: Sequence
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The paper's discrete rotation: Eq. 18 per frame step, first-order phase sum.

    Parameters
    ----------
    time : ndarray, shape (n_frame,)
    omega : ndarray, shape (n, n_frame, 3)
    sequence : Sequence

    Returns
    -------
    b : ndarray, shape (n, 3)
        gamma sum_k shape(t_k) dt_k M_k^T e_x: a satellite at initial (body)
        offset r0 gets phase a + b.r0 per T/m.
    m_end : ndarray, shape (n, 3, 3)
        Product of the Eq. 18 matrices up to the frame nearest the end of the
        waveform (binning offset M_end r0).
    """
    plan = RotationPlan(time, sequence)
    b, m = _satellite_rotation(_check_omega(omega, plan.t.size), plan)
    return b.T, np.moveaxis(m, 2, 0)


def _eq18(theta: np.ndarray) -> np.ndarray:
    """The paper's Eq. 18 rotation Rx(th_x) Ry(th_y) Rz(th_z) for theta (3, n)."""
    cx, cy, cz = np.cos(theta)
    sx, sy, sz = np.sin(theta)
    m = np.empty((3, 3) + cx.shape)
    m[0, 0] = cy * cz
    m[0, 1] = -cy * sz
    m[0, 2] = sy
    m[1, 0] = cx * sz + sx * sy * cz
    m[1, 1] = cx * cz - sx * sy * sz
    m[1, 2] = -sx * cy
    m[2, 0] = sx * sz - cx * sy * cz
    m[2, 1] = sx * cz + cx * sy * sz
    m[2, 2] = cx * cy
    return m


def _satellite_rotation(omega: np.ndarray, plan: RotationPlan) -> tuple[np.ndarray, np.ndarray]:
    """b (3, n) = gamma sum_k w_k M_k^T e_x and M_near (3, 3, n); omega (F, 3, n).

    Rotating every satellite by the Eq. 18 matrix of each frame step and summing
    gamma g(t_k) x_k dt is linear in the satellite's initial offset r0, so the
    accumulated products M_k (offset at frame k = M_k r0) give the same numbers
    in O(frames) per sphere instead of O(frames x satellites).
    """
    n = omega.shape[-1]
    left, near = plan.left, plan.near
    m = np.zeros((3, 3, n))
    m[0, 0] = m[1, 1] = m[2, 2] = 1.0
    b = np.zeros((3, n))
    last = max(near, int(np.max(np.nonzero(left)[0], initial=0)))
    m_end = m
    for k in range(last + 1):
        if left[k] != 0:
            b += left[k] * m[0]  # (M_k^T e_x)_i = M_k[0, i]
        if k == near:
            m_end = m
        if k < last:
            m = np.einsum("ijn,jkn->ikn", _eq18(omega[k] * plan.h[k]), m)
    return GAMMA_PROTON * b, m_end
