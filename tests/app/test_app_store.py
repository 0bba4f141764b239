"""Per-data-set settings of the dashboard store (app.store, app.state): headless.

Issue 16 item 1: settings used to be global, so showing another data set
re-fitted every data set with that data set's radius and the reference chosen
for another one, and the variance-vs-window panel's DEM line came from the first
DEM file loaded. Each data set now keeps its own settings; these tests compare
against the core's fit of each data set with *its* settings, computed here.
"""

from __future__ import annotations

import math
import re
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
from conftest import scene_profile, scene_signal

import granmri_app.store as store_module
from granmri_app.data import DataSet
from granmri_app.state import NO_REFERENCE, FitSettings, SessionState
from granmri_app.store import DataStore
from granmri_core.formats.hdf5 import write_signal
from granmri_core.processing.decompose import TranslationalProfile
from granmri_core.processing.process import process

R060, R044 = 0.30e-3, 0.22e-3


def dem_frame(scale: float = 1.0, n: int = 30) -> pd.DataFrame:
    """A DEM-average CSV table: translational variance 0.7 of the scene's total."""
    y = np.linspace(0.1e-3, 7.5e-3, n)
    v, var = scene_profile(y)
    trans = 0.7 * scale * var
    return pd.DataFrame({"position_mm": y * 1e3, "velocity_mm_per_s": v * 1e3,
                         "variance_mm2_per_s2": trans * 1e6,
                         "variance_err_mm2_per_s2": 0.02 * trans * 1e6})


def reference(frame: pd.DataFrame) -> TranslationalProfile:
    return TranslationalProfile(position=frame["position_mm"].to_numpy() * 1e-3,
                                variance=frame["variance_mm2_per_s2"].to_numpy() * 1e-6,
                                variance_err=frame["variance_err_mm2_per_s2"].to_numpy() * 1e-6)


@pytest.fixture
def two_experiments(tmp_path, store):
    """The issue's session: d060 experiment.h5 + dem_profile.csv, then d044 experiment.h5."""
    sigs = {"d060": scene_signal(radius=R060, rng=1), "d044": scene_signal(radius=R044, rng=2)}
    for folder, sig in sigs.items():
        (tmp_path / folder).mkdir()
        write_signal(tmp_path / folder / "experiment.h5", sig)
    dem = dem_frame()
    dem.to_csv(tmp_path / "d060" / "dem_profile.csv", index=False)
    root = tmp_path.name
    for key in ("d060/experiment.h5", "d060/dem_profile.csv", "d044/experiment.h5"):
        assert store.load_file(f"{root}/{key}") is not None, store.state.error
    # same file name in both folders: the second is named after its scene
    assert store.names("signal") == ["experiment", "experiment (d044)"]  # says the scene
    assert store.state.dataset == "experiment"  # the first experiment stays shown
    return sigs["d060"], sigs["d044"], dem


