"""Headless tests of the dashboard state and store (granmri_app.state, .store, .data): no browser.

The store must fit exactly as :func:`granmri_core.processing.process.process` does for the same
settings (it is the same code path, so arrays compare equal), keep the file picker
inside the served folders, and validate uploads. A few checks against independent
truth (the synthetic signal's known variance) guard the unit conversions.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest
from conftest import REPO, scene_profile, scene_signal

from granmri_app.data import (
    DEFAULT_MAX_UPLOAD_BYTES,
    DataSet,
    FileCatalog,
    load_dataset,
    read_profile_table,
    save_upload,
)
from granmri_app.state import NO_REFERENCE
from granmri_app.store import DataStore
from granmri_core.errors import FileFormatError, InputError
from granmri_core.formats.hdf5 import (
    Geometry,
    PFGSignal,
    Trajectories,
    write_signal,
    write_trajectories,
)
from granmri_core.processing.decompose import TranslationalProfile
from granmri_core.processing.process import process
from granmri_core.signal.models import signal as model_signal

RADIUS = 0.22e-3


def dem_frame(n=30) -> pd.DataFrame:
    y = np.linspace(0.1e-3, 7.5e-3, n)
    v, var = scene_profile(y)
    trans = 0.7 * var
    return pd.DataFrame({"position_mm": y * 1e3, "velocity_mm_per_s": v * 1e3,
                         "variance_mm2_per_s2": trans * 1e6,
                         "variance_err_mm2_per_s2": 0.02 * trans * 1e6,
                         "omega_variance_rad2_per_s2": (var - trans) / (0.4 * RADIUS**2)})


def add_signal(st, name="exp", sig=None) -> PFGSignal:
    sig = scene_signal() if sig is None else sig
    st.add(DataSet(name=name, kind="signal", role="experiment", signal=sig))
    return sig


PROFILE_FIELDS = ("velocity", "velocity_err", "variance", "variance_err", "p_max", "n_points",
                  "amplitude", "scan_p_max", "scan_variance", "scan_variance_err")


def assert_same_profile(got, want):
    for name in PROFILE_FIELDS:
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    np.testing.assert_array_equal(got.flag, want.flag)


# --------------------------------------------------------------------------- fitting
@pytest.mark.parametrize("changes, core_kwargs", [
    ({}, {"p_max": None, "model": "cumulant", "fit_on": "real"}),
    ({"p_max": 150.0}, {"p_max": 150.0, "model": "cumulant", "fit_on": "real"}),
    ({"p_max": 120.0, "model": "parabola", "fit_on": "magnitude"},
     {"p_max": 120.0, "model": "parabola", "fit_on": "magnitude"}),
    ({"auto_window": False, "p_max": 200.0, "model": "rotation"},
     {"p_max": 200.0, "model": "rotation", "fit_on": "real", "radius": RADIUS}),
])
def test_settings_change_profile_exactly_as_core(store, changes, core_kwargs):
    sig = add_signal(store)
    store.state.fit.param.update(**changes)
    assert store.state.error == ""
    want = process(sig, radius=core_kwargs.pop("radius", None), **core_kwargs)
    assert_same_profile(store.results["exp"], want)
    table = store.profile_table()
    frame = want.to_dataframe()
    for col in ("position_mm", "velocity_mm_per_s", "variance_mm2_per_s2",
                "variance_err_mm2_per_s2"):
        np.testing.assert_array_equal(table[col].to_numpy(), frame[col].to_numpy())


def test_window_change_changes_profile(store):
    add_signal(store)
    fit = store.state.fit
    fit.model = "gaussian"  # the cumulant model snaps the window to the sampled |p|
    fit.p_max = 300.0
    wide = store.results["exp"].variance.copy()
    fit.p_max = 60.0
    narrow = store.results["exp"].variance
    assert fit.auto_window is False
    assert np.all(store.results["exp"].p_max == 60.0)
    assert not np.array_equal(wide, narrow)


def test_moving_the_slider_leaves_auto_mode(store):
    add_signal(store)
    fit = store.state.fit
    assert fit.auto_window and store.settings()["p_max"] is None
    fit.p_max = 140.0
    assert not fit.auto_window and store.settings()["p_max"] == 140.0
    fit.auto_window = True
    assert store.settings()["p_max"] is None


def test_variance_in_display_units_matches_truth(store):
    """Independent truth: the synthetic scene's variance, in mm^2/s^2 (noise-free signal)."""
    sig = add_signal(store, sig=scene_signal(noise=0.0))
    store.state.fit.p_max = 100.0
    table = store.profile_table()
    _, var = scene_profile(sig.position)
    np.testing.assert_allclose(table["variance_mm2_per_s2"], var * 1e6, rtol=1e-3)
    v = store.voxel_data()
    i = v["voxel"]
    assert v["variance_mm2_per_s2"] == pytest.approx(var[i] * 1e6, rel=1e-3)
    vel, _ = scene_profile(sig.position[i])
    assert v["velocity_mm_per_s"] == pytest.approx(vel * 1e3, rel=1e-6)
    # the fitted curve is the model at the fitted variance (Gaussian, amplitude ~1)
    np.testing.assert_allclose(v["fit_y"], np.exp(-0.5 * v["fit_p"] ** 2 * var[i]), atol=2e-3)
    # the phase line has the fitted velocity as slope, through the origin
    slope = np.polyfit(v["p"], v["phase_line"], 1)[0]
    assert slope == pytest.approx(vel, rel=1e-6)


