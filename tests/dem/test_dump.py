"""Tests of granmri_core.dem.dump: LAMMPS/LIGGGHTS text dumps in, trajectory files out.

Dumps are written here from known arrays (repr() prints floats that round-trip), so reading
them back must return the arrays exactly.
"""

from __future__ import annotations

import gzip
import math

import numpy as np
import pytest

from granmri_core.dem import dump
from granmri_core.errors import FileFormatError, InputError
from granmri_core.formats.hdf5 import Geometry, read_trajectories

COUETTE = Geometry("couette", inner_radius=0.016, outer_radius=0.02365)
COLUMNS = ("id", "type", "x", "y", "z", "vx", "vy", "vz", "omegax", "omegay", "omegaz", "radius")


def write_dump(path, steps, scene, columns=COLUMNS, *, gz=False, time=None, fmt=repr,
               trailing=" ", box=((-0.03, 0.03), (-0.03, 0.03), (0.0, 0.003)), header_extra=""):
    """Write a LAMMPS 'dump custom' file of scene (dict of per-frame arrays) at the steps."""
    opener = gzip.open if gz else open
    with opener(path, "wt") as fh:
        for k, step in enumerate(steps):
            if time is not None:
                fh.write(f"ITEM: TIME\n{float(time[k])!r}\n")
            fh.write(f"{header_extra}ITEM: TIMESTEP\n{step}\nITEM: NUMBER OF ATOMS\n"
                     f"{len(scene['id'])}\nITEM: BOX BOUNDS ff ff pp\n")
            fh.write("".join(f"{lo!r} {hi!r}\n" for lo, hi in box))
            fh.write("ITEM: ATOMS " + " ".join(columns) + "\n")
            cols = []
            for c in columns:
                v = scene[c]
                v = v[k] if v.ndim == 2 else v
                cols.append([str(int(a)) for a in v] if c in ("id", "type") else
                            [fmt(float(a)) for a in v])
            fh.write("".join(" ".join(row) + trailing + "\n" for row in zip(*cols, strict=True)))


def make_scene(rng, n_frame, n_atom=20):
    """Random per-frame arrays keyed by LAMMPS column names; ids shuffled (file order)."""
    shape = (n_frame, n_atom)
    radius = rng.uniform(2.8e-4, 3.2e-4, n_atom)
    scene = {"id": rng.permutation(np.arange(1, n_atom + 1)) * 3,
             "type": rng.integers(1, 4, n_atom), "radius": radius, "diameter": 2.0 * radius,
             "c_extra": rng.normal(size=n_atom)}
    for c in ("x", "y", "z"):
        scene[c] = rng.uniform(-0.02, 0.02, shape)
        scene[c + "u"] = scene[c]
    for c in ("vx", "vy", "vz", "omegax", "omegay", "omegaz", "fx"):
        scene[c] = rng.normal(size=shape)
    return scene


def sorted_by_id(scene, key):
    order = np.argsort(scene["id"])
    v = scene[key]
    return v[:, order] if v.ndim == 2 else v[order]


BURSTS = np.r_[np.arange(0, 4501, 100), np.arange(100_000, 104_501, 100)]  # 2 x 46 frames


