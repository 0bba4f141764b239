"""What the dashboard's panels plot, in display units (headless: no Panel, no I/O).

Pure functions of a data set, its fitted profile and the selected voxel; the
store (:class:`app.store.DataStore`) picks those for the data set shown, the
elements (:mod:`app.elements`) and the PNG export (:mod:`app.export`) draw
them. Units: mm, mm/s, mm^2/s^2, rad^2/s^2, s/m, rad.
"""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import pandas as pd

from .data import CASE_ROLES, DEM_TRANSLATIONAL, PROFILE_COLUMNS, DataSet

__all__ = [
    "DECOMPOSITION_FLAGS",
    "ROLE_COLORS",
    "LINE_ROLES",
    "FLAGGED_COLOR",
    "dataset_colors",
    "error_bars",
    "plottable",
    "trusted",
    "panel_flags",
    "PANEL_FLAGS",
    "TABLE_EXTRA_COLUMNS",
    "heatmap_data",
    "voxel_data",
    "scan_data",
    "profile_table",
    "dem_kappa2",
    "dem_translational",
    "profile_panel",
    "PROFILE_PANELS",
    "OMEGA_PANEL",
    "KURTOSIS_PANEL",
    "WINDOW_PANEL",
    "visible_panels",
    "layer_label",
    "route_label",
    "omega_title",
    "window_text",
]

_FINE_POINTS = 241
#: Flags that concern only the rotational decomposition (<omega^2>): the apparent variance
#: and the velocity of such a voxel stay valid (profile.FLAGS).
DECOMPOSITION_FLAGS = frozenset({"unseparated", "no_translational", "decomposition_failed",
                                 "shape_mismatch"})
#: Flags of the attenuation fit (window, model, truncation, variance ~ 0): not the velocity's.
_ATTENUATION_FLAGS = frozenset({"zero_variance", "non_parabolic", "truncation", "no_plateau",
                                "beyond_plateau"})
#: Per panel (value column prefix), the flags that do not concern it; any other flag (an
#: unknown one included) marks the voxel. ``nonlinear_phase`` scales the velocity's error
#: only (the cumulant model removes the cubic phase before fitting the attenuation).
_IGNORED_FLAGS = (("velocity", _ATTENUATION_FLAGS | DECOMPOSITION_FLAGS),
                  ("omega_", frozenset({"nonlinear_phase"})),
                  ("", DECOMPOSITION_FLAGS | {"nonlinear_phase"}))
#: Numeric columns :func:`profile_table` adds to :data:`app.data.PROFILE_COLUMNS` (NaN where a
#: data set has none), besides the text columns ``flag`` and ``route``.
TABLE_EXTRA_COLUMNS = ("kurtosis", "kurtosis_err", "p_max_s_per_m")
#: Short names of the core's decomposition routes (``Profile.settings["decomposition"]``
#: starts with the key).
_ROUTES = (("second cumulants", "κ₂ difference with rolling cross term"),
           ("ratio S_total/S_trans", "ratio S_total/S_trans"),
           ("linear", "linear difference V_total − ⟨u²⟩"),
           ("exact rotation model", "rotation model, ⟨u²⟩ held at the reference"),
           ("joint fit", "joint fit"),
           ("rotation-only signal", "rotation-only signal"))
_CASE2_ROUTE = "rotation-only signal (Eq. 14: κ₂ / (0.4 R²))"
#: Values with errors beyond this many times their data set's median error do not set a
#: panel's range (they are drawn).
_WILD_ERROR = 10.0
#: Panels whose range also ignores far-out values (see :func:`profile_panel`).
_ROBUST_COLUMNS = ("kurtosis",)
#: Padding of an autoscaled range, fraction of its span.
_PAD = 0.06


#: (value column, error column or None, title) of each profile panel, in layout order.
PROFILE_PANELS = (("velocity_mm_per_s", "velocity_err_mm_per_s", "Mean velocity profile"),
                  ("variance_mm2_per_s2", "variance_err_mm2_per_s2",
                   "Apparent variance κ₂ (Figs. 10d, 11, 12)"),
                  ("omega_variance_rad2_per_s2", "omega_variance_err_rad2_per_s2",
                   "Angular velocity variance ⟨ω²⟩ (needs a reference)"),
                  ("kurtosis", "kurtosis_err",
                   "excess kurtosis κ₄/κ₂² (heterogeneity of agitation)"),
                  ("p_max_s_per_m", None, "Fit window p_max chosen per voxel (automatic)"))
#: Indices in :data:`PROFILE_PANELS` of the panels shown only for some settings.
OMEGA_PANEL, KURTOSIS_PANEL, WINDOW_PANEL = 2, 3, 4


