"""The per-voxel result of :func:`granmri_core.processing.process.process`: :class:`Profile`.

Arrays are SI and voxel-first; :meth:`Profile.to_csv` writes the CSV (unit-suffixed
column names, one header row) and the settings as a JSON sidecar ``path + ".json"``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..errors import InputError
from ..formats import tables
from ..formats.tables import Column
from ..units import MM, MM2_PER_S2, MM_PER_S

__all__ = ["FLAGS", "OK", "Profile", "CSV_COLUMNS", "SCAN_COLUMNS", "read_profile_csv"]

#: Flag names and meanings. A voxel's ``flag`` is ``"ok"`` or these joined by ``";"``.
#: Every NaN in a profile comes with one of empty, low_snr, too_few_points, fit_failed
#: (or no_translational / decomposition_failed for the decomposition columns).
FLAGS = {
    "empty": "no signal (S0 ~ 0): all values NaN",
    "low_snr": "S0 below min_snr noise standard deviations: signal lost in noise "
               "(values NaN if the phase could not be determined)",
    "too_few_points": "fewer than n_params + 2 points above the noise in the fit window",
    "fit_failed": "the attenuation fit did not converge or gave non-finite values: NaN",
    "no_plateau": "the variance already changes between the two smallest windows",
    "beyond_plateau": "the fixed p_max lies past the automatic window (variance drifts)",
    "non_parabolic": "the model misses the data in the window beyond noise (chi-square test); "
                     "errors scaled by sqrt(reduced chi-square)",
    "nonlinear_phase": "the phase is not linear in p beyond noise (skewed velocity "
                       "distribution?); velocity error scaled by sqrt(reduced chi-square)",
    "truncation": "cumulant model: no window passed the truncation test (the next order moves "
                  "the variance beyond its error even in the smallest window); value from the "
                  "highest order in the smallest window, its error includes the shift",
    "zero_variance": "variance consistent with zero (e.g. wall-glued particles); value kept",
    "unseparated": "joint fit: <u^2> and <omega^2> are not separated - the p^4 term that "
                   "separates them is moved by heterogeneous agitation too, so the split needs "
                   "homogeneous_translation=True, and even then the pair is refused where the "
                   "error of (2/5) R^2 <omega^2> exceeds the total, either part is negative or "
                   "their correlation exceeds 0.99 (NaN where singular); their sum, the "
                   "variance, stays valid",
    "no_translational": "the translational profile does not cover this position: "
                        "decomposition NaN",
    "decomposition_failed": "the rotational fit failed: decomposition NaN",
    "shape_mismatch": "rotation model with a translational profile or on a rotation-only "
                      "signal: the exact isotropic Rot shape's "
                      "<omega^2> disagrees with the model-free second-cumulant decomposition "
                      "of the same signal beyond 3 standard errors (heterogeneous agitation or "
                      "grain slices: Rot is exact only for homogeneous Gaussian spin of whole "
                      "grains); the difference is in omega_variance_err",
}
OK = "ok"

_MM, _MM_S, _MM2_S2 = 1 / MM, 1 / MM_PER_S, 1 / MM2_PER_S2
#: Columns of the profile CSV, in order (optional ones only when the profile has them).
CSV_COLUMNS = (
    Column("position_mm", "position", _MM, "mm", "voxel centre along the profile axis"),
    Column("velocity_mm_per_s", "velocity", _MM_S, "mm/s",
           "slope of the unwrapped phase over the fit window"),
    Column("velocity_err_mm_per_s", "velocity_err", _MM_S, "mm/s", "its standard error"),
    Column("variance_mm2_per_s2", "variance", _MM2_S2, "mm^2/s^2",
           "apparent total velocity variance <u^2> + (2/5) R^2 <omega^2>"),
    Column("variance_err_mm2_per_s2", "variance_err", _MM2_S2, "mm^2/s^2",
           "its standard error"),
    Column("p_max_s_per_m", "p_max", 1.0, "s/m", "half-width of the fit window"),
    Column("n_points", "n_points", kind="int", description="merged p values in the window"),
    Column("flag", "flag", kind="flag", description="'ok' or names of FLAGS"),
    Column("translational_variance_mm2_per_s2", "translational_variance", _MM2_S2,
           "mm^2/s^2", "<u^2> of the decomposition", optional=True),
    Column("translational_variance_err_mm2_per_s2", "translational_variance_err", _MM2_S2,
           "mm^2/s^2", "its standard error", optional=True),
    Column("rotational_variance_mm2_per_s2", "rotational_variance", _MM2_S2, "mm^2/s^2",
           "(2/5) R^2 <omega^2> of the decomposition (Eq. 14)", optional=True),
    Column("rotational_variance_err_mm2_per_s2", "rotational_variance_err", _MM2_S2,
           "mm^2/s^2", "its standard error", optional=True),
    Column("omega_variance_rad2_per_s2", "omega_variance", 1.0, "rad^2/s^2", "<omega^2>",
           optional=True),
    Column("omega_variance_err_rad2_per_s2", "omega_variance_err", 1.0, "rad^2/s^2",
           "its standard error", optional=True),
    Column("u_omega_correlation", "u_omega_correlation",
           description="correlation of the fitted <u^2> and <omega^2>", optional=True),
    Column("kurtosis", "kurtosis",
           description="excess kurtosis k4/k2^2 of the spin velocities (cumulant model)",
           optional=True),
    Column("kurtosis_err", "kurtosis_err", description="its standard error", optional=True),
    Column("cumulant_order", "cumulant_order", kind="int",
           description="even order chosen (1 Gaussian, 2 with k4; cumulant model)",
           optional=True),
    Column("variance_truncation_err_mm2_per_s2", "variance_truncation_err", _MM2_S2,
           "mm^2/s^2", "truncation part of variance_err (cumulant model)", optional=True),
    Column("s0", "s0", description="S0, signal units"),
    Column("noise_sigma", "noise_sigma", description="noise per component, signal units"),
    Column("phase_offset_rad", "phase_offset", 1.0, "rad", "receiver phase removed"),
    Column("amplitude", "amplitude", description="fitted amplitude of the normalised signal"),
    Column("chi2_red", "chi2_red", description="reduced chi-square of the chosen fit"),
)
#: Columns of the long p_max-scan table (:meth:`Profile.scan_dataframe`, Fig. 7 data).
SCAN_COLUMNS = (
    Column("position_mm", "position", _MM, "mm", "voxel centre"),
    Column("p_max_s_per_m", "p_max", 1.0, "s/m", "window half-width"),
    Column("variance_mm2_per_s2", "variance", _MM2_S2, "mm^2/s^2", "variance in the window"),
    Column("variance_err_mm2_per_s2", "variance_err", _MM2_S2, "mm^2/s^2",
           "its standard error"),
)


@dataclass
class Profile:
    """Per-voxel results of :func:`process`, SI units; arrays voxel-first.

    Attributes
    ----------
    position : (n_voxel,) m
    velocity, velocity_err : (n_voxel,) m/s
        Slope of the unwrapped phase over the fit window (points above min_snr).
    variance, variance_err : (n_voxel,) m^2/s^2
        Apparent total velocity variance <u^2> + (2/5) R^2 <omega^2> (what an MRI
        measures; for ``model="rotation"`` the sum of the fitted parts).
    p_max : (n_voxel,) s/m
        Half-width of the fit window used.
    n_points : (n_voxel,) int
        Merged p values in the window.
    flag : (n_voxel,) str
        ``"ok"`` or names from :data:`FLAGS` joined by ``";"``.
    s0, noise_sigma : (n_voxel,)
        S0 and the noise per component (signal units).
    phase_offset : (n_voxel,) rad
        Receiver phase removed.
    amplitude : (n_voxel,)
        Fitted amplitude of the normalised signal (1 if S0 is exact).
    chi2_red : (n_voxel,)
        Reduced chi-square of the chosen fit (noise from ``noise_sigma``).
    p : (n_p,) s/m
        Sorted, merged p values.
    signal_normalised : (n_voxel, n_p) complex
        S e^{-i phi_0} / S0 (velocity phase kept: Figs. 10b, c).
    phase_unwrapped : (n_voxel, n_p) rad
        Unwrapped phase minus phi_0.
    velocity_pointwise : (n_voxel, n_p) m/s
        Eq. 19, phase / p (NaN at p = 0, where it is undefined).
    scan_p_max : (n_window,) s/m
    scan_variance, scan_variance_err : (n_voxel, n_window) m^2/s^2
        Variance against window (Fig. 7 data); errors scaled like ``variance_err``.
    translational_variance(_err), rotational_variance(_err) : (n_voxel,) m^2/s^2 or None
    omega_variance(_err) : (n_voxel,) rad^2/s^2 or None
    u_omega_correlation : (n_voxel,) or None
        Correlation of fitted <u^2> and <omega^2> (rotation model with free or prior <u^2>).
    kurtosis, kurtosis_err : (n_voxel,) or None
        ``model="cumulant"``: excess kurtosis k4/k2^2 of the spin velocities (0 for a Gaussian
        ensemble; heterogeneous agitation makes it positive, SPEC section 8) and its error.
    cumulant_order : (n_voxel,) int or None
        ``model="cumulant"``: even order chosen per voxel (1 Gaussian, 2 with k4).
    variance_truncation_err : (n_voxel,) m^2/s^2 or None
        ``model="cumulant"``: the truncation part of ``variance_err`` (next order's shift).
    velocity_cubic_shift : (n_voxel,) m/s or None
        ``model="cumulant"``: k1 of the cubic phase fit minus the line's, the statistic of the
        ``nonlinear_phase`` test (not written to the CSV).
    settings : dict
        How the profile was made (JSON-serialisable).
    """

    position: np.ndarray
    velocity: np.ndarray
    velocity_err: np.ndarray
    variance: np.ndarray
    variance_err: np.ndarray
    p_max: np.ndarray
    n_points: np.ndarray
    flag: np.ndarray
    s0: np.ndarray
    noise_sigma: np.ndarray
    phase_offset: np.ndarray
    amplitude: np.ndarray
    chi2_red: np.ndarray
    p: np.ndarray
    signal_normalised: np.ndarray
    phase_unwrapped: np.ndarray
    velocity_pointwise: np.ndarray
    scan_p_max: np.ndarray
    scan_variance: np.ndarray
    scan_variance_err: np.ndarray
    translational_variance: np.ndarray | None = None
    translational_variance_err: np.ndarray | None = None
    rotational_variance: np.ndarray | None = None
    rotational_variance_err: np.ndarray | None = None
    omega_variance: np.ndarray | None = None
    omega_variance_err: np.ndarray | None = None
    u_omega_correlation: np.ndarray | None = None
    kurtosis: np.ndarray | None = None
    kurtosis_err: np.ndarray | None = None
    cumulant_order: np.ndarray | None = None
    variance_truncation_err: np.ndarray | None = None
    velocity_cubic_shift: np.ndarray | None = None
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def n_voxel(self) -> int:
        return len(self.position)

    def flagged(self, name: str) -> np.ndarray:
        """Boolean mask of voxels carrying flag ``name``."""
        if name not in FLAGS:
            raise InputError("flag", name, f"one of {sorted(FLAGS)}")
        return np.array([name in tables.split_flags(f) for f in self.flag], dtype=bool)

    def to_dataframe(self) -> pd.DataFrame:
        """One row per voxel; CSV units in the column names (:data:`CSV_COLUMNS`)."""
        return tables.frame(CSV_COLUMNS, self)

    def scan_dataframe(self) -> pd.DataFrame:
        """Long table of the p_max scan (Fig. 7 data): one row per voxel and window."""
        n_w = len(self.scan_p_max)
        return tables.frame(SCAN_COLUMNS, {
            "position": np.repeat(self.position, n_w),
            "p_max": np.tile(self.scan_p_max, self.n_voxel),
            "variance": self.scan_variance.ravel(),
            "variance_err": self.scan_variance_err.ravel(),
        })

    def to_csv(self, path: str | os.PathLike) -> Path:
        """Write the CSV (one header row) and ``path + ".json"`` (settings), atomically."""
        return tables.write_table(path, CSV_COLUMNS, self, self.settings, sort_keys=True)


def read_profile_csv(path: str | os.PathLike) -> tuple[pd.DataFrame, dict]:
    """Read a profile CSV written by :meth:`Profile.to_csv` and its JSON settings.

    Returns
    -------
    table : pandas.DataFrame
        The CSV's columns (CSV units), numbers checked.
    settings : dict

    Raises
    ------
    FileFormatError
        Missing or unparsable CSV (or rows longer than its header), a missing column of
        :data:`CSV_COLUMNS`, a value that is not a number, unreadable sidecar JSON.
    """
    return tables.read_table(path, CSV_COLUMNS, what="profile CSV")
