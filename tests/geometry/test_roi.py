"""Tests of granmri_core.geometry.roi: frames, voxels and exact volume fractions.

Independent truths: closed-form cap volumes; integrals written here with another decomposition
(mpmath chord integrals for disk-rectangle areas, scipy nested quadrature of z-chords for
sphere-box volumes, mpmath polar lens areas for sphere-cylinder volumes); Monte-Carlo with
5-sigma tolerances.
"""

from __future__ import annotations

import math

import mpmath as mp
import numpy as np
import pytest

from granmri_core.errors import InputError
from granmri_core.formats.hdf5 import Geometry
from granmri_core.geometry import roi

COUETTE = Geometry("couette", inner_radius=0.016, outer_radius=0.02365)
BOX = Geometry("box", box_min=(0.0, 0.0, 0.0), box_max=(2e-3, 3e-3, 2e-3))


# --------------------------------------------------------------------------- independent truths
def _mp_disk_rect(cx, cy, r, x0, x1, y0, y1):
    """Disk-rectangle area as the integral of clipped chord lengths over x (mpmath)."""
    cx, cy, r, x0, x1, y0, y1 = (mp.mpf(float(v)) for v in (cx, cy, r, x0, x1, y0, y1))
    a, b = max(x0, cx - r), min(x1, cx + r)
    if b <= a:
        return mp.mpf(0)

    def chord(x):
        s = mp.sqrt(max(r * r - (x - cx) ** 2, 0))
        return max(mp.mpf(0), min(y1, cy + s) - max(y0, cy - s))

    cuts = []
    for y in (y0, y1):
        if abs(y - cy) < r:
            w = mp.sqrt(r * r - (y - cy) ** 2)
            cuts += [cx - w, cx + w]
    return mp.quad(chord, [a] + sorted(c for c in cuts if a < c < b) + [b])


def _ref_sphere_box(c, radius, lo, hi):
    """Sphere-box volume fraction by nested adaptive quadrature of clipped z-chord lengths
    (scipy, float64): int over x, y in the rectangle of the chord of the sphere within [z0, z1]."""
    from scipy import integrate

    def chord(y, x):
        s2 = radius**2 - (x - c[0]) ** 2 - (y - c[1]) ** 2
        if s2 <= 0:
            return 0.0
        s = math.sqrt(s2)
        return max(0.0, min(hi[2], c[2] + s) - max(lo[2], c[2] - s))

    def over_y(x):
        w2 = radius**2 - (x - c[0]) ** 2
        if w2 <= 0:
            return 0.0
        w = math.sqrt(w2)
        a, b = max(lo[1], c[1] - w), min(hi[1], c[1] + w)
        if b <= a:
            return 0.0
        pts = [c[1] + sg * math.sqrt(w2 - (z - c[2]) ** 2) for z in (lo[2], hi[2])
               if (z - c[2]) ** 2 < w2 for sg in (1, -1)]
        pts = [p for p in pts if a < p < b]
        return integrate.quad(chord, a, b, args=(x,), points=pts or None, epsabs=1e-15,
                              epsrel=1e-13, limit=200)[0]

    a, b = max(lo[0], c[0] - radius), min(hi[0], c[0] + radius)
    if b <= a:
        return 0.0
    # x where the section circle in (y, z) touches a y or z face or passes a y-z corner
    pts = []
    for dy in (lo[1] - c[1], hi[1] - c[1]):
        for dz in (None, lo[2] - c[2], hi[2] - c[2]):
            r2 = dy * dy + (dz * dz if dz is not None else 0.0)
            if r2 < radius**2:
                pts += [c[0] + sg * math.sqrt(radius**2 - r2) for sg in (1, -1)]
    for dz in (lo[2] - c[2], hi[2] - c[2]):
        if dz * dz < radius**2:
            pts += [c[0] + sg * math.sqrt(radius**2 - dz * dz) for sg in (1, -1)]
    pts = sorted(p for p in pts if a < p < b)
    vol = integrate.quad(over_y, a, b, points=pts or None, epsabs=1e-15, epsrel=1e-13,
                         limit=200)[0]
    return vol / (4.0 / 3.0 * math.pi * radius**3)


def _mp_lens(rho, c, d):
    """Disk (radius rho, centre at distance d) inside the circle r <= c, in polar coordinates."""
    lo, hi = abs(d - rho), min(c, d + rho)
    if hi <= lo:
        return mp.pi * min(rho, c) ** 2 if d + rho <= c else mp.mpf(0)
    return mp.quad(lambda r: 2 * r * mp.acos(min(1, max(-1, (r * r + d * d - rho * rho)
                                                         / (2 * r * d)))), [lo, hi])


