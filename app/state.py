"""State and computation of the granmri dashboard (headless: no Panel import).

:class:`AppState` holds one session's loaded data sets and fit settings
(window, model, particle radius, translational reference), re-fits every
signal with :func:`granmri_core.processing.process.process` - the code path of
``granmri process`` - whenever a setting changes, and serves the arrays the
plots show in display units (mm, mm/s, mm^2/s^2, rad^2/s^2, s/m). Tests drive
it without a browser; :mod:`app.views` only turns it into widgets and
HoloViews elements.

The processing, simulation and averaging cores are reached only through the
narrow adapters :func:`compute_profile`, :func:`simulate_cases` and
:func:`average_trajectories` (imported lazily), so a missing or failing core
shows up as a message in the page, never as a dead dashboard.
"""

from __future__ import annotations

import math
import os
import shutil
import tempfile
import threading
import time
import weakref
from collections import OrderedDict
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import param

from granmri_core.errors import GranmriError, InputError
from granmri_core.examples import bundled_examples
from granmri_core.formats import hdf5 as gio

from .data import (
    CASE_ROLES,
    DEFAULT_MAX_UPLOAD_BYTES,
    PROFILE_COLUMNS,
    DataSet,
    FileCatalog,
    load_dataset,
    safe_name,
    save_upload,
    signal_role,
)

__all__ = [
    "EXAMPLE_DIR",
    "MODELS",
    "FIT_ON",
    "NO_REFERENCE",
    "SIM_CASES",
    "AppState",
    "compute_profile",
    "simulate_cases",
    "average_trajectories",
    "profile_csv_bytes",
]

#: The bundled example experiments (``granmri serve`` without arguments).
EXAMPLE_DIR = bundled_examples()
MODELS = ("gaussian", "parabola", "rotation")
FIT_ON = ("real", "magnitude")
NO_REFERENCE = "none"
SIM_CASES = ("translation", "rotation", "both")
_CACHE_SIZE = 64
_FINE_POINTS = 241

Progress = Callable[[float, str], None]


# --------------------------------------------------------------------------- adapters
def compute_profile(signal: gio.PFGSignal, *, p_max: float | None, model: str,
                    radius: float | None, translational=None, fit_on: str = "real"):
    """Fit one signal with :func:`granmri_core.processing.process.process`.

    Parameters
    ----------
    signal : PFGSignal
    p_max : float or None
        Fit window |p| <= p_max, s/m (``None``: the core's automatic window).
    model : {"gaussian", "parabola", "rotation"}
    radius : float or None
        Particle radius, m (``None``: the file's, if any).
    translational : TranslationalProfile or PFGSignal, optional
        Independent translational reference for the rotational decomposition.
    fit_on : {"real", "magnitude"}

    Returns
    -------
    granmri_core.processing.process.Profile
    """
    from granmri_core.processing.process import process

    return process(signal, p_max=p_max, model=model, radius=radius,
                        translational=translational, fit_on=fit_on)


def simulate_cases(trajectories, cases: Iterable[str] = SIM_CASES,
                   **options) -> dict[str, gio.PFGSignal]:
    """Simulated acquisition of loaded trajectories: case name -> PFGSignal.

    All three cases come from one pass (``simulate(case="all")``) when all are wanted.
    """
    from granmri_core.simulation.simulate import simulate

    cases = list(cases)
    if sorted(cases) == sorted(SIM_CASES):
        out = simulate(trajectories, case="all", progress=False, **options)
        return {c: out[c] for c in cases}
    return {c: simulate(trajectories, case=c, progress=False, **options) for c in cases}


def average_trajectories(trajectories, **options) -> pd.DataFrame:
    """DEM direct averages as a table in CSV units (``position_mm``, ...).

    ``trajectories`` may be a trajectory file path: the core then reads it in
    chunks of samples instead of loading it whole.
    """
    from granmri_core.dem.average import average

    out = average(trajectories, progress=False, **options)
    if hasattr(out, "to_dataframe"):
        out = out.to_dataframe()
    if not isinstance(out, pd.DataFrame) or "position_mm" not in out.columns:
        raise InputError("average result", type(out).__name__, "a table with position_mm")
    return out


