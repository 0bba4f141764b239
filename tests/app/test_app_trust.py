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
def store(tmp_path):
    st = DataStore([tmp_path], upload_dir=tmp_path / "uploads")
    yield st
    st.close()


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
        root = pn.panel(app).get_root(Document())
        variance = [c for c, _, _ in PROFILE_PANELS].index("variance_mm2_per_s2")

        def log_scaled(k):
            plot, _ = app.plots.profiles[k]._plots[root.ref["id"]]
            return isinstance(plot.state.y_scale, LogScale)

        assert not log_scaled(variance)
        app.state.log_y = True
        assert log_scaled(variance) and log_scaled(OMEGA_PANEL)
        assert not log_scaled(0)  # the velocity keeps its linear axis
        live = app.plots._profile_live[variance]
        assert live.data["log_y"] and (live.data["layers"][0]["y"] > 0).all()
    finally:
        app.close()
