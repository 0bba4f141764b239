"""What the dashboard's panels plot, in display units (headless: no Panel, no I/O).

Pure functions of a data set, its fitted profile and the selected voxel; the
store (:class:`app.store.DataStore`) picks those for the data set shown, the
elements (:mod:`app.elements`) and the PNG export (:mod:`app.export`) draw
them. Units: mm, mm/s, mm^2/s^2, rad^2/s^2, s/m, rad.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import pandas as pd

from .data import CASE_ROLES, PROFILE_COLUMNS, DataSet

__all__ = ["heatmap_data", "voxel_data", "scan_data", "profile_table"]

_FINE_POINTS = 241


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
        ``fit_p``/``fit_y`` (the fitted model on a fine grid), ``p_max`` (s/m),
        ``velocity_mm_per_s``, ``variance_mm2_per_s2``, ``flag``.
    """
    i = min(voxel, ds.signal.n_voxel - 1)
    p, norm = _normalised(ds, prof)
    out = {"voxel": i, "position_mm": float(ds.signal.position[i] * 1e3), "p": p,
           "magnitude": np.abs(norm[i]), "real": np.full_like(p, np.nan),
           "phase": np.unwrap(np.angle(norm[i])), "phase_line": np.full_like(p, np.nan),
           "fit_p": p, "fit_y": np.full_like(p, np.nan), "p_max": math.nan,
           "velocity_mm_per_s": math.nan, "variance_mm2_per_s2": math.nan, "flag": "no fit"}
    if prof is None:
        return out
    v = float(prof.velocity[i])
    with np.errstate(invalid="ignore"):
        out["real"] = np.real(norm[i] * np.exp(-1j * v * p)) if np.isfinite(v) else out["real"]
    out["phase"] = np.asarray(prof.phase_unwrapped[i], dtype=np.float64)
    out["phase_line"] = v * p
    fine = np.linspace(p.min(), p.max(), _FINE_POINTS)
    out.update(fit_p=fine, fit_y=_model_curve(prof, i, fine),
               p_max=float(prof.p_max[i]), velocity_mm_per_s=v * 1e3,
               variance_mm2_per_s2=float(prof.variance[i]) * 1e6, flag=str(prof.flag[i]))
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
        the chosen ``p_max``, and ``reference_mm2_per_s2``: the reference's
        variance at the voxel (NaN without a reference or outside it).
    """
    i = min(voxel, ds.signal.n_voxel - 1)
    return {"p_max_grid": np.asarray(prof.scan_p_max, dtype=np.float64),
            "variance_mm2_per_s2": np.asarray(prof.scan_variance[i]) * 1e6,
            "variance_err_mm2_per_s2": np.asarray(prof.scan_variance_err[i]) * 1e6,
            "p_max": float(prof.p_max[i]),
            "reference_mm2_per_s2": _variance_at(reference, ds.signal.position[i])}


def profile_table(datasets: Mapping[str, DataSet], results: Mapping[str, Any],
                  radius_m: Callable[[str], float]) -> pd.DataFrame:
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
        Columns ``dataset``, ``role`` and :data:`app.data.PROFILE_COLUMNS` (NaN
        where a data set has no such quantity). A case-2 (rotation only)
        signal's apparent variance is all rotational, so its <omega^2> column is
        V / (0.4 R^2) (Eq. 14) with its own radius.
    """
    parts = []
    for name, ds in datasets.items():
        if ds.kind == "signal" and name in results:
            frame = results[name].to_dataframe()
        elif ds.kind == "profile":
            frame = ds.frame
        else:
            continue
        part = pd.DataFrame({c: (frame[c].to_numpy(dtype=np.float64) if c in frame.columns
                                 else np.full(len(frame), np.nan)) for c in PROFILE_COLUMNS})
        omega = part["omega_variance_rad2_per_s2"]
        if ds.role == CASE_ROLES["rotation"] and omega.isna().all():
            scale = 0.4 * radius_m(name) ** 2
            part["omega_variance_rad2_per_s2"] = part["variance_mm2_per_s2"] * 1e-6 / scale
            part["omega_variance_err_rad2_per_s2"] = (part["variance_err_mm2_per_s2"]
                                                      * 1e-6 / scale)
        part.insert(0, "role", ds.role)
        part.insert(0, "dataset", name)
        parts.append(part)
    if not parts:
        return pd.DataFrame({c: pd.Series(dtype=object if c in ("dataset", "role")
                                          else np.float64)
                             for c in ("dataset", "role", *PROFILE_COLUMNS)})
    return pd.concat(parts, ignore_index=True)


def _variance_at(frame: pd.DataFrame | None, position_m: float) -> float:
    """A profile table's variance at a position, mm^2/s^2 (NaN: none, or outside it)."""
    if frame is None or "variance_mm2_per_s2" not in frame.columns:
        return math.nan
    f = frame.dropna(subset=["variance_mm2_per_s2"]).sort_values("position_mm")
    if not len(f):
        return math.nan
    return float(np.interp(position_m * 1e3, f["position_mm"], f["variance_mm2_per_s2"],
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


def _model_curve(prof, i: int, p: np.ndarray) -> np.ndarray:
    """The fitted attenuation model of voxel ``i`` on ``p`` (real, normalised)."""
    from granmri_core.signal.fitting import model_curve

    model = prof.settings.get("model", "gaussian")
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
