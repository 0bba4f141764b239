"""Peers: granmri's exact and satellite methods on one scene, and other simulators if installed.

Scene: 300 spheres (R = 0.22 mm) in a box (the whole box is the region of interest, so
every voxel integral of the exact method is exact), one sample, 46 frames, the default
bipolar sequence with 64 amplitudes, the rotation case (every sphere spins with its own
constant angular velocity, ~30 rad/s fluctuations on a 50 rad/s mean spin). Truth: the
exact method at ``quad_tol = 1e-14``. Rows: the exact method at its default tolerance and
the satellites with 3500 points per sphere (the paper's count), time (best of 3, wall),
isochromat-encodings per second (spheres x points x amplitudes / time; the exact method
is counted with the satellites' 3500 points, the work it replaces) and the RMS error of
S over voxels and amplitudes relative to the largest s0.

Peer simulators (optional, never CI dependencies): ``cmrsim`` (``pip install cmrsim``,
TensorFlow; its ``PhaseTracking`` / Bloch modules) and ``MRzeroCore`` (``pip install
MRzeroCore``, PyTorch). This module only detects them: an adapter that feeds them the same
satellite points (``granmri_core.simulation.simulate._satellite_points``) and motion is not
written yet, so an installed peer is reported as such and skipped; a missing one is skipped
with a one-line note.

Run alone with ``python -m benchmarks.peers [--quick]``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import math
import time

import numpy as np

from granmri_core.formats.hdf5 import Geometry, Trajectories
from granmri_core.simulation.simulate import simulate

from ._common import fmt, markdown_table

__all__ = ["run", "peer_scene", "PEERS"]

RADIUS = 0.22e-3
N_SPHERES, N_POINTS = 300, 3500
#: (display name, import name, how to install)
PEERS = (("cmrsim", "cmrsim", "`pip install cmrsim`, needs TensorFlow"),
         ("MRzeroCore", "MRzeroCore", "`pip install MRzeroCore`, needs PyTorch"))


def peer_scene(n_spheres: int = N_SPHERES, seed: int = 0) -> Trajectories:
    """Spinning spheres at rest in a box (rotation case); randomness from ``seed`` only."""
    rng = np.random.default_rng(seed)
    size = np.array([1e-3, 2.54e-3, 1e-3])
    t = np.arange(46) * 1e-4
    x0 = RADIUS + rng.uniform(0, 1, (1, n_spheres, 3)) * (size - 2 * RADIUS)
    omega = rng.normal(0, 30.0, (1, n_spheres, 3))
    omega[..., 2] += 50.0
    return Trajectories(time=t[None].copy(), position=np.repeat(x0[:, None], t.size, axis=1),
                        omega=np.repeat(omega[:, None], t.size, axis=1),
                        radius=np.full(n_spheres, RADIUS),
                        geometry=Geometry("box", box_min=(0, 0, 0), box_max=tuple(size)))


def _best(func, repeat=3):
    best, out = math.inf, None
    for _ in range(repeat):
        start = time.perf_counter()
        out = func()
        best = min(best, time.perf_counter() - start)
    return best, out


def _err(sig, ref) -> float:
    return float(np.sqrt(np.mean(np.abs(sig.signal - ref.signal) ** 2)) / ref.s0.max())


def _peer_status() -> list[tuple[str, str]]:
    out = []
    for name, module, install in PEERS:
        if importlib.util.find_spec(module) is None:
            out.append((name, f"not installed ({install}): skipped"))
            continue
        try:
            version = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            version = "?"
        out.append((name, f"{version} installed, but no adapter in this tree yet: skipped"))
    return out


def run(quick: bool = False) -> str:
    """Measure granmri's rows, report the peers' status; return a Markdown section."""
    n_spheres = 100 if quick else N_SPHERES
    traj = peer_scene(n_spheres)
    truth = simulate(traj, case="rotation", quad_tol=1e-14)
    n_amp = truth.signal.shape[-1]
    rows = []
    for label, kwargs in (("granmri exact (default tol)", {}),
                          (f"granmri satellites N={N_POINTS}",
                           {"method": "satellites", "n_satellites": N_POINTS, "rng": 1})):
        elapsed, sig = _best(lambda kw=kwargs: simulate(traj, case="rotation", **kw))
        rate = n_spheres * N_POINTS * n_amp / elapsed
        rows.append([label, fmt(elapsed), fmt(rate), fmt(_err(sig, truth))])
    table = markdown_table(["method", "time (s)", "isochromat-encodings/s",
                            "error vs truth (RMS / max s0)"], rows, align="lrrr")
    notes = [f"- {name}: {status}" for name, status in _peer_status()]
    print(table)
    print("\n".join(notes))
    return "\n".join([
        "## Peers",
        "",
        f"{n_spheres} spinning spheres x {N_POINTS} points, {n_amp} amplitudes, one sample; "
        "truth: the exact method at quad_tol = 1e-14. Wall times, best of 3.",
        "",
        table,
        "",
        *notes,
        "",
    ])


if __name__ == "__main__":  # pragma: no cover
    parser = argparse.ArgumentParser(prog="python -m benchmarks.peers")
    parser.add_argument("--quick", action="store_true")
    run(parser.parse_args().quick)