def test_plot_data_come_from_the_profile(store):
    add_signal(store)
    store.state.fit.model = "gaussian"  # the cumulant model snaps the window to the sampled |p|
    store.state.fit.p_max = 150.0
    store.state.voxel = 7
    prof = store.results["exp"]
    heat = store.heatmap()
    np.testing.assert_array_equal(heat["magnitude"], np.abs(prof.signal_normalised))
    np.testing.assert_array_equal(heat["p"], prof.p)
    scan = store.scan_data()
    np.testing.assert_array_equal(scan["variance_mm2_per_s2"], prof.scan_variance[7] * 1e6)
    assert scan["p_max"] == 150.0
    np.testing.assert_array_equal(store.voxel_data()["phase"], prof.phase_unwrapped[7])


def test_translational_reference_gives_omega_profile(store, tmp_path):
    sig = add_signal(store)
    frame = dem_frame()
    csv = tmp_path / "dem.csv"
    frame.to_csv(csv, index=False)
    assert store.load_file(f"{tmp_path.name}/dem.csv") is not None
    assert store.datasets["dem"].role == "DEM average"
    assert "dem" in store.reference_names()
    store.state.fit.param.update(translational="dem", model="rotation", p_max=150.0)
    assert store.state.error == ""
    ref = TranslationalProfile(position=frame["position_mm"].to_numpy() * 1e-3,
                               variance=frame["variance_mm2_per_s2"].to_numpy() * 1e-6,
                               variance_err=frame["variance_err_mm2_per_s2"].to_numpy() * 1e-6)
    want = process(sig, p_max=150.0, model="rotation", radius=RADIUS, translational=ref)
    got = store.results["exp"]
    assert_same_profile(got, want)
    np.testing.assert_array_equal(got.omega_variance, want.omega_variance)
    table = store.profile_table()
    exp_rows = table[table["dataset"] == "exp"]
    np.testing.assert_array_equal(exp_rows["omega_variance_rad2_per_s2"], want.omega_variance)
    # the DEM's translational variance overlays as loaded, as its translational part (its
    # apparent kappa_2 needs a radius the table lacks: not drawn)
    dem_rows = table[table["dataset"] == "dem translational"]
    np.testing.assert_array_equal(dem_rows["variance_mm2_per_s2"], frame["variance_mm2_per_s2"])
    assert table.loc[table["dataset"] == "dem", "variance_mm2_per_s2"].isna().all()


def test_export_csv_is_the_core_csv(store, tmp_path):
    sig = add_signal(store)
    store.state.fit.param.update(p_max=120.0, model="parabola")
    out = tmp_path / "core.csv"
    process(sig, p_max=120.0, model="parabola").to_csv(out)
    assert store.export_csv() == out.read_bytes()
    assert store.export_name(".csv") == "exp_profile.csv"


