"""Issue 16, the dashboard a researcher can trust (headless: no browser).

Trust cues (item 4), like with like (item 8), exports (items 2, 3, 10), fit windows
(items 6, 7), data-set management and uploads (items 10, 11), the first page (item
12). Truths are independent of the code under test: hand-made tables with known
impossible values, the bundled scene's own files read with pandas, the core's
``process`` called directly with the CLI's inputs.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from conftest import EXAMPLES, scene_signal

from granmri_app import plotdata
from granmri_app.data import DataSet
from granmri_app.store import DataStore

D060 = EXAMPLES / "d060_U41_mu05"


@pytest.fixture
def scene():
    """The bundled d060 scene: experiment, the three simulated cases, the DEM profile."""
    st = DataStore([EXAMPLES])
    for name in ("dem_profile.csv", "experiment.h5", "simulated_translation.h5",
                 "simulated_rotation.h5", "simulated_both.h5"):
        assert st.load_file(f"{EXAMPLES.name}/{D060.name}/{name}") is not None, st.state.error
    yield st
    st.close()


def omega_table() -> pd.DataFrame:
    """<omega^2> rows: good, impossible (20 errors below zero), case 1, one wild error."""
    rows = {"dataset": ["exp"] * 4 + ["c1"] * 2,
            "role": ["experiment"] * 4 + ["case 1 (translation)"] * 2,
            "position_mm": [1.0, 2.0, 3.0, 4.0, 1.0, 2.0],
            "omega_variance_rad2_per_s2": [1500.0, -1647.0, 1700.0, 1600.0, 2085.0, 1900.0],
            "omega_variance_err_rad2_per_s2": [50.0, 81.0, 60.0, 2e6, 306.0, 300.0],
            "flag": ["ok", "ok", "ok", "ok", "ok", "ok"], "route": ["x"] * 6}
    return pd.DataFrame(rows)


# --------------------------------------------------------------------------- item 4
def test_impossible_and_case1_omega_never_look_like_good_points():
    panel = plotdata.profile_panel(omega_table(), ["exp", "c1"], "omega_variance_rad2_per_s2",
                                   "omega_variance_err_rad2_per_s2")
    exp, c1 = panel["layers"]
    assert exp["ok"].tolist() == [True, False, True, True]
    assert exp["flag"][1] == "negative"
    assert not c1["ok"].any() and set(c1["flag"]) == {"no_rotation_case"}
    lo, hi = panel["y_range"]
    # the trusted values with their error bars set the range; not -1647, not the 2e6 bar
    assert 1300.0 < lo < 1450.0 and 1760.0 < hi < 1900.0


def test_flagged_voxels_are_drawn_hollow_with_the_panel_flag_in_the_hover():
    pytest.importorskip("holoviews")
    import holoviews.plotting.bokeh  # noqa: F401

    from granmri_app.elements import FLAGGED_COLOR, OMEGA_PANEL, profile_data, profile_element

    data = profile_data(omega_table(), ["exp", "c1"], "omega_variance_rad2_per_s2",
                        "omega_variance_err_rad2_per_s2")
    overlay = profile_element(data, {"exp": "experiment", "c1": "case 1 (translation)"},
                              OMEGA_PANEL)
    scatters = {el.label: el.dframe() for el in overlay if type(el).__name__ == "Scatter"}
    exp = scatters["exp — experiment"]
    assert exp["marker_fill"][1] == "#ffffff" and exp["marker_line"][1] == FLAGGED_COLOR
    assert exp["flag"][1] == "negative" and exp["value_text"][1] == "-1647 ± 81"
    c1 = scatters["c1 — case 1 (translation)"]
    assert (c1["marker_fill"] == "#ffffff").all() and (c1["flag"] == "no_rotation_case").all()


def test_bundled_scene_shows_no_impossible_or_case1_omega_as_good(scene):
    for name in ("experiment", "simulated_both"):
        scene.state.fits[name].translational = "dem_profile"
    scene.state.fits["simulated_translation"].model = "rotation"  # a joint fit of case 1
    table = scene.profile_table()
    panel = plotdata.profile_panel(table, list(dict.fromkeys(table["dataset"])),
                                   "omega_variance_rad2_per_s2", "omega_variance_err_rad2_per_s2")
    for layer in panel["layers"]:
        y, e, ok = layer["y"], layer["err"], layer["ok"]
        assert not np.any(ok & (y + 2 * e < 0)), layer["name"]
        if layer["name"] == "simulated_translation":
            assert len(y) and not ok.any()
    lo, hi = panel["y_range"]
    good = np.concatenate([la["y"][la["ok"]] for la in panel["layers"]])
    assert hi < 3 * good.max() and lo > -0.5 * good.max()  # no 2e6 error bar in the range


def test_log_y_switch_for_the_variance_panels(tmp_path):
    pytest.importorskip("panel")
    import panel as pn
    from bokeh.document import Document
    from bokeh.models import LogScale

    from granmri_app.elements import OMEGA_PANEL, PROFILE_PANELS
    from granmri_app.main import create_app

    table = omega_table()
    panel = plotdata.profile_panel(table, ["exp"], "omega_variance_rad2_per_s2",
                                   "omega_variance_err_rad2_per_s2", log_y=True)
    layer = panel["layers"][0]
    assert (layer["y"] > 0).all() and len(layer["y"]) == 3  # -1647 cannot be drawn
    lo, hi = panel["y_range"]
    assert 0 < lo < 1450.0 and 1760.0 < hi < 2500.0
    app = create_app([tmp_path])
    try:
        app.store.add(DataSet(name="s", kind="signal", role="experiment",
                              signal=scene_signal(n_voxel=8, rng=3)))
        pn.panel(app).get_root(Document())
        variance = [c for c, _, _ in PROFILE_PANELS].index("variance_mm2_per_s2")

        def log_scaled(k):
            return isinstance(app.plots.panels.figures[k].y_scale, LogScale)

        assert not log_scaled(variance)
        app.state.log_y = True
        assert log_scaled(variance) and log_scaled(OMEGA_PANEL)
        assert not log_scaled(0)  # the velocity keeps its linear axis
        data = app.plots._profile_data[variance]
        assert data["log_y"] and (data["layers"][0]["y"] > 0).all()
        assert app.plots.profiles[variance].object is app.plots.panels.figures[variance]
    finally:
        app.close()


# --------------------------------------------------------------------------- item 8
def spin_dem_csv(path, sig) -> pd.DataFrame:
    """A ``granmri average``-style CSV with the spin-resolved kappa2 columns."""
    y = sig.position * 1e3
    trans = 40.0 * np.exp(-y / 2.0) + 1.0
    cross = -0.05 * trans
    rot = 0.2 * trans
    frame = pd.DataFrame({
        "position_mm": y, "velocity_mm_per_s": 10 * np.exp(-y),
        "variance_mm2_per_s2": 0.9 * trans, "variance_err_mm2_per_s2": 0.01 * trans,
        "kappa2_mm2_per_s2": trans + rot + cross, "kappa2_err_mm2_per_s2": 0.02 * trans,
        "kappa2_translational_mm2_per_s2": trans,
        "kappa2_translational_err_mm2_per_s2": 0.01 * trans,
        "kappa2_rotational_mm2_per_s2": rot, "kappa2_rotational_err_mm2_per_s2": 0.01 * rot,
        "kappa2_cross_mm2_per_s2": cross, "kappa2_cross_err_mm2_per_s2": 0.1 * np.abs(cross),
        "flag": "ok"})
    frame.to_csv(path, index=False)
    return frame


def test_dem_reference_is_read_as_the_cli_reads_it_with_its_cross_term(tmp_path, store):
    from granmri_core.formats.hdf5 import write_signal
    from granmri_core.processing.process import process

    sig = scene_signal(n_voxel=12, rng=21, radius=0.3e-3)
    write_signal(tmp_path / "exp.h5", sig)
    frame = spin_dem_csv(tmp_path / "dem.csv", sig)
    for name in ("exp.h5", "dem.csv"):
        assert store.load_file(f"{tmp_path.name}/{name}") is not None, store.state.error
    store.state.fit.translational = "dem"
    got = store.results["exp"]
    # what `granmri process exp.h5 --translational dem.csv` computes
    want = process(sig, radius=0.3e-3, translational=tmp_path / "dem.csv")
    np.testing.assert_array_equal(got.omega_variance, want.omega_variance)
    assert "DEM's own spin-resolved kappa2_cross" in got.settings["decomposition"]
    assert str(tmp_path) not in str(got.settings)  # the data set's name, not a server path
    # the variance panel compares kappa_2 with kappa_2, and shows the translational part
    table = store.profile_table()
    dem = table[table["dataset"] == "dem"]
    np.testing.assert_array_equal(dem["variance_mm2_per_s2"], frame["kappa2_mm2_per_s2"])
    part = table[table["dataset"] == "dem translational"]
    np.testing.assert_array_equal(part["variance_mm2_per_s2"],
                                  frame["kappa2_translational_mm2_per_s2"])
    assert part["velocity_mm_per_s"].isna().all()
    panel = plotdata.profile_panel(table, list(dict.fromkeys(table["dataset"])),
                                   "variance_mm2_per_s2", "variance_err_mm2_per_s2")
    defs = {la["name"]: la["definition"] for la in panel["layers"]}
    assert defs["dem"] == "DEM apparent κ₂ (spin-resolved, MRI-consistent)"
    assert defs["dem translational"] == "DEM translational part of κ₂ (spin-resolved)"
    velocity = plotdata.profile_panel(table, list(dict.fromkeys(table["dataset"])),
                                      "velocity_mm_per_s", "velocity_err_mm_per_s")
    assert "dem translational" not in [la["name"] for la in velocity["layers"]]
    s = store.scan_data()
    y = sig.position[store.state.voxel] * 1e3
    assert s["reference_kappa2_mm2_per_s2"] == pytest.approx(
        np.interp(y, frame["position_mm"], frame["kappa2_mm2_per_s2"]), rel=1e-12)
    assert s["reference_mm2_per_s2"] == pytest.approx(
        np.interp(y, frame["position_mm"], frame["kappa2_translational_mm2_per_s2"]), rel=1e-12)


def test_dem_profile_without_spin_columns_falls_back_to_the_sum_and_says_so(tmp_path):
    """A DEM CSV that predates the spin-resolved columns (as files from before 0.3 do): the
    apparent kappa2 shown is <u^2> + (2/5) R^2 <omega^2> and the label says so."""
    import shutil

    frame = pd.read_csv(D060 / "dem_profile.csv", comment="#")
    old = frame[[c for c in frame.columns if not c.startswith(("kappa2", "omega2_raw"))]]
    folder = tmp_path / "scene"
    folder.mkdir()
    old.to_csv(folder / "dem_profile.csv", index=False)
    shutil.copy(D060 / "dem_profile.csv.json", folder / "dem_profile.csv.json")
    shutil.copy(D060 / "experiment.h5", folder / "experiment.h5")
    st = DataStore([tmp_path])
    try:
        for name in ("dem_profile.csv", "experiment.h5"):
            assert st.load_file(f"{tmp_path.name}/scene/{name}") is not None, st.state.error
        table = st.profile_table()
    finally:
        st.close()
    dem = table[table["dataset"] == "dem_profile"]
    want = old["variance_mm2_per_s2"] + old["rotational_variance_mm2_per_s2"]
    np.testing.assert_allclose(dem["variance_mm2_per_s2"], want, rtol=1e-12, equal_nan=True)
    assert dem["definition"].iloc[0].startswith("DEM apparent κ₂ ≈ ⟨u²⟩ + (2/5)R²⟨ω²⟩")
    part = table[table["dataset"] == "dem_profile translational"]
    np.testing.assert_array_equal(part["variance_mm2_per_s2"], old["variance_mm2_per_s2"])
    assert part["definition"].iloc[0] == "DEM translational ⟨u²⟩ (free-grain)"


def test_variance_is_labelled_apparent_kappa2_everywhere():
    pytest.importorskip("holoviews")
    import holoviews.plotting.bokeh  # noqa: F401

    from granmri_app.elements import DIMS, layer_label, scan_element

    assert DIMS["variance_mm2_per_s2"].label == "apparent variance κ₂"
    overlay = scan_element({"p_max_grid": np.array([50.0, 100.0]),
                            "variance_mm2_per_s2": np.array([10.0, 11.0]),
                            "variance_err_mm2_per_s2": np.array([1.0, 1.0]), "p_max": 100.0,
                            "reference_mm2_per_s2": 6.0, "reference_kappa2_mm2_per_s2": 10.5})
    labels = [el.label for el in overlay if el.label]
    assert "DEM apparent κ₂" in labels and "DEM translational ⟨u²⟩" in labels
    assert "DEM average" not in labels
    assert "⟨u²⟩" not in overlay.opts.get("plot").kwargs.get("ylabel", "")
    assert layer_label("dem", "DEM average", "DEM apparent κ₂ (x)") == "dem — DEM apparent κ₂ (x)"


# --------------------------------------------------------------------------- items 2, 3, 10
SCENE_FILES = ("dem_profile.csv", "experiment.h5", "simulated_translation.h5",
               "simulated_rotation.h5", "simulated_both.h5")


@pytest.fixture(scope="module")
def dashboard():
    """A rendered dashboard on the bundled d060 scene."""
    pytest.importorskip("panel")
    import panel as pn
    from bokeh.document import Document

    from granmri_app.main import create_app

    app = create_app([EXAMPLES], load=[f"{EXAMPLES.name}/{D060.name}/{n}" for n in SCENE_FILES])
    root = pn.panel(app).get_root(Document())
    yield app, root
    app.close()


def _hex(color) -> str:
    from matplotlib.colors import to_hex

    return to_hex(color)


def dashboard_legends(app, root) -> dict[str, dict[str, str]]:
    """Per visible profile panel (its title): legend entry -> colour, read off the Bokeh models."""
    from granmri_app.plotdata import FLAGGED_COLOR, PROFILE_PANELS, visible_panels

    out = {}
    for k in visible_panels(app.store.fit_of()):
        fig = app.plots.panels.figures[k]
        entries = {}
        for legend in fig.legend:
            for item in legend.items:
                glyph, source = item.renderers[0].glyph, item.renderers[0].data_source
                color = glyph.line_color
                if isinstance(color, dict) or not isinstance(color, str):  # a field
                    field = color["field"] if isinstance(color, dict) else color.field
                    values = [c for c in source.data[field] if c != FLAGGED_COLOR]
                    color = values[0] if values else None  # no trusted point: no colour
                elif color in source.data:
                    values = [c for c in source.data[color] if c != FLAGGED_COLOR]
                    color = values[0] if values else None
                entries[item.label["value"]] = None if color is None else _hex(color)
        out[PROFILE_PANELS[k][2]] = entries
    return out


def test_png_has_the_dashboards_panels_legends_and_colours(dashboard):
    from granmri_app.export import profiles_figure

    app, root = dashboard
    screen = dashboard_legends(app, root)
    fig = profiles_figure(app.store)
    exported = {}
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        legend = ax.get_legend()
        assert legend is not None, ax.get_title()  # a legend in every panel
        entries = {}
        for text, handle in zip(legend.get_texts(), legend.legend_handles, strict=True):
            entries[text.get_text()] = _hex(handle.get_color())
        exported[ax.get_title()] = entries
    assert exported.keys() == screen.keys()
    for title, entries in screen.items():
        assert exported[title].keys() == entries.keys(), title
        for label, color in entries.items():
            assert color is None or exported[title][label] == color, (title, label)
    variance = screen["Apparent variance κ₂ (Figs. 10d, 11, 12)"]
    assert any("experiment" == k for k in variance)
    assert any(k.startswith("dem_profile — DEM apparent κ₂") for k in variance)
    assert any(k.startswith("simulated_translation") for k in variance)  # case 1 included


def test_png_svg_carry_their_settings_and_names_say_scene_and_data_set(dashboard):
    import json

    from PIL import Image

    from granmri_app.export import figure_bytes, settings_document

    app, _ = dashboard
    png = figure_bytes(app.store, "png")
    import io

    meta = json.loads(Image.open(io.BytesIO(png)).text["Description"])
    assert meta == json.loads(json.dumps(settings_document(app.store), default=str)) or \
        meta["dataset"] == "experiment"
    assert meta["scene"] == "d060_U41_mu05"
    assert meta["datasets"]["experiment"]["fit"]["model"] == app.store.fit_of().model
    assert meta["datasets"]["experiment"]["file"] == \
        f"{EXAMPLES.name}/{D060.name}/experiment.h5"
    assert str(EXAMPLES.resolve()) not in json.dumps(meta)  # no server paths
    svg = figure_bytes(app.store, "svg").decode()
    assert svg.lstrip().startswith("<?xml") and '"scene": "d060_U41_mu05"' in svg
    exp = app.export
    exp._names()
    assert exp.csv.filename == "d060_U41_mu05_experiment_profile.csv"
    assert exp.png.filename == "d060_U41_mu05_experiment_figure.png"
    assert exp.html.filename == "d060_U41_mu05_experiment_figure.html"
    assert exp.json.filename == "d060_U41_mu05_experiment_settings.json"
    assert json.loads(exp._json().getvalue())["dataset"] == "experiment"


@pytest.mark.slow  # renders every panel to Bokeh models and inlines BokehJS
def test_html_is_offline_with_unlinked_axes_and_its_settings(dashboard):
    import json
    from html.parser import HTMLParser

    import holoviews as hv
    from bokeh.models import Range1d

    from granmri_app.elements import figure_html, static_figure

    app, _ = dashboard
    html = figure_html(app.store)
    links = []

    class Links(HTMLParser):
        def handle_starttag(self, tag, attrs):
            a = dict(attrs)
            if tag == "link" and a.get("href"):
                links.append(a["href"])
            if tag == "script" and a.get("src"):
                links.append(a["src"])

    Links().feed(html)
    assert links == []  # no stylesheet, no script from anywhere: BokehJS is inline
    assert "cdn.bokeh.org" not in html and "cdn.holoviz.org" not in html
    start = html.index('id="granmri-settings">') + len('id="granmri-settings">')
    settings = json.loads(html[start:html.index("</script>", start)].replace("<\\/", "</"))
    assert settings["dataset"] == "experiment"
    model = hv.render(static_figure(app.store), backend="bokeh")
    figures = [f for f in model.select({"type": __import__("bokeh").models.Plot})]
    y_ranges = {id(f.y_range) for f in figures}
    assert len(y_ranges) == len(figures)  # every panel its own y axis
    ranges = [(f.y_range.start, f.y_range.end) for f in figures
              if isinstance(f.y_range, Range1d) or hasattr(f.y_range, "start")]
    assert len(set(ranges)) > 3  # velocity, kappa_2, <omega^2> are not on one scale


# --------------------------------------------------------------------------- items 6, 7
def test_automatic_window_shows_the_voxels_chosen_window_not_a_stale_value(tmp_path):
    pytest.importorskip("panel")
    import panel as pn
    from bokeh.document import Document

    from granmri_app.main import create_app

    app = create_app([tmp_path])
    try:
        sig = scene_signal(n_voxel=16, rng=12)
        app.store.add(DataSet(name="s", kind="signal", role="experiment", signal=sig))
        pn.panel(app).get_root(Document())
        st, fit = app.state, app.state.fit
        chosen = app.store.results["s"].p_max.copy()
        st.voxel = 5
        assert fit.auto_window and fit.p_max not in chosen  # the slider's value: stale
        slider, box = app.fit._widgets[id(fit)][1][1:3]
        assert not slider.visible and not box.visible  # so it is not shown
        note = app.fit.window_note.object
        assert f"voxel 5: **p_max {chosen[5]:.4g} s/m**" in note
        st.voxel = 9
        assert f"voxel 9: **p_max {chosen[9]:.4g} s/m**" in app.fit.window_note.object
        fit.auto_window = False  # fixing the window starts from this voxel's
        assert fit.p_max == pytest.approx(chosen[9])
        assert slider.visible and box.visible and slider.value == pytest.approx(chosen[9])
        prof = app.store.results["s"]
        assert prof.settings["p_max_fixed"] == pytest.approx(chosen[9])
        assert app.store.voxel_data()["p_max"] <= chosen[9]
    finally:
        app.close()


@pytest.mark.parametrize("model", ["parabola", "gaussian", "cumulant"])
def test_fit_curve_is_drawn_only_inside_its_window(store, model):
    sig = scene_signal(n_voxel=8, rng=4)
    store.add(DataSet(name="s", kind="signal", role="experiment", signal=sig))
    store.state.fit.param.update(model=model, p_max=120.0)
    for voxel in range(sig.n_voxel):
        store.state.voxel = voxel
        v = store.voxel_data()
        fp = v["fit_p"][np.isfinite(v["fit_y"])]
        assert len(fp) and np.all(np.abs(fp) <= v["p_max"] + 1e-9) and v["p_max"] <= 120.0


# --------------------------------------------------------------------------- items 10, 11
def test_data_sets_are_renamed_and_removed_with_their_settings_and_references(store):
    sig = scene_signal(n_voxel=10, rng=8, radius=0.3e-3)
    store.add(DataSet(name="exp", kind="signal", role="experiment", signal=sig))
    y = sig.position * 1e3
    frame = pd.DataFrame({"position_mm": y, "velocity_mm_per_s": 5 + 0 * y,
                          "variance_mm2_per_s2": 20 * np.exp(-y), "variance_err_mm2_per_s2": 0.1})
    store.add(DataSet(name="dem", kind="profile", role="DEM average", frame=frame))
    fit = store.state.fits["exp"]
    fit.param.update(translational="dem", model="gaussian", p_max=140.0)
    omega = store.results["exp"].omega_variance.copy()
    assert np.isfinite(omega).any()
    assert store.rename("dem", "DEM d060") == "DEM d060"
    assert fit.translational == "DEM d060"  # the reference follows the rename
    np.testing.assert_array_equal(store.results["exp"].omega_variance, omega)
    assert store.rename("exp", "d060 experiment") == "d060 experiment"
    assert store.state.dataset == "d060 experiment" and store.state.fit is fit
    assert store.state.fits["d060 experiment"] is fit and fit.p_max == 140.0
    np.testing.assert_array_equal(store.results["d060 experiment"].omega_variance, omega)
    fit.p_max = 150.0  # still watched under its new name
    assert store.results["d060 experiment"].settings["p_max_fixed"] == 150.0
    assert store.rename("d060 experiment", "DEM d060") is None
    assert "taken" in store.state.error
    assert set(store.profile_table()["dataset"]) == {"d060 experiment", "DEM d060",
                                                     "DEM d060 translational"}
    store.remove("DEM d060")
    assert list(store.datasets) == ["d060 experiment"] and fit.translational == "none"
    assert np.isnan(store.results["d060 experiment"].omega_variance).all() \
        if store.results["d060 experiment"].omega_variance is not None else True
    store.remove("d060 experiment")
    assert not store.datasets and store.state.dataset is None


def test_loading_a_file_twice_gives_one_data_set_and_names_say_the_scene(tmp_path):
    from granmri_core.formats.hdf5 import write_signal

    for scene_name, rng in (("d060", 1), ("d044", 2)):
        (tmp_path / scene_name).mkdir()
        write_signal(tmp_path / scene_name / "experiment.h5", scene_signal(n_voxel=6, rng=rng))
    st = DataStore([tmp_path], upload_dir=tmp_path / "up")
    try:
        key = f"{tmp_path.name}/d060/experiment.h5"
        first = st.load_file(key)
        assert st.load_file(key) is first and list(st.datasets) == ["experiment"]
        assert "already loaded as experiment" in st.state.message
        other = st.load_file(f"{tmp_path.name}/d044/experiment.h5")
        assert other.name == "experiment (d044)" and other.scene == "d044"
        raw = (tmp_path / "d060" / "experiment.h5").read_bytes()
        up = st.upload("experiment.h5", raw)
        assert st.upload("experiment.h5", raw) is up  # the same upload again
        assert len(st.datasets) == 3 and "already loaded" in st.state.message
    finally:
        st.close()


def test_npz_lab_export_is_accepted_at_upload(store, tmp_path):
    import io

    from granmri_core.formats.lab_exports import read_signal_export
    from granmri_core.processing.process import process

    sig = scene_signal(n_voxel=8, rng=5)
    buf = io.BytesIO()
    np.savez(buf, signal=sig.signal, p=sig.p, position=sig.position)
    ds = store.upload("lab_scan.npz", buf.getvalue())
    assert ds is not None, store.state.error
    assert ds.kind == "signal" and ds.role == "experiment" and store.state.error == ""
    (tmp_path / "lab_scan.npz").write_bytes(buf.getvalue())
    want = process(read_signal_export(tmp_path / "lab_scan.npz"))
    np.testing.assert_array_equal(store.results["lab_scan"].variance, want.variance)
    assert store.upload("fake.npz", b"not a zip at all") is None
    assert "not a zip archive" in store.state.error


def test_refused_uploads_name_no_server_path(store):
    assert store.upload("bad.csv", "a,b\n1,2\n") is None
    err = store.state.error
    assert err.startswith("Upload of 'bad.csv' refused") and "position_mm" in err
    assert str(store.upload_dir) not in err and str(store.upload_dir.resolve()) not in err
    assert "upload:bad.csv" in err


def test_refused_upload_resets_the_dropper_and_says_refused(tmp_path):
    pytest.importorskip("panel")
    from granmri_app.main import create_app

    app = create_app([tmp_path])
    try:
        data = app.data
        old = data.uploader
        data.uploader.value = {"broken.h5": b"not hdf5" * 20}
        assert data.uploader is not old and not data.uploader.value
        assert data.upload_box.objects == [data.uploader]
        assert "refused" in data.upload_status.object and "complete" not in \
            data.upload_status.object
        assert "no HDF5 signature" in app.state.error
    finally:
        app.close()


# --------------------------------------------------------------------------- item 12
def test_first_page_opens_on_the_d060_scene_with_a_shear_band_voxel():
    pytest.importorskip("panel")
    from granmri_app.main import create_app

    app = create_app()  # `granmri serve` without arguments: the bundled examples
    try:
        st, store = app.state, app.store
        assert set(store.datasets) == {"experiment", "simulated_translation",
                                       "simulated_rotation", "simulated_both", "dem_profile"}
        assert {d.scene for d in store.datasets.values()} == {"d060_U41_mu05"}
        assert st.dataset == "experiment" and st.error == ""
        assert st.file.endswith("d060_U41_mu05/experiment.h5")  # not a DEM CSV
        assert st.fits["experiment"].translational == "dem_profile"
        assert np.isfinite(store.results["experiment"].omega_variance).any()
        # the shear band: where the DEM's own velocity profile is steepest (independent
        # of the fit that chose the voxel)
        dem = pd.read_csv(D060 / "dem_profile.csv", comment="#").dropna(
            subset=["velocity_mm_per_s"])
        shear = np.abs(np.gradient(dem["velocity_mm_per_s"], dem["position_mm"]))
        y = store.datasets["experiment"].signal.position[st.voxel] * 1e3
        assert np.interp(y, dem["position_mm"], shear) > 0.3 * shear.max()
        v = store.voxel_data()
        assert v["flag"] != "no fit" and np.isfinite(v["velocity_mm_per_s"])
        status = store.status_text()
        assert status.startswith("Showing experiment (scene d060_U41_mu05): ")
        assert "signal(s)" not in status and "last fit:" not in status
        assert app.status.timing.object == status
    finally:
        app.close()


def test_live_profile_legends_sit_outside_the_data_area(dashboard):
    """Item 5 of the brief (docs/dashboard_1366x768.png): the legends of the κ₂ and velocity
    panels covered the near-wall points. Every live profile panel's legend is laid out
    below its frame, none inside it, and still names every data set drawn."""
    from bokeh.models import Legend

    from granmri_app.plotdata import PROFILE_PANELS

    app, _ = dashboard
    for k, fig in enumerate(app.plots.panels.figures):
        inside = [m for m in fig.center if isinstance(m, Legend)]
        below = [m for m in fig.below if isinstance(m, Legend)]
        assert not inside and len(below) == 1, PROFILE_PANELS[k][2]
        names = {item.label["value"].split(" — ")[0] for item in below[0].items}
        drawn = {layer["name"] for layer in app.plots._profile_data[k]["layers"]}
        assert names == drawn
        assert below[0].click_policy == "mute"
