"""Dashboard update latency: one setting change -> re-fit and plot update, 512 voxels.

What a user waits for after moving the window slider (or changing the model, the
fit target, the radius with the rotation model, the translational reference, or
the selected voxel), measured server-side on the real layout: the Panel app is
rendered into a Bokeh document (as ``granmri serve`` does for a browser) and each
change goes through the same parameter watchers. Split into the re-fit
(``DataStore.refit``: :func:`granmri_core.processing.process.process` for the data set
whose settings changed), the profile panels, and the per-voxel panels (heat map, signal,
phase, p_max scan; a served session sends all panels in one message on the next tick). The
baseline is the core alone, ``process()`` with the same settings, timed in the same run.
Browser-side drawing is not included (it runs in parallel on the client).

Every timed change uses settings not seen before (the store caches fits), except the
"revisit" row, which returns to cached settings. The target is 150 ms per change. A radius
change re-uses the exact-Rot window fits of the previous radius (the model depends on R and
<omega^2> only through R^2 <omega^2>: :func:`granmri_core.processing.reuse_fits`, on in the
dashboard), so its re-fit is a rescaling; "core alone" is ``process()`` with that off, the
full fit.

The browser table (:func:`browser_latency`, headless Debian chromium through playwright)
measures a window and a model change on the first page from the widget to the last
data-source update the page receives (target 300 ms), against the page with the profile
panels of before (HoloViews DynamicMaps, :class:`_HoloViewsProfiles`) in the same run.

Run alone with ``python -m benchmarks.app [--quick]``.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import pandas as pd

from ._common import fmt, markdown_table, pyplot, save_figure

__all__ = ["run"]

N_VOXEL, N_P = 512, 64
TARGET_S = 0.150
#: Issue 16: a voxel click, click to the last data-source update (browser), 4 signals + DEM.
VOXEL_TARGET_S = 0.200
RADIUS = 0.22e-3


def _signal():
    from granmri_core.formats.hdf5 import PFGSignal
    from granmri_core.signal.models import signal as model_signal

    gen = np.random.default_rng(2019)
    p = np.linspace(-330.0, 330.0, N_P)
    y = np.linspace(0.06e-3, 7.6e-3, N_VOXEL)
    v = 0.041 * np.exp(-y / 1.5e-3)
    var = 40e-6 * np.exp(-y / 1.2e-3) + 0.5e-6
    s = 1000.0 * model_signal(p[None, :], v[:, None], var[:, None], RADIUS,
                              (500.0 * np.exp(-y / 1.2e-3))[:, None])
    s = s + 3.0 * (gen.standard_normal(s.shape) + 1j * gen.standard_normal(s.shape))
    return PFGSignal(signal=s * np.exp(0.3j), p=p, position=y,
                     attrs={"source": "experiment", "particle_radius_m": RADIUS})


def _dem() -> pd.DataFrame:
    y = np.linspace(0.1, 7.5, 60)
    trans = 28.0 * np.exp(-y / 1.2) + 0.35
    return pd.DataFrame({"position_mm": y, "velocity_mm_per_s": 41.0 * np.exp(-y / 1.5),
                         "variance_mm2_per_s2": trans, "variance_err_mm2_per_s2": 0.03 * trans,
                         "omega_variance_rad2_per_s2": 500.0 * np.exp(-y / 1.2)})


def _app():
    import panel as pn
    from bokeh.document import Document

    from granmri_app.data import DataSet
    from granmri_app.main import create_app

    app = create_app([])
    store = app.store
    store.add(DataSet(name="experiment", kind="signal", role="experiment", signal=_signal()))
    store.add(DataSet(name="dem", kind="profile", role="DEM average", frame=_dem()))
    pn.panel(app).get_root(Document())
    return app


def _changes(n: int):
    """(label, list of n parameter updates, core kwargs of each or None) per change kind."""
    windows = np.linspace(90.0, 300.0, 4 * n + 4)
    it = iter(windows)
    rows = []
    rows.append(("window p_max (fixed)",
                 [{"auto_window": False, "p_max": float(next(it))} for _ in range(n)], "window"))
    rows.append(("model gaussian → parabola",
                 [[{"model": "gaussian", "p_max": float(next(it))}, {"model": "parabola"}]
                  for _ in range(n)], "model"))
    rows.append(("fit on real → magnitude",
                 [[{"fit_on": "real", "p_max": float(next(it))}, {"fit_on": "magnitude"}]
                  for _ in range(n)], "fit_on"))
    rows.append(("radius (rotation model)",
                 [[{"model": "rotation", "fit_on": "real", "p_max": 150.0},
                   {"radius_mm": 0.20 + 0.004 * i}] for i in range(n)], "radius"))
    rows.append(("translational reference (DEM)",
                 [[{"model": "rotation", "translational": "none", "p_max": float(next(it))},
                   {"translational": "dem"}] for _ in range(n)], "reference"))
    rows.append(("automatic window", [[{"model": "gaussian", "fit_on": "real",
                                        "translational": "none", "auto_window": False,
                                        "p_max": 120.0 + i}, {"auto_window": True}]
                                      for i in range(n)], "auto"))
    rows.append(("voxel selection (no re-fit)", [{"voxel": 40 + 7 * i} for i in range(n)],
                 "voxel"))
    return rows


def _time_change(app, steps) -> tuple[float, float, float, float]:
    """Apply the set-up steps, then time the last one: (total, fit, profiles, voxel panels)."""
    store, plots = app.store, app.plots
    steps = steps if isinstance(steps, list) else [steps]
    for setup in steps[:-1]:
        _apply(store, setup)
    store._cache.clear()  # an unseen setting: the fit is really computed
    store.last_update_s = 0.0
    start = time.perf_counter()
    _apply(store, steps[-1])
    total = time.perf_counter() - start
    fit = store.last_update_s
    profiles = plots.last_profiles_s
    return total, fit, profiles, max(plots.last_render_s - profiles, 0.0)


def _apply(store, setup: dict) -> None:
    """One change: the voxel is a session choice, the rest the shown data set's settings."""
    setup = dict(setup)
    if "voxel" in setup:
        store.state.voxel = setup.pop("voxel")
    if setup:
        store.state.fit.param.update(**setup)


