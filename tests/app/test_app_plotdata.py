"""Plot data of the cumulant model and the trust cues (app.plotdata, app.state): headless.

Issue 16 items 4, 6, 7 and issue 13's app evidence: the cumulant model is the
default and its excess kurtosis reaches the plots; every fit curve is drawn only
inside its window; flagged voxels are marked, named in the hover and left out of
the autoscale; the <omega^2> panel names the route that produced it; with an
automatic window the chosen p_max per voxel is shown, not the slider's value.
Truths are independent of the code under test: a two-Gaussian mixture (known
kappa_2, excess kurtosis and signal), the sampled p values, hand-made tables.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from conftest import scene_profile, scene_signal

from granmri_app import plotdata
from granmri_app.data import DataSet
from granmri_app.state import MODELS, FitSettings
from granmri_app.store import DataStore
from granmri_core.formats.hdf5 import PFGSignal
from granmri_core.processing.process import process

RADIUS = 0.3e-3


def mixture_signal(n_voxel=6, noise=5e-4, rng=0):
    """Equal parts of two Gaussian ensembles, variances V and 3V, per voxel.

    kappa_2 = 2V, excess kurtosis 3 Var(tau) / E[tau]^2 = 3 V^2 / (2V)^2 = 0.75.
    """
    p = np.linspace(-330.0, 330.0, 61)
    v1 = np.linspace(5e-6, 20e-6, n_voxel)
    v2 = 3.0 * v1

    def truth(q):
        q = np.asarray(q, dtype=np.float64)
        return 0.5 * np.exp(-q**2 * v1[:, None] / 2) + 0.5 * np.exp(-q**2 * v2[:, None] / 2)

    gen = np.random.default_rng(rng)
    s = 1000.0 * truth(p) * np.exp(1j * 0.01 * p)
    s = s + noise * 1000.0 * (gen.standard_normal(s.shape) + 1j * gen.standard_normal(s.shape))
    sig = PFGSignal(signal=s, p=p, position=np.linspace(1e-3, 6e-3, n_voxel),
                    attrs={"source": "experiment", "particle_radius_m": RADIUS})
    return sig, 0.5 * (v1 + v2), truth


def dem_frame(n=30) -> pd.DataFrame:
    y = np.linspace(0.1e-3, 7.5e-3, n)
    v, var = scene_profile(y)
    return pd.DataFrame({"position_mm": y * 1e3, "velocity_mm_per_s": v * 1e3,
                         "variance_mm2_per_s2": 0.7 * var * 1e6,
                         "variance_err_mm2_per_s2": 0.014 * var * 1e6})


# --------------------------------------------------------------------------- item 1
def test_cumulant_is_offered_first_and_is_the_default(store):
    assert MODELS[0] == "cumulant" and set(MODELS) == {"cumulant", "gaussian", "parabola",
                                                       "rotation"}
    assert FitSettings().model == "cumulant"
    assert FitSettings.param.model.objects[0] == "cumulant"
    sig, k2, _ = mixture_signal()
    store.add(DataSet(name="mix", kind="signal", role="experiment", signal=sig))
    assert store.state.fit.model == "cumulant" and store.settings()["model"] == "cumulant"
    prof = store.results["mix"]
    assert prof.settings["model"] == "cumulant"
    # the kurtosis column reaches the table and the kurtosis panel unchanged ...
    table = store.profile_table()
    np.testing.assert_array_equal(table["kurtosis"], prof.kurtosis)
    np.testing.assert_array_equal(table["kurtosis_err"], prof.kurtosis_err)
    panel = plotdata.profile_panel(table, ["mix"], "kurtosis", "kurtosis_err")
    np.testing.assert_array_equal(panel["layers"][0]["y"], prof.kurtosis)
    # ... and it is the mixture's excess kurtosis 0.75 (the narrowest voxel is fitted as a
    # Gaussian, its kurtosis poorly determined), kappa_2 its total variance
    np.testing.assert_allclose(table["kurtosis"][1:], 0.75, rtol=0.15)
    np.testing.assert_allclose(table["variance_mm2_per_s2"], k2 * 1e6, rtol=0.02)


def test_cumulant_fit_curve_is_the_fitted_expansion_inside_the_window(store):
    sig, k2, truth = mixture_signal()
    store.add(DataSet(name="mix", kind="signal", role="experiment", signal=sig))
    prof = store.results["mix"]
    # the p^4 term is needed (3: with the geometric tail of the order shifts)
    assert set(prof.cumulant_order[1:]) <= {2, 3}
    for voxel in range(sig.n_voxel):
        store.state.voxel = voxel
        v = store.voxel_data()
        assert v["model"] == "cumulant" and v["cumulant_order"] == prof.cumulant_order[voxel]
        assert v["kurtosis"] == prof.kurtosis[voxel]
        p = v["fit_p"]
        assert p.min() == pytest.approx(-v["p_max"]) and p.max() == pytest.approx(v["p_max"])
        # the mixture's true attenuation, to the noise (a Gaussian of the same kappa_2
        # misses it by 0.04 where order 2 is chosen)
        # (4e-3: the curve is the order-2 fit to the shown, noisy points of the window)
        np.testing.assert_allclose(v["fit_y"], truth(p)[voxel], atol=4e-3)
        if v["cumulant_order"] == 2 and truth(p)[voxel].min() < 0.6:  # attenuated enough
            gauss = np.exp(-0.5 * p**2 * k2[voxel])
            assert np.max(np.abs(gauss - truth(p)[voxel])) > 0.02


def test_drawn_cumulant_fit_follows_the_points_of_its_window(tmp_path):
    """The bundled experiment (heterogeneous shear band, S0/sigma 150): in every populated
    voxel the drawn curve stays within 5 noise sd of the shown points inside the window. A
    curve rebuilt from the reported (tail-extrapolated) k2 and the kurtosis of another window
    left them by up to 1.0 in the shear band (S/S0 = 0.2 points under a curve at 1.2)."""
    from pathlib import Path

    examples = Path(__file__).resolve().parents[2] / "example_experiments"
    st = DataStore([examples])
    try:
        assert st.load_file(f"{examples.name}/d060_U41_mu05/experiment.h5") is not None
        prof = st.results["experiment"]
        sigma = prof.noise_sigma / prof.s0
        checked = 0
        for voxel in np.flatnonzero(prof.s0 > 0.3 * np.nanmax(prof.s0)):
            st.state.voxel = int(voxel)
            v = st.voxel_data()
            inside = np.abs(v["p"]) <= v["p_max"] * (1 + 1e-12)
            curve = np.interp(v["p"][inside], v["fit_p"], v["fit_y"])
            assert np.max(np.abs(curve - v["real"][inside])) < 5 * sigma[voxel], voxel
            checked += 1
        assert checked > 30
    finally:
        st.close()


@pytest.mark.parametrize("model", ["cumulant", "gaussian", "parabola", "rotation"])
@pytest.mark.parametrize("p_max", [None, 120.0])
def test_every_fit_curve_stays_inside_its_window(store, model, p_max):
    sig = scene_signal(n_voxel=8, rng=4)
    store.add(DataSet(name="s", kind="signal", role="experiment", signal=sig))
    fit = store.state.fit
    fit.model = model
    if p_max is not None:
        fit.p_max = p_max
    assert store.state.error == ""
    levels = np.unique(np.abs(sig.p))
    for voxel in range(sig.n_voxel):
        store.state.voxel = voxel
        v = store.voxel_data()
        assert np.isfinite(v["p_max"]) and np.isfinite(v["fit_y"]).all()
        assert v["fit_p"].min() == pytest.approx(-v["p_max"], abs=1e-9)
        assert v["fit_p"].max() == pytest.approx(v["p_max"], abs=1e-9)
        if p_max is not None:  # a fixed window: the setting, or the sampled |p| inside it
            assert levels[levels <= p_max].max() <= v["p_max"] + 1e-9 <= p_max + 1e-9
            assert v["p_max_setting"] == p_max and not v["auto_window"]


def test_unfitted_voxel_has_no_curve(store):
    sig = scene_signal(n_voxel=6, rng=5)
    sig.signal[2] = 0.0  # an empty voxel
    store.add(DataSet(name="s", kind="signal", role="experiment", signal=sig))
    store.state.voxel = 2
    v = store.voxel_data()
    assert "empty" in v["flag"] and not np.isfinite(v["fit_y"]).any()


# --------------------------------------------------------------------------- item 4
def flagged_table() -> pd.DataFrame:
    """A fitted-signal table with one wild flagged voxel, and a DEM line without flags."""
    rows = {"dataset": ["a"] * 4 + ["dem"] * 2, "role": ["experiment"] * 4 + ["DEM average"] * 2,
            "position_mm": [1.0, 2.0, 3.0, 4.0, 1.0, 4.0],
            "variance_mm2_per_s2": [10.0, 12.0, 14.0, 900.0, 9.0, 15.0],
            "variance_err_mm2_per_s2": [0.5, 0.5, 0.5, 40.0, np.nan, np.nan],
            "omega_variance_rad2_per_s2": [1e3, 1.1e3, np.nan, 5e4, np.nan, np.nan],
            "omega_variance_err_rad2_per_s2": [10.0, 10.0, np.nan, 1e3, np.nan, np.nan],
            "flag": ["ok", "unseparated", "ok", "non_parabolic;truncation", "ok", "ok"],
            "route": ["joint fit"] * 4 + [""] * 2}
    return pd.DataFrame(rows)


def test_flagged_voxel_is_marked_and_left_out_of_the_autoscale():
    table = flagged_table()
    panel = plotdata.profile_panel(table, ["a", "dem"], "variance_mm2_per_s2",
                                   "variance_err_mm2_per_s2")
    a, dem = panel["layers"]
    # 'unseparated' concerns the <omega^2> split only: the variance stays trusted
    np.testing.assert_array_equal(a["ok"], [True, True, True, False])
    assert a["flag"][3] == "non_parabolic;truncation" and dem["ok"].all()
    lo, hi = panel["y_range"]
    assert lo < 9.0 and 15.0 < hi < 20.0  # the trusted values of both layers, padded
    omega = plotdata.profile_panel(table, ["a", "dem"], "omega_variance_rad2_per_s2",
                                   "omega_variance_err_rad2_per_s2")
    np.testing.assert_array_equal(omega["layers"][0]["ok"], [True, False, False])
    assert omega["layers"][0]["x"].tolist() == [1.0, 2.0, 4.0]  # NaN rows dropped
    lo, hi = omega["y_range"]
    assert lo < 1e3 < hi < 1.1e3  # only the one trusted value sets the range
    # nothing trusted: the range falls back to every value
    table["flag"] = "truncation"
    lo, hi = plotdata.profile_panel(table, ["a"], "variance_mm2_per_s2", None)["y_range"]
    assert lo < 10.0 and hi > 900.0


def test_flagged_voxel_is_hollow_grey_with_value_error_and_flag_in_the_hover():
    pytest.importorskip("holoviews")
    import holoviews.plotting.bokeh  # noqa: F401 - the backend the options belong to

    from granmri_app.elements import FLAGGED_COLOR, PROFILE_PANELS, profile_data, profile_element

    panel = [c for c, _, _ in PROFILE_PANELS].index("variance_mm2_per_s2")
    data = profile_data(flagged_table(), ["a", "dem"], "variance_mm2_per_s2",
                        "variance_err_mm2_per_s2")
    overlay = profile_element(data, {"a": "experiment", "dem": "DEM average"}, panel)
    assert overlay.opts.get("plot").kwargs["ylim"] == pytest.approx(data["y_range"])
    scatter = next(el for el in overlay if el.label == "a — experiment"
                   and el.__class__.__name__ == "Scatter")
    frame = scatter.dframe()
    assert frame["marker_fill"].tolist()[3] == "#ffffff"  # hollow
    assert frame["marker_line"].tolist() == [frame["marker_line"][0]] * 3 + [FLAGGED_COLOR]
    assert frame["marker_fill"][0] != "#ffffff"
    assert frame["value_text"].tolist() == ["10 ± 0.5", "12 ± 0.5", "14 ± 0.5", "900 ± 40"]
    assert frame["flag"].tolist()[3] == "non_parabolic;truncation"
    tips = dict(scatter.opts.get("plot").kwargs["hover_tooltips"])
    assert tips["flag"] == "@flag" and "@value_text" in tips.values()
    bars = next(el for el in overlay if el.label == "a — experiment"
                and el.__class__.__name__ == "Segments")
    assert bars.dframe()["bar_color"].tolist()[3] == FLAGGED_COLOR
    # the window panel: its value is the window itself (no clash with the hover column)
    table = flagged_table().assign(p_max_s_per_m=[100.0, 150.0, 200.0, 250.0, np.nan, np.nan])
    window = [c for c, _, _ in PROFILE_PANELS].index("p_max_s_per_m")
    overlay = profile_element(profile_data(table, ["a"], "p_max_s_per_m", None),
                              {"a": "experiment"}, window)
    frame = next(el for el in overlay if el.__class__.__name__ == "Scatter").dframe()
    assert frame["p_max_s_per_m"].tolist() == [100.0, 150.0, 200.0, 250.0]
    assert frame["marker_fill"].tolist() == [frame["marker_fill"][0]] * 3 + ["#ffffff"]
    assert frame["marker_fill"][0].startswith("#") and frame["value_text"][0] == "100"


def test_flags_of_a_real_joint_fit_mark_only_the_omega_panel(store):
    """Joint fit without homogeneous translation: every voxel unseparated (core flag)."""
    store.add(DataSet(name="s", kind="signal", role="experiment",
                      signal=scene_signal(n_voxel=8, rng=6)))
    store.state.fit.model = "rotation"
    prof = store.results["s"]
    assert all("unseparated" in f for f in prof.flag if f != "ok")
    table = store.profile_table()
    np.testing.assert_array_equal(table["flag"], prof.flag)
    var = plotdata.profile_panel(table, ["s"], "variance_mm2_per_s2", "variance_err_mm2_per_s2")
    harmless = plotdata.DECOMPOSITION_FLAGS | {"ok", "nonlinear_phase"}
    only_split = np.array([set(f.split(";")) <= harmless for f in var["layers"][0]["flag"]])
    assert only_split.any()
    np.testing.assert_array_equal(var["layers"][0]["ok"], only_split)
    omega = plotdata.profile_panel(table, ["s"], "omega_variance_rad2_per_s2",
                                   "omega_variance_err_rad2_per_s2")
    assert not omega["layers"][0]["ok"].any()


@pytest.mark.parametrize("flag, velocity, variance, omega", [
    ("ok", True, True, True),
    ("unseparated", True, True, False),
    ("no_translational", True, True, False),
    ("nonlinear_phase", False, True, True),  # the velocity's error was scaled
    ("zero_variance", True, False, False),
    ("truncation;non_parabolic", True, False, False),
    ("low_snr", False, False, False),
    ("a_flag_from_the_future", False, False, False),
])
def test_each_panel_is_marked_by_the_flags_that_concern_it(flag, velocity, variance, omega):
    assert plotdata.trusted(flag, "velocity_mm_per_s") is velocity
    for column in ("variance_mm2_per_s2", "kurtosis", "p_max_s_per_m"):
        assert plotdata.trusted(flag, column) is variance
    assert plotdata.trusted(flag, "omega_variance_rad2_per_s2") is omega


def test_kurtosis_range_ignores_far_out_values():
    """Where kappa_2 ~ 0 the excess kurtosis explodes: drawn, but not setting the range."""
    k = np.array([0.4, 0.7, 1.0, 1.2, 0.9, 2.0, 3.5, 1.1, 0.8, -40.0, 1e6])
    table = pd.DataFrame({"dataset": "a", "role": "experiment",
                          "position_mm": np.arange(len(k), dtype=float), "kurtosis": k,
                          "kurtosis_err": 0.1, "flag": "ok", "route": ""})
    panel = plotdata.profile_panel(table, ["a"], "kurtosis", "kurtosis_err")
    assert len(panel["layers"][0]["y"]) == len(k)  # every value drawn
    lo, hi = panel["y_range"]
    assert -1.0 < lo < 0.4 and 3.5 < hi < 4.0


# --------------------------------------------------------------------------- item 3
def test_route_label_follows_the_settings(store):
    store.add(DataSet(name="exp", kind="signal", role="experiment",
                      signal=scene_signal(n_voxel=10, radius=RADIUS, rng=7)))
    store.add(DataSet(name="dem", kind="profile", role="DEM average", frame=dem_frame()))
    sim = scene_signal(n_voxel=10, radius=RADIUS, rng=8, source="simulation",
                       case="translation")
    store.add(DataSet(name="trans", kind="signal", role="case 1 (translation)", signal=sim))
    fit = store.fit_of("exp")

    def route():
        table = store.profile_table()
        routes = set(table.loc[table["dataset"] == "exp", "route"])
        assert len(routes) == 1
        return routes.pop(), plotdata.omega_title(table, "exp")

    assert route() == ("", "Angular velocity variance ⟨ω²⟩ (needs a translational reference)")
    fit.translational = "dem"
    assert route() == ("κ₂ difference with rolling cross term",
                       "⟨ω²⟩ from κ₂ difference with rolling cross term")
    fit.model = "gaussian"
    assert route()[0] == "linear difference V_total − ⟨u²⟩"
    fit.translational = "trans"
    assert route()[0] == "ratio S_total/S_trans"
    fit.model = "rotation"
    assert route()[0] == "ratio S_total/S_trans"
    fit.translational = "dem"
    assert route()[0] == "rotation model, ⟨u²⟩ held at the reference"
    fit.translational = "none"
    assert route()[0] == "joint fit (unseparated)"
    assert "joint fit" in store.results["exp"].settings["decomposition"]


def test_route_of_rotation_only_signals():
    assert plotdata.route_label("rotation-only signal (<u^2> = 0)") == "rotation-only signal"
    assert plotdata.route_label("joint fit of <u^2> and <omega^2>", ["ok", "ok"]) == "joint fit"
    assert plotdata.route_label("joint fit of <u^2> and <omega^2>",
                                ["unseparated", "ok"]) == "joint fit (partly unseparated)"
    assert plotdata.route_label(None) == "" and plotdata.route_label("new route") == "new route"
    dem_cross = ("second cumulants: <omega^2> = (k2_total - k2_translational - cross) / "
                 "(0.4 R^2); cross term from the DEM's own spin-resolved kappa2_cross (its error)")
    assert plotdata.route_label(dem_cross) == "κ₂ difference with the DEM's cross term"
    rot = process(scene_signal(n_voxel=6, rng=9, source="simulation", case="rotation"),
                  model="rotation", p_max=100.0)
    assert plotdata.route_label(rot.settings["decomposition"], rot.flag) == \
        "rotation-only signal"


def test_case2_route_and_title_follow_the_data_set_shown(store):
    store.add(DataSet(name="c2", kind="signal", role="case 2 (rotation)",
                      signal=scene_signal(n_voxel=6, rng=10, source="simulation",
                                          case="rotation")))
    store.add(DataSet(name="exp", kind="signal", role="experiment",
                      signal=scene_signal(n_voxel=6, rng=11)))
    store.add(DataSet(name="dem", kind="profile", role="DEM average", frame=dem_frame()))
    store.fit_of("exp").translational = "dem"
    table = store.profile_table()
    assert set(table.loc[table["dataset"] == "c2", "route"]) == {
        "rotation-only signal (Eq. 14: κ₂ / (0.4 R²))"}
    assert plotdata.omega_title(table, "c2") == "⟨ω²⟩ from rotation-only signal (Eq. 14: κ₂ / " \
        "(0.4 R²))"
    assert plotdata.omega_title(table, "exp") == "⟨ω²⟩ from κ₂ difference with rolling cross term"


def test_variance_panel_is_labelled_apparent_kappa2():
    pytest.importorskip("holoviews")
    from granmri_app.elements import DIMS, PROFILE_PANELS

    assert DIMS["variance_mm2_per_s2"].pprint_label == "apparent variance κ₂ (mm²/s²)"
    titles = {c: t for c, _, t in PROFILE_PANELS}
    assert "⟨u²⟩" not in titles["variance_mm2_per_s2"]
    assert titles["kurtosis"] == "excess kurtosis κ₄/κ₂² (heterogeneity of agitation)"


# --------------------------------------------------------------------------- item 5
def test_automatic_window_shows_the_chosen_p_max_per_voxel(store):
    sig = scene_signal(rng=12)
    store.add(DataSet(name="s", kind="signal", role="experiment", signal=sig))
    fit = store.state.fit
    assert fit.auto_window
    prof = store.results["s"]
    chosen = prof.p_max
    assert len(np.unique(chosen)) > 1  # the automatic window differs between voxels
    table = store.profile_table()
    np.testing.assert_array_equal(table["p_max_s_per_m"], chosen)
    panel = plotdata.profile_panel(table, ["s"], "p_max_s_per_m", None)
    np.testing.assert_array_equal(panel["layers"][0]["y"], chosen)
    np.testing.assert_array_equal(panel["layers"][0]["p_max"], chosen)  # for the hovers
    text = store.window_text()
    assert text.startswith("Automatic window") and f"{fit.p_max:g}" not in text
    assert f"{chosen.min():.4g}–{chosen.max():.4g} s/m" in text
    for voxel in (0, 10):
        store.state.voxel = voxel
        assert store.voxel_data()["p_max"] == chosen[voxel]
        assert store.voxel_data()["auto_window"]
    fit.p_max = 150.0
    assert store.window_text().startswith("Fixed window")
    assert not store.voxel_data()["auto_window"]


def test_dashboard_shows_kurtosis_and_window_panels_when_they_apply(tmp_path):
    pytest.importorskip("panel")
    import panel as pn
    from bokeh.document import Document

    from granmri_app.elements import KURTOSIS_PANEL, WINDOW_PANEL
    from granmri_app.main import create_app

    app = create_app([tmp_path])
    try:
        sig, _, _ = mixture_signal()
        app.store.add(DataSet(name="mix", kind="signal", role="experiment", signal=sig))
        pn.panel(app).get_root(Document())
        plots = app.plots
        kurt, window = plots.panels.figures[KURTOSIS_PANEL], plots.panels.figures[WINDOW_PANEL]

        def drawn(fig):  # points drawn in a live profile panel
            return sum(len(r.data_source.data.get("position_mm", [])) for r in fig.renderers
                       if "value_end" not in r.data_source.data)

        assert plots.applies(KURTOSIS_PANEL) and plots.applies(WINDOW_PANEL)
        assert drawn(kurt) and drawn(window)
        assert "Automatic window, chosen per voxel" in app.fit.window_note.object
        assert "excess kurtosis" in plots.summary.object and "κ₂ = " in plots.summary.object
        np.testing.assert_array_equal(plots._profile_data[KURTOSIS_PANEL]["layers"][0]["y"],
                                      app.store.results["mix"].kurtosis)
        # a panel that does not apply stays in place (no page re-layout), empty, saying so
        app.state.fit.model = "gaussian"
        assert not plots.applies(KURTOSIS_PANEL) and drawn(kurt) == 0
        assert "cumulant model only" in kurt.title.text
        assert plots.panels.figures[KURTOSIS_PANEL] is kurt  # updated in place
        app.state.fit.p_max = 150.0
        assert not plots.applies(WINDOW_PANEL) and drawn(window) == 0
        assert "automatic window only" in window.title.text
        assert app.fit.window_note.object.startswith("Fixed window")
        app.store.add(DataSet(name="other", kind="signal", role="experiment",
                              signal=scene_signal(n_voxel=6, rng=13)))
        app.state.dataset = "mix"
        app.state.fit.model = "cumulant"
        kurt = plots.panels.figures[KURTOSIS_PANEL]
        assert plots.applies(KURTOSIS_PANEL) and drawn(kurt)
        assert plots.profiles[KURTOSIS_PANEL].object is kurt
        assert app.store.state.error == ""
    finally:
        app.close()
