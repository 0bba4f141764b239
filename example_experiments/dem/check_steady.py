#!/usr/bin/env python3
"""Steadiness check for a DEM scene directory written by make_dem_scenes.py.

For every encoding window (window_NNN.dump.gz) it prints the mean tangential velocity of the free
spheres in radial bins 0.5 d wide measured from the inner cylinder (r - Ri), the bulk solid
fraction, and (if stress.txt is there) the mean vertical stress and pressure over the window, then
compares the first and second halves of the windows bin by bin.

Tangential velocity per sphere is the Eq. 15 displacement velocity over the whole window,
u_theta = r_mean * (theta_end - theta_start) / T, with theta unwrapped; positive = counter-
clockwise seen from +z (the inner wall's sense). The solid fraction uses the exact sphere-slab
volume pi*(R^2*eta - eta^3/3) with the radial direction treated as locally flat (error ~ R/r).

    python check_steady.py /work/dem_runs/d060_U41_mu05 [--ri 0.016 --ro 0.02365 --nbins 10]

numpy and pandas only; reads the dumps, writes nothing.
"""
from __future__ import annotations

import argparse
import glob
import gzip
import json
import os
import sys

import numpy as np
import pandas as pd

COLS = ["id", "type", "x", "y", "z", "vx", "vy", "vz", "wx", "wy", "wz", "radius"]


def read_dump(path: str):
    """Return (frames, box_z) with frames of shape (nframe, natom, 12), rows sorted by id."""
    df = pd.read_csv(path, sep=r"\s+", header=None, names=COLS, comment="I", engine="c")
    # header values (timestep, atom count, box bounds) parse as short rows -> NaN in 'radius'
    hdr = df["radius"].isna().to_numpy()
    data = df.loc[~hdr].to_numpy(dtype=float)
    # per frame: step, n, xlo xhi, ylo yhi, zlo zhi
    hvals = df.loc[hdr, ["id", "type"]].to_numpy(dtype=float)
    nframe = len(hvals) // 5
    natom = int(hvals[1, 0])
    frames = data.reshape(nframe, natom, len(COLS))
    zb = hvals.reshape(nframe, 5, 2)[:, 4, :]
    return frames, zb


def _slab_volume(R, a, b):
    """Volume of spheres of radius R (centred at 0) between planes a < b (arrays broadcast)."""
    lo = np.clip(a, -R, R)
    hi = np.clip(b, -R, R)

    def f(e):
        return np.pi * (R * R * e - e ** 3 / 3.0)

    return f(hi) - f(lo)


