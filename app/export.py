"""Static exports of the dashboard (no Panel): figure PNG/SVG, settings JSON, file names.

One export path for what the screen shows: the profile panels the dashboard shows
(:func:`app.plotdata.visible_panels`), each with its own legend whose entries are the
dashboard's (:func:`app.plotdata.layer_label`), the dashboard's colour per data set
(:func:`app.plotdata.dataset_colors`), its hollow grey flagged voxels, its y range
and log axes. Every export carries the settings that produced it
(:func:`settings_document`): embedded in the PNG/SVG metadata and the HTML, and as a
``.json`` download beside it; file names say the scene and the data set
(:func:`export_stem`). The interactive HTML is built by :mod:`app.elements`.
"""

from __future__ import annotations

import io
import json
from typing import Any

import numpy as np

from granmri_core.errors import InputError

from .data import safe_name
from .plotdata import (
    FLAGGED_COLOR,
    LINE_ROLES,
    PROFILE_PANELS,
    dataset_colors,
    layer_label,
    profile_panel,
    visible_panels,
)
from .state import LOG_COLUMNS

__all__ = ["FIGURE_FORMATS", "export_stem", "settings_document", "settings_json",
           "profiles_figure", "profiles_png", "figure_bytes"]

#: Static figure formats (matplotlib back ends).
FIGURE_FORMATS = ("png", "svg")
_MPL_DASH = {"dashed": "--", "solid": "-", "dotted": ":"}
_AXIS_LABELS = {"velocity_mm_per_s": "mean velocity (mm/s)",
                "variance_mm2_per_s2": "apparent variance κ₂ (mm²/s²)",
                "omega_variance_rad2_per_s2": "⟨ω²⟩ (rad²/s²)",
                "kurtosis": "excess kurtosis κ₄/κ₂²",
                "p_max_s_per_m": "fit window p_max (s/m)"}


def export_stem(store, what: str = "profile") -> str:
    """File-name stem of an export: ``<scene>_<data set>_<what>`` (safe characters only)."""
    ds, _ = store.current()
    scene = getattr(ds, "scene", "") if ds is not None else ""
    name = store.state.dataset or "granmri"
    parts = [scene] if scene and scene not in name else []
    return safe_name("_".join([*parts, name, what]))


def settings_document(store) -> dict[str, Any]:
    """What produced the current view: data sets, each one's settings, the shown fit.

    Returns
    -------
    dict
        ``granmri_version``, ``scene``, ``dataset`` (shown), ``voxel``, ``log_y``,
        ``panels`` (titles of the profile panels shown), ``datasets``: per data set
        its ``kind``, ``role``, ``scene``, ``file`` (the served-file key or upload
        name, never a server path) and, for signals, ``fit`` (its
        :class:`~app.state.FitSettings` values and the core's keyword arguments) and
        ``profile_settings`` (the core's record of the fit, as in the CSV's JSON).
    """
    from granmri_core import __version__

    st = store.state
    ds, _ = store.current()
    out: dict[str, Any] = {"granmri_version": __version__,
                           "scene": getattr(ds, "scene", "") if ds is not None else "",
                           "dataset": st.dataset, "voxel": int(st.voxel),
                           "log_y": bool(st.log_y),
                           "panels": [PROFILE_PANELS[k][2] for k in visible_panels(
                               store.fit_of())],
                           "datasets": {}}
    for name, item in store.datasets.items():
        entry: dict[str, Any] = {"kind": item.kind, "role": item.role,
                                 "scene": getattr(item, "scene", ""),
                                 "file": getattr(item, "key", "") or ""}
        if item.kind == "signal" and name in st.fits:
            fit = st.fits[name]
            entry["fit"] = {**fit.values(), "core": fit.core_kwargs()}
            prof = store.results.get(name)
            if prof is not None:
                entry["profile_settings"] = prof.settings
            if name in store.fit_errors:
                entry["fit_error"] = store.fit_errors[name]
        out["datasets"][name] = entry
    return out