def test_failed_fit_is_reported_and_app_continues(store):
    add_signal(store)
    store.state.fit.p_max = 1.0  # holds one p value: the core refuses
    assert "Fit failed" in store.state.error and "p_max" in store.state.error
    assert "exp" in store.fit_errors and "exp" not in store.results
    assert store.voxel_data()["flag"] == "no fit"
    with pytest.raises(InputError, match="fitted signal"):
        store.export_csv()
    store.state.fit.p_max = 150.0
    assert store.state.error == "" and "exp" in store.results


def test_cache_returns_same_profile_object(store):
    add_signal(store)
    store.state.fit.p_max = 150.0
    first = store.results["exp"]
    store.state.fit.p_max = 200.0
    store.state.fit.p_max = 150.0
    assert store.results["exp"] is first


# --------------------------------------------------------------------------- catalog
@pytest.fixture
def tree(tmp_path):
    root = tmp_path / "served"
    (root / "sub").mkdir(parents=True)
    (root / ".hidden").mkdir()
    outside = tmp_path / "secret.h5"
    write_signal(outside, scene_signal(n_voxel=4))
    write_signal(root / "a.h5", scene_signal(n_voxel=4))
    dem_frame().to_csv(root / "sub" / "b.csv", index=False)
    (root / "notes.txt").write_text("not data")
    (root / ".hidden" / "c.h5").write_bytes(b"x")
    os.symlink(outside, root / "link_out.h5")
    os.symlink(root / "a.h5", root / "sub" / "link_in.h5")
    os.symlink(tmp_path, root / "dir_out")
    return root, outside


def test_catalog_lists_only_files_inside(tree):
    root, _ = tree
    cat = FileCatalog([root])
    assert cat.keys() == ["served/a.h5", "served/sub/b.csv", "served/sub/link_in.h5"]
    assert cat.resolve("served/sub/link_in.h5") == (root / "a.h5").resolve()


@pytest.mark.parametrize("key, match", [
    ("served/../secret.h5", r"'\.\.' is refused"),
    ("served/sub/../../secret.h5", r"'\.\.' is refused"),
    ("/etc/passwd", "absolute paths are refused"),
    ("~/secret.h5", "absolute paths are refused"),
    ("served/link_out.h5", "a link points outside"),
    ("served/dir_out/secret.h5", "a link points outside"),
    ("other/a.h5", "inside the served folders"),
    ("served/missing.h5", "an existing file"),
    ("served/notes.txt", r"\.h5/\.hdf5/\.mrd/\.csv/\.npz/\.mat file"),
    ("", "inside the served folders"),
])
def test_catalog_refuses_escapes(tree, key, match):
    root, _ = tree
    with pytest.raises(InputError, match=match):
        FileCatalog([root]).resolve(key)


def test_catalog_single_files_and_missing_paths(tree, tmp_path):
    root, outside = tree
    cat = FileCatalog([outside])
    assert cat.keys() == ["secret.h5"] and cat.resolve("secret.h5") == outside.resolve()
    with pytest.raises(InputError, match="existing file or folder"):
        FileCatalog([tmp_path / "nope"])
    with pytest.raises(InputError, match="a folder or a"):
        FileCatalog([root / "notes.txt"])


def test_state_file_picker_goes_through_the_catalog(tree):
    root, _ = tree
    st = DataStore([root])
    try:
        assert st.state.param.file.objects == FileCatalog([root]).keys()
        assert st.load_file("served/../secret.h5") is None
        assert "'..' is refused" in st.state.error
        assert st.load_file("served/a.h5").kind == "signal"
        assert st.state.error == ""
    finally:
        st.close()


def test_empty_served_folder_gives_a_message(tmp_path):
    st = DataStore([tmp_path])
    try:
        assert st.state.file is None and "No data files" in st.state.message
        assert st.load_file() is None and "No served file" in st.state.error
    finally:
        st.close()


# --------------------------------------------------------------------------- uploads
def test_upload_size_cap(tmp_path):
    data = b"a" * 101
    with pytest.raises(InputError, match="at most 100 bytes"):
        save_upload("x.csv", data, tmp_path, max_bytes=100)
    assert not list(tmp_path.iterdir())
    assert DEFAULT_MAX_UPLOAD_BYTES == 200 * 2**20


