"""Write the bad-input corpus ``tests/data/bad/`` and its good companions ``tests/data/good/``.

Run from anywhere: ``python tests/data/make_bad_corpus.py``. The output is deterministic (fixed
seeds, no timestamps in HDF5, zip, gzip or MATLAB headers), so re-running it leaves ``git
status`` clean. Every bad file is listed in ``bad/MANIFEST.json`` with the CLI command that
reads it, the Python API call that must refuse it, the field the error must name and a piece of
what the error must say was expected; ``tests/test_bad_inputs.py`` walks the manifest.

Command arguments use placeholders: ``{file}`` the corpus file, ``{good}`` the good-companion
directory, ``{out}`` an empty scratch directory for outputs (which must stay empty).

Unsorted or repeated p values, CRLF line ends and padded columns are *not* bad input (SPEC:
they must be survived); ``good/signal_awkward_p.h5`` is such a file and is tested separately.
"""

from __future__ import annotations

import gzip
import io
import json
import shutil
import struct
import zipfile
from pathlib import Path

import h5py
import numpy as np

HERE = Path(__file__).resolve().parent
BAD = HERE / "bad"
GOOD = HERE / "good"
MANIFEST = "MANIFEST.json"

ENTRIES: list[dict] = []

# --------------------------------------------------------------------------- commands
PROCESS = ["process", "{file}", "-o", "{out}/profile.csv"]
PROCESS_TRANS = ["process", "{good}/signal.h5", "-o", "{out}/profile.csv", "--translational",
                 "{file}"]
AVERAGE = ["average", "{file}", "-o", "{out}/dem.csv"]
BOX_ARGS = ["--geometry", "box", "--box-min-mm", "-1", "0", "-1", "--box-max-mm", "1", "2", "1"]
IMPORT_DUMP = ["import-dump", "{file}", "-o", "{out}/traj.h5", "--window-ms", "0.3"] + BOX_ARGS
IMPORT_SIGNAL = ["import-signal", "{file}", "-o", "{out}/signal.h5"]
DUMP_API = {"window_s": 3e-4, "geometry": {"kind": "box", "box_min": [-1e-3, 0.0, -1e-3],
                                           "box_max": [1e-3, 2e-3, 1e-3]}}


def entry(name: str, category: str, command: list[str], field: str, expected: str, api: str,
          why: str, api_kwargs: dict | None = None) -> None:
    """Record one corpus file (already written to BAD / name)."""
    assert (BAD / name).is_file(), name
    assert not any(e["file"] == name for e in ENTRIES), name
    ENTRIES.append({"file": name, "category": category, "command": command, "field": field,
                    "expected": expected, "api": api, "api_kwargs": api_kwargs or {},
                    "why": why})


# --------------------------------------------------------------------------- HDF5 helpers
def write_h5(path: Path, attrs: dict, datasets: dict) -> None:
    """An HDF5 file from attrs and ``{name: (data, attrs) | callable(h5, name)}``."""
    with h5py.File(path, "w", track_order=True) as h5:
        for key, value in attrs.items():
            h5.attrs[key] = value
        for name, spec in datasets.items():
            if callable(spec):
                spec(h5, name)
                continue
            data, dattrs = spec
            ds = h5.create_dataset(name, data=data, track_times=False)
            for key, value in dattrs.items():
                ds.attrs[key] = value


def good_signal() -> tuple[dict, dict]:
    """A small valid signal: 4 voxels, 12 p values, Gaussian attenuation with a velocity."""
    rng = np.random.default_rng(1)
    p = np.linspace(-300.0, 300.0, 12)
    v = np.array([0.02, 0.01, 0.005, 0.0])
    var = np.array([40e-6, 20e-6, 10e-6, 5e-6])
    sig = np.exp(1j * p[None] * v[:, None] - 0.5 * p[None] ** 2 * var[:, None])
    sig = sig + 1e-3 * (rng.normal(size=sig.shape) + 1j * rng.normal(size=sig.shape))
    attrs = {"granmri_kind": "pfg_signal", "schema_version": 1, "source": "simulation",
             "case": "both", "particle_radius_m": 3e-4}
    data = {"signal": (sig, {}), "p": (p, {"units": "s/m"}),
            "position": (np.array([0.25, 0.75, 1.25, 1.75]) * 1e-3, {"units": "m"}),
            "s0": (np.ones(4), {})}
    return attrs, data


def good_traj() -> tuple[dict, dict]:
    """A small valid box trajectory file: 2 samples x 3 frames x 8 particles."""
    rng = np.random.default_rng(2)
    n_s, n_f, n_p = 2, 3, 8
    time = np.arange(n_s)[:, None] * 0.01 + np.array([0.0, 1e-4, 2e-4])
    start = np.column_stack([rng.uniform(-5e-4, 5e-4, n_p), rng.uniform(2e-4, 1.8e-3, n_p),
                             rng.uniform(-5e-4, 5e-4, n_p)])
    vel = rng.normal(0, 0.01, (n_s, 1, n_p, 3))
    pos = start[None, None] + vel * (time - time[:, :1])[..., None, None]
    omega = rng.normal(0, 20.0, (n_s, n_f, n_p, 3))
    attrs = {"granmri_kind": "dem_trajectories", "schema_version": 1, "geometry": "box",
             "box_min_m": np.array([-1e-3, 0.0, -1e-3]), "box_max_m": np.array([1e-3, 2e-3, 1e-3])}

    def chunked(arr, units):
        def make(h5, name):
            ds = h5.create_dataset(name, data=arr, chunks=(1, n_f, n_p, 3), compression="gzip",
                                   shuffle=True, track_times=False)
            ds.attrs["units"] = units
        return make

    data = {"time": (time, {"units": "s"}), "position": chunked(pos, "m"),
            "omega": chunked(omega, "rad/s"),
            "velocity": chunked(np.broadcast_to(vel, pos.shape).copy(), "m/s"),
            "radius": (np.full(n_p, 1.5e-4), {"units": "m"}), "fixed": (np.zeros(n_p, bool), {})}
    return attrs, data


def variant(base, name, category, command, field, expected, api, why, *, attrs=None,
            drop_attrs=(), data=None, drop=()):
    """Write BAD/name as base (attrs, datasets) with changes, and record it."""
    a, d = (dict(x) for x in base())
    for key in drop_attrs:
        del a[key]
    a.update(attrs or {})
    for key in drop:
        del d[key]
    d.update(data or {})
    write_h5(BAD / name, a, d)
    entry(name, category, command, field, expected, api, why)


def lazy(shape, dtype, chunks=None, **dattrs):
    """A dataset declaring ``shape`` with no data written."""
    def make(h5, name):
        ds = h5.create_dataset(name, shape=shape, dtype=dtype, chunks=chunks, track_times=False)
        for key, value in dattrs.items():
            ds.attrs[key] = value
    return make


def h5_bytes(base) -> bytes:
    buf = io.BytesIO()
    a, d = base()
    with h5py.File(buf, "w", track_order=True) as h5:
        for key, value in a.items():
            h5.attrs[key] = value
        for name, spec in d.items():
            if callable(spec):
                spec(h5, name)
            else:
                ds = h5.create_dataset(name, data=spec[0], track_times=False)
                for key, value in spec[1].items():
                    ds.attrs[key] = value
    return buf.getvalue()


