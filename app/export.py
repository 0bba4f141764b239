"""Static exports of the dashboard's profiles (no Panel): a matplotlib PNG.

Bokeh's own PNG export needs a browser driver (selenium + a webdriver); the
dashboard instead offers (1) the interactive figure as a self-contained HTML
file (``holoviews.save``, inline resources) and (2) this PNG of the profile
panels rendered with matplotlib (Agg), which needs no browser. Every plot's
toolbar also has Bokeh's client-side "save" tool (PNG of that plot).
"""

from __future__ import annotations

import io

import numpy as np

from granmri_core.errors import InputError

from .plotdata import profile_panel

__all__ = ["profiles_png"]

_PANELS = (("velocity_mm_per_s", "velocity_err_mm_per_s", "mean velocity (mm/s)"),
           ("variance_mm2_per_s2", "variance_err_mm2_per_s2", "apparent variance κ₂ (mm²/s²)"),
           ("omega_variance_rad2_per_s2", "omega_variance_err_rad2_per_s2", "⟨ω²⟩ (rad²/s²)"),
           ("kurtosis", "kurtosis_err", "excess kurtosis κ₄/κ₂² (heterogeneity of agitation)"))


_FLAGGED_GREY = "#9e9e9e"


def profiles_png(store, dpi: int = 120) -> bytes:
    """PNG of the velocity, variance (and, if any, <omega^2> and kurtosis) profiles.

    Flagged voxels (:func:`app.plotdata.profile_panel`) are drawn as hollow grey markers.

    Parameters
    ----------
    store : app.store.DataStore
    dpi : int

    Raises
    ------
    InputError
        matplotlib is not installed (it is an optional extra), or nothing to plot.
    """
    try:
        from matplotlib.figure import Figure
    except ImportError as err:
        raise InputError("PNG export", "matplotlib not installed",
                         "`pip install matplotlib` (or use the HTML export)") from err
    table = store.profile_table()
    if table.empty:
        raise InputError("PNG export", "no profiles", "a fitted signal or a loaded profile")
    panels = [p for p in _PANELS if p[0] in ("velocity_mm_per_s", "variance_mm2_per_s2")
              or table[p[0]].notna().any()]
    fig = Figure(figsize=(4.4 * len(panels), 3.8), dpi=dpi, layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(panels)))
    for ax, (col, err, label) in zip(axes, panels, strict=True):
        names = list(dict.fromkeys(table["dataset"]))
        data = profile_panel(table, names, col, err)
        for layer in data["layers"]:
            if not len(layer["x"]):
                continue
            role = table.loc[table["dataset"] == layer["name"], "role"].iloc[0]
            x, y, e, ok = layer["x"], layer["y"], layer["err"], layer["ok"]
            # fitted signals: one marker per voxel (no line through flagged or far-out
            # values); direct averages and imported tables: lines
            style = {"DEM average": "--", "profile": "-"}.get(role, "")
            line = ax.errorbar(x, y, yerr=e, marker="", lw=1, capsize=1.5, ls=style,
                               label=f"{layer['name']} ({role})")
            color = line[0].get_color()
            ax.plot(x[ok], y[ok], "o", ms=2.5, color=color)
            ax.plot(x[~ok], y[~ok], "o", ms=3, mfc="none", mec=_FLAGGED_GREY)
        if data["y_range"] is not None:
            ax.set_ylim(*data["y_range"])
        ax.set_xlabel("distance from inner wall (mm)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[-1].legend(fontsize=7)
    fig.suptitle(f"{store.state.dataset}: {store.describe_settings()}", fontsize=9)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()