def profile_csv_bytes(profile) -> bytes:
    """Exactly the CSV bytes ``Profile.to_csv`` writes (what ``granmri process -o`` writes)."""
    with tempfile.TemporaryDirectory(prefix="granmri-export-") as tmp:
        path = Path(tmp) / "profile.csv"
        profile.to_csv(path)
        return path.read_bytes()


# --------------------------------------------------------------------------- state
class AppState(param.Parameterized):
    """Loaded data sets, fit settings and fitted profiles of one dashboard session.

    Every signal data set is fitted with the same settings (experiment and
    simulated cases compared like with like, as in the paper); changing a
    setting re-fits them all at once. Fits are cached per data set and
    settings, so returning to earlier settings is free.

    Parameters
    ----------
    paths : iterable of path-like, optional
        Served folders and files (default: :data:`EXAMPLE_DIR` if it exists).
    max_upload_bytes : int
        Upload size cap.
    upload_dir : path-like, optional
        Where uploads are stored (default: a private temporary folder).
    """

    file = param.Selector(default=None, objects=[], allow_None=True, label="Served file")
    dataset = param.Selector(default=None, objects=[], allow_None=True, label="Data set shown")
    auto_window = param.Boolean(default=True, label="Automatic window (p_max scan plateau)")
    p_max = param.Number(default=100.0, bounds=(0.0, 400.0), step=1.0,
                         label="Fit window |p| ≤ p_max (s/m)")
    model = param.Selector(default="gaussian", objects=list(MODELS), label="Model")
    fit_on = param.Selector(default="real", objects=list(FIT_ON), label="Fit on")
    radius_mm = param.Number(default=0.22, bounds=(0.0, 10.0), inclusive_bounds=(False, True),
                             step=0.01, label="Particle radius R (mm)")
    translational = param.Selector(default=NO_REFERENCE, objects=[NO_REFERENCE],
                                   label="Translational reference (for ⟨ω²⟩)")
    voxel = param.Integer(default=0, bounds=(0, 1), label="Voxel")

    results = param.Dict(default={}, doc="Signal data set name -> fitted Profile.")
    fit_errors = param.Dict(default={}, doc="Data set name -> why its fit failed.")
    revision = param.Integer(default=0, doc="Bumped after every re-fit.")
    message = param.String(default="", doc="Last information message.")
    error = param.String(default="", doc="Last error message (empty: none).")
    busy = param.Boolean(default=False, doc="A simulation or average is running.")
    progress = param.Number(default=0.0, bounds=(0.0, 1.0))
    progress_text = param.String(default="")
    last_update_s = param.Number(default=0.0, doc="Wall time of the last re-fit, s.")

    def __init__(self, paths: Iterable[str | os.PathLike] | None = None, *,
                 max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES,
                 upload_dir: str | os.PathLike | None = None, **params):
        super().__init__(**params)
        paths = list(paths or [])
        self.catalog = FileCatalog(paths or ([EXAMPLE_DIR] if EXAMPLE_DIR.is_dir() else []))
        self.max_upload_bytes = int(max_upload_bytes)
        self._cleanup = None
        if upload_dir is None:  # private folder, removed with the session (or at exit)
            upload_dir = tempfile.mkdtemp(prefix="granmri-uploads-")
            self._cleanup = weakref.finalize(self, shutil.rmtree, upload_dir, ignore_errors=True)
        self.upload_dir = Path(upload_dir)
        self.datasets: OrderedDict[str, DataSet] = OrderedDict()
        self._cache: OrderedDict[tuple, Any] = OrderedDict()
        self._lock = threading.RLock()
        self._syncing = False
        self._hold_refit = False
        self.param.watch(self._on_settings, ["auto_window", "p_max", "model", "fit_on",
                                             "radius_mm", "translational"])
        self.param.watch(self._on_dataset, ["dataset"])
        self.refresh_files()

    # ---------------------------------------------------------------- files
    def refresh_files(self) -> list[str]:
        """Re-scan the served folders; say so if there is nothing to load."""
        keys = self.catalog.keys()
        self.param.file.objects = list(keys)  # param may extend the list it gets
        if self.file not in keys:
            self.file = keys[0] if keys else None
        if not keys:
            self.message = (f"No data files (.h5, .hdf5, .csv) in the served folders "
                            f"({self.catalog.description}). Upload a file, or run "
                            "`granmri serve FILE_OR_FOLDER ...`.")
        return keys

    def load_file(self, key: str | None = None) -> DataSet | None:
        """Load a served file by key (default: the selected one); errors go to :attr:`error`."""
        key = self.file if key is None else key
        if key is None:
            self.error = "No served file selected."
            return None
        return self._guarded(lambda: self.add(load_dataset(self.catalog.resolve(key),
                                                           name=Path(key).stem)),
                             f"Cannot load {key}")

    def upload(self, filename: str, data: bytes | str) -> DataSet | None:
        """Validate, store and load an uploaded file; a bad file only sets :attr:`error`."""
        def work():
            path = save_upload(filename, data, self.upload_dir, max_bytes=self.max_upload_bytes)
            try:
                return self.add(load_dataset(path, name=Path(str(filename)).stem))
            except GranmriError:
                path.unlink(missing_ok=True)
                raise
        return self._guarded(work, f"Upload of {Path(str(filename)).name!r} refused")

    def _guarded(self, func: Callable[[], Any], what: str):
        try:
            result = func()
        except GranmriError as err:
            self.error = f"{what}: {err}"
            return None
        self.error = ""
        return result

    # ---------------------------------------------------------------- data sets
    def add(self, ds: DataSet, *, refit: bool = True) -> DataSet:
        """Add a data set (renamed ``name (2)``... if the name is taken)."""
        with self._lock:
            base, n = ds.name, 2
            while ds.name in self.datasets:
                ds.name, n = f"{base} ({n})", n + 1
            self.datasets[ds.name] = ds
            self._hold_refit = True  # one re-fit at the end, not one per synced parameter
            try:
                self._sync_objects()
                if ds.kind == "signal" and ds.role == "experiment" \
                        and self._role(self.dataset) != "experiment":
                    self.dataset = ds.name
            finally:
                self._hold_refit = False
            if refit:
                self.refit()
            self.message = f"Loaded {ds.name} ({ds.kind}, {ds.role})."
        return ds

    def remove(self, name: str) -> None:
        """Forget a data set."""
        with self._lock:
            self.datasets.pop(name, None)
            self._hold_refit = True
            try:
                self._sync_objects()
            finally:
                self._hold_refit = False
            self.refit()

    def _role(self, name: str | None) -> str | None:
        ds = self.datasets.get(name) if name else None
        return ds.role if ds else None

    def names(self, kind: str) -> list[str]:
        """Names of the loaded data sets of one kind ("signal", "trajectories", "profile")."""
        return [n for n, d in self.datasets.items() if d.kind == kind]

    def reference_names(self) -> list[str]:
        """Possible translational references: profiles with a variance, case-1 signals."""
        out = [n for n, d in self.datasets.items() if d.kind == "profile"
               and "variance_mm2_per_s2" in d.frame.columns]
        return out + [n for n, d in self.datasets.items()
                      if d.kind == "signal" and d.role == CASE_ROLES["translation"]]

    def _sync_objects(self) -> None:
        self._syncing = True
        try:
            signals = self.names("signal")
            self.param.dataset.objects = list(signals)
            refs = [NO_REFERENCE, *self.reference_names()]
            self.param.translational.objects = list(refs)
            if self.translational not in refs:
                self.translational = NO_REFERENCE
        finally:
            self._syncing = False
        if self.dataset not in signals:
            self.dataset = signals[0] if signals else None

    def _on_dataset(self, event) -> None:
        ds = self.datasets.get(event.new) if event.new else None
        self._syncing = True
        try:
            if ds is None:  # a slider needs start < end
                self.param.voxel.bounds = (0, 1)
                self.voxel = 0
                return
            sig = ds.signal
            top = float(np.max(np.abs(sig.p)))
            step = _nice_step(top)
            self.param.p_max.bounds = (0.0, math.ceil(top / step) * step)
            self.param.p_max.step = step
            if not 0 < self.p_max <= top:
                self.p_max = round(top / 3.0 / step) * step
            self.param.voxel.bounds = (0, max(sig.n_voxel - 1, 1))
            if event.old is None or self.voxel >= sig.n_voxel:
                self.voxel = _most_attenuated(sig)
            if ds.radius_m:
                self.radius_mm = ds.radius_m * 1e3
        finally:
            self._syncing = False
        if not self._hold_refit:
            self.refit()

    # ---------------------------------------------------------------- fitting
    def _on_settings(self, *events) -> None:
        if self._syncing:
            return
        if any(e.name == "p_max" for e in events) and self.auto_window:
            # Moving the window slider means "use this window".
            self._syncing = True
            try:
                self.auto_window = False
            finally:
                self._syncing = False
        self.refit()

    def settings(self) -> dict[str, Any]:
        """The core's keyword arguments for the current settings (SI units).

        The radius is passed only where it matters (rotation model or a
        reference), so a radius change does not re-fit translation-only fits.
        """
        needs_radius = self.model == "rotation" or self.translational != NO_REFERENCE
        return {"p_max": None if self.auto_window else float(self.p_max),
                "model": self.model, "fit_on": self.fit_on,
                "radius": self.radius_mm * 1e-3 if needs_radius else None}

    def reference_for(self, name: str):
        """The translational reference given to the core for data set ``name`` (or None).

        Applied to signals that carry both motions (experiment, case 3, unlabelled
        simulations); not to case 1 (no rotation to isolate) nor case 2 (no
        translation to remove: its apparent variance is rotational, Eq. 14).
        """
        ref = self.datasets.get(self.translational)
        target = self.datasets.get(name)
        if ref is None or ref.name == name or (target is not None and target.role in (
                CASE_ROLES["translation"], CASE_ROLES["rotation"])):
            return None
        if ref.kind == "signal":
            return ref.signal
        from granmri_core.processing.decompose import TranslationalProfile

        frame = ref.frame.dropna(subset=["position_mm", "variance_mm2_per_s2"])
        err = frame.get("variance_err_mm2_per_s2")
        return TranslationalProfile(
            position=frame["position_mm"].to_numpy() * 1e-3,
            variance=frame["variance_mm2_per_s2"].to_numpy() * 1e-6,
            variance_err=None if err is None else err.fillna(0.0).to_numpy() * 1e-6,
            source=ref.name)

    def profile(self, name: str):
        """The fitted profile of signal data set ``name`` under the current settings (cached)."""
        ds = self.datasets[name]
        settings = self.settings()
        ref = self.datasets.get(self.translational)
        ref_key = None if self.reference_for(name) is None else (ref.name, ref.version)
        key = (ds.version, tuple(sorted(settings.items())), ref_key)
        with self._lock:
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
        prof = compute_profile(ds.signal, translational=self.reference_for(name), **settings)
        with self._lock:
            self._cache[key] = prof
            while len(self._cache) > _CACHE_SIZE:
                self._cache.popitem(last=False)
        return prof

    def refit(self) -> None:
        """Fit every signal data set with the current settings; publish :attr:`results`."""
        start = time.perf_counter()
        results, errors = {}, {}
        for name in self.names("signal"):
            try:
                results[name] = self.profile(name)
            except (GranmriError, ValueError) as err:
                errors[name] = str(err)
            except ImportError as err:
                errors[name] = f"processing core unavailable ({err})"
        self.last_update_s = time.perf_counter() - start
        self.param.update(results=results, fit_errors=errors, revision=self.revision + 1)
        if errors:
            self.error = "Fit failed: " + "; ".join(f"{n}: {e}" for n, e in errors.items())
        elif self.error.startswith("Fit failed: "):
            self.error = ""

    # ---------------------------------------------------------------- trajectories
    def simulate_products(self, name: str, progress: Progress | None = None,
                          cases: Iterable[str] = SIM_CASES, **options) -> list[DataSet]:
        """Simulated signals (cases 1-3) of a trajectory data set.

        Pure computation (safe in a worker thread): returns the new data sets
        without adding them. ``progress(fraction, text)`` is called between
        steps; ``fraction`` is ``None`` while the core runs (indeterminate).
        """
        ds = self.datasets[name]
        report = progress or (lambda f, t: None)
        report(0.0, f"reading {ds.name}")
        traj = gio.read_trajectories(ds.path)
        report(None, f"simulating {len(list(cases))} case(s) of {ds.name} "
                     f"({traj.n_sample} samples x {traj.n_particle} particles)")
        signals = simulate_cases(traj, cases, **options)
        report(1.0, "simulation done")
        return [DataSet(name=f"{ds.name} {CASE_ROLES.get(c, c)}", kind="signal",
                        role=signal_role(sig), signal=sig) for c, sig in signals.items()]

    def average_products(self, name: str, progress: Progress | None = None,
                         **options) -> list[DataSet]:
        """DEM direct averages of a trajectory data set (pure computation, see above)."""
        ds = self.datasets[name]
        report = progress or (lambda f, t: None)
        report(None, f"averaging {ds.name} ({ds.info['n_sample']} samples x "
                     f"{ds.info['n_particle']} particles)")
        frame = average_trajectories(ds.path, **options)
        report(1.0, "averaging done")
        return [DataSet(name=f"{ds.name} DEM average", kind="profile", role="DEM average",
                        frame=frame)]

    def add_products(self, products: Iterable[DataSet]) -> None:
        """Add computed data sets and re-fit once."""
        products = list(products)
        for item in products:
            self.add(item, refit=False)
        self.refit()
        self.message = f"Added {', '.join(p.name for p in products)}."

    def run_products(self, what: str, name: str, **options) -> list[DataSet]:
        """``what`` = "simulate" or "average": compute and add, errors to :attr:`error`."""
        func = self.simulate_products if what == "simulate" else self.average_products
        self.busy = True
        try:
            products = func(name, progress=self.report, **options)
        except (GranmriError, ImportError) as err:
            self.error = f"{what.capitalize()} of {name} failed: {err}"
            return []
        finally:
            self.busy = False
        self.add_products(products)
        return products

    def report(self, fraction: float | None, text: str) -> None:
        """Progress callback: :attr:`progress` (unchanged if ``fraction`` is None), text."""
        if fraction is None:
            self.progress_text = text
        else:
            self.param.update(progress=float(min(max(fraction, 0.0), 1.0)), progress_text=text)

    # ---------------------------------------------------------------- plot data
    def current(self):
        """(DataSet, Profile or None) of the data set shown, or (None, None)."""
        ds = self.datasets.get(self.dataset) if self.dataset else None
        return (ds, self.results.get(ds.name)) if ds is not None else (None, None)

    def heatmap(self) -> dict[str, np.ndarray] | None:
        """|S/S0| of the data set shown: ``p`` (s/m, sorted), ``position_mm``, ``magnitude``."""
        ds, prof = self.current()
        if ds is None:
            return None
        p, norm = _normalised(ds, prof)
        return {"p": p, "position_mm": ds.signal.position * 1e3, "magnitude": np.abs(norm)}

    def voxel_data(self) -> dict[str, Any] | None:
        """The selected voxel against p: data, fitted model, window, phase and velocity line."""
        ds, prof = self.current()
        if ds is None:
            return None
        i = min(self.voxel, ds.signal.n_voxel - 1)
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
            out["real"] = np.real(norm[i] * np.exp(-1j * v * p)) if np.isfinite(v) \
                else out["real"]
        out["phase"] = np.asarray(prof.phase_unwrapped[i], dtype=np.float64)
        out["phase_line"] = v * p
        fine = np.linspace(p.min(), p.max(), _FINE_POINTS)
        out.update(fit_p=fine, fit_y=_model_curve(prof, i, fine),
                   p_max=float(prof.p_max[i]), velocity_mm_per_s=v * 1e3,
                   variance_mm2_per_s2=float(prof.variance[i]) * 1e6, flag=str(prof.flag[i]))
        return out

    def scan_data(self) -> dict[str, Any] | None:
        """Fitted variance against p_max for the selected voxel (the paper's Figs. 7, 9)."""
        ds, prof = self.current()
        if ds is None or prof is None:
            return None
        i = min(self.voxel, ds.signal.n_voxel - 1)
        return {"p_max_grid": np.asarray(prof.scan_p_max, dtype=np.float64),
                "variance_mm2_per_s2": np.asarray(prof.scan_variance[i]) * 1e6,
                "variance_err_mm2_per_s2": np.asarray(prof.scan_variance_err[i]) * 1e6,
                "p_max": float(prof.p_max[i]),
                "reference_mm2_per_s2": self._dem_variance_at(ds.signal.position[i])}

    def _dem_variance_at(self, position_m: float) -> float:
        """First DEM average's variance at a position, mm^2/s^2 (NaN if none covers it)."""
        for ds in self.datasets.values():
            if ds.role == "DEM average" and "variance_mm2_per_s2" in ds.frame.columns:
                f = ds.frame.dropna(subset=["variance_mm2_per_s2"]).sort_values("position_mm")
                if len(f):
                    return float(np.interp(position_m * 1e3, f["position_mm"],
                                           f["variance_mm2_per_s2"], left=np.nan, right=np.nan))
        return math.nan

    def profile_table(self) -> pd.DataFrame:
        """Every profile to overlay, long format, CSV units.

        Columns ``dataset``, ``role`` and :data:`app.data.PROFILE_COLUMNS`
        (NaN where a data set has no such quantity), data sets in load order.
        A case-2 (rotation only) signal's apparent variance is all rotational, so
        its <omega^2> column is V / (0.4 R^2) (Eq. 14) with the current radius.
        """
        parts = []
        for name, ds in self.datasets.items():
            if ds.kind == "signal" and name in self.results:
                frame = self.results[name].to_dataframe()
            elif ds.kind == "profile":
                frame = ds.frame
            else:
                continue
            part = pd.DataFrame({c: (frame[c].to_numpy(dtype=np.float64) if c in frame.columns
                                     else np.full(len(frame), np.nan)) for c in PROFILE_COLUMNS})
            omega = part["omega_variance_rad2_per_s2"]
            if ds.role == CASE_ROLES["rotation"] and omega.isna().all():
                scale = 0.4 * (self.radius_mm * 1e-3) ** 2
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

    # ---------------------------------------------------------------- export
    def export_csv(self) -> bytes:
        """CSV of the shown data set's current fit (byte for byte ``granmri process``'s)."""
        ds, prof = self.current()
        if prof is None:
            raise InputError("export", self.dataset, "a successfully fitted signal data set")
        return profile_csv_bytes(prof)

    def export_name(self, suffix: str) -> str:
        """File name for an export of the shown data set."""
        return f"{safe_name(self.dataset or 'granmri')}_profile{suffix}"

    def describe_settings(self) -> str:
        """One line: model, window, fit target, radius, reference."""
        s = self.settings()
        window = "auto" if s["p_max"] is None else f"|p| ≤ {s['p_max']:g} s/m"
        radius = f", R = {self.radius_mm:g} mm" if s["radius"] else ""
        ref = f", reference {self.translational}" if self.translational != NO_REFERENCE else ""
        return f"model {s['model']}, window {window}, fit on {s['fit_on']}{radius}{ref}"

    def close(self) -> None:
        """Remove the private upload folder (if this state created it)."""
        if self._cleanup is not None:
            self._cleanup()


# --------------------------------------------------------------------------- helpers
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


def _most_attenuated(sig: gio.PFGSignal) -> int:
    """Voxel whose |S| at the largest |p| is smallest relative to its smallest-|p| value.

    The high-shear region the paper inspects (its Fig. 10b); a cheap first choice
    before any fit.
    """
    absp = np.abs(sig.p)
    lo, hi = np.argmin(absp), np.argmax(absp)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.abs(sig.signal[:, hi]) / np.abs(sig.signal[:, lo])
    ratio = np.where(np.isfinite(ratio) & (np.abs(sig.signal[:, lo]) > 0), ratio, np.inf)
    return int(np.argmin(ratio)) if np.isfinite(ratio).any() else sig.n_voxel // 2


def _nice_step(x: float) -> float:
    """A slider step about 1/100 of ``x``, a power of ten."""
    if x <= 0 or not math.isfinite(x):
        return 1.0
    return 10.0 ** math.floor(math.log10(x) - 2)
