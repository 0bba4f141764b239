"""HoloViews elements of the granmri dashboard, built from :class:`app.store.DataStore` data.

Plain functions of the store's plot data (no widgets, no streams): the live
panels of :mod:`app.views` and the static HTML export use the same builders.
Units on every axis: mm, mm/s, mm^2/s^2, rad^2/s^2, s/m, rad. Non-finite
values are dropped before plotting (HoloViews warns on all-NaN ranges).
"""

from __future__ import annotations

import hashlib
import math

import holoviews as hv
import numpy as np

from . import plotdata
from .data import DEM_TRANSLATIONAL
from .plotdata import (
    FLAGGED_COLOR,
    KURTOSIS_PANEL,
    LINE_ROLES,
    OMEGA_PANEL,
    PROFILE_PANELS,
    ROLE_COLORS,
    WINDOW_PANEL,
    dataset_colors,
    error_bars,
    layer_label,
    plottable,
    visible_panels,
)
from .state import LOG_COLUMNS
from .store import DataStore

__all__ = [
    "DIMS",
    "ROLE_COLORS",
    "PROFILE_PANELS",
    "OMEGA_PANEL",
    "KURTOSIS_PANEL",
    "WINDOW_PANEL",
    "FLAGGED_COLOR",
    "heatmap_element",
    "voxel_marker",
    "voxel_signal_element",
    "voxel_phase_element",
    "voxel_summary",
    "scan_element",
    "profile_data",
    "table_routes",
    "profile_element",
    "layer_label",
    "LINE_ROLES",
    "static_figure",
    "figure_html",
    "signature",
    "VoxelPanels",
    "ProfilePanels",
]

DIMS = {
    "p": hv.Dimension("p", label="p", unit="s/m"),
    "p_max": hv.Dimension("p_max", label="fit window p_max", unit="s/m"),
    "position_mm": hv.Dimension("position_mm", label="distance from inner wall", unit="mm"),
    "magnitude": hv.Dimension("magnitude", label="|S/S0|", unit="1"),
    "signal": hv.Dimension("signal", label="S/S0", unit="1"),
    "phase": hv.Dimension("phase", label="phase of S/S0", unit="rad"),
    "velocity_mm_per_s": hv.Dimension("velocity_mm_per_s", label="mean velocity", unit="mm/s"),
    "velocity_err_mm_per_s": hv.Dimension("velocity_err_mm_per_s", label="error", unit="mm/s"),
    "variance_mm2_per_s2": hv.Dimension("variance_mm2_per_s2", label="apparent variance κ₂",
                                        unit="mm²/s²"),
    "variance_err_mm2_per_s2": hv.Dimension("variance_err_mm2_per_s2", label="error",
                                            unit="mm²/s²"),
    "omega_variance_rad2_per_s2": hv.Dimension("omega_variance_rad2_per_s2", label="⟨ω²⟩",
                                               unit="rad²/s²"),
    "omega_variance_err_rad2_per_s2": hv.Dimension("omega_variance_err_rad2_per_s2",
                                                   label="error", unit="rad²/s²"),
    "kurtosis": hv.Dimension("kurtosis", label="excess kurtosis κ₄/κ₂²", unit="1"),
    "kurtosis_err": hv.Dimension("kurtosis_err", label="error", unit="1"),
    "p_max_s_per_m": hv.Dimension("p_max_s_per_m", label="fit window p_max", unit="s/m"),
    "dataset": hv.Dimension("dataset", label="data set"),
    "value_text": hv.Dimension("value_text", label="value ± error"),
    "flag": hv.Dimension("flag", label="flag"),
    "route": hv.Dimension("route", label="⟨ω²⟩ route"),
}
#: Every plot stretches to the width its slot in the page gives it (the page wraps the
#: plots into as many columns as fit: no horizontal scroll from 1366 px up).
_PLOT = dict(responsive=True, min_width=300, height=290, tools=["hover"], show_grid=True,
             toolbar="right",
             fontscale=0.9)
_HOLLOW = "#ffffff"


# --------------------------------------------------------------------------- elements
def heatmap_element(data: dict | None) -> hv.QuadMesh:
    """|S/S0| across the gap and p (the paper's Fig. 10a, every p at once)."""
    if data is None:
        data = {"p": np.array([0.0, 1.0]), "position_mm": np.array([0.0, 1.0]),
                "magnitude": np.zeros((2, 2))}
    mag = np.nan_to_num(data["magnitude"], nan=0.0, posinf=0.0, neginf=0.0)
    mesh = hv.QuadMesh((data["p"], data["position_mm"], mag),
                       kdims=[DIMS["p"], DIMS["position_mm"]], vdims=[DIMS["magnitude"]])
    # No tap *tool*: the plot's tap event reaches the Tap stream without one, and a tool
    # would select a quad, which re-renders all n_voxel x n_p quads in the browser
    # (~0.2 s of a voxel click, issue 16). Selection styles stay opaque all the same.
    return mesh.opts(cmap="viridis", colorbar=True, clim=(0.0, 1.0), framewise=True,
                     nonselection_fill_alpha=1.0, selection_fill_alpha=1.0, line_alpha=0.0,
                     nonselection_line_alpha=0.0, selection_line_alpha=0.0,
                     title="|S/S0| across the gap (click a voxel)",
                     **dict(_PLOT, tools=["hover"]))