def _mp_sphere_cylinder(d, radius, c):
    d, radius, c = mp.mpf(d), mp.mpf(radius), mp.mpf(c)
    pts = [mp.mpf(0), radius]
    if abs(d - c) < radius:
        pts.insert(1, mp.sqrt(radius**2 - (d - c) ** 2))
    vol = 2 * mp.quad(lambda z: _mp_lens(mp.sqrt(max(radius**2 - z * z, 0)), c, d), pts)
    return float(vol / (mp.mpf(4) / 3 * mp.pi * radius**3))


def _mc_points(rng, centre, radius, n):
    """Uniform points in a ball (rejection-free: direction x radius^(1/3))."""
    v = rng.normal(size=(n, 3))
    v /= np.linalg.norm(v, axis=1)[:, None]
    return centre + v * (radius * rng.random(n) ** (1 / 3))[:, None]


# --------------------------------------------------------------------------- existing API
def test_slab_fraction_is_the_cap_volume_formula():
    r = 0.3
    # a cap of height h has volume pi h^2 (3R - h) / 3
    for h in (0.05, 0.3, 0.51):
        cap = math.pi * h * h * (3 * r - h) / 3
        got = roi.slab_volume_fraction(0.0, r, r - h, 10.0)
        assert got == pytest.approx(cap / (4 / 3 * math.pi * r**3), rel=1e-13)


def test_voxel_overlaps_rows_sum_to_one_inside_the_grid():
    region = roi.make_roi(COUETTE, "paper", 127e-6)
    q = np.linspace(0.4e-3, 7e-3, 50)
    _, frac = roi.voxel_overlaps(q, np.full(50, 0.3e-3), region.edges)
    np.testing.assert_allclose(frac.sum(axis=1), 1.0, rtol=0, atol=1e-14)


def test_make_roi_rejects_mismatched_kind():
    with pytest.raises(InputError, match="roi"):
        roi.make_roi(BOX, "paper")
    with pytest.raises(InputError, match="voxel_size"):
        roi.make_roi(COUETTE, "paper", -1.0)


# --------------------------------------------------------------------------- closed-form areas
def test_disk_rectangle_area_matches_mpmath_chord_integral():
    rng = np.random.default_rng(1)
    mp.mp.dps = 25
    for _ in range(60):
        cx, cy = rng.uniform(-1, 1, 2)
        r = rng.uniform(0.05, 1.5)
        x0, x1 = np.sort(rng.uniform(-1.5, 1.5, 2))
        y0, y1 = np.sort(rng.uniform(-1.5, 1.5, 2))
        got = roi.disk_rectangle_area(cx, cy, r, x0, x1, y0, y1)
        want = float(_mp_disk_rect(cx, cy, r, x0, x1, y0, y1))
        assert abs(got - want) <= 1e-14 * math.pi * r * r


def test_disk_rectangle_area_limits():
    assert roi.disk_rectangle_area(0, 0, 1.0, -2, 2, -2, 2) == pytest.approx(math.pi, rel=1e-15)
    assert roi.disk_rectangle_area(0, 0, 1.0, 0, np.inf, 0, np.inf) == pytest.approx(math.pi / 4)
    assert roi.disk_rectangle_area(0, 0, 1.0, 1.0, 2.0, -1, 1) == 0.0


# --------------------------------------------------------------------------- sphere-box
# includes the hard cases: a face through the centre (a corner breakpoint next to an edge
# breakpoint), a face near the equator, a near-tangent face, a sphere larger than the box
BOX_CASES = [
    ((-0.0198, -0.4505, -0.5064), 0.3, (-0.5, -0.1599, -0.5), (0.5, -0.0329, 0.5)),
    ((-0.2318, 0.0003, 0.1), 0.3, (-0.5, 0.0, -0.5), (0.5, 0.127, 0.5)),
    ((0.45, 0.02, 0.7999), 0.3, (-0.5, -0.1, -0.5), (0.5, 0.027, 0.5)),
    ((0.1, 0.05, -0.2), 0.8, (-0.5, -0.1, -0.5), (0.5, 0.2, 0.5)),
]