def visible_panels(fit) -> list[int]:
    """Indices in :data:`PROFILE_PANELS` shown for the shown data set's ``fit`` settings:
    the kurtosis for the cumulant model, the window profile in automatic mode."""
    return [k for k in range(len(PROFILE_PANELS))
            if (k != KURTOSIS_PANEL or fit.model == "cumulant")
            and (k != WINDOW_PANEL or fit.auto_window)]


def layer_label(name: str, role: str, definition: str = "") -> str:
    """Legend entry of a data set: ``name — role`` (or ``name — definition`` where the
    panel says what the values are, e.g. the DEM's apparent kappa_2)."""
    what = definition or role
    return name if not what or what in name else f"{name} — {what}"


#: Colour of each legend role, shared by every panel and export.
ROLE_COLORS = {"experiment": "#222222", "case 1 (translation)": "#1f77b4",
               "case 2 (rotation)": "#ff7f0e", "case 3 (both)": "#2ca02c",
               "simulation": "#7f7f7f", "DEM average": "#d62728", "profile": "#9467bd",
               DEM_TRANSLATIONAL: "#e377c2"}
#: Roles drawn as lines (tables), and their dash.
LINE_ROLES = {"DEM average": "dashed", "profile": "solid", DEM_TRANSLATIONAL: "dotted"}
#: Flagged voxels: hollow markers, grey outline and error bar.
FLAGGED_COLOR = "#9e9e9e"
#: Colours of further data sets of a role already coloured, in turn.
EXTRA_COLORS = ("#8c564b", "#bcbd22", "#17becf", "#7f7f7f", "#1f77b4", "#ff7f0e")


def dataset_colors(names, roles: Mapping[str, str]) -> dict[str, str]:
    """One colour per data set: its role's (:data:`ROLE_COLORS`), then
    :data:`EXTRA_COLORS` for a second data set of a role, in the order of ``names``."""
    used, extra, out = set(), itertools.cycle(EXTRA_COLORS), {}
    for name in names:
        color = ROLE_COLORS.get(roles.get(name), "#7f7f7f")
        for _ in range(len(EXTRA_COLORS)):  # an extra colour no other data set has
            if color not in used:
                break
            color = next(extra)
        used.add(color)
        out[name] = color
    return out


def heatmap_data(ds: DataSet, prof=None) -> dict[str, np.ndarray]:
    """|S/S0| of a signal data set: ``p`` (s/m, sorted), ``position_mm``, ``magnitude``.

    Parameters
    ----------
    ds : DataSet
        A signal data set.
    prof : Profile, optional
        Its fit (``None``: not fitted, a rough normalisation is used).

    Returns
    -------
    dict
        ``p`` (n_p,), ``position_mm`` (n_voxel,), ``magnitude`` (n_voxel, n_p).
    """
    p, norm = _normalised(ds, prof)
    return {"p": p, "position_mm": ds.signal.position * 1e3, "magnitude": np.abs(norm)}


def voxel_data(ds: DataSet, prof, voxel: int) -> dict[str, Any]:
    """One voxel against p: data, fitted model, window, phase and velocity line.

    Parameters
    ----------
    ds : DataSet
        A signal data set.
    prof : Profile or None
        Its fit; ``None`` gives the data only (``flag`` "no fit", NaN elsewhere).
    voxel : int
        Voxel index (clipped to the last voxel).

    Returns
    -------
    dict
        ``voxel``, ``position_mm``, ``p`` (s/m), ``magnitude``, ``real`` (S/S0 with
        the velocity phase removed), ``phase`` (rad), ``phase_line`` (v p, rad),
        ``fit_p``/``fit_y`` (the fitted model on a fine grid inside the voxel's fit
        window |p| <= p_max only: outside it the model was not fitted), ``p_max`` (s/m),
        ``auto_window`` (the core chose the window per voxel), ``p_max_setting``
        (the fixed window asked for, s/m; NaN in automatic mode: the cumulant model
        fits the sampled |p| inside it, so ``p_max`` may be smaller), ``model``,
        ``velocity_mm_per_s``, ``variance_mm2_per_s2`` and its error (the apparent
        variance, kappa_2 for the cumulant model), ``kurtosis`` and its error and
        ``cumulant_order`` (cumulant model; NaN / 0 otherwise), ``flag``.
    """
    i = min(voxel, ds.signal.n_voxel - 1)
    p, norm = _normalised(ds, prof)
    out = {"voxel": i, "position_mm": float(ds.signal.position[i] * 1e3), "p": p,
           "magnitude": np.abs(norm[i]), "real": np.full_like(p, np.nan),
           "phase": np.unwrap(np.angle(norm[i])), "phase_line": np.full_like(p, np.nan),
           "fit_p": p, "fit_y": np.full_like(p, np.nan), "p_max": math.nan,
           "auto_window": True, "p_max_setting": math.nan, "model": "",
           "velocity_mm_per_s": math.nan,
           "variance_mm2_per_s2": math.nan, "variance_err_mm2_per_s2": math.nan,
           "kurtosis": math.nan, "kurtosis_err": math.nan, "cumulant_order": 0,
           "flag": "no fit"}
    if prof is None:
        return out
    v = float(prof.velocity[i])
    with np.errstate(invalid="ignore"):
        out["real"] = np.real(norm[i] * np.exp(-1j * v * p)) if np.isfinite(v) else out["real"]
    out["phase"] = np.asarray(prof.phase_unwrapped[i], dtype=np.float64)
    out["phase_line"] = v * p
    p_max = float(prof.p_max[i])
    fine = _window_grid(p, p_max)
    out.update(fit_p=fine, fit_y=_model_curve(prof, i, fine, p, out["real"]), p_max=p_max,
               auto_window=prof.settings.get("p_max_fixed") is None,
               p_max_setting=_number(prof.settings.get("p_max_fixed")),
               model=str(prof.settings.get("model", "")), velocity_mm_per_s=v * 1e3,
               variance_mm2_per_s2=float(prof.variance[i]) * 1e6,
               variance_err_mm2_per_s2=float(prof.variance_err[i]) * 1e6,
               kurtosis=_item(prof.kurtosis, i), kurtosis_err=_item(prof.kurtosis_err, i),
               cumulant_order=int(_item(prof.cumulant_order, i, 0)), flag=str(prof.flag[i]))
    return out