def test_switching_the_shown_data_set_changes_no_other_data_set(store, two_experiments):
    sig060, sig044, dem = two_experiments
    d060, d044 = "experiment", "experiment (d044)"
    assert store.state.fit is store.fit_of(d060)
    assert store.fit_of(d060).radius_mm == pytest.approx(R060 * 1e3)  # from each file
    assert store.fit_of(d044).radius_mm == pytest.approx(R044 * 1e3)
    store.state.fit.param.update(translational="dem_profile", model="rotation", p_max=150.0)
    assert store.state.error == ""
    want060 = process(sig060, p_max=150.0, model="rotation", radius=R060,
                      translational=reference(dem))
    np.testing.assert_array_equal(store.results[d060].omega_variance, want060.omega_variance)
    before = store.results[d060]
    table_before = store.profile_table()
    revision = store.revision

    store.state.dataset = d044

    # the shown data set's own settings: its file's radius, no reference, defaults
    fit044 = store.state.fit
    assert fit044 is store.fit_of(d044)
    assert fit044.radius_mm == pytest.approx(R044 * 1e3)
    assert fit044.translational == NO_REFERENCE and fit044.model == "cumulant"
    assert fit044.auto_window
    assert store.reference_for(d044) is None
    # d060 untouched: same settings, same fit object, same numbers in every table row
    fit060 = store.fit_of(d060)
    assert fit060.radius_mm == pytest.approx(R060 * 1e3)
    assert (fit060.translational, fit060.model, fit060.p_max) == ("dem_profile", "rotation",
                                                                  150.0)
    assert store.results[d060] is before
    np.testing.assert_array_equal(store.results[d060].omega_variance, want060.omega_variance)
    pd.testing.assert_frame_equal(store.profile_table(), table_before)
    assert store.revision == revision  # nothing re-fitted, nothing published
    # d044 was fitted with its own settings, never with d060's reference
    want044 = process(sig044)
    np.testing.assert_array_equal(store.results[d044].variance, want044.variance)
    assert store.results[d044].omega_variance is None or \
        np.isnan(store.results[d044].omega_variance).all()

    # editing d044 leaves d060 alone as well
    fit044.param.update(model="rotation", radius_mm=0.25, translational="dem_profile")
    assert store.results[d060] is before
    want044 = process(sig044, model="rotation", radius=0.25e-3, translational=reference(dem))
    np.testing.assert_array_equal(store.results[d044].omega_variance, want044.omega_variance)
    store.state.dataset = d060
    assert store.state.fit.radius_mm == pytest.approx(R060 * 1e3)
    assert store.results[d060] is before


def test_dem_line_comes_from_the_reference_chosen_for_the_data_set(store):
    first, second = dem_frame(1.0), dem_frame(2.0)
    store.add(DataSet(name="a", kind="signal", role="experiment", signal=scene_signal(rng=3)))
    store.add(DataSet(name="dem first", kind="profile", role="DEM average", frame=first))
    store.add(DataSet(name="dem second", kind="profile", role="DEM average", frame=second))
    store.add(DataSet(name="b", kind="signal", role="experiment", signal=scene_signal(rng=4)))
    assert store.state.dataset == "a"

    def line(frame):
        y_mm = store.heatmap()["position_mm"][store.voxel_data()["voxel"]]
        return np.interp(y_mm, frame["position_mm"], frame["variance_mm2_per_s2"])

    assert math.isnan(store.scan_data()["reference_mm2_per_s2"])  # no reference chosen
    store.fit_of("a").translational = "dem second"
    store.fit_of("b").translational = "dem first"
    assert store.scan_data()["reference_mm2_per_s2"] == pytest.approx(line(second), rel=1e-12)
    store.state.dataset = "b"
    assert store.scan_data()["reference_mm2_per_s2"] == pytest.approx(line(first), rel=1e-12)
    assert line(second) == pytest.approx(2 * line(first))  # the two lines differ


def test_one_change_is_one_fit_and_one_revision(store, monkeypatch):
    calls = []
    real = store_module.compute_profile

    def counting(signal, **kwargs):
        calls.append(kwargs["p_max"])
        return real(signal, **kwargs)

    monkeypatch.setattr(store_module, "compute_profile", counting)
    store.add(DataSet(name="a", kind="signal", role="experiment", signal=scene_signal(rng=5)))
    store.add(DataSet(name="b", kind="signal", role="experiment", signal=scene_signal(rng=6)))
    assert calls == [None, None]  # each fitted once, on arrival
    fit = store.state.fit
    revision = store.revision
    # moving the window in automatic mode also switches auto off: still one fit
    fit.p_max = 150.0
    assert not fit.auto_window
    assert calls[2:] == [150.0] and store.revision == revision + 1
    # several settings at once: one fit
    fit.param.update(p_max=120.0, model="parabola", fit_on="magnitude")
    assert calls[3:] == [120.0] and store.revision == revision + 2
    # a radius that the fit does not use: no fit, nothing published
    fit.radius_mm = 0.3
    assert len(calls) == 4 and store.revision == revision + 2
    # showing another data set: no fit at all
    store.state.dataset = "b"
    store.state.dataset = "a"
    assert len(calls) == 4 and store.revision == revision + 2
    # explicit "apply to all": the other data set re-fitted, once, one revision
    store.apply_to_all()
    assert calls[4:] == [120.0] and store.revision == revision + 3
    fit_b = store.fit_of("b")
    assert (fit_b.auto_window, fit_b.p_max, fit_b.model, fit_b.fit_on) == (
        False, 120.0, "parabola", "magnitude")
    assert fit_b.radius_mm == pytest.approx(0.22)  # radius and reference stay its own
    np.testing.assert_array_equal(
        store.results["b"].variance,
        process(store.datasets["b"].signal, p_max=120.0, model="parabola",
                fit_on="magnitude").variance)