@pytest.mark.parametrize("centre,radius,lo,hi", BOX_CASES)
def test_sphere_box_matches_nested_quadrature(centre, radius, lo, hi):
    want = _ref_sphere_box(centre, radius, lo, hi)
    got = roi.sphere_box_volume_fraction(np.array([centre]), radius, np.array(lo), np.array(hi))
    # tolerance 1e-10 of the sphere volume (QUADRATURE_TOL = 1e-8 is a conservative bound)
    assert abs(got[0] - want) < 1e-10


def test_sphere_box_matches_monte_carlo():
    rng = np.random.default_rng(7)
    n = 200_000
    for _ in range(6):
        c = rng.uniform(-0.6, 0.6, 3)
        lo = np.array([-0.5, rng.uniform(-0.5, 0.3), -0.5])
        hi = lo + [1.0, 0.127, 1.0]
        pts = _mc_points(rng, c, 0.3, n)
        p = np.mean(np.all((pts >= lo) & (pts <= hi), axis=1))
        got = roi.sphere_box_volume_fraction(c[None], 0.3, lo, hi)[0]
        assert abs(got - p) <= 5 * math.sqrt(max(p * (1 - p), 1 / n) / n)


def test_sphere_box_whole_sphere_and_slab_limit():
    c = np.array([[0.0, 0.0, 0.0]])
    assert roi.sphere_box_volume_fraction(c, 1.0, [-2, -2, -2], [2, 2, 2])[0] == pytest.approx(1.0)
    got = roi.sphere_box_volume_fraction(c, 1.0, [-5, 0.2, -5], [5, 0.7, 5])[0]
    assert got == pytest.approx(roi.slab_volume_fraction(0.0, 1.0, 0.2, 0.7), abs=1e-13)


# --------------------------------------------------------------------------- sphere-shell
@pytest.mark.parametrize("d,radius,c", [
    (0.0236, 3e-4, 0.0236 + 5e-5),    # cylinder near the centre, sphere mostly inside
    (0.017, 2.2e-4, 0.017 - 2.1e-4),  # nearly tangent
    (0.02, 3e-4, 0.02),               # through the centre
    (0.016, 3e-4, 0.0163),            # tangent from inside
])
def test_sphere_cylinder_matches_mpmath_polar_lens(d, radius, c):
    mp.mp.dps = 15
    want = _mp_sphere_cylinder(d, radius, c)
    got = roi.sphere_shell_volume_fraction(d, radius, 0.0, c)[0]
    assert abs(got - want) < 1e-12


def test_sphere_shell_matches_monte_carlo():
    rng = np.random.default_rng(3)
    n = 200_000
    for _ in range(5):
        d = rng.uniform(0.0163, 0.0233)
        r_lo = d + rng.uniform(-3e-4, 2e-4)
        r_hi = r_lo + 127e-6
        pts = _mc_points(rng, np.array([d, 0.0, 0.0]), 3e-4, n)
        rr = np.hypot(pts[:, 0], pts[:, 1])
        p = np.mean((rr >= r_lo) & (rr <= r_hi))
        got = roi.sphere_shell_volume_fraction(d, 3e-4, r_lo, r_hi)[0]
        assert abs(got - p) <= 5 * math.sqrt(max(p * (1 - p), 1 / n) / n)


def test_shell_tends_to_slab_for_a_large_cylinder():
    # the curvature correction is first order in R/r: at r = 1e7 R the shell is a slab to ~1e-8
    d, radius = 1000.0, 1e-4
    got = roi.sphere_shell_volume_fraction(d, radius, d - 5e-5, d + 3e-5)[0]
    assert got == pytest.approx(roi.slab_volume_fraction(d, radius, d - 5e-5, d + 3e-5), abs=1e-7)


# --------------------------------------------------------------------------- roi_overlaps
def _local_bar_positions(rng, n, region):
    q = rng.uniform(-0.2e-3, 7.8e-3, n)
    x = rng.uniform(-0.8e-3, 0.8e-3, n)
    z = region.z_center + rng.uniform(-0.8e-3, 0.8e-3, n)
    return np.c_[x, -(COUETTE.inner_radius + q), z]