@pytest.mark.parametrize("name, data, match", [
    ("x.csv", b"", "non-empty"),
    ("x.exe", b"MZ", r"\.h5/\.hdf5/\.mrd/\.csv"),
    ("noext", b"abc", r"\.h5/\.hdf5/\.mrd/\.csv"),
    ("x.h5", b"not an hdf5 file", "no HDF5 signature"),
    ("x.csv", b"\x89\xff\x00\x01binary" * 10, "UTF-8 text CSV"),
])
def test_upload_validation(tmp_path, name, data, match):
    with pytest.raises(InputError, match=match):
        save_upload(name, data, tmp_path)


def test_upload_stays_in_upload_dir(tmp_path):
    target = tmp_path / "up"
    path = save_upload("../../evil name!.csv", "position_mm,variance_mm2_per_s2\n1,2\n", target)
    assert path.parent == target and path.name == "evil_name.csv"
    again = save_upload("evil name!.csv", b"a", target)
    assert again.name == "evil_name-2.csv"


@pytest.mark.parametrize("content, match", [
    ("a,b\n1,2\n", "position_mm"),
    ("position_mm\n1\n", "velocity_mm_per_s, variance_mm2_per_s2"),
    ("position_mm,variance_mm2_per_s2\n1,abc\n", "variance_mm2_per_s2 = 'abc'"),
    ("position_mm,variance_mm2_per_s2\n", "at least one data row"),
    ("", "a CSV table"),
])
def test_profile_csv_validation(tmp_path, content, match):
    path = tmp_path / "p.csv"
    path.write_text(content)
    with pytest.raises(FileFormatError, match=match):
        read_profile_table(path)


def test_load_dataset_kinds_and_roles(tmp_path):
    sim = scene_signal(source="simulation", case="rotation")
    write_signal(tmp_path / "s.h5", sim)
    assert load_dataset(tmp_path / "s.h5").role == "case 2 (rotation)"
    process(scene_signal(), p_max=150.0).to_csv(tmp_path / "fit.csv")
    assert load_dataset(tmp_path / "fit.csv").role == "profile"
    dem_frame().to_csv(tmp_path / "dem.csv", index=False)
    assert load_dataset(tmp_path / "dem.csv").role == "DEM average"
    import h5py
    with h5py.File(tmp_path / "other.h5", "w") as h5:
        h5.attrs["granmri_kind"] = "something_else"
    with pytest.raises(FileFormatError, match="granmri_kind"):
        load_dataset(tmp_path / "other.h5")


def test_bad_upload_sets_error_and_app_keeps_working(tmp_path):
    st = DataStore([tmp_path], upload_dir=tmp_path / "up", max_upload_bytes=10_000_000)
    try:
        assert st.upload("broken.h5", b"\x89HDF\r\n\x1a\n" + b"\0" * 100) is None
        error = st.state.error
        assert "Upload of 'broken.h5' refused" in error and "unreadable" in error
        assert not st.datasets and not list((tmp_path / "up").iterdir())
        good = tmp_path / "good.h5"
        write_signal(good, scene_signal())
        ds = st.upload("good.h5", good.read_bytes())
        assert ds is not None and st.state.error == "" and st.state.dataset == "good"
        assert "good" in st.results
        small = DataStore([tmp_path], upload_dir=tmp_path / "up2", max_upload_bytes=100)
        assert small.upload("good.h5", good.read_bytes()) is None
        assert "at most 100 bytes" in small.state.error
        small.close()
    finally:
        st.close()


