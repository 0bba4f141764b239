"""Tests of granmri_core.formats.hdf5: exact round-trips and every documented error."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import digest

from granmri_core.errors import FileFormatError, InputError
from granmri_core.formats import hdf5 as io
from granmri_core.formats.hdf5 import (
    Geometry,
    PFGSignal,
    Trajectories,
    read_signal,
    read_trajectories,
    trajectory_info,
    write_signal,
    write_trajectories,
)

RNG = np.random.default_rng(20190569)
SIG = RNG.normal(size=(5, 8)) + 1j * RNG.normal(size=(5, 8))
P = np.array([0.0, 45.5, -90.0, 318.0, 0.0, -318.0, 12.25, 200.0])
POS = np.linspace(0.0635e-3, 7.5e-3, 5)
S0 = np.array([1.0, 0.5, 0.0, 2.0, 1.25])
ATTRS = {"source": "simulation", "case": "both", "delta_s": 1e-3, "Delta_s": 3.5e-3,
         "particle_radius_m": 0.3e-3, "noise_sigma": 0.0, "description": "run 7, μ = 0.5",
         "model": "exact sphere", "steps": 64, "g_max_T_per_m": 0.34, "exact": True}

N_S, N_F, N_PT = 3, 4, 6
TIME = np.arange(N_S)[:, None] * 0.1 + np.array([0.0, 1e-3, 2.5e-3, 4.5e-3])
POSITIONS = RNG.normal(scale=1e-3, size=(N_S, N_F, N_PT, 3))
OMEGA = RNG.normal(scale=40.0, size=(N_S, N_F, N_PT, 3))
VELOCITY = RNG.normal(scale=0.02, size=(N_S, N_F, N_PT, 3))
RADIUS = np.array([0.22e-3, 0.3e-3, 0.3e-3, 0.22e-3, 0.3e-3, 0.25e-3])
FIXED = np.array([True, False, False, False, True, False])
COUETTE = Geometry("couette", inner_radius=16e-3, outer_radius=23.65e-3)
BOX = Geometry("box", box_min=(-1e-3, 0.0, -2e-3), box_max=(1e-3, 7.65e-3, 2e-3))


def make_signal(**changes) -> PFGSignal:
    fields = {"signal": SIG.copy(), "p": P.copy(), "position": POS.copy(), "s0": S0.copy(),
              "attrs": dict(ATTRS)}
    fields.update(changes)
    return PFGSignal(**fields)


def make_traj(**changes) -> Trajectories:
    fields = {"time": TIME.copy(), "position": POSITIONS.copy(), "omega": OMEGA.copy(),
              "radius": RADIUS.copy(), "geometry": COUETTE, "velocity": VELOCITY.copy(),
              "fixed": FIXED.copy(), "attrs": {"engine": "LIGGGHTS", "dt_s": 1e-6}}
    fields.update(changes)
    return Trajectories(**fields)


@pytest.fixture
def signal_file(tmp_path) -> Path:
    return write_signal(tmp_path / "signal.h5", make_signal())


@pytest.fixture
def traj_file(tmp_path) -> Path:
    return write_trajectories(tmp_path / "traj.h5", make_traj())


def edit(path: Path, func) -> Path:
    """Change an HDF5 file in place (to build invalid files)."""
    with h5py.File(path, "a") as h5:
        func(h5)
    return path


def replace(name, data, **attrs):
    def func(h5):
        keep = dict(h5[name].attrs) if name in h5 else {}
        if name in h5:
            del h5[name]
        ds = h5.create_dataset(name, data=data)
        for key, value in {**keep, **attrs}.items():
            ds.attrs[key] = value
    return func


def set_attr(key, value):
    def func(h5):
        if value is None:
            del h5.attrs[key]
        else:
            h5.attrs[key] = value
    return func


def delete(name):
    def func(h5):
        del h5[name]
    return func


def listing(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir())


# --------------------------------------------------------------------------- round-trips
def test_signal_roundtrip_exact(tmp_path):
    path = write_signal(tmp_path / "s.h5", make_signal())
    before = digest(path)
    back = read_signal(path)
    assert back.signal.dtype == np.complex128 and np.array_equal(back.signal, SIG)
    assert back.p.dtype == np.float64 and np.array_equal(back.p, P)
    assert np.array_equal(back.position, POS)
    assert np.array_equal(back.s0, S0)
    assert back.attrs == ATTRS
    assert "granmri_kind" not in back.attrs and "schema_version" not in back.attrs
    assert digest(path) == before
    with h5py.File(path, "r") as h5:
        assert h5.attrs["granmri_kind"] == "pfg_signal"
        assert h5.attrs["schema_version"] == 1
        assert h5["p"].attrs["units"] == "s/m" and h5["position"].attrs["units"] == "m"
    # Read again: the file is unchanged by reading, and the result identical.
    again = read_signal(path)
    assert np.array_equal(again.signal, back.signal)
    assert digest(path) == before


def test_signal_roundtrip_minimal(tmp_path):
    sig = PFGSignal(signal=SIG[:1, :3], p=np.array([0.0, 1.0, 1.0]), position=[0.0])
    back = read_signal(write_signal(tmp_path / "s.h5", sig))
    assert back.s0 is None and back.attrs == {}
    assert np.array_equal(back.signal, SIG[:1, :3])
    assert np.array_equal(back.p, [0.0, 1.0, 1.0])


@pytest.mark.parametrize("compression", ["gzip", None])
@pytest.mark.parametrize("geometry", [COUETTE, BOX])
def test_trajectories_roundtrip_exact(tmp_path, geometry, compression):
    path = write_trajectories(tmp_path / "t.h5", make_traj(geometry=geometry),
                              compression=compression)
    before = digest(path)
    back = read_trajectories(path)
    for name, want in (("time", TIME), ("position", POSITIONS), ("omega", OMEGA),
                       ("velocity", VELOCITY), ("radius", RADIUS)):
        got = getattr(back, name)
        assert got.dtype == np.float64 and np.array_equal(got, want), name
    assert back.fixed.dtype == bool and np.array_equal(back.fixed, FIXED)
    assert back.geometry == geometry
    assert back.attrs == {"engine": "LIGGGHTS", "dt_s": 1e-6}
    assert digest(path) == before
    part = read_trajectories(path, samples=slice(1, 3))
    assert np.array_equal(part.position, POSITIONS[1:3])
    assert np.array_equal(part.time, TIME[1:3])
    assert np.array_equal(part.radius, RADIUS)
    info = trajectory_info(path)
    assert (info["n_sample"], info["n_frame"], info["n_particle"]) == (N_S, N_F, N_PT)
    assert info["geometry"] == geometry
    assert info["has_velocity"] and info["has_fixed"]
    assert digest(path) == before


def test_trajectories_roundtrip_optional_absent(tmp_path):
    traj = make_traj(velocity=None, fixed=None, attrs={})
    back = read_trajectories(write_trajectories(tmp_path / "t.h5", traj))
    assert back.velocity is None and back.fixed is None and back.attrs == {}
    assert np.array_equal(back.omega, OMEGA)
    info = trajectory_info(tmp_path / "t.h5")
    assert not info["has_velocity"] and not info["has_fixed"]


# --------------------------------------------------------------------------- read_signal errors
def test_signal_file_missing_or_not_hdf5(tmp_path, signal_file):
    with pytest.raises(FileFormatError, match=r"nowhere.h5: file = 'not found'"):
        read_signal(tmp_path / "nowhere.h5")
    text = tmp_path / "text.h5"
    text.write_text("position,p,real,imag\n0,0,1,0\n")
    with pytest.raises(FileFormatError, match=r"text.h5: file = 'unreadable': expected an HDF5"):
        read_signal(text)
    data = signal_file.read_bytes()
    for cut in (100, len(data) // 2, len(data) - 1):
        truncated = tmp_path / f"truncated{cut}.h5"
        truncated.write_bytes(data[:cut])
        with pytest.raises(FileFormatError, match=r"file = 'unreadable'.*truncated"):
            read_signal(truncated)
    with pytest.raises(FileFormatError, match=r"file = 'not found'"):
        read_signal(tmp_path)  # a directory


@pytest.mark.parametrize(
    ("func", "match"),
    [
        (set_attr("granmri_kind", "dem_trajectories"),
         r"attrs.granmri_kind = 'dem_trajectories': expected 'pfg_signal'"),
        (set_attr("granmri_kind", None), r"attrs.granmri_kind = None: expected 'pfg_signal'"),
        (set_attr("schema_version", 2), r"attrs.schema_version = 2: expected 1"),
        (set_attr("schema_version", None), r"attrs.schema_version = None: expected 1"),
        (delete("signal"), r"signal = 'missing': expected a dataset"),
        (delete("p"), r"p = 'missing'"),
        (delete("position"), r"position = 'missing'"),
        (lambda h5: (delete("p")(h5), h5.create_group("p")), r"p = 'a group': expected a dataset"),
        (replace("signal", SIG.real), r"signal = 'dtype float64': expected complex128"),
        (replace("signal", SIG[0]), r"signal = 'shape \(8,\)': expected a 2-D dataset"),
        (replace("signal", SIG[:, :2]), r"signal = 'shape \(5, 2\)'.*n_p >= 3"),
        (replace("p", P[:5]), r"p = 'shape \(5,\)': expected shape \(8,\)"),
        (replace("position", POS[:4]), r"position = 'shape \(4,\)': expected shape \(5,\)"),
        (replace("s0", S0[:2]), r"s0 = 'shape \(2,\)': expected shape \(5,\)"),
        (replace("p", P[None]), r"p = 'shape \(1, 8\)': expected a 1-D dataset"),
        (replace("signal", np.where(np.arange(40).reshape(5, 8) == 13, np.nan, SIG)),
         r"signal = '1 non-finite value\(s\), first at index \(1, 5\)': expected finite"),
        (replace("signal", np.where(np.arange(40).reshape(5, 8) == 0, np.inf * 1j, SIG)),
         r"signal = '1 non-finite value\(s\), first at index \(0, 0\)'"),
        (replace("p", np.where(P == 318.0, np.inf, P)), r"p = '1 non-finite value"),
        (replace("position", np.full(5, np.nan)), r"position = '5 non-finite value"),
        (replace("p", np.zeros(8)), r"p = 'all zero': expected at least one non-zero"),
        (replace("p", P + 1j), r"p = 'dtype complex128': expected real numbers"),
        (replace("p", np.zeros(0)), r"p = 'shape \(0,\)': expected a non-empty dataset"),
        (replace("signal", np.zeros((0, 8), complex)), r"signal = .*non-empty dataset"),
        (replace("p", np.array([b"a"] * 8)), r"p = 'dtype \|S1': expected a numeric dataset"),
        (replace("s0", -S0 - 1.0), r"s0 = 'min -3': expected non-negative values"),
        (replace("p", P, units="s/mm"), r"p.attrs.units = 's/mm': expected 's/m'"),
        (replace("position", POS, units="mm"), r"position.attrs.units = 'mm': expected 'm'"),
        (set_attr("source", "lab"), r"attrs.source = 'lab': expected one of"),
        (set_attr("case", "spin"), r"attrs.case = 'spin'"),
        (set_attr("delta_s", 0.0), r"attrs.delta_s = 0.0: expected a finite positive number"),
        (set_attr("Delta_s", np.nan), r"attrs.Delta_s = nan"),
        (set_attr("particle_radius_m", "big"), r"attrs.particle_radius_m = 'big'"),
        (set_attr("noise_sigma", -1.0), r"attrs.noise_sigma = -1.0"),
    ],
)
def test_signal_file_errors(signal_file, func, match):
    edit(signal_file, func)
    before = digest(signal_file)
    with pytest.raises(FileFormatError, match=match) as info:
        read_signal(signal_file)
    assert str(signal_file) in str(info.value)
    assert digest(signal_file) == before


def test_signal_dataset_too_large_is_refused_before_reading(signal_file):
    def huge(h5):
        del h5["signal"]
        # Declared only (chunked, nothing written): 2**32 complex values would be 64 GiB.
        h5.create_dataset("signal", shape=(2**16, 2**16), dtype=np.complex128, chunks=(64, 64))

    edit(signal_file, huge)
    with pytest.raises(FileFormatError, match=r"signal = 'shape \(65536, 65536\)'.*at most"):
        read_signal(signal_file)


# ------------------------------------------------------------------------- read_trajectories errors
def test_trajectory_file_missing_or_not_hdf5(tmp_path, traj_file):
    with pytest.raises(FileFormatError, match=r"file = 'not found'"):
        read_trajectories(tmp_path / "nowhere.h5")
    with pytest.raises(FileFormatError, match=r"file = 'not found'"):
        trajectory_info(tmp_path / "nowhere.h5")
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(traj_file.read_bytes()[:-64])
    with pytest.raises(FileFormatError, match=r"file = 'unreadable'"):
        read_trajectories(truncated)
    with pytest.raises(FileFormatError, match=r"file = 'unreadable'"):
        trajectory_info(truncated)


def test_kinds_are_not_interchangeable(signal_file, traj_file):
    with pytest.raises(FileFormatError, match=r"attrs.granmri_kind = 'pfg_signal': expected "
                                              r"'dem_trajectories'"):
        read_trajectories(signal_file)
    with pytest.raises(FileFormatError, match=r"attrs.granmri_kind = 'pfg_signal'"):
        trajectory_info(signal_file)
    with pytest.raises(FileFormatError, match=r"attrs.granmri_kind = 'dem_trajectories': "
                                              r"expected 'pfg_signal'"):
        read_signal(traj_file)


BAD_TIME = TIME.copy()
BAD_TIME[1, 2] = BAD_TIME[1, 1]


@pytest.mark.parametrize(
    ("func", "match"),
    [
        (set_attr("schema_version", 0), r"attrs.schema_version = 0: expected 1"),
        (set_attr("geometry", None), r"attrs.geometry = None: expected 'couette' or 'box'"),
        (set_attr("geometry", "cylinder"), r"attrs.geometry = 'cylinder'"),
        (set_attr("geometry", np.array([1.0, 2.0])), r"attrs.geometry = \[1.0, 2.0\]"),
        (set_attr("outer_radius_m", None), r"attrs.outer_radius_m = 'missing': expected "
                                           r"present for geometry 'couette'"),
        (set_attr("inner_radius_m", 30e-3), r"geometry radii = \(0.03, 0.02365\): expected "
                                            r"0 < inner_radius_m < outer_radius_m"),
        (set_attr("inner_radius_m", -1e-3), r"geometry radii.*0 < inner_radius_m"),
        (set_attr("inner_radius_m", 0.0), r"geometry radii.*0 < inner_radius_m"),
        (set_attr("outer_radius_m", np.inf), r"geometry radii.*finite inner_radius_m"),
        (set_attr("inner_radius_m", "abc"), r"attrs.inner_radius_m = 'abc': expected a number"),
        (set_attr("inner_radius_m", np.array([1e-3, 2e-3])),
         r"attrs.inner_radius_m = \[0.001, 0.002\]: expected a number"),
        (delete("time"), r"time = 'missing': expected a dataset"),
        (delete("position"), r"position = 'missing'"),
        (delete("omega"), r"omega = 'missing'"),
        (delete("radius"), r"radius = 'missing'"),
        (replace("time", TIME[0]), r"time = 'shape \(4,\)': expected a 2-D dataset"),
        (replace("time", TIME[:, :3]), r"time = 'shape \(3, 3\)': expected shape \(3, 4\)"),
        (replace("omega", OMEGA[:, :, :5]), r"omega = 'shape \(3, 4, 5, 3\)'"),
        (replace("velocity", VELOCITY[:2]), r"velocity = 'shape \(2, 4, 6, 3\)'"),
        (replace("radius", RADIUS[:5]), r"radius = 'shape \(5,\)': expected shape \(6,\)"),
        (replace("position", POSITIONS[..., :2]), r"position = 'shape \(3, 4, 6, 2\)'"),
        (lambda h5: (replace("position", POSITIONS[:, :1])(h5), replace("time", TIME[:, :1])(h5),
                     replace("omega", OMEGA[:, :1])(h5), replace("velocity", VELOCITY[:, :1])(h5)),
         r"position = 'shape \(3, 1, 6, 3\)'.*n_frame >= 2"),
        (replace("fixed", FIXED.astype(np.int8)), r"fixed = 'dtype int8, shape \(6,\)': "
                                                  r"expected bool"),
        (replace("fixed", FIXED[:4]), r"fixed = 'dtype bool, shape \(4,\)'"),
        (replace("position", np.where(POSITIONS > 2e-3, np.nan, POSITIONS)),
         r"position = '\d+ non-finite value"),
        (replace("omega", np.full_like(OMEGA, np.inf)), r"omega = '216 non-finite value"),
        (replace("radius", np.where(RADIUS > 0.29e-3, 0.0, RADIUS)),
         r"radius = 'min 0': expected positive radii"),
        (replace("radius", -RADIUS), r"radius = 'min -0.0003'"),
        (replace("time", BAD_TIME), r"time = 'not strictly increasing within a sample'"),
        (replace("time", TIME[:, ::-1]), r"time = 'not strictly increasing"),
        (replace("position", POSITIONS + 0j), r"position = 'dtype complex128': expected float64"),
        (replace("radius", np.zeros(0)), r"radius = 'shape \(0,\)': expected a non-empty dataset"),
        (replace("time", np.zeros((0, 4))), r"time = .*non-empty dataset"),
        (replace("omega", np.array([[[[b"x"] * 3] * 6] * 4] * 3)),
         r"omega = 'dtype \|S1': expected a numeric dataset"),
    ],
)
def test_trajectory_file_errors(traj_file, func, match):
    edit(traj_file, func)
    before = digest(traj_file)
    with pytest.raises(FileFormatError, match=match) as info:
        read_trajectories(traj_file)
    assert str(traj_file) in str(info.value)
    assert digest(traj_file) == before


@pytest.mark.parametrize(
    ("func", "match"),
    [
        (set_attr("box_min_m", np.array([0.0, 0.0])), r"attrs.box_min_m = \[0.0, 0.0\]: "
                                                      r"expected 3 numbers"),
        (set_attr("box_max_m", "wide"), r"attrs.box_max_m = 'wide': expected 3 numbers"),
        (set_attr("box_max_m", None), r"attrs.box_max_m = 'missing'.*geometry 'box'"),
        (set_attr("box_max_m", np.array([1e-3, -1.0, 2e-3])),
         r"geometry box.*box_max_m > box_min_m"),
        (set_attr("box_min_m", np.array([np.nan, 0.0, 0.0])), r"geometry box.*finite corners"),
    ],
)
def test_box_geometry_errors(tmp_path, func, match):
    path = edit(write_trajectories(tmp_path / "box.h5", make_traj(geometry=BOX)), func)
    with pytest.raises(FileFormatError, match=match):
        read_trajectories(path)
    with pytest.raises(FileFormatError, match=match):
        trajectory_info(path)


def test_trajectory_info_errors(traj_file):
    edit(traj_file, delete("omega"))
    with pytest.raises(FileFormatError, match=r"omega = 'missing'"):
        trajectory_info(traj_file)


def test_corrupt_compressed_chunk(traj_file, tmp_path):
    with h5py.File(traj_file, "r") as h5:
        chunk = h5["position"].id.get_chunk_info(0)
    data = bytearray(traj_file.read_bytes())
    start = chunk.byte_offset + 8
    data[start:start + 32] = bytes(b ^ 0xFF for b in data[start:start + 32])
    corrupt = tmp_path / "corrupt.h5"
    corrupt.write_bytes(bytes(data))
    with pytest.raises(FileFormatError, match=r"position = 'unreadable data'"):
        read_trajectories(corrupt)


def test_samples_argument(traj_file):
    with pytest.raises(InputError, match=r"samples = 1: expected a slice"):
        read_trajectories(traj_file, samples=1)
    with pytest.raises(InputError, match=r"samples = slice\(5, 9, None\): expected a slice "
                                         r"selecting at least one of the 3 samples"):
        read_trajectories(traj_file, samples=slice(5, 9))
    assert read_trajectories(traj_file, samples=slice(-1, None)).n_sample == 1


# --------------------------------------------------------------------------- in-memory validation
@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"signal": SIG.real}, r"signal = 'dtype float64': expected complex"),
        ({"signal": SIG[0]}, r"signal = 'shape \(8,\)'"),
        ({"p": P[:3]}, r"p = 'shape \(3,\)': expected shape \(8,\)"),
        ({"p": np.zeros(8)}, r"p = 'all zero'"),
        ({"p": P.astype(str)}, r"p = 'dtype <U\d+': expected real numbers"),
        ({"position": POS * np.nan}, r"position = '5 non-finite"),
        ({"s0": -S0}, r"s0 = 'min -2'"),
        ({"attrs": {"source": "model"}}, r"attrs.source = 'model'"),
        ({"attrs": {"delta_s": -1e-3}}, r"attrs.delta_s = -0.001"),
    ],
)
def test_signal_validation(changes, match):
    with pytest.raises(InputError, match=match) as info:
        make_signal(**changes)
    assert not isinstance(info.value, FileFormatError)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"radius": RADIUS * 0}, r"radius = 'min 0': expected positive radii"),
        ({"time": BAD_TIME}, r"time = 'not strictly increasing"),
        ({"omega": OMEGA[0]}, r"omega = '3-D array of shape \(4, 6, 3\)': expected a 4-D array"),
        ({"position": POSITIONS + 1j}, r"position = 'dtype complex128'"),
        ({"fixed": FIXED.astype(int)}, r"fixed = 'dtype int64"),
        ({"geometry": "couette"}, r"geometry = 'str': expected a Geometry"),
    ],
)
def test_trajectory_validation(changes, match):
    with pytest.raises(InputError, match=match):
        make_traj(**changes)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"kind": "sphere"}, r"geometry = 'sphere': expected 'couette' or 'box'"),
        ({"kind": "couette", "inner_radius": 0.02}, r"geometry radii = \(0.02, None\)"),
        ({"kind": "couette", "inner_radius": 0.03, "outer_radius": 0.02},
         r"0 < inner_radius_m < outer_radius_m"),
        ({"kind": "box", "box_min": (0, 0), "box_max": (1, 1, 1)}, r"as 3-vectors"),
        ({"kind": "box", "box_min": (0, 0, 0), "box_max": (1, 0, 1)}, r"box_max_m > box_min_m"),
    ],
)
def test_geometry_validation(kwargs, match):
    with pytest.raises(InputError, match=match):
        Geometry(**kwargs)


# --------------------------------------------------------------------------- failing writes
def test_failing_signal_write_leaves_nothing(tmp_path):
    target = tmp_path / "s.h5"
    with pytest.raises(InputError, match=r"attrs.settings = \{'a': 1\}: expected a number, "
                                         r"string, bool or numeric array"):
        write_signal(target, make_signal(attrs={"settings": {"a": 1}}))
    with pytest.raises(InputError, match=r"attrs.note = None"):
        write_signal(target, make_signal(attrs={"note": None}))
    with pytest.raises(InputError, match=r"attrs.granmri_kind = 'x': expected no such key"):
        write_signal(target, make_signal(attrs={"granmri_kind": "x"}))
    bad = make_signal()
    bad.signal = SIG.real  # broken after construction: write_signal validates again
    with pytest.raises(InputError, match=r"signal = 'dtype float64'"):
        write_signal(target, bad)
    assert listing(tmp_path) == []
    with pytest.raises(InputError, match=r"path = .*expected a file path in an existing "
                                         r"directory"):
        write_signal(tmp_path / "missing" / "s.h5", make_signal())
    with pytest.raises(InputError, match=r"path = .*existing directory"):
        write_signal(tmp_path, make_signal())
    assert listing(tmp_path) == []


def test_failing_write_keeps_old_file(tmp_path):
    target = write_signal(tmp_path / "s.h5", make_signal())
    before = digest(target)
    with pytest.raises(InputError, match=r"attrs.settings"):
        write_signal(target, make_signal(attrs={"settings": {"a": 1}}))
    assert digest(target) == before
    assert listing(tmp_path) == ["s.h5"]


def test_interrupted_writes_leave_nothing(tmp_path, monkeypatch):
    def interrupt(self, name, *args, **kwargs):
        raise KeyboardInterrupt

    old = write_trajectories(tmp_path / "old.h5", make_traj())
    before = digest(old)
    monkeypatch.setattr(h5py.Group, "create_dataset", interrupt)
    with pytest.raises(KeyboardInterrupt):
        write_signal(tmp_path / "s.h5", make_signal())
    with pytest.raises(KeyboardInterrupt):
        write_trajectories(tmp_path / "t.h5", make_traj())
    with pytest.raises(KeyboardInterrupt):
        write_trajectories(old, make_traj(geometry=BOX))
    assert listing(tmp_path) == ["old.h5"]
    assert digest(old) == before


def test_failing_trajectory_write_leaves_nothing(tmp_path):
    with pytest.raises(InputError, match=r"attrs.geometry = 'box': expected no such key"):
        write_trajectories(tmp_path / "t.h5", make_traj(attrs={"geometry": "box"}))
    with pytest.raises(InputError, match=r"attrs.inner_radius_m"):
        write_trajectories(tmp_path / "t.h5", make_traj(attrs={"inner_radius_m": 1.0}))
    with pytest.raises(InputError, match=r"attrs.engine = "):
        write_trajectories(tmp_path / "t.h5", make_traj(attrs={"engine": object()}))
    bad = make_traj()
    bad.radius = -RADIUS
    with pytest.raises(InputError, match=r"radius = 'min -0.0003'"):
        write_trajectories(tmp_path / "t.h5", bad)
    with pytest.raises(InputError, match=r"existing directory"):
        write_trajectories(tmp_path / "no" / "t.h5", make_traj())
    assert listing(tmp_path) == []


def test_public_names():
    for name in io.__all__:
        assert hasattr(io, name)