def scan_data(ds: DataSet, prof, voxel: int,
              reference: pd.DataFrame | None = None) -> dict[str, Any]:
    """Fitted variance against the window p_max for one voxel (the paper's Figs. 7, 9).

    Parameters
    ----------
    ds : DataSet
        A signal data set.
    prof : Profile
        Its fit.
    voxel : int
        Voxel index (clipped to the last voxel).
    reference : pandas.DataFrame, optional
        The profile table (``position_mm``, ``variance_mm2_per_s2``) chosen as
        this data set's reference, for the DEM line.

    Returns
    -------
    dict
        ``p_max_grid`` (s/m), ``variance_mm2_per_s2`` and its error on that grid,
        the chosen ``p_max``, ``reference_kappa2_mm2_per_s2``: the reference's
        apparent kappa_2 at the voxel (:func:`dem_kappa2`, like with like) and
        ``reference_mm2_per_s2``: its translational part (:func:`dem_translational`;
        NaN without a reference, outside it, or where the file lacks the quantity).
    """
    i = min(voxel, ds.signal.n_voxel - 1)
    return {"p_max_grid": np.asarray(prof.scan_p_max, dtype=np.float64),
            "variance_mm2_per_s2": np.asarray(prof.scan_variance[i]) * 1e6,
            "variance_err_mm2_per_s2": np.asarray(prof.scan_variance_err[i]) * 1e6,
            "p_max": float(prof.p_max[i]),
            "reference_mm2_per_s2": _variance_at(reference, ds.signal.position[i],
                                                 dem_translational),
            "reference_kappa2_mm2_per_s2": _variance_at(reference, ds.signal.position[i],
                                                        dem_kappa2)}


def profile_table(datasets: Mapping[str, DataSet], results: Mapping[str, Any],
                  radius_m: Callable[[str], float], cache: dict | None = None) -> pd.DataFrame:
    """Every profile to overlay, long format, CSV units.

    Parameters
    ----------
    datasets : mapping
        Name -> data set, in load order.
    results : mapping
        Signal data set name -> its fitted Profile (unfitted signals are left out).
    radius_m : callable
        Name -> particle radius of that data set, m.

    Returns
    -------
    pandas.DataFrame
        Columns ``dataset``, ``role``, :data:`app.data.PROFILE_COLUMNS` and
        :data:`TABLE_EXTRA_COLUMNS` (NaN where a data set has no such quantity),
        ``flag`` (the voxel's flags, "ok" for tables without any) and ``route``
        (how its <omega^2> was obtained, :func:`route_label`; "" without one). A
        case-2 (rotation only) signal's apparent variance is all rotational, so its
        <omega^2> column is V / (0.4 R^2) (Eq. 14) with its own radius.
    cache : dict, optional
        Kept between calls by the caller: each data set's rows are made once per data
        set, fit and radius (a change of one data set's settings rebuilds its rows only).
    """
    parts = []
    for name, ds in datasets.items():
        result = results.get(name) if ds.kind == "signal" else None
        if ds.kind == "signal" and result is None or ds.kind not in ("signal", "profile"):
            continue
        radius = radius_m(name) if ds.role == CASE_ROLES["rotation"] else None
        key = (name, ds.version, ds.role, id(result), radius)
        made = None if cache is None else cache.get(key)
        if made is None or made[0] is not result:
            made = (result, _dataset_rows(name, ds, result, radius_m))
            if cache is not None:
                cache[key] = made
        parts.extend(made[1])
    if cache is not None and len(cache) > 4 * max(len(datasets), 1) + 16:
        live = {(n, d.version) for n, d in datasets.items()}
        for key in [k for k in cache if (k[0], k[1]) not in live]:
            del cache[key]
    if not parts:
        return pd.DataFrame({c: pd.Series(dtype=object if c in _TEXT_COLUMNS else np.float64)
                             for c in ("dataset", "role", *PROFILE_COLUMNS,
                                       *TABLE_EXTRA_COLUMNS, "flag", "route", "definition")})
    return pd.concat(parts, ignore_index=True)


