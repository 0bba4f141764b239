"""Tests of granmri_core.simulation.bar_faces internals (the face integrals' end-to-end accuracy
against quasi-Monte-Carlo and satellites is tested in test_simulate.py).

Independent truth: the chord sum's definition, sum_tau base exp(i s phase) sinc(s chord),
evaluated term by term with numpy's exp and sinc.
"""

from __future__ import annotations

import numpy as np
import pytest

from granmri_core.simulation import bar_faces


def _definition(base, phase, chord, svals):
    s = svals[:, None, None, None]
    return np.sum(base * np.exp(1j * s * phase) * np.sinc(s * chord / np.pi), axis=-1)


@pytest.mark.parametrize("svals", [
    ((2 * np.arange(8, 16) + 1) / 16 - 1.0) * 7.0,  # midpoint nodes (the equispaced rule)
    np.linspace(0.0, 6.0, 32),                      # the magnitudes themselves, with s = 0
    6.0 * np.cos((2 * np.arange(8) + 1) * np.pi / 32),  # Chebyshev points (not equispaced)
])
def test_chord_sum_matches_its_definition(svals):
    rng = np.random.default_rng(21)
    n, m, t = 40, 12, 5
    base = rng.random((n, m, t))
    phase = rng.normal(0.0, 2.0, (n, m, t))
    chord = rng.uniform(0.0, 1.5, (n, m, t))
    chord[:5] *= 1e-9  # b nearly normal to the chord: the difference form would cancel
    chord[5] = 0.0  # exactly normal
    got = bar_faces._chord_sum(base, phase, chord, svals)
    want = _definition(base, phase, chord, svals)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-11 * t)