def voxel_marker(position_mm: float) -> hv.HLine:
    """The selected voxel on the heat map (a separate layer: Tap streams need one source)."""
    shown = bool(np.isfinite(position_mm))
    return hv.HLine(position_mm if shown else 0.0).opts(
        color="white", line_dash="dashed", line_width=1.5, alpha=1.0 if shown else 0.0)


def voxel_signal_element(v: dict | None, use_real: bool = True) -> hv.Overlay:
    """Selected voxel: data (dots) and fitted model (red) against p, window shaded (Fig. 10b)."""
    v = v or _empty_voxel()
    y = v["real"] if use_real else v["magnitude"]
    ylabel = "Re(S/S0·e^(−ivp)) (1)" if use_real else "|S/S0| (1)"
    win = v["p_max"] if np.isfinite(v["p_max"]) else 0.0
    span = hv.VSpan(-win, win).opts(color="#ffd54f", alpha=0.25)
    points = hv.Scatter(plottable(v["p"], y), DIMS["p"], DIMS["signal"]).opts(
        color="#222222", size=4)
    fit = hv.Curve(plottable(v["fit_p"], v["fit_y"]), DIMS["p"], DIMS["signal"]).opts(
        color="#d62728", line_width=2)
    title = f"Voxel {v['voxel']}: data and fit, window shaded (Fig. 10b)"
    return _framewise(span * points * fit).opts(title=title, xlabel="p (s/m)", ylabel=ylabel,
                                                **_PLOT)


def voxel_phase_element(v: dict | None) -> hv.Overlay:
    """Selected voxel: unwrapped phase (dots) and the velocity line v·p (Fig. 10c)."""
    v = v or _empty_voxel()
    win = v["p_max"] if np.isfinite(v["p_max"]) else 0.0
    span = hv.VSpan(-win, win).opts(color="#ffd54f", alpha=0.25)
    points = hv.Scatter(plottable(v["p"], v["phase"]), DIMS["p"], DIMS["phase"]).opts(
        color="#222222", size=4)
    line = hv.Curve(plottable(v["p"], v["phase_line"]), DIMS["p"], DIMS["phase"]).opts(
        color="#1f77b4", line_width=2)
    title = f"Phase; slope v = {v['velocity_mm_per_s']:.4g} mm/s (Fig. 10c)"
    return _framewise(span * points * line).opts(title=title, xlabel="p (s/m)",
                                                 ylabel="phase of S/S0 (rad)", **_PLOT)


def voxel_summary(v: dict | None) -> str:
    """One line of text: the selected voxel's fitted values (Markdown)."""
    if v is None:
        return "_No signal loaded: pick a served file and press Load, or upload one._"
    if v["flag"] == "no fit":
        return f"**Voxel {v['voxel']}** at {v['position_mm']:.3g} mm: not fitted (see the error)."
    kurt = ""
    if v.get("model") == "cumulant" and np.isfinite(v.get("kurtosis", math.nan)):
        order = "Gaussian fit" if v.get("cumulant_order") == 1 else "fit with κ₄"
        kurt = (f"excess kurtosis {v['kurtosis']:.3g} ± {v['kurtosis_err']:.2g} "
                f"({order}), ")
    setting = v.get("p_max_setting", math.nan)
    window = "chosen for this voxel" if v.get("auto_window") else (
        f"fixed at {setting:.4g} s/m" if np.isfinite(setting) else "fixed")
    return (f"**Voxel {v['voxel']}** at {v['position_mm']:.3g} mm: "
            f"v = {v['velocity_mm_per_s']:.4g} mm/s, "
            f"κ₂ = {_pm(v['variance_mm2_per_s2'], v.get('variance_err_mm2_per_s2'))} mm²/s², "
            f"{kurt}window |p| ≤ {v['p_max']:.4g} s/m ({window}), flag `{v['flag']}`")