def _core_time(app) -> float:
    """``process()`` alone with the shown data set's settings, kept fits off (a full fit)."""
    from granmri_app.store import compute_profile
    from granmri_core.processing import reuse_fits

    store = app.store
    ds = store.datasets[store.state.dataset]
    was = reuse_fits(False, forget=False)
    try:
        start = time.perf_counter()
        compute_profile(ds.signal, translational=store.reference_for(ds.name),
                        **store.settings())
        return time.perf_counter() - start
    finally:
        reuse_fits(was)


def _voxel_app():
    """The first page's shape: an experiment, its three simulated cases, a DEM profile."""
    import panel as pn
    from bokeh.document import Document

    from granmri_app.data import CASE_ROLES, DataSet
    from granmri_app.main import create_app

    app = create_app([])
    store = app.store
    for name, role in (("experiment", "experiment"), *((r, r) for r in CASE_ROLES.values())):
        store.add(DataSet(name=name, kind="signal", role=role, signal=_signal()))
    store.add(DataSet(name="dem", kind="profile", role="DEM average", frame=_dem()))
    store.state.fits["experiment"].translational = "dem"
    store.state.dataset = "experiment"
    doc = Document()
    pn.panel(app).get_root(doc)
    return app, doc


def _old_voxel_path(app, doc):
    """What a voxel change did before issue 16's fix, rebuilt here as the baseline: the
    whole profile table and every profile panel's data recomputed (no panel changes),
    and the four per-voxel HoloViews overlays (heat-map marker, signal, phase, window
    scan) rebuilt and re-rendered through their DynamicMaps."""
    import math

    import panel as pn

    from granmri_app import plotdata
    from granmri_app.elements import (
        PROFILE_PANELS,
        profile_data,
        scan_element,
        voxel_marker,
        voxel_phase_element,
        voxel_signal_element,
    )
    from granmri_app.views import _Live

    store = app.store
    lives = [_Live(lambda d: voxel_marker(math.nan if d is None else d)),
             _Live(lambda d: voxel_signal_element(*(d or (None, True)))),
             _Live(voxel_phase_element), _Live(scan_element)]
    pn.Column(*(pn.pane.HoloViews(x.dmap, linked_axes=False) for x in lives)).get_root(doc)

    def change():
        table = plotdata.profile_table(store.datasets, store.results,
                                       lambda n: store.fit_of(n).radius_mm * 1e-3)
        names = list(dict.fromkeys(table["dataset"]))
        for col, err, _ in PROFILE_PANELS:
            profile_data(table, names, col, err, store.state.dataset, store.state.log_y)
        v = store.voxel_data()
        for live, data in zip(lives, (v["position_mm"], (v, True), v, store.scan_data()),
                              strict=True):
            live.push(data)
    return change