def analyse_window(path):
    """Frames, z box bounds, free-sphere mask, unwrapped angle travelled and mean radius."""
    frames, zb = read_dump(path)
    free = frames[0, :, 1] == 1
    # unwrap frame to frame (a sphere moves far less than pi in 100 us)
    th = np.arctan2(frames[:, free, 3], frames[:, free, 2])
    dth = (np.diff(th, axis=0) + np.pi) % (2 * np.pi) - np.pi
    rm = np.hypot(frames[:, free, 2], frames[:, free, 3]).mean(axis=0)
    return frames, zb, free, dth.sum(axis=0), rm


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scene_dir")
    ap.add_argument("--ri", type=float, default=None,
                    help="inner radius (m); default from provenance or 0.016")
    ap.add_argument("--ro", type=float, default=None,
                    help="outer radius (m); default from provenance or 0.02365")
    ap.add_argument("--d", type=float, default=None,
                    help="mean diameter (m); default from provenance/dump")
    ap.add_argument("--dout", type=float, default=None,
                    help="frame interval (s); default from provenance or 1e-4")
    ap.add_argument("--nbins", type=int, default=10, help="number of 0.5 d bins to print")
    ap.add_argument("--start", type=float, default=1.0,
                    help="first bin edge, distance of sphere centres from the inner cylinder in d "
                         "(1.0 = surface of the glued layer, the closest a free centre can get "
                         "is ~1.5 d)")
    ap.add_argument("--max-windows", type=int, default=None)
    args = ap.parse_args(argv)

    prov = {}
    pp = os.path.join(args.scene_dir, "provenance.json")
    if os.path.exists(pp):
        with open(pp) as fh:
            prov = json.load(fh).get("parameters", {})
    ri = args.ri or float(prov.get("Ri", 0.016))
    ro = args.ro or float(prov.get("Ro", 0.02365))
    dout = args.dout or float(prov.get("dout", 1e-4))
    files = sorted(glob.glob(os.path.join(args.scene_dir, "window_*.dump.gz")))
    if args.max_windows:
        files = files[: args.max_windows]
    if not files:
        sys.exit(f"no window_*.dump.gz in {args.scene_dir}")

    stress = None
    sp = os.path.join(args.scene_dir, "stress.txt")
    if os.path.exists(sp):
        stress = np.loadtxt(sp, comments="#")

    profiles, phis, rows = [], [], []
    for path in files:
        frames, zb, free, dtheta, rm = analyse_window(path)
        rad = frames[0, free, 11]
        d = args.d or float(prov.get("d", 2 * rad.mean()))
        T = (frames.shape[0] - 1) * dout
        ut = rm * dtheta / T
        edges = ri + d * (args.start + 0.5 * np.arange(args.nbins + 1))
        idx = np.digitize(rm, edges) - 1
        prof = np.array([ut[idx == k].mean() if np.any(idx == k) else np.nan
                         for k in range(args.nbins)])
        cnt = np.array([np.sum(idx == k) for k in range(args.nbins)])
        # bulk solid fraction between Ri+3d and Ro-3d, averaged over frames, all spheres counted
        a, b = ri + 3 * d, ro - 3 * d
        ph = []
        for fr, (zlo, zhi) in zip(frames, zb, strict=True):
            r = np.hypot(fr[:, 2], fr[:, 3])
            R = fr[:, 11]
            vol = _slab_volume(R, a - r, b - r).sum()
            ph.append(vol / (np.pi * (b * b - a * a) * (zhi - zlo)))
        phi_b = float(np.mean(ph))
        profiles.append(prof)
        phis.append(phi_b)
        szz = p = np.nan
        if stress is not None:
            # stress rows are at multiples of dout in shear time; match by the window's
            # box-time span
            with gzip.open(path, "rt") as fh:
                fh.readline()
                s0 = int(fh.readline())
            s1 = s0 + int(round(T / float(prov.get("dt", 2e-6))))
            sel = (stress[:, 0] >= s0) & (stress[:, 0] <= s1)
            if sel.any():
                szz, p = stress[sel, 5].mean(), stress[sel, 6].mean()
        rows.append((os.path.basename(path), prof, cnt, phi_b, szz, p))

    U = float(prov.get("vwall", np.nan))
    print(f"scene {args.scene_dir}: Ri={ri} Ro={ro} d={d:.3g} m, wall speed U={U} m/s, "
          f"{len(files)} windows")
    print("u_theta (mm/s, Eq.15 over the window) of free spheres in 0.5 d bins of centre "
          "distance r - Ri (in d);")
    print("phi_bulk = solid fraction for Ri+3d < r < Ro-3d; szz, P = window-mean vertical "
          "stress / pressure (Pa)")
    bins = (f"{args.start + 0.5 * k:.1f}-{args.start + 0.5 * (k + 1):.1f}d"[:9].rjust(9)
            for k in range(args.nbins))
    hdr = "window            " + " ".join(bins)
    print(hdr + "  phi_bulk   szz     P")
    for name, prof, _cnt, phi_b, szz, p in rows:
        print(f"{name:18s}" + " ".join(f"{1e3*v:9.2f}" for v in prof)
              + f"  {phi_b:.4f} {szz:6.0f} {p:6.0f}")
    print("spheres/bin       " + " ".join(f"{c:9d}" for c in rows[0][2]))
    P = np.array(profiles)
    n = len(P)
    if n >= 4:
        h = n // 2
        m1, m2 = P[:h].mean(0), P[h:].mean(0)
        s = P.std(0, ddof=1) / np.sqrt(h)
        print(f"mean first {h}      " + " ".join(f"{1e3*v:9.2f}" for v in m1)
              + f"  {np.mean(phis[:h]):.4f}")
        print(f"mean last {n-h}       " + " ".join(f"{1e3*v:9.2f}" for v in m2)
              + f"  {np.mean(phis[h:]):.4f}")
        print("(last-first)/se   " + " ".join(f"{v:9.2f}" for v in (m2 - m1) / (s * np.sqrt(2))))
        print("window-to-window sd" + " ".join(f"{1e3*v:9.2f}" for v in P.std(0, ddof=1)))


if __name__ == "__main__":
    main()
