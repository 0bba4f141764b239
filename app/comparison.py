"""Comparison view: which DEM scene matches the experiment (``granmri compare`` in the page).

- :class:`ComparisonState` - the choices (experiment signal, DEM scenes, noise model, seed),
  the run and its result. Parameters only; the class uses no Panel, so tests drive it
  headless.
  :meth:`ComparisonState.run` calls :func:`granmri_core.compare` - the code path of
  ``granmri compare`` - and keeps the frozen :class:`~granmri_core.compare.Comparison` it
  returns; the score table, profiles and normalised residuals shown are read from it
  unchanged (display units only), so the ranking shown is the core's.
- :class:`ComparisonView` - the Panel viewer: pickers, a run button with a progress
  indicator (the run is in a worker thread; the core's ``report`` hook says which scene and
  step run: "scene 2/4 d044_U17_mu01: simulating"), a Cancel button (the core's ``cancel``
  hook: the run stops before its next step, the previous result stays shown), the profiles
  of every scene overlaid on the experiment, the score table and the residual panel.

Scenes are the trajectory files of the served folders; a folder holding exactly one
trajectory file is offered as that folder (the bundled ``example_experiments/d060_U41_mu05``
...), so the scene carries the folder's name, as with ``granmri compare FOLDER``. Every
scene is also offered as a synthetic experiment (:func:`synthetic_experiment`: its
trajectories through the paper ROI), since the bundled experiments record the annulus ROI,
which the bundled *trimmed* trajectories cannot be simulated with (the core says so in one
line if tried).
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import h5py
import holoviews as hv
import numpy as np
import pandas as pd
import panel as pn
import param

from granmri_core.errors import GranmriError, InputError
from granmri_core.formats import hdf5 as gio

from .data import FileCatalog
from .state import EXAMPLE_DIR
from .tasks import Cancelled

__all__ = [
    "QUANTITY_LABELS",
    "SCORE_COLUMNS",
    "SAME_PROCESSING",
    "TRIMMED_NOTE",
    "BUNDLED_SCENES",
    "SYNTHETIC",
    "SYNTHETIC_STEP",
    "synthetic_experiment",
    "ComparisonState",
    "ComparisonView",
    "profile_element",
    "residual_element",
]

#: Quantity (key of :data:`granmri_core.compare.QUANTITIES`) -> (axis label, display unit).
QUANTITY_LABELS: dict[str, tuple[str, str]] = {
    "velocity": ("mean velocity", "mm/s"),
    "variance": ("apparent variance κ₂", "mm²/s²"),
    "kurtosis": ("excess kurtosis κ₄/κ₂²", "1"),
    "omega2": ("⟨ω²⟩", "rad²/s²"),
}
#: Columns of :meth:`ComparisonState.score_table` (rank order, one row per scene).
SCORE_COLUMNS = ("rank", "scene", "total χ²/dof") + tuple(
    f"{QUANTITY_LABELS[q][0]}: {part}" for q in QUANTITY_LABELS
    for part in ("χ²/dof", "dof", "|z| > 3σ"))
#: What the page says about how both sides are treated.
SAME_PROCESSING = ("Each scene is simulated like the experiment (its p values, gradient "
                   "waveform, voxels and ROI) and both sides are processed the same way "
                   "(`granmri process` defaults, identical settings); with noise \"match\" the "
                   "simulation also gets the experiment's SNR.")
#: The bundled scenes, the generating one first (:meth:`ComparisonState.choose_bundled`).
BUNDLED_SCENES = ("d060_U41_mu05", "d044_U17_mu01", "d060_U41_mu05_mur005",
                  "d060_U41_mu05_mur050")
#: Prefix of the experiment choices made from a scene (:func:`synthetic_experiment`).
SYNTHETIC = "synthetic from "
#: Why the synthetic experiments are offered.
TRIMMED_NOTE = ("Trimmed trajectory files (the bundled scenes) can only be simulated through "
                "the paper ROI; the bundled experiments record the annulus ROI, so compare "
                "them through \"synthetic from …\": the scene's trajectories through the paper "
                "ROI, 0–3 mm, SNR 150.")
_SLOT_MIN_PX = 320
#: Step text of the synthetic experiment's simulation (before the core's own steps).
SYNTHETIC_STEP = "synthetic experiment: simulating {} through the paper ROI"
#: Small legends that mute a scene on click (the profiles fill the panel).
_LEGEND = {"click_policy": "mute", "label_text_font_size": "7.5pt",
           "background_fill_alpha": 0.6, "spacing": 0, "padding": 4, "glyph_height": 12,
           "label_height": 12}
_SCENE_COLORS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b",
                 "#e377c2", "#bcbd22", "#17becf", "#7f7f7f")


def _h5_kind(path: Path) -> str | None:
    """``granmri_kind`` of an HDF5 file (None: unreadable or not granmri's)."""
    try:
        with h5py.File(path, "r") as h5:
            return gio._py(h5.attrs.get("granmri_kind"))
    except (OSError, ValueError, TypeError):
        return None


def synthetic_experiment(trajectory_file, *, n_voxel: int = 24, snr: float = 150.0,
                         rng=7) -> gio.PFGSignal:
    """A synthetic experiment of a scene: its trajectories through the paper ROI.

    The recipe of ``tests/test_compare.py`` and the README's walk-through: the first
    ``n_voxel`` voxels of the paper ROI (127 µm, from the inner wall: 0-3 mm for 24), bipolar
    gradients delta 1 ms, Delta 3 ms, 32 steps to 0.34 T/m, case "both", complex noise at
    ``snr``. The bundled experiments record the annulus ROI, which the bundled *trimmed*
    trajectories cannot be simulated with; this gives the view something to compare there.
    """
    import dataclasses

    from granmri_core.geometry.roi import make_roi, particle_z_range
    from granmri_core.simulation.sequence import Sequence
    from granmri_core.simulation.simulate import simulate

    traj = gio.read_trajectories(trajectory_file)
    roi = make_roi(traj.geometry, "paper", 127e-6, z_range=particle_z_range(traj.position))
    roi = dataclasses.replace(roi, edges=roi.edges[: n_voxel + 1])
    seq = Sequence.bipolar(delta=1e-3, Delta=3e-3, g_max=0.34, n_steps=32)
    exp = simulate(traj, seq, case="both", roi=roi, snr=snr, rng=rng, progress=False)
    exp.attrs.update(source="experiment", description=(
        f"synthetic experiment: {Path(trajectory_file).parent.name} through the paper ROI, "
        f"{n_voxel} voxels, SNR {snr:g}"))
    if traj.geometry.kind == "couette":  # the cell it was "measured" in
        exp.attrs.update(inner_radius_m=traj.geometry.inner_radius,
                         outer_radius_m=traj.geometry.outer_radius)
    exp.attrs.pop("case", None)
    return exp


class ComparisonState(param.Parameterized):
    """Choices, run and result of one comparison (no Panel).

    Parameters
    ----------
    catalog : FileCatalog
        The served files (the session store's ``catalog``).
    public : callable, optional
        Turns a message into one without the server's private paths (the store's
        ``public``); default: unchanged.
    """

    experiment = param.Selector(default=None, objects=[], allow_None=True,
                                label="Experiment signal")
    scenes = param.ListSelector(default=[], objects=[], label="DEM scenes")
    noise = param.Selector(default="match", objects=["match", "none"],
                           label="Noise of the simulations")
    seed = param.Integer(default=1, bounds=(0, None), label="Noise seed")

    result = param.Parameter(default=None, doc="The last granmri_core.compare Comparison.")
    error = param.String(default="", doc="Why the last run failed (one line; empty: none).")
    message = param.String(default="")
    busy = param.Boolean(default=False, doc="A comparison is running.")
    revision = param.Integer(default=0, doc="Bumped when a result or error is published.")

    def __init__(self, catalog: FileCatalog, public: Callable[[str], str] | None = None,
                 **params):
        super().__init__(**params)
        self.catalog = catalog
        self.public = public or str
        self._scene_files: dict[str, str] = {}  # scene key -> trajectory file key
        self._result_message = ""  # what was said of the result shown (kept over a cancel)
        self.refresh()

    # ---------------------------------------------------------------- choices
    def refresh(self) -> None:
        """Re-scan the served files: signal files as experiments, trajectory files as scenes."""
        signals, trajs = [], []
        for key in self.catalog.keys():
            if Path(key).suffix.lower() not in (".h5", ".hdf5"):
                continue
            try:
                kind = _h5_kind(self.catalog.resolve(key))
            except GranmriError:
                continue
            if kind == gio.SIGNAL_KIND:
                signals.append(key)
            elif kind == gio.TRAJECTORY_KIND:
                trajs.append(key)
        per_folder: dict[str, list[str]] = {}
        for key in trajs:
            per_folder.setdefault(key.rsplit("/", 1)[0] if "/" in key else "", []).append(key)
        scenes: dict[str, str] = {}
        for folder, keys in per_folder.items():
            if folder and len(keys) == 1 and "/" in folder:  # a scene folder
                scenes[folder] = keys[0]
            else:
                scenes.update({k: k for k in keys})
        self._scene_files = scenes
        # experiments first: files named like one, then the other signals
        signals.sort(key=lambda k: (Path(k).stem != "experiment", k))
        signals += [SYNTHETIC + k for k in scenes]
        self.param.experiment.objects = signals
        if self.experiment not in signals:
            self.experiment = signals[0] if signals else None
        self.param.scenes.objects = list(scenes)
        self.scenes = [s for s in self.scenes if s in scenes]
        if not signals or not scenes:
            self.message = ("Nothing to compare: the served folders need a signal file "
                            f"({len(signals)} found) and trajectory files ({len(scenes)} found).")

    def choose_bundled(self) -> bool:
        """The bundled examples' first choice: the synthetic d060 experiment against every
        bundled scene (their experiments record the annulus ROI, which the trimmed trajectories
        cannot be simulated with). False if the bundled scenes are not served."""
        label = next((k for k, root in self.catalog.roots.items()
                      if root == EXAMPLE_DIR.resolve()), None)
        scenes = [f"{label}/{name}" for name in BUNDLED_SCENES]
        if label is None or not all(k in self._scene_files for k in scenes):
            return False
        self.param.update(experiment=SYNTHETIC + scenes[0], scenes=scenes)
        return True

    def request(self) -> dict[str, Any]:
        """The arguments of :func:`granmri_core.compare` for the current choices.

        Raises
        ------
        InputError
            No experiment or no scene chosen, or a key not served.
        """
        if self.experiment is None:
            raise InputError("experiment", None, "a served signal file")
        if not self.scenes:
            raise InputError("scenes", "none chosen", "one or more DEM scenes")
        scenes = []
        for key in self.scenes:
            if key not in self._scene_files:
                raise InputError("scene", key, "a served trajectory file or scene folder")
            path = self.catalog.resolve(self._scene_files[key])
            scenes.append(path.parent if key != self._scene_files[key] else path)
        out = {"scenes": scenes, "noise": self.noise, "rng": int(self.seed), "progress": False}
        exp = self.experiment
        if exp.startswith(SYNTHETIC) and exp[len(SYNTHETIC):] in self._scene_files:
            out["synthetic_from"] = self.catalog.resolve(self._scene_files[exp[len(SYNTHETIC):]])
        else:
            out["experiment"] = self.catalog.resolve(exp)
        return out

    # ---------------------------------------------------------------- run
    @staticmethod
    def compute(request: dict[str, Any], cancel=None, report=None):
        """:func:`granmri_core.compare` of a :meth:`request` (pure: safe in a worker thread).

        Parameters
        ----------
        request : dict
            A :meth:`request`.
        cancel : threading.Event, optional
            Checked before the synthetic experiment's simulation and, by the core, before
            every step of every scene; once set, :class:`~granmri_core.errors.Cancelled`
            (``app.tasks.Cancelled``) is raised there and nothing is returned.
        report : callable, optional
            ``report(done, total, text)`` of :func:`granmri_core.compare` (called in the
            worker thread); the synthetic experiment's step comes first as
            ``(0, 0, SYNTHETIC_STEP)``: its total is not known yet.
        """
        from granmri_core.compare import compare

        def check():
            if cancel is not None and cancel.is_set():
                raise Cancelled("comparison")

        request = dict(request)
        source = request.pop("synthetic_from", None)
        check()
        if source is not None:
            if report is not None:
                report(0, 0, SYNTHETIC_STEP.format(Path(source).parent.name))
            request["experiment"] = synthetic_experiment(source)
        return compare(**request, cancel=cancel, report=report)

    def publish(self, result=None, error: BaseException | None = None,
                elapsed_s: float | None = None) -> None:
        """Show a result, or a failure as one line (the core's message, private paths hidden)."""
        if error is not None:
            text = str(error) if isinstance(error, GranmriError) else (
                f"{type(error).__name__}: {error}")
            text = " ".join(self.public(text).split())  # one line
            self._result_message = ""
            self.param.update(result=None, error=f"Comparison failed: {text}", message="")
        else:
            took = "" if elapsed_s is None else f" in {elapsed_s:.1f} s"
            self._result_message = (
                f"Compared {len(result.scenes)} scene(s) with {self.experiment}{took}; "
                f"best: {result.best.name}.")
            self.param.update(result=result, error="", message=self._result_message)
        self.revision += 1

    def publish_cancelled(self, before: str = "", note: str = "") -> None:
        """Say that a run was cancelled; the previous result (if any) stays shown.

        Parameters
        ----------
        before : str
            The step it stopped before (the core's last report: the core reports a step,
            then checks the cancel), if known.
        note : str
            Said after it (how long it took to stop).
        """
        where = f" before {before}" if before else ""
        kept = (f" Still shown: the previous result. {self._result_message}"
                if self.result is not None else " No result.")
        self.param.update(error="", message=f"**Comparison cancelled**{where}"
                                            f"{' (' + note + ')' if note else ''}.{kept}")
        self.revision += 1

    def run(self, cancel=None, report=None) -> bool:
        """Compare now (blocking); the result, the error or the cancel is published.

        ``cancel`` and ``report``: those of :meth:`compute`. True on success.
        """
        t0 = time.perf_counter()
        last = [""]

        def remember(done, total, text):
            last[0] = text
            if report is not None:
                report(done, total, text)

        self.busy = True
        try:
            result = self.compute(self.request(), cancel, remember)
        except Cancelled:
            self.publish_cancelled(last[0])
            return False
        except GranmriError as err:
            self.publish(error=err)
            return False
        finally:
            self.busy = False
        self.publish(result, elapsed_s=time.perf_counter() - t0)
        return True

    # ---------------------------------------------------------------- what is shown
    def quantities(self) -> list[str]:
        """The quantities scored for at least one scene, in the core's order."""
        from granmri_core.compare import QUANTITIES

        r = self.result
        return [] if r is None else [q for q in QUANTITIES
                                     if any(q in s.scores for s in r.scenes)]

    def ranked(self, quantity: str) -> bool:
        """Whether a quantity enters the ranking (⟨ω²⟩ only with an independent input)."""
        r = self.result
        return r is not None and quantity in r.settings.get("ranked_quantities", ())

    def score_table(self) -> pd.DataFrame:
        """One row per scene in the core's rank order (:data:`SCORE_COLUMNS`)."""
        rows = []
        for s in () if self.result is None else self.result.scenes:
            row = {"rank": s.rank, "scene": s.name, "total χ²/dof": s.total_chi2_dof}
            for q, (label, _) in QUANTITY_LABELS.items():
                sc = s.scores.get(q)
                row[f"{label}: χ²/dof"] = math.nan if sc is None else sc.chi2_dof
                row[f"{label}: dof"] = 0 if sc is None else sc.dof
                row[f"{label}: |z| > 3σ"] = 0 if sc is None else sc.n_outliers
            rows.append(row)
        frame = pd.DataFrame(rows, columns=list(SCORE_COLUMNS))
        return frame.astype({"rank": int}) if len(frame) else frame

    def profiles(self, quantity: str) -> list[dict[str, Any]]:
        """Per scene (rank order): position (mm), experiment and simulation values and errors
        in display units, z, and whether the voxel was scored."""
        from granmri_core.compare import QUANTITIES
        from granmri_core.units import MM

        out = []
        r = self.result
        if r is None or quantity not in QUANTITIES:
            return out
        factor = QUANTITIES[quantity][2]
        x = np.asarray(r.position) / MM
        for s in r.scenes:
            if quantity not in s.residuals:
                continue
            res = s.residuals[quantity]
            out.append({"scene": s.name, "rank": s.rank, "x": x,
                        "experiment": res["experiment"] * factor,
                        "experiment_err": res["experiment_err"] * factor,
                        "simulation": res["simulation"] * factor,
                        "simulation_err": res["simulation_err"] * factor,
                        "z": np.where(res["valid"], res["z"], np.nan),
                        "valid": np.asarray(res["valid"], dtype=bool),
                        "chi2_dof": s.scores[quantity].chi2_dof})
        return out

    def title(self, quantity: str) -> str:
        """Panel title: which quantity, and how the two sides were treated."""
        label = QUANTITY_LABELS[quantity][0]
        if quantity != "omega2":
            return f"{label} (both sides processed alike)"
        if self.ranked(quantity):
            return f"{label} (ranked: independent translational input)"
        return f"{label} (not ranked: the scene's own DEM translation)"


# --------------------------------------------------------------------------- elements
def _scene_color(k: int) -> str:
    return _SCENE_COLORS[k % len(_SCENE_COLORS)]


def _finite(a) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    return np.where(np.isfinite(a), a, 0.0)


def _robust_range(arrays) -> tuple[float, float] | None:
    vals = np.concatenate([np.asarray(a, dtype=np.float64).ravel() for a in arrays]) \
        if arrays else np.array([])
    vals = vals[np.isfinite(vals)]
    if not vals.size:
        return None
    lo, hi = float(vals.min()), float(vals.max())
    pad = 0.15 * (hi - lo) if hi > lo else max(abs(hi), 1.0) * 0.1
    return lo - pad, hi + pad


def profile_element(state: ComparisonState, quantity: str):
    """The scenes' simulated profiles (line + error band) over the experiment (markers)."""
    label, unit = QUANTITY_LABELS[quantity]
    xdim = hv.Dimension("position_mm", label="distance from inner wall", unit="mm")
    ydim = hv.Dimension(quantity, label=label, unit=None if unit == "1" else unit)
    layers = []
    data = state.profiles(quantity)
    # one experiment for velocity, κ₂, kurtosis (identical for every scene); for ⟨ω²⟩ it is
    # decomposed with each scene's translational part, so each scene has its own
    per_scene_exp = quantity == "omega2" and not state.ranked(quantity)
    for k, d in enumerate(data):
        color = _scene_color(k)
        x, sim, err = d["x"], d["simulation"], _finite(d["simulation_err"])
        name = f"{d['rank']}. {d['scene']} (χ²/dof {d['chi2_dof']:.3g})"
        layers.append(hv.Area((x, sim - err, sim + err), xdim, [ydim, "upper"],
                              label=name).opts(color=color, alpha=0.2, line_alpha=0,
                                               muted_alpha=0.02))
        layers.append(hv.Curve((x, sim), xdim, ydim, label=name).opts(
            color=color, line_width=2, tools=["hover"], muted_alpha=0.05))
        if per_scene_exp or k == 0:
            ok = np.isfinite(d["experiment"])
            e_label = (f"experiment (with {d['scene']}'s translation)" if per_scene_exp
                       else "experiment")
            xe, ye, ee = x[ok], d["experiment"][ok], _finite(d["experiment_err"][ok])
            e_color = color if per_scene_exp else "#222222"
            # error bars as Segments, a glyph the legend mutes with its markers
            layers.append(hv.Segments((xe, ye - ee, xe, ye + ee),
                                      [xdim, ydim, "position_end_mm", "value_end"],
                                      label=e_label).opts(color=e_color, line_width=1,
                                                          muted_alpha=0.05))
            layers.append(hv.Scatter((xe, ye), xdim, ydim, label=e_label).opts(
                color=e_color, size=5, marker="circle", tools=["hover"], muted_alpha=0.05))
    layers.insert(0, hv.Curve([], xdim, ydim))  # first: it names the axes
    ylim = _robust_range([a for d in data for a in (d["experiment"], d["simulation"])])
    overlay = hv.Overlay(layers).opts(
        title=state.title(quantity) if data else (
            f"{label}: not scored" if state.result is not None else label),
        responsive=True, min_width=320, height=300, show_grid=True, legend_position="top_left",
        fontscale=0.85, legend_opts=_LEGEND,
        **({"ylim": ylim} if ylim else {}))
    return overlay


def residual_element(state: ComparisonState, quantity: str):
    """Normalised residuals z = (exp − sim)/√(σ_exp² + σ_sim²) per scene, ±3σ band."""
    from granmri_core.compare import OUTLIER_SIGMA

    label = QUANTITY_LABELS[quantity][0]
    xdim = hv.Dimension("position_mm", label="distance from inner wall", unit="mm")
    zdim = hv.Dimension("z", label="(exp − sim) / √(σ_exp² + σ_sim²)")
    layers = [hv.Curve([], xdim, zdim),  # first: it names the axes
              hv.HSpan(-OUTLIER_SIGMA, OUTLIER_SIGMA).opts(color="#dddddd", alpha=0.6),
              hv.HLine(0).opts(color="black", line_width=0.8)]
    zmax = 4.0
    for k, d in enumerate(state.profiles(quantity)):
        color = _scene_color(k)
        name = f"{d['rank']}. {d['scene']}"
        layers.append(hv.Curve((d["x"], d["z"]), xdim, zdim, label=name).opts(
            color=color, line_width=1))
        layers.append(hv.Scatter((d["x"], d["z"]), xdim, zdim, label=name).opts(
            color=color, size=4, tools=["hover"]))
        if np.isfinite(d["z"]).any():
            zmax = max(zmax, float(np.nanmax(np.abs(d["z"]))))
    zmax = min(zmax, 50.0) * 1.1
    return hv.Overlay(layers).opts(
        title=f"normalised residuals of {label} (grey: ±{OUTLIER_SIGMA:g}σ)",
        responsive=True, min_width=320, height=300, show_grid=True, ylim=(-zmax, zmax),
        legend_position="top_left", fontscale=0.85, legend_opts=_LEGEND)


#: What :class:`ComparisonView` has drawn before its first draw (None is "no result").
_UNDRAWN = object()


def _drop(future) -> None:
    """Done callback of an abandoned comparison: its outcome is not wanted."""
    if not future.cancelled():
        future.exception()


# --------------------------------------------------------------------------- view
class ComparisonView(pn.viewable.Viewer):
    """Pickers, run button and progress, profiles, score table and residual panel."""

    state = param.ClassSelector(class_=ComparisonState)
    quantity = param.Selector(default="velocity", objects=list(QUANTITY_LABELS),
                              label="Residuals of")
    #: Seconds after Cancel that the page waits for the worker to stop (a step longer than
    #: that ends in the background and its outcome is dropped).
    cancel_grace_s = 10.0
    #: Seconds between two looks at the worker (progress text, cancel).
    poll_s = 0.25

    def __init__(self, **params):
        super().__init__(**params)
        st = self.state
        wide = dict(sizing_mode="stretch_width")
        self.experiment = pn.widgets.Select.from_param(st.param.experiment, **wide)
        self.scenes = pn.widgets.MultiSelect.from_param(st.param.scenes, size=6, **wide)
        self.noise = pn.widgets.RadioButtonGroup.from_param(st.param.noise)
        self.seed = pn.widgets.IntInput.from_param(st.param.seed, width=100)
        # Compare, Rescan and Cancel fit the 300 px column in one row (with their margins)
        self.run_button = pn.widgets.Button(label="Compare", color="primary", width=100)
        self.rescan_button = pn.widgets.Button(label="Rescan", width=80)
        self.run_button.on_click(self._run)
        self.cancel_button = pn.widgets.Button(label="Cancel", color="warning", width=80,
                                               visible=False)
        self.cancel_button.on_click(self._cancel)
        self._cancel_event: threading.Event | None = None
        self._cancelled_at: float | None = None  # perf_counter() of the Cancel click
        self._report: tuple[int, int, str] = (0, 0, "")  # the core's last report
        self._worker = None  # the concurrent.futures.Future of the last run
        self.last_cancel_s: float | None = None  # Cancel -> worker stopped, last cancel
        self.rescan_button.on_click(lambda e: st.refresh())
        self.progress = pn.indicators.Progress(value=-1, active=False, visible=False,
                                               sizing_mode="stretch_width", max=100)
        self.progress_text = pn.pane.Str("", visible=False)
        self.status = pn.pane.Alert("", alert_type="danger", visible=False,
                                    css_classes=["granmri-error"], **wide)
        self.info = pn.pane.Markdown("", **wide)
        self.table = pn.pane.DataFrame(pd.DataFrame(), index=False, float_format="{:.3g}".format,
                                       **wide)
        slot = dict(sizing_mode="stretch_width", min_width=_SLOT_MIN_PX)
        # one pane per quantity, kept and updated in place; linked_axes=False: the panels
        # share the position dimension but not their ranges
        # always visible: a plot first drawn hidden keeps a zero size in Bokeh
        self.profile_panes = {q: pn.pane.HoloViews(profile_element(st, q), linked_axes=False,
                                                   **slot)
                              for q in QUANTITY_LABELS}
        panes = list(self.profile_panes.values())
        self.profile_box = pn.Column(*(pn.Row(*panes[i:i + 2], sizing_mode="stretch_width")
                                       for i in range(0, len(panes), 2)),
                                     sizing_mode="stretch_width")
        self.residual_pane = pn.pane.HoloViews(residual_element(st, self.quantity),
                                               linked_axes=False, sizing_mode="stretch_width")
        self.quantity_widget = pn.widgets.RadioButtonGroup.from_param(self.param.quantity)
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="granmri-compare")
        self._pending = False
        st.param.watch(self._schedule, ["revision"])
        self.param.watch(self._on_quantity, ["quantity"])
        self._drawn: Any = _UNDRAWN  # the result the table and plots show
        self._on_revision()

    def close(self) -> None:
        """Stop the worker thread; a running comparison stops before its next step."""
        if self._cancel_event is not None:
            self._cancel_event.set()
        self._executor.shutdown(wait=False, cancel_futures=True)

    async def _run(self, event=None) -> None:
        """Run the comparison in a worker thread; the bar and the text show the core's last
        report (which scene and step, steps done of all) and the elapsed time."""
        st = self.state
        if st.busy:
            return
        try:
            request = st.request()
        except GranmriError as err:
            st.publish(error=err)
            return
        st.busy = True
        self.run_button.disabled = True
        self.progress.param.update(visible=True, active=True, value=-1)
        self.progress_text.visible = True
        t0 = time.perf_counter()
        cancel = self._cancel_event = threading.Event()
        self._cancelled_at = None
        # the worker only replaces this tuple (atomic); this loop shows it, so no widget is
        # touched from the worker thread
        self._report = (0, 0, f"starting: {len(request['scenes'])} scene(s)")

        def report(done: int, total: int, text: str) -> None:
            self._report = (done, total, text)

        self.cancel_button.param.update(visible=True, disabled=False)
        worker = self._executor.submit(st.compute, request, cancel, report)
        self._worker = worker
        future = asyncio.wrap_future(worker)
        result = error = None
        stopped = None  # seconds from Cancel to the worker stopping (None: not seen)
        try:
            while not future.done():
                if cancel.is_set() and \
                        time.perf_counter() - self._cancelled_at > self.cancel_grace_s:
                    # a step longer than the grace: the page is free now, the worker stops
                    # before its next step and its outcome is dropped
                    worker.add_done_callback(_drop)
                    raise Cancelled("comparison")
                self._show_progress(time.perf_counter() - t0, cancel.is_set())
                await asyncio.wait({future}, timeout=self.poll_s)
            if cancel.is_set():
                stopped = time.perf_counter() - self._cancelled_at
            result = future.result()
        except Exception as err:  # noqa: BLE001 - any failure must reach the page
            error = err
        finally:
            st.busy = False
            self._cancel_event = None
            self.run_button.disabled = False
            self.cancel_button.visible = False
            self.progress.param.update(visible=False, active=False)
            self.progress_text.visible = False
        if isinstance(error, Cancelled) or (cancel.is_set() and error is None):
            # a cancel during the last step that the core still honoured raises; one that
            # came after its last check leaves a result that was not wanted any more
            self.last_cancel_s = stopped
            st.publish_cancelled(self._report[2], note=(
                f"stopped {stopped:.1f} s after Cancel" if stopped is not None else
                "the step running ends in the background"))
            return
        st.publish(result, error, elapsed_s=time.perf_counter() - t0)

    def _show_progress(self, elapsed_s: float, cancelling: bool) -> None:
        done, total, text = self._report
        self.progress.value = int(round(100 * done / total)) if total else -1
        steps = f" (step {min(done + 1, total)} of {total})" if total else ""
        self.progress_text.object = (
            f"Cancelling: the step running ({text}) finishes first … {elapsed_s:.0f} s"
            if cancelling else f"Comparing: {text}{steps} … {elapsed_s:.0f} s")

    def _cancel(self, event=None) -> None:
        """Stop the running comparison before its next step (the core's ``cancel`` hook)."""
        if self._cancel_event is not None and not self._cancel_event.is_set():
            self._cancelled_at = time.perf_counter()
            self._cancel_event.set()
            self.cancel_button.disabled = True

    def _schedule(self, *events) -> None:
        """Redraw now (headless) or once on the next tick, all models in one message (served:
        a HoloViews pane changed from inside a running callback is not redrawn otherwise)."""
        doc = pn.state.curdoc
        if doc is None or doc.session_context is None:
            self._on_revision()
        elif not self._pending:
            self._pending = True

            def later():
                self._pending = False
                with pn.io.hold(doc):
                    self._on_revision()
            doc.add_next_tick_callback(later)

    def _on_quantity(self, *events) -> None:
        self.residual_pane.object = residual_element(self.state, self.quantity)

    def _on_revision(self, *events) -> None:
        st = self.state
        self.status.object = st.error
        self.status.visible = bool(st.error)
        qs = st.quantities()
        self.info.object = (st.message + "\n\n" if st.message else "") + SAME_PROCESSING + (
            " Scenes are ranked by the total χ²/dof of "
            + ", ".join(QUANTITY_LABELS[q][0] for q in qs if st.ranked(q)) + "; "
            "|z| > 3σ counts the voxels disagreeing beyond 3σ." if qs else "")
        if st.result is self._drawn:
            # the same result (a cancel, a failed request): its table and plots stay as they
            # are - rebuilding the five plots took ~10 s in the served page on a busy machine
            return
        self._drawn = st.result
        self.table.object = st.score_table()
        for q, pane in self.profile_panes.items():
            pane.object = profile_element(st, q)
        if qs:
            self.param.quantity.objects = qs
            if self.quantity not in qs:
                self.quantity = qs[0]
                return  # _on_quantity redraws the residuals
        self.residual_pane.object = residual_element(st, self.quantity)

    def __panel__(self):
        return pn.Column(
            pn.pane.Markdown("### Compare DEM scenes with the experiment"),
            pn.Row(pn.Column(self.experiment, self.scenes, sizing_mode="stretch_width"),
                   pn.Column(self.noise, self.seed,
                             pn.Row(self.run_button, self.rescan_button, self.cancel_button),
                             width=300),
                   sizing_mode="stretch_width"),
            pn.pane.Markdown(TRIMMED_NOTE, styles={"font-size": "85%", "color": "#555"},
                             sizing_mode="stretch_width"),
            self.progress, self.progress_text, self.status, self.info,
            pn.pane.Markdown("#### Scores (rank order: the core's ranking)"), self.table,
            pn.pane.Markdown("#### Profiles: experiment (markers) and each scene's simulation "
                             "(line, band = its error)"),
            self.profile_box,
            pn.Row(pn.pane.Markdown("#### Normalised residuals"), self.quantity_widget),
            self.residual_pane,
            sizing_mode="stretch_width",
        )
