"""``granmri compare``: one experiment against the bundled scenes, and where the time goes.

Experiment: a synthetic one made from the bundled d060 trimmed trajectories through the paper
ROI (1 mm x 1 mm bars, 127 um voxels over the whole gap, 64 gradient steps, Delta 3 ms,
SNR 150). Scenes: every bundled scene folder (d060, d044 and the rolling-friction runs when
shipped), trimmed trajectories. Measured in one run:

- :func:`granmri_core.compare` with the decomposition (simulate like the experiment, direct
  MRI-consistent average, process both sides twice-decomposed), wall time split into
  simulate / average / process per scene;
- baseline: the same without the decomposition (``decompose=False``: no average, no
  <omega^2>), what scoring velocity, kappa2 and kurtosis alone costs.

Run alone with ``python -m benchmarks.compare [--quick]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np

from granmri_core.compare import compare
from granmri_core.formats.hdf5 import read_trajectories, write_signal
from granmri_core.geometry.roi import make_roi, particle_z_range
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.simulate import simulate

from ._common import fmt, markdown_table, pyplot, save_figure

__all__ = ["run"]

EXAMPLES = Path(__file__).resolve().parents[1] / "example_experiments"


def _experiment(path: Path, n_voxel: int | None, n_steps: int) -> None:
    traj = read_trajectories(EXAMPLES / "d060_U41_mu05" / "trajectories_trimmed.h5")
    roi = make_roi(traj.geometry, "paper", 127e-6, z_range=particle_z_range(traj.position))
    if n_voxel is not None:
        roi = dataclasses.replace(roi, edges=roi.edges[: n_voxel + 1])
    seq = Sequence.bipolar(delta=1e-3, Delta=3e-3, g_max=0.34, n_steps=n_steps)
    exp = simulate(traj, seq, roi=roi, snr=150.0, rng=7)
    exp.attrs["source"] = "experiment"
    exp.attrs.pop("case", None)
    write_signal(path, exp)


def run(quick: bool = False) -> str:
    """Measure, print the table, write ``results/compare.png``; return Markdown."""
    scenes = sorted(p for p in EXAMPLES.iterdir()
                    if p.is_dir() and (p / "trajectories_trimmed.h5").is_file())
    if quick:
        scenes = scenes[:2]
    with tempfile.TemporaryDirectory() as tmp:
        exp = Path(tmp) / "experiment.h5"
        _experiment(exp, 24 if quick else None, 32 if quick else 64)
        t0 = time.perf_counter()
        full = compare(exp, scenes, rng=1, progress=False)
        t_full = time.perf_counter() - t0
        t0 = time.perf_counter()
        base = compare(exp, scenes, rng=1, decompose=False, progress=False)
        t_base = time.perf_counter() - t0
        n_voxel = full.position.size
    rows = []
    for s in sorted(full.scenes, key=lambda s: s.name):
        t = s.timings_s
        rows.append([s.name, s.rank, fmt(s.total_chi2_dof), fmt(t["simulate"]),
                     fmt(t["average"]), fmt(t["process"]),
                     fmt(t["simulate"] + t["average"] + t["process"])])
    tt = full.timings_s
    rows.append(["**all scenes** (compare, with <omega^2>)", "", "", fmt(tt["simulate"]),
                 fmt(tt["average"]), fmt(tt["process"]), fmt(t_full)])
    bt = base.timings_s
    rows.append(["baseline: decompose=False (no average, no <omega^2>)", "", "",
                 fmt(bt["simulate"]), fmt(bt["average"]), fmt(bt["process"]), fmt(t_base)])
    table = markdown_table(["scene", "rank", "total chi²/dof", "simulate (s)", "average (s)",
                            "process (s)", "wall (s)"], rows, align="lrrrrrr")
    split = {k: 100 * tt[k] / t_full for k in ("simulate", "average", "process")}
    note = (f"{len(scenes)} scenes x {n_voxel} voxels (paper ROI), trimmed trajectories; "
            f"the wall time of 'all scenes' includes the experiment's own processing and I/O. "
            f"Split: simulate {split['simulate']:.0f} %, average {split['average']:.0f} %, "
            f"process {split['process']:.0f} %. Ranking: "
            + ", ".join(f"{s.rank}. {s.name}" for s in full.scenes) + ".")
    print(table, note, sep="\n")
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.5, 3.0))
    names = [s.name for s in sorted(full.scenes, key=lambda s: s.name)]
    left = np.zeros(len(names))
    for k, color in (("simulate", "tab:blue"), ("average", "tab:orange"),
                     ("process", "tab:green")):
        vals = np.array([s.timings_s[k] for s in sorted(full.scenes, key=lambda s: s.name)])
        ax.barh(names, vals, left=left, color=color, label=k)
        left += vals
    ax.set_xlabel("wall time per scene (s)")
    ax.legend(fontsize=7)
    image = save_figure(fig, "compare.png")
    return "\n\n".join(["## Compare a DEM run with an experiment", "Baseline measured in the "
                        "same run.", table, note, f"![compare]({image.name})"])


if __name__ == "__main__":  # pragma: no cover
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    run(quick=parser.parse_args().quick)
