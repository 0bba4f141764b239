"""Layout of the granmri dashboard: Panel viewers over :class:`app.store.DataStore`.

The heat map is a HoloViews ``DynamicMap``; the profile panels
(:class:`app.elements.ProfilePanels`) are plain Bokeh figures whose data sources
are updated in place, only for the data sets whose values changed. The per-voxel
panels are plain Bokeh figures too (:class:`app.elements.VoxelPanels`): a voxel
click only replaces their sources' data, with the published fits and the cached
profile table (no re-fit, no profile panel touched). Widgets are made from the
parameters of :class:`app.state.SessionState` and of the shown data set's
:class:`app.state.FitSettings` (``from_param``).

In a served session a new fit alone (window, model, ...) updates the plots at once,
inside the store's batch (:attr:`app.store.DataStore.batch`, Panel's ``hold``): the
fit, the texts and the plots leave in one message. The triggers of other actions (a
new data set shown, which changes settings and voxel too) are coalesced into one
update on the next tick.
"""

from __future__ import annotations

import asyncio
import functools
import io
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import holoviews as hv
import numpy as np
import panel as pn
import param

from . import plotdata
from .elements import (
    KURTOSIS_PANEL,
    PROFILE_PANELS,
    WINDOW_PANEL,
    ProfilePanels,
    VoxelPanels,
    figure_html,
    heatmap_element,
    profile_data,
    signature,
    table_routes,
    voxel_summary,
)
from .plotdata import visible_panels
from .state import FitSettings
from .store import DataStore
from .tasks import Cancelled

__all__ = ["DataControls", "FitControls", "ExportControls", "Plots", "StatusBar"]

#: Narrowest slot of one plot in the page, px (two columns beside the sidebar at 1366 px).
_SLOT_MIN_PX = 400
#: Flex basis of one plot, px: three columns of the nine plots at 1920 px, two at 1366 px.
_SLOT_BASIS_PX = 480


#: What an optional profile panel says while it does not apply to the data set shown.
_NOT_APPLICABLE = {KURTOSIS_PANEL: "excess kurtosis κ₄/κ₂²: cumulant model only",
                   WINDOW_PANEL: "fit window p_max per voxel: automatic window only"}


def _blank(panel: dict, title: str) -> dict:
    """A profile panel's data with every layer empty (its structure kept) and ``title``."""
    empty = np.array([])
    layers = [{**layer, "x": empty, "y": empty, "err": empty, "ok": np.array([], dtype=bool),
               "flag": np.array([], dtype=str), "p_max": empty} for layer in panel["layers"]]
    return {**panel, "layers": layers, "y_range": None, "title": title}


# --------------------------------------------------------------------------- viewers
def _held(method):
    """Run a view update under :func:`panel.io.hold`: its changes go out in one message."""
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with pn.io.hold():  # no-op outside a session
            return method(self, *args, **kwargs)
    return wrapper


class _Live:
    """One DynamicMap whose element is rebuilt only when its data change.

    :meth:`push` hashes the new data; an unchanged panel is not re-rendered at
    all, a changed one is updated in place (same element structure).
    """

    def __init__(self, build, data=None):
        self.build = build
        self.data = data
        self.signature = None if data is None else signature(data)
        self.stream = hv.streams.Stream.define("Revision", rev=0)()
        self.dmap = hv.DynamicMap(self._callback, streams=[self.stream])

    def _callback(self, rev=0):
        return self.build(self.data)

    def push(self, data) -> bool:
        new = signature(data)
        if new == self.signature:
            return False
        self.data, self.signature = data, new
        self.stream.event(rev=self.stream.rev + 1)
        return True