def _voxel_rows(n: int):
    """Voxel clicks on 4 signals + a DEM profile: the old path and today's, same run."""
    import granmri_app.plotdata as plotdata_module
    import granmri_app.store as store_module

    app, doc = _voxel_app()
    store = app.store
    counts = {"fit": 0, "table": 0}
    real_fit, real_table = store_module.compute_profile, plotdata_module.profile_table

    def fit(*a, **k):
        counts["fit"] += 1
        return real_fit(*a, **k)

    def table(*a, **k):
        counts["table"] += 1
        return real_table(*a, **k)

    store_module.compute_profile, plotdata_module.profile_table = fit, table
    try:
        old = _old_voxel_path(app, doc)
        rows = []
        for label, step in (("before: profile table + panels rebuilt, HoloViews voxel panels",
                             old),
                            ("now: per-voxel Bokeh sources only", None)):
            samples = []
            counts.update(fit=0, table=0)
            for i in range(n):
                if step is None:
                    start = time.perf_counter()
                    store.state.voxel = 40 + 13 * i
                else:  # the store's voxel moves (untimed), then the old page update
                    store.state.voxel = 40 + 13 * i
                    start = time.perf_counter()
                    step()
                samples.append(time.perf_counter() - start)
            rows.append((label, fmt(1e3 * statistics.median(samples)),
                         fmt(1e3 * min(samples)), f"{counts['fit'] / n:g}",
                         f"{counts['table'] / n:g}",
                         "yes" if statistics.median(samples) <= VOXEL_TARGET_S else "no"))
    finally:
        store_module.compute_profile, plotdata_module.profile_table = real_fit, real_table
        store.close()
    return rows


# --------------------------------------------------------------------------- in the browser
#: Window / model change, widget to the last data-source update in the browser (issue 16).
BROWSER_TARGET_S = 0.300
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--disable-quic"]

#: JS: record the time of every data-source change the server sends (a source's data, a
#: renderer's or a pane's model swapped in) and of the user's last key / pointer release.
_RECORD = """
() => {
  window.__changes = [];
  const watched = new Set(["data", "data_source", "renderers", "object", "objects",
                           "children"]);
  for (const doc of window.Bokeh.documents) {
    doc.on_change((ev) => {
      const events = ev.events ?? [ev];  // a batch of events or one
      for (const e of events) {
        const kind = e.constructor?.name ?? "";
        const model = e.model?.type ?? "";
        if (model === "ColumnDataSource" || kind.startsWith("Column")
            || watched.has(e.attr)) {
          window.__changes.push(performance.now());
          return;
        }
      }
    }, true);
  }
  const mark = () => { window.__start = performance.now(); };
  document.addEventListener("keydown", (e) => {
    if (e.key === "Enter" || e.key === "ArrowRight") mark();
  }, true);
  document.addEventListener("pointerup", mark, true);
  return 0;
}
"""

