"""The granmri dashboard: :func:`create_app` builds one session, :func:`serve` serves it.

``granmri serve [PATH ...] [--port N] [--show]`` calls :func:`serve`. Each
browser session gets its own :class:`~app.store.DataStore` (loaded data, fits)
and :class:`~app.state.SessionState` (settings, one set per data set); files
named on the command line are loaded at start, folders are listed in the file
picker.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Iterable, Sequence
from pathlib import Path

import holoviews as hv
import panel as pn
import param

from granmri_core.units import MIB

from .comparison import ComparisonState, ComparisonView
from .data import DEFAULT_MAX_UPLOAD_BYTES
from .state import EXAMPLE_DIR, SessionState
from .store import DataStore
from .views import DataControls, ExportControls, FitControls, Plots, StatusBar

__all__ = ["Dashboard", "create_app", "open_first_scene", "serve", "DEFAULT_PORT",
           "FIRST_SCENE", "FIRST_SCENE_FILES"]

DEFAULT_PORT = 5006
#: Headroom of the websocket message size over one upload chunk (bytes).
_WS_HEADROOM = 4 * MIB

_CSS = """
.granmri-error .alert { white-space: pre-wrap; word-break: break-word; }
"""
#: Sidebar width, px.
_SIDEBAR_PX = 300
_extension_loaded = False


def _extension() -> None:
    global _extension_loaded
    if not _extension_loaded:
        hv.extension("bokeh", logo=False)
        pn.extension("filedropper", raw_css=[_CSS], notifications=False)
        _extension_loaded = True


class Dashboard(pn.viewable.Viewer):
    """Sidebar (data, fit, export), the six plot panels of one session and, in a second tab,
    the comparison of DEM scenes with an experiment (:mod:`app.comparison`)."""

    store = param.ClassSelector(class_=DataStore)

    def __init__(self, **params):
        super().__init__(**params)
        s = self.store
        # a settings change, its fit and every panel it touches leave in one message
        s.batch = lambda: pn.io.hold(freeze=True)
        self.data = DataControls(store=s)
        self.fit = FitControls(store=s)
        self.export = ExportControls(store=s)
        self.status = StatusBar(store=s)
        self.plots = Plots(store=s)
        self.comparison = ComparisonView(state=ComparisonState(s.catalog, public=s.public))

    @property
    def state(self) -> SessionState:
        """The session's choices (``store.state``)."""
        return self.store.state

    def close(self) -> None:
        """Release the session's resources: worker thread, private upload folder."""
        self.data.close()
        self.comparison.close()
        self.store.close()

    def __panel__(self):
        header = pn.pane.Markdown(
            "### granmri — rheo-NMR velocimetry of granular flows", sizing_mode="stretch_width",
            margin=(0, 10))
        sidebar = pn.Column(self.data, self.fit, self.export, width=_SIDEBAR_PX,
                            styles={"background": "#f6f6f6", "padding": "4px"})
        tabs = pn.Tabs(("Profiles and fits", pn.Column(self.status, self.plots,
                                                       sizing_mode="stretch_width")),
                       ("Compare DEM scenes", self.comparison), dynamic=True,
                       sizing_mode="stretch_width")
        main = pn.Column(header, tabs, sizing_mode="stretch_width", min_width=400)
        # the page never needs a horizontal scroll bar: the plots wrap (app.views.Plots)
        return pn.Row(sidebar, main, sizing_mode="stretch_width",
                      styles={"max-width": "100vw", "overflow-x": "hidden"})


def create_app(paths: Iterable[str | os.PathLike] | None = None, *,
               max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES,
               load: Sequence[str] | bool | None = None) -> Dashboard:
    """Build one dashboard session.

    Parameters
    ----------
    paths : iterable of path-like, optional
        Folders and files to serve (default: the bundled ``example_experiments``).
    max_upload_bytes : int
        Upload size cap.
    load : sequence of str or bool, optional
        Served-file keys to load at start; ``True`` loads every served file;
        default: the files named directly in ``paths``.

    Returns
    -------
    Dashboard
        A Panel viewer; ``dashboard.store`` is its :class:`~app.store.DataStore`,
        ``dashboard.state`` its :class:`~app.state.SessionState`.
    """
    _extension()
    store = DataStore(paths, max_upload_bytes=max_upload_bytes)
    first_page = paths is None and load is None
    if load is None:
        load = list(store.catalog.files)
    elif load is True:
        load = store.catalog.keys()
    for key in load or ():
        store.load_file(key)
    if first_page:
        open_first_scene(store)
    dashboard = Dashboard(store=store)
    if first_page:
        dashboard.comparison.state.choose_bundled()
    return dashboard