def test_a_new_data_set_starts_from_the_settings_shown(store):
    store.add(DataSet(name="a", kind="signal", role="experiment", signal=scene_signal(rng=10)))
    store.add(DataSet(name="dem", kind="profile", role="DEM average", frame=dem_frame()))
    store.state.fit.param.update(model="parabola", p_max=150.0, translational="dem")
    before = store.results["a"]
    sim = scene_signal(radius=0.2e-3, rng=11, source="simulation", case="both")
    store.add(DataSet(name="case 3", kind="signal", role="case 3 (both)", signal=sim))
    assert store.state.dataset == "a" and store.results["a"] is before
    fit = store.fit_of("case 3")
    assert (fit.auto_window, fit.p_max, fit.model, fit.fit_on) == (False, 150.0, "parabola",
                                                                   "real")
    assert fit.radius_mm == pytest.approx(0.2) and fit.translational == NO_REFERENCE
    np.testing.assert_array_equal(store.results["case 3"].variance,
                                  process(sim, p_max=150.0, model="parabola").variance)


def test_reference_choices_and_removal(store):
    store.add(DataSet(name="a", kind="signal", role="experiment", signal=scene_signal(rng=7)))
    store.add(DataSet(name="dem", kind="profile", role="DEM average", frame=dem_frame()))
    fit = store.fit_of("a")
    assert fit.param.translational.objects == [NO_REFERENCE, "dem"]
    fit.translational = "dem"
    with_ref = store.results["a"]
    store.remove("dem")
    assert fit.translational == NO_REFERENCE and store.reference_for("a") is None
    assert store.results["a"] is not with_ref
    np.testing.assert_array_equal(store.results["a"].variance,
                                  process(store.datasets["a"].signal).variance)


def test_fit_settings_alone():
    """The state layer: no data, no store (core arguments in SI units)."""
    fit = FitSettings(radius_mm=0.3)
    assert fit.core_kwargs() == {"p_max": None, "model": "cumulant", "fit_on": "real",
                                 "radius": None}
    fit.param.update(auto_window=True, p_max=50.0)  # both at once: auto stays on
    assert fit.auto_window
    fit.p_max = 60.0
    assert not fit.auto_window
    fit.model = "rotation"
    assert fit.core_kwargs() == {"p_max": 60.0, "model": "rotation", "fit_on": "real",
                                 "radius": pytest.approx(0.3e-3)}
    assert fit.describe() == "model rotation, window |p| ≤ 60 s/m, fit on real, R = 0.3 mm"
    state = SessionState()
    assert state.fit.translational == NO_REFERENCE and state.fits == {}


