"""Simulated acquisition: exact sphere integrals against the paper's satellites.

Scene (paper-sized): 30 samples x 1000 spheres (R = 0.22 mm) in the region of
interest, 46 frames at 0.1 ms, 64 gradient amplitudes, the three cases, 127 um
voxels. The spheres shear like the paper's Couette flow near the inner wall:
v_x = U exp(-y / 3d) plus fluctuations, omega_z = -dv_x/dy / 2 plus 30 rad/s
fluctuations, and both change linearly in time during encoding (accelerations
~2 m/s^2, 1e4 rad/s^2), so the trajectories are not straight lines. A box
geometry (the whole box is the ROI) makes every voxel integral exact, so the
reference is exact: the exact method at quad_tol = 1e-14.

Errors are the RMS over voxels and amplitudes of |S - S_ref| divided by the
largest s0 (the fullest voxel holds 1.0). For satellites they split into
Monte Carlo (against ``time_model="paper"``, the exact N -> infinity limit of
the satellites' own discretisation) and the paper's first-order time step
(the paper limit against the reference, deterministic).

The paper bar's x/z faces (the one approximate part of the exact method) are
measured on a Couette scene: exact against 20000 satellites, with the satellites'
own Monte Carlo spread (two seeds) removed, and the annulus ROI as a control.

The exact faces are also timed against a baseline tree (default ``main``, see
:func:`benchmarks._common.baseline_tree`) in the same run, on the same 30-sample Couette
scene, with wall and CPU time and the largest difference of the signals.

Run alone with ``python -m benchmarks.simulate [--quick] [--baseline REF] [--faces-only]``
(``--faces-only``: just the exact-faces timing against the baseline).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from granmri_core.formats.hdf5 import Geometry, Trajectories
from granmri_core.geometry.roi import rotate_about_z
from granmri_core.simulation.simulate import simulate

from ._common import against_baseline, best_time, fmt, markdown_table, pyplot, save_figure

__all__ = ["run", "shear_scene", "couette_scene", "face_timings"]

RADIUS = 0.22e-3
N_SAMPLES, N_PARTICLES = 30, 1000
SATELLITES = (100, 500, 3500, 20000)
SPEED_TARGET, WALL_TARGET = 1000.0, 2.0
FACE_TARGET = 1.0  # s, the paper ROI with exact faces (issue 14)


def _motion(rng, n_s, n_p, y, t, u_wall=0.041):
    """Shear-like velocities and angular velocities, linear in time: (n_s, F, n_p, 3) each."""
    lam = 3 * 2 * RADIUS
    v0 = np.zeros((n_s, n_p, 3))
    v0[..., 0] = u_wall * np.exp(-y / lam) + rng.normal(0, 0.004, (n_s, n_p))
    v0[..., 1:] = rng.normal(0, 0.002, (n_s, n_p, 2))
    acc = rng.normal(0, 2.0, (n_s, n_p, 3))
    w0 = rng.normal(0, 30.0, (n_s, n_p, 3))
    w0[..., 2] += 0.5 * u_wall / lam * np.exp(-y / lam)
    alpha = rng.normal(0, 1e4, (n_s, n_p, 3))
    tt = t[None, :, None, None]
    disp = v0[:, None] * tt + 0.5 * acc[:, None] * tt**2  # exact integral of v
    return disp, w0[:, None] + alpha[:, None] * tt


def shear_scene(n_samples=N_SAMPLES, n_particles=N_PARTICLES, seed=0) -> Trajectories:
    """The paper-sized box scene (whole box = ROI, profile along y)."""
    rng = np.random.default_rng(seed)
    size = np.array([1e-3, 7.65e-3, 1e-3])
    t = np.arange(46) * 1e-4
    x0 = rng.uniform(0, 1, (n_samples, n_particles, 3)) * size
    x0[..., 1] = rng.uniform(RADIUS, size[1] - RADIUS, (n_samples, n_particles))
    disp, omega = _motion(rng, n_samples, n_particles, x0[..., 1], t)
    return Trajectories(time=np.broadcast_to(t, (n_samples, 46)).copy(),
                        position=x0[:, None] + disp, omega=omega,
                        radius=np.full(n_particles, RADIUS),
                        geometry=Geometry("box", box_min=(0, 0, 0), box_max=tuple(size)))


def couette_scene(n_samples=1, n_particles=N_PARTICLES, seed=1) -> Trajectories:
    """Spheres around both paper bars of the Couette cell (half each side)."""
    rng = np.random.default_rng(seed)
    ri, ro = 16e-3, 23.65e-3
    t = np.arange(46) * 1e-4
    reach = 0.5e-3 + RADIUS
    x = rng.uniform(-reach, reach, (n_samples, n_particles))
    z = rng.uniform(-reach, reach, (n_samples, n_particles))
    gap = rng.uniform(RADIUS, ro - ri - RADIUS, (n_samples, n_particles))
    disp, omega = _motion(rng, n_samples, n_particles, gap, t)
    canon = np.stack([x, -(ri + gap), z], axis=-1)[:, None] + disp  # bar at azimuth -90 deg
    beta = np.where(np.arange(n_particles) % 2 == 0, 0.0, math.pi)[None, None, :]
    return Trajectories(time=np.broadcast_to(t, (n_samples, 46)).copy(),
                        position=rotate_about_z(canon, beta), omega=rotate_about_z(omega, beta),
                        radius=np.full(n_particles, RADIUS),
                        geometry=Geometry("couette", inner_radius=ri, outer_radius=ro))


def _err(sig: dict, ref: dict) -> float:
    """RMS over cases, voxels and p of |S - S_ref|, relative to the largest s0."""
    num = np.mean([np.mean(np.abs(sig[c].signal - ref[c].signal) ** 2) for c in ref])
    return float(np.sqrt(num) / max(ref[c].s0.max() for c in ref))


def _subset(traj: Trajectories, n: int) -> Trajectories:
    return Trajectories(time=traj.time[:n], position=traj.position[:n], omega=traj.omega[:n],
                        radius=traj.radius, geometry=traj.geometry)


def _satellite_rows(quick: bool, traj, limit):
    """Time and error of the satellites; large N on a subset of samples, scaled."""
    rows = []
    budget = {100: N_SAMPLES, 500: N_SAMPLES, 3500: 3, 20000: 1}
    if quick:
        budget = {100: 3, 500: 2, 3500: 1, 20000: 1}
    for n_sat in SATELLITES:
        m = budget[n_sat]
        sub = traj if m == traj.n_sample else _subset(traj, m)
        lim_m = limit if m == traj.n_sample else simulate(sub, case="all", time_model="paper")
        if quick and n_sat == 20000:
            sub = Trajectories(time=sub.time, position=sub.position[:, :, :200],
                               omega=sub.omega[:, :, :200], radius=sub.radius[:200],
                               geometry=sub.geometry)
            lim_m = simulate(sub, case="all", time_model="paper")
        start = time.perf_counter()
        sat = simulate(sub, case="all", method="satellites", n_satellites=n_sat, rng=n_sat)
        elapsed = time.perf_counter() - start
        rows_m = sub.n_sample * sub.n_particle
        scale = math.sqrt(rows_m / (N_SAMPLES * N_PARTICLES))  # MC error of the full-scene sum
        mc = _err(sat, lim_m) * scale
        rows.append({"method": f"satellites N={n_sat}", "n": n_sat,
                     "time": elapsed * N_SAMPLES * N_PARTICLES / rows_m,
                     "measured_on": f"{sub.n_sample} x {sub.n_particle}",
                     "mc": mc, "extrapolated": rows_m < N_SAMPLES * N_PARTICLES})
    return rows


def _face_rows(quick: bool):
    """The paper bar's x/z faces: exact and volume-weighted against satellites; timing."""
    n_sat = 5000 if quick else 10000
    traj = couette_scene(1, 300 if quick else N_PARTICLES)
    full = couette_scene(3 if quick else N_SAMPLES, N_PARTICLES, seed=2)
    out = []
    for roi, faces in (("paper", "exact"), ("paper", "volume"), ("annulus", "exact")):
        exact = simulate(traj, case="all", roi=roi, time_model="paper", faces=faces)
        a = simulate(traj, case="all", roi=roi, method="satellites", n_satellites=n_sat, rng=1)
        b = simulate(traj, case="all", roi=roi, method="satellites", n_satellites=n_sat, rng=2)
        spread = _err(a, b) / math.sqrt(2)  # one satellite run's own Monte Carlo error
        total = _err(a, exact)
        # the approximation's share, and its expected size on the full 30-sample scene
        excess = math.sqrt(max(total**2 - spread**2, 0.0))
        rows_1 = exact["both"].attrs["n_particle_samples"]
        start = time.perf_counter()
        sig = simulate(full, case="all", roi=roi, faces=faces)
        elapsed = (time.perf_counter() - start) * N_SAMPLES / full.n_sample
        rows_full = sig["both"].attrs["n_particle_samples"] * N_SAMPLES / full.n_sample
        out.append({"roi": roi, "faces": faces, "n_sat": n_sat, "rows": rows_1, "total": total,
                    "mc": spread, "excess": excess,
                    "excess_full": excess * math.sqrt(rows_1 / rows_full),
                    "time": elapsed, "rows_full": int(rows_full)})
    return out