class Plots(pn.viewable.Viewer):
    """The nine plot panels, updated in place (and only when their data change).

    The kurtosis panel has data for the cumulant model, the window profile in
    automatic-window mode (of the data set shown); otherwise they stay in place, empty,
    their titles saying why (:meth:`applies`).
    """

    store = param.ClassSelector(class_=DataStore)

    def __init__(self, **params):
        super().__init__(**params)
        # per-voxel panels: Bokeh sources updated in place (a voxel click is frequent)
        self.voxel = VoxelPanels()
        self._voxel_signature = None
        self.heatmap = _Live(lambda d: heatmap_element(d).opts(hooks=[self.voxel.add_marker]))
        self.tap = hv.streams.SingleTap(source=self.heatmap.dmap, x=None, y=None)
        self.tap.add_subscriber(self._on_tap)
        self._inventory = None
        # profile panels: Bokeh figures whose sources are updated in place (app.elements)
        self.panels = ProfilePanels()
        self._profile_data: list[dict] = []
        self.profiles = [pn.pane.Bokeh() for _ in PROFILE_PANELS]
        self._heat_key, self._heat = None, None
        self._pending = False
        self.summary = pn.pane.Markdown("", sizing_mode="stretch_width",
                                        css_classes=["granmri-voxel"])
        self.last_profiles_s = self.last_render_s = 0.0
        # fit_on changes re-fit, hence a new revision
        self.store.param.watch(self._schedule, ["revision"])
        # "fit" too: showing another data set sets fit and voxel in one batch (one update)
        self.store.state.param.watch(self._schedule, ["dataset", "fit", "voxel", "log_y"])
        self.update()

    def _schedule(self, *events) -> None:
        """Update now (headless, or served after a new fit alone) or once on the next tick
        (served: the triggers of one action, e.g. showing another data set, coalesce).

        A change of the selected voxel alone touches only the per-voxel panels (no
        profile table, no profile panel), at once and in one message: it needs no
        coalescing, and the fits it shows are the published ones.
        """
        doc = pn.state.curdoc
        served = doc is not None and doc.session_context is not None
        if events and all(e.name == "voxel" for e in events):
            if not served:
                self._timed_voxel()
            elif not self._pending:  # else the scheduled full update shows this voxel too
                with pn.io.hold(doc):
                    self._timed_voxel()
            return
        if not served:
            self.update()
        elif self._pending:
            return  # the scheduled update shows this change too
        elif events and all(e.name == "revision" for e in events):
            # a new fit alone (window, model, ... of one data set): the store publishes it
            # once, so there is nothing to coalesce; updating now saves a trip through the
            # event loop, and the fit's texts and plots leave in one message
            self._held_update(doc)
        else:
            self._pending = True
            doc.add_next_tick_callback(lambda: self._held_update(doc))

    def _timed_voxel(self) -> None:
        start = time.perf_counter()
        self._update_voxel()
        self.last_profiles_s, self.last_render_s = 0.0, time.perf_counter() - start

    def _held_update(self, doc) -> None:
        self._pending = False
        with pn.io.hold(doc):  # every changed model in one message
            self.update()

    def update(self, *events) -> None:
        """Push the store's current plot data to every panel (changed ones re-render)."""
        start = time.perf_counter()
        self._update_profiles()
        self.last_profiles_s = time.perf_counter() - start
        self._update_voxel()
        self.last_render_s = time.perf_counter() - start

    def _update_voxel(self) -> None:
        s = self.store
        ds, prof = s.current()
        key = None if ds is None else (ds.version, prof is None)
        if key != self._heat_key:  # |S/S0| depends on the data set only, not the fit
            self._heat_key, self._heat = key, s.heatmap()
            self.heatmap.push(self._heat)
        v = s.voxel_data()
        new = (v, s.fit_of().fit_on == "real", s.scan_data())
        sig = signature(new)
        if sig != self._voxel_signature:
            self._voxel_signature = sig
            self.voxel.update(*new)
        self.summary.object = voxel_summary(v)

    def _update_profiles(self) -> None:
        s = self.store
        table = s.profile_table()
        # every drawn layer: fitted signals, tables, the DEM's translational parts
        inventory = tuple(dict(zip(table["dataset"], table["role"], strict=True)).items())
        names = [n for n, _ in inventory]
        log_y = s.state.log_y
        routes, columns = table_routes(table), plotdata.table_columns(table)
        data = [profile_data(table, names, col, err, s.state.dataset, log_y, routes, columns)
                for col, err, _ in PROFILE_PANELS]
        # Panels that apply only to some settings of the data set shown stay in place,
        # empty and saying so: showing or hiding a plot re-lays out the whole page in the
        # browser (about 0.5 s on the first page, more than the update itself).
        shown = set(visible_panels(s.fit_of()))
        for k in (KURTOSIS_PANEL, WINDOW_PANEL):
            if k not in shown:
                data[k] = _blank(data[k], _NOT_APPLICABLE[k])
        self._profile_data = data
        # a Bokeh axis cannot change its scale in place: a log switch makes new figures
        self._inventory = (inventory, log_y)
        if self.panels.update(data, dict(inventory), log_y):
            for pane, fig in zip(self.profiles, self.panels.figures, strict=True):
                pane.object = fig

    def applies(self, k: int) -> bool:
        """Whether profile panel ``k`` has something to show for the data set shown."""
        return k in visible_panels(self.store.fit_of())

    def _on_tap(self, x=None, y=None) -> None:
        ds, _ = self.store.current()
        if ds is None or y is None:
            return
        pos = ds.signal.position * 1e3
        with pn.io.hold():  # the voxel's panels and the window note: one message
            self.store.state.voxel = int(np.argmin(np.abs(pos - y)))

    def __panel__(self):
        slot = dict(sizing_mode="stretch_width", min_width=_SLOT_MIN_PX,
                    styles={"flex": f"1 1 {_SLOT_BASIS_PX}px"})

        def pane(fig):
            # the slot's layout set after the object: given with it, the figure's own
            # stretch sizing spanned the whole row (one plot a row at 1920 px)
            out = pn.pane.Bokeh(fig)
            out.param.update(**slot)
            return out

        for profile in self.profiles:
            profile.param.update(**slot)
        heat = pn.pane.HoloViews(self.heatmap.dmap, linked_axes=False)
        heat.param.update(**slot)
        # one wrapping box: as many columns as the window fits, results first
        box = pn.FlexBox(heat, pane(self.voxel.signal), self.profiles[1], self.profiles[0],
                         self.profiles[2], pane(self.voxel.phase), pane(self.voxel.scan),
                         self.profiles[KURTOSIS_PANEL], self.profiles[WINDOW_PANEL],
                         flex_wrap="wrap", sizing_mode="stretch_width")
        return pn.Column(self.summary, box, sizing_mode="stretch_width")


