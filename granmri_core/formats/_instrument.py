"""Helpers shared by the instrument readers (ParaVision, TopSpin, ISMRMRD).

One convention for every instrument, so that sign and position errors have one place to hide:

- k-space: the readout samples are s_m = sum_x rho(x) exp(-2 pi i k_m x) (the MRI signal
  equation), k_m = (m - c) / FOV with c the index of the echo centre (N // 2 for a
  centred echo);
- profile: rho_n = fftshift(ifft(ifftshift(s)))_n (numpy's ``ifft`` includes 1/N, so a voxel's
  profile value is its signal amplitude), at x_n = offset + (n - N // 2) FOV / N;
- p = gamma g delta Delta (SPEC section 1) with g the signed encoding amplitude; the signal is
  S proportional to exp(+i p v). ``flip_velocity`` negates p for scanners or methods whose
  gradient polarity convention is the opposite one.
"""

from __future__ import annotations

import importlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import FileFormatError, InputError
from ..units import GAMMA_PROTON

__all__ = ["GRADIENT_UNITS", "INSTRUMENTS_EXTRA", "gradient_to_p", "kspace_to_profile",
           "positive_scalar", "provenance_json", "read_number_list", "read_positions",
           "require"]

#: The pip extra that installs the instrument libraries.
INSTRUMENTS_EXTRA = 'pip install "granmri[instruments]"'

#: Gradient units of a gradient list and their factor to T/m ("%" and "fraction" are
#: relative to g_max; "s/m" means the list already holds p).
GRADIENT_UNITS = {"T/m": 1.0, "mT/m": 1e-3, "G/cm": 1e-2, "%": None, "fraction": None,
                  "s/m": None}


def require(module: str, what: str):
    """Import ``module`` or raise a one-line InputError naming the extra to install."""
    try:
        return importlib.import_module(module)
    except ImportError:
        raise InputError("dependency", f"{module} not installed",
                         f"{INSTRUMENTS_EXTRA} to read {what}") from None


