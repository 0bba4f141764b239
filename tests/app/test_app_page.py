"""The first page in headless Debian chromium: layout, offline figure, uploads (issue 16).

One server on the bundled examples (``granmri serve`` without arguments) and one
browser for the module. The page must open on the d060 scene with a shear-band voxel
selected (item 12), fit 1366x768 and 1920x1080 without a horizontal scroll bar (item 9),
say "refused" - never "Upload complete" - for a refused upload (item 11); the exported
figure HTML must draw with every network request refused (item 3).

Screenshots go to the test's tmp folder; with ``GRANMRI_DOC_SCREENSHOTS=1`` also to
``docs/`` (the README's pictures of the first page).
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import time
from pathlib import Path

import pytest
from conftest import REPO

pytestmark = [pytest.mark.browser, pytest.mark.slow]

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--disable-quic"]
TIMEOUT_S = 180.0  # a first page fits five data sets; the test machine is shared
SIZES = ((1366, 768), (1920, 1080))
TIMINGS: dict[str, float] = {}


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@pytest.fixture(scope="module")
def server():
    import panel as pn

    from granmri_app.main import create_app

    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"{CHROMIUM} not installed (apt-get install chromium)")
    port = _free_port()
    srv = pn.serve({"/": lambda: create_app()}, port=port, address="127.0.0.1", show=False,
                   threaded=True, allow_websocket_origin=[f"127.0.0.1:{port}"])
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                break
        time.sleep(0.1)
    yield f"http://127.0.0.1:{port}/"
    srv.stop()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield b
        b.close()


def open_page(browser, url, width, height):
    ctx = browser.new_context(viewport={"width": width, "height": height},
                              accept_downloads=True)
    pg = ctx.new_page()
    pg.set_default_timeout(TIMEOUT_S * 1000)
    start = time.monotonic()
    pg.goto(url)
    pg.wait_for_function("window.Bokeh !== undefined && Bokeh.documents.length > 0")
    pg.get_by_text("Showing experiment (scene d060_U41_mu05)").wait_for()
    pg.locator(".bk-Canvas").nth(8).wait_for()  # the nine plots of the first page
    TIMINGS[f"first page {width}x{height} (s)"] = time.monotonic() - start
    return ctx, pg


def _settle(pg, seconds=2.0):
    """Wait until the page's width stops changing (plots resize after their first draw)."""
    last, stable_since = None, time.monotonic()
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:
        now = pg.evaluate("document.documentElement.scrollWidth")
        if now != last:
            last, stable_since = now, time.monotonic()
        elif time.monotonic() - stable_since > seconds:
            return
        time.sleep(0.2)


@pytest.mark.parametrize("width, height", SIZES)
def test_first_page_fits_without_horizontal_scroll(browser, server, tmp_path, width, height):
    ctx, pg = open_page(browser, server, width, height)
    try:
        _settle(pg)
        sizes = pg.evaluate("[document.documentElement.scrollWidth, document.body.scrollWidth,"
                            " window.innerWidth]")
        assert sizes[0] <= sizes[2] and sizes[1] <= sizes[2], sizes
        # results above the fold: the voxel summary and the first row of plots
        summary = pg.locator(".granmri-voxel").first.bounding_box()
        first_plot = pg.locator(".bk-Canvas").first.bounding_box()
        assert summary["y"] < height and first_plot["y"] + first_plot["height"] < height
        # every plot inside the window
        canvases = pg.locator(".bk-Canvas").all()  # playwright's locators pierce shadow roots
        assert len(canvases) >= 9
        for canvas in canvases:
            box = canvas.bounding_box()
            assert box["x"] >= 0 and box["x"] + box["width"] <= width + 1, box
        # the first page: the d060 scene, a shear-band voxel (not voxel 0), user terms
        summary_text = pg.get_by_text(re.compile(r"^Voxel \d+ at ")).first.inner_text()
        assert summary_text.startswith("Voxel ") and not summary_text.startswith("Voxel 0 ")
        assert "v = nan" not in summary_text
        assert pg.get_by_text("last fit:", exact=False).count() == 0
        assert pg.get_by_text("a voxel in the shear band is selected", exact=False).count()
        shot = tmp_path / f"dashboard_{width}x{height}.png"
        pg.screenshot(path=shot)
        if os.environ.get("GRANMRI_DOC_SCREENSHOTS"):
            shutil.copy(shot, REPO / "docs" / shot.name)
    finally:
        ctx.close()