# --------------------------------------------------------------------------- trajectories
def tiny_trajectories(n_s: int = 2) -> Trajectories:
    gen = np.random.default_rng(3)
    n_pt = 20
    t = np.arange(n_s)[:, None] * 0.1 + np.linspace(0.0, 5e-3, 11)[None, :]
    x0 = gen.uniform([-1e-3, 0.2e-3, -1e-3], [1e-3, 1.8e-3, 1e-3], size=(n_s, 1, n_pt, 3))
    v = np.zeros((n_s, 1, n_pt, 3))
    v[..., 0] = gen.normal(0.01, 0.004, size=(n_s, 1, n_pt))
    pos = x0 + v * (t - t[:, :1])[:, :, None, None]
    omega = np.broadcast_to(gen.normal(0.0, 30.0, size=(n_s, 1, n_pt, 3)), pos.shape).copy()
    box = Geometry("box", box_min=(-1e-3, 0.0, -1e-3), box_max=(1e-3, 2e-3, 1e-3))
    return Trajectories(time=t, position=pos, omega=omega, radius=np.full(n_pt, 0.2e-3),
                        geometry=box, velocity=np.broadcast_to(v, pos.shape).copy())


def test_simulate_trajectories_adds_three_cases(tmp_path):
    write_trajectories(tmp_path / "traj.h5", tiny_trajectories())
    st = DataStore([tmp_path])
    try:
        ds = st.load_file(f"{tmp_path.name}/traj.h5")
        assert ds.kind == "trajectories"
        seen = []
        products = st.simulate_products("traj", progress=lambda f, t: seen.append(f))
        assert [p.role for p in products] == ["case 1 (translation)", "case 2 (rotation)",
                                              "case 3 (both)"]
        # determinate: one step per chunk of samples (app.tasks), cancellable between them
        assert seen[0] == 0.0 and seen[-1] == 1.0 and None not in seen and len(seen) > 3
        assert seen == sorted(seen)
        st.add_products(products)
        assert st.reference_names() == ["traj case 1 (translation)"]
        assert set(st.results) == {p.name for p in products}
    finally:
        st.close()


def test_average_trajectories_adds_the_core_dem_profile(tmp_path):
    from granmri_core.dem.average import average

    write_trajectories(tmp_path / "traj.h5", tiny_trajectories())
    st = DataStore([tmp_path])
    try:
        st.load_file(f"{tmp_path.name}/traj.h5")
        products = st.run_products("average", "traj")
        assert [p.name for p in products] == ["traj DEM average"] and st.state.error == ""
        assert products[0].role == "DEM average" and not st.state.busy
        want = average(tmp_path / "traj.h5", progress=False).to_dataframe()
        pd.testing.assert_frame_equal(st.datasets["traj DEM average"].frame, want)
        assert "traj DEM average" in st.reference_names()
        # a failing core is reported, not raised
        assert st.run_products("average", "traj", voxel_size=-1.0) == []
        assert "Average of traj failed" in st.state.error and not st.state.busy
    finally:
        st.close()


# --------------------------------------------------------------------------- boundaries
def test_state_and_core_do_not_import_panel():
    code = ("import sys, granmri_app.state, granmri_app.store, granmri_app.plotdata, "
            "granmri_app.data, granmri_app.export, "
            "granmri_core.cli; "
            "granmri_core.cli.build_parser(); "
            "bad = [m for m in ('panel', 'holoviews', 'bokeh') if m in sys.modules]; "
            "sys.exit(f'imported {bad}' if bad else 0)")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                          text=True, timeout=60)
    assert done.returncode == 0, done.stderr + done.stdout


def test_serve_cli_validates_before_serving(tmp_path, capsys):
    from granmri_core.cli import main

    assert main(["serve", str(tmp_path / "missing")]) == 2
    assert "existing file or folder" in capsys.readouterr().err
    assert main(["serve", "--port", "70000"]) == 2
    assert "0..65535" in capsys.readouterr().err
    assert main(["serve", "--max-upload-mb", "0"]) == 2
    help_text = subprocess.run([sys.executable, "-m", "granmri_core", "serve", "--help"],
                               cwd=REPO, capture_output=True, text=True, timeout=60).stdout
    assert "--port" in help_text and "127.0.0.1" in help_text and "--show" in help_text


def test_no_reference_default(store):
    assert store.state.fit.translational == NO_REFERENCE and store.reference_for("x") is None