def scan_element(s: dict | None) -> hv.Overlay:
    """Fitted variance against the window p_max, chosen window marked (Figs. 7, 9)."""
    if s is None:
        s = {"p_max_grid": np.array([]), "variance_mm2_per_s2": np.array([]),
             "variance_err_mm2_per_s2": np.array([]), "p_max": 0.0,
             "reference_mm2_per_s2": math.nan, "reference_kappa2_mm2_per_s2": math.nan}
    grid, var, err = plottable(s["p_max_grid"], s["variance_mm2_per_s2"],
                             error_bars(s["variance_err_mm2_per_s2"]))
    vdim = DIMS["variance_mm2_per_s2"]
    points = hv.Scatter((grid, var), DIMS["p_max"], vdim, label="fit").opts(
        color="#1f77b4", size=6, tools=["hover"])
    bars = hv.ErrorBars((grid, var, err), DIMS["p_max"],
                        [vdim, DIMS["variance_err_mm2_per_s2"]]).opts(color="#1f77b4")
    chosen = hv.VLine(s["p_max"] if np.isfinite(s["p_max"]) else 0.0).opts(
        color="#d62728", line_dash="dashed")
    lo, hi = (grid.min(), grid.max()) if len(grid) else (0.0, 1.0)
    # like with like: the fitted kappa_2 against the DEM's apparent kappa_2, and the
    # translational part beside it (always both layers: a DynamicMap keeps its structure)
    k2, trans = s.get("reference_kappa2_mm2_per_s2", math.nan), s["reference_mm2_per_s2"]
    dem = hv.Curve(plottable([lo, hi], [k2, k2]), DIMS["p_max"], vdim,
                   label="DEM apparent κ₂").opts(color=ROLE_COLORS["DEM average"],
                                                 line_width=1.5, line_dash="dashed")
    dem_trans = hv.Curve(plottable([lo, hi], [trans, trans]), DIMS["p_max"], vdim,
                         label="DEM translational ⟨u²⟩").opts(
        color=ROLE_COLORS[DEM_TRANSLATIONAL], line_width=1.5, line_dash="dotted")
    return _framewise(points * bars * chosen * dem * dem_trans).opts(
        title="Apparent variance κ₂ against fit window (Figs. 7, 9)", legend_position="top_left",
        xlabel="fit window p_max (s/m)", ylabel="apparent variance κ₂ (mm²/s²)", **_PLOT)


def profile_data(table, names: list[str], column: str, err: str | None,
                 shown: str | None = None, log_y: bool = False, routes=None,
                 columns=None) -> dict:
    """One profile panel's data (:func:`app.plotdata.profile_panel`) and its ``title``.

    The <omega^2> panel's title names the route that produced the shown data
    set's values (:func:`app.plotdata.omega_title`).
    """
    out = plotdata.profile_panel(table, names, column, err, log_y and column in LOG_COLUMNS,
                                 columns=columns)
    titles = {c: t for c, _, t in PROFILE_PANELS}
    out["title"] = (plotdata.omega_title(table, shown) if column == PROFILE_PANELS[OMEGA_PANEL][0]
                    else titles.get(column, column))
    if routes is None:
        routes = table_routes(table)
    for layer in out["layers"]:
        layer["route"] = str(routes.get(layer["name"], ""))
    return out


def table_routes(table) -> dict[str, str]:
    """Data set -> how its <omega^2> was obtained (the table's ``route``), for
    :func:`profile_data` (computed once per table when several panels are made)."""
    if not len(table):
        return {}
    first = table.drop_duplicates("dataset")
    return dict(zip(first["dataset"], first["route"].astype(str), strict=True))


def profile_element(data: dict | None, roles: dict[str, str], panel: int,
                    cache: dict | None = None) -> hv.Overlay:
    """One profile panel (:data:`PROFILE_PANELS`): every data set overlaid.

    Fitted signals are markers with error bars (one point per voxel), direct
    averages and imported profiles lines with error bars (the paper's Figs. 10d,
    11, 12). Flagged voxels (``ok`` False in the data) are hollow markers with grey
    outline and error bar, and are left out of the y range; the hover shows value
    ± error, the flags, the fit window and, for <omega^2>, the route. The layers
    follow ``data["layers"]``, so a DynamicMap keeps its structure as long as the
    list of data sets does. Legend entries mute (hide) their layers; the muted
    state survives updates. ``cache`` (signature -> layers) returns the very same
    elements for unchanged data, which Bokeh then does not resend.
    """
    col, err, _ = PROFILE_PANELS[panel]
    data = data or {"layers": [], "y_range": None, "title": PROFILE_PANELS[panel][2]}
    layers_in = data["layers"]
    # one colour per data set for the whole dashboard (every panel, every export)
    colors = dataset_colors(list(dict.fromkeys([*roles, *(d["name"] for d in layers_in)])),
                            roles)
    ydim = DIMS[col]
    layers = []
    for d in layers_in:
        name = d["name"]
        key = (panel, name, roles.get(name, ""), colors[name], signature(d))
        if cache is not None and key in cache:
            layers += cache[key]
            continue
        made = _profile_layers(d, roles.get(name, ""), colors[name], ydim, err is not None)
        layers += made
        if cache is not None:
            cache[key] = made
    if not layers:
        layers = [hv.Curve(([], []), DIMS["position_mm"], ydim).opts(framewise=True)]
    opts = dict(_PLOT)
    if data.get("y_range") is not None:
        opts["ylim"] = tuple(data["y_range"])
    if data.get("log_y"):
        opts["logy"] = True
    return hv.Overlay(layers).opts(
        title=data.get("title", ""), legend_position="top_right",
        legend_opts={"click_policy": "mute", "label_text_font_size": "7.5pt",
                     "background_fill_alpha": 0.7, "spacing": 0, "padding": 4,
                     "glyph_height": 12, "label_height": 12}, **opts)