#: The scene the bundled examples open on, and what of it is loaded (in this order).
FIRST_SCENE = "d060_U41_mu05"
FIRST_SCENE_FILES = ("experiment.h5", "simulated_translation.h5", "simulated_rotation.h5",
                     "simulated_both.h5", "dem_profile.csv")


def open_first_scene(store: DataStore) -> bool:
    """The first page on the bundled examples: the d060 scene, ready to read.

    Loads its experiment, the three simulated cases and the DEM profile, gives the
    experiment and case 3 the DEM profile as translational reference (so the ⟨ω²⟩
    panel has something to show), picks the experiment in the file picker and selects
    a voxel in the shear band. Returns False (and loads nothing) if the bundled scene
    is not served.
    """
    label = next((k for k, root in store.catalog.roots.items() if root == EXAMPLE_DIR.resolve()),
                 None)
    keys = [f"{label}/{FIRST_SCENE}/{name}" for name in FIRST_SCENE_FILES]
    if label is None or not all(k in store.catalog.keys() for k in keys):
        return False
    loaded = {}
    for key in keys:
        ds = store.load_file(key)
        if ds is not None:
            loaded[Path(key).name] = ds.name
    store.state.file = keys[0]
    exp, dem = loaded.get("experiment.h5"), loaded.get("dem_profile.csv")
    if exp is None:
        return False
    if dem is not None:
        for name in (exp, loaded.get("simulated_both.h5")):
            if name in store.state.fits:
                store.state.fits[name].translational = dem
    store.state.dataset = exp
    store.select_shear_band()
    store.state.message = (f"Scene {FIRST_SCENE}: the experiment, its three simulated cases and "
                           "the DEM profile; a voxel in the shear band is selected.")
    return True


def serve(paths: Iterable[str | os.PathLike] | None = None, port: int = DEFAULT_PORT,
          address: str = "127.0.0.1", show: bool = False, *,
          max_upload_bytes: int = DEFAULT_MAX_UPLOAD_BYTES, threaded: bool = False,
          **kwargs):
    """Serve the dashboard (blocking unless ``threaded``); return the server.

    Parameters
    ----------
    paths : iterable of path-like, optional
        Folders and files to serve (checked now, so a typo fails before serving).
    port : int
        TCP port (0: a free one, chosen here and printed by Panel).
    address : str
        Interface to bind; the default serves this machine only.
    show : bool
        Open a browser tab.
    threaded : bool
        Run the server in a background thread and return it (``server.stop()``).
    """
    paths = [Path(p) for p in (paths or [])]
    DataStore(paths).close()  # validate the paths (raises InputError) before binding
    _extension()
    if port == 0:  # pick the port now: the websocket origin check needs it
        with socket.socket() as sock:
            sock.bind((address, 0))
            port = sock.getsockname()[1]
    chunk = pn.widgets.FileDropper.chunk_size
    ws_max = max(chunk, MIB) + _WS_HEADROOM
    origins = [f"{address}:{port}"]
    if address in ("127.0.0.1", "localhost"):
        origins = [f"127.0.0.1:{port}", f"localhost:{port}"]

    def session():
        # no PATHs: the bundled examples, opening on the first scene
        app = create_app(paths or None, max_upload_bytes=max_upload_bytes)
        pn.state.on_session_destroyed(lambda ctx: app.close())
        return app

    return pn.serve({"/": session}, port=port, address=address, show=show, threaded=threaded,
                    title="granmri dashboard", websocket_max_message_size=ws_max,
                    allow_websocket_origin=origins, **kwargs)
