"""Gradient sequences: p from the waveform, exact phase integrals against frames."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate

from granmri_core.errors import InputError
from granmri_core.signal.models import GAMMA_PROTON
from granmri_core.simulation.sequence import Sequence


def test_paper_default_grid():
    seq = Sequence.bipolar()
    assert seq.n_steps == 64 and seq.end == pytest.approx(4.5e-3)
    assert not np.any(seq.amplitudes == 0)  # linspace(-g, g, 64) misses zero
    # SPEC section 1: p = gamma g delta Delta, 318 s/m at 0.34 T/m, 1 ms, 3.5 ms
    assert np.max(np.abs(seq.p)) == pytest.approx(GAMMA_PROTON * 0.34 * 1e-3 * 3.5e-3, rel=1e-12)
    assert np.max(np.abs(seq.p)) == pytest.approx(318.4, abs=0.1)
    # +g first then -g: p = -gamma A delta Delta
    np.testing.assert_allclose(seq.p, -GAMMA_PROTON * seq.amplitudes * 3.5e-6, rtol=1e-12)
    assert seq.moment0 == 0.0  # 1 ms - (4.5 - 3.5) ms is 4e-19 in floating point: snapped


def test_general_waveform_moments():
    # three lobes: +1 on [0, 1), -2 on [2, 3), +1 on [4, 5) ms: balanced, p analytic
    times = np.array([0, 1, 2, 3, 4, 5]) * 1e-3
    shape = np.array([1.0, 0.0, -2.0, 0.0, 1.0])
    seq = Sequence.from_waveform(times, shape, np.linspace(-0.1, 0.1, 5))
    m1 = (0.5e-6) - 2 * (3**2 - 2**2) / 2 * 1e-6 + (5**2 - 4**2) / 2 * 1e-6
    assert seq.moment1 == pytest.approx(m1, rel=1e-12)
    assert seq.moment0 == 0.0
    np.testing.assert_allclose(seq.p, GAMMA_PROTON * seq.amplitudes * m1, rtol=1e-12)
    assert seq.delta is None and "delta_s" not in seq.describe()


@pytest.mark.parametrize("delta, Delta, dt", [(1e-3, 3.5e-3, 1e-4), (1.03e-3, 3.47e-3, 1e-4),
                                              (0.77e-3, 2.9e-3, 0.13e-3)])
def test_constant_velocity_phase_is_p_v(delta, Delta, dt):
    seq = Sequence.bipolar(delta, Delta)
    t = np.arange(0.0, seq.end + 2 * dt, dt)
    w = seq.frame_weights(t)
    x0, v = 3.7e-3, 0.041
    phase = GAMMA_PROTON * w @ (x0 + v * t)  # per T/m
    # switching times off the frames: still exact (the interpolant is linear), and
    # independent of x0 because the waveform is balanced
    assert phase == pytest.approx(-GAMMA_PROTON * delta * Delta * v, rel=1e-11)


def test_frame_weights_match_quadrature_of_piecewise_linear_path():
    seq = Sequence.from_waveform([0.3e-3, 1.25e-3, 2.0e-3, 3.05e-3, 4.4e-3],
                                 [1.0, -0.5, 0.7, -1.2], [0.1, 0.2, 0.3])
    rng = np.random.default_rng(4)
    t = np.cumsum(np.r_[0.0, rng.uniform(0.5e-4, 1.5e-4, 60)])
    x = rng.normal(size=t.size)
    w = seq.frame_weights(t)
    brk = np.unique(np.r_[t, seq.times])
    ref = sum(integrate.quad(lambda s: float(seq.gradient(s)) * np.interp(s, t, x), a, b,
                             epsabs=1e-15, epsrel=1e-13)[0] for a, b in zip(brk[:-1], brk[1:],
                                                                            strict=True))
    assert w @ x == pytest.approx(ref, rel=1e-10, abs=1e-15)


def test_left_point_rule_counts_frames_despite_rounding():
    seq = Sequence.bipolar()
    t = np.cumsum(np.full(46, 1e-4)) - 1e-4  # accumulated rounding, 10*dt != 1e-3 exactly
    w = seq.left_point_weights(t)
    assert np.count_nonzero(w > 0) == 10 and np.count_nonzero(w < 0) == 10
    assert w[-1] == 0.0
    # for a straight path the first-order sum errs equally in both lobes: p v exactly
    v = 0.02
    assert GAMMA_PROTON * w @ (v * t) == pytest.approx(GAMMA_PROTON * seq.moment1 * v, rel=1e-9)


def test_segment_overlaps_cover_the_waveform():
    seq = Sequence.bipolar(1.05e-3, 3.33e-3)
    t = np.arange(47) * 1e-4
    k, tau0, tau1, value = seq.segment_overlaps(t)
    assert np.sum(np.abs(value) * (tau1 - tau0)) == pytest.approx(2 * 1.05e-3, rel=1e-12)
    assert np.all((tau0 >= 0) & (tau1 <= 1e-4 + 1e-18))


@pytest.mark.parametrize("kwargs, match", [
    ({"Delta": 0.5e-3}, "Delta"),
    ({"n_steps": 2}, "n_steps"),
    ({"delta": -1.0}, "delta"),
    ({"g_max": math.inf}, "g_max"),
])
def test_bipolar_errors(kwargs, match):
    with pytest.raises(InputError, match=match):
        Sequence.bipolar(**kwargs)


def test_waveform_errors():
    with pytest.raises(InputError, match="sequence.times"):
        Sequence.from_waveform([0, 2e-3, 1e-3], [1, -1], [1, 2, 3])
    with pytest.raises(InputError, match="sequence.shape"):
        Sequence.from_waveform([0, 1e-3, 2e-3], [1], [1, 2, 3])
    with pytest.raises(InputError, match="first moment"):
        Sequence.from_waveform([0, 1e-3, 2e-3], [3.0, -1.0], [1, 2, 3])  # int g t dt = 0
    with pytest.raises(InputError, match="amplitudes"):
        Sequence.from_waveform([0, 1e-3, 2e-3], [1, -1], [0, 0, 0])


def test_frames_must_cover_the_waveform():
    seq = Sequence.bipolar()
    with pytest.raises(InputError, match="time"):
        seq.check_frames(np.arange(40) * 1e-4)
