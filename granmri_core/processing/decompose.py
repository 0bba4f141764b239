"""Rotational decomposition inputs: independent translational variance profiles.

The p^2 coefficient of a measured signal gives <u^2> + (2/5) R^2 <omega^2>
(Eqs. 13-14). An independent translational variance - a DEM direct average
(``granmri average``), or a profile processed from a translation-only signal -
separates the two; so does an independent translational *signal*, since
S_total / S_trans = Rot(p) (SPEC section 3). This module reads such profiles and
does the linear (truncated-model) decomposition; the exact-model fits live in
:mod:`granmri_core.processing.process`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np
import pandas as pd

from ..errors import FileFormatError, InputError
from ..formats import tables
from ..signal.models import apparent_rotational_variance
from ..units import MM, MM2_PER_S2

__all__ = [
    "TranslationalProfile",
    "read_translational_profile",
    "interpolate_translational",
    "linear_decomposition",
    "rolling_cross_term",
]

_POSITION_NAMES = ("position_mm",)
#: Preferred translational columns: the spin-resolved (MRI-consistent) kappa2 of
#: ``granmri average`` first, then a free-grain variance about the mean.
_VARIANCE_NAMES = ("kappa2_translational_mm2_per_s2", "translational_variance_mm2_per_s2",
                   "variance_mm2_per_s2")
_SPIN_COLUMN = "kappa2_translational_mm2_per_s2"
_CROSS_COLUMN = "kappa2_cross_mm2_per_s2"


@dataclass
class TranslationalProfile:
    """An independent translational velocity-variance profile, SI units.

    Attributes
    ----------
    position : ndarray, shape (n,)
        Positions, m, strictly increasing.
    variance : ndarray, shape (n,)
        <u^2>, m^2/s^2.
    variance_err : ndarray, shape (n,), optional
        Standard error, m^2/s^2 (``None``: treated as exact).
    source : str
        Where it came from (recorded in the profile settings).
    cross, cross_err : ndarray, shape (n,), optional
        The DEM's own cross term 2 Cov_V(u, w.r0) of the second cumulant and its error,
        m^2/s^2 (spin-resolved ``granmri average`` output).
    definition : str
        What ``variance`` is (spin-resolved kappa2 or a free-grain variance).
    excluded : ndarray, shape (m,), optional
        Positions, m, of rows the source flagged as having no usable variance
        (empty, single-particle or glued-only voxels of ``granmri average``);
        voxels there are left uncovered rather than interpolated across.
    """

    position: np.ndarray
    variance: np.ndarray
    variance_err: np.ndarray | None = None
    source: str = "in memory"
    excluded: np.ndarray | None = None
    cross: np.ndarray | None = None
    cross_err: np.ndarray | None = None
    definition: str = "translational variance"

    def __post_init__(self) -> None:
        pos = np.asarray(self.position, dtype=np.float64)
        var = np.asarray(self.variance, dtype=np.float64)
        if pos.ndim != 1 or pos.shape != var.shape or len(pos) < 1:
            raise InputError("translational profile", f"shapes {pos.shape}, {var.shape}",
                             "equal-length 1-D position and variance arrays", self.source)
        for name, arr in (("position", pos), ("variance", var)):
            if not np.all(np.isfinite(arr)):
                raise InputError(f"translational {name}", "non-finite values",
                                 "finite numbers", self.source)
        order = np.argsort(pos, kind="stable")
        pos, var = pos[order], var[order]
        if np.any(np.diff(pos) <= 0):
            raise InputError("translational position", "repeated positions",
                             "distinct positions", self.source)
        err = None
        if self.variance_err is not None:
            err = np.asarray(self.variance_err, dtype=np.float64)
            if err.shape != var.shape or not np.all(np.isfinite(err)) or np.any(err < 0):
                raise InputError("translational variance_err", "invalid",
                                 "finite non-negative errors, one per position", self.source)
            err = err[order]
        self.position, self.variance, self.variance_err = pos, var, err
        for name in ("cross", "cross_err"):
            arr = getattr(self, name)
            if arr is not None:
                arr = np.asarray(arr, dtype=np.float64)
                if arr.shape != var.shape:
                    raise InputError(f"translational {name}", f"shape {arr.shape}",
                                     f"one value per position {var.shape}", self.source)
                setattr(self, name, arr[order])


def read_translational_profile(path: str | os.PathLike) -> TranslationalProfile:
    """Read a translational variance profile from CSV.

    Columns: ``position_mm`` (or any column starting ``position`` and ending
    ``_mm``), a variance in mm^2/s^2 (``translational_variance_mm2_per_s2``,
    ``variance_mm2_per_s2``, or any column containing ``variance`` and ending
    ``mm2_per_s2`` that is not an error), and optionally its error (the variance
    name with ``variance`` replaced by ``variance_err``). The output of
    ``granmri average`` and of ``granmri process`` on a translation-only signal
    both qualify.

    Raises
    ------
    FileFormatError
        Missing file, unreadable CSV, missing columns, non-numeric or non-finite values.
    """
    src = str(path)
    df = tables.read_csv(path, what="CSV file")
    cols = list(df.columns)
    if _SPIN_COLUMN in cols and not pd.to_numeric(df[_SPIN_COLUMN], errors="coerce").notna().any():
        # a DEM average whose windows did not cover the sequence: no spin-resolved values
        cols = [c for c in cols if not c.startswith("kappa2")]
        df = df[cols]
    pos_col = _pick(cols, _POSITION_NAMES, lambda c: c.startswith("position") and c.endswith("_mm"))
    var_col = _pick(cols, _VARIANCE_NAMES,
                    lambda c: "variance" in c and c.endswith("mm2_per_s2") and "err" not in c
                    and "omega" not in c and "rotational" not in c)
    if pos_col is None:
        raise FileFormatError("columns", cols[:6], "a position column 'position_mm'", source=src)
    if var_col is None:
        raise FileFormatError("columns", cols[:6],
                              "a variance column such as 'variance_mm2_per_s2'", source=src)
    err_col = (var_col.replace("_mm2_per_s2", "_err_mm2_per_s2") if var_col.startswith("kappa2")
               else var_col.replace("variance", "variance_err", 1))
    excluded = None
    if var_col == _SPIN_COLUMN and len(df):
        # spin-resolved columns: every spin counts (glued grains too), so a row is a gap only
        # where its kappa2 (or error) is undefined, whatever the free-grain flag says
        var_num = pd.to_numeric(df[var_col], errors="coerce").to_numpy(dtype=np.float64)
        err_num = (pd.to_numeric(df[err_col], errors="coerce").to_numpy(dtype=np.float64)
                   if err_col in cols else np.zeros(len(df)))
        gap = ~(np.isfinite(var_num) & np.isfinite(err_num))
        if gap.any():
            pos_num = pd.to_numeric(df[pos_col], errors="coerce").to_numpy(dtype=np.float64)
            excluded = pos_num[gap & np.isfinite(pos_num)] * MM
            df = df.loc[~gap]
    elif "flag" in cols and len(df):
        # Rows the producer flagged (e.g. 'empty', 'single') may carry NaN: they are
        # gaps, not errors. A NaN in a row flagged 'ok' is still an error below.
        flagged = df["flag"].str.strip().ne("ok").to_numpy()
        var_num = pd.to_numeric(df[var_col], errors="coerce").to_numpy(dtype=np.float64)
        err_num = (pd.to_numeric(df[err_col], errors="coerce").to_numpy(dtype=np.float64)
                   if err_col in cols else np.zeros(len(df)))
        gap = flagged & ~(np.isfinite(var_num) & np.isfinite(err_num))
        if gap.any():
            pos_num = pd.to_numeric(df[pos_col], errors="coerce").to_numpy(dtype=np.float64)
            excluded = pos_num[gap & np.isfinite(pos_num)] * MM
            df = df.loc[~gap]
    values = {}
    spin = var_col == _SPIN_COLUMN
    cross_cols = (_CROSS_COLUMN, _CROSS_COLUMN.replace("_mm2", "_err_mm2")) if spin else ()
    for name in cross_cols:
        if name in cols:
            values[name] = pd.to_numeric(df[name], errors="coerce").to_numpy(np.float64)
    for name in (pos_col, var_col) + ((err_col,) if err_col in cols else ()):
        if len(df) == 0:
            raise FileFormatError(name, "no usable rows", "at least one data row", source=src)
        values[name] = tables.column_values(df, name, src, allow_nan=False)
    try:
        cross = values.get(_CROSS_COLUMN)
        cross_err = values.get(_CROSS_COLUMN.replace("_mm2", "_err_mm2"))
        return TranslationalProfile(
            position=values[pos_col] * MM, variance=values[var_col] * MM2_PER_S2,
            variance_err=values[err_col] * MM2_PER_S2 if err_col in values else None,
            source=src, excluded=excluded,
            cross=None if cross is None else cross * MM2_PER_S2,
            cross_err=None if cross_err is None else cross_err * MM2_PER_S2,
            definition=("spin-resolved kappa2_translational (MRI-consistent: every spin of every "
                        "grain slice, glued grains and the acquisition's windows)" if spin
                        else f"free-grain variance about the mean ({var_col}; not "
                        "MRI-consistent near walls and in voxels thinner than a grain)"))
    except InputError as err:
        raise FileFormatError(err.field, err.value, err.expected, source=src) from None


def _pick(cols, preferred, rule):
    for name in preferred:
        if name in cols:
            return name
    return next((c for c in cols if rule(c)), None)


def interpolate_translational(profile: TranslationalProfile, position, *,
                              tol: float | None = None):
    """Linear interpolation of a translational profile onto ``position`` (m).

    Parameters
    ----------
    profile : TranslationalProfile
    position : ndarray, shape (n_voxel,)
    tol : float, optional
        How far outside the profile's range a voxel may lie and still take the end
        value, m (default: half the profile's median spacing, or 1 um for a single point).

    Returns
    -------
    variance, variance_err : ndarray, shape (n_voxel,)
        m^2/s^2 (NaN outside the covered range; errors 0 if the profile has none).
    covered : ndarray of bool, shape (n_voxel,)

    Notes
    -----
    Errors are interpolated linearly too (neighbouring averages are treated as
    fully correlated, which is conservative).
    """
    pos = np.asarray(position, dtype=np.float64)
    xp = profile.position
    if tol is None:
        tol = 0.5 * float(np.median(np.diff(xp))) if len(xp) > 1 else 1e-6
    covered = (pos >= xp[0] - tol) & (pos <= xp[-1] + tol)
    if profile.excluded is not None and len(profile.excluded):
        # A voxel whose nearest source row is a flagged gap has no translational value.
        d_gap = np.abs(pos[:, None] - np.asarray(profile.excluded)[None, :]).min(axis=1)
        d_valid = np.abs(pos[:, None] - xp[None, :]).min(axis=1)
        covered &= ~(d_gap < d_valid)
    var = np.where(covered, np.interp(pos, xp, profile.variance), np.nan)
    err_src = profile.variance_err if profile.variance_err is not None else np.zeros_like(xp)
    err = np.where(covered, np.interp(pos, xp, err_src), np.nan)
    return var, err, covered


def linear_decomposition(total, total_err, translational, translational_err, radius):
    """<omega^2> from total and translational variances with the truncated model.

    Parameters
    ----------
    total, total_err : ndarray
        Apparent total variance <u^2> + (2/5) R^2 <omega^2> and its error, m^2/s^2.
    translational, translational_err : ndarray
        Independent <u^2> and its error, m^2/s^2 (independent of ``total``).
    radius : float or ndarray
        Particle radius R, m.

    Returns
    -------
    omega_variance, omega_variance_err : ndarray
        <omega^2> = (V_tot - <u^2>) / (0.4 R^2), rad^2/s^2 (Eq. 14).
    rotational_variance, rotational_variance_err : ndarray
        (2/5) R^2 <omega^2> = V_tot - <u^2>, m^2/s^2.
    """
    scale = apparent_rotational_variance(radius, 1.0)
    rot = np.asarray(total) - np.asarray(translational)
    rot_err = np.hypot(total_err, translational_err)
    if np.any(scale <= 0) or not math.isfinite(float(np.max(scale))):
        raise InputError("radius", radius, "a positive particle radius (m)")
    return rot / scale, rot_err / scale, rot, rot_err


#: Relative uncertainty given to the rolling assumption's cross term (the bundled d060 scene's
#: measured mean spin is about 0.6 of half the vorticity in the shear band: SPEC section 8).
CROSS_TERM_REL_ERR = 0.5


def rolling_cross_term(position, velocity, radius):
    """Cross term 2 Cov(v_c, (omega x r0)_x) of the second cumulant, grains rolling with the flow.

    Parameters
    ----------
    position : ndarray, shape (n_voxel,)
        Voxel centres along the profile axis, m.
    velocity : ndarray, shape (n_voxel,)
        Mean velocity profile, m/s (NaN where unknown).
    radius : float
        Grain radius R, m.

    Returns
    -------
    cross, cross_err : ndarray, shape (n_voxel,)
        2 gamma_dot omega_z_mean R^2 / 5 with omega_z_mean = -gamma_dot / 2 (rolling at half the
        vorticity), i.e. -gamma_dot^2 R^2 / 5, m^2/s^2, and its assumed uncertainty
        (:data:`CROSS_TERM_REL_ERR` of it).

    Notes
    -----
    SPEC section 8: a spin at body point r0 of a grain moves at v_c + (omega x r0)_x; with grain
    centres uniformly dense around a voxel and a locally linear profile (shear rate gamma_dot =
    dv/dy), the spin-binned covariance of v_c and -omega_z r0_y is gamma_dot omega_z_mean R^2 / 5.
    gamma_dot is the central difference of the measured velocity profile.
    """
    y = np.asarray(position, dtype=np.float64)
    v = np.asarray(velocity, dtype=np.float64)
    if len(y) < 2:
        shear = np.full(len(y), np.nan)
    else:
        shear = np.gradient(v, y)
    cross = -(shear**2) * float(radius) ** 2 / 5.0
    return cross, CROSS_TERM_REL_ERR * np.abs(cross)