# --------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("columns", [
    COLUMNS,
    ("omegaz", "radius", "x", "id", "vy", "type", "omegax", "z", "vx", "omegay", "y", "vz"),
    ("id", "type", "xu", "yu", "zu", "fx", "omegax", "omegay", "omegaz", "diameter", "c_extra"),
])
def test_reads_back_exactly_any_column_order(tmp_path, columns):
    rng = np.random.default_rng(0)
    scene = make_scene(rng, BURSTS.size)
    path = tmp_path / "a.dump"
    write_dump(path, BURSTS, scene, columns)
    traj = dump.read_dump(path, window_s=4.5e-3, geometry=COUETTE, detect_fixed=False)
    assert traj.position.shape == (2, 46, 20, 3)
    for s in range(2):
        frames = slice(46 * s, 46 * (s + 1))
        for j, c in enumerate("xyz"):
            np.testing.assert_array_equal(traj.position[s, :, :, j], sorted_by_id(scene, c)[frames])
            np.testing.assert_array_equal(traj.omega[s, :, :, j],
                                          sorted_by_id(scene, "omega" + c)[frames])
        np.testing.assert_array_equal(traj.time[s], BURSTS[frames] * 1e-6)
    np.testing.assert_array_equal(traj.radius, sorted_by_id(scene, "radius"))
    if "vx" in columns:
        np.testing.assert_array_equal(traj.velocity[1, :, :, 2], sorted_by_id(scene, "vz")[46:])
    else:
        assert traj.velocity is None
    assert traj.attrs["radius_column"] == ("diameter" if "diameter" in columns else "radius")


def test_gzip_and_several_files_in_any_order(tmp_path):
    rng = np.random.default_rng(1)
    scene = make_scene(rng, BURSTS.size)
    first = {k: (v[:46] if v.ndim == 2 else v) for k, v in scene.items()}
    second = {k: (v[46:] if v.ndim == 2 else v) for k, v in scene.items()}
    write_dump(tmp_path / "w1.dump.gz", BURSTS[:46], first, gz=True)
    write_dump(tmp_path / "w0.dump", BURSTS[46:], second)
    traj = dump.read_dump([tmp_path / "w0.dump", tmp_path / "w1.dump.gz"], window_s=4.5e-3,
                          geometry=COUETTE, detect_fixed=False)
    np.testing.assert_array_equal(traj.position[0, :, :, 0], sorted_by_id(scene, "x")[:46])
    np.testing.assert_array_equal(traj.position[1, :, :, 1], sorted_by_id(scene, "y")[46:])


def test_import_writes_the_same_trajectories(tmp_path):
    rng = np.random.default_rng(2)
    scene = make_scene(rng, BURSTS.size)
    write_dump(tmp_path / "a.dump", BURSTS, scene)
    out = dump.import_dump(tmp_path / "a.dump", tmp_path / "t.h5", window_s=4.5e-3,
                           geometry=COUETTE, detect_fixed=False)
    traj = read_trajectories(out)
    np.testing.assert_array_equal(traj.position[1, :, :, 2], sorted_by_id(scene, "z")[46:])
    np.testing.assert_array_equal(traj.velocity[0, :, :, 0], sorted_by_id(scene, "vx")[:46])
    assert traj.attrs["window_grouping"] == "auto"
    assert traj.attrs["time_source"] == "timestep * timestep_s"
    assert traj.attrs["fixed_rule"] == "none"
    assert traj.attrs["box_height_m"] == pytest.approx(0.003)


def test_time_item_and_timestep_conversion(tmp_path):
    rng = np.random.default_rng(3)
    steps = np.arange(0, 901, 100)
    scene = make_scene(rng, steps.size)
    write_dump(tmp_path / "a.dump", steps, scene)
    traj = dump.read_dump(tmp_path / "a.dump", window_s=4.5e-3, geometry=COUETTE,
                          timestep_s=5e-6, detect_fixed=False)
    np.testing.assert_array_equal(traj.time[0], steps * 5e-6)
    times = 0.25 + np.arange(steps.size) * 7e-4
    write_dump(tmp_path / "b.dump", steps, scene, time=times)
    traj = dump.read_dump(tmp_path / "b.dump", window_s=2.1e-3, geometry=COUETTE,
                          detect_fixed=False)
    np.testing.assert_array_equal(traj.time.ravel(), times[:8])  # two windows of 4 frames
    assert traj.attrs["time_source"] == "ITEM: TIME"