class DataControls(pn.viewable.Viewer):
    """Served-file picker, upload, loaded data sets, simulate/average trajectories."""

    store = param.ClassSelector(class_=DataStore)

    def __init__(self, **params):
        super().__init__(**params)
        s = self.store
        self.picker = pn.widgets.Select.from_param(s.state.param.file,
                                                   sizing_mode="stretch_width")
        opts = s.state.instrument.param
        wide = dict(sizing_mode="stretch_width")
        # a scan folder's reading options: shown while a folder is picked (and for uploads
        # of a zipped folder, in the upload hint)
        self.instrument = pn.Card(
            pn.pane.Markdown("How to read a scan folder (as `granmri import-signal`; "
                             "empty: the folder's own parameters)"),
            pn.widgets.TextInput.from_param(opts.grad_param, **wide),
            pn.widgets.Select.from_param(opts.grad_units, **wide),
            pn.widgets.TextInput.from_param(opts.delta_param, **wide),
            pn.widgets.TextInput.from_param(opts.Delta_param, **wide),
            pn.widgets.FloatInput.from_param(opts.radius_mm, **wide),
            pn.widgets.Select.from_param(opts.mrd_counter, **wide),
            pn.widgets.IntInput.from_param(opts.mrd_p_user_float, **wide),
            pn.widgets.TextInput.from_param(opts.p_list, **wide),
            title="Instrument scan folder / ISMRMRD file", collapsed=not s.needs_instrument(),
            css_classes=["granmri-instrument"], **wide)
        s.state.param.watch(
            lambda e: setattr(self.instrument, "collapsed", not s.needs_instrument()), ["file"])
        self.load_button = pn.widgets.Button(label="Load", color="primary", width=80)
        self.load_button.on_click(lambda e: s.load_file())
        self.rescan_button = pn.widgets.Button(label="Rescan folders", width=120)
        self.rescan_button.on_click(lambda e: s.refresh_files())
        cap = s.max_upload_bytes / 2**20
        # No accepted_filetypes: browsers report HDF5 under varying MIME types (or
        # none), so the dropper would refuse good files; the server checks names
        # and content (app.data.save_upload). The size cap is checked on both sides.
        self._cap = cap
        self.uploader = self._new_uploader()
        self.upload_box = pn.Column(self.uploader, sizing_mode="stretch_width")
        self.upload_status = pn.pane.Markdown("", sizing_mode="stretch_width",
                                              css_classes=["granmri-upload"])
        self.manage = pn.widgets.Select(label="Data set", options=[], width=150)
        self.new_name = pn.widgets.TextInput(placeholder="new name", width=110)
        self.rename_button = pn.widgets.Button(label="Rename", width=70)
        self.remove_button = pn.widgets.Button(label="Remove", color="danger", width=70)
        self.rename_button.on_click(self._rename)
        self.remove_button.on_click(self._remove)
        self.trajectory = pn.widgets.Select(label="Trajectory data set", options=[],
                                            sizing_mode="stretch_width")
        sim = s.state.simulate.param
        self.sim_like = pn.widgets.Select.from_param(sim.like, sizing_mode="stretch_width")
        self.sim_snr = pn.widgets.FloatInput.from_param(sim.snr, sizing_mode="stretch_width")
        self.sim_note = pn.pane.Markdown("", sizing_mode="stretch_width",
                                         css_classes=["granmri-acquisition"],
                                         styles={"font-size": "85%"})
        s.state.simulate.param.watch(lambda e: self._on_revision(), ["like", "snr"])
        self.simulate_button = pn.widgets.Button(label="Simulate cases 1–3", width=140)
        self.average_button = pn.widgets.Button(label="DEM average", width=110)
        self.simulate_button.on_click(self._simulate)
        self.average_button.on_click(self._average)
        self.progress = pn.widgets.Progress(value=0, max=100, sizing_mode="stretch_width",
                                            visible=False)
        self.progress_text = pn.pane.Str("", visible=False)
        # stops a running simulation / average before its next chunk (app.tasks)
        self.cancel_button = pn.widgets.Button(label="Cancel", color="warning", width=80,
                                               visible=False)
        self.cancel_button.on_click(self._cancel)
        self._cancel_event: threading.Event | None = None
        self.inventory = pn.pane.Markdown("", sizing_mode="stretch_width")
        self._executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="granmri-task")
        s.param.watch(self._on_revision, ["revision"])
        s.state.param.watch(self._on_revision, ["busy"])
        self._on_revision()
        self._upload_limit = cap

    def close(self) -> None:
        """Stop the worker thread (a running task finishes first, in the background)."""
        self._executor.shutdown(wait=False, cancel_futures=True)

    def _new_uploader(self):
        uploader = pn.widgets.FileDropper(max_file_size=f"{self._cap:g}MB", multiple=False,
                                          sizing_mode="stretch_width")
        uploader.param.watch(self._on_upload, "value")
        return uploader

    @_held
    def _on_upload(self, event) -> None:
        done = []
        for filename, data in (event.new or {}).items():
            name = str(filename).replace("\\", "/").rsplit("/", 1)[-1]
            ds = self.store.upload(filename, data)
            if name.lower().endswith(".json"):
                done.append(f"**{name}**: session restored" if ds is not None
                            else f"**{name}**: refused (see the error above)")
                continue
            done.append(f"**{name}**: loaded as {ds.name}" if ds is not None
                        else f"**{name}**: refused (see the error above)")
        if done:
            # The dropper says "Upload complete" once the bytes arrived, whatever the server
            # made of them: a fresh one, and the server's verdict instead.
            self.uploader = self._new_uploader()
            self.upload_box.objects = [self.uploader]
            self.upload_status.object = "; ".join(done)

    def _rename(self, event) -> None:
        if self.manage.value:
            self.store.rename(self.manage.value, self.new_name.value)
            self.new_name.value = ""

    def _remove(self, event) -> None:
        if self.manage.value:
            self.store.remove(self.manage.value)

    @_held
    def _on_revision(self, *events) -> None:
        s = self.store
        trajs = s.names("trajectories")
        self.trajectory.options = trajs
        if self.trajectory.value not in trajs:
            self.trajectory.value = trajs[0] if trajs else None
        disabled = not trajs or s.state.busy
        self.simulate_button.disabled = self.average_button.disabled = disabled
        lines = []
        for name, ds in s.datasets.items():
            note = f" — fit failed: {s.fit_errors[name]}" if name in s.fit_errors else ""
            scene = f" — scene {ds.scene}" if ds.scene and ds.scene not in name else ""
            lines.append(f"- **{name}** ({ds.kind}, {ds.role}){scene}{note}")
        self.inventory.object = "\n".join(lines) if lines else "_No data loaded yet._"
        self.sim_note.object = s.acquisition_text()
        names = list(s.datasets)
        self.manage.options = names
        if self.manage.value not in names:
            self.manage.value = names[0] if names else None
        self.rename_button.disabled = self.remove_button.disabled = not names

    async def _simulate(self, event) -> None:
        await self._run("simulate")

    async def _average(self, event) -> None:
        await self._run("average")

    async def _run(self, what: str) -> None:
        """Run a long computation in a worker thread, polling its progress into the page."""
        s, st, name = self.store, self.store.state, self.trajectory.value
        if not name:
            return
        shared = {"fraction": 0.0, "text": "starting"}

        def report(fraction, text):  # worker thread: plain data only
            shared.update(fraction=fraction, text=text)

        func = s.simulate_products if what == "simulate" else s.average_products
        st.busy = True
        self.simulate_button.disabled = self.average_button.disabled = True
        self.progress.visible = self.progress_text.visible = True
        cancel = self._cancel_event = threading.Event()
        self.cancel_button.param.update(visible=True, disabled=False)
        future = self._executor.submit(functools.partial(func, name, report, cancel=cancel))
        try:
            while not future.done():
                fraction = shared["fraction"]
                # None: length unknown -> indeterminate bar
                self.progress.value = -1 if fraction is None else int(100 * fraction)
                self.progress.active = fraction is None
                self.progress_text.object = ("cancelling: stops before the next chunk"
                                             if cancel.is_set() else shared["text"])
                await asyncio.sleep(0.2)
            products = future.result()
        except Cancelled:
            st.error = ""
            st.message = f"{what.capitalize()} of {name} cancelled: nothing added."
            products = []
        except Exception as err:  # noqa: BLE001 - any failure must reach the page
            st.error = f"{what.capitalize()} of {name} failed: {err}"
            products = []
        finally:
            st.busy = False
            self._cancel_event = None
            self.progress.visible = self.progress_text.visible = False
            self.cancel_button.visible = False
        if products:
            s.add_products(products)
        self._on_revision()

    def _cancel(self, event=None) -> None:
        """Ask the running simulation / average to stop before its next chunk."""
        if self._cancel_event is not None:
            self._cancel_event.set()
            self.cancel_button.disabled = True

    def __panel__(self):
        cap = f"{self._upload_limit:g} MB"
        return pn.Column(
            pn.pane.Markdown("### Data"),
            self.picker,
            self.instrument,
            pn.Row(self.load_button, self.rescan_button),
            pn.pane.Markdown(f"Upload a signal / trajectory `.h5`, an ISMRMRD `.h5` / "
                             f"`.mrd`, a lab export `.npz` / `.mat`, a profile `.csv`, a "
                             f"zipped instrument scan folder `.zip` (≤ {cap}; instrument "
                             "data read with the options above, under *Instrument scan "
                             "folder / ISMRMRD file*) or a saved session `.json`:"),
            self.upload_box, self.upload_status,
            self.inventory,
            pn.Row(self.manage, self.new_name, sizing_mode="stretch_width"),
            pn.Row(self.rename_button, self.remove_button),
            self.trajectory,
            self.sim_like, self.sim_snr, self.sim_note,
            pn.Row(self.simulate_button, self.average_button),
            pn.Row(self.progress, self.cancel_button, sizing_mode="stretch_width"),
            self.progress_text,
            sizing_mode="stretch_width",
        )


