"""The user's choices in one dashboard session (parameters only: no Panel, no I/O, no data).

- :class:`FitSettings` - how *one* signal data set is fitted: window, model,
  fit target, particle radius, translational reference. Every signal data set
  has its own instance (``SessionState.fits``), so switching the data set shown
  changes no other data set's numbers.
- :class:`SessionState` - which served file is picked, which data set is shown
  (and its :class:`FitSettings` as :attr:`SessionState.fit`), the selected
  voxel, and the status texts the page shows.

The data these choices act on - served files, uploads, loaded data sets, fits -
live in :class:`app.store.DataStore`; the views (:mod:`app.views`) make their
widgets from these parameters.
"""

from __future__ import annotations

from typing import Any

import param

from granmri_core.errors import InputError
from granmri_core.examples import bundled_examples
from granmri_core.formats.mrd import COUNTERS

__all__ = [
    "EXAMPLE_DIR",
    "MODELS",
    "FIT_ON",
    "NO_REFERENCE",
    "FIT_PARAMETERS",
    "LOG_COLUMNS",
    "SHARED_FIT_PARAMETERS",
    "FitSettings",
    "InstrumentOptions",
    "SimulateOptions",
    "OWN_ACQUISITION",
    "GRAD_UNITS",
    "MRD_COUNTERS",
    "SessionState",
]

#: The bundled example experiments (``granmri serve`` without arguments).
EXAMPLE_DIR = bundled_examples()
#: Fit models offered; the first (the core's default, the cumulant estimator) is the default.
MODELS = ("cumulant", "gaussian", "parabola", "rotation")
FIT_ON = ("real", "magnitude")
NO_REFERENCE = "none"
#: Profile columns whose panel follows :attr:`SessionState.log_y`.
LOG_COLUMNS = ("variance_mm2_per_s2", "omega_variance_rad2_per_s2")
#: The parameters of :class:`FitSettings` that change a fit.
FIT_PARAMETERS = ("auto_window", "p_max", "model", "fit_on", "radius_mm", "translational")
#: What "apply to all signals" copies: the analysis choices, not the sample's radius
#: nor the pairing with a reference.
SHARED_FIT_PARAMETERS = ("auto_window", "p_max", "model", "fit_on")