def test_unparsed_padded_and_no_trailing_space(tmp_path):
    rng = np.random.default_rng(4)
    scene = make_scene(rng, 5)
    steps = np.arange(5) * 1000
    write_dump(tmp_path / "a.dump", steps, scene, fmt=lambda v: f"{v:24.17g}", trailing="")
    traj = dump.read_dump(tmp_path / "a.dump", window_s=4e-3, geometry=COUETTE,
                          detect_fixed=False)
    np.testing.assert_array_equal(traj.omega[0, :, :, 1], sorted_by_id(scene, "omegay"))


# --------------------------------------------------------------------------- windows
def test_every_s_windows_and_skipped_frames(tmp_path):
    rng = np.random.default_rng(5)
    steps = np.arange(0, 30_001, 500)  # continuous output every 0.5 ms for 30 ms
    scene = make_scene(rng, steps.size, 6)
    write_dump(tmp_path / "a.dump", steps, scene)
    traj = dump.read_dump(tmp_path / "a.dump", window_s=2e-3, every_s=0.01, geometry=COUETTE,
                          detect_fixed=False)
    np.testing.assert_allclose(traj.time[:, 0], [0.0, 0.01, 0.02, 0.03][: traj.n_sample])
    assert traj.n_sample == 3  # the window from 30 ms has one frame only
    assert traj.n_frame == 5
    assert traj.attrs["n_frames_skipped"] == steps.size - 3 * 5 - 1
    assert traj.attrs["n_frames_dropped"] == 1
    np.testing.assert_array_equal(traj.position[2, :, :, 0], sorted_by_id(scene, "x")[40:45])


def test_auto_windows_tile_bursts_and_drop_incomplete(tmp_path):
    rng = np.random.default_rng(6)
    # bursts of 47 frames (4.6 ms): one window each, its 47th frame starts a window that the
    # gap drops; a last burst of 10 frames is incomplete
    steps = np.r_[np.arange(0, 4601, 100), np.arange(100_000, 104_601, 100),
                  np.arange(200_000, 200_901, 100)]
    scene = make_scene(rng, steps.size, 5)
    write_dump(tmp_path / "a.dump", steps, scene)
    traj = dump.read_dump(tmp_path / "a.dump", window_s=4.5e-3, geometry=COUETTE,
                          detect_fixed=False)
    assert traj.n_sample == 2 and traj.n_frame == 46
    np.testing.assert_allclose(traj.time[:, 0], [0.0, 0.1])
    assert traj.attrs["n_frames_dropped"] == 1 + 1 + 10


def test_no_complete_window_is_an_input_error(tmp_path):
    rng = np.random.default_rng(7)
    write_dump(tmp_path / "a.dump", np.arange(0, 2001, 100), make_scene(rng, 21, 4))
    with pytest.raises(InputError, match="window_s"):
        dump.read_dump(tmp_path / "a.dump", window_s=4.5e-3, geometry=COUETTE)
    with pytest.raises(InputError, match="every_s"):
        dump.read_dump(tmp_path / "a.dump", window_s=4.5e-3, every_s=1e-3, geometry=COUETTE)


# --------------------------------------------------------------------------- glued particles
def _wall_scene(n_frame_times, rng):
    """4 glued outer (static), 4 glued inner (rigid rotation), 4 free particles."""
    t = n_frame_times
    omega_wall = 41e-3 / 0.016
    r_in, r_out, n = 0.016 + 3e-4, 0.02365 - 3e-4, 12
    th0 = rng.uniform(0, 2 * np.pi, n)
    r = np.r_[np.full(4, r_out), np.full(4, r_in), rng.uniform(0.0175, 0.022, 4)]
    rate = np.r_[np.zeros(4), np.full(4, omega_wall), np.full(4, 0.3)]
    th = th0[None, :] + rate[None, :] * t[:, None]
    wobble = np.r_[np.zeros(8), rng.normal(0, 1e-5, 4)]
    r_t = r[None, :] + wobble[None, :] * np.sin(400 * t)[:, None]
    scene = {"id": np.arange(1, n + 1), "type": np.r_[np.full(4, 3), np.full(4, 2), np.ones(4)],
             "x": r_t * np.cos(th), "y": r_t * np.sin(th), "z": np.broadcast_to(rng.uniform(
                 0, 3e-3, n), (t.size, n)).copy(), "radius": np.full(n, 3e-4)}
    for c in ("vx", "vy", "vz", "omegax", "omegay", "omegaz"):
        scene[c] = np.zeros((t.size, n))
    return scene


