"""The data of one dashboard session (headless: no Panel import).

:class:`DataStore` owns the served-file catalog, the private upload folder, the
loaded data sets and a cache of fits per data set and settings. It fits every
signal data set with :func:`granmri_core.processing.process.process` - the
code path of ``granmri process`` - under *that data set's*
:class:`~app.state.FitSettings`, re-fitting one data set when its settings
change, and serves the arrays the plots show in display units (mm, mm/s,
mm^2/s^2, rad^2/s^2, s/m). The user's choices are in
:class:`~app.state.SessionState` (:attr:`DataStore.state`); tests drive both
without a browser.

The processing, simulation and averaging cores are reached only through the
narrow adapters :func:`compute_profile`, :func:`simulate_cases` and
:func:`average_trajectories` (imported lazily), so a missing or failing core
shows up as a message in the page, never as a dead dashboard.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import math
import os
import re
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
from granmri_core.formats import hdf5 as gio

from . import plotdata
from .data import (
    CASE_ROLES,
    DEFAULT_MAX_UPLOAD_BYTES,
    DataSet,
    FileCatalog,
    is_mrd,
    load_dataset,
    safe_name,
    save_upload,
    scene_of,
    signal_role,
)
from .state import (
    EXAMPLE_DIR,
    FIT_PARAMETERS,
    NO_REFERENCE,
    OWN_ACQUISITION,
    SHARED_FIT_PARAMETERS,
    FitSettings,
    SessionState,
)

__all__ = [
    "SIM_CASES",
    "DataStore",
    "compute_profile",
    "simulate_cases",
    "average_trajectories",
    "profile_csv_bytes",
    "extract_scan_zip",
    "same_acquisition",
    "MAX_ZIP_MEMBERS",
]

SIM_CASES = ("translation", "rotation", "both")
_CACHE_SIZE = 64
#: Most files a zipped scan folder may hold (a ParaVision scan has a handful).
MAX_ZIP_MEMBERS = 500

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


# --------------------------------------------------------------------------- store
class DataStore(param.Parameterized):
    """Served files, uploads, loaded data sets and their fits for one session.

    Each signal data set is fitted with its own :class:`~app.state.FitSettings`
    (``state.fits[name]``); a change re-fits that data set only, and switching
    the data set shown re-fits nothing. Fits are cached per data set and
    settings, so returning to earlier settings is free. :attr:`revision` is
    bumped once per published change (the views' single trigger).

    Parameters
    ----------
    paths : iterable of path-like, optional
        Served folders and files (default: :data:`~app.state.EXAMPLE_DIR` if it exists).
    state : SessionState, optional
        The session's choices (default: a new one).
    max_upload_bytes : int
        Upload size cap.
    upload_dir : path-like, optional
        Where uploads are stored (default: a private temporary folder).
    """

    state = param.ClassSelector(class_=SessionState, instantiate=False)
    results = param.Dict(default={}, doc="Signal data set name -> fitted Profile.")
    fit_errors = param.Dict(default={}, doc="Data set name -> why its fit failed.")
    revision = param.Integer(default=0, doc="Bumped after every published change.")
    last_update_s = param.Number(default=0.0, doc="Wall time of the last re-fit, s.")

    def __init__(self, paths: Iterable[str | os.PathLike] | None = None, *,
                 state: SessionState | None = None,
                 max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES,
                 upload_dir: str | os.PathLike | None = None, **params):
        super().__init__(state=SessionState() if state is None else state, **params)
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
        self._fitted: dict[str, tuple] = {}  # name -> key of its published fit
        self._watchers: dict[str, Any] = {}
        self._uploads: dict[str, str | None] = {}  # data set name -> uploaded content digest
        self._lock = threading.RLock()
        self._syncing = False
        # a radius change then rescales the exact-Rot fit instead of re-fitting (the core
        # keeps the radius-free fit: see granmri_core.processing.reuse_fits)
        from granmri_core.processing import reuse_fits

        reuse_fits(True)
        self._table: tuple | None = None  # (key, profile table): a voxel change reuses it
        self._table_rows: dict = {}  # each data set's rows of the table, per fit
        #: Context manager factory around a settings change and everything it triggers (the
        #: page installs Panel's ``hold``: one message to the browser); here a no-op.
        self.batch: Callable[[], Any] = contextlib.nullcontext
        self.state.param.watch(self._on_shown, ["dataset"])
        self.refresh_files()

    # ---------------------------------------------------------------- files
    def refresh_files(self) -> list[str]:
        """Re-scan the served folders; say so if there is nothing to load."""
        st, keys = self.state, self.catalog.keys()
        st.param.file.objects = list(keys)  # param may extend the list it gets
        if st.file not in keys:
            st.file = keys[0] if keys else None
        if not keys:
            st.message = (f"No data files (.h5, .hdf5, .csv) in the served folders "
                          f"({self.catalog.description}). Upload a file, or run "
                          "`granmri serve FILE_OR_FOLDER ...`.")
        return keys

    def load_file(self, key: str | None = None) -> DataSet | None:
        """Load a served file by key (default: the picked one); errors go to ``state.error``."""
        key = self.state.file if key is None else key
        if key is None:
            self.state.error = "No served file selected."
            return None
        known = self._already_loaded(key)
        if known is not None:  # loading a file twice: one data set, said so
            self.state.error = ""
            self.state.message = f"{key} is already loaded as {known.name}."
            return known

        def work():
            path = self.catalog.resolve(key)
            ds = self._load(path, Path(key).stem if not path.is_dir() else _folder_name(key))
            ds.scene, ds.key = scene_of(key), key
            return self.add(ds)
        return self._guarded(work, f"Cannot load {key}")

    def is_folder(self, key: str | None = None) -> bool:
        """Whether served key ``key`` (default: the picked one) is an instrument scan folder
        (its reading needs :attr:`~app.state.SessionState.instrument`)."""
        key = self.state.file if key is None else key
        try:
            return key is not None and self.catalog.resolve(key).is_dir()
        except GranmriError:
            return False

    def _load(self, path: Path, name: str) -> DataSet:
        """:func:`app.data.load_dataset`; a scan folder or an ISMRMRD file read with the
        instrument options (:class:`~app.state.InstrumentOptions`)."""
        opts = self.state.instrument
        if not path.is_dir() and not is_mrd(path):
            return load_dataset(path, name=name)
        if path.is_dir():
            ds = load_dataset(path, name=name, instrument=opts.reader_kwargs())
        else:
            ds = load_dataset(path, name=name, mrd=opts.mrd_kwargs())
        if opts.radius_mm > 0:
            ds.signal.attrs["particle_radius_m"] = opts.radius_mm * 1e-3
        return ds

    def needs_instrument(self, key: str | None = None) -> bool:
        """Whether served key ``key`` (default: the picked one) is read with the instrument
        options: a scan folder or an ISMRMRD file."""
        key = self.state.file if key is None else key
        try:
            path = None if key is None else self.catalog.resolve(key)
        except GranmriError:
            return False
        return path is not None and (path.is_dir() or is_mrd(path))

    def upload(self, filename: str, data: bytes | str) -> DataSet | None:
        """Validate, store and load an uploaded file; a bad file only sets ``state.error``."""
        base = Path(str(filename).replace("\\", "/")).name
        if base.lower().endswith(".json"):  # a saved session (app.session)
            return self._guarded(lambda: self.restore_session(data, base),
                                 f"Session file {base!r} refused")
        if base.lower().endswith(".zip"):
            return self._guarded(lambda: self._upload_zip(base, data),
                                 f"Upload of {base!r} refused")
        raw = data.encode("utf-8") if isinstance(data, str) else data
        digest = hashlib.blake2b(bytes(raw), digest_size=16).hexdigest() \
            if isinstance(raw, (bytes, bytearray, memoryview)) else None
        known = next((d for d in self.datasets.values()
                      if d.key == base and self._uploads.get(d.name) == digest), None)
        if known is not None and digest is not None:
            self.state.error = ""
            self.state.message = f"{base} is already loaded as {known.name}."
            return known

        def work():
            path = save_upload(filename, data, self.upload_dir, max_bytes=self.max_upload_bytes)
            try:
                ds = self._load(path, Path(base).stem)
                ds.key = base
                added = self.add(ds)
                self._uploads[added.name] = digest
                return added
            except GranmriError:
                path.unlink(missing_ok=True)
                raise
        return self._guarded(work, f"Upload of {Path(str(filename)).name!r} refused")

    def restore_session(self, data: bytes | str, source: str = "session file"):
        """Load a saved session (:func:`app.session.load_session`); returns the data set
        shown. Raises InputError (one line) for a bad file, changing nothing."""
        from .session import load_session

        skipped = load_session(self, data, source)
        self.state.error = ""
        note = f" Not restored (uploaded or computed): {', '.join(skipped)}." if skipped else ""
        self.state.message = f"Session restored from {source}.{note}"
        return self.datasets.get(self.state.dataset)

    def session_json(self) -> bytes:
        """The session as JSON (:func:`app.session.session_json`)."""
        from .session import session_json

        return session_json(self)

    def _upload_zip(self, base: str, data: bytes | str) -> DataSet:
        """A zipped instrument scan folder: extracted safely into a private folder, read
        with the instrument options; nothing is kept if it is refused."""
        folder = Path(tempfile.mkdtemp(prefix="zip-", dir=self._upload_root()))
        try:
            scan = extract_scan_zip(data, folder, max_bytes=self.max_upload_bytes, source=base)
            ds = self._load(scan, safe_name(Path(base).stem, "scan"))
        except BaseException:
            shutil.rmtree(folder, ignore_errors=True)
            raise
        ds.key = base
        return self.add(ds)

    def _upload_root(self) -> Path:
        self.upload_dir.mkdir(parents=True, exist_ok=True)
        return self.upload_dir

    def _guarded(self, func: Callable[[], Any], what: str):
        try:
            result = func()
        except GranmriError as err:
            self.state.error = self.public(f"{what}: {err}")
            return None
        self.state.error = ""
        return result

    def public(self, text: str) -> str:
        """``text`` without the server's private paths: the upload folder becomes
        ``upload:``, a served folder its label (what the file picker shows)."""
        text = str(text)
        pairs = [(str(self.upload_dir.resolve()), "upload:"), (str(self.upload_dir), "upload:")]
        pairs += [(str(root), label) for label, root in self.catalog.roots.items()]
        pairs += [(str(path), label) for label, path in self.catalog.files.items()]
        for private, shown in sorted(pairs, key=lambda p: -len(p[0])):
            text = text.replace(private + os.sep, shown + ("" if shown.endswith(":") else "/"))
            text = text.replace(private, shown)
        return text

    # ---------------------------------------------------------------- data sets
    def add(self, ds: DataSet, *, refit: bool = True) -> DataSet:
        """Add a data set (renamed ``name (2)``... if the name is taken).

        A signal gets its own :class:`~app.state.FitSettings`: window, model and
        fit target as currently shown (so simulated cases start like the
        experiment they came from), its file's particle radius, no reference, a
        window range from its p values. It becomes the data set shown if no
        experiment is shown yet. No other data set's settings change.
        """
        with self._lock:
            base, n = ds.name, 2
            if base in self.datasets and ds.scene and ds.scene not in base:
                base = ds.name = f"{base} ({ds.scene})"  # the same file name in another scene
            while ds.name in self.datasets:
                ds.name, n = f"{base} ({n})", n + 1
            self.datasets[ds.name] = ds
            if ds.kind == "signal":
                fit = _new_fit(ds, self.state.fit)
                self.state.fits[ds.name] = fit
                self._watchers[ds.name] = fit.param.watch(  # after FitSettings' own
                    functools.partial(self._on_fit, ds.name), list(FIT_PARAMETERS),
                    precedence=1)
            self._sync_objects()
            if ds.kind == "signal" and ds.role == "experiment" \
                    and self._role(self.state.dataset) != "experiment":
                self.state.dataset = ds.name
            if refit:
                self.refit(publish=True)
            self.state.message = f"Loaded {ds.name} ({ds.kind}, {ds.role})."
        return ds

    def remove(self, name: str) -> None:
        """Forget a data set (data sets referring to it fall back to no reference)."""
        with self._lock:
            if self.datasets.pop(name, None) is None:
                return
            fit = self.state.fits.pop(name, None)
            if fit is not None:
                fit.param.unwatch(self._watchers.pop(name))
            self._sync_objects()
            self.refit(publish=True)
            self.state.message = f"Removed {name}."

    def rename(self, old: str, new: str) -> str | None:
        """Rename a data set; its settings, fit, and the references to it follow.

        Returns the new name, or None (``state.error`` says why: unknown data set, an
        empty name or one already taken).
        """
        new = " ".join(str(new).split())
        if old not in self.datasets:
            self.state.error = f"Cannot rename {old!r}: no such data set."
            return None
        if not new or (new in self.datasets and new != old):
            self.state.error = (f"Cannot rename {old} to {new!r}: "
                                + ("the name is taken." if new else "the name is empty."))
            return None
        if new == old:
            return old
        with self._lock:
            st = self.state
            self.datasets = OrderedDict((new if k == old else k, v)
                                        for k, v in self.datasets.items())
            self.datasets[new].name = new
            referring = [f for f in st.fits.values() if f.translational == old]
            if old in st.fits:
                fit = st.fits.pop(old)
                fit.param.unwatch(self._watchers.pop(old))
                with param.edit_constant(fit):
                    fit.name = new
                st.fits = {(new if k == old else k): v for k, v in {**st.fits, old: fit}.items()}
                self._watchers[new] = fit.param.watch(
                    functools.partial(self._on_fit, new), list(FIT_PARAMETERS), precedence=1)
                self._fitted.pop(old, None)
                if old in self._uploads:
                    self._uploads[new] = self._uploads.pop(old)
                self.results = {k: v for k, v in self.results.items() if k != old}
                self.fit_errors = {k: v for k, v in self.fit_errors.items() if k != old}
            shown = st.dataset == old
            self._syncing = True
            try:
                self._sync_objects()
                for fit in referring:
                    fit.translational = new
            finally:
                self._syncing = False
            if shown:
                st.dataset = new
            self.refit(publish=True)
            st.error = ""
            st.message = f"Renamed {old} to {new}."
        return new

    def _already_loaded(self, key: str) -> DataSet | None:
        return next((d for d in self.datasets.values() if d.key == key and d.path is not None),
                    None)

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

    def reference_choices(self, name: str) -> dict[str, str]:
        """The translational references offered to signal data set ``name``: label -> data
        set, like with like only, each label saying which quantity it is.

        A profile table (a DEM average) is offered to every signal, labelled with the
        variance ``granmri process --translational`` takes from it (spin-resolved
        translational kappa_2 or the free-grain <u^2>). A case-1 signal (translation only)
        is offered only to a signal of the same acquisition (:func:`same_acquisition`:
        voxel positions, p values, delta, Delta, ROI, voxel size), as its kappa_2 measured
        the same way; offering it to a signal acquired otherwise compared different
        acquisitions (and the core refused the fit).
        """
        target = self.datasets.get(name)
        out: dict[str, str] = {}
        for ref in self.reference_names():
            if ref == name:
                continue
            ds = self.datasets[ref]
            if ds.kind == "profile":
                what = plotdata.dem_translational(ds.frame)[2] or "its variance_mm2_per_s2"
                out[f"{ref} — {what}"] = ref
            elif target is not None and target.kind == "signal" \
                    and same_acquisition(target.signal, ds.signal):
                out[f"{ref} — case-1 κ₂, same acquisition"] = ref
        return out

    def fit_of(self, name: str | None = None) -> FitSettings:
        """Fit settings of signal data set ``name`` (default: the data set shown)."""
        name = self.state.dataset if name is None else name
        return self.state.fits.get(name, self.state.fit) if name else self.state.fit

    def _sync_objects(self) -> None:
        """Selector choices after a data set came or went (no re-fit here: the caller's)."""
        st = self.state
        self._syncing = True
        try:
            signals = self.names("signal")
            st.param.dataset.objects = list(signals)
            sim = st.simulate
            likes = [OWN_ACQUISITION, *(n for n in signals
                                        if self.datasets[n].role == "experiment")]
            sim.param.like.objects = likes
            if sim.like not in likes:
                sim.like = OWN_ACQUISITION
            for name, fit in st.fits.items():
                own = {NO_REFERENCE: NO_REFERENCE, **self.reference_choices(name)}
                fit.param.translational.objects = own
                if fit.translational not in own.values():
                    fit.translational = NO_REFERENCE
        finally:
            self._syncing = False
        if st.dataset not in signals:
            st.dataset = signals[0] if signals else None

    def _on_shown(self, event) -> None:
        """Show another data set: its own settings, a voxel inside it; nothing is re-fitted."""
        st = self.state
        ds = self.datasets.get(event.new) if event.new else None
        if ds is None:  # a slider needs start < end
            st.param.voxel.bounds = (0, 1)
            st.param.update(fit=FitSettings(name="no data set"), voxel=0)
            return
        sig = ds.signal
        st.param.voxel.bounds = (0, max(sig.n_voxel - 1, 1))
        voxel = st.voxel
        if event.old is None or voxel >= sig.n_voxel:
            voxel = _most_attenuated(sig)
        st.param.update(fit=st.fits[ds.name], voxel=voxel)  # one batch of events

    # ---------------------------------------------------------------- fitting
    def _on_fit(self, name: str, *events) -> None:
        if self._syncing:
            return
        names = {e.name for e in events}
        fit = self.state.fits[name]
        leaving_auto = "auto_window" in names and not fit.auto_window
        with self.batch():  # the new fit and everything that follows it: one push
            if leaving_auto and "p_max" not in names and not fit.moved_off_auto:
                self._fix_window_here(name)
            self.refit([name])

    def _fix_window_here(self, name: str) -> None:
        """Leaving the automatic window: the fixed window starts at the one the core chose
        for the selected voxel (not at a stale slider value)."""
        prof, ds, fit = self.results.get(name), self.datasets[name], self.state.fits[name]
        if prof is None:
            return
        voxel = min(self.state.voxel, ds.signal.n_voxel - 1) if name == self.state.dataset \
            else ds.signal.n_voxel // 2
        chosen = float(prof.p_max[voxel])
        if not math.isfinite(chosen):
            return
        lo, hi = fit.param.p_max.bounds
        self._syncing = True
        try:
            fit.p_max = min(max(chosen, lo), hi)
        finally:
            self._syncing = False

    def settings(self, name: str | None = None) -> dict[str, Any]:
        """The core's keyword arguments for data set ``name`` (default: shown), SI units."""
        return self.fit_of(name).core_kwargs()

    def reference_for(self, name: str):
        """The translational reference given to the core for data set ``name`` (or None).

        The reference is the one chosen in ``name``'s own settings. Applied to
        signals that carry both motions (experiment, case 3, unlabelled
        simulations); not to case 1 (no rotation to isolate) nor case 2 (no
        translation to remove: its apparent variance is rotational, Eq. 14).
        """
        ref = self._reference_dataset(name)
        target = self.datasets.get(name)
        if ref is None or ref.name == name or (target is not None and target.role in (
                CASE_ROLES["translation"], CASE_ROLES["rotation"])):
            return None
        if ref.kind == "signal":
            return ref.signal
        return self._translational_profile(ref)

    def _translational_profile(self, ref: DataSet):
        """A profile data set as the core's translational input, as ``granmri process
        --translational FILE`` reads it (:func:`~granmri_core.processing.decompose.
        read_translational_profile`): the spin-resolved ``kappa2_translational`` and the
        DEM's own cross term ``kappa2_cross`` where the file has them, else its
        ``variance_mm2_per_s2``. A table computed here (no file) is written out first."""
        from granmri_core.processing.decompose import read_translational_profile

        key = ("translational", ref.name, ref.version)
        with self._lock:
            if key in self._cache:
                return self._cache[key]
        if ref.path is not None and ref.path.suffix.lower() == ".csv" and ref.path.is_file():
            prof = read_translational_profile(ref.path)
        else:
            with tempfile.TemporaryDirectory(prefix="granmri-reference-") as tmp:
                path = Path(tmp) / f"{safe_name(ref.name)}.csv"
                ref.frame.to_csv(path, index=False)
                prof = read_translational_profile(path)
        prof.source = ref.name  # recorded in the settings: the data set, not a server path
        with self._lock:
            self._cache[key] = prof
        return prof

    def _reference_dataset(self, name: str) -> DataSet | None:
        fit = self.state.fits.get(name)
        return None if fit is None else self.datasets.get(fit.translational)

    def _fit_key(self, name: str) -> tuple:
        """What a fit of ``name`` depends on: data, core arguments, reference data."""
        ref = self._reference_dataset(name)
        ref_key = None if self.reference_for(name) is None else (ref.name, ref.version)
        return (self.datasets[name].version, tuple(sorted(self.settings(name).items())), ref_key)

    def profile(self, name: str):
        """The fitted profile of signal data set ``name`` under its settings (cached)."""
        ds = self.datasets[name]
        key = self._fit_key(name)
        with self._lock:
            if key in self._cache:
                self._cache.move_to_end(key)
                return self._cache[key]
        prof = compute_profile(ds.signal, translational=self.reference_for(name),
                               **self.settings(name))
        with self._lock:
            self._cache[key] = prof
            while len(self._cache) > _CACHE_SIZE:
                self._cache.popitem(last=False)
        return prof

    def refit(self, names: Iterable[str] | None = None, *, publish: bool = False) -> bool:
        """Bring the fits of ``names`` (default: every signal) up to date and publish them.

        A data set whose data, settings and reference are those of its published
        fit is skipped, so a change that leaves every fit as it is publishes
        nothing (unless ``publish``: the list of data sets changed); otherwise
        :attr:`results`, :attr:`fit_errors` and :attr:`revision` change in one
        batch. Returns whether anything was published.
        """
        start = time.perf_counter()
        signals = self.names("signal")
        wanted = signals if names is None else [n for n in names if n in signals]
        results = {n: p for n, p in self.results.items() if n in signals}
        errors = {n: e for n, e in self.fit_errors.items() if n in signals}
        changed = publish or len(results) != len(self.results) \
            or len(errors) != len(self.fit_errors)
        self._fitted = {n: k for n, k in self._fitted.items() if n in signals}
        for name in wanted:
            key = self._published_key(name)
            if self._fitted.get(name) == key:
                continue
            changed, self._fitted[name] = True, key
            results.pop(name, None)
            errors.pop(name, None)
            try:
                results[name] = self.profile(name)
            except (GranmriError, ValueError) as err:
                errors[name] = self.public(str(err))
            except ImportError as err:
                errors[name] = f"processing core unavailable ({err})"
        if not changed:
            return False
        self.param.update(results={n: results[n] for n in signals if n in results},
                          fit_errors={n: errors[n] for n in signals if n in errors},
                          last_update_s=time.perf_counter() - start, revision=self.revision + 1)
        if errors:
            self.state.error = "Fit failed: " + "; ".join(f"{n}: {e}" for n, e in errors.items())
        elif self.state.error.startswith("Fit failed: "):
            self.state.error = ""
        return True

    def _published_key(self, name: str) -> tuple:
        """What the published numbers of ``name`` depend on: its fit key (and case-2 radius)."""
        # a case-2 table also shows <omega^2> = V / (0.4 R^2): its radius counts too
        radius = self.fit_of(name).radius_mm \
            if self.datasets[name].role == CASE_ROLES["rotation"] else None
        return self._fit_key(name), radius

    def apply_to_all(self, source: str | None = None,
                     parameters: Iterable[str] = SHARED_FIT_PARAMETERS) -> None:
        """Copy window, model and fit target of ``source`` (default: shown) to every signal.

        The experiment and its simulated cases are then compared like with like,
        as in the paper. Radius and reference stay each data set's own. One re-fit.
        """
        source_fit = self.fit_of(source)
        values = {k: getattr(source_fit, k) for k in parameters}
        with self.batch():
            self._syncing = True
            try:
                for fit in self.state.fits.values():
                    if fit is not source_fit:
                        own = dict(values)
                        if "p_max" in own:  # inside this data set's p range
                            own["p_max"] = min(own["p_max"], fit.param.p_max.bounds[1])
                        fit.param.update(**own)
            finally:
                self._syncing = False
            self.refit()

    # ---------------------------------------------------------------- trajectories
    def simulate_products(self, name: str, progress: Progress | None = None,
                          cases: Iterable[str] = SIM_CASES, cancel=None,
                          **options) -> list[DataSet]:
        """Simulated signals (cases 1-3) of a trajectory data set.

        Pure computation (safe in a worker thread): returns the new data sets
        without adding them. ``progress(fraction, text)`` is called between chunks of
        samples (:func:`app.tasks.simulate_chunked`); a set ``cancel``
        (:class:`threading.Event`) stops the work before the next chunk
        (:class:`app.tasks.Cancelled`).
        """
        from .tasks import simulate_chunked

        ds = self.datasets[name]
        report = progress or (lambda f, t: None)
        report(0.0, f"reading {ds.name}")
        traj = gio.read_trajectories(ds.path)
        options = {**self.acquisition_options(traj, ds), **options}
        cases = list(cases)
        report(0.0, f"simulating {len(cases)} case(s) of {ds.name} "
                    f"({traj.n_sample} samples x {traj.n_particle} particles)")
        signals = simulate_chunked(traj, cases, cancel=cancel, report=report, **options)
        report(1.0, "simulation done")
        return [DataSet(name=f"{ds.name} {CASE_ROLES.get(c, c)}", kind="signal",
                        role=signal_role(sig), signal=sig, scene=ds.scene,
                        key=f"simulated from {ds.key or ds.name}")
                for c, sig in signals.items()]

    def acquisition_options(self, traj, ds: DataSet) -> dict[str, Any]:
        """The simulation's ``sequence``, ``roi`` and ``snr`` from
        :attr:`~app.state.SessionState.simulate`: like the chosen signal's acquisition
        (:func:`granmri_core.simulation.like.acquisition_like`; a trimmed trajectory file is
        refused where its ROI needs the whole bed, as ``granmri simulate --like``), else the
        core's default; ``snr`` only when above 0."""
        sim = self.state.simulate
        out: dict[str, Any] = {}
        if sim.snr > 0:
            out["snr"] = float(sim.snr)
        exp = self.datasets.get(sim.like) if sim.like != OWN_ACQUISITION else None
        if exp is None or exp.signal is None:
            return out
        from granmri_core.geometry.roi import particle_z_range
        from granmri_core.simulation.like import acquisition_like, check_trimmed

        kind = exp.signal.attrs.get("roi")
        check_trimmed(ds.info["attrs"] if ds.info else traj.attrs, kind, ds.key or ds.name)
        z_range = particle_z_range(traj.position) if kind in (None, "paper") else None
        seq, roi = acquisition_like(exp.signal, traj.geometry, z_range, source=exp.name)
        out.update(sequence=seq, roi=roi)
        return out

    def acquisition_text(self) -> str:
        """One line: the acquisition the next simulation takes (δ, Δ, p, voxels, ROI, SNR)."""
        sim = self.state.simulate
        noise = f"SNR {sim.snr:g}" if sim.snr > 0 else "no noise"
        exp = self.datasets.get(sim.like) if sim.like != OWN_ACQUISITION else None
        if exp is None or exp.signal is None:
            return f"Core default acquisition (bipolar δ 1 ms, Δ 3.5 ms), {noise}."
        a, sig = exp.signal.attrs, exp.signal

        def ms(key):
            return f"{1e3 * float(a[key]):.3g} ms" if a.get(key) else "?"
        return (f"Like {exp.name}: δ {ms('delta_s')}, Δ {ms('Delta_s')}, {sig.n_p} p values "
                f"(|p| ≤ {float(np.max(np.abs(sig.p))):.4g} s/m), {sig.n_voxel} voxels, "
                f"ROI {a.get('roi', 'not recorded')}, {noise}.")

    def average_products(self, name: str, progress: Progress | None = None, cancel=None,
                         **options) -> list[DataSet]:
        """DEM direct averages of a trajectory data set (pure computation, see above:
        :func:`app.tasks.average_chunked`, read from the file chunk by chunk)."""
        from .tasks import average_chunked

        ds = self.datasets[name]
        report = progress or (lambda f, t: None)
        report(0.0, f"averaging {ds.name} ({ds.info['n_sample']} samples x "
                    f"{ds.info['n_particle']} particles)")
        frame = average_chunked(ds.path, cancel=cancel, report=report, **options)
        frame = frame.to_dataframe() if hasattr(frame, "to_dataframe") else frame
        if not isinstance(frame, pd.DataFrame) or "position_mm" not in frame.columns:
            raise InputError("average result", type(frame).__name__, "a table with position_mm")
        report(1.0, "averaging done")
        return [DataSet(name=f"{ds.name} DEM average", kind="profile", role="DEM average",
                        frame=frame, scene=ds.scene, key=f"averaged from {ds.key or ds.name}")]

    def add_products(self, products: Iterable[DataSet]) -> None:
        """Add computed data sets and re-fit once."""
        products = list(products)
        for item in products:
            self.add(item, refit=False)
        self.refit(publish=True)
        self.state.message = f"Added {', '.join(p.name for p in products)}."

    def run_products(self, what: str, name: str, **options) -> list[DataSet]:
        """``what`` = "simulate" or "average": compute and add, errors to ``state.error``."""
        from .tasks import Cancelled

        func = self.simulate_products if what == "simulate" else self.average_products
        self.state.busy = True
        try:
            products = func(name, progress=self.state.report, **options)
        except Cancelled:
            self.state.message = f"{what.capitalize()} of {name} cancelled: nothing added."
            return []
        except (GranmriError, ImportError, TypeError) as err:
            self.state.error = f"{what.capitalize()} of {name} failed: {err}"
            return []
        finally:
            self.state.busy = False
        self.add_products(products)
        return products

    # ---------------------------------------------------------------- plot data
    def current(self):
        """(DataSet, Profile or None) of the data set shown, or (None, None)."""
        name = self.state.dataset
        ds = self.datasets.get(name) if name else None
        return (ds, self.results.get(ds.name)) if ds is not None else (None, None)

    def select_shear_band(self) -> int | None:
        """Select the voxel of the shown data set where the fitted apparent variance
        kappa_2 peaks among trusted voxels (the shear band, the paper's Fig. 10b)."""
        ds, prof = self.current()
        if ds is None or prof is None:
            return None
        var = np.asarray(prof.variance, dtype=np.float64)
        ok = np.array([plotdata.trusted(f, "variance_mm2_per_s2") for f in prof.flag])
        ok &= np.isfinite(var)
        if not ok.any():
            return None
        self.state.voxel = int(np.flatnonzero(ok)[np.argmax(var[ok])])
        return self.state.voxel

    def status_text(self) -> str:
        """One line in the user's terms: what is shown, how it is fitted, how fresh."""
        ds, prof = self.current()
        n = len(self.datasets)
        loaded = f"{n} data set{'s' if n != 1 else ''} loaded"
        if ds is None:
            return f"{loaded}; no signal shown yet." if n else "Nothing loaded yet."
        scene = f" (scene {ds.scene})" if ds.scene else ""
        fit = self.fit_of()
        window = "automatic window per voxel" if fit.auto_window else \
            f"window |p| ≤ {fit.p_max:g} s/m"
        ref = f", ⟨ω²⟩ with reference {fit.translational}" \
            if fit.translational != NO_REFERENCE else ""
        state = "fitted" if prof is not None else "not fitted (see the error)"
        took = f" The last re-fit took {self.last_update_s:.1f} s." \
            if self.last_update_s >= 0.05 else ""
        return (f"Showing {ds.name}{scene}: {ds.signal.n_voxel} voxels {state}, "
                f"{fit.model} model, {window}, fit on the {fit.fit_on} part{ref}. "
                f"{loaded}.{took}")

    def heatmap(self) -> dict[str, np.ndarray] | None:
        """|S/S0| of the data set shown (:func:`app.plotdata.heatmap_data`), or None."""
        ds, prof = self.current()
        return None if ds is None else plotdata.heatmap_data(ds, prof)

    def voxel_data(self) -> dict[str, Any] | None:
        """The selected voxel of the data set shown (:func:`app.plotdata.voxel_data`)."""
        ds, prof = self.current()
        return None if ds is None else plotdata.voxel_data(ds, prof, self.state.voxel)

    def scan_data(self) -> dict[str, Any] | None:
        """Variance against p_max, selected voxel (:func:`app.plotdata.scan_data`).

        The DEM line is the profile chosen as the shown data set's own reference.
        """
        ds, prof = self.current()
        if ds is None or prof is None:
            return None
        ref = self._reference_dataset(ds.name)
        frame = ref.frame if ref is not None and ref.kind == "profile" else None
        return plotdata.scan_data(ds, prof, self.state.voxel, frame)

    def profile_table(self) -> pd.DataFrame:
        """Every profile to overlay, long format, CSV units (:func:`app.plotdata.profile_table`).

        A case-2 signal's <omega^2> (Eq. 14) uses its own radius.
        """
        key = self._table_key()
        if self._table is None or self._table[0] != key:
            self._table = (key, plotdata.profile_table(
                self.datasets, self.results, lambda name: self.fit_of(name).radius_mm * 1e-3,
                cache=self._table_rows))
        return self._table[1].copy()

    def _table_key(self) -> tuple:
        """What :meth:`profile_table` depends on: the published fits (``revision``), the
        data sets (name, version, role) and the case-2 radii (Eq. 14)."""
        rotation = CASE_ROLES["rotation"]
        return (self.revision, id(self.results),
                tuple((n, d.version, d.role, self.fit_of(n).radius_mm if d.role == rotation
                       else None) for n, d in self.datasets.items()))

    def window_text(self) -> str:
        """What the window widgets mean for the shown fit (:func:`app.plotdata.window_text`)."""
        _, prof = self.current()
        return plotdata.window_text(prof, self.fit_of().auto_window, self.state.voxel)

    # ---------------------------------------------------------------- export
    def export_csv(self) -> bytes:
        """CSV of the shown data set's current fit (byte for byte ``granmri process``'s)."""
        _, prof = self.current()
        if prof is None:
            raise InputError("export", self.state.dataset,
                             "a successfully fitted signal data set")
        return profile_csv_bytes(prof)

    def export_name(self, suffix: str, what: str = "profile") -> str:
        """File name of an export of the shown data set: ``<scene>_<data set>_<what><suffix>``."""
        from .export import export_stem

        return export_stem(self, what) + suffix

    def describe_settings(self) -> str:
        """One line: the shown data set's model, window, fit target, radius, reference."""
        return self.fit_of().describe()

    def close(self) -> None:
        """Remove the private upload folder (if this store created it)."""
        if self._cleanup is not None:
            self._cleanup()


# --------------------------------------------------------------------------- helpers
def extract_scan_zip(data: bytes | str, folder: str | os.PathLike, *, max_bytes: int,
                     source: str = "upload") -> Path:
    """Extract a zipped instrument scan folder into ``folder``; return the scan folder.

    Every member is checked before anything is written: no absolute path, no ``..``, no
    link, at most :data:`MAX_ZIP_MEMBERS` members and ``max_bytes`` uncompressed in all
    (the sizes are re-counted while extracting, whatever the archive claims).

    Raises
    ------
    InputError
        Not a zip archive, an unsafe or over-size member, or no single ParaVision / TopSpin
        scan folder inside.
    """
    import io
    import stat
    import zipfile

    from .data import is_instrument_folder

    raw = data.encode("utf-8") if isinstance(data, str) else bytes(data)
    try:
        archive = zipfile.ZipFile(io.BytesIO(raw))
        members = archive.infolist()
    except (zipfile.BadZipFile, ValueError):
        raise InputError("upload", source, "a .zip archive of a scan folder") from None
    if len(members) > MAX_ZIP_MEMBERS:
        raise InputError("zip members", len(members), f"at most {MAX_ZIP_MEMBERS}",
                         source=source)
    if sum(m.file_size for m in members) > max_bytes:
        raise InputError("zip size", f"{sum(m.file_size for m in members)} bytes unpacked",
                         f"at most {max_bytes} bytes", source=source)
    root = Path(folder).resolve()
    for m in members:
        name = m.filename.replace("\\", "/")
        parts = [p for p in name.split("/") if p not in ("", ".")]
        mode = m.external_attr >> 16
        if name.startswith("/") or re.match(r"^[A-Za-z]:", name) or ".." in parts \
                or stat.S_ISLNK(mode) or "\x00" in name:
            raise InputError("zip member", m.filename, "a relative path inside the archive "
                             "(no '..', absolute path or link)", source=source)
    total = 0
    for m in members:
        parts = [p for p in m.filename.replace("\\", "/").split("/") if p not in ("", ".")]
        if not parts or parts[0] == "__MACOSX" or m.is_dir():
            continue
        target = root.joinpath(*parts)
        if not target.resolve().is_relative_to(root):
            raise InputError("zip member", m.filename, "a path inside the archive",
                             source=source)
        target.parent.mkdir(parents=True, exist_ok=True)
        with archive.open(m) as src, open(target, "wb") as out:
            while chunk := src.read(1 << 20):
                total += len(chunk)
                if total > max_bytes:
                    raise InputError("zip size", "over the limit unpacked",
                                     f"at most {max_bytes} bytes", source=source)
                out.write(chunk)
    scans = [root] if is_instrument_folder(root) else []
    for dirpath, dirnames, _ in os.walk(root):
        dirnames[:] = sorted(dirnames)
        if Path(dirpath) != root and is_instrument_folder(dirpath):
            scans.append(Path(dirpath))
            dirnames[:] = []
    if len(scans) != 1:
        raise InputError("zip content", f"{len(scans)} scan folders",
                         "exactly one ParaVision scan folder (acqp, method, fid or "
                         "rawdata.job0) or TopSpin folder (acqus, ser)", source=source)
    return scans[0]


#: Acquisition attributes of a signal file that must agree for like with like.
_ACQUISITION_ATTRS = ("delta_s", "Delta_s", "roi", "voxel_size_m")


def same_acquisition(a: gio.PFGSignal, b: gio.PFGSignal) -> bool:
    """Whether two signals were acquired alike: the same voxel positions and p values (as
    the core's translational input requires) and the same recorded delta, Delta, ROI and
    voxel size (an attribute recorded by only one of them does not count)."""
    if a.n_voxel != b.n_voxel or a.n_p != b.n_p:
        return False
    if not np.allclose(a.position, b.position, rtol=0, atol=1e-9) or \
            not np.allclose(np.sort(a.p), np.sort(b.p), rtol=1e-9, atol=0):
        return False
    for key in _ACQUISITION_ATTRS:
        x, y = a.attrs.get(key), b.attrs.get(key)
        if x is None or y is None:
            continue
        if isinstance(x, (int, float)) and isinstance(y, (int, float)):
            if not math.isclose(float(x), float(y), rel_tol=1e-9):
                return False
        elif str(x) != str(y):
            return False
    return True


def _folder_name(key: str) -> str:
    """Data set name of a served scan folder: the folder's name (its scene is kept apart)."""
    return Path(key).name


def _new_fit(ds: DataSet, template: FitSettings) -> FitSettings:
    """Settings of a new signal data set.

    Parameters
    ----------
    ds : DataSet
        A signal data set.
    template : FitSettings
        The settings shown now: window, model and fit target are copied
        (:data:`~app.state.SHARED_FIT_PARAMETERS`).

    Returns
    -------
    FitSettings
        With the data set's own particle radius (if its file has one), no
        reference, and window bounds from its p values (a window beyond its
        largest |p| becomes a third of it).
    """
    top = float(np.max(np.abs(ds.signal.p)))
    step = _nice_step(top)
    values = {k: getattr(template, k) for k in SHARED_FIT_PARAMETERS}
    if not 0 < values["p_max"] <= top:
        values["p_max"] = round(top / 3.0 / step) * step
    if ds.radius_m:
        values["radius_mm"] = ds.radius_m * 1e3
    p_max = values.pop("p_max")
    fit = FitSettings(name=ds.name, **values)
    fit.param.p_max.bounds = (0.0, math.ceil(top / step) * step)
    fit.param.p_max.step = step
    with param.parameterized.discard_events(fit):  # within the new bounds; not a "move"
        fit.p_max = p_max
    return fit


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
