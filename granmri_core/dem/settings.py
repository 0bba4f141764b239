"""Typed settings of a direct average: one frozen record passed from the entry points to the plan.

:func:`~granmri_core.dem.average.average` and :func:`granmri_core.scale.average_file` keep
their keyword signatures and build an :class:`AverageOptions` once (the thin keyword wrappers
over it, as lmfit's models wrap its lineshapes); :func:`~granmri_core.dem.average.plan_average`
and :func:`granmri_core.scale.run_average` take the record instead of re-listing the options.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .._validate import number
from ..errors import InputError
from ..formats.hdf5 import Geometry
from ..geometry.roi import DEFAULT_VOXEL_SIZE, QUADRATURE_TOL, ROI, make_roi
from ..simulation.rotation import OMEGA_MODELS
from ..simulation.sequence import Sequence
from .spin import SPIN_WEIGHTS

__all__ = ["AverageOptions"]


@dataclass(frozen=True)
class AverageOptions:
    """Settings of one direct average (SI units), as the keywords of
    :func:`~granmri_core.dem.average.average` (see there for their meaning).

    Building a record does not validate it; :meth:`checked` does (once: a checked record
    remembers it, and :func:`~granmri_core.dem.average.plan_average` checks every record it is
    given). Derive variants with :func:`dataclasses.replace`.

    Attributes
    ----------
    roi : {"paper", "annulus", "box"} or ROI or None
    voxel_size : float
        m (ignored when ``roi`` is an ROI).
    include_fixed : bool
    z_center, height : float or None
        m.
    tol : float
        Volume-fraction quadrature tolerance, in (0, 0.01).
    sequence : Sequence or None
        Default :meth:`Sequence.bipolar` (then short samples fall back to whole-sample windows).
    omega_model : {"mean", "left"}
    spin_weights : {"volume", "sphere"}
    """

    roi: str | ROI | None = None
    voxel_size: float = DEFAULT_VOXEL_SIZE
    include_fixed: bool = False
    z_center: float | None = None
    height: float | None = None
    tol: float = QUADRATURE_TOL
    sequence: Sequence | None = None
    omega_model: str = "mean"
    spin_weights: str = "volume"
    # set by checked(): the record is immutable, so it stays valid
    _valid: bool = field(default=False, init=False, repr=False, compare=False)

    def checked(self) -> AverageOptions:
        """This record, validated (the checks that need no data; see :meth:`region`).

        Raises
        ------
        InputError
            On a bad setting.
        """
        if self._valid:
            return self
        check_tol(self.tol)
        if self.sequence is not None and not isinstance(self.sequence, Sequence):
            raise InputError("sequence", type(self.sequence).__name__,
                             "a granmri_core Sequence or None")
        if self.omega_model not in OMEGA_MODELS:
            raise InputError("omega_model", self.omega_model, f"one of {OMEGA_MODELS}")
        if self.spin_weights not in SPIN_WEIGHTS:
            raise InputError("spin_weights", self.spin_weights, f"one of {SPIN_WEIGHTS}")
        object.__setattr__(self, "_valid", True)
        return self

    @property
    def resolved_sequence(self) -> Sequence:
        """``sequence``, or the default :meth:`Sequence.bipolar`."""
        return Sequence.bipolar() if self.sequence is None else self.sequence

    def region(self, geometry: Geometry, z_range: tuple[float, float]) -> ROI:
        """The ROI of ``geometry``: ``roi`` checked against it, or built (``z_range``: extent of
        the particle centres along z, m, whose middle is the default paper-bar centre).

        Raises
        ------
        InputError
            An ROI of another geometry, a bad ROI kind or voxel size.
        """
        if isinstance(self.roi, ROI):
            if self.roi.geometry != geometry:
                raise InputError("roi", self.roi.geometry,
                                 f"an ROI of the trajectories' geometry {geometry}")
            return self.roi
        return make_roi(geometry, self.roi, self.voxel_size, z_center=self.z_center,
                        z_range=z_range)


def check_tol(tol) -> None:
    """Volume-fraction quadrature tolerance in (0, 0.01)."""
    expected = "a quadrature tolerance in (0, 0.01)"
    if number("tol", tol, positive=True, expected=expected) >= 1e-2:
        raise InputError("tol", tol, expected)
