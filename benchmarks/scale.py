"""Scale-out: chunked simulation and averaging of trajectory files, serially and on Dask.

Measured in one run (files uncompressed, in a temporary directory):

- time of :func:`granmri_core.scale.simulate_file` (exact method, all three cases) and
  :func:`~granmri_core.scale.average_file`, serial chunk by chunk, against particles x
  samples on the idealised box scene (every particle in the ROI, so the work is every
  particle-sample): the log-log slope shows it is linear;
- serial against 2 Dask workers on the largest of those files: the local ``threads``
  scheduler and a ``distributed.LocalCluster`` of 2 processes x 1 thread (start-up timed
  apart), results checked against the serial ones;
- peak memory (exact peak RSS of a fresh process: Linux ``VmHWM``) of the chunked path on a
  Couette file many times the chunk budget, against the in-memory path
  (``read_trajectories`` + ``simulate`` / ``average``) as the baseline, and the RSS of
  the imports alone.

Run alone with ``python -m benchmarks.scale [--quick]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import numpy as np

from granmri_core.formats.hdf5 import Geometry, write_trajectories
from granmri_core.scale import average_file, simulate_file
from granmri_core.simulation.synth import idealised_scene

from ._common import fmt, markdown_table, pyplot, save_figure

__all__ = ["run"]

COUETTE = Geometry("couette", inner_radius=0.016, outer_radius=0.02365)
FRAMES = np.arange(46) * 1e-4
R = 3e-4


def _box_file(directory: Path, n_particle: int, n_sample: int) -> Path:
    traj = idealised_scene(n_particles=n_particle, variance=5e-6, omega_var=500.0,
                           n_samples=n_sample, rng=n_particle + n_sample)
    return write_trajectories(directory / f"box_{n_particle}x{n_sample}.h5", traj,
                              compression=None)


def _couette_file(path: Path, n_sample: int, n_particle: int, seed: int = 0) -> Path:
    """A sheared Couette bed written sample by sample (the benchmark never holds it whole)."""
    import h5py

    rng = np.random.default_rng(seed)
    r = rng.uniform(0.0163, 0.0233, n_particle)
    speed = 0.041 * np.exp(-(r - COUETTE.inner_radius) / 1.5e-3)
    shape = (n_sample, FRAMES.size, n_particle, 3)
    with h5py.File(path, "w", rdcc_nbytes=2**26) as h5:
        h5.attrs.update({"granmri_kind": "dem_trajectories", "schema_version": 1,
                         **COUETTE.to_attrs()})
        h5.create_dataset("time", data=np.tile(FRAMES, (n_sample, 1))).attrs["units"] = "s"
        chunks = (1, FRAMES.size, min(n_particle, 4096), 3)
        pos = h5.create_dataset("position", shape, "f8", chunks=chunks)
        om = h5.create_dataset("omega", shape, "f8", chunks=chunks)
        pos.attrs["units"], om.attrs["units"] = "m", "rad/s"
        spin = rng.normal(0, 20.0, (FRAMES.size, n_particle, 3))
        for s in range(n_sample):
            th = rng.uniform(0, 2 * np.pi, n_particle)[None] + (speed / r)[None] * FRAMES[:, None]
            z = np.broadcast_to(rng.uniform(0, 3e-3, n_particle), th.shape)
            pos[s] = np.stack([r * np.cos(th), r * np.sin(th), z], -1)
            om[s] = spin[:, rng.permutation(n_particle)]
        h5.create_dataset("radius", data=np.full(n_particle, R)).attrs["units"] = "m"
    return path


def _timed(func):
    start = time.perf_counter()
    out = func()
    return time.perf_counter() - start, out


def _best(func, repeat: int):
    best, out = math.inf, None
    for _ in range(repeat):
        t, out = _timed(func)
        best = min(best, t)
    return best, out


def _rel_diff(a, b) -> float:
    return max(float(np.max(np.abs(a[c].signal - b[c].signal)) / np.max(np.abs(b[c].signal)))
               for c in b)


# --------------------------------------------------------------------------- peak memory
_PEAK_CODE = textwrap.dedent("""
    import json, resource, sys
    import numpy as np
    from granmri_core.formats.hdf5 import Geometry, read_trajectories
    from granmri_core.geometry.roi import make_roi
    from granmri_core.scale import average_file, simulate_file
    from granmri_core.simulation.simulate import simulate
    from granmri_core.dem.average import average

    def peak():
        try:  # this process's own peak RSS (ru_maxrss may include the parent's at fork)
            with open("/proc/self/status") as fh:
                return next(int(l.split()[1]) for l in fh if l.startswith("VmHWM:")) * 1024
        except OSError:
            return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024

    mode, path, chunk = sys.argv[1], sys.argv[2], int(sys.argv[3])
    roi = make_roi(Geometry("couette", inner_radius=0.016, outer_radius=0.02365), "paper",
                   z_center=1.5e-3)
    if mode == "simulate_file":
        simulate_file(path, roi=roi, chunk_bytes=chunk, progress=False)
    elif mode == "average_file":
        average_file(path, roi=roi, chunk_bytes=chunk, progress=False)
    elif mode == "in-memory simulate":
        simulate(read_trajectories(path), roi=roi, progress=False)
    elif mode == "in-memory average":
        average(read_trajectories(path), roi=roi, progress=False)
    print(json.dumps({"peak": peak()}))
