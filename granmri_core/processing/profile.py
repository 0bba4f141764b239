"""The per-voxel result of :func:`granmri_core.processing.process.process`: :class:`Profile`.

Arrays are SI and voxel-first; :meth:`Profile.to_csv` writes the CSV (unit-suffixed
column names, one header row) and the settings as a JSON sidecar ``path + ".json"``.
"""

from __future__ import annotations

import json
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .._atomic import atomic_paths
from ..errors import FileFormatError, InputError

__all__ = ["FLAGS", "OK", "Profile", "read_profile_csv"]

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
}
OK = "ok"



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
    settings: dict[str, Any] = field(default_factory=dict)

    @property
    def n_voxel(self) -> int:
        return len(self.position)

    def flagged(self, name: str) -> np.ndarray:
        """Boolean mask of voxels carrying flag ``name``."""
        if name not in FLAGS:
            raise InputError("flag", name, f"one of {sorted(FLAGS)}")
        return np.array([name in f.split(";") for f in self.flag], dtype=bool)

    def to_dataframe(self) -> pd.DataFrame:
        """One row per voxel; CSV units in the column names."""
        cols = {
            "position_mm": self.position * 1e3,
            "velocity_mm_per_s": self.velocity * 1e3,
            "velocity_err_mm_per_s": self.velocity_err * 1e3,
            "variance_mm2_per_s2": self.variance * 1e6,
            "variance_err_mm2_per_s2": self.variance_err * 1e6,
            "p_max_s_per_m": self.p_max,
            "n_points": self.n_points.astype(int),
            "flag": self.flag,
        }
        for name in ("translational_variance", "rotational_variance"):
            value = getattr(self, name)
            if value is not None:
                cols[f"{name}_mm2_per_s2"] = value * 1e6
                cols[f"{name}_err_mm2_per_s2"] = getattr(self, f"{name}_err") * 1e6
        if self.omega_variance is not None:
            cols["omega_variance_rad2_per_s2"] = self.omega_variance
            cols["omega_variance_err_rad2_per_s2"] = self.omega_variance_err
        if self.u_omega_correlation is not None:
            cols["u_omega_correlation"] = self.u_omega_correlation
        if self.kurtosis is not None:
            cols["kurtosis"] = self.kurtosis
            cols["kurtosis_err"] = self.kurtosis_err
            cols["cumulant_order"] = self.cumulant_order.astype(int)
            cols["variance_truncation_err_mm2_per_s2"] = self.variance_truncation_err * 1e6
        cols.update({"s0": self.s0, "noise_sigma": self.noise_sigma,
                     "phase_offset_rad": self.phase_offset, "amplitude": self.amplitude,
                     "chi2_red": self.chi2_red})
        return pd.DataFrame(cols)

    def scan_dataframe(self) -> pd.DataFrame:
        """Long table of the p_max scan (Fig. 7 data): one row per voxel and window."""
        n_w = len(self.scan_p_max)
        return pd.DataFrame({
            "position_mm": np.repeat(self.position * 1e3, n_w),
            "p_max_s_per_m": np.tile(self.scan_p_max, self.n_voxel),
            "variance_mm2_per_s2": self.scan_variance.ravel() * 1e6,
            "variance_err_mm2_per_s2": self.scan_variance_err.ravel() * 1e6,
        })

    def to_csv(self, path: str | os.PathLike) -> Path:
        """Write the CSV (one header row) and ``path + ".json"`` (settings), atomically."""
        path = Path(path)
        if not path.parent.resolve().is_dir():
            raise InputError("output", str(path), "a path in an existing directory")
        side = Path(str(path) + ".json")
        text = json.dumps(_jsonable(self.settings), indent=2, sort_keys=True)
        with atomic_paths(path, side) as (tmp_csv, tmp_json):
            self.to_dataframe().to_csv(tmp_csv, index=False, na_rep="nan")
            tmp_json.write_text(text + "\n")
        return path


def read_profile_csv(path: str | os.PathLike) -> tuple[pd.DataFrame, dict]:
    """Read a profile CSV written by :meth:`Profile.to_csv` and its JSON settings.

    Raises
    ------
    FileFormatError
        Missing or unparsable CSV (or rows longer than its header), unreadable sidecar JSON.
    """
    src = str(path)
    if not Path(path).is_file():
        raise FileFormatError("file", "not found", "an existing profile CSV", src)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", pd.errors.ParserWarning)  # see decompose
            df = pd.read_csv(path, keep_default_na=False, na_values=["nan"], index_col=False)
    except pd.errors.ParserWarning:
        raise FileFormatError("file", "rows with more fields than the header",
                              "a CSV table with one value per header column", src) from None
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError,
            ValueError) as err:
        raise FileFormatError("file", type(err).__name__, "a CSV table with a header row",
                              src) from None
    side = Path(str(path) + ".json")
    settings = {}
    if side.is_file():
        try:
            settings = json.loads(side.read_bytes())
        except (ValueError, UnicodeDecodeError):
            raise FileFormatError("sidecar", "unparsable JSON", "the settings JSON written "
                                  "with the profile", str(side)) from None
        if not isinstance(settings, dict):
            raise FileFormatError("sidecar", type(settings).__name__, "a JSON object",
                                  str(side))
    return df, settings


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return str(obj)
    return obj