def face_timings(path: str, quick: int = 0) -> None:
    """Time the paper ROI with exact faces on the Couette scene; save times and signals.

    Importable by a subprocess of another tree (:func:`benchmarks._common.run_in_tree`).
    """
    full = couette_scene(3 if quick else N_SAMPLES, N_PARTICLES, seed=2)
    wall = cpu = math.inf
    sig = None
    for _ in range(2):
        t0, c0 = time.perf_counter(), time.process_time()
        sig = simulate(full, case="all", roi="paper", faces="exact")
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    np.savez(path, wall=wall, cpu=cpu, n_sample=full.n_sample,
             **{f"signal_{c}": sig[c].signal for c in sig})


def _face_baseline(quick: bool, baseline: str | None) -> dict:
    """Exact faces of this tree against ``baseline``'s, timed in the same run."""
    new, old, used = against_baseline("benchmarks.simulate.face_timings", quick, baseline)
    out = {"baseline": used, "new": new, "old": old,
           "scale": N_SAMPLES / float(new["n_sample"])}
    if old is not None:
        keys = [k for k in new if k.startswith("signal_")]
        out["diff"] = max(float(np.max(np.abs(new[k] - old[k])) / np.max(np.abs(old[k])))
                          for k in keys)
    return out


def _face_baseline_table(fb: dict) -> str:
    rows = []
    for label, src in ((f"baseline `{fb['baseline']}`", fb["old"]), ("this tree", fb["new"])):
        if src is None:
            continue
        wall, cpu = float(src["wall"]) * fb["scale"], float(src["cpu"]) * fb["scale"]
        rows.append([label, fmt(wall), fmt(cpu),
                     "yes" if wall <= FACE_TARGET else "no"])
    table = markdown_table(["paper ROI, exact faces, 30 x 1000 Couette scene", "wall (s)",
                            "CPU (s)", f"<= {FACE_TARGET:g} s (wall)"], rows, align="lrrc")
    if "diff" in fb:
        table += (f"\n\nLargest |ΔS| against the baseline, relative to its largest |S|: "
                  f"{fmt(fb['diff'])}.")
    return table