def _dataset_rows(name: str, ds: DataSet, result, radius_m) -> list[pd.DataFrame]:
    """One data set's rows of :func:`profile_table` (two tables for a DEM average)."""
    parts = []
    settings = {}
    if ds.kind == "signal":
        frame = result.to_dataframe()
        settings = result.settings
    else:
        frame = ds.frame
    part = pd.DataFrame({c: (pd.to_numeric(frame[c], errors="coerce").to_numpy(
        dtype=np.float64) if c in frame.columns else np.full(len(frame), np.nan))
        for c in (*PROFILE_COLUMNS, *TABLE_EXTRA_COLUMNS)})
    flags = (frame["flag"].fillna("ok").astype(str).to_numpy() if "flag" in frame.columns
             else np.full(len(frame), "ok"))
    omega = part["omega_variance_rad2_per_s2"]
    if ds.role == CASE_ROLES["rotation"] and omega.isna().all():
        scale = 0.4 * radius_m(name) ** 2
        part["omega_variance_rad2_per_s2"] = part["variance_mm2_per_s2"] * 1e-6 / scale
        part["omega_variance_err_rad2_per_s2"] = (part["variance_err_mm2_per_s2"]
                                                  * 1e-6 / scale)
        route = _CASE2_ROUTE
    elif ds.kind == "profile":
        route = "" if omega.isna().all() else (
            "DEM direct average" if ds.role == "DEM average" else "imported profile")
    else:
        route = route_label(settings.get("decomposition"), flags)
    definition = ""
    if ds.kind == "profile" and ds.role == "DEM average":
        # like with like: the signals' variance is the apparent kappa_2 (translation,
        # rotation and their cross term), so is the DEM's; its <u^2> is drawn beside it
        k2, k2_err, definition = dem_kappa2(frame)
        part["variance_mm2_per_s2"], part["variance_err_mm2_per_s2"] = k2, k2_err
    part.insert(0, "role", ds.role)
    part.insert(0, "dataset", name)
    part["flag"] = flags
    part["route"] = route
    part["definition"] = definition
    parts.append(part)
    if ds.kind == "profile" and ds.role == "DEM average":
        trans, trans_err, what = dem_translational(frame)
        extra = pd.DataFrame({c: np.full(len(frame), np.nan)
                              for c in (*PROFILE_COLUMNS, *TABLE_EXTRA_COLUMNS)})
        extra["position_mm"] = part["position_mm"].to_numpy()
        extra["variance_mm2_per_s2"], extra["variance_err_mm2_per_s2"] = trans, trans_err
        extra.insert(0, "role", DEM_TRANSLATIONAL)
        extra.insert(0, "dataset", f"{name} translational")
        extra["flag"], extra["route"], extra["definition"] = flags, "", what
        parts.append(extra)
    return parts


_TEXT_COLUMNS = ("dataset", "role", "flag", "route", "definition")
#: What a DEM average's variance columns are (:func:`dem_kappa2`, :func:`dem_translational`).
DEM_DEFINITIONS = {
    "kappa2": "DEM apparent κ₂ (spin-resolved, MRI-consistent)",
    "sum": "DEM apparent κ₂ ≈ ⟨u²⟩ + (2/5)R²⟨ω²⟩ (file has no spin-resolved κ₂)",
    "kappa2_translational": "DEM translational part of κ₂ (spin-resolved)",
    "variance": "DEM translational ⟨u²⟩ (free-grain)",
}


def _column(frame: pd.DataFrame, name: str) -> np.ndarray | None:
    """A numeric column (NaN where not a number), or None if absent or empty."""
    if name not in frame.columns:
        return None
    values = pd.to_numeric(frame[name], errors="coerce").to_numpy(dtype=np.float64)
    return values if np.isfinite(values).any() else None


