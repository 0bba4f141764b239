"""Property-based tests of the readers and of process() (hypothesis).

- random valid signal and trajectory files round-trip exactly through write/read;
- random malformed input (random bytes, mutations of valid HDF5 attributes and datasets,
  random CSV and dump text) never makes a reader raise anything but the documented
  InputError / FileFormatError;
- process() on random valid signals (shapes, p sets with and without p = 0, duplicates, noise)
  never raises and flags every NaN it returns.

Example counts are modest so the file runs in well under 20 s and derandomised so CI is
reproducible; set GRANMRI_FUZZ_EXAMPLES=N for a longer, randomised local run.
"""

from __future__ import annotations

import gzip
import itertools
import os
import signal
import tempfile
import time
import traceback
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import DATA as DATA_DIR
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import array_shapes, arrays

from granmri_core.dem.dump import read_dump
from granmri_core.errors import InputError
from granmri_core.formats.hdf5 import (
    CASES,
    SOURCES,
    Geometry,
    PFGSignal,
    Trajectories,
    read_signal,
    read_trajectories,
    trajectory_info,
    write_signal,
    write_trajectories,
)
from granmri_core.formats.lab_exports import read_signal_export
from granmri_core.processing.decompose import read_translational_profile
from granmri_core.processing.process import process, read_profile_csv

_SCALE = int(os.environ.get("GRANMRI_FUZZ_EXAMPLES", "0"))


def fuzz(n: int):
    """Settings: n examples (derandomised) or GRANMRI_FUZZ_EXAMPLES (random)."""
    return settings(max_examples=_SCALE or n, derandomize=not _SCALE, deadline=None,
                    database=None, suppress_health_check=[HealthCheck.too_slow,
                                                          HealthCheck.data_too_large])


DATA = DATA_DIR / "good"
_COUNTER = itertools.count()
_TMP = tempfile.TemporaryDirectory(prefix="granmri-fuzz-")


def scratch(suffix: str) -> Path:
    """A fresh path per example (function-scoped fixtures do not mix with @given)."""
    return Path(_TMP.name) / f"f{next(_COUNTER)}{suffix}"


def teardown_module():
    _TMP.cleanup()


finite = st.floats(allow_nan=False, allow_infinity=False)
text = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"),
               max_size=20)


def attr_values():
    return st.one_of(st.integers(-2**63, 2**63 - 1), finite, st.booleans(), text,
                     st.lists(finite, max_size=4), st.lists(st.integers(-1000, 1000), max_size=4))


# --------------------------------------------------------------------------- round trips
@st.composite
def signals(draw) -> PFGSignal:
    n_voxel, n_p = draw(st.integers(1, 5)), draw(st.integers(3, 12))
    sig = draw(arrays(np.complex128, (n_voxel, n_p),
                      elements=st.complex_numbers(allow_nan=False, allow_infinity=False)))
    p = draw(arrays(np.float64, n_p, elements=finite))
    assume(np.any(p != 0))
    position = draw(arrays(np.float64, n_voxel, elements=finite))
    s0 = draw(st.none() | arrays(np.float64, n_voxel, elements=st.floats(0, 1e300)))
    attrs = draw(st.fixed_dictionaries({}, optional={
        "source": st.sampled_from(SOURCES), "case": st.sampled_from(CASES),
        "delta_s": st.floats(1e-9, 1.0), "particle_radius_m": st.floats(1e-9, 1e-2),
        "noise_sigma": st.floats(0, 10.0), "description": text}))
    extra = draw(st.dictionaries(text.filter(lambda k: k and k not in (
        "granmri_kind", "schema_version", "source", "case", "delta_s", "Delta_s",
        "particle_radius_m", "noise_sigma", "description")), attr_values(), max_size=3))
    return PFGSignal(signal=sig, p=p, position=position, s0=s0, attrs={**attrs, **extra})


def same_attrs(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)


@fuzz(80)
@given(signals())
def test_signal_files_round_trip_exactly(sig):
    path = write_signal(scratch(".h5"), sig)
    back = read_signal(path)
    assert back.signal.dtype == np.complex128 and np.array_equal(back.signal, sig.signal)
    assert np.array_equal(back.p, sig.p) and np.array_equal(back.position, sig.position)
    assert (back.s0 is None) == (sig.s0 is None)
    if sig.s0 is not None:
        assert np.array_equal(back.s0, sig.s0)
    assert same_attrs(back.attrs, sig.attrs)


