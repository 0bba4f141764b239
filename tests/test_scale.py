"""granmri_core.scale: chunked (map-reduce) simulation and averaging of files, serially and on Dask.

Truths: the in-memory :func:`simulate` and :func:`average` on the whole data set (the
chunked results must equal them to rounding, 1e-12 of the largest value); for the file larger
than the workers' memory, the imposed shear profile and the independent volume fractions of
the direct average (sphere-box overlaps) against the simulated s0 (ball-slab-bar volumes).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import socket
import subprocess
import sys
import time

import h5py
import numpy as np
import pandas as pd
import pytest

from granmri_core.cli import main
from granmri_core.dem.average import average
from granmri_core.dem.settings import AverageOptions
from granmri_core.errors import InputError
from granmri_core.formats.hdf5 import (
    Geometry,
    Trajectories,
    read_signal,
    read_trajectories,
    trajectory_info,
    write_trajectories,
)
from granmri_core.geometry.roi import make_roi, voxel_volumes
from granmri_core.scale import (
    ChunkOptions,
    average_file,
    chunk_grid,
    run_average,
    run_simulation,
    simulate_file,
)
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.settings import SimulationOptions
from granmri_core.simulation.simulate import simulate

COUETTE = Geometry("couette", inner_radius=0.016, outer_radius=0.02365)
R = 3e-4
FRAMES = np.arange(46) * 1e-4  # 0.1 ms over the 4.5 ms of the default bipolar sequence
REL = 1e-12
MEMORY_LIMIT = 300e6  # per worker, bytes
#: Every cluster of these tests binds free ports only: two test runs on one machine (or a
#: user's own cluster on 8786/8787) must not collide. (dashboard_address=None alone still
#: starts the scheduler's HTTP server on 8787, and on a busy 8787 distributed warns, which
#: fails a strict run: give it port 0, without the dashboard.)
PORTS = {"host": "127.0.0.1", "scheduler_port": 0, "dashboard_address": None,
         "worker_dashboard_address": None,
         "scheduler_kwargs": {"dashboard": False, "dashboard_address": "127.0.0.1:0"}}


def _shear(r):
    return 0.041 * np.exp(-(r - COUETTE.inner_radius) / 1.5e-3)


def _couette_scene(rng, n=150, n_sample=3):
    """Sheared spheres, most of them in or across the paper bar (x ~ 0, both sides)."""
    r = rng.uniform(0.0163, 0.0233, (n_sample, n))
    th0 = np.where(rng.random((n_sample, n)) < 0.5, 0.5, -0.5) * np.pi + rng.normal(0, 0.03,
                                                                                   (n_sample, n))
    z = rng.uniform(0.6e-3, 2.4e-3, (n_sample, n))
    speed = _shear(r) + rng.normal(0, 2e-3, r.shape)
    th = th0[:, None] + (speed / r)[:, None] * FRAMES[None, :, None]
    zz = np.broadcast_to(z[:, None], th.shape)
    pos = np.stack([r[:, None] * np.cos(th), r[:, None] * np.sin(th), zz], -1)
    om0 = rng.normal(0, 200.0, (n_sample, 1, n, 3))
    om = om0 + rng.normal(0, 20.0, (n_sample, FRAMES.size, n, 3))  # varies frame to frame
    fixed = np.zeros(n, bool)
    fixed[:5] = True
    return Trajectories(time=np.tile(FRAMES, (n_sample, 1)), position=pos, omega=om,
                        radius=rng.uniform(0.8, 1.0, n) * R, geometry=COUETTE, fixed=fixed)


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    path = tmp_path_factory.mktemp("scale") / "scene.h5"
    return write_trajectories(path, _couette_scene(np.random.default_rng(11)))


@pytest.fixture(scope="module")
def client():
    distributed = pytest.importorskip("distributed")
    import cloudpickle

    # the helpers below run on the workers: ship them by value (workers need not import tests)
    cloudpickle.register_pickle_by_value(sys.modules[__name__])
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  memory_limit=MEMORY_LIMIT, **PORTS) as cluster, \
            distributed.Client(cluster) as cl:
        # load the science code once, so that memory baselines below are after imports
        cl.run(lambda: __import__("granmri_core.scale"))
        yield cl
    cloudpickle.unregister_pickle_by_value(sys.modules[__name__])


def _same(got, want, rel=REL):
    got, want = np.asarray(got), np.asarray(want)
    scale = np.nanmax(np.abs(want))
    assert np.array_equal(np.isnan(got), np.isnan(want))
    assert np.nanmax(np.abs(got - want)) <= rel * scale, np.nanmax(np.abs(got - want)) / scale


def _same_signals(got, want):
    for case, sig in want.items():
        _same(got[case].signal, sig.signal)
        _same(got[case].s0, sig.s0)
        assert got[case].attrs["n_particle_samples"] == sig.attrs["n_particle_samples"]
        assert got[case].attrs["noise_sigma"] == pytest.approx(sig.attrs["noise_sigma"], rel=REL)


def _same_profiles(got, want):
    for name in ("n_eff", "n_contributions", "volume_fraction", "volume_fraction_fixed",
                 "velocity", "velocity_err", "variance", "variance_err", "omega_y_mean",
                 "omega_z_mean", "omega_variance", "omega_variance_err", "rotational_variance"):
        _same(getattr(got, name), getattr(want, name))
    assert list(got.flag) == list(want.flag)
    assert got.settings["n_sample"] == want.settings["n_sample"]


# ----------------------------------------------------------------------------- on the cluster
@pytest.mark.parametrize("options", [
    {},                                                   # exact, continuous time
    {"time_model": "paper", "omega_model": "left", "faces": "volume", "snr": 30.0, "rng": 4},
    {"method": "satellites", "n_satellites": 24, "rng": 7, "snr": 50.0},
], ids=["exact", "exact-paper-time-noise", "satellites-noise"])
def test_simulate_on_cluster_equals_in_memory_for_every_case(scene, client, options):
    want = simulate(read_trajectories(scene), case="all", **options)
    # 3 samples x 150 particles in 9 chunks: sample and particle boundaries both cut
    got = simulate_file(scene, case="all", chunk_samples=1, chunk_particles=64, client=client,
                        **options)
    _same_signals(got, want)
    assert "9 chunk(s)" in got["both"].attrs["computation"]
    if "snr" in options:  # noise drawn once, after the reduction: sigma from the merged s0
        assert got["both"].attrs["noise_sigma"] == pytest.approx(
            got["both"].s0.max() / options["snr"], rel=1e-15)


def test_average_on_cluster_equals_in_memory(scene, client):
    traj = read_trajectories(scene)
    for kwargs in ({}, {"roi": "annulus", "voxel_size": 0.5e-3, "include_fixed": True}):
        want = average(traj, **kwargs)
        got = average_file(scene, chunk_samples=2, chunk_particles=50, client=client, **kwargs)
        _same_profiles(got, want)
        assert got.settings["n_fixed"] == 5
        assert got.settings.get("bar_z_center_m") == want.settings.get("bar_z_center_m")


def test_a_task_error_reaches_the_caller_as_input_error(scene, client):
    long = Sequence.bipolar(delta=2e-3, Delta=5e-3)  # ends at 7 ms: frames cover 4.5 ms
    with pytest.raises(InputError, match=r"time = 'sample 0 spans 0.0045 s': expected frames "
                       r"covering the gradient waveform \(>= 0.007 s\)"):
        simulate_file(scene, long, client=client, chunk_samples=1,
                      roi=make_roi(COUETTE, "paper", z_center=1.5e-3))


def _status_kb(key: str) -> int:
    with open("/proc/self/status", encoding="ascii") as fh:
        return next(int(line.split()[1]) for line in fh if line.startswith(key + ":"))


def _reset_peak_rss() -> int:
    """Reset this process's peak RSS (Linux clear_refs 5); return the current RSS, bytes.

    (Not ru_maxrss: a spawned worker inherits its parent's high-water mark across fork+exec.)
    """
    with open("/proc/self/clear_refs", "w", encoding="ascii") as fh:
        fh.write("5")
    return _status_kb("VmRSS") * 1024


def _peak_rss() -> int:
    """Peak RSS since the last reset (VmHWM), bytes: exact, not sampled."""
    return _status_kb("VmHWM") * 1024


def _big_file(path, n_sample, n_particle, seed=0):
    """A trajectory file written sample by sample (never whole in memory), uncompressed."""
    rng = np.random.default_rng(seed)
    r = rng.uniform(0.0163, 0.0233, n_particle)
    shape = (n_sample, FRAMES.size, n_particle, 3)
    with h5py.File(path, "w", rdcc_nbytes=2**26) as h5:  # whole chunks cached: fast writes
        h5.attrs.update({"granmri_kind": "dem_trajectories", "schema_version": 1,
                         **COUETTE.to_attrs()})
        h5.create_dataset("time", data=np.tile(FRAMES, (n_sample, 1))).attrs["units"] = "s"
        chunks = (1, FRAMES.size, min(n_particle, 4096), 3)
        pos = h5.create_dataset("position", shape, "f8", chunks=chunks)
        om = h5.create_dataset("omega", shape, "f8", chunks=chunks)
        pos.attrs["units"], om.attrs["units"] = "m", "rad/s"
        spin = rng.normal(0, 20.0, (FRAMES.size, n_particle, 3))
        for s in range(n_sample):
            th = (rng.uniform(0, 2 * np.pi, n_particle)[None]
                  + (_shear(r) / r)[None] * FRAMES[:, None])
            z = np.broadcast_to(rng.uniform(0, 3e-3, n_particle), th.shape)
            pos[s] = np.stack([r * np.cos(th), r * np.sin(th), z], -1)
            om[s] = spin[:, rng.permutation(n_particle)]
        h5.create_dataset("radius", data=np.full(n_particle, R)).attrs["units"] = "m"
    return path


@pytest.mark.skipif(not os.path.exists("/proc/self/clear_refs"),
                    reason="exact peak RSS needs Linux /proc/self/clear_refs")
def test_file_twice_the_worker_memory_limit_runs_in_bounded_memory(tmp_path, client):
    path = _big_file(tmp_path / "big.h5", 11, 25_000)
    size = os.path.getsize(path)
    assert size > 2 * MEMORY_LIMIT  # ~600 MB against 300 MB per worker
    info = trajectory_info(path)
    chunk = 16 * 2**20
    assert len(chunk_grid(info, chunk_bytes=chunk)) >= 13  # sample chunks split by particles
    pids = client.run(os.getpid)
    base = client.run(_reset_peak_rss)
    roi = make_roi(COUETTE, "paper", z_center=1.5e-3)
    profile = average_file(path, roi=roi, chunk_bytes=chunk, client=client)
    sig = simulate_file(path, roi=roi, chunk_bytes=chunk, client=client)
    peak = client.run(_peak_rss)
    # no worker restarted (same processes); none reached the 80 % pause threshold (so none
    # paused: distributed's monitor samples the same RSS), and each grew by about a chunk,
    # while the file is twice a worker's limit
    assert client.run(os.getpid) == pids
    assert set(client.run(lambda dask_worker: dask_worker.status.name).values()) == {"running"}
    for addr in pids:
        assert peak[addr] < 0.8 * MEMORY_LIMIT, (addr, peak[addr] / 1e6)
        assert peak[addr] - base[addr] < 4 * chunk, (addr, base[addr] / 1e6, peak[addr] / 1e6)
    # independent truths: the imposed shear, and the direct average's sphere-box volumes
    # against the simulation's ball-slab-bar volumes (different code, same exact volumes)
    gap = COUETTE.outer_radius - COUETTE.inner_radius
    ok = (profile.flag == "ok") & (profile.position > 2 * R) & (profile.position < gap - 2 * R)
    want = _shear(COUETTE.inner_radius + profile.position[ok])  # within the sphere's spread
    assert np.all(np.abs(profile.velocity[ok] - want) < 0.1 * want)
    vp = 4.0 / 3.0 * math.pi * R**3
    expected_s0 = profile.volume_fraction * voxel_volumes(roi) * info["n_sample"] / vp
    np.testing.assert_allclose(sig.s0, expected_s0, rtol=1e-6, atol=1e-6 * sig.s0.max())


# ----------------------------------------------------------------------------- local schedulers
@pytest.mark.parametrize("scheduler", [None, "synchronous", "threads"])
def test_serial_and_local_schedulers_equal_in_memory(scene, scheduler):
    if scheduler is not None:
        pytest.importorskip("dask")
    traj = read_trajectories(scene)
    want = simulate(traj, case="all", roi="annulus", voxel_size=0.5e-3)
    got = simulate_file(scene, case="all", roi="annulus", voxel_size=0.5e-3, chunk_samples=2,
                        chunk_particles=100, scheduler=scheduler, n_workers=2)
    _same_signals(got, want)
    _same_profiles(average_file(scene, chunk_samples=1, scheduler=scheduler), average(traj))


def test_processes_scheduler(scene):
    pytest.importorskip("dask")
    want = average(read_trajectories(scene), roi="annulus")
    got = average_file(scene, roi="annulus", chunk_particles=60, scheduler="processes",
                       n_workers=1)
    _same_profiles(got, want)
    assert "Dask scheduler processes" in got.settings["computation"]


def test_default_chunks_bound_the_bytes_per_chunk():
    info = {"n_sample": 10, "n_frame": 46, "n_particle": 40_000, "has_velocity": True}
    per_sample = 46 * 40_000 * 3 * 8 * 3  # 132 MB: one sample exceeds the budget
    grid = chunk_grid(info, chunk_bytes=64 * 2**20)
    assert all((s.stop - s.start) * (p.stop - p.start) * per_sample / 40_000 <= 64 * 2**20
               for s, p in grid)
    assert grid[0][1] == slice(0, 16384)  # whole HDF5 chunks of 4096 particles
    covered = np.zeros((10, 40_000), int)
    for s, p in grid:
        covered[s, p] += 1
    assert np.all(covered == 1)
    small = dict(info, n_particle=1000)  # 3 samples fit: particles are not split
    assert chunk_grid(small, chunk_samples=3) == [(slice(s, min(s + 3, 10)), slice(0, 1000))
                                                  for s in range(0, 10, 3)]
    # an explicit sample count still keeps the budget, by splitting particles
    assert all(p.stop - p.start <= 64 * 2**20 // (3 * per_sample // 40_000)
               for _, p in chunk_grid(info, chunk_samples=3))


@pytest.mark.parametrize("kwargs, match", [
    ({"chunk_samples": 0}, "chunk_samples"), ({"chunk_particles": 2.5}, "chunk_particles"),
    ({"chunk_bytes": -1}, "chunk_bytes"), ({"scheduler": "bogus"}, "scheduler"),
    ({"scheduler": "threads", "client": object()}, "scheduler"),
    ({"method": "magic"}, "method"), ({"roi": "box"}, "roi"),
])
def test_bad_arguments_raise_before_any_chunk_is_read(scene, kwargs, match):
    with pytest.raises(InputError, match=match):
        simulate_file(scene, **kwargs)


def test_average_file_bad_arguments(scene):
    with pytest.raises(InputError, match="tol"):
        average_file(scene, tol=1.0)
    with pytest.raises(InputError, match="path"):
        average_file(123)
    with pytest.raises(InputError, match=r"particles = slice\(300"):
        read_trajectories(scene, particles=slice(300, 400))
    with pytest.raises(InputError, match="particles"):
        read_trajectories(scene, particles=[1, 2])
    part = read_trajectories(scene, samples=slice(1, 2), particles=slice(10, 20))
    whole = read_trajectories(scene)
    np.testing.assert_array_equal(part.position, whole.position[1:2, :, 10:20])
    np.testing.assert_array_equal(part.radius, whole.radius[10:20])
    np.testing.assert_array_equal(part.fixed, whole.fixed[10:20])


def test_chunk_options_is_a_frozen_record_checked_once():
    c = ChunkOptions(chunk_samples=3.0, chunk_bytes=2**20)
    with pytest.raises(dataclasses.FrozenInstanceError):
        c.chunk_samples = 4
    checked = c.checked()
    assert checked.chunk_samples == 3 and type(checked.chunk_samples) is int
    assert checked.checked() is checked and c.chunk_samples == 3.0  # c itself is unchanged
    assert checked == ChunkOptions(chunk_samples=3, chunk_bytes=2**20)
    info = {"n_sample": 10, "n_frame": 46, "n_particle": 1000, "has_velocity": False}
    assert c.grid(info) == chunk_grid(info, chunk_samples=3, chunk_bytes=2**20)


@pytest.mark.parametrize("kwargs, match", [
    ({"chunk_samples": 0}, "chunk_samples"), ({"chunk_particles": 2.5}, "chunk_particles"),
    ({"chunk_bytes": -1}, "chunk_bytes"), ({"scheduler": "bogus"}, "scheduler"),
    ({"scheduler": " "}, "scheduler"), ({"scheduler": "threads", "client": object()}, "scheduler"),
    ({"n_workers": 0}, "n_workers"), ({"connect_timeout": 0.0}, "connect_timeout"),
])
def test_chunk_options_checked_refuses(kwargs, match):
    with pytest.raises(InputError, match=match):
        ChunkOptions(**kwargs).checked()


def test_records_are_checked_before_the_file_is_opened(tmp_path, scene):
    missing = tmp_path / "missing.h5"
    with pytest.raises(InputError, match="method"):
        run_simulation(missing, SimulationOptions(method="magic"))
    with pytest.raises(InputError, match="chunk_samples"):
        run_average(missing, None, ChunkOptions(chunk_samples=0))
    with pytest.raises(InputError, match="tol"):
        run_average(missing, AverageOptions(tol=1.0))
    with pytest.raises(InputError, match="options"):
        run_simulation(scene, {"case": "all"})
    with pytest.raises(InputError, match="chunking"):
        run_average(scene, None, {"chunk_samples": 1})
    with pytest.raises(InputError, match="roi"):  # against the file's geometry, before chunks
        run_average(scene, AverageOptions(roi="box"))


def test_the_record_path_equals_the_keywords(scene):
    chunking = ChunkOptions(chunk_samples=1, chunk_particles=64, progress=False)
    got = run_simulation(scene, SimulationOptions(case="all", snr=20.0, faces="volume"),
                         chunking, rng=3)
    want = simulate_file(scene, case="all", snr=20.0, faces="volume", rng=3, chunk_samples=1,
                         chunk_particles=64, progress=False)
    assert got.keys() == want.keys()
    for case, sig in want.items():
        np.testing.assert_array_equal(got[case].signal, sig.signal)
        np.testing.assert_array_equal(got[case].s0, sig.s0)
        np.testing.assert_equal(got[case].attrs, sig.attrs)
    got = run_average(scene, AverageOptions(roi="annulus", include_fixed=True),
                      ChunkOptions(chunk_particles=60, progress=False))
    want = average_file(scene, roi="annulus", include_fixed=True, chunk_particles=60,
                        progress=False)
    _same_profiles(got, want)
    np.testing.assert_array_equal(got.kappa2, want.kappa2)
    np.testing.assert_equal(got.settings, want.settings)


def test_without_dask_the_core_imports_and_a_scheduler_is_refused(scene, monkeypatch):
    code = ("import sys, granmri_core, granmri_core.scale, granmri_core.cli; "
            "from granmri_core.cli import build_parser; build_parser(); "
            "assert 'dask' not in sys.modules and 'distributed' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)
    monkeypatch.setitem(sys.modules, "dask", None)  # import dask now raises ImportError
    with pytest.raises(InputError, match=r"granmri\[dask\]"):
        simulate_file(scene, scheduler="threads")


# ----------------------------------------------------------------------------- CLI
def test_cli_simulate_on_a_scheduler_address(scene, client, tmp_path, capsys):
    out = tmp_path / "sig.h5"
    address = client.scheduler.address
    assert main(["simulate", str(scene), "-o", str(out), "--scheduler", address,
                 "--chunk-samples", "1", "--chunk-particles", "64", "--snr", "40",
                 "--seed", "3"]) == 0
    assert "wrote" in capsys.readouterr().out
    sig = read_signal(out)
    want = simulate(read_trajectories(scene), snr=40.0, rng=3)
    _same_signals({"both": sig}, {"both": want})
    assert "9 chunk(s)" in sig.attrs["computation"]


def test_cli_average_with_threads(scene, tmp_path, capsys):
    pytest.importorskip("dask")
    out = tmp_path / "dem.csv"
    assert main(["average", str(scene), "-o", str(out), "--scheduler", "threads",
                 "--chunk-samples", "2", "--chunk-particles", "64"]) == 0
    got = pd.read_csv(out)
    want = average(read_trajectories(scene)).to_dataframe()
    for col in ("velocity_mm_per_s", "variance_mm2_per_s2", "volume_fraction"):
        _same(got[col], want[col], rel=1e-9)  # the CSV keeps 10 significant digits


@pytest.mark.parametrize("extra, match", [
    (["--chunk-samples", "0"], "--chunk-samples"), (["--chunk-particles", "x"], "--chunk-part"),
    (["--scheduler", "nowhere"], "scheduler"),
])
def test_cli_scale_flags_bad_input(scene, tmp_path, capsys, extra, match):
    for cmd, out in (("simulate", tmp_path / "x.h5"), ("average", tmp_path / "x.csv")):
        assert main([cmd, str(scene), "-o", str(out), *extra]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and match in err
        assert not out.exists()


# ----------------------------------------------------------------------------- ports, timeouts
def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@contextlib.contextmanager
def _held(*ports):
    """Listen on ``ports`` where free (as another suite's cluster would)."""
    with contextlib.ExitStack() as stack:
        for port in ports:
            sock = stack.enter_context(socket.socket())
            with contextlib.suppress(OSError):
                sock.bind(("127.0.0.1", port))
                sock.listen()
        yield


def _ports(info) -> set[int]:
    return {int(info["address"].rsplit(":", 1)[1]), *info.get("services", {}).values()}


def test_clusters_bind_free_ports_so_two_runs_do_not_collide(client):
    distributed = pytest.importorskip("distributed")
    ports = [_ports(client.scheduler_info())]
    local = {"n_workers": 1, "processes": False, "protocol": "tcp", **PORTS}
    with _held(8786, 8787), distributed.LocalCluster(**local) as one, \
            distributed.LocalCluster(**local) as two:
        ports += [_ports(one.scheduler.identity()), _ports(two.scheduler.identity())]
    assert all(8786 not in p and 8787 not in p for p in ports), ports
    assert not (ports[0] & ports[1] or ports[1] & ports[2] or ports[0] & ports[2]), ports


@pytest.mark.parametrize("api", ["python", "cli"])
def test_an_unreachable_scheduler_fails_fast_in_one_line(scene, tmp_path, capsys, api):
    pytest.importorskip("distributed")
    address = f"tcp://127.0.0.1:{_free_port()}"  # nobody listens there
    t0 = time.monotonic()
    if api == "python":
        with pytest.raises(InputError, match=r"scheduler = 'tcp://127.0.0.1:\d+': expected a "
                           r"reachable Dask scheduler address \(Timed out .* after 0.5 s\)"):
            average_file(scene, scheduler=address, connect_timeout=0.5)
    else:
        out = tmp_path / "dem.csv"
        assert main(["average", str(scene), "-o", str(out), "--scheduler", address,
                     "--scheduler-timeout", "0.5"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "reachable Dask scheduler" in err, err
        assert not out.exists()
    assert time.monotonic() - t0 < 10.0  # not distributed's 30 s


@pytest.mark.parametrize("timeout", [0, -1.0, float("inf"), "5", True])
def test_bad_connect_timeout(scene, timeout):
    with pytest.raises(InputError, match="connect_timeout"):
        average_file(scene, scheduler="tcp://127.0.0.1:1", connect_timeout=timeout)
