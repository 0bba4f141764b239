"""Typed settings of :func:`granmri_core.process`: one frozen record passed to every stage.

:func:`~granmri_core.processing.process.process` validates its keyword arguments once into a
:class:`ProcessSettings` (the thin keyword wrapper over it, as lmfit's models wrap its
lineshapes); preparation, the window scan, the cumulant scan and the decomposition read fields
from it instead of re-listing options. Derived settings (the translation mode, the radius, the
noise degrees of freedom) are added with :func:`dataclasses.replace`.
"""

from __future__ import annotations

from dataclasses import dataclass

from .._validate import choice, number
from ..errors import InputError

__all__ = ["ProcessSettings", "V_MODES", "FIT_ON", "AMPLITUDES"]

#: How <u^2> enters a rotation-model fit: free (apparent total), zero (rotation-only signal),
#: joint (fitted with <omega^2>), prior (independent translational input).
V_MODES = ("free", "zero", "joint", "prior")
FIT_ON = ("real", "magnitude")
AMPLITUDES = ("free", "fixed")


@dataclass(frozen=True)
class ProcessSettings:
    """Validated settings of one :func:`~granmri_core.process` call (SI units).

    Attributes
    ----------
    model : str
        One of :data:`granmri_core.processing.process.MODELS`.
    p_max : float or None
        Fixed window half-width, s/m (None: automatic).
    fit_on, amplitude : str
        :data:`FIT_ON`, :data:`AMPLITUDES`.
    n_sigma, rel_tol : float
        Plateau rule of the batch-fit models.
    min_points, max_windows : int
        Window grid.
    min_snr, model_tol : float
        Point selection and the misfit / relative-shift tolerance.
    n_sigma_cumulant : float
        Truncation test of the cumulant model.
    truncation_pool : int
        Neighbourhood half-width (voxels) of the cumulant model's truncation error.
    homogeneous_translation : bool
        The joint fit's stated assumption.
    radius : float or None
        Particle radius, m.
    v_mode : str
        :data:`V_MODES`.
    noise_dof : int or None
        Degrees of freedom of an estimated noise (None: known noise).
    """

    model: str
    p_max: float | None = None
    fit_on: str = "real"
    amplitude: str = "free"
    n_sigma: float = 4.0
    rel_tol: float = 0.01
    min_points: int = 5
    max_windows: int = 16
    min_snr: float = 3.0
    model_tol: float = 1e-3
    n_sigma_cumulant: float = 3.0
    truncation_pool: int = 4
    homogeneous_translation: bool = False
    radius: float | None = None
    v_mode: str = "free"
    noise_dof: int | None = None

    @classmethod
    def checked(cls, models, *, model, p_max, fit_on, amplitude, n_sigma, rel_tol, min_points,
                max_windows, min_snr, model_tol, n_sigma_cumulant,
                homogeneous_translation, truncation_pool=4) -> ProcessSettings:
        """Validate the public keyword arguments (one rule each, :mod:`granmri_core._validate`)."""
        choice("model", model, models)
        choice("fit_on", fit_on, FIT_ON)
        choice("amplitude", amplitude, AMPLITUDES)
        p_max = number("p_max", p_max, positive=True, allow_none=True,
                       expected="a finite positive window half-width (s/m)")
        values = {name: number(name, value, minimum=0.0, expected="a finite number >= 0")
                  for name, value in (("n_sigma", n_sigma), ("rel_tol", rel_tol),
                                      ("min_snr", min_snr), ("model_tol", model_tol),
                                      ("n_sigma_cumulant", n_sigma_cumulant))}
        for name, value, lo in (("min_points", min_points, 3), ("max_windows", max_windows, 1),
                                ("truncation_pool", truncation_pool, 0)):
            values[name] = number(name, value, integer=True, minimum=lo,
                                  expected=f"an integer >= {lo}")
        if not isinstance(homogeneous_translation, bool):
            raise InputError("homogeneous_translation", homogeneous_translation, "True or False")
        return cls(model=model, p_max=None if p_max is None else float(p_max), fit_on=fit_on,
                   amplitude=amplitude, homogeneous_translation=homogeneous_translation,
                   **values)