def test_paper_overlaps_sum_to_the_bar_fraction():
    rng = np.random.default_rng(4)
    region = roi.make_roi(COUETTE, "paper", 127e-6, z_center=1e-3)
    pos = _local_bar_positions(rng, 300, region)
    radius = rng.uniform(0.2e-3, 0.32e-3, 300)
    idx, frac = roi.roi_overlaps(pos, radius, region)
    q = -pos[:, 1] - COUETTE.inner_radius
    lo = np.c_[np.full(300, -5e-4), q - 1.0, np.full(300, 0.5e-3)]
    hi = np.c_[np.full(300, 5e-4), q + 1.0, np.full(300, 1.5e-3)]
    bar = roi.sphere_box_volume_fraction(np.c_[pos[:, 0], q, pos[:, 2]], radius, lo, hi)
    inside_q = roi.slab_volume_fraction(q, radius, 0.0, region.edges[-1])
    # the bar fraction restricted to the gap: the x-z and q limits do not separate, so compare
    # only spheres entirely inside the gap along q
    full = (q - radius >= 0) & (q + radius <= region.edges[-1])
    np.testing.assert_allclose(frac.sum(axis=1)[full], bar[full], atol=1e-10)
    assert np.all(frac.sum(axis=1) <= inside_q + 1e-12)
    # every sphere whose centre region lies well inside the bar sums to 1
    deep = full & (np.abs(pos[:, 0]) + radius <= 5e-4) & (np.abs(pos[:, 2] - 1e-3) + radius <= 5e-4)
    np.testing.assert_allclose(frac.sum(axis=1)[deep], 1.0, atol=1e-10)


def test_paper_overlaps_match_monte_carlo_per_voxel():
    rng = np.random.default_rng(5)
    region = roi.make_roi(COUETTE, "paper", 127e-6, z_center=0.0)
    n = 400_000
    for centre in ([0.4e-3, -(0.016 + 2.03e-3), 0.35e-3], [-0.1e-3, -(0.016 + 0.2e-3), -0.6e-3]):
        centre = np.array(centre)
        idx, frac = roi.roi_overlaps(centre[None], 0.3e-3, region)
        pts = _mc_points(rng, centre, 0.3e-3, n)
        q = -pts[:, 1] - 0.016
        in_bar = (np.abs(pts[:, 0]) <= 5e-4) & (np.abs(pts[:, 2]) <= 5e-4)
        vox = np.searchsorted(region.edges, q, side="right") - 1
        ok = in_bar & (vox >= 0) & (vox < region.n_voxel)
        counts = np.bincount(vox[ok], minlength=region.n_voxel) / n
        # clipped candidate slots repeat a voxel with fraction 0: compare per voxel
        got = np.bincount(idx[0], frac[0], minlength=region.n_voxel)
        assert counts.sum() > 0.2
        for p, f in zip(counts, got, strict=True):
            assert abs(f - p) <= 5 * math.sqrt(max(p * (1 - p), 1 / n) / n)


def test_annulus_overlaps_are_shells_and_sum_to_one():
    rng = np.random.default_rng(6)
    region = roi.make_roi(COUETTE, "annulus", 127e-6)
    n = 200
    r = rng.uniform(0.0164, 0.0232, n)
    th = rng.uniform(0, 2 * np.pi, n)
    pos = np.c_[r * np.cos(th), r * np.sin(th), rng.uniform(0, 3e-3, n)]
    idx, frac = roi.roi_overlaps(pos, 0.3e-3, region)
    np.testing.assert_allclose(frac.sum(axis=1), 1.0, atol=1e-10)
    j = 2
    radii = COUETTE.inner_radius + region.edges[idx[:, j]]
    want = roi.sphere_shell_volume_fraction(r, 0.3e-3, radii, radii + 127e-6)
    np.testing.assert_allclose(frac[:, j], want, atol=1e-10)


def test_box_overlaps_are_slabs():
    region = roi.make_roi(BOX, "box", 0.5e-3)
    pos = np.array([[1e-3, 1.1e-3, 1e-3]])
    idx, frac = roi.roi_overlaps(pos, 0.3e-3, region)
    want = [roi.slab_volume_fraction(1.1e-3, 0.3e-3, region.edges[i], region.edges[i + 1])
            for i in idx[0]]
    np.testing.assert_allclose(frac[0], want, atol=1e-15)


def test_voxel_volumes():
    paper = roi.make_roi(COUETTE, "paper", 1e-3)
    vols = roi.voxel_volumes(paper)
    # two 1 mm x 1 mm bars, one each side of the cell
    assert vols[0] == pytest.approx(2e-9)
    assert vols[-1] == pytest.approx(2e-6 * (7.65e-3 - 7e-3))
    ann = roi.make_roi(COUETTE, "annulus", 1e-3)
    v = roi.voxel_volumes(ann, height=2e-3)
    assert v.sum() == pytest.approx(math.pi * (0.02365**2 - 0.016**2) * 2e-3)
    with pytest.raises(InputError, match="height"):
        roi.voxel_volumes(ann)