# --------------------------------------------------------------------------- headless layout
# (Panel imported here only: the state and store above never need it.)
def test_dashboard_builds_and_exports(tmp_path):
    pytest.importorskip("panel")
    from bokeh.document import Document

    from granmri_app.main import create_app

    write_signal(tmp_path / "exp.h5", scene_signal())
    dem_frame().to_csv(tmp_path / "dem.csv", index=False)
    app = create_app([tmp_path / "exp.h5", tmp_path / "dem.csv"])  # named files load at start
    try:
        st = app.store
        assert set(st.datasets) == {"exp", "dem"} and st.state.dataset == "exp"
        import panel as pn

        pn.panel(app).get_root(Document())  # the whole layout renders to Bokeh models
        st.state.fit.p_max = 150.0
        plots = app.plots
        assert plots._inventory == ((("exp", "experiment"), ("dem", "DEM average"),
                                     ("dem translational", "DEM translational ⟨u²⟩")), False)
        assert "v = " in plots.summary.object and "150" in plots.summary.object
        csv = app.export._csv().getvalue()
        assert csv == st.export_csv()
        html = app.export._html().getvalue().decode()
        assert html.lstrip().lower().startswith("<!doctype html") and "granmri" in html
        assert "cdn.bokeh.org" not in html  # self-contained (inline resources)
        pytest.importorskip("matplotlib")
        png = app.export._png().getvalue()
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        assert st.state.error == ""
    finally:
        app.store.close()


def test_dashboard_simulates_in_a_worker_thread(tmp_path):
    pytest.importorskip("panel")
    import asyncio

    from granmri_app.main import create_app

    write_trajectories(tmp_path / "traj.h5", tiny_trajectories())
    app = create_app([tmp_path])
    try:
        app.store.load_file(f"{tmp_path.name}/traj.h5")
        controls = app.data
        assert controls.trajectory.options == ["traj"] and not controls.simulate_button.disabled
        asyncio.run(controls._run("simulate"))
        assert app.store.names("signal") == ["traj case 1 (translation)", "traj case 2 (rotation)",
                                             "traj case 3 (both)"]
        assert not app.state.busy and not controls.progress.visible
        assert "case 3 (both)" in controls.inventory.object
    finally:
        app.close()


def test_serve_binds_localhost_and_serves_the_page(tmp_path):
    pytest.importorskip("panel")
    import socket
    import urllib.request

    from granmri_app.main import serve

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = serve([tmp_path], port=port, threaded=True)
    try:
        html = ""
        for _ in range(100):  # the server thread binds asynchronously
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=10) as resp:
                    html = resp.read().decode()
                break
            except OSError:
                import time
                time.sleep(0.1)
        assert "granmri dashboard" in html
    finally:
        server.stop()
    with pytest.raises(InputError, match="existing file or folder"):
        serve([tmp_path / "missing"], port=port, threaded=True)


def test_case2_omega_from_apparent_variance_and_reference_rules(store):
    """Independent truth: a rotation-only signal with known <omega^2> (Eq. 14 inverse)."""
    y = np.linspace(0.1e-3, 7.5e-3, 16)
    omega2 = 800.0 * np.exp(-y / 2e-3)
    p = np.linspace(-330.0, 330.0, 48)
    s = 1000.0 * model_signal(p[None, :], 0.01, 0.0, RADIUS, omega2[:, None])
    rot = PFGSignal(signal=s, p=p, position=y, attrs={"source": "simulation", "case": "rotation",
                                                       "particle_radius_m": RADIUS})
    store.add(DataSet(name="c2", kind="signal", role="case 2 (rotation)", signal=rot))
    add_signal(store)
    frame = dem_frame()
    store.add(DataSet(name="dem", kind="profile", role="DEM average", frame=frame))
    # settings are per data set: the shown experiment's window goes to every signal
    # explicitly ("Apply window & model to all signals"), the reference stays its own
    store.state.fit.param.update(p_max=60.0, translational="dem")
    store.apply_to_all()
    assert store.reference_for("c2") is None and store.reference_for("exp") is not None
    table = store.profile_table()
    got = table[table["dataset"] == "c2"]["omega_variance_rad2_per_s2"].to_numpy()
    # parabolic regime at |p| <= 60 s/m: Rot ~ 1 - p^2 R^2 <w^2>/5, so V_app = 0.4 R^2 <w^2>
    np.testing.assert_allclose(got, omega2, rtol=0.01)
    want = process(rot, p_max=60.0, radius=RADIUS)
    assert_same_profile(store.results["c2"], want)  # fitted without the reference


