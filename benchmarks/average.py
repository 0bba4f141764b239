"""Direct averaging: speed of exact volume-fraction weighting against centre binning.

Scene: the paper's Couette gap (R_i = 16 mm, R_o = 23.65 mm), spheres of R = 0.3 mm: a layer
touching each wall (r = R_i + R, R_o - R) and a random bulk between, 46 frames per window
(quick: fewer particles, one window). Measured in one run on the same data:

- :func:`granmri_core.dem.average.average` with the ``paper`` bar (sphere-box fractions) and the
  ``annulus`` (sphere-shell fractions), particle-samples per second;
- the spin-resolved (MRI-consistent) sums alone (:func:`granmri_core.dem.spin.spin_partial`,
  part of ``average``: closed-form ball ∩ slab moments, sequence-weighted rotation moments);
- baseline: centre binning (each sphere counted whole in the voxel holding its centre, one
  ``np.bincount``), the cheap and wrong alternative the paper's correlation replaced;
- annulus: the closed-form sphere-shell volumes against the previous adaptive quadrature
  (``roi_overlaps(shell_method="quadrature")``, the same ``average()`` otherwise), speed and the
  largest difference of any volume fraction and of the profiles;
- accuracy: the paper-bar volume-fraction profile of centre binning and of the separable
  product of three slab fractions (phi_x phi_q phi_z, a common shortcut) against the exact
  sphere-box fractions.

Run alone with ``python -m benchmarks.average [--quick]``.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import math
import time
from unittest import mock

import numpy as np

from granmri_core.dem.average import average
from granmri_core.dem.spin import spin_partial
from granmri_core.formats.hdf5 import Geometry, Trajectories
from granmri_core.geometry.roi import (
    frame_angles,
    make_roi,
    profile_coordinate,
    roi_overlaps,
    rotate_about_z,
    slab_volume_fraction,
    voxel_overlaps,
    voxel_volumes,
)
from granmri_core.simulation.sequence import Sequence

from ._common import best_time, fmt, markdown_table, pyplot, save_figure

__all__ = ["run"]

# the module, not the function of the same name that granmri_core.dem exports
average_module = importlib.import_module("granmri_core.dem.average")

GEOMETRY = Geometry("couette", inner_radius=0.016, outer_radius=0.02365)
R = 3e-4
T = 4.5e-3


def _scene(rng, n, n_sample, n_frame, height=3e-3):
    ri, ro = GEOMETRY.inner_radius, GEOMETRY.outer_radius
    # one layer of touching spheres on each wall (a square lattice's count), the rest random
    n_wall = min(n // 10, int(2 * math.pi * (ri + R) * height / (2 * R) ** 2))
    r = np.r_[np.full(n_wall, ri + R), np.full(n_wall, ro - R),
              rng.uniform(ri + 2 * R, ro - 2 * R, n - 2 * n_wall)]
    th0 = rng.uniform(0, 2 * np.pi, (n_sample, n))
    z = rng.uniform(0, height, (n_sample, n))
    speed = 0.041 * np.exp(-(r - ri - R) / 1.5e-3)
    t = np.linspace(0.0, T, n_frame)
    th = th0[:, None, :] + (speed / r)[None, None, :] * t[None, :, None]
    pos = np.stack([r * np.cos(th), r * np.sin(th), np.broadcast_to(z[:, None, :], th.shape)], -1)
    om = rng.normal(0, 20.0, pos.shape)
    return Trajectories(time=np.tile(t, (n_sample, 1)), position=pos, omega=om,
                        radius=np.full(n, R), geometry=GEOMETRY, attrs={"box_height_m": height})


def _centre_binning(traj, region):
    end = traj.position[:, -1]
    local = rotate_about_z(end, frame_angles(end, region))
    q = profile_coordinate(local, region).ravel()
    keep = (q >= 0) & (q < region.edges[-1])
    if region.kind == "paper":
        keep &= (np.abs(local[..., 0]).ravel() <= 0.5 * region.bar_width)
        keep &= (np.abs(local[..., 2] - region.z_center).ravel() <= 0.5 * region.bar_height)
    vox = np.searchsorted(region.edges, q[keep], side="right") - 1
    counts = np.bincount(vox, minlength=region.n_voxel)
    return counts * (4 / 3 * math.pi * R**3) / (voxel_volumes(region, 3e-3) * traj.n_sample)


def _product_fraction(traj, region):
    end = traj.position[:, -1]
    local = rotate_about_z(end, frame_angles(end, region)).reshape(-1, 3)
    q = profile_coordinate(local, region)
    idx, fq = voxel_overlaps(q, np.full(q.size, R), region.edges)
    fx = slab_volume_fraction(local[:, 0], R, -0.5 * region.bar_width, 0.5 * region.bar_width)
    fz = slab_volume_fraction(local[:, 2], R, region.z_center - 0.5 * region.bar_height,
                              region.z_center + 0.5 * region.bar_height)
    w = fq * (fx * fz)[:, None]
    vol = np.bincount(idx.ravel(), w.ravel(), minlength=region.n_voxel)
    return vol * (4 / 3 * math.pi * R**3) / (voxel_volumes(region) * traj.n_sample)


def _annulus_vs_quadrature(traj, prof_closed, t_closed):
    """The annulus average with the old quadrature shell volumes: time and differences."""
    old = functools.partial(roi_overlaps, shell_method="quadrature")
    with mock.patch.object(average_module, "roi_overlaps", old):
        t_quad, prof_quad = _timed(lambda: average(traj, "annulus", z_center=1.5e-3,
                                                   progress=False))
    region = make_roi(GEOMETRY, "annulus")
    end = traj.position[:, -1]
    local = rotate_about_z(end, frame_angles(end, region)).reshape(-1, 3)
    _, f_closed = roi_overlaps(local, R, region)
    _, f_quad = roi_overlaps(local, R, region, shell_method="quadrature")
    ok = prof_closed.n_contributions > 0
    ps = traj.n_sample * traj.n_particle
    return {
        "rows": [["average(), annulus, closed-form shells", fmt(t_closed), fmt(ps / t_closed)],
                 ["average(), annulus, quadrature shells (baseline)", fmt(t_quad),
                  fmt(ps / t_quad)]],
        "speedup": t_quad / t_closed, "rate": ps / t_closed,
        "dphi": float(np.max(np.abs(f_closed - f_quad))),
        "dprof": float(np.max(np.abs(prof_closed.volume_fraction - prof_quad.volume_fraction))),
        "dvel": float(np.max(np.abs(prof_closed.velocity[ok] - prof_quad.velocity[ok]))),
    }


def _timed(func):
    start = time.perf_counter()
    out = func()
    return time.perf_counter() - start, out


def run(quick: bool = False) -> str:
    """Measure, print the tables, write ``results/average.png``; return Markdown."""
    rng = np.random.default_rng(0)
    n, n_sample, n_frame = (3000, 1, 10) if quick else (14_400, 4, 46)
    traj = _scene(rng, n, n_sample, n_frame)
    ps = n * n_sample
    rows = []
    profiles = {}
    for kind in ("paper", "annulus"):
        t, prof = _timed(lambda k=kind: average(traj, k, z_center=1.5e-3, progress=False))
        region = make_roi(GEOMETRY, kind, z_center=1.5e-3)
        t_base, base = _timed(lambda r=region: _centre_binning(traj, r))
        t_spin, _ = _timed(lambda r=region: spin_partial(traj, r, Sequence.bipolar()))
        in_roi = int(np.sum(prof.n_contributions > 0))
        rows.append([f"average(), {kind} (with spin-resolved columns)", fmt(t), fmt(ps / t),
                     f"{in_roi} voxels"])
        rows.append([f"  of which spin-resolved sums, {kind}", fmt(t_spin), fmt(ps / t_spin), ""])
        rows.append([f"centre binning (baseline), {kind}", fmt(t_base), fmt(ps / t_base), ""])
        profiles[kind] = (prof, base, region)
    t_closed = best_time(lambda: average(traj, "annulus", z_center=1.5e-3, progress=False),
                         repeat=3, min_time=0.0)
    shells = _annulus_vs_quadrature(traj, profiles["annulus"][0], t_closed)
    shell_table = markdown_table(["annulus shells", "time (s)", "particle-samples/s"],
                                 shells["rows"], align="lrr")
    shell_note = (f"closed form {shells['speedup']:.0f}x faster, {fmt(shells['rate'])} "
                  f"particle-samples/s (target 5e5: "
                  f"{'met' if shells['rate'] >= 5e5 else 'NOT met'}); max |Δφ| over all "
                  f"{ps} spheres and voxels {fmt(shells['dphi'])} (the quadrature's own error at "
                  f"its default tol 1e-8; tests/geometry/test_volume.py: closed form within 2e-14 "
                  f"of mpmath), profiles: volume fraction {fmt(shells['dprof'])}, velocity "
                  f"{fmt(shells['dvel'])} m/s")
    prof, base, region = profiles["paper"]
    prod = _product_fraction(traj, region)
    exact = prof.volume_fraction
    near = prof.position < 4 * R
    acc = markdown_table(
        ["paper-bar volume fraction vs exact", "max abs error, all voxels",
         "max abs error, q < 2 d"],
        [["centre binning", fmt(np.max(np.abs(base - exact))),
          fmt(np.max(np.abs(base - exact)[near]))],
         ["product of slab fractions φx φq φz", fmt(np.max(np.abs(prod - exact))),
          fmt(np.max(np.abs(prod - exact)[near]))]], align="lrr")
    table = markdown_table(["method", "time (s)", "particle-samples/s", "ROI"], rows,
                           align="lrrr")
    note = (f"{n} particles x {n_sample} window(s) x {n_frame} frames; the ROI ('paper': "
            "1 mm x 1 mm bar on both sides; 'annulus': every particle) sets the work.")
    print(table, note, "", shell_table, shell_note, "", acc, sep="\n")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 3.2))
    mm = prof.position * 1e3
    ax.step(mm, base, where="mid", color="0.6", label="centre binning")
    ax.plot(mm, prod, "--", color="tab:orange", label="product φx φq φz")
    ax.plot(mm, exact, color="tab:blue", label="exact sphere-box")
    ax.plot(profiles["annulus"][0].position * 1e3, profiles["annulus"][0].volume_fraction,
            color="tab:green", lw=0.8, label="exact, annulus")
    ax.set_xlim(0, 3)
    ax.set_xlabel("distance from the inner wall (mm)")
    ax.set_ylabel("volume fraction")
    ax.legend(fontsize=7)
    image = save_figure(fig, "average.png")
    return "\n\n".join(["## Direct averaging", "Baseline measured in the same run.", table,
                        note, shell_table, shell_note + ".", acc, f"![average]({image.name})"])


if __name__ == "__main__":  # pragma: no cover
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    run(quick=parser.parse_args().quick)