def kspace_to_profile(kspace: np.ndarray, centre: float | None = None) -> np.ndarray:
    """Profiles of readouts along the last axis (module convention).

    Parameters
    ----------
    kspace : ndarray, complex, shape (..., N)
        Readout samples; sample ``centre`` (fractional allowed, e.g. a digital-filter group
        delay) is k = 0 (default N // 2).
    centre : float, optional
        Index of the echo centre.

    Returns
    -------
    ndarray, complex128, shape (..., N)
        rho_n at x_n = (n - N // 2) FOV / N.

    Notes
    -----
    An echo centre c other than N // 2 multiplies the centred profile by
    exp(2 pi i (c - N // 2) x / FOV) (shift theorem); it is divided out.
    """
    n = kspace.shape[-1]
    shifted = np.fft.ifftshift(kspace, axes=-1)
    profile = np.fft.fftshift(np.fft.ifft(shifted, axis=-1), axes=-1)
    if centre is not None and centre != n // 2:
        ramp = np.exp(-2j * np.pi * (centre - n // 2) * (np.arange(n) - n // 2) / n)
        profile = profile * ramp
    return profile


def read_positions(n: int, fov: float, offset: float = 0.0) -> np.ndarray:
    """Voxel centres x_n = offset + (n - N // 2) FOV / N, m (length ``n``)."""
    return offset + (np.arange(n) - n // 2) * (fov / n)


def gradient_to_p(values: np.ndarray, units: str, *, g_max: float | None,
                  delta: float | None, Delta: float | None, field: str,
                  src: str) -> tuple[np.ndarray, np.ndarray | None]:
    """p (s/m) and gradient (T/m, None when the list is p) of a signed gradient list.

    Raises
    ------
    FileFormatError
        Naming ``field`` (or ``delta``/``Delta``/g_max) when a needed value is missing.
    """
    if units not in GRADIENT_UNITS:
        raise InputError("grad_units", units, "one of " + ", ".join(GRADIENT_UNITS))
    values = np.asarray(values, dtype=np.float64)
    if units == "s/m":
        return values.copy(), None
    if units in ("%", "fraction"):
        if g_max is None:
            raise FileFormatError(field, f"gradients in {units} of g_max",
                                  "a known g_max (PVM_GradCalConst or --gmax-mT-per-m)", src)
        gradient = values * (g_max / 100.0 if units == "%" else g_max)
    else:
        gradient = values * GRADIENT_UNITS[units]
    for name, value in (("delta", delta), ("Delta", Delta)):
        if value is None:
            raise FileFormatError(name, "missing", f"the gradient pulse {name} (a named "
                                  f"parameter or --{name}-ms) to turn {field} into p", src)
    return GAMMA_PROTON * gradient * delta * Delta, gradient


def positive_scalar(name: str, value: Any, src: str, scale: float = 1.0) -> float:
    """``value`` (a number, or an array whose entries are all equal) times ``scale``."""
    arr = np.atleast_1d(np.asarray(value))
    try:
        arr = arr.astype(np.float64)
    except (TypeError, ValueError):
        raise FileFormatError(name, _raw(value), "a number", src) from None
    if arr.size == 0 or not np.all(arr == arr.flat[0]) or not math.isfinite(arr.flat[0]) \
            or arr.flat[0] <= 0:
        raise FileFormatError(name, _raw(value), "one finite positive number", src)
    return float(arr.flat[0]) * scale


def _raw(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return " ".join(str(v) for v in value.ravel()[:8]) + (" ..." if value.size > 8 else "")
    return str(value)


def provenance_json(entries: dict[str, Any]) -> str:
    """JSON text of ``{parameter: raw value}`` (arrays as lists), for a signal attribute."""
    def plain(value):
        if isinstance(value, np.ndarray):
            return plain(value.tolist())
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        if isinstance(value, (np.integer, np.floating)):
            return value.item()
        if isinstance(value, (int, float, str, bool)) or value is None:
            return value
        return str(value)
    return json.dumps({k: plain(v) for k, v in entries.items()}, sort_keys=True)


def read_number_list(path: Path, name: str, src: str) -> np.ndarray:
    """Numbers of a text list (one or more per line; ``#`` starts a comment)."""
    values = []
    for lineno, line in enumerate(path.read_text(errors="replace").splitlines(), 1):
        text = line.split("#", 1)[0].strip()
        if not text:
            continue
        try:
            values.extend(float(v) for v in text.replace(",", " ").split())
        except ValueError:
            raise FileFormatError(name, text, f"numbers, one per line (line {lineno})",
                                  src) from None
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0 or not np.all(np.isfinite(arr)):
        raise FileFormatError(name, f"{arr.size} values", "finite numbers, one per line", src)
    return arr


def finish_signal(profile: np.ndarray, p: np.ndarray, position: np.ndarray, attrs: dict,
                  src: str):
    """The imported :class:`~granmri_core.formats.hdf5.PFGSignal` (n_voxel, n_p) of a reader.

    Records the gradient implied by the largest |p| (``implied_g_max_T_per_m``, a cross-check
    of delta and Delta) and reports a signal the file format cannot hold as a FileFormatError
    of the source (attribute errors stay InputErrors: they name the import option).
    """
    from .hdf5 import PFGSignal

    if attrs.get("delta_s") and attrs.get("Delta_s") and np.any(p != 0):
        attrs["implied_g_max_T_per_m"] = float(
            np.max(np.abs(p)) / (GAMMA_PROTON * attrs["delta_s"] * attrs["Delta_s"]))
    try:
        return PFGSignal(signal=np.ascontiguousarray(profile.T), p=p, position=position,
                         attrs=attrs)
    except InputError as err:
        if err.field.startswith("attrs."):
            raise
        raise FileFormatError(err.field, err.value, err.expected, source=src) from None