def test_fixed_by_motion_and_by_type(tmp_path):
    rng = np.random.default_rng(8)
    scene = _wall_scene(BURSTS * 1e-6, rng)
    write_dump(tmp_path / "a.dump", BURSTS, scene, fmt=lambda v: f"{v:.10g}")
    want = np.r_[np.ones(8, bool), np.zeros(4, bool)]
    traj = dump.read_dump(tmp_path / "a.dump", window_s=4.5e-3, geometry=COUETTE)
    np.testing.assert_array_equal(traj.fixed, want)
    assert traj.attrs["fixed_rule"] == "motion"
    assert 1e-13 < traj.attrs["fixed_tolerance_m"] < 1e-10  # 4 quanta of 10 printed digits
    # LAMMPS's default %g (6 digits): the tolerance follows the printed precision
    write_dump(tmp_path / "g.dump", BURSTS, scene, fmt=lambda v: f"{v:g}")
    traj = dump.read_dump(tmp_path / "g.dump", window_s=4.5e-3, geometry=COUETTE)
    np.testing.assert_array_equal(traj.fixed, want)
    traj = dump.read_dump(tmp_path / "a.dump", window_s=4.5e-3, geometry=COUETTE,
                          fixed_types=[2, 3])
    np.testing.assert_array_equal(traj.fixed, want)
    assert traj.attrs["fixed_rule"] == "type" and traj.attrs["fixed_types"] == "[2, 3]"


# --------------------------------------------------------------------------- errors
def _good(tmp_path, name="a.dump", **kw):
    rng = np.random.default_rng(9)
    scene = make_scene(rng, 10, 4)
    path = tmp_path / name
    write_dump(path, np.arange(10) * 500, scene, **kw)
    return path, path.read_text().splitlines(keepends=True)


def _read(path, **kw):
    return dump.read_dump(path, window_s=4.5e-3, geometry=COUETTE, detect_fixed=False, **kw)


def test_missing_columns(tmp_path):
    path, _ = _good(tmp_path, columns=("id", "x", "y", "z", "omegax", "omegay", "radius"))
    with pytest.raises(FileFormatError, match=r"a\.dump:1: ITEM: ATOMS .*omegaz"):
        _read(path)
    path, _ = _good(tmp_path, "b.dump", columns=("id", "x", "y", "z", "omegax", "omegay", "omegaz"))
    with pytest.raises(FileFormatError, match=r"radius \(or diameter\)"):
        _read(path)
    path, _ = _good(tmp_path, "c.dump", columns=("id", "x", "y", "z", "omegax", "omegay", "omegaz",
                                                  "radius"))
    with pytest.raises(FileFormatError, match=r"type \(for fixed_types\)"):
        _read(path, fixed_types=[2])


def test_ragged_rows(tmp_path):
    path, lines = _good(tmp_path)
    lines[12] = lines[12].rstrip("\n") + " 7.0\n"  # frame 2's 3rd atom row (line 13)
    (tmp_path / "long.dump").write_text("".join(lines))
    with pytest.raises(FileFormatError, match=r"long\.dump:13: atom row = '13 fields': exp"):
        _read(tmp_path / "long.dump")
    _, lines = _good(tmp_path)
    lines[22] = " ".join(lines[22].split()[:-2]) + "\n"  # frame 2, line 23
    (tmp_path / "short.dump").write_text("".join(lines))
    with pytest.raises(FileFormatError,
                       match=r"short\.dump:23: atom row = '10 fields': expected 12 .*ragged"):
        _read(tmp_path / "short.dump")
    _, lines = _good(tmp_path)
    lines[11] = lines[11].replace(lines[11].split()[3], "abc", 1)
    (tmp_path / "text.dump").write_text("".join(lines))
    with pytest.raises(FileFormatError, match=r"text\.dump:12: atom row"):
        _read(tmp_path / "text.dump")