@st.composite
def trajectories(draw) -> Trajectories:
    n_s, n_f, n_pt = draw(st.integers(1, 2)), draw(st.integers(2, 4)), draw(st.integers(1, 4))
    start = draw(arrays(np.float64, (n_s, 1), elements=st.floats(-1e3, 1e3)))
    steps = draw(arrays(np.float64, (n_s, n_f - 1), elements=st.floats(1e-6, 1.0)))
    time = np.concatenate([start, start + np.cumsum(steps, axis=1)], axis=1)
    assume(np.all(np.diff(time, axis=1) > 0))
    shape = (n_s, n_f, n_pt, 3)
    position, omega = (draw(arrays(np.float64, shape, elements=finite)) for _ in range(2))
    velocity = draw(st.none() | arrays(np.float64, shape, elements=finite))
    radius = draw(arrays(np.float64, n_pt, elements=st.floats(1e-300, 1e300)))
    fixed = draw(st.none() | arrays(np.bool_, n_pt))
    if draw(st.booleans()):
        ri = draw(st.floats(1e-6, 1.0))
        geometry = Geometry("couette", inner_radius=ri, outer_radius=ri + draw(
            st.floats(1e-6, 1.0)))
    else:
        lo = draw(st.tuples(*[st.floats(-1.0, 1.0)] * 3))
        geometry = Geometry("box", box_min=lo, box_max=tuple(v + 0.5 for v in lo))
    attrs = draw(st.dictionaries(text.filter(lambda k: k and k not in (
        "granmri_kind", "schema_version", "geometry", "inner_radius_m", "outer_radius_m",
        "box_min_m", "box_max_m")), attr_values(), max_size=3))
    return Trajectories(time=time, position=position, omega=omega, radius=radius,
                        geometry=geometry, velocity=velocity, fixed=fixed, attrs=attrs)


@fuzz(60)
@given(trajectories(), st.sampled_from(["gzip", "lzf", None]))
def test_trajectory_files_round_trip_exactly(traj, compression):
    path = write_trajectories(scratch(".h5"), traj, compression=compression)
    back = read_trajectories(path)
    for name in ("time", "position", "omega", "radius", "velocity", "fixed"):
        a, b = getattr(traj, name), getattr(back, name)
        assert (a is None) == (b is None), name
        if a is not None:
            assert np.array_equal(a, b), name
    assert back.geometry == traj.geometry
    assert same_attrs(back.attrs, traj.attrs)
    info = trajectory_info(path)
    assert (info["n_sample"], info["n_frame"], info["n_particle"]) == traj.position.shape[:3]


@fuzz(30)
@given(st.dictionaries(st.text(max_size=8).filter(lambda k: k not in (
    "granmri_kind", "schema_version")), st.one_of(
    st.integers(), st.floats(), st.text(), st.binary(max_size=8), st.none(),
    st.lists(st.one_of(st.integers(), st.text(max_size=3)), max_size=3)), max_size=3))
def test_signal_writer_refuses_unstorable_attrs_cleanly(extra):
    """Any attrs a caller passes are written or refused with InputError, never half-written."""
    base = PFGSignal(signal=np.ones((1, 3), complex), p=np.array([0.0, 1.0, 2.0]),
                     position=np.zeros(1))
    path = scratch(".h5")
    try:
        sig = base.replace(attrs=extra)
        write_signal(path, sig)
    except InputError:
        assert not path.exists()
        assert not list(path.parent.glob(f".{path.name}.*"))
        return
    back = read_signal(path)
    assert back.attrs.keys() == extra.keys()