def test_cancel_stops_simulation_and_average_between_chunks(tmp_path, monkeypatch):
    """A Cancel during a simulation or an average stops it before its next chunk (the
    core's per-chunk function runs no more), adds nothing, says so, and the session works
    on: the next run completes."""
    pytest.importorskip("panel")
    import asyncio
    import importlib
    import time

    from granmri_app.main import create_app

    # the modules (their packages export functions of the same names)
    average_module = importlib.import_module("granmri_core.dem.average")
    simulate_module = importlib.import_module("granmri_core.simulation.simulate")

    calls = {"simulate": 0, "average": 0}

    def slow(module, name, what):
        real = getattr(module, name)

        def wrapper(*a, **k):
            calls[what] += 1
            time.sleep(0.25)
            return real(*a, **k)
        monkeypatch.setattr(module, name, wrapper)

    slow(simulate_module, "simulate_partial", "simulate")
    slow(average_module, "average_partial", "average")
    write_trajectories(tmp_path / "traj.h5", tiny_trajectories(n_s=8))
    app = create_app([tmp_path])
    try:
        app.store.load_file(f"{tmp_path.name}/traj.h5")
        controls = app.data

        async def run_and_cancel(what):
            task = asyncio.ensure_future(controls._run(what))
            while calls[what] == 0:  # the first chunk is running
                await asyncio.sleep(0.02)
            assert controls.cancel_button.visible and app.state.busy
            controls._cancel()
            await task

        for what in ("simulate", "average"):
            calls[what] = 0
            asyncio.run(run_and_cancel(what))
            assert calls[what] < 4, calls  # stopped: 8 samples, chunks of one
            assert app.store.names("signal") == [] and app.store.names("profile") == []
            assert app.state.error == "" and "cancelled" in app.state.message
            assert not app.state.busy and not controls.cancel_button.visible
            assert not controls.simulate_button.disabled
        # still usable: an uncancelled run adds its products
        asyncio.run(controls._run("average"))
        assert app.store.names("profile") == ["traj DEM average"] and app.state.error == ""
    finally:
        app.close()


def test_simulate_takes_the_experiments_acquisition_and_snr(tmp_path):
    """Simulate cases 1–3 like a loaded experiment (granmri_core.simulation.like): its p
    list, δ, Δ and voxel grid, with the SNR asked for; the page says which."""
    from granmri_core.simulation.sequence import Sequence
    from granmri_core.simulation.simulate import simulate

    traj = tiny_trajectories(n_s=2)
    write_trajectories(tmp_path / "traj.h5", traj)
    seq = Sequence.bipolar(delta=1e-3, Delta=3e-3, g_max=0.3, n_steps=24)
    exp = simulate(traj, seq, case="both", voxel_size=0.2e-3, progress=False)
    exp.attrs.update(source="experiment")
    exp.attrs.pop("case", None)
    write_signal(tmp_path / "lab.h5", exp)
    st = DataStore([tmp_path])
    try:
        st.load_file(f"{tmp_path.name}/traj.h5")
        st.load_file(f"{tmp_path.name}/lab.h5")
        sim = st.state.simulate
        assert "lab" in sim.param.like.objects
        assert st.acquisition_text().startswith("Core default")
        sim.param.update(like="lab", snr=80.0)
        text = st.acquisition_text()
        assert "Like lab: δ 1 ms, Δ 3 ms, 24 p values" in text and "SNR 80" in text
        products = st.simulate_products("traj")
        assert st.state.error == "" and len(products) == 3
        for p in products:
            np.testing.assert_allclose(p.signal.p, exp.p, rtol=1e-6)
            np.testing.assert_allclose(p.signal.position, exp.position, atol=1e-9)
            assert p.signal.attrs["Delta_s"] == pytest.approx(3e-3)
            assert p.signal.attrs.get("noise_sigma", 0) > 0  # the SNR asked for
        # the like-with-like reference follows: case 1 is offered to the experiment now
        st.add_products(products)
        assert "traj case 1 (translation)" in st.state.fits["lab"].param.translational.objects
    finally:
        st.close()