def test_served_session_sends_one_update_per_change(tmp_path, monkeypatch):
    """In a served session every trigger of one change is coalesced: one tick, one update."""
    pytest.importorskip("panel")
    import panel as pn
    from bokeh.document import Document

    from granmri_app.main import create_app

    write_signal(tmp_path / "a.h5", scene_signal(rng=8))
    write_signal(tmp_path / "b.h5", scene_signal(n_voxel=12, rng=9))
    app = create_app([tmp_path / "a.h5", tmp_path / "b.h5"])
    try:
        doc = Document()
        pn.panel(app).get_root(doc)
        served = SimpleNamespace(request=SimpleNamespace(arguments={}, headers={}, cookies={}),
                                 id="test-session")
        doc._session_context = lambda: served  # what a served document has
        ticks, updates = [], []
        monkeypatch.setattr(doc, "add_next_tick_callback", ticks.append)
        real_update = app.plots.update
        monkeypatch.setattr(app.plots, "update", lambda *e: updates.append(real_update()))
        pn.state.curdoc = doc
        try:
            # shown data set, its settings and the voxel all change: one update
            app.state.dataset = "b"
            assert len(ticks) == 1 and updates == []
            ticks.pop()()
            assert len(updates) == 1 and app.plots.summary.object.startswith("**Voxel")
            # a window move that also leaves automatic mode: one update, at once (a new fit
            # alone has nothing to coalesce), and with the fit in one held message
            holds = []
            real_hold = pn.io.hold
            monkeypatch.setattr(pn.io, "hold", lambda *a, **k: holds.append(1)
                                or real_hold(*a, **k))
            app.state.fit.p_max = 150.0
            assert ticks == [] and holds
            assert len(updates) == 2 and "150" in app.plots.summary.object
            monkeypatch.setattr(pn.io, "hold", real_hold)
            # a voxel click: the voxel's panels at once, in one held message, no tick
            holds = []
            real_hold = pn.io.hold
            monkeypatch.setattr(pn.io, "hold", lambda *a, **k: holds.append(1)
                                or real_hold(*a, **k))
            app.state.voxel = 3
            assert ticks == [] and len(updates) == 2 and holds
            assert app.plots.summary.object.startswith("**Voxel 3**")
        finally:
            pn.state.curdoc = None
    finally:
        app.close()


def test_voxel_change_recomputes_no_fit_and_no_profile_table(tmp_path, monkeypatch):
    """Issue 16 (voxel-click latency): a voxel change reuses the published fits and the
    cached profile table, touches no profile panel and moves only the per-voxel panels."""
    pytest.importorskip("panel")
    import panel as pn
    from bokeh.document import Document

    import granmri_app.plotdata as plotdata_module
    from granmri_app.main import create_app

    sig = scene_signal(rng=11)
    write_signal(tmp_path / "a.h5", sig)
    write_signal(tmp_path / "b.h5", scene_signal(rng=12))
    dem_frame().to_csv(tmp_path / "dem.csv", index=False)
    app = create_app([tmp_path / "a.h5", tmp_path / "b.h5", tmp_path / "dem.csv"])
    try:
        pn.panel(app).get_root(Document())
        app.state.fits["a"].translational = "dem"
        fits, tables, profile_panels = [], [], []
        real_fit, real_table = store_module.compute_profile, plotdata_module.profile_table
        monkeypatch.setattr(store_module, "compute_profile",
                            lambda *a, **k: fits.append(1) or real_fit(*a, **k))
        monkeypatch.setattr(plotdata_module, "profile_table",
                            lambda *a, **k: tables.append(1) or real_table(*a, **k))
        real_panels = app.plots._update_profiles
        monkeypatch.setattr(app.plots, "_update_profiles",
                            lambda: profile_panels.append(1) or real_panels())
        panels = app.plots.voxel
        for voxel in (3, 17, sig.n_voxel - 1, 0):
            app.state.voxel = voxel
            # the marker sits on the voxel's position, the panels say which voxel
            assert panels.marker.location == pytest.approx(sig.position[voxel] * 1e3)
            assert panels.signal.title.text.startswith(f"Voxel {voxel}:")
            assert app.plots.summary.object.startswith(f"**Voxel {voxel}**")
            np.testing.assert_array_equal(np.sort(panels.signal_points.data["x"]),
                                          np.sort(sig.p))
        assert fits == [] and tables == [] and profile_panels == []
        # a setting change still re-fits and rebuilds the table, once
        app.state.fit.p_max = 150.0
        assert len(fits) == 1 and len(tables) == 1 and len(profile_panels) == 1
        app.state.voxel = 5
        assert len(fits) == 1 and len(tables) == 1 and len(profile_panels) == 1
    finally:
        app.close()