def test_figure_html_draws_offline_and_refused_upload_says_so(browser, server, tmp_path):
    ctx, pg = open_page(browser, server, 1366, 768)
    try:
        with pg.expect_download() as info:
            pg.get_by_role("button", name="Figure HTML (offline)").click()
        download = info.value
        assert download.suggested_filename == "d060_U41_mu05_experiment_figure.html"
        html = tmp_path / download.suggested_filename
        download.save_as(html)
        # a refused upload: the server's verdict, never the dropper's "Upload complete"
        pg.locator("input[type=file]").first.set_input_files(files=[{
            "name": "broken.h5", "mimeType": "application/x-hdf5",
            "buffer": b"this is not an HDF5 file" * 10}])
        pg.get_by_text("broken.h5: refused", exact=False).wait_for()
        time.sleep(1.0)
        assert pg.get_by_text("Upload complete").count() == 0
        alert = pg.get_by_text("Upload of 'broken.h5' refused", exact=False).inner_text()
        assert "/tmp" not in alert and "granmri-uploads" not in alert
    finally:
        ctx.close()
    offline = browser.new_context(viewport={"width": 1600, "height": 1200})
    try:
        requested = []

        def refuse(route):
            requested.append(route.request.url)
            route.abort()

        offline.route("http://**/*", refuse)
        offline.route("https://**/*", refuse)
        pg = offline.new_page()
        pg.set_default_timeout(TIMEOUT_S * 1000)
        errors = []
        pg.on("pageerror", lambda err: errors.append(str(err)))
        start = time.monotonic()
        pg.goto(Path(html).as_uri())
        pg.wait_for_function("window.Bokeh !== undefined && Bokeh.documents.length > 0")
        pg.locator(".bk-Canvas").nth(8).wait_for()
        TIMINGS["offline figure HTML draws (s)"] = time.monotonic() - start
        assert requested == [] and errors == []
    finally:
        offline.close()


#: JS: ms from the last pointerup to the signal panel's title naming another voxel (the
#: per-voxel sources change in the same message), polled once per frame.
_CLICK_LATENCY = """
() => { new Promise(resolve => {
  const titles = [];
  for (const doc of window.Bokeh.documents) for (const m of doc._all_models.values())
    if (m.type === "Title" && typeof m.text === "string" && m.text.startsWith("Voxel "))
      titles.push(m);
  const before = titles.map(t => t.text);
  const start = performance.now();
  const check = () => {
    if (titles.some((t, i) => t.text !== before[i])) resolve(performance.now() - window.__up);
    else if (performance.now() - start > 20000) resolve(-1);
    else requestAnimationFrame(check);
  };
  window.__latency = null;
  check();
}).then(ms => { window.__latency = ms; }); return 0; }
"""


def test_voxel_click_latency(browser, server):
    """Issue 16: click on the heat map -> the voxel's panels updated (median of 7 clicks;
    reported, not asserted: the test machine is shared)."""
    import statistics

    ctx, pg = open_page(browser, server, 1600, 1000)
    try:
        _settle(pg)
        pg.evaluate("() => document.addEventListener('pointerup', "
                    "() => { window.__up = performance.now(); }, true)")
        box = pg.locator(".bk-Canvas").first.bounding_box()
        samples = []
        for i in range(8):
            pg.evaluate(_CLICK_LATENCY)
            pg.mouse.click(box["x"] + box["width"] * 0.4,
                           box["y"] + box["height"] * (0.2 + 0.07 * i))
            pg.wait_for_function("window.__latency !== null")
            samples.append(pg.evaluate("window.__latency"))
            time.sleep(0.3)
        assert all(ms > 0 for ms in samples)  # every click selected another voxel
        TIMINGS["voxel click -> panels updated, median of 7 (ms)"] = statistics.median(
            samples[1:])
    finally:
        ctx.close()


def test_window_and_model_change_latency(browser, server):
    """Issue 16: a window or model change on the first page -> the last data-source update
    in the browser (medians of 5 each, :func:`benchmarks.app.browser_latency`; reported
    with the page timings; asserted only far above the 300 ms target, the machine being
    shared: the HoloViews panels this replaced took 3-7 s here)."""
    import statistics
    import sys

    sys.path.insert(0, str(REPO))
    from benchmarks.app import browser_latency

    got = browser_latency(browser, server, n=5)
    for what, samples in got.items():
        assert len(samples) == 5 and all(ms > 0 for ms in samples), (what, samples)
        median = statistics.median(samples)
        TIMINGS[f"{what} change -> last data-source update, median of 5 (ms)"] = median
        assert median < 2000.0, (what, samples)


def test_report_timings():
    """Print what the browser measured (pytest -s shows it; the report quotes it)."""
    for name, value in TIMINGS.items():
        print(f"{name}: {value:.2f}")
