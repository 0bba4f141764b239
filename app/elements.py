"""HoloViews elements of the granmri dashboard, built from :class:`app.store.DataStore` data.

Plain functions of the store's plot data (no widgets, no streams): the live
panels of :mod:`app.views` and the static HTML export use the same builders.
Units on every axis: mm, mm/s, mm^2/s^2, rad^2/s^2, s/m, rad. Non-finite
values are dropped before plotting (HoloViews warns on all-NaN ranges).
"""

from __future__ import annotations

import hashlib
import itertools
import math

import holoviews as hv
import numpy as np

from .store import DataStore

__all__ = [
    "DIMS",
    "ROLE_COLORS",
    "PROFILE_PANELS",
    "heatmap_element",
    "voxel_marker",
    "voxel_signal_element",
    "voxel_phase_element",
    "voxel_summary",
    "scan_element",
    "profile_data",
    "profile_element",
    "static_figure",
    "signature",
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
    "variance_mm2_per_s2": hv.Dimension("variance_mm2_per_s2", label="velocity variance ⟨u²⟩",
                                        unit="mm²/s²"),
    "variance_err_mm2_per_s2": hv.Dimension("variance_err_mm2_per_s2", label="error",
                                            unit="mm²/s²"),
    "omega_variance_rad2_per_s2": hv.Dimension("omega_variance_rad2_per_s2", label="⟨ω²⟩",
                                               unit="rad²/s²"),
    "omega_variance_err_rad2_per_s2": hv.Dimension("omega_variance_err_rad2_per_s2",
                                                   label="error", unit="rad²/s²"),
    "dataset": hv.Dimension("dataset", label="data set"),
}
ROLE_COLORS = {"experiment": "#222222", "case 1 (translation)": "#1f77b4",
               "case 2 (rotation)": "#ff7f0e", "case 3 (both)": "#2ca02c",
               "simulation": "#7f7f7f", "DEM average": "#d62728", "profile": "#9467bd"}
_EXTRA_COLORS = ("#8c564b", "#e377c2", "#17becf", "#bcbd22", "#1f77b4", "#ff7f0e")
_PLOT = dict(width=420, height=300, tools=["hover"], show_grid=True, toolbar="right",
             fontscale=0.9)
PROFILE_PANELS = (("velocity_mm_per_s", "velocity_err_mm_per_s", "Mean velocity profile"),
                   ("variance_mm2_per_s2", "variance_err_mm2_per_s2",
                    "Velocity variance (Figs. 10d, 11, 12)"),
                   ("omega_variance_rad2_per_s2", "omega_variance_err_rad2_per_s2",
                    "Angular velocity variance ⟨ω²⟩ (needs a reference)"))


# --------------------------------------------------------------------------- elements
def heatmap_element(data: dict | None) -> hv.QuadMesh:
    """|S/S0| across the gap and p (the paper's Fig. 10a, every p at once)."""
    if data is None:
        data = {"p": np.array([0.0, 1.0]), "position_mm": np.array([0.0, 1.0]),
                "magnitude": np.zeros((2, 2))}
    mag = np.nan_to_num(data["magnitude"], nan=0.0, posinf=0.0, neginf=0.0)
    mesh = hv.QuadMesh((data["p"], data["position_mm"], mag),
                       kdims=[DIMS["p"], DIMS["position_mm"]], vdims=[DIMS["magnitude"]])
    # tapping selects a quad: keep every quad opaque (a selection would dim the map)
    return mesh.opts(cmap="viridis", colorbar=True, clim=(0.0, 1.0), framewise=True,
                     nonselection_fill_alpha=1.0, selection_fill_alpha=1.0, line_alpha=0.0,
                     nonselection_line_alpha=0.0, selection_line_alpha=0.0,
                     title="|S/S0| across the gap (click a voxel)",
                     **dict(_PLOT, tools=["hover", "tap"]))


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
    points = hv.Scatter(_finite(v["p"], y), DIMS["p"], DIMS["signal"]).opts(
        color="#222222", size=4)
    fit = hv.Curve(_finite(v["fit_p"], v["fit_y"]), DIMS["p"], DIMS["signal"]).opts(
        color="#d62728", line_width=2)
    title = f"Voxel {v['voxel']}: data and fit, window shaded (Fig. 10b)"
    return _framewise(span * points * fit).opts(title=title, xlabel="p (s/m)", ylabel=ylabel,
                                                **_PLOT)