class FitControls(pn.viewable.Viewer):
    """Data set shown and its own fit settings (window, model, fit target, radius, reference).

    The fit widgets are made from the shown data set's
    :class:`~app.state.FitSettings`; showing another data set swaps in that data
    set's widgets (made once per data set and kept), so no setting is copied
    from one data set to another. "Apply to all signals" copies window, model
    and fit target explicitly.
    """

    store = param.ClassSelector(class_=DataStore)

    def __init__(self, **params):
        super().__init__(**params)
        st = self.store.state
        wide = dict(sizing_mode="stretch_width")
        self.dataset = pn.widgets.Select.from_param(st.param.dataset, **wide)
        self.voxel = pn.widgets.IntSlider.from_param(st.param.voxel, **wide)
        self.log_y = pn.widgets.Checkbox.from_param(st.param.log_y, **wide)
        self.apply_all = pn.widgets.Button(label="Apply window & model to all signals", **wide)
        self.apply_all.on_click(lambda e: self.store.apply_to_all())
        self.settings = pn.Column(**wide)
        self.window_note = pn.pane.Markdown("", css_classes=["granmri-window"], **wide)
        self._widgets: dict[int, tuple[FitSettings, list]] = {}
        st.param.watch(self._show, ["fit"])
        self.store.param.watch(self._enable, ["revision"])
        st.param.watch(self._enable, ["voxel"])
        self._show()

    @_held
    def _show(self, *events) -> None:
        fit = self.store.state.fit
        known = self._widgets.get(id(fit))
        if known is None or known[0] is not fit:
            known = self._widgets[id(fit)] = (fit, self._make(fit))
        live = set(map(id, self.store.state.fits.values()))
        self._widgets = {k: v for k, v in self._widgets.items() if k in live or k == id(fit)}
        self.settings.objects = [known[1][0], self.window_note, *known[1][1:]]
        self._enable()

    @_held
    def _enable(self, *events) -> None:
        st = self.store.state
        self.apply_all.disabled = len(st.fits) < 2
        self.window_note.object = self.store.window_text()
        known = self._widgets.get(id(st.fit))
        if known is not None:  # no single window applies in automatic mode: no stale value
            for widget in known[1][1:3]:
                widget.visible = not st.fit.auto_window

    @staticmethod
    def _make(fit: FitSettings) -> list:
        wide = dict(sizing_mode="stretch_width")
        p = fit.param
        return [pn.widgets.Checkbox.from_param(p.auto_window),
                pn.widgets.FloatSlider.from_param(p.p_max, format="0.[0]", throttled=True,
                                                  **wide),
                pn.widgets.FloatInput.from_param(p.p_max, label="p_max (s/m)", **wide),
                pn.pane.Markdown("Model"), pn.widgets.RadioButtonGroup.from_param(p.model, **wide),
                pn.pane.Markdown("Fit on"),
                pn.widgets.RadioButtonGroup.from_param(p.fit_on, **wide),
                pn.widgets.FloatInput.from_param(p.radius_mm, **wide),
                pn.widgets.Select.from_param(p.translational, **wide)]

    def __panel__(self):
        return pn.Column(pn.pane.Markdown("### Fit"), self.dataset, self.settings,
                         self.apply_all, self.voxel, self.log_y, sizing_mode="stretch_width")