def _profile_layers(d: dict, role: str, color: str, ydim, has_err: bool) -> list:
    """Main glyph and error bars of one data set in a profile panel (see profile_element)."""
    name, x, y, e, ok = d["name"], d["x"], d["y"], d["err"], d["ok"]
    label = layer_label(name, role, d.get("definition", ""))
    n = len(x)
    tag = np.full(n, name, dtype=object)  # the data set, for hover and tests
    text = np.array(_value_texts(y, e, has_err),
                    dtype=object)
    flag = np.asarray(d["flag"], dtype=object)
    route = np.full(n, d.get("route", ""), dtype=object)
    window = np.asarray(d.get("p_max", np.full(n, np.nan)), dtype=np.float64)
    line = np.where(ok, color, FLAGGED_COLOR).astype(object)
    fill = np.where(ok, color, _HOLLOW).astype(object)
    hover = [("data set", "@dataset"), (ydim.pprint_label, "@value_text"), ("flag", "@flag"),
             ("position (mm)", "@position_mm{0.000}")]
    if np.isfinite(window).any() and ydim.name != "p_max_s_per_m":
        hover.append(("fit window p_max (s/m)", "@window_s_per_m{0.0}"))
    if route.any() and ydim.name.startswith("omega_"):
        hover.append(("⟨ω²⟩ route", "@route"))
    vdims = [ydim, DIMS["dataset"], DIMS["value_text"], DIMS["flag"], DIMS["route"],
             hv.Dimension("window_s_per_m", label="fit window p_max", unit="s/m"),
             "marker_line", "marker_fill"]
    table = (x, y, tag, text, flag, route, window, line, fill)
    if role in LINE_ROLES:
        main = hv.Curve(table, DIMS["position_mm"], vdims, label=label).opts(
            line_width=2, line_dash=LINE_ROLES[role],
            tools=["hover"], hover_tooltips=hover, framewise=True, color=color,
            muted_alpha=0.05)
    else:
        main = hv.Scatter(table, DIMS["position_mm"], vdims, label=label).opts(
            size=5, tools=["hover"], hover_tooltips=hover, framewise=True,
            line_color="marker_line", fill_color="marker_fill", muted_alpha=0.05)
    # error bars as Segments, a glyph: the legend mutes it with its markers
    # (ErrorBars draws a Bokeh Whisker annotation, which legends cannot handle)
    bars = hv.Segments((x, y - e, x, y + e, line),
                       [DIMS["position_mm"], ydim, "position_end_mm", "value_end"],
                       ["bar_color"], label=label).opts(
        alpha=0.6, framewise=True, color="bar_color", muted_alpha=0.05)
    if role not in LINE_ROLES:
        return [main, bars]
    # a line cannot be hollow point by point: flagged rows of a table get hollow markers
    # (always a layer, possibly empty, so the panel keeps its structure)
    bad = ~np.asarray(ok, dtype=bool)
    marks = hv.Scatter((x[bad], y[bad], tag[bad], text[bad], flag[bad]), DIMS["position_mm"],
                       [hv.Dimension("flagged_value", label=ydim.label, unit=ydim.unit),
                        DIMS["dataset"], DIMS["value_text"], DIMS["flag"]], label=label).opts(
        size=5, fill_color=_HOLLOW, line_color=FLAGGED_COLOR, framewise=True, tools=["hover"],
        hover_tooltips=hover[:3], muted_alpha=0.05)
    return [main, bars, marks]


def static_figure(store: DataStore) -> hv.Layout:
    """All panels for the data set shown, as plain elements (HTML export).

    The panels, legends, colours, flags and log axes of the screen; every panel keeps
    its own axes (``shared_axes=False``, ``axiswise``), since velocity, kappa_2 and
    <omega^2> have nothing in common but the position.
    """
    table = store.profile_table()
    names = list(dict.fromkeys(table["dataset"]))
    roles = dict(zip(table["dataset"], table["role"], strict=True))
    v = store.voxel_data()
    heat = heatmap_element(store.heatmap()) * voxel_marker(v["position_mm"] if v else math.nan)
    shown = visible_panels(store.fit_of())
    profiles = [profile_element(profile_data(table, names, PROFILE_PANELS[k][0],
                                             PROFILE_PANELS[k][1], store.state.dataset,
                                             store.state.log_y),
                                roles, k) for k in shown]
    panels = [heat, voxel_signal_element(v, store.fit_of().fit_on == "real"),
              voxel_phase_element(v), scan_element(store.scan_data()), *profiles]
    for panel in panels:  # a file has no page to stretch into: fixed sizes
        panel.opts(axiswise=True, responsive=False, width=480, height=330)
    title = f"granmri — {store.state.dataset}: {store.describe_settings()}"
    return hv.Layout(panels).cols(3).opts(title=title, shared_axes=False)