def settings_json(store) -> bytes:
    """:func:`settings_document` as UTF-8 JSON (sorted keys, NaN written as null)."""
    return json.dumps(_jsonable(settings_document(store)), indent=2, sort_keys=True,
                      ensure_ascii=False).encode("utf-8")


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return str(obj)


def profiles_figure(store):
    """The dashboard's profile panels as a matplotlib Figure (one legend per panel).

    Raises
    ------
    InputError
        matplotlib is not installed, or nothing to plot.
    """
    try:
        from matplotlib.figure import Figure
    except ImportError as err:
        raise InputError("figure export", "matplotlib not installed",
                         "`pip install matplotlib` (or use the HTML export)") from err
    table = store.profile_table()
    if table.empty:
        raise InputError("figure export", "no profiles", "a fitted signal or a loaded profile")
    roles = dict(zip(table["dataset"], table["role"], strict=True))
    names = list(roles)
    colors = dataset_colors(names, roles)
    shown = visible_panels(store.fit_of())
    n_col = min(len(shown), 3)
    n_row = -(-len(shown) // n_col)
    fig = Figure(figsize=(5.2 * n_col, 4.0 * n_row), dpi=120, layout="constrained")
    axes = np.atleast_1d(fig.subplots(n_row, n_col, squeeze=False)).ravel()
    for ax in axes[len(shown):]:
        ax.set_visible(False)
    for ax, k in zip(axes, shown, strict=False):
        col, err, title = PROFILE_PANELS[k]
        log_y = bool(store.state.log_y and col in LOG_COLUMNS)
        data = profile_panel(table, names, col, err, log_y)
        for layer in data["layers"]:
            _draw_layer(ax, layer, roles.get(layer["name"], ""), colors[layer["name"]])
        if log_y:
            ax.set_yscale("log")
        if data["y_range"] is not None:
            ax.set_ylim(*data["y_range"])
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("distance from inner wall (mm)")
        ax.set_ylabel(_AXIS_LABELS.get(col, col))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6.5, loc="best", framealpha=0.8)
    fig.suptitle(f"{export_stem(store, '').rstrip('_')}: {store.describe_settings()}",
                 fontsize=9)
    return fig


def _draw_layer(ax, layer: dict, role: str, color: str) -> None:
    """One data set as the dashboard draws it: markers (signals) or a line (tables),
    error bars, flagged voxels hollow and grey; one legend entry even when empty."""
    x, y, e, ok = layer["x"], layer["y"], layer["err"], layer["ok"]
    label = layer_label(layer["name"], role, layer.get("definition", ""))
    if role in LINE_ROLES:
        ax.plot(x, y, _MPL_DASH[LINE_ROLES[role]], color=color, lw=1.6, label=label)
        ax.errorbar(x[ok], y[ok], yerr=e[ok], fmt="none", ecolor=color, alpha=0.6, lw=0.8)
    else:
        ax.plot(x[ok], y[ok], "o", ms=3.2, color=color, label=label)
        ax.errorbar(x[ok], y[ok], yerr=e[ok], fmt="none", ecolor=color, alpha=0.6, lw=0.8)
    bad = ~ok
    if bad.any():
        ax.errorbar(x[bad], y[bad], yerr=e[bad], fmt="none", ecolor=FLAGGED_COLOR, alpha=0.6,
                    lw=0.8)
        ax.plot(x[bad], y[bad], "o", ms=3.4, mfc="white", mec=FLAGGED_COLOR)


def figure_bytes(store, fmt: str = "png") -> bytes:
    """The figure as PNG or SVG, its settings JSON embedded (PNG text chunk / SVG metadata)."""
    if fmt not in FIGURE_FORMATS:
        raise InputError("figure format", fmt, "one of " + ", ".join(FIGURE_FORMATS))
    fig = profiles_figure(store)
    text = settings_json(store).decode("utf-8")
    buf = io.BytesIO()  # PNG: a tEXt chunk; SVG: <dc:description>
    fig.savefig(buf, format=fmt, metadata={"Description": text})
    return buf.getvalue()


def profiles_png(store, dpi: int = 120) -> bytes:
    """PNG of the profile panels (:func:`figure_bytes`)."""
    return figure_bytes(store, "png")
