"""Tests of granmri_core.simulation.bar_faces internals (the face integrals' end-to-end accuracy
against quasi-Monte-Carlo and satellites is tested in test_simulate.py).

Independent truth: the chord sum's definition, sum_tau base exp(i s phase) sinc(s chord),
evaluated term by term with numpy's exp and sinc; each sphere's face terms evaluated alone
(no grouping with other spheres' terms); the psi cumulative weights of the pieces.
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


def _random_cut_spheres(n, seed):
    """Spheres cut by one to four bar faces, with b R spread over the node-count groups."""
    rng = np.random.default_rng(seed)
    faces = rng.uniform(-0.9, 0.95, (4, n))
    faces[:, rng.random(n) < 0.3] = 4.0  # some faces far away: single segments, no corners
    faces[rng.integers(0, 4, n), np.arange(n)] = rng.uniform(-0.9, 0.95, n)
    scale = rng.choice([0.05, 0.5, 2.0, 6.0], n)
    b = rng.normal(0.0, 1.0, (3, n)) * scale
    edges = np.sort(np.c_[-np.ones(n), rng.uniform(-1, 1, (n, 3)), np.ones(n)], axis=1)
    return b, faces, edges


def test_face_terms_grouped_across_spheres_equal_each_sphere_alone(monkeypatch):
    # every sphere's terms evaluated with all the others (grouped by node counts, segments
    # and corners together, chord sums in several row blocks) or alone: the same pieces
    from granmri_core.simulation.sphere import _slab_pieces
    n = 60
    b, faces, edges = _random_cut_spheres(n, 3)
    mags = (2 * np.arange(32) + 1) / 63 * 1.5  # midpoint magnitudes, as simulate's
    full = _slab_pieces(b[0], np.hypot(b[1], b[2]), edges, mags, 48)
    monkeypatch.setattr(bar_faces, "_CHORD_BLOCK", 2000)  # many small blocks
    got = bar_faces.face_correction(b[0], b[1], b[2], faces, edges, full, mags)
    req = bar_faces._requests(faces)
    again = bar_faces.face_correction(b[0], b[1], b[2], faces, edges, full, mags, requests=req)
    np.testing.assert_array_equal(again, got)
    monkeypatch.setattr(bar_faces, "_CHORD_BLOCK", 150_000)
    alone = np.concatenate([bar_faces.face_correction(b[0, i:i + 1], b[1, i:i + 1],
                                                      b[2, i:i + 1], faces[:, i:i + 1],
                                                      edges[i:i + 1], full[i:i + 1], mags)
                            for i in range(n)])
    # rounding only; at the largest magnitudes the equispaced amplitude fold extrapolates past
    # its last node and amplifies it ~1e4 (2e-12 there, 1e-13 elsewhere, before this grouping too)
    np.testing.assert_allclose(got[..., :-2], alone[..., :-2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(got, alone, rtol=0, atol=1e-11)


def test_face_volume_psi_contraction_matches_the_weights():
    # the volumes contract the interpolant first; the old route: cumulative weights per piece
    b, faces, edges = _random_cut_spheres(200, 4)
    _, (rows, _, _, d, _), _ = bar_faces._requests(faces)
    y_half, _, _, rho2, yc, theta_d = bar_faces._segment_geometry(d, 32)
    vals = (rho2 * theta_d - d[:, None] * yc) * yc
    t_edges = edges[rows.astype(np.int64)]
    want = np.einsum("nkm,nm->nk", bar_faces._psi_weights(y_half, t_edges, 32), vals)
    got = bar_faces._psi_integrals(y_half, t_edges, 32, vals)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)


def test_segment_volume_closed_form_matches_quadrature_and_the_cap():
    # the segment terms' volumes in closed form against 256-node psi quadrature of the
    # closed-form slice areas, and the whole cap pi (1 - d)^2 (2 + d) / 3, with edges at the
    # segment's ends and d = 0 (a half ball) and d -> 1 (an empty cap)
    rng = np.random.default_rng(8)
    n = 2000
    d = rng.uniform(0.0, 1.0, n)
    d[:20], d[20:40], d[40:50] = 0.0, 1.0 - 1e-12, 1.0
    edges = np.sort(np.c_[-np.ones(n), rng.uniform(-1, 1, (n, 3)), np.ones(n)], axis=1)
    edges[:200, 2] = np.sqrt(1.0 - d[:200] ** 2)
    edges[200:400, 1] = -np.sqrt(1.0 - d[200:400] ** 2)
    cum = bar_faces._segment_volume(d, edges)
    got = cum[:, 1:] - cum[:, :-1]
    y_half, _, _, rho2, yc, theta_d = bar_faces._segment_geometry(d, 256)
    vals = (rho2 * theta_d - d[:, None] * yc) * yc * (0.5 * np.pi * bar_faces._NORM)
    want = bar_faces._psi_integrals(y_half, edges, 256, vals)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-14)
    cap = np.pi * (1.0 - d) ** 2 * (2.0 + d) / 3.0 * bar_faces._NORM
    np.testing.assert_allclose(got.sum(axis=1), cap, rtol=0, atol=1e-15)


@pytest.mark.parametrize("x_max", [0.0, 1e-6, 0.3, 1.0, 3.0])
def test_expi_matches_numpy(x_max):
    # the sine series and cos = sqrt(1 - sin^2) below |x| = 1 (numpy's cos and sin above)
    x = np.random.default_rng(2).uniform(-x_max, x_max, (7, 300))
    got = bar_faces._expi(x, np.empty(x.shape, dtype=np.complex128))
    np.testing.assert_allclose(got, np.exp(1j * x), rtol=0, atol=5e-16)  # cos by sqrt: 3.5e-16 at 1


def test_automatic_node_counts_against_96_nodes():
    # the module docstring's accuracy statement: 600 random spheres with one to four cut faces,
    # |b| R <= 6 at the largest of 32 midpoint amplitudes, automatic node counts (tol 1e-8, as
    # simulate uses) against 64 psi, 20 tau and 48 amplitude nodes (5e-13 from 96 everywhere)
    from granmri_core.simulation.sphere import _slab_pieces
    mags = (2 * np.arange(32) + 1) / 63
    errs = []
    for seed in (0, 1, 2):
        rng = np.random.default_rng(seed)
        n = 200
        faces = rng.uniform(-0.9, 0.95, (4, n))
        faces[:, rng.random(n) < 0.3] = 4.0
        faces[rng.integers(0, 4, n), np.arange(n)] = rng.uniform(-0.9, 0.95, n)
        b = rng.normal(0.0, 1.0, (3, n))
        b *= rng.uniform(0, 6, n) / np.linalg.norm(b, axis=0)
        edges = np.sort(np.c_[-np.ones(n), rng.uniform(-1, 1, (n, 3)), np.ones(n)], axis=1)
        full = _slab_pieces(b[0], np.hypot(b[1], b[2]), edges, mags, 64)
        got = bar_faces.face_correction(b[0], b[1], b[2], faces, edges, full, mags)
        ref = bar_faces.face_correction(b[0], b[1], b[2], faces, edges, full, mags,
                                        n_nodes=(64, 20, 48))
        errs.append(np.abs(got - ref).max(axis=(1, 2)))
    errs = np.concatenate(errs)
    # 1.064e-4 worst and 3.255e-7 median (also before the closed-form volumes and series)
    assert errs.max() < 1.1e-4
    assert np.median(errs) < 3.3e-7