def voxel_phase_element(v: dict | None) -> hv.Overlay:
    """Selected voxel: unwrapped phase (dots) and the velocity line v·p (Fig. 10c)."""
    v = v or _empty_voxel()
    win = v["p_max"] if np.isfinite(v["p_max"]) else 0.0
    span = hv.VSpan(-win, win).opts(color="#ffd54f", alpha=0.25)
    points = hv.Scatter(_finite(v["p"], v["phase"]), DIMS["p"], DIMS["phase"]).opts(
        color="#222222", size=4)
    line = hv.Curve(_finite(v["p"], v["phase_line"]), DIMS["p"], DIMS["phase"]).opts(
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
    return (f"**Voxel {v['voxel']}** at {v['position_mm']:.3g} mm: "
            f"v = {v['velocity_mm_per_s']:.4g} mm/s, "
            f"⟨u²⟩ = {v['variance_mm2_per_s2']:.4g} mm²/s², "
            f"window |p| ≤ {v['p_max']:.4g} s/m, flag `{v['flag']}`")


def scan_element(s: dict | None) -> hv.Overlay:
    """Fitted variance against the window p_max, chosen window marked (Figs. 7, 9)."""
    if s is None:
        s = {"p_max_grid": np.array([]), "variance_mm2_per_s2": np.array([]),
             "variance_err_mm2_per_s2": np.array([]), "p_max": 0.0,
             "reference_mm2_per_s2": math.nan}
    grid, var, err = _finite(s["p_max_grid"], s["variance_mm2_per_s2"],
                             _error_bars(s["variance_err_mm2_per_s2"]))
    vdim = DIMS["variance_mm2_per_s2"]
    points = hv.Scatter((grid, var), DIMS["p_max"], vdim, label="fit").opts(
        color="#1f77b4", size=6, tools=["hover"])
    bars = hv.ErrorBars((grid, var, err), DIMS["p_max"],
                        [vdim, DIMS["variance_err_mm2_per_s2"]]).opts(color="#1f77b4")
    chosen = hv.VLine(s["p_max"] if np.isfinite(s["p_max"]) else 0.0).opts(
        color="#d62728", line_dash="dashed")
    ref = s["reference_mm2_per_s2"]
    lo, hi = (grid.min(), grid.max()) if len(grid) else (0.0, 1.0)
    dem = hv.Curve(_finite([lo, hi], [ref, ref]), DIMS["p_max"], vdim,
                   label="DEM average").opts(color="#d62728", line_width=1.5)
    return _framewise(points * bars * chosen * dem).opts(
        title="Variance against fit window (Figs. 7, 9)", legend_position="top_left",
        xlabel="fit window p_max (s/m)", ylabel="velocity variance ⟨u²⟩ (mm²/s²)", **_PLOT)


def profile_data(table, names: list[str], column: str, err: str) -> list[tuple]:
    """Per data set ``(name, x, y, yerr)`` of one profile panel, finite rows only."""
    out = []
    for name in names:
        part = table[table["dataset"] == name]
        out.append((name, *_finite(part["position_mm"], part[column],
                                   _error_bars(part[err]))))
    return out


def profile_element(data: list[tuple], roles: dict[str, str], panel: int,
                    cache: dict | None = None) -> hv.Overlay:
    """One profile panel (velocity, variance or <omega^2>): every data set overlaid.

    Fitted signals are markers with error bars (one point per voxel), direct
    averages and imported profiles lines with error bars (the paper's Figs. 10d,
    11, 12). The layers follow ``data``, so a DynamicMap keeps its structure as
    long as the list of data sets does. Legend entries mute (hide) their layers;
    the muted state survives updates. ``cache`` (signature -> layers) returns the
    very same elements for unchanged data, which Bokeh then does not resend.
    """
    col, err, title = PROFILE_PANELS[panel]
    colors = _colors([d[0] for d in data], roles)
    layers = []
    for name, x, y, e in data:
        key = (panel, name, roles.get(name, ""), colors[name], signature((x, y, e)))
        if cache is not None and key in cache:
            layers += cache[key]
            continue
        role = roles.get(name, "")
        label = name if not role or role in name else f"{name} — {role}"
        color = colors[name]
        tag = np.full(len(x), name, dtype=object)  # the data set, for hover and tests
        vdims = [DIMS[col], DIMS["dataset"]]
        if role in ("DEM average", "profile"):
            main = hv.Curve((x, y, tag), DIMS["position_mm"], vdims, label=label).opts(
                line_width=2, line_dash="dashed" if role == "DEM average" else "solid",
                tools=["hover"], framewise=True, color=color, muted_alpha=0.05)
        else:
            main = hv.Scatter((x, y, tag), DIMS["position_mm"], vdims, label=label).opts(
                size=4, tools=["hover"], framewise=True, color=color, muted_alpha=0.05)
        # error bars as Segments, a glyph: the legend mutes it with its markers
        # (ErrorBars draws a Bokeh Whisker annotation, which legends cannot handle)
        bars = hv.Segments((x, y - e, x, y + e), [DIMS["position_mm"], DIMS[col],
                                                  "position_end_mm", "value_end"],
                           label=label).opts(alpha=0.6, framewise=True, color=color,
                                             muted_alpha=0.05)
        if cache is not None:
            cache[key] = [main, bars]
        layers += [main, bars]
    if not layers:
        layers = [hv.Curve(([], []), DIMS["position_mm"], DIMS[col]).opts(framewise=True)]
    return hv.Overlay(layers).opts(
        title=title, legend_position="right", legend_opts={"click_policy": "mute"},
        **dict(_PLOT, width=600 if data else 420))


def static_figure(store: DataStore) -> hv.Layout:
    """All panels for the data set shown, as plain elements (HTML export)."""
    table = store.profile_table()
    names = list(dict.fromkeys(table["dataset"]))
    roles = {n: store.datasets[n].role for n in names}
    v = store.voxel_data()
    heat = heatmap_element(store.heatmap()) * voxel_marker(v["position_mm"] if v else math.nan)
    profiles = [profile_element(profile_data(table, names, col, err), roles, k)
                for k, (col, err, _) in enumerate(PROFILE_PANELS)]
    panels = [heat, voxel_signal_element(v, store.fit_of().fit_on == "real"),
              voxel_phase_element(v), scan_element(store.scan_data()), *profiles]
    title = f"granmri — {store.state.dataset}: {store.describe_settings()}"
    return hv.Layout(panels).cols(3).opts(title=title)


def _framewise(overlay):
    """Re-range every data layer on each update (annotations do not set ranges)."""
    for layer in overlay:
        if not isinstance(layer, (hv.VSpan, hv.HLine, hv.VLine)):
            layer.opts(framewise=True)
    return overlay


#: Plotted values beyond this are dropped like NaN: a diverged fit (say 1e300) would
#: overflow the axis-range arithmetic.
_PLOT_LIMIT = 1e100


def _error_bars(err) -> np.ndarray:
    """Error-bar half-lengths: unknown (NaN) or unplottable ones drawn as zero."""
    err = np.asarray(err, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.where(np.abs(err) < _PLOT_LIMIT, err, 0.0)


def _finite(x, y, *more):
    """Rows where ``x`` and ``y`` are finite and plottable (HoloViews warns on NaN ranges)."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        keep = (np.abs(x) < _PLOT_LIMIT) & (np.abs(y) < _PLOT_LIMIT)
    return (x[keep], y[keep], *(np.asarray(m)[keep] for m in more))


def _colors(names, roles) -> dict[str, str]:
    used, extra, out = set(), itertools.cycle(_EXTRA_COLORS), {}
    for name in names:
        color = ROLE_COLORS.get(roles.get(name), "#7f7f7f")
        if color in used:
            color = next(extra)
        used.add(color)
        out[name] = color
    return out


def _empty_voxel() -> dict:
    nan = np.array([np.nan])
    return {"voxel": 0, "position_mm": math.nan, "p": nan, "magnitude": nan, "real": nan,
            "phase": nan, "phase_line": nan, "fit_p": nan, "fit_y": nan, "p_max": math.nan,
            "velocity_mm_per_s": math.nan, "variance_mm2_per_s2": math.nan, "flag": ""}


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