#: JS: ms from the user's action to the last recorded change, once none came for a while.
_SETTLED = """
(quiet) => {
  const c = window.__changes.filter(t => t >= window.__start);
  if (!c.length) return null;
  const last = c[c.length - 1];
  return performance.now() - last > quiet ? last - window.__start : null;
}
"""


class _HoloViewsProfiles:
    """Before: the profile panels as HoloViews DynamicMaps re-rendered on every change (the
    page's code until the Bokeh sources were updated in place), kept as the baseline."""

    @staticmethod
    def install(plots) -> None:
        import types

        import panel as pn

        from granmri_app.elements import profile_element
        from granmri_app.views import _Live

        plots.profiles = [pn.pane.HoloViews(linked_axes=False) for _ in plots.profiles]
        plots._legacy_key = None

        def _update_profiles(self):
            from granmri_app.elements import KURTOSIS_PANEL, PROFILE_PANELS, WINDOW_PANEL
            from granmri_app.elements import profile_data as pdata

            s = self.store
            table = s.profile_table()
            inventory = tuple(dict(zip(table["dataset"], table["role"], strict=True)).items())
            key = (inventory, s.state.log_y)
            names = [n for n, _ in inventory]
            data = [pdata(table, names, col, err, s.state.dataset, s.state.log_y)
                    for col, err, _ in PROFILE_PANELS]
            fit = s.fit_of()
            self.profiles[KURTOSIS_PANEL].visible = fit.model == "cumulant"
            self.profiles[WINDOW_PANEL].visible = fit.auto_window
            self._inventory = key
            if key == self._legacy_key:
                for live, d in zip(self._legacy_live, data, strict=True):
                    live.push(d)
                return
            self._legacy_key = key
            roles, cache = dict(inventory), {}
            self._legacy_live = [_Live(lambda d, k=k: profile_element(d, roles, k, cache),
                                       data=d) for k, d in enumerate(data)]
            for pane, live in zip(self.profiles, self._legacy_live, strict=True):
                pane.object = live.dmap

        plots._update_profiles = types.MethodType(_update_profiles, plots)
        plots._update_profiles()


def _serve(legacy: bool):
    """A threaded server of the first page (bundled examples); legacy: the old panels."""
    import socket

    import panel as pn

    from granmri_app.main import create_app

    def session():
        app = create_app()
        if legacy:
            _HoloViewsProfiles.install(app.plots)
        return app

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    server = pn.serve({"/": session}, port=port, address="127.0.0.1", show=False,
                      threaded=True, allow_websocket_origin=[f"127.0.0.1:{port}"])
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                break
        time.sleep(0.1)
    return server, f"http://127.0.0.1:{port}/"