def dem_kappa2(frame: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, str]:
    """A DEM average's apparent variance kappa_2 (what an MRI measurement fits), mm^2/s^2.

    The spin-resolved ``kappa2_mm2_per_s2`` of ``granmri average`` where the file has
    it; otherwise ⟨u²⟩ + (2/5) R² ⟨ω²⟩ (Eq. 14) from ``variance_mm2_per_s2`` and
    ``rotational_variance_mm2_per_s2`` (or ``radius_rms_mm`` and
    ``omega_variance_rad2_per_s2``), without the cross term, and said so.

    Returns
    -------
    values, errors : ndarray, shape (n,)
        NaN where unknown (all NaN if the file has no rotational information).
    definition : str
        One of :data:`DEM_DEFINITIONS` ("" if unknown).
    """
    n = len(frame)
    k2 = _column(frame, "kappa2_mm2_per_s2")
    if k2 is not None:
        err = _column(frame, "kappa2_err_mm2_per_s2")
        return k2, np.full(n, np.nan) if err is None else err, DEM_DEFINITIONS["kappa2"]
    var = _column(frame, "variance_mm2_per_s2")
    var_err = _column(frame, "variance_err_mm2_per_s2")
    rot = _column(frame, "rotational_variance_mm2_per_s2")
    rot_err = _column(frame, "rotational_variance_err_mm2_per_s2")
    if rot is None:
        radius = _column(frame, "radius_rms_mm")
        omega = _column(frame, "omega_variance_rad2_per_s2")
        if radius is not None and omega is not None:
            rot = 0.4 * radius**2 * omega
            omega_err = _column(frame, "omega_variance_err_rad2_per_s2")
            rot_err = None if omega_err is None else 0.4 * radius**2 * omega_err
    if var is None or rot is None:
        return np.full(n, np.nan), np.full(n, np.nan), ""
    zero = np.zeros(n)
    err = np.hypot(zero if var_err is None else var_err, zero if rot_err is None else rot_err)
    return var + rot, err, DEM_DEFINITIONS["sum"]


def dem_translational(frame: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, str]:
    """A DEM average's translational variance, mm^2/s^2: the one ``granmri process`` uses.

    ``kappa2_translational_mm2_per_s2`` (spin-resolved) where the file has it, else
    ``variance_mm2_per_s2`` (the preference of
    :func:`granmri_core.processing.decompose.read_translational_profile`).
    """
    n = len(frame)
    for name, key in (("kappa2_translational_mm2_per_s2", "kappa2_translational"),
                      ("variance_mm2_per_s2", "variance")):
        values = _column(frame, name)
        if values is not None:
            err = _column(frame, name.replace("_mm2_per_s2", "_err_mm2_per_s2") if
                          name.startswith("kappa2") else "variance_err_mm2_per_s2")
            return values, np.full(n, np.nan) if err is None else err, DEM_DEFINITIONS[key]
    return np.full(n, np.nan), np.full(n, np.nan), ""


def route_label(decomposition: str | None, flags=()) -> str:
    """Short name of the route that produced a profile's <omega^2>.

    Parameters
    ----------
    decomposition : str or None
        ``Profile.settings["decomposition"]`` (the core's description).
    flags : sequence of str
        The profile's voxel flags: a joint fit none of whose voxels is separated
        is "joint fit (unseparated)".

    Returns
    -------
    str
        E.g. "κ₂ difference with rolling cross term" (or "with the DEM's cross
        term" where the DEM gave its spin-resolved one), "ratio S_total/S_trans",
        "joint fit (unseparated)", "rotation-only signal"; "" without a
        decomposition; the core's text itself for an unknown route.
    """
    if not decomposition:
        return ""
    text = str(decomposition)
    for key, label in _ROUTES:
        if text.startswith(key):
            if key == "second cumulants" and "DEM's own" in text:
                return "κ₂ difference with the DEM's cross term"
            if key == "joint fit":
                unseparated = [_has_flag(f, "unseparated") for f in flags]
                if unseparated and all(unseparated):
                    return "joint fit (unseparated)"
                if any(unseparated):
                    return "joint fit (partly unseparated)"
            return label
    return text


def omega_title(table: pd.DataFrame, shown: str | None) -> str:
    """Title of the <omega^2> panel: the route of the shown data set (else of those plotted)."""
    has = table[table["omega_variance_rad2_per_s2"].notna() & (table["route"] != "")]
    routes = list(dict.fromkeys(has.loc[has["dataset"] == shown, "route"]))
    if not routes:
        routes = list(dict.fromkeys(has["route"]))
    if not routes:
        return "Angular velocity variance ⟨ω²⟩ (needs a translational reference)"
    return "⟨ω²⟩ from " + "; ".join(routes)


def window_text(prof, auto_window: bool, voxel: int | None = None) -> str:
    """What the window means for a fit (Markdown, one line).

    In automatic mode the core chooses p_max per voxel, so no single value applies
    (the dashboard then hides the window slider): the text gives the selected voxel's
    chosen window and the range over the gap (the window profile panel and the hover
    show each voxel's).
    """
    if not auto_window:
        return "Fixed window: every voxel is fitted in |p| ≤ p_max."
    pm = np.array([]) if prof is None else np.asarray(prof.p_max, dtype=np.float64)
    here = ""
    if voxel is not None and len(pm):
        i = min(int(voxel), len(pm) - 1)
        if np.isfinite(pm[i]):
            here = f"voxel {i}: **p_max {pm[i]:.4g} s/m**; "
    pm = pm[np.isfinite(pm)]
    if not len(pm):
        return "Automatic window: chosen per voxel (no fitted voxel yet)."
    lo, hi, mid = (float(f(pm)) for f in (np.min, np.max, np.median))
    return (f"Automatic window, chosen per voxel: {here}across the gap {lo:.4g}–{hi:.4g} s/m "
            f"(median {mid:.4g}; see the window profile). Untick it to fix one window "
            "for every voxel (starting from this voxel's).")