def test_non_monotonic_timesteps(tmp_path):
    rng = np.random.default_rng(10)
    write_dump(tmp_path / "a.dump", [0, 500, 1000, 900, 1500], make_scene(rng, 5, 4))
    with pytest.raises(FileFormatError, match=r"a\.dump:40: ITEM: TIMESTEP = 900: .*increase"):
        _read(tmp_path / "a.dump")
    write_dump(tmp_path / "b.dump", [0, 500, 1000], make_scene(rng, 3, 4))
    write_dump(tmp_path / "c.dump", [1000, 1500], make_scene(rng, 2, 4))
    with pytest.raises(FileFormatError, match=r"c\.dump:1: ITEM: TIMESTEP = 1000"):
        _read([tmp_path / "b.dump", tmp_path / "c.dump"])


def test_atoms_appearing_or_disappearing(tmp_path):
    rng = np.random.default_rng(11)
    scene = make_scene(rng, 4, 5)
    write_dump(tmp_path / "a.dump", [0, 500], {k: (v[:2] if v.ndim == 2 else v)
                                               for k, v in scene.items()})
    fewer = {k: (v[2:, :4] if v.ndim == 2 else v[:4]) for k, v in scene.items()}
    write_dump(tmp_path / "b.dump", [1000, 1500], fewer)
    with pytest.raises(FileFormatError, match=r"b\.dump:1: ITEM: NUMBER OF ATOMS = 4: .*disappear"):
        _read([tmp_path / "a.dump", tmp_path / "b.dump"])
    other = dict(scene)
    other["id"] = scene["id"].copy()
    other["id"][0] = 999
    write_dump(tmp_path / "c.dump", [1000, 1500], {k: (v[2:] if v.ndim == 2 else v)
                                                   for k, v in other.items()})
    with pytest.raises(FileFormatError, match=r"c\.dump:1: id = 'id 999 not in the first frame'"):
        _read([tmp_path / "a.dump", tmp_path / "c.dump"])
    dup = dict(scene)
    dup["id"] = np.r_[scene["id"][:4], scene["id"][0]]
    write_dump(tmp_path / "d.dump", [0, 500], dup)
    with pytest.raises(FileFormatError, match=r"d\.dump:1: id = .*unique"):
        _read(tmp_path / "d.dump")