class FitSettings(param.Parameterized):
    """Fit settings of one signal data set (the core's keyword arguments, in display units).

    Notes
    -----
    Moving the window (``p_max``) means "use this window": it switches
    :attr:`auto_window` off. The radius is handed to the core only where it
    matters (rotation model or a reference), see :meth:`core_kwargs`.
    """

    auto_window = param.Boolean(default=True, label="Automatic window (p_max scan plateau)")
    p_max = param.Number(default=100.0, bounds=(0.0, 400.0), step=1.0,
                         label="Fit window |p| ≤ p_max (s/m)")
    model = param.Selector(default=MODELS[0], objects=list(MODELS), label="Model")
    fit_on = param.Selector(default="real", objects=list(FIT_ON), label="Fit on")
    radius_mm = param.Number(default=0.22, bounds=(0.0, 10.0), inclusive_bounds=(False, True),
                             step=0.01, label="Particle radius R (mm)")
    translational = param.Selector(default=NO_REFERENCE, objects=[NO_REFERENCE],
                                   label="Translational reference (for ⟨ω²⟩)")

    def __init__(self, **params):
        super().__init__(**params)
        #: True while :attr:`auto_window` is switched off because p_max was moved.
        self.moved_off_auto = False
        # Listeners that need auto_window and p_max consistent watch with a
        # precedence above 0 (app.store does), so they run after this one.
        # onlychanged=False: an explicit auto_window=True set with p_max wins.
        self.param.watch(self._window_moved, ["p_max", "auto_window"], onlychanged=False)

    def _window_moved(self, *events) -> None:
        moved = any(e.name == "p_max" and e.old != e.new for e in events)
        if moved and all(e.name != "auto_window" for e in events) and self.auto_window:
            self.moved_off_auto = True  # listeners: the new p_max is the user's
            try:
                self.auto_window = False
            finally:
                self.moved_off_auto = False

    def values(self) -> dict[str, Any]:
        """The fit parameters and their values (:data:`FIT_PARAMETERS`)."""
        return {name: getattr(self, name) for name in FIT_PARAMETERS}

    def core_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :func:`granmri_core.processing.process.process` (SI units).

        Returns
        -------
        dict
            ``p_max`` (s/m, ``None`` in automatic mode), ``model``, ``fit_on`` and
            ``radius`` (m, ``None`` unless the rotation model or a reference needs it).
        """
        needs_radius = self.model == "rotation" or self.translational != NO_REFERENCE
        return {"p_max": None if self.auto_window else float(self.p_max),
                "model": self.model, "fit_on": self.fit_on,
                "radius": self.radius_mm * 1e-3 if needs_radius else None}

    def describe(self) -> str:
        """One line: model, window, fit target, radius (if used), reference."""
        s = self.core_kwargs()
        window = "auto" if s["p_max"] is None else f"|p| ≤ {s['p_max']:g} s/m"
        radius = f", R = {self.radius_mm:.3g} mm" if s["radius"] else ""
        ref = f", reference {self.translational}" if self.translational != NO_REFERENCE else ""
        return f"model {s['model']}, window {window}, fit on {s['fit_on']}{radius}{ref}"


#: Units of a custom method's gradient list (:func:`granmri_core.formats.read_paravision`).
GRAD_UNITS = ("", "T/m", "mT/m", "G/cm", "%", "fraction", "s/m")
#: Encoding counters an ISMRMRD file may hold the gradient-step index in (the core's).
MRD_COUNTERS = tuple(COUNTERS)


class InstrumentOptions(param.Parameterized):
    """How to read an instrument scan folder (served or uploaded as a ``.zip``).

    The keyword arguments of the core's readers that the folder's own parameters may not
    settle (``granmri import-signal --grad-param ... --grad-units ... --delta-param ...
    --Delta-param ... --particle-radius-mm ...``); empty: the reader's default.
    """

    grad_param = param.String(default="", label="Gradient list parameter (custom method)")
    grad_units = param.Selector(default="", objects=list(GRAD_UNITS), label="Gradient units")
    delta_param = param.String(default="", label="δ parameter (ms)")
    Delta_param = param.String(default="", label="Δ parameter (ms)")
    radius_mm = param.Number(default=0.0, bounds=(0.0, 10.0), step=0.01,
                             label="Particle radius R (mm, 0: unknown)")
    mrd_counter = param.Selector(default="repetition", objects=list(MRD_COUNTERS),
                                 label="ISMRMRD: step index counter")
    mrd_p_user_float = param.Integer(default=0, bounds=(0, 7),
                                     label="ISMRMRD: p (s/m) in user_float[k], k")
    p_list = param.String(default="", label="ISMRMRD: p list (s/m, instead of the user float)",
                          doc="p of each gradient step in step order, separated by spaces or "
                              "commas (granmri import-signal --p-list).")

    def reader_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :func:`granmri_core.formats.lab_exports.read_lab_signal`
        for a scan folder (only those set)."""
        out = {k: getattr(self, k) for k in ("grad_param", "grad_units", "delta_param",
                                             "Delta_param")}
        return {k: v.strip() for k, v in out.items() if v and v.strip()}

    def mrd_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :func:`granmri_core.formats.mrd.read_mrd`: the counter and
        either the p list (when given) or the user float holding p.

        Raises
        ------
        InputError
            A p list entry that is not a number (the store shows it as the file's error).
        """
        out: dict[str, Any] = {"counter": self.mrd_counter}
        text = self.p_list.replace(",", " ").replace(";", " ").split()
        if text:
            try:
                out["p_list"] = [float(v) for v in text]
            except ValueError:
                bad = next(v for v in text if not _is_number(v))
                raise InputError("ISMRMRD p list", bad, "numbers in s/m, separated by "
                                 "spaces or commas") from None
        else:
            out["p_user_float"] = int(self.mrd_p_user_float)
        return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


#: The simulation's acquisition when none is chosen: the core's default sequence and ROI.
OWN_ACQUISITION = "core default (bipolar δ 1 ms, Δ 3.5 ms)"


class SimulateOptions(param.Parameterized):
    """How "Simulate cases 1–3" acquires: like a loaded signal (its p list, δ, Δ, voxel grid
    and ROI, :func:`granmri_core.simulation.like.acquisition_like`) or the core's default,
    and with which noise (SNR; 0: none)."""

    like = param.Selector(default=OWN_ACQUISITION, objects=[OWN_ACQUISITION],
                          label="Acquisition of the simulation")
    snr = param.Number(default=0.0, bounds=(0.0, 1e6), step=10.0,
                       label="SNR (S0 / noise σ per voxel; 0: no noise)")


class SessionState(param.Parameterized):
    """One session's choices and status texts; the data live in :class:`app.store.DataStore`.

    The store keeps :attr:`fits` (one :class:`FitSettings` per signal data set)
    and the parameters' ``objects``/``bounds`` in step with the loaded data.
    """

    file = param.Selector(default=None, objects=[], allow_None=True, label="Served file")
    dataset = param.Selector(default=None, objects=[], allow_None=True, label="Data set shown")
    fit = param.ClassSelector(class_=FitSettings, instantiate=False,
                              doc="Fit settings of the data set shown (an entry of fits).")
    fits = param.Dict(default={}, doc="Signal data set name -> its FitSettings.")
    instrument = param.ClassSelector(class_=InstrumentOptions, instantiate=False,
                                     doc="How to read an instrument scan folder.")
    simulate = param.ClassSelector(class_=SimulateOptions, instantiate=False,
                                   doc="Acquisition and noise of Simulate cases 1–3.")
    voxel = param.Integer(default=0, bounds=(0, 1), label="Voxel")
    log_y = param.Boolean(default=False, label="Log y axis (κ₂ and ⟨ω²⟩ profiles)",
                          doc="Variances span decades across the gap; non-positive values "
                              "are then not drawn.")

    message = param.String(default="", doc="Last information message.")
    error = param.String(default="", doc="Last error message (empty: none).")
    busy = param.Boolean(default=False, doc="A simulation or average is running.")
    progress = param.Number(default=0.0, bounds=(0.0, 1.0))
    progress_text = param.String(default="")

    def __init__(self, **params):
        params.setdefault("fit", FitSettings(name="no data set"))
        params.setdefault("instrument", InstrumentOptions(name="instrument"))
        params.setdefault("simulate", SimulateOptions(name="simulate"))
        super().__init__(**params)

    def report(self, fraction: float | None, text: str) -> None:
        """Progress callback: :attr:`progress` (unchanged if ``fraction`` is None), text."""
        if fraction is None:
            self.progress_text = text
        else:
            self.param.update(progress=float(min(max(fraction, 0.0), 1.0)), progress_text=text)