class ExportControls(pn.viewable.Viewer):
    """Downloads of what the screen shows, each named ``<scene>_<data set>_...``.

    Profile CSV (``granmri process`` format), the figure as PNG, SVG or offline HTML
    (:mod:`app.export`, :func:`app.elements.figure_html`), and the settings JSON that
    produced them (also embedded in the figures).
    """

    store = param.ClassSelector(class_=DataStore)

    def __init__(self, **params):
        super().__init__(**params)
        s = self.store
        common = dict(embed=False, auto=True, sizing_mode="stretch_width")
        self.csv = pn.widgets.FileDownload(callback=self._csv, filename="profile.csv",
                                           label="Profile CSV", color="success", **common)
        self.png = pn.widgets.FileDownload(callback=lambda: self._figure("png"),
                                           filename="figure.png", label="Figure PNG", **common)
        self.svg = pn.widgets.FileDownload(callback=lambda: self._figure("svg"),
                                           filename="figure.svg", label="Figure SVG", **common)
        self.html = pn.widgets.FileDownload(callback=self._html, filename="figure.html",
                                            label="Figure HTML (offline)", **common)
        self.json = pn.widgets.FileDownload(callback=self._json, filename="settings.json",
                                            label="Settings JSON", **common)
        # the whole session (data sets, each one's settings, voxel, reference): upload it
        # again (Data card) to get the same view back
        self.session = pn.widgets.FileDownload(callback=self._session,
                                               filename="session.json",
                                               label="Save session (JSON)", **common)
        s.param.watch(self._names, ["revision"])
        s.state.param.watch(self._names, ["dataset"])
        self._names()

    @_held
    def _names(self, *events) -> None:
        s = self.store
        self.csv.filename = s.export_name(".csv")
        self.png.filename = s.export_name(".png", "figure")
        self.svg.filename = s.export_name(".svg", "figure")
        self.html.filename = s.export_name(".html", "figure")
        self.json.filename = s.export_name(".json", "settings")
        self.session.filename = s.export_name(".json", "session")
        _, prof = s.current()
        self.csv.disabled = prof is None
        self.html.disabled = self.png.disabled = self.svg.disabled = not s.datasets

    def _guard(self, what: str, make) -> io.BytesIO:
        try:
            return io.BytesIO(make())
        except Exception as err:  # noqa: BLE001 - shown in the page
            self.store.state.error = f"{what} export failed: {err}"
            return io.BytesIO(b"")

    def _csv(self):
        return self._guard("CSV", self.store.export_csv)

    def _figure(self, fmt: str):
        from .export import figure_bytes

        return self._guard(fmt.upper(), lambda: figure_bytes(self.store, fmt))

    def _png(self):
        return self._figure("png")

    def _html(self):
        return self._guard("HTML", lambda: figure_html(self.store).encode("utf-8"))

    def _json(self):
        from .export import settings_json

        return self._guard("Settings", lambda: settings_json(self.store))

    def _session(self):
        return self._guard("Session", self.store.session_json)

    def __panel__(self):
        return pn.Column(pn.pane.Markdown("### Export"), self.csv,
                         pn.Row(self.png, self.svg, sizing_mode="stretch_width"),
                         self.html, self.json, self.session, sizing_mode="stretch_width")


class StatusBar(pn.viewable.Viewer):
    """Errors (red, persistent until the next success), messages and the last update time."""

    store = param.ClassSelector(class_=DataStore)

    def __init__(self, **params):
        super().__init__(**params)
        s = self.store
        self.alert = pn.pane.Alert("", alert_type="danger", visible=False,
                                   sizing_mode="stretch_width", css_classes=["granmri-error"])
        self.info = pn.pane.Markdown("", sizing_mode="stretch_width",
                                     css_classes=["granmri-message"])
        self.timing = pn.pane.Markdown("", css_classes=["granmri-timing"],
                                       sizing_mode="stretch_width", margin=(0, 10))
        s.param.watch(self._update, ["revision"])
        s.state.param.watch(self._update, ["error", "message", "dataset"])
        self._update()

    @_held
    def _update(self, *events) -> None:
        s = self.store
        self.alert.object = s.state.error
        self.alert.visible = bool(s.state.error)
        self.info.object = s.state.message
        self.timing.object = s.status_text()

    def __panel__(self):
        return pn.Column(self.alert, self.info, self.timing, sizing_mode="stretch_width")