def _plot(sat_rows, exact_err, bias, exact_time):
    plt = pyplot()
    fig, ax = plt.subplots(1, 2, figsize=(11, 4))
    n = np.array([r["n"] for r in sat_rows], float)
    mc = np.array([r["mc"] for r in sat_rows])
    ax[0].loglog(n, mc, "o-", label="satellites: Monte Carlo (vs exact N→∞ limit)")
    ax[0].loglog(n, np.hypot(mc, bias), "s--", label="satellites: total (vs continuous exact)")
    ax[0].loglog(n, mc[0] * np.sqrt(n[0] / n), "k:", lw=0.8, label="N^-1/2")
    ax[0].axhline(bias, color="C3", lw=0.8, label="paper time-step bias")
    ax[0].axhline(max(exact_err, 1e-16), color="C2", lw=1.2, label="exact method")
    ax[0].set(xlabel="satellites per sphere N", ylabel="RMS error / max s0",
              title="error, paper-sized scene (3 cases)")
    ax[0].legend(fontsize=7)
    t = np.array([r["time"] for r in sat_rows])
    ax[1].loglog(t, np.hypot(mc, bias), "s--", label="satellites")
    ax[1].loglog([exact_time], [max(exact_err, 1e-16)], "g*", ms=12, label="exact")
    for r, ti, e in zip(sat_rows, t, np.hypot(mc, bias), strict=True):
        ax[1].annotate(f"N={r['n']}", (ti, e), fontsize=7)
    ax[1].set(xlabel="wall time for the whole scene (s)", ylabel="RMS error / max s0",
              title="error against time")
    ax[1].legend(fontsize=7)
    return save_figure(fig, "simulate.png")