def table_columns(table: pd.DataFrame) -> dict[str, Any]:
    """The columns of a :func:`profile_table` as numpy arrays and each data set's rows
    (``"_rows"``), for :func:`profile_panel` (made once when several panels are)."""
    out: dict[str, Any] = {"_rows": table.groupby("dataset", sort=False).indices
                           if len(table) else {}}
    for name in table.columns:
        out[name] = table[name].to_numpy(dtype=object if name in _TEXT_COLUMNS
                                         else np.float64)
    return out


def profile_panel(table: pd.DataFrame, names: list[str], column: str,
                  err: str | None, log_y: bool = False,
                  columns: dict[str, Any] | None = None) -> dict[str, Any]:
    """What one profile panel draws: per data set its finite rows, trust marks, the range.

    Parameters
    ----------
    table : pandas.DataFrame
        :func:`profile_table`.
    names : list of str
        Data sets in drawing order.
    column, err : str
        Value column and its error column (``None``: no error bars).
    log_y : bool
        Logarithmic y axis: rows whose value is not positive are left out (they
        cannot be drawn), and the range is padded by a factor.
    columns : dict, optional
        :func:`table_columns` of ``table`` (default: made here).

    Returns
    -------
    dict
        ``layers``: per data set ``{"name", "x", "y", "err", "flag", "ok", "p_max"}``
        (finite rows only; ``p_max`` the voxel's fit window, s/m, NaN for direct
        averages; ``ok`` False for a voxel whose flags concern this panel, see
        :func:`trusted`; ``flag`` the voxel's flags plus the panel's own checks,
        :func:`panel_flags`), ``y_range``: (low, high) of the trusted values with
        their error bars, padded (all values if none is trusted; ``None`` if nothing
        is plotted), and ``log_y``. Wild error bars do not set the range, so one
        does not flatten the profile: undetermined values, whose error exceeds both
        :data:`_WILD_ERROR` times their data set's median error and half the value,
        are drawn but leave the scale to the others. For the excess kurtosis, whose
        denominator kappa_2^2 makes it explode where the agitation vanishes, values
        beyond Tukey's far-out fences (3 interquartile ranges) are left out too.
    """
    layers, kept, every = [], [], []
    # rows of each data set (one pandas pass, then numpy: this runs on every change)
    columns = table_columns(table) if columns is None else columns
    rows = columns["_rows"]
    n_rows = len(table)

    def col_of(name, default=None, dtype=np.float64):
        if name is not None and name in columns:
            return columns[name]
        return None if default is None else np.full(n_rows, default, dtype=dtype)

    pos_all, y_all = col_of("position_mm"), col_of(column)
    e_all = col_of(err, 0.0)
    flag_all = col_of("flag", "ok", dtype=object)
    window_all = col_of("p_max_s_per_m", np.nan)
    role_all = col_of("role", "", dtype=object)
    definition_all = col_of("definition", "", dtype=object)
    for name in names:
        idx = rows.get(name, np.array([], dtype=np.intp))
        role = str(role_all[idx[0]]) if len(idx) else ""
        if role == DEM_TRANSLATIONAL and column != "variance_mm2_per_s2":
            continue
        x, y, e, flag, window = plottable(pos_all[idx], y_all[idx], error_bars(e_all[idx]),
                                        flag_all[idx], window_all[idx])
        flag = panel_flags(flag, column, y, e, role)
        if log_y:
            pos = y > 0
            x, y, e, flag, window = x[pos], y[pos], e[pos], flag[pos], window[pos]
        ok = np.array([trusted(str(f), column) for f in flag], dtype=bool)
        definition = ""
        if column == "variance_mm2_per_s2" and len(idx):
            definition = str(definition_all[idx[0]])
        layers.append({"name": name, "x": x, "y": y, "err": e, "flag": flag.astype(str),
                       "ok": ok, "p_max": window, "definition": definition})
        good = ok & _determined(y, e, ok)
        lo, hi = y[good] - e[good], y[good] + e[good]
        if log_y:  # a lower error bar through zero cannot be drawn: the value sets the floor
            lo = np.where(lo > 0, lo, y[good])
        kept.append(np.concatenate([lo, hi]))
        every.append(y)
    values = np.concatenate(kept) if kept else np.array([])
    if column in _ROBUST_COLUMNS and len(values) >= 8:
        values = values[_within_fences(values)]
    if not len(values):
        values = np.concatenate(every) if every else np.array([])
    return {"layers": layers, "y_range": _padded(values, log_y), "log_y": bool(log_y)}