def browser_latency(browser, url: str, n: int = 5, quiet_s: float = 1.5,
                    timeout_s: float = 180.0) -> dict[str, list[float]]:
    """Window and model changes on the first page in ``browser`` (playwright), ms each.

    Returns ``{"window": [...], "model": [...], "voxel": [...]}``: from the Enter in the
    p_max box, the click on a model button or the arrow key on the voxel slider (the next
    voxel) to the last data-source update the page received (no further one for
    ``quiet_s``). Each window is one not fitted before (the fit is computed).
    """
    ctx = browser.new_context(viewport={"width": 1600, "height": 1000})
    pg = ctx.new_page()
    pg.set_default_timeout(timeout_s * 1000)
    out: dict[str, list[float]] = {"window": [], "model": [], "voxel": []}
    try:
        pg.goto(url)
        pg.wait_for_function("window.Bokeh !== undefined && Bokeh.documents.length > 0")
        pg.get_by_text("Showing experiment (scene d060_U41_mu05)").wait_for()
        pg.locator(".bk-Canvas").nth(8).wait_for()
        time.sleep(3.0)  # the first draw settles
        pg.get_by_role("checkbox").first.uncheck()  # fixed window: the p_max box appears
        box = pg.get_by_label("p_max (s/m)")
        box.wait_for()
        time.sleep(2.0)
        pg.evaluate(_RECORD)

        def measure() -> float:
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline:
                got = pg.evaluate(_SETTLED, 1e3 * quiet_s)
                if got is not None:
                    return float(got)
                time.sleep(0.1)
            raise TimeoutError("no data-source update reached the page")

        models = ["gaussian", "parabola", "cumulant"]
        for i in range(n + 1):  # the first of each is a warm-up
            box.fill(f"{110 + 7 * i}")
            box.press("Enter")
            ms = measure()
            if i:
                out["window"].append(ms)
            pg.get_by_role("button", name=models[i % 3], exact=True).click()
            ms = measure()
            if i:
                out["model"].append(ms)
        handle = pg.locator(".bk-input-group", has=pg.locator(
            ".bk-slider-title", has_text="Voxel")).locator(".noUi-handle")
        for i in range(n + 1):
            handle.focus()
            handle.press("ArrowRight")
            ms = measure()
            if i:
                out["voxel"].append(ms)
    finally:
        ctx.close()
    return out


def _browser_rows(n: int) -> list[tuple]:
    """Before (HoloViews panels) and now, in the same run; [] without chromium."""
    if not os.access(CHROMIUM, os.X_OK):
        return []
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return []
    rows = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            for label, legacy in (("before: HoloViews profile panels re-rendered", True),
                                  ("now: Bokeh sources updated in place", False)):
                server, url = _serve(legacy)
                try:
                    got = browser_latency(browser, url, n)
                finally:
                    server.stop()
                for what, samples in got.items():
                    med = statistics.median(samples)
                    target = VOXEL_TARGET_S if what == "voxel" else BROWSER_TARGET_S
                    rows.append((f"{what} change — {label}", fmt(med), fmt(min(samples)),
                                 fmt(max(samples)), f"yes (≤ {1e3 * target:.0f})"
                                 if med <= 1e3 * target else f"no (> {1e3 * target:.0f})"))
        finally:
            browser.close()
    return rows