# --------------------------------------------------------------------------- issue 17
PV_OPTIONS = {"grad_param": "GranEncGrad", "grad_units": "mT/m", "delta_param": "GranDelta",
              "Delta_param": "GranDELTA"}


@pytest.fixture
def scan_folder(tmp_path):
    """The bundled ParaVision-style scan (custom method) in a served folder of its own."""
    import shutil

    from conftest import REPO

    served = tmp_path / "served"
    shutil.copytree(REPO / "example_experiments" / "d060_U41_mu05" / "paravision_scan",
                    served / "run1" / "paravision_scan")
    return served


def _zip(entries: dict[str, bytes], links=()) -> bytes:
    import io
    import stat
    import zipfile

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
        for name, target in links:
            info = zipfile.ZipInfo(name)
            info.external_attr = (stat.S_IFLNK | 0o777) << 16
            zf.writestr(info, target)
    return buf.getvalue()


def _scan_zip(folder, prefix="scan/") -> bytes:
    return _zip({prefix + p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()})


def test_picker_lists_scan_folder_and_loads_it_with_instrument_options(scan_folder, tmp_path):
    from granmri_core.formats import read_paravision

    store = DataStore([scan_folder], upload_dir=tmp_path / "up")
    try:
        key = "served/run1/paravision_scan"
        keys = store.refresh_files()
        assert key in keys and not any(k.startswith(key + "/") for k in keys)  # one entry
        assert store.is_folder(key) and not store.is_folder("nonsense")
        # custom method, no gradient list named: the core's one line, no server path
        assert store.load_file(key) is None and not store.datasets
        err = store.state.error
        assert "GranPFG" in err and "--grad-param" in err and "\n" not in err
        assert str(tmp_path) not in err and key in err
        store.state.instrument.param.update(radius_mm=0.3, **PV_OPTIONS)
        ds = store.load_file(key)
        assert store.state.error == "" and ds.kind == "signal" and ds.radius_m == 0.3e-3
        want = read_paravision(scan_folder / "run1" / "paravision_scan", **PV_OPTIONS)
        np.testing.assert_array_equal(ds.signal.signal, want.signal)
        np.testing.assert_array_equal(ds.signal.p, want.p)
        assert ds.name in store.results  # fitted like any signal
    finally:
        store.close()


def test_zip_upload_of_a_scan_folder(scan_folder, tmp_path):
    from granmri_core.formats import read_paravision

    folder = scan_folder / "run1" / "paravision_scan"
    store = DataStore([], upload_dir=tmp_path / "up")
    try:
        store.state.instrument.param.update(**PV_OPTIONS)
        ds = store.upload("my scan.zip", _scan_zip(folder))
        assert store.state.error == "" and ds is not None and ds.kind == "signal"
        want = read_paravision(folder, **PV_OPTIONS)
        np.testing.assert_array_equal(ds.signal.signal, want.signal)
        # the files at the archive's top level work too
        assert store.upload("flat.zip", _scan_zip(folder, prefix="")) is not None
    finally:
        store.close()


@pytest.mark.parametrize("entries, links, match", [
    ({"../evil/acqp": b"x"}, (), "no '..'"),
    ({"/abs/acqp": b"x"}, (), "no '..', absolute path"),
    ({"scan/acqp": b"x"}, [("scan/method", "/etc/passwd")], "or link"),
    ({"scan/readme.txt": b"hello"}, (), "0 scan folders"),
    ({"scan/fid": b"\0" * 5000}, (), "zip size"),
])
def test_unsafe_or_wrong_zip_refused(tmp_path, entries, links, match):
    store = DataStore([], upload_dir=tmp_path / "up", max_upload_bytes=4096)
    try:
        assert store.upload("bad.zip", _zip(entries, links)) is None
        err = store.state.error
        assert err.startswith("Upload of 'bad.zip' refused") and match in err
        assert str(tmp_path) not in err and "\n" not in err
        assert not store.datasets
        assert not (tmp_path / "evil").exists()
        assert list((tmp_path / "up").iterdir()) == []  # nothing kept
    finally:
        store.close()