#: Panel checks of :func:`panel_flags`: a value this many errors below zero is impossible.
_NEGATIVE_SIGMAS = 2.0
#: Flags :func:`panel_flags` adds (never written by the core: they are the panel's own).
PANEL_FLAGS = {"negative": "a variance below zero by more than 2 errors: impossible",
               "no_rotation_case": "case 1 has no rotation: its ⟨ω²⟩ is not a measurement"}


def panel_flags(flag, column: str, y: np.ndarray, err: np.ndarray, role: str = "") -> np.ndarray:
    """The voxels' flags plus the panel's physical checks (:data:`PANEL_FLAGS`).

    A variance (apparent kappa_2, <omega^2>) is never negative: a value more than
    :data:`_NEGATIVE_SIGMAS` errors below zero is flagged ``negative``. The
    translation-only case (case 1) has no rotation to measure, so any <omega^2> of
    it (say from a joint fit) is flagged ``no_rotation_case``. Flagged values are
    drawn hollow and grey and set no range (:func:`trusted` refuses unknown flags).
    """
    out = np.array([str(f) for f in np.asarray(flag, dtype=object)], dtype=object)
    added: list[list[str]] = [[] for _ in out]
    if column.startswith(("variance_", "omega_variance_")):
        with np.errstate(invalid="ignore"):
            e = np.where(np.isfinite(err), err, 0.0)
            for i in np.flatnonzero(y + _NEGATIVE_SIGMAS * e < 0):
                added[i].append("negative")
    if column.startswith("omega_") and role == CASE_ROLES["translation"]:
        for names in added:
            names.append("no_rotation_case")
    for i, names in enumerate(added):
        if names:
            own = [f for f in out[i].split(";") if f and f not in ("ok", "nan")]
            out[i] = ";".join(own + names)
    return out


def _has_flag(flag: str, name: str) -> bool:
    return name in str(flag).split(";")


@functools.lru_cache(maxsize=4096)  # a few distinct flag strings, met on every update
def trusted(flag: str, column: str) -> bool:
    """Whether a voxel with these flags is drawn as trusted in the panel of ``column``.

    Velocity: not marked by the attenuation fit's flags nor the decomposition's.
    <omega^2>: marked by every flag but ``nonlinear_phase``. Apparent variance,
    kurtosis, window: marked by every flag but ``nonlinear_phase`` and
    :data:`DECOMPOSITION_FLAGS`. Unknown flags mark every panel.
    """
    names = {f for f in str(flag).split(";") if f and f != "ok"}
    ignored = next(skip for prefix, skip in _IGNORED_FLAGS if column.startswith(prefix))
    return not (names - ignored)