def test_truncated_last_frame(tmp_path):
    path, lines = _good(tmp_path)
    (tmp_path / "rows.dump").write_text("".join(lines[:-2]))
    with pytest.raises(FileFormatError, match=r"rows\.dump:118: atom rows = 'truncated last frame"):
        _read(tmp_path / "rows.dump")
    (tmp_path / "cut.dump").write_text("".join(lines)[:-30])
    with pytest.raises(FileFormatError, match=r"cut\.dump:130: atom row = '\d+ fields'.*truncated"):
        _read(tmp_path / "cut.dump")
    (tmp_path / "head.dump").write_text("".join(lines[:-6]))
    with pytest.raises(FileFormatError, match=r"head\.dump:118: frame header .*truncated"):
        _read(tmp_path / "head.dump")
    data = gzip.compress("".join(lines).encode())
    (tmp_path / "z.dump.gz").write_bytes(data[: len(data) // 2])
    with pytest.raises(FileFormatError, match=r"z\.dump\.gz:\d+: file = .*gzip"):
        _read(tmp_path / "z.dump.gz")


def test_other_header_errors(tmp_path):
    path, _ = _good(tmp_path, header_extra="ITEM: UNITS\nlj\n")
    with pytest.raises(FileFormatError, match=r"a\.dump:2: ITEM: UNITS = 'lj'"):
        _read(path)
    with pytest.raises(FileFormatError, match="not found"):
        _read(tmp_path / "missing.dump")
    (tmp_path / "e.dump").write_text("")
    with pytest.raises(FileFormatError, match=r"e\.dump: file = 'empty'"):
        _read(tmp_path / "e.dump")


def test_windows_with_different_frame_counts(tmp_path):
    rng = np.random.default_rng(12)
    steps = np.r_[np.arange(0, 4501, 100), np.arange(100_000, 104_501, 300)]
    write_dump(tmp_path / "a.dump", steps, make_scene(rng, steps.size, 3))
    with pytest.raises(FileFormatError, match=r"a\.dump:\d+: window = '16 frames"):
        _read(tmp_path / "a.dump")


def test_import_error_leaves_no_output(tmp_path):
    path, lines = _good(tmp_path)
    (tmp_path / "bad.dump").write_text("".join(lines[:-2]))
    out = tmp_path / "t.h5"
    with pytest.raises(FileFormatError):
        dump.import_dump(tmp_path / "bad.dump", out, window_s=1e-3, geometry=COUETTE)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.dump", "bad.dump"]


def test_streaming_memory_is_one_window(tmp_path, monkeypatch):
    """import_dump hands windows to the writer one at a time; it never stacks them."""
    rng = np.random.default_rng(13)
    steps = np.concatenate([np.arange(0, 4501, 500) + k * 100_000 for k in range(6)])
    write_dump(tmp_path / "a.dump", steps, make_scene(rng, steps.size, 8))
    seen = []
    real = dump._TrajectoryAppender.append

    def spy(self, win):
        seen.append(win.position.shape)
        real(self, win)

    monkeypatch.setattr(dump._TrajectoryAppender, "append", spy)
    out = dump.import_dump(tmp_path / "a.dump", tmp_path / "t.h5", window_s=4.5e-3,
                           geometry=COUETTE)
    assert seen == [(10, 8, 3)] * 6
    assert read_trajectories(out).n_sample == 6
    assert math.isclose(read_trajectories(out).time[5, 0], 0.5)


def test_frames_must_stay_consistent(tmp_path):
    rng = np.random.default_rng(14)
    scene = make_scene(rng, 4, 3)
    first = {k: (v[:2] if v.ndim == 2 else v) for k, v in scene.items()}
    later = {k: (v[2:] if v.ndim == 2 else v) for k, v in scene.items()}
    write_dump(tmp_path / "a.dump", [0, 500], first)
    write_dump(tmp_path / "cols.dump", [1000, 1500], later, COLUMNS[:-1] + ("diameter",))
    with pytest.raises(FileFormatError, match=r"cols\.dump:1: ITEM: ATOMS .*columns of the first"):
        _read([tmp_path / "a.dump", tmp_path / "cols.dump"])
    grown = dict(later)
    grown["radius"] = later["radius"] * 1.01
    write_dump(tmp_path / "grow.dump", [1000, 1500], grown)
    with pytest.raises(FileFormatError, match=r"grow\.dump:1: radius = .*constant"):
        _read([tmp_path / "a.dump", tmp_path / "grow.dump"])
    retyped = dict(later)
    retyped["type"] = later["type"] + 1
    write_dump(tmp_path / "type.dump", [1000, 1500], retyped)
    with pytest.raises(FileFormatError, match=r"type\.dump:1: type = .*constant"):
        _read([tmp_path / "a.dump", tmp_path / "type.dump"])
    write_dump(tmp_path / "time.dump", [1000, 1500], later, time=[1e-3, 1.5e-3])
    with pytest.raises(FileFormatError, match=r"time\.dump:1: ITEM: TIME .*every frame"):
        _read([tmp_path / "a.dump", tmp_path / "time.dump"])
    write_dump(tmp_path / "item.dump", [0, 500], first, header_extra="ITEM: ENTRIES c_1\n")
    with pytest.raises(FileFormatError, match=r"item\.dump:1: frame header = 'ITEM: ENTRIES"):
        _read(tmp_path / "item.dump")