# --------------------------------------------------------------------------- signal files
def signal_files() -> None:
    cat, api = "signal-hdf5", "read_signal"

    def v(name, field, expected, why, **kw):
        variant(good_signal, name, cat, PROCESS, field, expected, api, why, **kw)

    raw = h5_bytes(good_signal)
    (BAD / "signal_truncated.h5").write_bytes(raw[: len(raw) // 2])
    entry("signal_truncated.h5", cat, PROCESS, "file", "HDF5", api, "first half of a valid file")
    (BAD / "signal_empty_file.h5").write_bytes(b"")
    entry("signal_empty_file.h5", cat, PROCESS, "file", "HDF5", api, "zero bytes")
    (BAD / "signal_not_hdf5.h5").write_text("position_mm,velocity\n0.1,2\n")
    entry("signal_not_hdf5.h5", cat, PROCESS, "file", "HDF5", api, "a CSV named .h5")
    corrupt = bytearray(raw)
    corrupt[0:8] = b"\x89HDF\r\n\x1a\x00"  # signature damaged in its last byte
    (BAD / "signal_bad_signature.h5").write_bytes(bytes(corrupt))
    entry("signal_bad_signature.h5", cat, PROCESS, "file", "HDF5", api,
          "HDF5 signature damaged")

    v("signal_wrong_kind.h5", "attrs.granmri_kind", "'pfg_signal'",
      "granmri_kind of a trajectory file", attrs={"granmri_kind": "dem_trajectories"})
    v("signal_no_kind.h5", "attrs.granmri_kind", "'pfg_signal'", "no granmri_kind attribute",
      drop_attrs=("granmri_kind",))
    v("signal_kind_as_number.h5", "attrs.granmri_kind", "'pfg_signal'", "granmri_kind = 7",
      attrs={"granmri_kind": 7})
    v("signal_schema_v2.h5", "attrs.schema_version", "1", "schema_version = 2 (from the future)",
      attrs={"schema_version": 2})
    v("signal_schema_as_text.h5", "attrs.schema_version", "1", "schema_version = '1' (a string)",
      attrs={"schema_version": "1"})
    v("signal_missing_signal.h5", "signal", "a dataset", "no 'signal' dataset", drop=("signal",))
    v("signal_missing_p.h5", "p", "a dataset", "no 'p' dataset", drop=("p",))
    v("signal_missing_position.h5", "position", "a dataset", "no 'position' dataset",
      drop=("position",))
    v("signal_signal_is_group.h5", "signal", "a dataset", "'signal' is a group",
      data={"signal": lambda h5, name: h5.create_group(name)})
    v("signal_dangling_link.h5", "signal", "a dataset", "'signal' is a soft link to nothing",
      data={"signal": lambda h5, name: h5.__setitem__(name, h5py.SoftLink("/nowhere"))})
    attrs, d = good_signal()
    v("signal_real_dtype.h5", "signal", "complex", "signal stored as float64 (real part only)",
      data={"signal": (d["signal"][0].real.copy(), {})})
    v("signal_int_dtype.h5", "signal", "complex", "signal stored as int64",
      data={"signal": (np.ones((4, 12), np.int64), {})})
    v("signal_string_dtype.h5", "signal", "numeric", "signal stored as strings",
      data={"signal": (np.array([[b"1+1j"] * 12] * 4), {})})
    v("signal_compound_dtype.h5", "signal", "numeric", "signal as a compound (re, im) record",
      data={"signal": (np.zeros((4, 12), dtype=[("re", "f8"), ("im", "f8")]), {})})
    v("signal_1d.h5", "signal", "2-D", "signal is 1-D",
      data={"signal": (d["signal"][0][0].copy(), {})})
    v("signal_3d.h5", "signal", "2-D", "signal is 3-D",
      data={"signal": (d["signal"][0][None].copy(), {})})
    v("signal_empty_arrays.h5", "signal", "non-empty", "signal of shape (0, 12)",
      data={"signal": (np.zeros((0, 12), complex), {}), "position": (np.zeros(0), {})})
    v("signal_too_few_p.h5", "signal", "n_p >= 3", "only 2 p values",
      data={"signal": (d["signal"][0][:, :2].copy(), {}),
            "p": (np.array([0.0, 100.0]), {"units": "s/m"})})
    v("signal_p_length_mismatch.h5", "p", "shape (12,)", "13 p values for 12 signal columns",
      data={"p": (np.linspace(-300, 300, 13), {"units": "s/m"})})
    v("signal_position_length_mismatch.h5", "position", "shape (4,)",
      "5 positions for 4 voxels", data={"position": (np.linspace(0, 2e-3, 5), {"units": "m"})})
    v("signal_p_2d.h5", "p", "1-D", "p stored as a (1, 12) matrix",
      data={"p": (np.linspace(-300, 300, 12)[None], {"units": "s/m"})})
    v("signal_p_complex.h5", "p", "real", "p stored as complex",
      data={"p": (np.linspace(-300, 300, 12) + 0j, {"units": "s/m"})})
    v("signal_nan_signal.h5", "signal", "finite", "a NaN in the signal",
      data={"signal": (np.where(np.arange(12) == 5, np.nan, 1.0)[None].repeat(4, 0) + 0j, {})})
    v("signal_inf_p.h5", "p", "finite", "p contains inf",
      data={"p": (np.r_[np.linspace(-300, 300, 11), np.inf], {"units": "s/m"})})
    v("signal_nan_position.h5", "position", "finite", "a NaN position",
      data={"position": (np.array([0.25e-3, np.nan, 1.25e-3, 1.75e-3]), {"units": "m"})})
    v("signal_p_all_zero.h5", "p", "non-zero p", "every p is 0",
      data={"p": (np.zeros(12), {"units": "s/m"})})
    v("signal_p_units_s_per_mm.h5", "p.attrs.units", "'s/m'", "p labelled s/mm",
      data={"p": (np.linspace(-0.3, 0.3, 12), {"units": "s/mm"})})
    v("signal_position_units_mm.h5", "position.attrs.units", "'m'", "position labelled mm",
      data={"position": (np.array([0.25, 0.75, 1.25, 1.75]), {"units": "mm"})})
    v("signal_negative_s0.h5", "s0", "non-negative", "a negative s0",
      data={"s0": (np.array([1.0, -0.5, 1.0, 1.0]), {})})
    v("signal_s0_nan.h5", "s0", "finite", "s0 contains NaN",
      data={"s0": (np.array([1.0, np.nan, 1.0, 1.0]), {})})
    v("signal_s0_length_mismatch.h5", "s0", "shape (4,)", "3 s0 values for 4 voxels",
      data={"s0": (np.ones(3), {})})
    v("signal_negative_radius_attr.h5", "attrs.particle_radius_m", "positive",
      "particle_radius_m = -3e-4", attrs={"particle_radius_m": -3e-4})
    v("signal_zero_radius_attr.h5", "attrs.particle_radius_m", "positive",
      "particle_radius_m = 0", attrs={"particle_radius_m": 0.0})
    v("signal_radius_attr_text.h5", "attrs.particle_radius_m", "positive",
      "particle_radius_m = '0.3 mm'", attrs={"particle_radius_m": "0.3 mm"})
    v("signal_bad_case_attr.h5", "attrs.case", "one of", "case = 'shear'",
      attrs={"case": "shear"})
    v("signal_attr_empty_value.h5", "attrs.description", "a number, string",
      "an attribute with an empty (null) dataspace", attrs={"description": h5py.Empty("f8")})
    v("signal_huge_declared.h5", "signal", "at most", "signal declares 1e12 complex values "
      "(chunked, nothing written)",
      data={"signal": lazy((10**6, 10**6), "c16", chunks=(1, 1024))})
    v("signal_large_declared_unwritten.h5", "signal", "data written",
      "signal declares 1.6e9 complex values (26 GB, under the element cap), no chunk written",
      data={"signal": lazy((4, 4 * 10**8), "c16", chunks=(1, 4096)),
            "p": lazy((4 * 10**8,), "f8", chunks=(4096,), units="s/m")})
    v("signal_contiguous_unwritten.h5", "signal", "data written",
      "contiguous signal dataset declared but never written",
      data={"signal": lazy((4, 12), "c16")})

    def corrupt_chunk(h5, name):
        _, dd = good_signal()
        h5.create_dataset(name, data=dd["signal"][0], chunks=(1, 12), compression="gzip",
                          track_times=False)
    v("signal_corrupt_chunk.h5", "signal", "readable", "a gzip chunk of 'signal' overwritten",
      data={"signal": corrupt_chunk})
    _corrupt_first_chunk(BAD / "signal_corrupt_chunk.h5", "signal")


def _corrupt_first_chunk(path: Path, name: str) -> None:
    """Overwrite the bytes of the first stored chunk of a dataset (deterministically)."""
    with h5py.File(path, "r") as h5:
        info = h5[name].id.get_chunk_info(0)
    data = bytearray(path.read_bytes())
    for k in range(info.size):
        data[info.byte_offset + k] = (37 * k + 11) % 256
    path.write_bytes(bytes(data))


# --------------------------------------------------------------------------- trajectory files
def trajectory_files() -> None:
    cat, api = "trajectory-hdf5", "average"

    def v(name, field, expected, why, **kw):
        variant(good_traj, name, cat, AVERAGE, field, expected, api, why, **kw)

    raw = h5_bytes(good_traj)
    (BAD / "traj_truncated.h5").write_bytes(raw[: len(raw) * 2 // 3])
    entry("traj_truncated.h5", cat, AVERAGE, "file", "HDF5", api, "first 2/3 of a valid file")
    (BAD / "traj_random_bytes.h5").write_bytes(np.random.default_rng(3).bytes(3000))
    entry("traj_random_bytes.h5", cat, AVERAGE, "file", "HDF5", api, "3000 random bytes")
    _, sd = good_signal()
    sa, _ = good_signal()
    write_h5(BAD / "traj_is_signal_file.h5", sa, sd)
    entry("traj_is_signal_file.h5", cat, AVERAGE, "attrs.granmri_kind", "'dem_trajectories'",
          api, "a signal file given to average")
    v("traj_schema_v0.h5", "attrs.schema_version", "1", "schema_version = 0",
      attrs={"schema_version": 0})
    v("traj_missing_omega.h5", "omega", "a dataset", "no 'omega' dataset", drop=("omega",))
    v("traj_missing_radius.h5", "radius", "a dataset", "no 'radius' dataset", drop=("radius",))
    v("traj_missing_geometry.h5", "attrs.geometry", "'couette' or 'box'",
      "no geometry attribute", drop_attrs=("geometry",))
    v("traj_geometry_sphere.h5", "attrs.geometry", "'couette' or 'box'", "geometry = 'sphere'",
      attrs={"geometry": "sphere"})
    v("traj_box_missing_corner.h5", "attrs.box_max_m", "present", "box geometry without "
      "box_max_m", drop_attrs=("box_max_m",))
    v("traj_box_inverted.h5", "geometry box", "box_max_m > box_min_m",
      "box_max_m below box_min_m", attrs={"box_max_m": np.array([1e-3, -2e-3, 1e-3])})
    v("traj_box_corner_text.h5", "attrs.box_min_m", "3 numbers", "box_min_m = 'origin'",
      attrs={"box_min_m": "origin"})
    v("traj_couette_inverted.h5", "geometry radii", "inner_radius_m < outer_radius_m",
      "Couette cell with inner radius > outer radius",
      attrs={"geometry": "couette", "inner_radius_m": 0.03, "outer_radius_m": 0.02},
      drop_attrs=("box_min_m", "box_max_m"))
    _, d = good_traj()
    v("traj_negative_radius.h5", "radius", "positive", "a negative radius",
      data={"radius": (np.r_[-1.5e-4, np.full(7, 1.5e-4)], {"units": "m"})})
    v("traj_zero_radius.h5", "radius", "positive", "a zero radius",
      data={"radius": (np.r_[np.full(7, 1.5e-4), 0.0], {"units": "m"})})
    v("traj_nan_radius.h5", "radius", "finite", "a NaN radius",
      data={"radius": (np.r_[np.full(7, 1.5e-4), np.nan], {"units": "m"})})
    v("traj_radius_length_mismatch.h5", "radius", "shape (8,)", "9 radii for 8 particles",
      data={"radius": (np.full(9, 1.5e-4), {"units": "m"})})
    t = d["time"][0].copy()
    t[1, 2] = t[1, 1]
    v("traj_time_not_increasing.h5", "time", "strictly increasing", "two equal frame times",
      data={"time": (t, {"units": "s"})})
    v("traj_time_1d.h5", "time", "2-D", "time stored as 1-D",
      data={"time": (d["time"][0][0].copy(), {"units": "s"})})
    v("traj_time_shape_mismatch.h5", "time", "shape (2, 3)", "time of shape (2, 4)",
      data={"time": (np.arange(8.0).reshape(2, 4) * 1e-4, {"units": "s"})})
    v("traj_position_wrong_last_axis.h5", "position", "(n_sample >= 1, n_frame >= 2, "
      "n_particle >= 1, 3)", "positions with 2 coordinates",
      data={"position": (np.zeros((2, 3, 8, 2)), {"units": "m"}),
            "omega": (np.zeros((2, 3, 8, 2)), {}), "velocity": (np.zeros((2, 3, 8, 2)), {})})
    v("traj_omega_shape_mismatch.h5", "omega", "shape (2, 3, 8, 3)", "omega for 7 particles",
      data={"omega": (np.zeros((2, 3, 7, 3)), {"units": "rad/s"})})
    v("traj_position_string.h5", "position", "numeric", "positions stored as strings",
      data={"position": (np.full((2, 3, 8, 3), b"0.0"), {"units": "m"})})
    v("traj_omega_complex.h5", "omega", "float64", "omega stored as complex",
      data={"omega": (np.zeros((2, 3, 8, 3), complex), {"units": "rad/s"})})
    v("traj_fixed_not_bool.h5", "fixed", "bool", "fixed stored as int8",
      data={"fixed": (np.zeros(8, np.int8), {})})
    pos_nan = np.zeros((2, 3, 8, 3))
    pos_nan[1, 2, 3, 0] = np.nan
    v("traj_nan_position.h5", "position", "finite", "a NaN position",
      data={"position": (pos_nan, {"units": "m"})})
    om_inf = np.zeros((2, 3, 8, 3))
    om_inf[0, 0, 0, 2] = np.inf
    v("traj_inf_omega.h5", "omega", "finite", "an infinite angular velocity",
      data={"omega": (om_inf, {"units": "rad/s"})})
    v("traj_empty_samples.h5", "position", "non-empty", "zero samples",
      data={"position": (np.zeros((0, 3, 8, 3)), {"units": "m"}),
            "omega": (np.zeros((0, 3, 8, 3)), {}), "velocity": (np.zeros((0, 3, 8, 3)), {}),
            "time": (np.zeros((0, 3)), {})})
    v("traj_one_frame.h5", "position", "n_frame >= 2", "one frame per sample",
      data={"position": (np.zeros((2, 1, 8, 3)), {"units": "m"}),
            "omega": (np.zeros((2, 1, 8, 3)), {}), "velocity": (np.zeros((2, 1, 8, 3)), {}),
            "time": (np.zeros((2, 1)), {})})
    v("traj_huge_declared.h5", "position", "at most", "position declares 1.2e13 values "
      "(chunked, nothing written)",
      data={"position": lazy((10**4, 400, 10**6, 3), "f8", chunks=(1, 400, 1024, 3)),
            "omega": lazy((10**4, 400, 10**6, 3), "f8", chunks=(1, 400, 1024, 3)),
            "time": lazy((10**4, 400), "f8", chunks=(1, 400)),
            "radius": lazy((10**6,), "f8", chunks=(1024,))},
      drop=("velocity", "fixed"))
    v("traj_large_declared_unwritten.h5", "position", "data written",
      "1.8e9 positions declared (14 GB, under the element cap), no chunk written",
      data={"position": lazy((2, 3, 10**8, 3), "f8", chunks=(1, 3, 4096, 3)),
            "omega": lazy((2, 3, 10**8, 3), "f8", chunks=(1, 3, 4096, 3)),
            "radius": lazy((10**8,), "f8", chunks=(4096,))},
      drop=("velocity", "fixed"))
    v("traj_partly_written.h5", "omega", "data written", "omega resized to 2 samples, the "
      "second never written",
      data={"omega": _partly_written(d["omega"])})
    v("traj_corrupt_chunk.h5", "position", "readable", "a gzip chunk of 'position' "
      "overwritten")
    _corrupt_first_chunk(BAD / "traj_corrupt_chunk.h5", "position")


def _partly_written(make_full):
    def make(h5, name):
        make_full(h5, "_full")
        full = h5["_full"][()]
        del h5["_full"]
        ds = h5.create_dataset(name, shape=(1,) + full.shape[1:], maxshape=(None,) +
                               full.shape[1:], chunks=(1,) + full.shape[1:], dtype="f8",
                               track_times=False)
        ds[0] = full[0]
        ds.resize(2, axis=0)
    return make


# --------------------------------------------------------------------------- dumps
DUMP_COLUMNS = ("id", "type", "x", "y", "z", "vx", "vy", "vz", "omegax", "omegay", "omegaz",
                "radius")


def dump_frames(steps=(0, 100, 200, 300), n_atom=5, columns=DUMP_COLUMNS, time=False):
    """Frames of a valid dump as lists of lines (one list per frame)."""
    rng = np.random.default_rng(4)
    start = np.column_stack([rng.uniform(-5e-4, 5e-4, n_atom), rng.uniform(2e-4, 1.8e-3, n_atom),
                             rng.uniform(-5e-4, 5e-4, n_atom)])
    vel = rng.normal(0, 0.01, (n_atom, 3))
    omega = rng.normal(0, 20.0, (n_atom, 3))
    frames = []
    for step in steps:
        t = step * 1e-6
        pos = start + vel * t
        head = [f"ITEM: TIME\n{t!r}"] if time else []
        head += ["ITEM: TIMESTEP", str(step), "ITEM: NUMBER OF ATOMS", str(n_atom),
                 "ITEM: BOX BOUNDS ff ff ff", "-0.001 0.001", "0 0.002", "-0.001 0.001",
                 "ITEM: ATOMS " + " ".join(columns)]
        values = {"id": [str(i + 1) for i in range(n_atom)], "type": ["1"] * n_atom}
        for k, c in enumerate("xyz"):
            values[c] = [repr(float(x)) for x in pos[:, k]]
            values["v" + c] = [repr(float(x)) for x in vel[:, k]]
            values["omega" + c] = [repr(float(x)) for x in omega[:, k]]
        values["radius"] = ["0.00015"] * n_atom
        values["diameter"] = ["0.0003"] * n_atom
        rows = [" ".join(values[c][i] for c in columns) + " " for i in range(n_atom)]
        frames.append(head + rows)
    return frames


def dump_text(frames) -> str:
    return "".join(line + "\n" for frame in frames for line in frame)


def dump_entry(name, text, field, expected, why, command=IMPORT_DUMP):
    path = BAD / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    entry(name, "lammps-dump", command, field, expected, "read_dump", why, DUMP_API)


def dump_files() -> None:
    good = dump_frames()
    (GOOD / "box.dump").write_text(dump_text(good))
    no_omega = tuple(c for c in DUMP_COLUMNS if not c.startswith("omega"))
    dump_entry("dump_missing_omega.dump", dump_text(dump_frames(columns=no_omega)),
               "ITEM: ATOMS", "omegax", "no omegax omegay omegaz columns")
    no_radius = tuple(c for c in DUMP_COLUMNS if c != "radius")
    dump_entry("dump_missing_radius.dump", dump_text(dump_frames(columns=no_radius)),
               "ITEM: ATOMS", "radius (or diameter)", "no radius or diameter column")
    no_id = tuple(c for c in DUMP_COLUMNS if c != "id")
    dump_entry("dump_missing_id.dump", dump_text(dump_frames(columns=no_id)),
               "ITEM: ATOMS", "id", "no id column")
    no_y = tuple(c for c in DUMP_COLUMNS if c != "y")
    dump_entry("dump_missing_y.dump", dump_text(dump_frames(columns=no_y)),
               "ITEM: ATOMS", "x y z", "no y column")
    dup = DUMP_COLUMNS[:-1] + ("x",)
    dump_entry("dump_duplicate_column.dump", dump_text(dump_frames(columns=dup)),
               "ITEM: ATOMS", "unique column names", "column x twice")
    fr = dump_frames()
    fr[-1] = fr[-1][:-3]
    dump_entry("dump_truncated_last_frame.dump", dump_text(fr), "atom rows",
               "NUMBER OF ATOMS", "last frame cut after 2 of 5 atom rows")
    text = dump_text(dump_frames())
    dump_entry("dump_truncated_mid_row.dump", text[: len(text) - 30], "atom row",
               "one per ITEM: ATOMS column", "file cut in the middle of the last atom row")
    fr = dump_frames()
    fr[-1] = fr[-1][:4]
    dump_entry("dump_truncated_header.dump", dump_text(fr), "frame header",
               "complete frame header", "file ends inside the last frame header")
    dump_entry("dump_nonmonotonic_timesteps.dump", dump_text(dump_frames(steps=(0, 200, 100,
                                                                                300))),
               "ITEM: TIMESTEP", "timesteps must increase", "timesteps 0, 200, 100, 300")
    dump_entry("dump_repeated_timestep.dump", dump_text(dump_frames(steps=(0, 100, 100, 200,
                                                                           300))),
               "ITEM: TIMESTEP", "timesteps must increase", "timestep 100 twice")
    fr = dump_frames()
    fr[1][-2] += "0.5 "
    dump_entry("dump_ragged_long_row.dump", dump_text(fr), "atom row", "12",
               "an atom row with 13 values")
    fr = dump_frames()
    fr[2][-1] = " ".join(fr[2][-1].split()[:-2])
    dump_entry("dump_ragged_short_row.dump", dump_text(fr), "atom row", "12",
               "an atom row with 10 values")
    fr = dump_frames()
    extra = dump_frames(n_atom=6)
    fr[2] = extra[2]
    dump_entry("dump_atoms_appear.dump", dump_text(fr), "ITEM: NUMBER OF ATOMS",
               "must not appear", "a sixth atom appears in frame 3")
    fr = dump_frames()
    fr[3] = dump_frames(n_atom=4)[3]
    dump_entry("dump_atoms_disappear.dump", dump_text(fr), "ITEM: NUMBER OF ATOMS",
               "must not appear", "an atom disappears in frame 4")
    fr = dump_frames()
    row = fr[1][-1].split(" ", 1)
    fr[1][-1] = "99 " + row[1]
    dump_entry("dump_atom_replaced.dump", dump_text(fr), "id", "the same atoms in every frame",
               "atom 5 replaced by a new atom 99 in frame 2")
    fr = dump_frames()
    for f in fr:
        f[-1] = "1 " + f[-1].split(" ", 1)[1]
    dump_entry("dump_duplicate_ids.dump", dump_text(fr), "id", "unique atom ids",
               "two atoms with id 1")
    fr = dump_frames()
    for f in fr:
        f[-2] = "2.5 " + f[-2].split(" ", 1)[1]
    dump_entry("dump_id_not_integer.dump", dump_text(fr), "id", "integer atom ids",
               "an atom id 2.5")
    fr = dump_frames()
    for f in fr:
        cells = f[-2].split()
        cells[1] = "inf"
        f[-2] = " ".join(cells)
    dump_entry("dump_type_inf.dump", dump_text(fr), "type", "integer atom types",
               "an atom type inf", command=IMPORT_DUMP + ["--fixed-types", "2"])
    ENTRIES[-1]["api_kwargs"] = dict(DUMP_API, fixed_types=[2])
    fr = dump_frames()
    cells = fr[1][-3].split()
    cells[4] = "abc"
    fr[1][-3] = " ".join(cells)
    dump_entry("dump_non_numeric.dump", dump_text(fr), "atom row", "numbers only",
               "'abc' where z should be")
    fr = dump_frames()
    cells = fr[2][-2].split()
    cells[9] = "nan"
    fr[2][-2] = " ".join(cells)
    dump_entry("dump_nan_value.dump", dump_text(fr), "atom row", "finite",
               "omegay = nan")
    fr = dump_frames()
    cells = fr[2][-2].split()
    cells[2] = "inf"
    fr[2][-2] = " ".join(cells)
    dump_entry("dump_inf_position.dump", dump_text(fr), "position", "finite", "x = inf")
    fr = dump_frames()
    for f in fr:
        cells = f[-1].split()
        cells[-1] = "-0.00015"
        f[-1] = " ".join(cells)
    dump_entry("dump_negative_radius.dump", dump_text(fr), "radius", "positive",
               "an atom of radius -0.15 mm")
    fr = dump_frames()
    for f in fr:
        cells = f[-1].split()
        cells[-1] = "0"
        f[-1] = " ".join(cells)
    dump_entry("dump_zero_radius.dump", dump_text(fr), "radius", "positive",
               "an atom of radius 0")
    fr = dump_frames()
    cells = fr[2][-1].split()
    cells[-1] = "0.0002"
    fr[2][-1] = " ".join(cells)
    dump_entry("dump_radius_changes.dump", dump_text(fr), "radius", "radii must be constant",
               "an atom's radius changes in frame 3")
    fr = dump_frames()
    fr[1].insert(0, "ITEM: UNITS\nlj")
    dump_entry("dump_units_lj.dump", dump_text(fr), "ITEM: UNITS", "'si'",
               "ITEM: UNITS lj (reduced units)")
    fr = dump_frames()
    fr[1].insert(0, "ITEM: BONDS\n1 2")
    dump_entry("dump_unknown_item.dump", dump_text(fr), "frame header", "per-atom",
               "an ITEM: BONDS block")
    fr = dump_frames()
    fr[2][1] = "two hundred"
    dump_entry("dump_timestep_text.dump", dump_text(fr), "frame header", "an integer",
               "ITEM: TIMESTEP 'two hundred'")
    fr = dump_frames()
    fr[0][5] = "-0.001 wall"
    dump_entry("dump_box_bounds_text.dump", dump_text(fr), "frame header", "2 or 3 numbers",
               "a box bounds row 'lo wall'")
    fr = dump_frames()
    fr[1][3] = "5000000000000"
    dump_entry("dump_huge_atom_count.dump", dump_text(fr), "atom rows", "NUMBER OF ATOMS",
               "ITEM: NUMBER OF ATOMS 5e12 (5 rows follow)")
    fr = dump_frames()
    fr[1] = fr[1] + [fr[1][-1]]
    dump_entry("dump_extra_row.dump", dump_text(fr), "atom rows", "NUMBER OF ATOMS",
               "6 atom rows for NUMBER OF ATOMS 5 (followed by a header)")
    fr = dump_frames()
    fr[1] = [line for line in fr[1] if not line.startswith("ITEM: ATOMS")]
    dump_entry("dump_no_atoms_item.dump", dump_text(fr), "frame header", "ITEM:",
               "frame 2 has no ITEM: ATOMS line")
    fr = dump_frames(n_atom=0)
    dump_entry("dump_zero_atoms.dump", dump_text(fr), "position", "n_particle >= 1",
               "frames of 0 atoms")
    timed = dump_frames(time=True)
    untimed = dump_frames()
    dump_entry("dump_time_item_partial.dump", dump_text(timed[:2] + untimed[2:]), "ITEM: TIME",
               "every frame with ITEM: TIME or none", "ITEM: TIME in the first two frames only")
    other = tuple(c for c in DUMP_COLUMNS if c not in ("vx", "vy", "vz"))
    fr = dump_frames()
    fr[2:] = dump_frames(columns=other)[2:]
    dump_entry("dump_columns_change.dump", dump_text(fr), "ITEM: ATOMS", "the columns of the "
               "first frame", "the velocity columns vanish after frame 2")
    dump_entry("dump_too_short.dump", dump_text(dump_frames()[:2]), "window_s",
               "a window covered by the frames", "two frames: 0.1 ms, the window is 0.3 ms")
    dump_entry("dump_empty.dump", "", "file", "at least one dump frame", "zero bytes")
    dump_entry("dump_blank_lines.dump", "\n\n  \n", "file", "at least one dump frame",
               "only blank lines")
    dump_entry("dump_random_bytes.dump", np.random.default_rng(5).bytes(2000), "frame header",
               "ITEM:", "2000 random bytes")
    dump_entry("dump_is_hdf5.dump", h5_bytes(good_traj), "frame header", "ITEM:",
               "a trajectory HDF5 file given as a dump")
    gz = _gzip(dump_text(dump_frames()).encode())
    dump_entry("dump_truncated.dump.gz", gz[: len(gz) * 2 // 3], "file", "complete dump",
               "gzip stream cut at 2/3")
    bad = bytearray(gz)
    bad[len(bad) // 2] ^= 0xFF
    dump_entry("dump_corrupt.dump.gz", bytes(bad), "file", "complete dump",
               "one byte of a gzip stream flipped")


def _gzip(data: bytes) -> bytes:
    buf = io.BytesIO()
    with gzip.GzipFile(fileobj=buf, mode="wb", mtime=0, filename="") as fh:
        fh.write(data)
    return buf.getvalue()


# --------------------------------------------------------------------------- CSV profiles
TRANS_HEADER = "position_mm,variance_mm2_per_s2,variance_err_mm2_per_s2"
TRANS_ROWS = ["0.25,30.0,1.5", "0.75,15.0,0.8", "1.25,8.0,0.4", "1.75,4.0,0.2"]


def trans_entry(name, text, field, expected, why, api="read_translational_profile"):
    path = BAD / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    entry(name, "translational-csv", PROCESS_TRANS, field, expected, api, why)


def csv(header, rows):
    return header + "\n" + "".join(r + "\n" for r in rows)


def translational_files() -> None:
    (GOOD / "translational.csv").write_text(csv(TRANS_HEADER, TRANS_ROWS))
    trans_entry("trans_wrong_header.csv", csv("pos,var,err", TRANS_ROWS), "columns",
                "position column", "header 'pos,var,err'")
    trans_entry("trans_units_m.csv", csv("position_m,variance_m2_per_s2", [
        "0.00025,3e-05", "0.00075,1.5e-05"]), "columns", "position column",
        "SI column names (position_m, variance_m2_per_s2): the units are wrong")
    trans_entry("trans_missing_variance.csv", csv("position_mm,velocity_mm_per_s",
                                                  ["0.25,1", "0.75,2"]),
                "columns", "variance column", "no variance column")
    rows = list(TRANS_ROWS)
    rows[2] = "1.25,nan,0.4"
    trans_entry("trans_nan_variance.csv", csv(TRANS_HEADER, rows), "variance_mm2_per_s2",
                "finite", "variance NaN in a row without a flag column")
    rows = list(TRANS_ROWS)
    rows[1] = "0.75,fifteen,0.8"
    trans_entry("trans_text_value.csv", csv(TRANS_HEADER, rows), "variance_mm2_per_s2",
                "finite", "variance 'fifteen'")
    rows = list(TRANS_ROWS)
    rows[3] = "inf,4.0,0.2"
    trans_entry("trans_inf_position.csv", csv(TRANS_HEADER, rows), "position_mm", "finite",
                "position inf")
    rows = list(TRANS_ROWS)
    rows[1] = "0.25,15.0,0.8"
    trans_entry("trans_repeated_position.csv", csv(TRANS_HEADER, rows),
                "translational position", "distinct positions", "position 0.25 mm twice")
    rows = list(TRANS_ROWS)
    rows[0] = "0.25,30.0,-1.5"
    trans_entry("trans_negative_error.csv", csv(TRANS_HEADER, rows),
                "translational variance_err", "non-negative", "a negative standard error")
    trans_entry("trans_header_only.csv", csv(TRANS_HEADER, []), "position_mm",
                "at least one data row", "a header and no rows")
    trans_entry("trans_all_flagged.csv", csv(TRANS_HEADER + ",flag", [
        "0.25,nan,nan,empty", "0.75,nan,nan,single"]), "position_mm", "at least one data row",
        "every row flagged (no usable variance)")
    trans_entry("trans_empty.csv", "", "file", "CSV", "zero bytes")
    trans_entry("trans_binary.csv", np.random.default_rng(6).bytes(500) + b"\xff\xfe\x00",
                "file", "CSV", "random bytes")
    trans_entry("trans_ragged.csv", csv(TRANS_HEADER, TRANS_ROWS[:2] + ["1.25,8.0,0.4,9,9"]),
                "file", "CSV", "a row with 5 fields under a 3-column header")
    trans_entry("trans_rows_longer_than_header.csv",
                csv("position_mm,variance_mm2_per_s2", TRANS_ROWS), "file",
                "one value per header column", "3 fields per row under a 2-column header "
                "(pandas would shift the columns: position 30 mm, variance 1.5)")
    trans_entry("trans_newline_in_header.csv", csv('"pos\nition",var', ["0.25,30"]),
                "columns", "position column", "a quoted header cell spanning two lines")
    sa, sd = good_signal()
    sd["position"] = (np.array([0.25, 0.75, 1.25]) * 1e-3, {"units": "m"})
    sd["signal"] = (sd["signal"][0][:3], {})
    sd["s0"] = (np.ones(3), {})
    sa["case"] = "translation"
    write_h5(BAD / "trans_signal_other_grid.h5", sa, sd)
    entry("trans_signal_other_grid.h5", "translational-signal", PROCESS_TRANS,
          "translational positions", "the signal's 4 voxel positions", "process",
          "a translational signal file with 3 voxels for a 4-voxel signal",
          {"signal": "{good}/signal.h5", "translational": "{file}"})
    ta, td = good_traj()
    write_h5(BAD / "trans_is_trajectory.h5", ta, td)
    entry("trans_is_trajectory.h5", "translational-signal", PROCESS_TRANS, "attrs.granmri_kind",
          "'pfg_signal'", "process", "a trajectory file given as --translational",
          {"signal": "{good}/signal.h5", "translational": "{file}"})


# --------------------------------------------------------------------------- exports
def sig_arrays():
    _, d = good_signal()
    return {"signal": d["signal"][0], "p": d["p"][0], "position": d["position"][0]}


def write_npz(path: Path, arrays: dict, *, pickle_ok=False) -> None:
    """numpy.savez without timestamps (fixed zip date)."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.asanyarray(arr), allow_pickle=pickle_ok)
            info = zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0))
            zf.writestr(info, buf.getvalue())


def write_mat(path: Path, arrays: dict) -> None:
    """scipy.io.savemat with a fixed header text (it stamps the creation date)."""
    from scipy import io as sio

    sio.savemat(path, arrays)
    data = bytearray(path.read_bytes())
    text = b"MATLAB 5.0 MAT-file, written by granmri tests/data/make_bad_corpus.py"
    data[:116] = text.ljust(116, b" ")
    path.write_bytes(bytes(data))


def export_entry(name, field, expected, why, category):
    entry(name, category, IMPORT_SIGNAL, field, expected, "read_signal_export", why)


def export_files() -> None:
    a = sig_arrays()
    write_npz(GOOD / "export.npz", a)
    cat = "export-npz"

    def npz(name, arrays, field, expected, why, **kw):
        write_npz(BAD / name, arrays, **kw)
        export_entry(name, field, expected, why, cat)

    npz("npz_missing_p.npz", {k: a[k] for k in ("signal", "position")}, "p", "an array 'p'",
        "no p array")
    npz("npz_missing_position.npz", {k: a[k] for k in ("signal", "p")}, "position",
        "an array 'position'", "no position array")
    npz("npz_missing_signal.npz", {k: a[k] for k in ("p", "position")}, "signal",
        "a complex array 'signal'", "no signal array")
    npz("npz_real_signal.npz", dict(a, signal=a["signal"].real), "signal", "complex",
        "signal saved as its real part")
    npz("npz_real_without_imag.npz", {"real": a["signal"].real, "p": a["p"],
                                      "position": a["position"]}, "imag",
        "'real' and 'imag' arrays together", "real part without imaginary part")
    imag = a["signal"].imag.copy()
    imag[1, 3] = np.inf
    npz("npz_inf_imag.npz", {"real": a["signal"].real, "imag": imag, "p": a["p"],
                             "position": a["position"]}, "signal", "finite",
        "imag inf (real + 1j * imag warned 'invalid value': a second stderr line)")
    npz("npz_transposed.npz", dict(a, signal=a["signal"].T.copy()), "signal", "transposed",
        "signal saved as (n_p, n_voxel)")
    npz("npz_object_array.npz", dict(a, p=np.array(list(a["p"]), dtype=object)), "p",
        "a numeric array", "p saved as a pickled object array", pickle_ok=True)
    npz("npz_nan_signal.npz", dict(a, signal=np.where(np.eye(4, 12) > 0, np.nan, a["signal"])),
        "signal", "finite", "NaN on the signal's diagonal")
    npz("npz_p_all_zero.npz", dict(a, p=np.zeros(12)), "p", "non-zero p", "every p is 0")
    npz("npz_empty_p.npz", dict(a, p=np.zeros(0)), "p", "non-empty", "p of length 0")
    npz("npz_text_p.npz", dict(a, p=np.array([str(x) for x in a["p"]])), "p", "numeric",
        "p saved as strings")
    npz("npz_negative_s0.npz", dict(a, s0=np.array([1.0, 1.0, -1.0, 1.0])), "s0",
        "non-negative", "a negative s0")
    npz("npz_complex_p.npz", dict(a, p=a["p"] + 1j), "p", "real numbers", "p saved as complex")
    good_bytes = (GOOD / "export.npz").read_bytes()
    (BAD / "npz_truncated.npz").write_bytes(good_bytes[: len(good_bytes) // 2])
    export_entry("npz_truncated.npz", "file", "npz", "first half of a valid archive", cat)
    (BAD / "npz_random_bytes.npz").write_bytes(np.random.default_rng(7).bytes(1000))
    export_entry("npz_random_bytes.npz", "file", "npz", "1000 random bytes", cat)
    buf = io.BytesIO()
    np.save(buf, a["signal"])
    (BAD / "npz_single_npy.npz").write_bytes(buf.getvalue())
    export_entry("npz_single_npy.npz", "file", "npz archive", "a single .npy array renamed "
                 ".npz", cat)
    _npz_huge_header(BAD / "npz_huge_declared.npz", a)
    export_entry("npz_huge_declared.npz", "signal", "readable",
                 "signal's .npy header declares 1e12 values, 16 bytes follow", cat)

    cat = "export-mat"

    def mat(name, arrays, field, expected, why):
        write_mat(BAD / name, arrays)
        export_entry(name, field, expected, why, cat)

    mat("mat_missing_position.mat", {k: a[k] for k in ("signal", "p")}, "position",
        "an array 'position'", "no position variable")
    mat("mat_real_signal.mat", dict(a, signal=a["signal"].real), "signal", "complex",
        "signal saved as its real part")
    mat("mat_char_p.mat", dict(a, p="0 50 100"), "p", "numeric", "p saved as a char array")
    mat("mat_struct_signal.mat", dict(a, signal={"re": a["signal"].real,
                                                 "im": a["signal"].imag}),
        "signal", "numeric", "signal saved as a struct")
    mat("mat_inf_position.mat", dict(a, position=np.array([0.0, 1e-3, np.inf, 3e-3])),
        "position", "finite", "position inf")
    write_mat(GOOD / "export.mat", a)
    good_mat = (GOOD / "export.mat").read_bytes()
    (BAD / "mat_truncated.mat").write_bytes(good_mat[: len(good_mat) // 2])
    export_entry("mat_truncated.mat", "file", ".mat", "first half of a valid .mat", cat)
    tops = _mat_elements(good_mat)  # signal, p, position (savemat keeps the dict order)
    bad = bytearray(good_mat)
    bad[tops[2] + 56] = 0xAC  # position's data tag: miDOUBLE (9) -> 172, no such type
    (BAD / "mat_bad_type_code.mat").write_bytes(bytes(bad))
    export_entry("mat_bad_type_code.mat", "file", "damaged data element",
                 "a data type code 172 (scipy's compiled reader then reads out of "
                 "bounds: seen to kill the process with SIGSEGV)", cat)
    bad = bytearray(good_mat)
    bad[tops[1] + 17] |= 0x08  # p's array flags: complex, but no imaginary part follows
    (BAD / "mat_complex_flag_no_imag.mat").write_bytes(bytes(bad))
    export_entry("mat_complex_flag_no_imag.mat", "file", "damaged data element",
                 "p flagged complex without an imaginary part (scipy's reader: SIGSEGV)", cat)
    _mat_v73(BAD / "mat_v73.mat")
    export_entry("mat_v73.mat", "file", "v4-v7.2", "a MATLAB v7.3 (HDF5) file", cat)

    cat = "export-csv"
    header = "position_mm,p_s_per_m,real,imag"
    rows = [f"{x * 1e3:.4f},{p:.6g},{s.real:.8g},{s.imag:.8g}"
            for x, row in zip(a["position"], a["signal"], strict=True)
            for p, s in zip(a["p"], row, strict=True)]
    (GOOD / "export.csv").write_text(csv(header, rows))
    # Awkward but valid: CRLF, a comment, trailing delimiters, voxels interleaved, rows of
    # each voxel in another order of p (the same for all voxels), a repeated p.
    order = list(range(12))[::-1]
    awkward = [f"{x * 1e3:.4f},{a['p'][j]:.6g},{a['signal'][i, j].real:.8g},"
               f"{a['signal'][i, j].imag:.8g},"
               for j in order + [3] for i, x in enumerate(a["position"])]
    (GOOD / "export_awkward.csv").write_bytes(
        ("# exported by a spectrometer\r\n" + header + "\r\n"
         + "".join(r + "\r\n" for r in awkward)).encode())

    def c(name, text, field, expected, why):
        if isinstance(text, bytes):
            (BAD / name).write_bytes(text)
        else:
            (BAD / name).write_text(text)
        export_entry(name, field, expected, why, cat)

    c("csv_wrong_header.csv", csv("pos,p,re,im", rows), "column position", "exactly one of",
      "header 'pos,p,re,im'")
    c("csv_both_position_units.csv", csv("position_mm,position_m,p_s_per_m,real,imag",
                                         [r.replace(",", ",0,", 1) for r in rows]),
      "column position", "exactly one of", "both position_mm and position_m")
    c("csv_p_unit_per_cm.csv", csv("position_mm,p_s_per_cm,real,imag", rows), "column p",
      "exactly one of", "p in an unsupported unit (s/cm)")
    c("csv_missing_imag.csv", csv("position_mm,p_s_per_m,real",
                                  [r.rsplit(",", 1)[0] for r in rows]),
      "column imag", "a column 'imag'", "no imag column")
    bad = list(rows)
    bad[7] = bad[7].rsplit(",", 2)[0] + ",one,0"
    c("csv_non_numeric.csv", csv(header, bad), "column real", "finite number",
      "real = 'one'")
    bad = list(rows)
    bad[3] = bad[3].rsplit(",", 1)[0] + ",nan"
    c("csv_nan.csv", csv(header, bad), "column imag", "finite number", "imag = nan")
    c("csv_rows_per_voxel_differ.csv", csv(header, rows[:-1]), "column p_s_per_m",
      "rows per voxel", "the last voxel lacks one p value")
    bad = list(rows)
    cells = bad[14].split(",")
    cells[1] = "999"
    bad[14] = ",".join(cells)
    c("csv_p_sequence_differs.csv", csv(header, bad), "column p_s_per_m",
      "the same p sequence for every voxel", "voxel 2 has another p value")
    zero = [",".join(r.split(",")[:1] + ["0"] + r.split(",")[2:]) for r in rows]
    c("csv_p_all_zero.csv", csv(header, zero), "p", "non-zero p", "every p is 0")
    few = [r for r in rows if r.split(",")[1] in ("-300", "300")]
    c("csv_too_few_p.csv", csv(header, few), "signal", "n_p >= 3", "two p values per voxel")
    c("csv_empty.csv", "", "file", "CSV", "zero bytes")
    c("csv_header_only.csv", csv(header, []), "file", "one row per voxel", "header only")
    c("csv_binary.csv", b"\x00\xff\xfe" + np.random.default_rng(8).bytes(400), "file",
      "comma-separated", "random bytes")
    c("csv_ragged.csv", csv(header, rows[:5] + [rows[5] + ",7"] + rows[6:]), "file",
      "comma-separated", "a row with 5 fields under a 4-column header")
    c("csv_rows_longer_than_header.csv", csv(header, [r + ",0.5" for r in rows]), "file",
      "one value per header column", "5 fields per row under a 4-column header (pandas "
      "would shift the columns by one)")
    c("csv_semicolon.csv", csv(header.replace(",", ";"), [r.replace(",", ";") for r in rows]),
      "column position", "exactly one of", "semicolon-separated (European Excel)")
    (BAD / "signal_unknown_extension.txt").write_text(csv(header, rows))
    export_entry("signal_unknown_extension.txt", "format", ".npz, .mat or .csv",
                 "a CSV export named .txt", "export-other")


def _npz_huge_header(path: Path, a: dict) -> None:
    header = {"descr": "<c16", "fortran_order": False, "shape": (10**6, 10**6)}
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, header)
    buf.write(b"\x00" * 16)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr(zipfile.ZipInfo("signal.npy", date_time=(1980, 1, 1, 0, 0, 0)),
                    buf.getvalue())
        for name in ("p", "position"):
            b = io.BytesIO()
            np.lib.format.write_array(b, a[name])
            zf.writestr(zipfile.ZipInfo(name + ".npy", date_time=(1980, 1, 1, 0, 0, 0)),
                        b.getvalue())


def _mat_elements(data: bytes) -> list[int]:
    """Offsets of the top-level data elements of an uncompressed little-endian MAT v5 file."""
    out, pos = [], 128
    while pos + 8 <= len(data):
        _, size = struct.unpack_from("<II", data, pos)
        out.append(pos)
        pos += 8 + size + (-size) % 8
    return out


def _mat_v73(path: Path) -> None:
    """An HDF5 file with the 512-byte MATLAB v7.3 user block."""
    with h5py.File(path, "w", userblock_size=512) as h5:
        h5.create_dataset("p", data=np.arange(3.0), track_times=False)
    data = bytearray(path.read_bytes())
    text = b"MATLAB 7.3 MAT-file, written by granmri tests/data/make_bad_corpus.py"
    data[:116] = text.ljust(116, b" ")
    data[116:128] = b"\x00" * 8 + struct.pack("<H", 0x0200) + b"IM"
    path.write_bytes(bytes(data))


# --------------------------------------------------------------------------- good files
def good_files() -> None:
    a, d = good_signal()
    write_h5(GOOD / "signal.h5", a, d)
    a, d = good_traj()
    write_h5(GOOD / "traj.h5", a, d)
    # Awkward but valid (SPEC section 7): p unsorted, repeated, no p = 0, CRLF-free HDF5.
    a, d = good_signal()
    rng = np.random.default_rng(9)
    p = np.r_[np.linspace(-300.0, 300.0, 12)[rng.permutation(12)], 100.0, 100.0, -300.0]
    p = np.where(np.abs(p) < 1e-9, 25.0, p)
    v = np.array([0.02, 0.01, 0.005, 0.0])
    var = np.array([40e-6, 20e-6, 10e-6, 5e-6])
    sig = np.exp(1j * p[None] * v[:, None] - 0.5 * p[None] ** 2 * var[:, None])
    d["signal"] = (sig, {})
    d["p"] = (p, {"units": "s/m"})
    del d["s0"]
    write_h5(GOOD / "signal_awkward_p.h5", a, d)


def main() -> None:
    for directory in (BAD, GOOD):
        if directory.exists():
            shutil.rmtree(directory)
        directory.mkdir(parents=True)
    good_files()
    signal_files()
    trajectory_files()
    dump_files()
    translational_files()
    export_files()
    manifest = {"about": "Bad inputs for tests/test_bad_inputs.py, written by "
                         "tests/data/make_bad_corpus.py (do not edit by hand). Placeholders: "
                         "{file} this file, {good} tests/data/good, {out} an empty scratch "
                         "directory that must stay empty.",
                "entries": ENTRIES}
    (BAD / MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    size = sum(p.stat().st_size for p in BAD.iterdir()) + sum(
        p.stat().st_size for p in GOOD.iterdir())
    print(f"{len(ENTRIES)} bad files in {BAD}, {size / 1e3:.0f} kB with the good companions")


if __name__ == "__main__":
    main()
