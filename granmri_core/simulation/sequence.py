"""PFG gradient sequences for simulated acquisition: piecewise-constant waveforms.

A :class:`Sequence` is a gradient waveform g(t) = A * shape(t) along the
encoding axis x, with a piecewise-constant unit ``shape`` and a list of
amplitudes A (the "gradient steps", T/m). Times are measured from the first
frame of each encoding window ("sample").

The default is the paper's simulation (its Section 3.3 and Fig. 3): a bipolar
square wave, +A for delta = 1 ms from t = 0 and -A for delta from t = Delta =
3.5 ms, with 64 amplitudes ``np.linspace(-g_max, g_max, 64)`` (g_max = 0.34 T/m;
the grid misses A = 0).

Phases are integrals of gamma g(t) x(t) against a trajectory sampled at frames.
:meth:`Sequence.frame_weights` integrates the piecewise-constant waveform
exactly against the piecewise-*linear* interpolant of the frames (switching
times need not coincide with frames), so a particle moving at constant
velocity acquires exactly the phase p v. :meth:`Sequence.left_point_weights`
is the paper's first-order sum gamma g(t_k) x(t_k) dt, kept for the satellite
reference method.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .._validate import number
from ..errors import InputError
from ..units import GAMMA_PROTON, MS

__all__ = [
    "PAPER_DELTA",
    "PAPER_BIG_DELTA",
    "PAPER_G_MAX",
    "PAPER_STEPS",
    "Sequence",
]

#: The paper's simulated sequence (Section 3.3): delta, Delta (s), g_max (T/m), steps.
PAPER_DELTA = 1.0 * MS
PAPER_BIG_DELTA = 3.5 * MS
PAPER_G_MAX = 0.34
PAPER_STEPS = 64

# Frame times are snapped onto a switching time closer than this fraction of the
# smallest frame spacing, so 10 * 0.1 ms lands on the 1 ms switch whichever way
# the floating-point sum rounds (left-point rule only; the exact rule needs none).
_SNAP = 1e-6


@dataclass(frozen=True, eq=False)
class Sequence:
    """A piecewise-constant gradient waveform and its amplitude steps.

    Attributes
    ----------
    times : ndarray, shape (n_segment + 1,)
        Switching times, s, strictly increasing, ``times[0] >= 0``, measured
        from the first frame of each sample. The waveform is zero outside.
    shape : ndarray, shape (n_segment,)
        Relative gradient on each segment [times[j], times[j+1]) (unitless);
        the gradient is ``amplitude * shape``.
    amplitudes : ndarray, shape (n_p,)
        Gradient amplitudes A, T/m (any order, any sign; n_p >= 3).
    delta, Delta : float or None
        Lobe duration and lobe separation of a bipolar pair, s (``None`` for a
        general waveform).
    """

    times: np.ndarray
    shape: np.ndarray
    amplitudes: np.ndarray
    delta: float | None = None
    Delta: float | None = None

    def __post_init__(self) -> None:
        times = np.asarray(self.times, dtype=np.float64)
        shape = np.asarray(self.shape, dtype=np.float64)
        amps = np.asarray(self.amplitudes, dtype=np.float64)
        if times.ndim != 1 or times.size < 2:
            raise InputError("sequence.times", f"shape {times.shape}",
                             "at least two switching times (s)")
        if not np.all(np.isfinite(times)) or times[0] < 0 or np.any(np.diff(times) <= 0):
            raise InputError("sequence.times", times.tolist()[:6],
                             "finite, strictly increasing times >= 0 (s)")
        if shape.shape != (times.size - 1,) or not np.all(np.isfinite(shape)):
            raise InputError("sequence.shape", f"shape {shape.shape}",
                             f"{times.size - 1} finite relative gradients (one per segment)")
        if not np.any(shape != 0):
            raise InputError("sequence.shape", "all zero", "a waveform with a non-zero segment")
        if amps.ndim != 1 or amps.size < 3 or not np.all(np.isfinite(amps)):
            raise InputError("sequence.amplitudes", f"shape {amps.shape}",
                             "at least 3 finite gradient amplitudes (T/m)")
        if not np.any(amps != 0):
            raise InputError("sequence.amplitudes", "all zero", "a non-zero amplitude")
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "shape", shape)
        object.__setattr__(self, "amplitudes", amps)
        if self.moment1 == 0:
            raise InputError("sequence", "first moment zero", "a waveform that encodes velocity "
                             "(non-zero integral of shape(t) t dt)")

    # ------------------------------------------------------------------ construction
    @classmethod
    def bipolar(cls, delta: float = PAPER_DELTA, Delta: float = PAPER_BIG_DELTA,
                g_max: float = PAPER_G_MAX, n_steps: int = PAPER_STEPS) -> Sequence:
        """The paper's square wave: +A on [0, delta), -A on [Delta, Delta + delta).

        Parameters
        ----------
        delta : float
            Lobe duration, s (> 0).
        Delta : float
            Start of the second lobe, s (>= delta, so the lobes do not overlap).
        g_max : float
            Largest amplitude, T/m (> 0).
        n_steps : int
            Number of amplitudes, ``np.linspace(-g_max, g_max, n_steps)`` (>= 3).

        Notes
        -----
        p = gamma * integral g(t) t dt = -gamma A delta Delta, so the grid runs from
        p = +gamma g_max delta Delta down to -gamma g_max delta Delta (SPEC section 1:
        318 s/m for the defaults).
        """
        for name, value in (("delta", delta), ("Delta", Delta), ("g_max", g_max)):
            number(name, value, positive=True)
        if Delta < delta:
            raise InputError("Delta", Delta, f">= delta = {delta:g} s (non-overlapping lobes)")
        n_steps = number("n_steps", n_steps, integer=True, minimum=3)
        if Delta == delta:
            times, shape = [0.0, delta, 2 * delta], [1.0, -1.0]
        else:
            times, shape = [0.0, delta, Delta, Delta + delta], [1.0, 0.0, -1.0]
        return cls(np.array(times), np.array(shape),
                   np.linspace(-g_max, g_max, int(n_steps)), float(delta), float(Delta))

    @classmethod
    def from_waveform(cls, times, shape, amplitudes) -> Sequence:
        """A general piecewise-constant waveform (see the class attributes)."""
        return cls(np.asarray(times, dtype=np.float64), np.asarray(shape, dtype=np.float64),
                   np.asarray(amplitudes, dtype=np.float64))

    # ------------------------------------------------------------------ properties
    @property
    def end(self) -> float:
        """End of the waveform, s: the binning time (Delta + delta for the default)."""
        return float(self.times[-1])

    @property
    def n_steps(self) -> int:
        return int(self.amplitudes.size)

    @property
    def g_max(self) -> float:
        """Largest |amplitude|, T/m."""
        return float(np.max(np.abs(self.amplitudes)))

    @property
    def moment0(self) -> float:
        """integral shape(t) dt, s; exactly 0 for a balanced waveform.

        Values below 1e-12 of integral |shape| dt are rounding (1 ms - (4.5 ms -
        3.5 ms) is 4e-19 s in floating point) and are returned as 0.
        """
        dt = np.diff(self.times)
        m0 = float(np.sum(self.shape * dt))
        return 0.0 if abs(m0) <= 1e-12 * float(np.sum(np.abs(self.shape) * dt)) else m0

    @property
    def moment1(self) -> float:
        """integral shape(t) t dt, s^2."""
        return float(np.sum(self.shape * np.diff(self.times**2)) / 2.0)

    @property
    def p(self) -> np.ndarray:
        """Inverse variable per amplitude, p = gamma A integral shape(t) t dt, s/m."""
        return GAMMA_PROTON * self.amplitudes * self.moment1

    def gradient(self, t) -> np.ndarray:
        """Unit waveform shape(t) (segments half-open [t_j, t_j+1); zero outside)."""
        t = np.asarray(t, dtype=np.float64)
        j = np.searchsorted(self.times, t, side="right") - 1
        inside = (j >= 0) & (j < self.shape.size)
        return np.where(inside, self.shape[np.clip(j, 0, self.shape.size - 1)], 0.0)

    def describe(self) -> dict:
        """Settings to record in outputs (HDF5 attrs)."""
        out = {"g_max": self.g_max, "n_steps": self.n_steps,
               "waveform_times_s": self.times.copy(), "waveform_shape": self.shape.copy(),
               "gradient_amplitudes_T_per_m": self.amplitudes.copy()}
        if self.delta is not None:
            out.update(delta_s=float(self.delta), Delta_s=float(self.Delta))
        return out

    # ------------------------------------------------------------------ integration rules
    def check_frames(self, frame_times: np.ndarray, source: str | None = None) -> None:
        """Raise :class:`InputError` unless every sample's frames cover the waveform."""
        ft = np.atleast_2d(np.asarray(frame_times, dtype=np.float64))
        span = ft[:, -1] - ft[:, 0]
        short = span < self.end * (1.0 - 1e-9)
        if short.any():
            i = int(np.argmax(short))
            raise InputError("time", f"sample {i} spans {span[i]:g} s",
                             f"frames covering the gradient waveform (>= {self.end:g} s)", source)

    def segment_overlaps(self, frame_times: np.ndarray):
        """Non-empty overlaps of frame intervals with waveform segments.

        Parameters
        ----------
        frame_times : ndarray, shape (n_frame,)
            One sample's frame times, s (any origin; the first frame is t = 0).

        Returns
        -------
        interval : ndarray of int, shape (n,)
            Frame interval k (between frames k and k + 1) of each overlap.
        tau0, tau1 : ndarray, shape (n,)
            Overlap limits measured from frame k, s.
        value : ndarray, shape (n,)
            Unit gradient on the overlap.
        """
        t = np.asarray(frame_times, dtype=np.float64)
        t = t - t[0]
        lo = np.maximum(t[:-1, None], self.times[None, :-1])
        hi = np.minimum(t[1:, None], self.times[None, 1:])
        keep = (hi > lo) & (self.shape[None, :] != 0)
        k, j = np.nonzero(keep)
        return k, lo[k, j] - t[k], hi[k, j] - t[k], self.shape[j]

    def frame_weights(self, frame_times: np.ndarray) -> np.ndarray:
        """Weights w with integral shape(t) x(t) dt = sum_k w_k x(t_k), exactly.

        x(t) is taken as linear between frames; the piecewise-constant waveform is
        integrated analytically against it.

        Parameters
        ----------
        frame_times : ndarray, shape (n_frame,) or (n_sample, n_frame)

        Returns
        -------
        ndarray, shape like ``frame_times``, s.
        """
        ft = np.asarray(frame_times, dtype=np.float64)
        if ft.ndim == 2:
            return np.stack([self.frame_weights(row) for row in ft])
        t = ft - ft[0]
        w = np.zeros(t.size)
        k, tau0, tau1, value = self.segment_overlaps(t)
        h = t[k + 1] - t[k]
        # integral over [tau0, tau1] of (1 - tau/h) and of tau/h
        ramp = (tau1**2 - tau0**2) / (2.0 * h)
        np.add.at(w, k, value * ((tau1 - tau0) - ramp))
        np.add.at(w, k + 1, value * ramp)
        return w

    def left_point_weights(self, frame_times: np.ndarray) -> np.ndarray:
        """The paper's first-order rule: w_k = shape(t_k) (t_k+1 - t_k), last frame 0.

        Parameters
        ----------
        frame_times : ndarray, shape (n_frame,)

        Returns
        -------
        ndarray, shape (n_frame,), s.
        """
        t = np.asarray(frame_times, dtype=np.float64)
        t = t - t[0]
        dt = np.diff(t)
        snap = _SNAP * float(dt.min())
        w = np.zeros(t.size)
        w[:-1] = self.gradient(t[:-1] + snap) * dt
        return w