def test_not_a_zip_refused(tmp_path):
    store = DataStore([], upload_dir=tmp_path / "up")
    try:
        assert store.upload("x.zip", b"not a zip at all") is None
        assert "a .zip archive of a scan folder" in store.state.error
    finally:
        store.close()


# --------------------------------------------------------------------------- ISMRMRD (issue 17)
def _mrd_file(path):
    """A small ISMRMRD file (tests/formats' writer): 20 voxels x 12 steps, p in user_float[0]
    and the step index in ``repetition``."""
    import sys

    pytest.importorskip("ismrmrd")
    from conftest import REPO

    sys.path.insert(0, str(REPO / "tests" / "formats"))
    from instrument_writer import write_mrd

    from granmri_core.signal.models import signal as model_signal

    n_vox, n_read = 20, 64
    x_rel = (np.arange(n_vox) - n_vox // 2) * 127e-6
    p = np.linspace(-250.0, 250.0, 12)
    sig = 1000.0 * model_signal(p[None, :], np.linspace(0, 0.02, n_vox)[:, None], 1e-5)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_mrd(path, sig, x_rel, fov=n_read * 127e-6, n_read=n_read, n_recon=32, p=p)
    return p


def test_mrd_file_in_the_picker_and_upload(tmp_path):
    from granmri_core.formats.mrd import read_mrd

    served = tmp_path / "served"
    p = _mrd_file(served / "scene" / "raw.h5")
    write_signal(served / "scene" / "experiment.h5", scene_signal(rng=4))
    store = DataStore([served], upload_dir=tmp_path / "up")
    try:
        key = "served/scene/raw.h5"
        assert key in store.refresh_files()
        assert store.needs_instrument(key) and not store.needs_instrument(
            "served/scene/experiment.h5")
        ds = store.load_file(key)  # default options: p in user_float[0], repetition counter
        assert store.state.error == "" and ds.kind == "signal" and ds.role == "experiment"
        want = read_mrd(served / "scene" / "raw.h5", p_user_float=0)
        np.testing.assert_array_equal(ds.signal.signal, want.signal)
        np.testing.assert_allclose(ds.signal.p, p.astype(np.float32), rtol=0)
        assert ds.name in store.results  # fitted like any signal
        # a p list instead of the user float, as `import-signal --p-list`
        store.state.instrument.p_list = ", ".join(repr(float(2 * v)) for v in p)
        up = store.upload("raw copy.h5", (served / "scene" / "raw.h5").read_bytes())
        assert store.state.error == "" and up is not None
        np.testing.assert_allclose(up.signal.p, 2 * p)
        # what the reader refuses: the core's one line, no server path
        store.state.instrument.p_list = "1 2 3"
        assert store.upload("short.h5", (served / "scene" / "raw.h5").read_bytes()) is None
        err = store.state.error
        assert "p list" in err and "\n" not in err and str(tmp_path) not in err
        store.state.instrument.p_list = "1 two"
        assert store.upload("bad.h5", (served / "scene" / "raw.h5").read_bytes()) is None
        assert "'two'" in store.state.error and "\n" not in store.state.error
    finally:
        store.close()


# --------------------------------------------------------------------------- like with like
def test_reference_dropdown_offers_like_with_like_only():
    """Issue 16 item 5: the experiment (acquired with Delta 3 ms, its own p list) is not
    offered the simulated case 1 (Delta 3.5 ms) as translational reference - the core
    would refuse it and the experiment vanish from every profile; case 3, simulated with
    the same acquisition, is. Every option says which quantity it supplies."""
    from granmri_app.main import open_first_scene

    store = DataStore()
    try:
        assert open_first_scene(store)
        fits = store.state.fits
        exp, case3 = fits["experiment"], fits["simulated_both"]
        assert "simulated_translation" not in exp.param.translational.objects
        assert "simulated_translation" in case3.param.translational.objects
        labels = {v: k for k, v in exp.param.translational.names.items()}
        assert labels["dem_profile"].startswith("dem_profile — DEM translational")
        labels3 = {v: k for k, v in case3.param.translational.names.items()}
        assert labels3["simulated_translation"] == ("simulated_translation — case-1 κ₂, "
                                                    "same acquisition")
        # what is offered is what fits: every choice of every signal gives a fit
        for name, fit in fits.items():
            for ref in fit.param.translational.objects:
                fit.translational = ref
                assert name in store.results and name not in store.fit_errors, (name, ref)
        # a choice no longer offered (its data set renamed away, removed) falls back
        assert store_module.same_acquisition(store.datasets["simulated_both"].signal,
                                             store.datasets["simulated_translation"].signal)
        assert not store_module.same_acquisition(store.datasets["experiment"].signal,
                                                 store.datasets["simulated_translation"].signal)
    finally:
        store.close()


# --------------------------------------------------------------------------- saved session
def _first_scene_store():
    from granmri_app.main import open_first_scene

    store = DataStore()
    assert open_first_scene(store)
    return store


def test_session_round_trip_restores_the_view(tmp_path):
    """Save the session (download), load it into a fresh session (upload): the same data
    sets under the same names, each with its own settings and reference, the same data
    set shown, voxel and log switch - and the same fitted numbers."""
    import json

    from granmri_app.session import session_document

    old = _first_scene_store()
    new = DataStore()
    try:
        old.rename("simulated_rotation", "case 2")
        old.state.fits["simulated_both"].param.update(model="gaussian", auto_window=False,
                                                      p_max=140.0)
        old.state.fits["experiment"].param.update(auto_window=False, p_max=120.0)
        old.state.param.update(dataset="simulated_both", voxel=12, log_y=True)
        saved = old.session_json()
        doc = json.loads(saved)
        assert doc["fits"]["experiment"]["translational"] == "dem_profile"
        assert {d["name"]: d["file"] for d in doc["datasets"]}["case 2"].endswith(
            "d060_U41_mu05/simulated_rotation.h5")
        shown = new.upload("d060_session.json", saved)
        assert new.state.error == "" and shown is not None and shown.name == "simulated_both"
        assert "Session restored" in new.state.message
        assert session_document(new) == session_document(old)
        for name, prof in old.results.items():
            np.testing.assert_array_equal(new.results[name].variance, prof.variance)
        # loading it again changes nothing (files already loaded are not loaded twice)
        again = new.upload("d060_session.json", saved)
        assert again is not None and session_document(new) == session_document(old)
    finally:
        old.close()
        new.close()


@pytest.mark.parametrize("content, match", [
    (b"not json at all", "not JSON"),
    (b'{"granmri_kind": "pfg_signal"}', "granmri_kind = 'pfg_signal'"),
    (None, "datasets.file = 'elsewhere/secret.h5'"),
    ("model", "fits\\['experiment'\\].model = 'quadratic'"),
])
def test_bad_session_file_is_one_line_in_the_page(tmp_path, content, match):
    """A bad session file: one line in the page's error alert, nothing changed."""
    import json

    pytest.importorskip("panel")
    from granmri_app.main import Dashboard

    store = _first_scene_store()
    try:
        doc = json.loads(store.session_json())
        if content is None:
            doc["datasets"][0]["file"] = "elsewhere/secret.h5"
            content = json.dumps(doc).encode()
        elif content == "model":
            doc["fits"]["experiment"]["model"] = "quadratic"
            content = json.dumps(doc).encode()
        before = store.session_json()
        page = Dashboard(store=store)
        assert store.upload("bad.json", content) is None
        alert = page.status.alert
        assert alert.visible and alert.object.startswith("Session file 'bad.json' refused")
        assert "\n" not in alert.object and str(tmp_path) not in alert.object
        assert re.search(match, alert.object), alert.object
        assert store.session_json() == before  # nothing changed
    finally:
        store.close()