def figure_html(store: DataStore) -> str:
    """The figure as one self-contained HTML page: BokehJS inline, no network at all.

    The settings that produced it (:func:`app.export.settings_json`) are embedded as
    ``<script type="application/json" id="granmri-settings">``.
    """
    from bokeh.embed.bundle import bundle_for_objs_and_resources
    from bokeh.embed.elements import html_page_for_render_items
    from bokeh.embed.util import OutputDocumentFor, standalone_docs_json_and_render_items
    from bokeh.resources import INLINE

    from .export import settings_json

    model = hv.render(static_figure(store), backend="bokeh")
    with OutputDocumentFor([model], always_new=False) as doc:
        docs_json, items = standalone_docs_json_and_render_items([model])
        bundle = bundle_for_objs_and_resources([doc], INLINE)
        # Bokeh lists the external files of every *registered* model class (Panel's
        # widgets among them, as relative server paths), used or not: the figure needs
        # none of them (BokehJS itself is inline), and offline they could only fail.
        bundle.js_files, bundle.css_files = [], []
        html = html_page_for_render_items(bundle, docs_json, items, title="granmri figure")
    settings = settings_json(store).decode("utf-8").replace("</", "<\\/")
    tag = f'<script type="application/json" id="granmri-settings">{settings}</script>'
    end = html.rindex("</head>")  # the page's own: BokehJS's code has the string too
    return html[:end] + tag + "\n" + html[end:]


def _framewise(overlay):
    """Re-range every data layer on each update (annotations do not set ranges)."""
    for layer in overlay:
        if not isinstance(layer, (hv.VSpan, hv.HLine, hv.VLine)):
            layer.opts(framewise=True)
    return overlay


def _pm(value, err) -> str:
    """``value ± err`` (4 significant digits; the error alone if unknown)."""
    if err is None or not np.isfinite(err) or err == 0:
        return f"{value:.4g}"
    return f"{value:.4g} ± {err:.2g}"


def _empty_voxel() -> dict:
    nan = np.array([np.nan])
    return {"voxel": 0, "position_mm": math.nan, "p": nan, "magnitude": nan, "real": nan,
            "phase": nan, "phase_line": nan, "fit_p": nan, "fit_y": nan, "p_max": math.nan,
            "velocity_mm_per_s": math.nan, "variance_mm2_per_s2": math.nan, "flag": ""}


