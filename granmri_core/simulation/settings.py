"""Typed settings of a simulation: one frozen record passed from the entry points to the plan.

:func:`~granmri_core.simulation.simulate.simulate` and :func:`granmri_core.scale.simulate_file`
keep their keyword signatures and build a :class:`SimulationOptions` once (the thin keyword
wrappers over it, as lmfit's models wrap its lineshapes);
:func:`~granmri_core.simulation.simulate.plan_simulation` and
:func:`granmri_core.scale.run_simulation` take the record instead of re-listing the options.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .._validate import choice, is_number, number
from ..errors import InputError
from ..formats.hdf5 import CASES, Geometry
from ..geometry.roi import DEFAULT_VOXEL_SIZE, ROI, make_roi
from .rotation import OMEGA_MODELS
from .sequence import Sequence
from .sphere import DEFAULT_QUAD_TOL, nodes_for

__all__ = ["SimulationOptions", "METHODS", "TIME_MODELS", "FACE_MODELS", "WEIGHT_MODELS",
           "DEFAULT_SATELLITES"]

METHODS = ("exact", "satellites")
TIME_MODELS = ("continuous", "paper")
FACE_MODELS = ("exact", "volume")
#: Weight of a sphere's signal: each sphere once (the paper's satellites), or by its volume.
WEIGHT_MODELS = ("sphere", "volume")
#: The paper's satellite count per sphere.
DEFAULT_SATELLITES = 3500


@dataclass(frozen=True)
class SimulationOptions:
    """Settings of one simulation (SI units), as the keywords of
    :func:`~granmri_core.simulation.simulate.simulate` (see there for their meaning).

    Building a record does not validate it; :meth:`checked` does (once: a checked record
    remembers it, and :func:`~granmri_core.simulation.simulate.plan_simulation` checks every
    record it is given). Derive variants with :func:`dataclasses.replace`.

    Attributes
    ----------
    sequence : Sequence or None
        Default :meth:`Sequence.bipolar`.
    case : {"both", "translation", "rotation", "all"}
    method : {"exact", "satellites"}
    n_satellites : int
    voxel_size : float
        m (ignored when ``roi`` is an ROI).
    roi : ROI or {"paper", "annulus", "box"} or None
    snr : float or None
    quad_nodes : int or None
    quad_tol : float
    omega_model : {"mean", "left"}
    time_model : {"continuous", "paper"}
    faces : {"exact", "volume"}
    weights : {"sphere", "volume"}
    store_samples : bool
    """

    sequence: Sequence | None = None
    case: str = "both"
    method: str = "exact"
    n_satellites: int = DEFAULT_SATELLITES
    voxel_size: float = DEFAULT_VOXEL_SIZE
    roi: ROI | str | None = None
    snr: float | None = None
    quad_nodes: int | None = None
    quad_tol: float = DEFAULT_QUAD_TOL
    omega_model: str = "mean"
    time_model: str = "continuous"
    faces: str = "exact"
    weights: str = "sphere"
    store_samples: bool = False
    # set by checked(): the record is immutable, so it stays valid
    _valid: bool = field(default=False, init=False, repr=False, compare=False)

    def checked(self) -> SimulationOptions:
        """This record, validated (the checks that need no data; see :meth:`region`).

        Raises
        ------
        InputError
            On a bad setting (one rule each, :mod:`granmri_core._validate`).
        """
        if self._valid:
            return self
        seq = self.resolved_sequence
        if not isinstance(seq, Sequence):
            raise InputError("sequence", type(seq).__name__, "a granmri_core.Sequence")
        choice("case", self.case, CASES + ("all",))
        choice("method", self.method, METHODS)
        choice("omega_model", self.omega_model, OMEGA_MODELS)
        choice("time_model", self.time_model, TIME_MODELS)
        choice("faces", self.faces, FACE_MODELS)
        if self.method == "satellites":
            number("n_satellites", self.n_satellites, positive=True, integer=True)
        even = "an even positive integer (None: automatic)"
        nodes = number("quad_nodes", self.quad_nodes, positive=True, integer=True,
                       allow_none=True, expected=even)
        if nodes is not None and nodes % 2:
            raise InputError("quad_nodes", self.quad_nodes, even)
        number("snr", self.snr, positive=True, allow_none=True,
               expected="a finite positive signal-to-noise ratio")
        choice("weights", self.weights, WEIGHT_MODELS)
        if not isinstance(self.store_samples, (bool, np.bool_)):
            raise InputError("store_samples", self.store_samples, "True or False")
        if self.weights == "volume" and self.method != "exact":
            raise InputError("weights", self.weights, "'sphere' with method='satellites' "
                             "('volume' needs the exact method)")
        nodes_for(0.0, self.quad_tol)  # validates quad_tol
        object.__setattr__(self, "_valid", True)
        return self

    @property
    def resolved_sequence(self) -> Sequence:
        """``sequence``, or the default :meth:`Sequence.bipolar`."""
        return Sequence.bipolar() if self.sequence is None else self.sequence

    @property
    def cases(self) -> tuple[str, ...]:
        """The cases simulated: all three for ``case="all"``."""
        return CASES if self.case == "all" else (self.case,)

    def region(self, geometry: Geometry, z_range) -> ROI:
        """The ROI of ``geometry`` (``roi`` checked against it, or built from ``voxel_size``).

        Parameters
        ----------
        geometry : Geometry
        z_range : (float, float) or callable returning one
            Extent of the particle centres along z, m (default paper-bar centre: its middle).
            Evaluated only when ``roi`` is not an ROI, where it is required.

        Raises
        ------
        InputError
            An ROI of another geometry, a bad ROI kind or voxel size.
        """
        roi, voxel_size = self.roi, self.voxel_size
        if isinstance(roi, ROI):
            if roi.geometry != geometry:
                raise InputError("roi", roi.kind, "an ROI built for the trajectories' geometry")
            return roi
        if roi is not None and not isinstance(roi, str):
            raise InputError("roi", roi, "an ROI, 'paper', 'annulus', 'box' or None")
        number("voxel_size", voxel_size, expected="a positive voxel size in m")
        z_range = z_range() if callable(z_range) else z_range
        if z_range is None or len(z_range) != 2 or not all(map(is_number, z_range)):
            raise InputError("z_range", z_range, "the particles' (min, max) z in m (or an ROI)")
        return make_roi(geometry, roi, float(voxel_size),
                        z_range=(float(z_range[0]), float(z_range[1])))