# --------------------------------------------------------------------------- malformed input
def refuses_cleanly(func, *args, **kwargs):
    """Run a reader: it may succeed (the input happened to be valid) or raise InputError."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a warning escaping a reader is a bug too
        try:
            return func(*args, **kwargs)
        except InputError as err:
            assert "\n" not in str(err), str(err)
            return None


@fuzz(100)
@given(st.binary(max_size=3000), st.sampled_from([b"", b"\x89HDF\r\n\x1a\n"]))
def test_random_bytes_as_hdf5(data, prefix):
    path = scratch(".h5")
    path.write_bytes(prefix + data)
    for reader in (read_signal, read_trajectories, trajectory_info):
        refuses_cleanly(reader, path)


def hdf5_values():
    """Anything h5py stores as an attribute or dataset."""
    dtypes = st.sampled_from(["f8", "f4", "i8", "u1", "c16", "?", "S3", "f2"])
    return st.one_of(
        st.integers(-2**63, 2**63 - 1), st.floats(), st.booleans(), text, st.binary(max_size=5),
        dtypes.flatmap(lambda dt: arrays(np.dtype(dt), array_shapes(min_dims=0, max_dims=4,
                                                                    min_side=0, max_side=4))),
        st.just(h5py.Empty("f8")))


@st.composite
def mutations(draw, names: tuple[str, ...], root_attrs: tuple[str, ...]):
    kind = draw(st.sampled_from(["set_attr", "del_attr", "set_units", "del", "replace",
                                 "group", "truncate"]))
    return (kind, draw(st.sampled_from(names)), draw(st.sampled_from(root_attrs + ("extra",))),
            draw(hdf5_values()), draw(st.floats(0, 1)), draw(st.integers(0, 255)))


def mutate(path: Path, muts) -> None:
    for kind, name, key, value, frac, byte in muts:
        if kind in ("truncate", "flip"):
            data = bytearray(path.read_bytes())
            if not data:
                continue
            at = int(frac * (len(data) - 1))
            if kind == "truncate":
                data = data[:at]
            else:
                data[at] ^= byte or 1
            path.write_bytes(bytes(data))
            continue
        try:
            with h5py.File(path, "a") as h5:
                if kind == "set_attr":
                    h5.attrs[key] = value
                elif kind == "del_attr" and key in h5.attrs:
                    del h5.attrs[key]
                elif kind == "set_units" and name in h5:
                    h5[name].attrs["units"] = value
                elif kind in ("del", "replace", "group") and name in h5:
                    del h5[name]
                    if kind == "replace":
                        h5.create_dataset(name, data=value)
                    elif kind == "group":
                        h5.create_group(name)
        except Exception:  # noqa: BLE001 - the mutator, not the code under test
            return  # h5py could not apply it (the file is already corrupt, or an unstorable
            #         value): test what we have


def _valid_signal_file() -> Path:
    return write_signal(scratch(".h5"), PFGSignal(
        signal=np.exp(-np.linspace(0, 1, 12))[None].repeat(3, 0) + 0j,
        p=np.linspace(-300, 300, 12), position=np.arange(3) * 1e-3, s0=np.ones(3),
        attrs={"source": "simulation", "particle_radius_m": 3e-4}))


def _valid_traj_file() -> Path:
    rng = np.random.default_rng(0)
    return write_trajectories(scratch(".h5"), Trajectories(
        time=np.array([[0.0, 1e-4, 2e-4]] * 2), position=rng.normal(0, 1e-3, (2, 3, 4, 3)),
        omega=rng.normal(size=(2, 3, 4, 3)), radius=np.full(4, 3e-4),
        geometry=Geometry("couette", inner_radius=0.016, outer_radius=0.024),
        velocity=rng.normal(size=(2, 3, 4, 3)), fixed=np.zeros(4, bool)))


@fuzz(150)
@given(st.lists(mutations(("signal", "p", "position", "s0"),
                          ("granmri_kind", "schema_version", "source", "case",
                           "particle_radius_m", "noise_sigma", "description")),
                min_size=1, max_size=3))
def test_mutated_signal_files(muts):
    path = _valid_signal_file()
    mutate(path, muts)
    sig = refuses_cleanly(read_signal, path)
    if sig is not None:  # accepted: then it is valid, and processing it does not fail either
        sig.validate()
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert process(sig).n_voxel == sig.n_voxel


@fuzz(150)
@given(st.lists(mutations(("time", "position", "omega", "velocity", "radius", "fixed"),
                          ("granmri_kind", "schema_version", "geometry", "inner_radius_m",
                           "outer_radius_m", "box_min_m")), min_size=1, max_size=3))
def test_mutated_trajectory_files(muts):
    path = _valid_traj_file()
    mutate(path, muts)
    refuses_cleanly(trajectory_info, path)
    traj = refuses_cleanly(read_trajectories, path)
    if traj is not None:
        traj.validate()


def _in_child(func, path: Path, timeout: float = 10.0) -> str:
    """Run ``func(path)`` in a forked child: "ok", "refused", or how libhdf5 died."""
    with warnings.catch_warnings():  # Python >= 3.12 warns about fork with threads alive
        warnings.simplefilter("ignore", DeprecationWarning)
        pid = os.fork()
    if pid == 0:  # pragma: no cover - the child
        code = 0
        try:
            refuses_cleanly(func, path)
        except BaseException:  # noqa: BLE001 - reported through the exit status
            traceback.print_exc()
            code = 3
        os._exit(code)
    deadline = time.monotonic() + timeout
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return "hang"
        time.sleep(0.002)
    if os.WIFSIGNALED(status):
        return f"signal {os.WTERMSIG(status)}"
    assert os.WEXITSTATUS(status) == 0, "a reader raised an undocumented exception (see stderr)"
    return "ok"


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
@fuzz(60)
@given(st.booleans(), st.lists(st.tuples(st.floats(0, 1), st.integers(1, 255)), min_size=1,
                               max_size=4))
def test_byte_damaged_hdf5_files(is_signal, flips):
    """Bytes flipped anywhere in a valid file. Each read runs in a forked child because
    libhdf5 (2.0.0) itself can crash or loop on damaged metadata, e.g. a corrupt global heap
    behind a string attribute - below anything Python can catch. Those outcomes are
    tolerated here; any Python exception but the documented ones is not."""
    path = _valid_signal_file() if is_signal else _valid_traj_file()
    data = bytearray(path.read_bytes())
    for frac, byte in flips:
        data[int(frac * (len(data) - 1))] ^= byte
    path.write_bytes(bytes(data))
    readers = (read_signal,) if is_signal else (trajectory_info, read_trajectories)
    for reader in readers:
        _in_child(reader, path)


def text_mutations(lines: list[str]):
    """Random edits of a text file given as lines."""
    n = len(lines)
    edit = st.one_of(
        st.tuples(st.just("delete"), st.integers(0, n - 1), st.just("")),
        st.tuples(st.just("duplicate"), st.integers(0, n - 1), st.just("")),
        st.tuples(st.just("replace"), st.integers(0, n - 1), st.text(max_size=30)),
        st.tuples(st.just("token"), st.integers(0, n - 1),
                  st.sampled_from(["nan", "inf", "-1", "0", "abc", "", "1e400", "ITEM:",
                                   "ITEM: ATOMS id x", "1,2", '"', "\t", "\r", "99"])),
        st.tuples(st.just("insert"), st.integers(0, n), st.sampled_from([
            "ITEM: TIMESTEP", "ITEM: UNITS", "ITEM: TIME", "ITEM: NUMBER OF ATOMS", "5",
            "#", "", "ITEM: BOX BOUNDS", "position_mm,variance_mm2_per_s2"])),
        st.tuples(st.just("truncate"), st.integers(0, 2000), st.just("")))
    return st.lists(edit, min_size=1, max_size=4)


def apply_text(lines: list[str], edits) -> str:
    lines = list(lines)
    cut = None
    for kind, i, new in edits:
        if kind == "truncate":
            cut = i
            continue
        if not lines and kind != "insert":
            continue
        i = min(i, len(lines) - (0 if kind == "insert" else 1))
        if kind == "delete":
            del lines[i]
        elif kind == "duplicate":
            lines.insert(i, lines[i])
        elif kind == "replace":
            lines[i] = new
        elif kind == "token":
            tokens = lines[i].replace(",", " ").split() or [""]
            tokens[i % len(tokens)] = new
            sep = "," if "," in lines[i] else " "
            lines[i] = sep.join(tokens)
        else:
            lines.insert(i, new)
    out = "".join(line + "\n" for line in lines)
    return out if cut is None else out[: cut % (len(out) + 1)]


DUMP_LINES = (DATA / "box.dump").read_text().splitlines()
BOX = Geometry("box", box_min=(-1e-3, 0.0, -1e-3), box_max=(1e-3, 2e-3, 1e-3))


@fuzz(300)
@given(st.one_of(text_mutations(DUMP_LINES).map(lambda e: apply_text(DUMP_LINES, e)),
                 st.text(max_size=400)), st.booleans())
def test_random_dump_text(content, gz):
    path = scratch(".dump.gz" if gz else ".dump")
    data = content.encode(errors="surrogatepass")
    path.write_bytes(gzip.compress(data, mtime=0) if gz else data)
    refuses_cleanly(read_dump, path, window_s=3e-4, geometry=BOX, progress=False)


TRANS_LINES = (DATA / "translational.csv").read_text().splitlines()
EXPORT_LINES = (DATA / "export.csv").read_text().splitlines()[:30]


@fuzz(200)
@given(st.one_of(text_mutations(TRANS_LINES).map(lambda e: apply_text(TRANS_LINES, e)),
                 text_mutations(EXPORT_LINES).map(lambda e: apply_text(EXPORT_LINES, e)),
                 st.text(max_size=300)))
def test_random_csv_text(content):
    path = scratch(".csv")
    path.write_bytes(content.encode(errors="surrogatepass"))
    refuses_cleanly(read_translational_profile, path)
    refuses_cleanly(read_signal_export, path)
    refuses_cleanly(read_profile_csv, path)


@fuzz(100)
@given(st.binary(max_size=2000), st.sampled_from([".npz", ".mat"]),
       st.sampled_from(["prefix", "truncate", "flip"]), st.floats(0, 1))
def test_random_and_damaged_exports(data, suffix, how, frac):
    good = (DATA / f"export{suffix}").read_bytes()
    at = int(frac * (len(good) - 1))
    if how == "prefix":
        content = data
    elif how == "truncate":
        content = good[:at]
    else:
        content = good[:at] + data[:8] + good[at + min(len(data), 8):]
    path = scratch(suffix)
    path.write_bytes(content)
    refuses_cleanly(read_signal_export, path)


@fuzz(80)
@given(st.dictionaries(st.sampled_from(["signal", "real", "imag", "p", "position", "s0",
                                        "other"]), hdf5_values(), max_size=5))
def test_random_npz_arrays(arrays_):
    path = scratch(".npz")
    with open(path, "wb") as fh:
        np.savez(fh, **{k: np.asarray(v) if not isinstance(v, h5py.Empty) else np.zeros(0)
                        for k, v in arrays_.items()})
    refuses_cleanly(read_signal_export, path)


# --------------------------------------------------------------------------- process()
#: The flags that explain a NaN (profile.FLAGS).
NAN_FLAGS = {"empty", "low_snr", "too_few_points", "fit_failed"}


@st.composite
def raw_signals(draw) -> PFGSignal:
    n_voxel = draw(st.integers(1, 4))
    levels = draw(st.lists(st.floats(1.0, 800.0), min_size=1, max_size=10, unique=True))
    pool = [0.0] + levels + [-v for v in levels]
    p = np.array(draw(st.lists(st.sampled_from(pool), min_size=3, max_size=30)))
    assume(np.any(p != 0))
    v = np.array(draw(st.lists(st.floats(-0.05, 0.05), min_size=n_voxel, max_size=n_voxel)))
    var = np.array(draw(st.lists(st.floats(0.0, 2e-4), min_size=n_voxel, max_size=n_voxel)))
    amp = np.array(draw(st.lists(st.sampled_from([0.0, 1e-12, 0.3, 1.0, 1e6]),
                                 min_size=n_voxel, max_size=n_voxel)))
    phi0 = draw(st.floats(-np.pi, np.pi))
    noise = draw(st.sampled_from([0.0, 1e-4, 0.05, 1.0]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    sig = amp[:, None] * np.exp(1j * (phi0 + p[None] * v[:, None]) - 0.5 * p[None] ** 2
                                * var[:, None])
    sig = sig + noise * (rng.normal(size=sig.shape) + 1j * rng.normal(size=sig.shape))
    s0 = amp.copy() if draw(st.booleans()) else None
    return PFGSignal(signal=sig, p=p, position=np.arange(n_voxel) * 1.27e-4, s0=s0,
                     attrs={"particle_radius_m": 3e-4})


@fuzz(150)
@given(raw_signals(), st.sampled_from(["gaussian", "parabola", "rotation"]),
       st.sampled_from(["real", "magnitude"]), st.one_of(st.none(), st.floats(50.0, 900.0)))
def test_process_never_raises_and_flags_every_nan(sig, model, fit_on, p_max):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        try:
            prof = process(sig, model=model, fit_on=fit_on, p_max=p_max)
        except InputError as err:  # only a fixed window too narrow for the p set is refused
            assert p_max is not None and err.field == "p_max", str(err)
            return
    assert prof.n_voxel == sig.n_voxel
    assert np.all(np.diff(prof.p) > 0)
    frame = prof.to_dataframe()
    for i, flag in enumerate(prof.flag):
        names = set(flag.split(";"))
        assert flag == "ok" or names <= set(prof.settings["flags"]), flag
        row = frame.iloc[i]
        nan_cols = [c for c in ("velocity_mm_per_s", "velocity_err_mm_per_s",
                                "variance_mm2_per_s2", "variance_err_mm2_per_s2",
                                "p_max_s_per_m", "amplitude", "chi2_red", "phase_offset_rad",
                                "s0", "noise_sigma") if not np.isfinite(row[c])]
        if nan_cols:
            assert names & NAN_FLAGS, f"voxel {i}: NaN in {nan_cols} but flag {flag!r}"