""")


def _peak_rss(mode: str, path: Path, chunk: int) -> float:
    out = subprocess.run([sys.executable, "-c", _PEAK_CODE, mode, str(path), str(chunk)],
                         capture_output=True, text=True, check=True, timeout=900,
                         env=dict(os.environ, PYTHONWARNINGS="ignore"))
    return json.loads(out.stdout.strip().splitlines()[-1])["peak"]


# --------------------------------------------------------------------------- Dask
def _spin(seconds: float) -> int:
    count, end = 0, time.perf_counter() + seconds
    while time.perf_counter() < end:
        count += 1
    return count


def _free_cores(seconds: float = 0.5) -> float:
    """Work done by 2 busy processes at once over 1 alone: the cores this run really has."""
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(2) as pool:
        solo = pool.submit(_spin, seconds).result()
        pair = [f.result() for f in [pool.submit(_spin, seconds) for _ in range(2)]]
    return sum(pair) / solo


def _dask_rows(path: Path, serial_sim, serial_t: float, repeat: int):
    """Threads scheduler and a 2-process LocalCluster against the serial run."""
    try:
        import distributed  # noqa: F401
    except ImportError:
        return [["Dask (not installed: pip install 'granmri[dask]')", "", "", ""]], {}
    from distributed import Client, LocalCluster

    rows, times = [], {"serial": serial_t}
    t, sim = _best(lambda: simulate_file(path, case="all", scheduler="threads", n_workers=2,
                                         progress=False), repeat)
    times["threads (2)"] = t
    rows.append(["Dask threads, 2 workers", fmt(t), fmt(serial_t / t),
                 fmt(_rel_diff(sim, serial_sim))])
    t_start = time.perf_counter()
    # free ports only (dashboard_address=None alone still binds 8787 for the HTTP server)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      scheduler_port=0, dashboard_address=None,
                      scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"}
                      ) as cluster, Client(cluster) as client:
        t_start = time.perf_counter() - t_start
        simulate_file(path, client=client, chunk_samples=1, progress=False)  # warm the workers
        t, sim = _best(lambda: simulate_file(path, case="all", client=client, progress=False),
                       repeat)
    times["LocalCluster (2 proc)"] = t
    rows.append(["distributed LocalCluster, 2 processes x 1 thread", fmt(t), fmt(serial_t / t),
                 fmt(_rel_diff(sim, serial_sim))])
    rows.append(["(LocalCluster start-up, once)", fmt(t_start), "", ""])
    return rows, times


# --------------------------------------------------------------------------- run
def run(quick: bool = False) -> str:
    """Measure, print the tables, write ``results/scale.png``; return Markdown."""
    if quick:
        sizes = [(250, 1), (500, 1), (250, 2), (500, 2), (1000, 2)]
        mem_shape, chunk, repeat = (4, 6000), 4 * 2**20, 1
    else:
        sizes = [(1000, 2), (2000, 2), (1000, 4), (2000, 4), (4000, 4), (4000, 8), (8000, 8)]
        mem_shape, chunk, repeat = (12, 20000), 32 * 2**20, 3
    with tempfile.TemporaryDirectory(prefix="granmri-bench-scale-") as tmp:
        tmp = Path(tmp)
        lin_rows, n_ps, t_sim, t_avg = [], [], [], []
        for n_p, n_s in sizes:
            path = _box_file(tmp, n_p, n_s)
            ts, sim = _best(lambda p=path: simulate_file(p, case="all", progress=False), repeat)
            ta, _ = _best(lambda p=path: average_file(p, progress=False), repeat)
            ps = n_p * n_s
            n_ps.append(ps)
            t_sim.append(ts)
            t_avg.append(ta)
            lin_rows.append([str(n_p), str(n_s), str(ps), fmt(ts), fmt(1e6 * ts / ps), fmt(ta),
                             fmt(1e6 * ta / ps)])
        slope_sim = float(np.polyfit(np.log(n_ps), np.log(t_sim), 1)[0])
        slope_avg = float(np.polyfit(np.log(n_ps), np.log(t_avg), 1)[0])
        # time = fixed + marginal x particle-samples: the fit's worst residual says how linear
        fits = {}
        for name, t in (("simulate", t_sim), ("average", t_avg)):
            marginal, fixed = np.polyfit(n_ps, t, 1)
            resid = float(np.max(np.abs(np.polyval([marginal, fixed], n_ps) - t) / t))
            fits[name] = (marginal, fixed, resid)
        big = path  # the largest box file
        free = _free_cores()
        dask_rows, dask_times = _dask_rows(big, sim, t_sim[-1], repeat)
        par_rows = [["serial (chunk by chunk, this process)", fmt(t_sim[-1]), "1", "0"],
                    *dask_rows]

        mem_path = _couette_file(tmp / "big_couette.h5", *mem_shape)
        size = mem_path.stat().st_size
        imports = _peak_rss("imports only", mem_path, chunk)
        mem_rows, mem_plot = [], []
        for mode, budget in (("in-memory simulate", None), ("simulate_file", chunk),
                             ("simulate_file", chunk // 4), ("in-memory average", None),
                             ("average_file", chunk), ("average_file", chunk // 4)):
            peak = _peak_rss(mode, mem_path, budget or chunk)
            label = mode if budget is None else f"{mode}, chunk {budget / 2**20:.0f} MiB"
            mem_rows.append([label, fmt(peak / 1e6), fmt((peak - imports) / 1e6),
                             fmt(size / (budget or size))])
            mem_plot.append((label, peak / 1e6))

    lin = markdown_table(["particles", "samples", "particle-samples", "simulate (s)",
                          "µs / particle-sample", "average (s)", "µs / particle-sample"],
                         lin_rows, align="rrrrrrr")
    lin_note = ("Box scene, 46 frames, exact method, 3 cases, 64 gradient steps, default chunks. "
                "Fit time = fixed + marginal x particle-samples: " + "; ".join(
                    f"{k} {fmt(1e6 * m)} µs per particle-sample + {fmt(f)} s fixed, worst "
                    f"residual {100 * r:.0f} %" for k, (m, f, r) in fits.items())
                + f". Log-log slope: simulate {slope_sim:.2f}, average {slope_avg:.2f} "
                "(-> 1 once the fixed cost is small).")
    par = markdown_table(["run (largest file above, simulate, 3 cases)", "time (s)", "speed-up",
                          "max rel. diff vs serial"], par_rows, align="lrrr")
    par_note = (f"{os.cpu_count()} CPU(s) on this machine, of which {free:.2f} were free for "
                "this run (two busy processes against one, measured just before); the client, "
                "scheduler and workers share them. A speed-up needs free cores.")
    mem = markdown_table(["process (fresh, one run)", "peak RSS (MB)", "above imports (MB)",
                          "file / chunk"], mem_rows, align="lrrr")
    mem_note = (f"Couette file of {mem_shape[0]} samples x {mem_shape[1]} particles x 46 frames, "
                f"{size / 1e6:.0f} MB uncompressed; paper ROI; imports alone "
                f"{imports / 1e6:.0f} MB. Peak RSS is the process's exact high-water mark.")
    print(lin, lin_note, "", par, par_note, "", mem, mem_note, sep="\n")

    plt = pyplot()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    ax = axes[0]
    x = np.array(n_ps, float)
    for t, label, colour in ((t_sim, "simulate_file", "tab:blue"),
                             (t_avg, "average_file", "tab:green")):
        ax.loglog(x, t, "o", color=colour, label=label)
        coef = np.polyfit(np.log(x), np.log(t), 1)
        ax.loglog(x, np.exp(np.polyval(coef, np.log(x))), "-", color=colour, lw=0.8,
                  label=f"slope {coef[0]:.2f}")
    ax.xaxis.set_minor_formatter(plt.NullFormatter())  # decades only: minor labels overlap
    ax.set_xlabel("particle-samples")
    ax.set_ylabel("time (s)")
    ax.set_title("serial, chunk by chunk", fontsize=9)
    ax.legend(fontsize=7)
    ax = axes[1]
    if dask_times:
        names = list(dask_times)
        ax.bar(range(len(names)), [dask_times[n] for n in names], color="tab:blue")
        ax.set_xticks(range(len(names)), names, fontsize=7)
    ax.set_ylabel("time (s)")
    ax.set_title(f"simulate, {n_ps[-1]} particle-samples", fontsize=9)
    ax = axes[2]
    ax.barh(range(len(mem_plot)), [v for _, v in mem_plot], color="tab:orange")
    ax.set_yticks(range(len(mem_plot)), [k for k, _ in mem_plot], fontsize=7)
    ax.axvline(size / 1e6, color="k", ls="--", lw=0.8, label="file size")
    ax.axvline(imports / 1e6, color="0.5", ls=":", lw=0.8, label="imports")
    ax.set_xlabel("peak RSS (MB)")
    ax.legend(fontsize=7)
    image = save_figure(fig, "scale.png")
    return "\n\n".join(["## Scale-out (chunked map-reduce, Dask)",
                        "Baselines (in-memory path, serial run) measured in the same run.", lin,
                        lin_note, par, par_note, mem, mem_note, f"![scale]({image.name})"])


if __name__ == "__main__":  # pragma: no cover
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    run(quick=parser.parse_args().quick)