def run(quick: bool = False) -> str:
    """Time every kind of setting change; print and return the table, write the PNG."""
    n = 3 if quick else 9
    app = _app()
    rows, bars = [], []
    for label, steps_list, _kind in _changes(n):
        samples, cores = [], []
        for steps in steps_list:
            samples.append(_time_change(app, steps))
            cores.append(_core_time(app) if label != "voxel selection (no re-fit)" else 0.0)
        med = [statistics.median(s[k] for s in samples) for k in range(4)]
        best = min(s[0] for s in samples)
        core = statistics.median(cores)
        rows.append((label, fmt(1e3 * med[0]), fmt(1e3 * best), fmt(1e3 * med[1]),
                     fmt(1e3 * med[2]), fmt(1e3 * med[3]), fmt(1e3 * core),
                     "yes" if med[1] + med[2] <= TARGET_S else "no"))
        bars.append((label, med[1], med[2], med[3]))
    # revisiting cached settings: no fit, only the plots
    fit = app.state.fit
    fit.param.update(model="gaussian", fit_on="real", translational="none",
                       auto_window=False, p_max=150.0)
    fit.p_max = 151.0
    samples = []
    for i in range(n):
        start = time.perf_counter()
        fit.p_max = 150.0 if i % 2 == 0 else 151.0
        samples.append((time.perf_counter() - start, app.store.last_update_s,
                        app.plots.last_profiles_s))
    med = [statistics.median(s[k] for s in samples) for k in range(3)]
    rows.append(("revisit cached window", fmt(1e3 * med[0]),
                 fmt(1e3 * min(s[0] for s in samples)), fmt(1e3 * med[1]), fmt(1e3 * med[2]),
                 fmt(1e3 * max(med[0] - med[1] - med[2], 0.0)), "0",
                 "yes" if med[1] + med[2] <= TARGET_S else "no"))
    bars.append(("revisit cached window", med[1], med[2], max(med[0] - med[1] - med[2], 0.0)))
    app.store.close()
    voxel_rows = _voxel_rows(n)
    browser_rows = _browser_rows(max(n, 5))

    headers = ["change (512 voxels × 64 p)", "total median (ms)", "total best (ms)",
               "re-fit (ms)", "profile panels (ms)", "voxel panels (ms)", "core alone (ms)",
               "profiles ≤ 150 ms"]
    table = markdown_table(headers, rows, align="lrrrrrrl")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    voxel_table = markdown_table(
        [f"voxel click, 4 signals + DEM ({N_VOXEL} voxels × {N_P} p)", "median (ms)",
         "best (ms)", "fits per click", "profile tables per click", "≤ 200 ms"],
        voxel_rows, align="lrrrrl")
    browser_table = markdown_table(
        ["first page (d060 scene, 5 data sets), chromium", "median (ms)", "best (ms)",
         "worst (ms)", "target (ms)"], browser_rows, align="lrrrl") if browser_rows \
        else "(no /usr/bin/chromium or playwright: not measured)"
    print(table)
    print(voxel_table)
    print(browser_table)
    print(f"load average (1 min) during the run: {load:.2f}")

    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.5, 4.2))
    labels = [b[0] for b in bars]
    y = np.arange(len(bars))
    left = np.zeros(len(bars))
    for k, (name, color) in enumerate((("re-fit (core)", "#1f77b4"),
                                       ("profile panels", "#2ca02c"),
                                       ("voxel panels (next tick)", "#bbbbbb")), start=1):
        width = np.array([1e3 * b[k] for b in bars])
        ax.barh(y, width, left=left, color=color, label=name)
        left += width
    ax.axvline(1e3 * TARGET_S, color="#d62728", ls="--", label="150 ms target")
    ax.set_yticks(y, labels)
    ax.invert_yaxis()
    ax.set_xlabel("median server-side latency per change (ms)")
    ax.set_title(f"Dashboard update latency, {N_VOXEL} voxels × {N_P} p (load {load:.1f})")
    ax.legend(fontsize=8, loc="lower right")
    path = save_figure(fig, "app.png")
    print(f"wrote {path}")
    return (
        "## app: dashboard update latency\n\n"
        f"One setting change on {N_VOXEL} voxels × {N_P} p values (plus one DEM profile), "
        "server-side on the rendered layout; medians of "
        f"{n} changes to unseen settings (fit cache cleared). The profiles are what the target "
        "covers (re-fit + profile panels); the per-voxel panels follow one tick later in a "
        "served session. 'core alone' is `process()` with the same settings. Load average "
        f"during the run: {load:.2f} on {os.cpu_count()} CPUs.\n\n"
        f"{table}\n\n"
        "A voxel click (issue 16) on the first page's shape - an experiment, its three "
        "simulated cases and a DEM profile - server-side, the old page update (rebuilt "
        "here as the baseline) against today's, medians of "
        f"{n} clicks in the same run:\n\n{voxel_table}\n\n"
        "In the browser (issue 16), on the first page: from the Enter in the p_max box or the "
        "click on a model button to the last data-source update the page receives, medians of "
        f"{max(n, 5)} changes to windows not fitted before; 'before' serves the same page with "
        "the profile panels as HoloViews DynamicMaps re-rendered on each change (the page's "
        "code before the in-place Bokeh sources), in the same run:\n\n"
        f"{browser_table}\n\n![app latency](app.png)\n")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    run(quick=parser.parse_args().quick)