class VoxelPanels:
    """The per-voxel panels of the live page as Bokeh figures updated in place.

    The same plots as :func:`voxel_signal_element`, :func:`voxel_phase_element`,
    :func:`scan_element` and :func:`voxel_marker` (which the exports keep using),
    but a voxel change only replaces the data of a few ``ColumnDataSource`` objects
    and moves a few annotations: no element is rebuilt and no range is computed on the
    server (the figures' ``DataRange1d`` follow the data in the browser). Rebuilding
    four HoloViews overlays per voxel cost about 0.3 s on the server (issue 16).

    :attr:`marker` is a horizontal :class:`bokeh.models.Span` for the heat map
    (:meth:`add_marker` is a HoloViews hook that puts it on the rendered figure).
    """

    def __init__(self):
        from bokeh.models import BoxAnnotation, ColumnDataSource, HoverTool, Span, Whisker
        from bokeh.plotting import figure

        size = dict(sizing_mode="stretch_width", min_width=300, height=290,
                    toolbar_location="right", tools="pan,wheel_zoom,box_zoom,reset,save")

        def fig(title, xlabel, ylabel):
            f = figure(title=title, x_axis_label=xlabel, y_axis_label=ylabel, **size)
            f.title.text_font_size = "11pt"
            return f

        def window():
            return BoxAnnotation(left=0.0, right=0.0, fill_color="#ffd54f", fill_alpha=0.25,
                                 line_alpha=0.0)

        empty = {"x": np.array([]), "y": np.array([])}
        self.signal_points = ColumnDataSource(dict(empty))
        self.signal_fit = ColumnDataSource(dict(empty))
        self.signal = fig("", "p (s/m)", "S/S0 (1)")
        self.signal_window = window()
        self.signal.add_layout(self.signal_window)
        r = self.signal.scatter("x", "y", source=self.signal_points, size=4, color="#222222")
        self.signal.line("x", "y", source=self.signal_fit, color="#d62728", line_width=2)
        self.signal.add_tools(HoverTool(renderers=[r], tooltips=[("p (s/m)", "@x{0.0}"),
                                                                 ("S/S0", "@y{0.0000}")]))

        self.phase_points = ColumnDataSource(dict(empty))
        self.phase_line = ColumnDataSource(dict(empty))
        self.phase = fig("", "p (s/m)", "phase of S/S0 (rad)")
        self.phase_window = window()
        self.phase.add_layout(self.phase_window)
        r = self.phase.scatter("x", "y", source=self.phase_points, size=4, color="#222222")
        self.phase.line("x", "y", source=self.phase_line, color="#1f77b4", line_width=2)
        self.phase.add_tools(HoverTool(renderers=[r], tooltips=[("p (s/m)", "@x{0.0}"),
                                                                ("phase (rad)", "@y{0.000}")]))

        self.scan_points = ColumnDataSource({**empty, "lower": np.array([]),
                                             "upper": np.array([])})
        self.scan_dem = ColumnDataSource(dict(empty))
        self.scan_dem_trans = ColumnDataSource(dict(empty))
        self.scan = fig("Apparent variance κ₂ against fit window (Figs. 7, 9)",
                        "fit window p_max (s/m)", "apparent variance κ₂ (mm²/s²)")
        r = self.scan.scatter("x", "y", source=self.scan_points, size=6, color="#1f77b4",
                              legend_label="fit")
        self.scan.add_layout(Whisker(source=self.scan_points, base="x", lower="lower",
                                     upper="upper", line_color="#1f77b4"))
        self.scan_chosen = Span(location=0.0, dimension="height", line_color="#d62728",
                                line_dash="dashed")
        self.scan.add_layout(self.scan_chosen)
        self.scan.line("x", "y", source=self.scan_dem, color=ROLE_COLORS["DEM average"],
                       line_width=1.5, line_dash="dashed", legend_label="DEM apparent κ₂")
        self.scan.line("x", "y", source=self.scan_dem_trans,
                       color=ROLE_COLORS[DEM_TRANSLATIONAL], line_width=1.5,
                       line_dash="dotted", legend_label="DEM translational ⟨u²⟩")
        self.scan.legend.location = "top_left"
        self.scan.add_tools(HoverTool(renderers=[r], tooltips=[
            ("p_max (s/m)", "@x{0.0}"), ("κ₂ (mm²/s²)", "@y{0.0000}")]))
        self.marker = Span(location=0.0, dimension="width", line_color="white",
                           line_dash="dashed", line_width=1.5, visible=False)

    def add_marker(self, plot, element) -> None:
        """HoloViews hook of the heat map: the voxel marker on its figure (once)."""
        fig = plot.state
        if self.marker not in fig.center:
            fig.add_layout(self.marker)

    def update(self, v: dict | None, use_real: bool = True, scan: dict | None = None) -> None:
        """Show voxel data ``v`` (:func:`app.plotdata.voxel_data`) and its window scan
        (:func:`app.plotdata.scan_data`); ``None``: nothing to show."""
        shown = v is not None
        v = v or _empty_voxel()
        win = float(v["p_max"]) if np.isfinite(v["p_max"]) else 0.0
        pos = v["position_mm"]
        self.marker.update(location=float(pos) if np.isfinite(pos) else 0.0,
                           visible=bool(shown and np.isfinite(pos)))
        y = v["real"] if use_real else v["magnitude"]
        self.signal_points.data = _xy(v["p"], y)
        self.signal_fit.data = _xy(v["fit_p"], v["fit_y"])
        self.signal_window.update(left=-win, right=win)
        self.signal.title.text = f"Voxel {v['voxel']}: data and fit, window shaded (Fig. 10b)"
        self.signal.yaxis.axis_label = ("Re(S/S0·e^(−ivp)) (1)" if use_real
                                        else "|S/S0| (1)")
        self.phase_points.data = _xy(v["p"], v["phase"])
        self.phase_line.data = _xy(v["p"], v["phase_line"])
        self.phase_window.update(left=-win, right=win)
        self.phase.title.text = (f"Phase; slope v = {v['velocity_mm_per_s']:.4g} mm/s "
                                 "(Fig. 10c)")
        if scan is None:
            scan = {"p_max_grid": np.array([]), "variance_mm2_per_s2": np.array([]),
                    "variance_err_mm2_per_s2": np.array([]), "p_max": math.nan,
                    "reference_mm2_per_s2": math.nan,
                    "reference_kappa2_mm2_per_s2": math.nan}
        grid, var, err = plottable(scan["p_max_grid"], scan["variance_mm2_per_s2"],
                                   error_bars(scan["variance_err_mm2_per_s2"]))
        self.scan_points.data = {"x": grid, "y": var, "lower": var - err, "upper": var + err}
        chosen = scan["p_max"]
        self.scan_chosen.update(location=float(chosen) if np.isfinite(chosen) else 0.0,
                                visible=bool(np.isfinite(chosen)))
        lo, hi = (float(grid.min()), float(grid.max())) if len(grid) else (0.0, 1.0)
        k2 = scan.get("reference_kappa2_mm2_per_s2", math.nan)
        trans = scan["reference_mm2_per_s2"]
        self.scan_dem.data = _xy([lo, hi], [k2, k2])
        self.scan_dem_trans.data = _xy([lo, hi], [trans, trans])

    @property
    def figures(self) -> tuple:
        """(signal, phase, scan) figures, in page order."""
        return self.signal, self.phase, self.scan


def _value_texts(y, e, has_err: bool) -> list[str]:
    """Hover texts ``value ± error`` (or the value alone) of a profile layer."""
    return [_pm(a, b) if has_err else f"{a:.4g}" for a, b in zip(y, e, strict=True)]