def run(quick: bool = False, baseline: str | None = "main") -> str:
    """Measure, print the tables, write ``results/simulate.png``; return a Markdown section.

    ``baseline``: git revision whose exact faces are timed in the same run (None: skip).
    """
    n_s = 3 if quick else N_SAMPLES
    traj = shear_scene(n_s)
    ref = simulate(traj, case="all", quad_tol=1e-14)
    exact_time = best_time(lambda: simulate(traj, case="all"), repeat=3, min_time=0.0)
    exact_time *= N_SAMPLES / n_s
    exact = simulate(traj, case="all")
    limit = simulate(traj, case="all", time_model="paper")
    scale = math.sqrt(n_s / N_SAMPLES)
    exact_err = _err(exact, ref) * scale  # quadrature error; scaled like a random error
    bias = _err(limit, ref)  # deterministic: relative error independent of the size
    n_cut = int(np.mean([np.count_nonzero(s.s0) for s in exact.values()]))
    sat_rows = _satellite_rows(quick, traj, limit)
    t3500 = next(r["time"] for r in sat_rows if r["n"] == 3500)
    err3500 = math.hypot(next(r["mc"] for r in sat_rows if r["n"] == 3500), bias)
    speedup = t3500 / exact_time
    table_rows = [["exact (default, auto nodes, tol 1e-10)", "30 x 1000" if not quick else
                   f"{n_s} x 1000 (scaled)", fmt(exact_time), "1", fmt(exact_err), "-", "-"]]
    for r in sat_rows:
        total = math.hypot(r["mc"], bias)
        table_rows.append([r["method"], r["measured_on"] + (" (scaled)" if r["extrapolated"]
                                                            else ""),
                           fmt(r["time"]), f"{r['time'] / exact_time:.0f}", fmt(total),
                           fmt(r["mc"]), fmt(bias)])
    table = markdown_table(["method", "measured on (samples x spheres)", "time, whole scene (s)",
                            "x exact", "error vs reference", "Monte Carlo part",
                            "time-step part"], table_rows, align="llrrrrr")
    faces = _face_rows(quick)
    face_table = markdown_table(
        ["ROI, faces", "exact vs satellites (1 sample)", "satellite MC", "excess",
         "excess, 30-sample scene", "time, 30-sample scene (s)"],
        [[f"{f['roi']}, {f['faces']}", fmt(f["total"]), fmt(f["mc"]), fmt(f["excess"]),
          fmt(f["excess_full"]), fmt(f["time"])] for f in faces], align="lrrrrr")
    verdict = (f"exact vs 3500 satellites: {speedup:.0f}x faster (target "
               f"{SPEED_TARGET:.0f}x: {'met' if speedup >= SPEED_TARGET else 'NOT met'}), "
               f"error {fmt(exact_err)} vs {fmt(err3500)} "
               f"({'smaller' if exact_err < err3500 else 'NOT smaller'}); whole scene "
               f"{exact_time:.2f} s (target {WALL_TARGET:g} s: "
               f"{'met' if exact_time <= WALL_TARGET else 'NOT met'})")
    by = {(f["roi"], f["faces"]): f for f in faces}
    t_exact, t_volume = by[("paper", "exact")]["time"], by[("paper", "volume")]["time"]
    verdict_faces = (f"paper ROI (Couette, 85 % of the spheres cut by a bar face): exact faces "
                     f"{t_exact:.2f} s (target {FACE_TARGET:g} s: "
                     f"{'met' if t_exact <= FACE_TARGET else 'NOT met'}), volume-weighted faces "
                     f"{t_volume:.2f} s with error "
                     f"{fmt(by[('paper', 'volume')]['excess_full'])} on the 30-sample scene")
    image = _plot(sat_rows, exact_err, bias, exact_time)
    face_base = _face_baseline_table(_face_baseline(quick, baseline))
    print(table)
    print()
    print(face_table)
    print()
    print(face_base)
    print()
    print(verdict)
    print(verdict_faces)
    return "\n".join([
        "## Simulated acquisition: exact sphere integrals against satellites",
        "",
        f"Paper-sized scene: {N_SAMPLES} samples x {N_PARTICLES} spheres (R = 0.22 mm) in the "
        "ROI, 46 frames, 64 amplitudes, 3 cases, 127 um voxels "
        f"({n_cut} non-empty); shear flow with accelerating translation and rotation. "
        "Reference: the exact method at quad_tol = 1e-14 (box ROI: every voxel integral "
        "exact). Error: RMS of |S - S_ref| over cases, voxels and p, divided by the largest "
        "s0. Rows marked *scaled* were measured on fewer samples: time scaled by the number "
        "of particle-samples, Monte Carlo error by its square root; the time-step part is the "
        "exact limit of the satellites' own discretisation (Eq. 18 steps, first-order phase "
        "sum) against the reference. Wall times on this 2-core machine shared with other "
        "jobs (best of 3 for the exact method).",
        "",
        table,
        "",
        verdict + ".",
        "",
        "Paper bar x/z faces (Couette scene, spheres around both bars, 85 % of them cut by a "
        "face). Accuracy on one sample (~1000 particle-samples): exact method and satellites "
        f"(N = {faces[0]['n_sat']}, two seeds) both with the paper's time discretisation, so "
        "that only Monte Carlo and the face treatment differ; *excess* is what remains after "
        "removing the satellites' own Monte-Carlo spread, scaled to the 30-sample scene as a "
        "random error. The annulus ROI has no faces (control; its residual is the planar "
        "treatment of the cylindrical shells). Time: the whole 30-sample, 3-case scene "
        "(measured on a few samples and scaled in quick mode):",
        "",
        face_table,
        "",
        verdict_faces + ".",
        "",
        "Exact faces against the baseline tree, timed in the same run (best of 2; in quick "
        "mode measured on 3 samples and scaled):",
        "",
        face_base,
        "",
        f"![error against N and time]({image})",
        "",
    ])


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m benchmarks.simulate")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--baseline", default="main",
                        help="git revision timed alongside for the exact faces ('' to skip)")
    parser.add_argument("--faces-only", action="store_true",
                        help="only the exact-faces timing against the baseline (issue 14)")
    args = parser.parse_args()
    if args.faces_only:
        print(_face_baseline_table(_face_baseline(args.quick, args.baseline or None)))
    else:
        run(args.quick, baseline=args.baseline or None)