def _determined(y: np.ndarray, err: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Values not undetermined: error within :data:`_WILD_ERROR` times the data set's
    median error, or within half the value (all if no errors are known)."""
    known = err[ok & (err > 0)]
    if not len(known):
        return np.ones(len(err), dtype=bool)
    return (err <= _WILD_ERROR * float(np.median(known))) | (err <= 0.5 * np.abs(y))


def _within_fences(values: np.ndarray, k: float = 3.0) -> np.ndarray:
    """Values inside Tukey's fences Q1 - k IQR, Q3 + k IQR."""
    q1, q3 = np.percentile(values, [25.0, 75.0])
    iqr = q3 - q1
    return (values >= q1 - k * iqr) & (values <= q3 + k * iqr)


def _padded(values: np.ndarray, log_y: bool = False) -> tuple[float, float] | None:
    if log_y:
        values = values[values > 0]
    if not len(values):
        return None
    if log_y:
        lo, hi = float(np.min(values)), float(np.max(values))
        factor = (hi / lo) ** _PAD if hi > lo else 1.2
        return lo / factor, hi * factor
    lo, hi = float(np.min(values)), float(np.max(values))
    span = hi - lo
    pad = _PAD * span if span > 0 else max(abs(hi) * _PAD, 1e-12)
    return lo - pad, hi + pad


#: Plotted values beyond this are dropped like NaN: a diverged fit (say 1e300) would
#: overflow the axis-range arithmetic.
_PLOT_LIMIT = 1e100


def error_bars(err) -> np.ndarray:
    """Error-bar half-lengths: unknown (NaN) or unplottable ones drawn as zero."""
    err = np.asarray(err, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return np.where(np.abs(err) < _PLOT_LIMIT, err, 0.0)


def plottable(x, y, *more):
    """Rows where ``x`` and ``y`` are finite and plottable (HoloViews warns on NaN ranges)."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        keep = (np.abs(x) < _PLOT_LIMIT) & (np.abs(y) < _PLOT_LIMIT)
    return (x[keep], y[keep], *(np.asarray(m)[keep] for m in more))


def _item(values, i: int, default=math.nan) -> float:
    """``values[i]`` as a float (``default`` if the profile has no such field)."""
    return default if values is None else float(values[i])


def _number(value) -> float:
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _window_grid(p: np.ndarray, p_max: float) -> np.ndarray:
    """A fine p grid over the fit window |p| <= p_max within the sampled range (s/m)."""
    if not np.isfinite(p_max) or not len(p):
        return np.array([np.nan])
    lo, hi = max(float(p.min()), -p_max), min(float(p.max()), p_max)
    return np.linspace(lo, hi, _FINE_POINTS) if hi > lo else np.array([np.nan])


def _variance_at(frame: pd.DataFrame | None, position_m: float, quantity) -> float:
    """A DEM table's ``quantity(frame)`` at a position, mm^2/s^2 (NaN: none, or outside it)."""
    if frame is None or "position_mm" not in frame.columns:
        return math.nan
    values = quantity(frame)[0]
    pos = pd.to_numeric(frame["position_mm"], errors="coerce").to_numpy(dtype=np.float64)
    keep = np.isfinite(values) & np.isfinite(pos)
    if not keep.any():
        return math.nan
    order = np.argsort(pos[keep], kind="stable")
    return float(np.interp(position_m * 1e3, pos[keep][order], values[keep][order],
                           left=np.nan, right=np.nan))


def _normalised(ds: DataSet, prof) -> tuple[np.ndarray, np.ndarray]:
    """Sorted, merged p (s/m) and S/S0 (n_voxel, n_p), receiver phase removed.

    The core's normalisation once fitted; before that (or if the fit failed) a
    rough one by the smallest-|p| point, for the heat map only.
    """
    if prof is not None:
        return (np.asarray(prof.p, dtype=np.float64),
                np.asarray(prof.signal_normalised, dtype=np.complex128))
    order = np.argsort(ds.signal.p, kind="stable")
    p = ds.signal.p[order]
    sig = ds.signal.signal[:, order]
    ref = sig[:, np.argmin(np.abs(p))]
    with np.errstate(invalid="ignore", divide="ignore"):
        norm = sig / np.where(np.abs(ref) > 0, ref, np.nan)[:, None]
    return p, norm


def _model_curve(prof, i: int, p: np.ndarray, p_data=None, real=None) -> np.ndarray:
    """The fitted attenuation model of voxel ``i`` on ``p`` (real, normalised).

    Cumulant model: the even fit of the order the core chose (1: Gaussian, 2 and 3: with
    k4; order 3 is the order-2 window fit with the geometric tail added to its k2) to the
    shown real part ``real`` at ``p_data`` inside the voxel's window, so the curve is the fit
    in that window. The reported k2 (tail-extrapolated) and excess kurtosis (its own,
    possibly wider, window, corrected over orders) are estimates of the series, not the
    coefficients of one window's curve: a curve built from them can leave the points it was
    fitted to.
    """
    from granmri_core.signal.cumulants import fit_even
    from granmri_core.signal.fitting import model_curve

    model = prof.settings.get("model", "gaussian")
    if model == "cumulant":
        order = int(np.clip(_item(prof.cumulant_order, i, 1), 1, 2))
        p_max = float(prof.p_max[i])
        if real is None or not np.isfinite(p_max):
            return np.full_like(np.asarray(p, dtype=np.float64), np.nan)
        pd_ = np.asarray(p_data, dtype=np.float64)
        y = np.asarray(real, dtype=np.float64)[None, :]
        w = ((np.abs(pd_) <= p_max * (1 + 1e-12)) & np.isfinite(y[0])).astype(np.float64)[None, :]
        fit = fit_even(pd_, y, w, order)
        a, k2, k4 = float(fit.amplitude[0]), float(fit.k2[0]), float(fit.k4[0])
        p2 = np.asarray(p, dtype=np.float64) ** 2
        with np.errstate(over="ignore", invalid="ignore"):
            log = -0.5 * k2 * p2 + (k4 * p2 * p2 / 24.0 if order >= 2 and np.isfinite(k4)
                                    else 0.0)
            return a * np.exp(np.minimum(log, 50.0))
    radius = prof.settings.get("radius_m") or 0.0
    trans, omega = prof.translational_variance, prof.omega_variance
    if model == "rotation" and trans is not None and omega is not None:
        var, w = float(trans[i]), float(omega[i])
    else:  # the total apparent variance in a Gaussian is what was fitted
        model = "gaussian" if model == "rotation" else model
        var, w = float(prof.variance[i]), 0.0
    curve = model_curve(model, p, np.array([float(prof.amplitude[i])]), np.array([var]),
                        np.array([w]), np.array([radius]))
    return np.asarray(curve[0] if isinstance(curve, tuple) else curve).reshape(-1)