def _xy(x, y) -> dict:
    x, y = plottable(x, y)
    return {"x": x, "y": y}


def signature(obj) -> str:
    digest = hashlib.blake2b(digest_size=16)

    def feed(o):
        if isinstance(o, np.ndarray):
            digest.update(str((o.dtype, o.shape)).encode())
            digest.update(np.ascontiguousarray(o).tobytes() if o.dtype != object
                          else repr(o.tolist()).encode())
        elif isinstance(o, dict):
            for k in sorted(o):
                digest.update(repr(k).encode())
                feed(o[k])
        elif isinstance(o, (list, tuple)):
            digest.update(b"[")
            for item in o:
                feed(item)
            digest.update(b"]")
        else:
            digest.update(repr(o).encode())

    feed(obj)
    return digest.hexdigest()


#: Legend of a live profile panel: below the plot frame, never over the data (the
#: near-wall points sit in every corner of these panels), two entries a row.
_LEGEND_STYLE = dict(click_policy="mute", label_text_font_size="7.5pt", spacing=0, padding=2,
                     glyph_height=12, glyph_width=16, label_height=12, ncols=2, margin=2,
                     orientation="horizontal", border_line_alpha=0.0)
#: Height of a live profile panel, px: the 290 px of the other plots plus its legend rows.
_PROFILE_HEIGHT = 290
_LEGEND_ROW_PX = 15


class ProfilePanels:
    """The profile panels of the live page as Bokeh figures updated in place.

    The same layers, colours, labels, flags and ranges as :func:`profile_element`
    (which the exports keep using), but a new fit only replaces the data of the
    ``ColumnDataSource`` objects of the data sets whose values changed, the panel's y
    range and title: no HoloViews element is rebuilt or re-ranged on the server, and
    the browser receives only what changed. A HoloViews update of the five overlays
    (about twenty layers each on the first page) took 0.5-3 s of the server per
    window or model change.

    The figures are made anew only when their structure changes: the drawn data sets
    (with their roles) or the log-y switch (a Bokeh axis cannot change its scale in
    place). :meth:`update` says which happened.

    Column names follow the exports' and HoloViews' (the browser tests read them):
    the main glyph's source has ``position_mm`` and the panel's column, the error
    bars' ``position_mm``, the column (low end), ``position_end_mm`` and ``value_end``.
    """

    def __init__(self):
        self.figures: list = [None] * len(PROFILE_PANELS)
        self._key = None
        #: per panel: data set name -> (signature, [sources])
        self._layers: list[dict] = [{} for _ in PROFILE_PANELS]
        self._ranges: list = [None] * len(PROFILE_PANELS)

    @property
    def key(self):
        """The structure the figures were made for: (inventory, log_y)."""
        return self._key

    def update(self, data: list[dict], roles: dict[str, str], log_y: bool) -> bool:
        """Show ``data`` (one :func:`profile_data` dict per panel); returns True if the
        figures were made anew (the caller then gives them to the page)."""
        key = (tuple(roles.items()), bool(log_y))
        rebuilt = key != self._key
        if rebuilt:
            self._key = key
            colors = dataset_colors(list(roles), roles)
            for k, panel in enumerate(data):
                self.figures[k] = self._figure(k, panel, roles, colors, log_y)
        for k, panel in enumerate(data):
            self._fill(k, panel, roles)
        return rebuilt

    # ------------------------------------------------------------------ building
    def _figure(self, k: int, panel: dict, roles: dict, colors: dict, log_y: bool):
        from bokeh.models import HoverTool, Legend, LegendItem, Range1d
        from bokeh.plotting import figure

        col, err, title = PROFILE_PANELS[k]
        ydim = DIMS[col]
        n_items = len(panel["layers"])
        rows = max(1, math.ceil(n_items / 2))
        self._ranges[k] = Range1d(0.0, 1.0)
        fig = figure(title=panel.get("title", title), sizing_mode="stretch_width", min_width=300,
                     height=_PROFILE_HEIGHT + rows * _LEGEND_ROW_PX, toolbar_location="right",
                     tools="pan,wheel_zoom,box_zoom,reset,save",
                     y_axis_type="log" if panel.get("log_y") else "linear",
                     y_range=self._ranges[k],
                     x_axis_label=f"{DIMS['position_mm'].label} (mm)",
                     y_axis_label=f"{ydim.label} ({ydim.unit})")
        fig.title.text_font_size = "11pt"
        items, layers = [], {}
        for d in panel["layers"]:
            name = d["name"]
            role = roles.get(name, "")
            color = colors.get(name, "#7f7f7f")
            label = layer_label(name, role, d.get("definition", ""))
            renderers, sources = self._layer(fig, d, col, role, color, ydim, err is not None)
            items.append(LegendItem(label=label, renderers=renderers))
            layers[name] = (signature(d), sources)
            hover = [("data set", "@dataset"), (ydim.pprint_label, "@value_text"),
                     ("flag", "@flag"), ("position (mm)", "@position_mm{0.000}")]
            if role not in LINE_ROLES and col != "p_max_s_per_m":
                hover.append(("fit window p_max (s/m)", "@window_s_per_m{0.0}"))
            if col.startswith("omega_"):
                hover.append(("⟨ω²⟩ route", "@route"))
            fig.add_tools(HoverTool(renderers=[renderers[0]], tooltips=hover))
            if len(renderers) > 2:
                fig.add_tools(HoverTool(renderers=[renderers[2]], tooltips=hover[:3]))
        self._layers[k] = layers
        if items:
            fig.add_layout(Legend(items=items, **_LEGEND_STYLE), "below")
        return fig

    @staticmethod
    def _layer(fig, d: dict, col: str, role: str, color: str, ydim, has_err: bool):
        from bokeh.models import ColumnDataSource

        main = ColumnDataSource(ProfilePanels._main_data(d, col, color, has_err))
        bars = ColumnDataSource(ProfilePanels._bar_data(d, col, color))
        if role in LINE_ROLES:
            r_main = fig.line("position_mm", col, source=main, color=color, line_width=2,
                              line_dash=LINE_ROLES[role], muted_alpha=0.05)
        else:
            r_main = fig.scatter("position_mm", col, source=main, size=5,
                                 line_color="marker_line", fill_color="marker_fill",
                                 muted_alpha=0.05)
        r_bars = fig.segment("position_mm", col, "position_end_mm", "value_end", source=bars,
                             color="bar_color", alpha=0.6, muted_alpha=0.05)
        if role not in LINE_ROLES:
            return [r_main, r_bars], [main, bars]
        marks = ColumnDataSource(ProfilePanels._flagged_data(d, has_err))
        r_marks = fig.scatter("position_mm", "flagged_value", source=marks, size=5,
                              fill_color=_HOLLOW, line_color=FLAGGED_COLOR, muted_alpha=0.05)
        return [r_main, r_bars, r_marks], [main, bars, marks]

    # ------------------------------------------------------------------ data
    @staticmethod
    def _main_data(d: dict, col: str, color: str, has_err: bool) -> dict:
        x, y, e, ok = d["x"], d["y"], d["err"], np.asarray(d["ok"], dtype=bool)
        n = len(x)
        return {"position_mm": np.asarray(x, dtype=np.float64),
                col: np.asarray(y, dtype=np.float64),
                "dataset": [d["name"]] * n,
                "value_text": _value_texts(y, e, has_err),
                "flag": [str(f) for f in d["flag"]],
                "route": [d.get("route", "")] * n,
                "window_s_per_m": np.asarray(d.get("p_max", np.full(n, np.nan)),
                                             dtype=np.float64),
                "marker_line": [color if g else FLAGGED_COLOR for g in ok],
                "marker_fill": [color if g else _HOLLOW for g in ok]}

    @staticmethod
    def _bar_data(d: dict, col: str, color: str) -> dict:
        x, y, e = (np.asarray(d[k], dtype=np.float64) for k in ("x", "y", "err"))
        ok = np.asarray(d["ok"], dtype=bool)
        return {"position_mm": x, col: y - e, "position_end_mm": x, "value_end": y + e,
                "bar_color": [color if g else FLAGGED_COLOR for g in ok]}

    @staticmethod
    def _flagged_data(d: dict, has_err: bool) -> dict:
        bad = ~np.asarray(d["ok"], dtype=bool)
        x, y, e = (np.asarray(d[k], dtype=np.float64)[bad] for k in ("x", "y", "err"))
        flag = np.asarray(d["flag"], dtype=object)[bad]
        return {"position_mm": x, "flagged_value": y, "dataset": [d["name"]] * len(x),
                "value_text": _value_texts(y, e, has_err),
                "flag": [str(f) for f in flag]}

    def _fill(self, k: int, panel: dict, roles: dict) -> None:
        """Replace the data of the layers that changed; y range and title in place."""
        col, err, _ = PROFILE_PANELS[k]
        fig, layers = self.figures[k], self._layers[k]
        colors = dataset_colors(list(roles), roles)
        for d in panel["layers"]:
            known = layers.get(d["name"])
            if known is None:
                continue
            sig = signature(d)
            if sig == known[0]:
                continue  # unchanged: nothing is sent
            sources = known[1]
            color = colors.get(d["name"], "#7f7f7f")
            sources[0].data = self._main_data(d, col, color, err is not None)
            sources[1].data = self._bar_data(d, col, color)
            if len(sources) > 2:
                sources[2].data = self._flagged_data(d, err is not None)
            layers[d["name"]] = (sig, sources)
        lo, hi = panel.get("y_range") or ((1.0, 10.0) if panel.get("log_y") else (0.0, 1.0))
        rng = self._ranges[k]
        if (rng.start, rng.end) != (float(lo), float(hi)):
            rng.update(start=float(lo), end=float(hi))
        title = panel.get("title", PROFILE_PANELS[k][2])
        if fig.title.text != title:
            fig.title.text = title
