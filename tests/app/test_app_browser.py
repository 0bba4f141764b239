"""The served dashboard in headless Debian chromium (playwright's sync API).

One server and one page for the module (the steps build on each other, in file
order): load an example, check the plotted variance profile is the core's, change
the window and see the plot follow, select a voxel by clicking the heat map, upload
a bad file and see the error, download the CSV and compare it byte for byte with
``granmri process`` for the same settings. Screenshots go to the tests' tmp paths.

The plotted numbers are read from the page's Bokeh ColumnDataSources
(``window.Bokeh.documents``), i.e. what the browser actually draws.
"""

from __future__ import annotations

import os
import re
import socket
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import scene_signal

from granmri_core.formats.hdf5 import (
    Geometry,
    Trajectories,
    write_signal,
    write_trajectories,
)
from granmri_core.processing.process import process

pytestmark = pytest.mark.browser

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run",
                 "--disable-quic"]
TIMEOUT_S = 60.0  # the first page load is slow on a loaded machine (two suites at once)

#: JS: every profile layer the page draws, by legend entry: {dataset, x, y}. A legend
#: label is "<data set>" or "<data set> — <role>"; its renderers' sources hold the data.
_READ_CURVES = """
(column) => {
  const out = [];
  for (const doc of window.Bokeh.documents) {
    for (const m of doc._all_models.values()) {
      if (m.type !== "LegendItem") continue;
      const label = typeof m.label === "string" ? m.label : (m.label.value ?? "");
      for (const r of m.renderers) {
        const d = r.data_source ? r.data_source.data : undefined;
        if (d === undefined || d[column] === undefined || d.position_mm === undefined
            || d.value_end !== undefined) continue;  // skip the error-bar segments
        out.push({dataset: label.split(" — ")[0], x: Array.from(d.position_mm),
                  y: Array.from(d[column])});
      }
    }
  }
  return out;
}
"""


#: JS: mute (as a legend click does) or read the muted state of a data set's layers.
_MUTE = """
([name, mute]) => {
  const states = [];
  for (const doc of window.Bokeh.documents) {
    for (const m of doc._all_models.values()) {
      if (m.type !== "LegendItem") continue;
      const label = typeof m.label === "string" ? m.label : (m.label.value ?? "");
      if (label.split(" — ")[0] !== name) continue;
      for (const r of m.renderers) {
        if (mute !== null) r.muted = mute;
        states.push(r.muted);
      }
    }
  }
  return states;
}
"""


def make_trajectories(n_particle=150) -> Trajectories:
    """Spheres in a 2 mm box drifting along x with a velocity spread growing with y."""
    gen = np.random.default_rng(5)
    t = np.arange(2)[:, None] * 0.1 + np.linspace(0.0, 5e-3, 11)[None, :]
    x0 = gen.uniform([-1e-3, 0.2e-3, -1e-3], [1e-3, 1.8e-3, 1e-3], size=(2, 1, n_particle, 3))
    v = np.zeros_like(x0)
    v[..., 0] = 0.01 + gen.normal(0.0, 1.0, size=x0.shape[:3]) * 0.004 * x0[..., 1] / 1e-3
    pos = x0 + v * (t - t[:, :1])[:, :, None, None]
    omega = np.broadcast_to(gen.normal(0.0, 30.0, size=x0.shape), pos.shape).copy()
    box = Geometry("box", box_min=(-1e-3, 0.0, -1e-3), box_max=(1e-3, 2e-3, 1e-3))
    return Trajectories(time=t, position=pos, omega=omega, radius=np.full(n_particle, 0.2e-3),
                        geometry=box, velocity=np.broadcast_to(v, pos.shape).copy())


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def serve_threaded(app):
    """Serve ``app`` (a session factory) on a free local port: (url, server to stop)."""
    import panel as pn

    port = free_port()
    server = pn.serve({"/": app}, port=port, address="127.0.0.1", show=False, threaded=True,
                      allow_websocket_origin=[f"127.0.0.1:{port}"])
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline:  # the thread binds asynchronously
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                break
        time.sleep(0.1)
    return f"http://127.0.0.1:{port}/", server


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """Data folder and a running server (stopped at teardown)."""

    from granmri_app.main import create_app

    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"{CHROMIUM} not installed (apt-get install chromium)")
    data = tmp_path_factory.mktemp("examples")
    sig = _browser_signal()
    write_signal(data / "experiment.h5", sig)
    y = np.linspace(0.1, 7.5, 30)
    pd.DataFrame({"position_mm": y, "velocity_mm_per_s": 17 * np.exp(-y / 1.5),
                  "variance_mm2_per_s2": 28 * np.exp(-y / 1.2) + 0.7,
                  "variance_err_mm2_per_s2": 0.5 + 0 * y}).to_csv(data / "dem.csv", index=False)
    write_trajectories(data / "traj.h5", make_trajectories())
    import shutil

    from conftest import REPO

    shutil.copytree(REPO / "example_experiments" / "d060_U41_mu05" / "paravision_scan",
                    data / "d060" / "paravision_scan")  # a scan folder in the picker
    url, server = serve_threaded(lambda: create_app([data]))
    yield {"url": url, "data": data, "signal": sig}
    server.stop()


@pytest.fixture(scope="module")
def app_page(served, tmp_path_factory):
    from playwright.sync_api import sync_playwright

    shots = tmp_path_factory.mktemp("screenshots")
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        context = browser.new_context(viewport={"width": 1600, "height": 1250},
                                      accept_downloads=True)
        pg = context.new_page()
        pg.set_default_timeout(TIMEOUT_S * 1000)
        pg.shots = shots
        pg.goto(served["url"])
        pg.wait_for_function("window.Bokeh !== undefined && Bokeh.documents.length > 0")
        pg.get_by_role("button", name="Load").wait_for()
        yield pg
        context.close()
        browser.close()


def curves(pg, column: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for c in pg.evaluate(_READ_CURVES, column):
        if c["dataset"] is not None:
            out[c["dataset"]] = (np.array(c["x"], dtype=float), np.array(c["y"], dtype=float))
    return out


def wait_for_curve(pg, name: str, column: str, want_x, want_y) -> None:
    """Poll the page until data set ``name``'s plotted curve equals the expected values."""
    keep = np.isfinite(want_x) & np.isfinite(want_y)
    deadline, got = time.monotonic() + TIMEOUT_S, None
    while time.monotonic() < deadline:
        got = curves(pg, column).get(name)
        if got is not None and got[1].shape == want_y[keep].shape \
                and np.allclose(got[0], want_x[keep], rtol=1e-12, atol=0) \
                and np.allclose(got[1], want_y[keep], rtol=1e-12, atol=0):
            return
        time.sleep(0.2)
    pytest.fail(f"plotted {column} of {name} never matched the core's: got {got}")


def load(pg, key: str) -> None:
    pg.locator("select").first.select_option(key)
    pg.get_by_role("button", name="Load").click()
    pg.get_by_text(f"Loaded {Path(key).stem} (", exact=False).wait_for()


def test_load_example_plots_core_profile(app_page, served):
    load(app_page, f"{served['data'].name}/experiment.h5")
    want = process(served["signal"]).to_dataframe()  # the app's default: automatic window
    wait_for_curve(app_page, "experiment", "variance_mm2_per_s2", want["position_mm"].to_numpy(),
                   want["variance_mm2_per_s2"].to_numpy())
    wait_for_curve(app_page, "experiment", "velocity_mm_per_s", want["position_mm"].to_numpy(),
                   want["velocity_mm_per_s"].to_numpy())
    load(app_page, f"{served['data'].name}/dem.csv")
    dem = pd.read_csv(served["data"] / "dem.csv")
    # its translational variance (the file has no rotational columns for its apparent kappa_2)
    wait_for_curve(app_page, "dem translational", "variance_mm2_per_s2",
                   dem["position_mm"].to_numpy(), dem["variance_mm2_per_s2"].to_numpy())
    app_page.screenshot(path=app_page.shots / "loaded.png", full_page=True)


def test_window_change_updates_plot(app_page, served):
    before = curves(app_page, "variance_mm2_per_s2")["experiment"][1]
    muted = app_page.evaluate(_MUTE, ["dem", True])  # hide the DEM layers via the legend
    assert muted and all(muted)
    # the window box is hidden while the window is automatic (no stale value): untick it
    app_page.get_by_role("checkbox").first.uncheck()
    box = app_page.get_by_label("p_max (s/m)")
    box.fill("150")
    box.press("Enter")
    want = process(served["signal"], p_max=150.0).to_dataframe()
    wait_for_curve(app_page, "experiment", "variance_mm2_per_s2", want["position_mm"].to_numpy(),
                   want["variance_mm2_per_s2"].to_numpy())
    assert not np.allclose(before, curves(app_page, "variance_mm2_per_s2")["experiment"][1])
    assert not app_page.get_by_role("checkbox").first.is_checked()  # "Automatic window"
    app_page.get_by_text("window |p| ≤ 150 s/m").first.wait_for()
    # the legend toggle survives the update (the experiment layers were redrawn)
    assert all(app_page.evaluate(_MUTE, ["dem", None]))
    assert not any(app_page.evaluate(_MUTE, ["experiment", None]))
    app_page.evaluate(_MUTE, ["dem", False])
    app_page.screenshot(path=app_page.shots / "window150.png", full_page=True)


def test_click_on_heat_map_selects_voxel(app_page, served):
    pos = served["signal"].position * 1e3
    label = app_page.get_by_text(re.compile(r"^Voxel: \d+$"))  # the voxel slider's label

    def voxel():
        return int(label.inner_text().split(":")[1])

    old = voxel()
    assert pos[old] < pos.mean()  # the automatic choice: the sheared layer at the inner wall
    canvas = app_page.locator(".bk-Canvas").first  # the heat map is the first plot
    box = canvas.bounding_box()
    # near the top of the frame: the outer half of the gap (y grows upwards)
    app_page.mouse.click(box["x"] + box["width"] * 0.4, box["y"] + box["height"] * 0.2)
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline and voxel() == old:
        time.sleep(0.2)
    assert pos[voxel()] > pos.mean()


def test_bad_upload_shows_error_and_app_keeps_working(app_page, served):
    app_page.locator("input[type=file]").first.set_input_files(files=[{
        "name": "broken.h5", "mimeType": "application/x-hdf5",
        "buffer": b"this is not an HDF5 file" * 10}])
    alert = app_page.get_by_text("Upload of 'broken.h5' refused", exact=False)
    alert.wait_for()
    assert "no HDF5 signature" in alert.inner_text()
    app_page.screenshot(path=app_page.shots / "bad_upload.png", full_page=True)
    # still alive: a setting change still refits and re-plots
    box = app_page.get_by_label("p_max (s/m)")
    box.fill("120")
    box.press("Enter")
    want = process(served["signal"], p_max=120.0).to_dataframe()
    wait_for_curve(app_page, "experiment", "variance_mm2_per_s2", want["position_mm"].to_numpy(),
                   want["variance_mm2_per_s2"].to_numpy())


def test_simulate_trajectories_on_demand(app_page, served):
    load(app_page, f"{served['data'].name}/traj.h5")
    button = app_page.get_by_role("button", name="Simulate cases 1–3")
    button.click()
    app_page.get_by_text("traj case 3 (both)", exact=False).first.wait_for()
    deadline = time.monotonic() + TIMEOUT_S
    wanted = {"traj case 1 (translation)", "traj case 2 (rotation)", "traj case 3 (both)"}
    columns = ("velocity_mm_per_s", "variance_mm2_per_s2")
    while time.monotonic() < deadline and not all(wanted <= set(curves(app_page, c))
                                                  for c in columns):
        time.sleep(0.2)
    for column in columns:
        assert wanted <= set(curves(app_page, column)), column
    assert button.is_enabled()  # re-enabled when the worker thread is done
    app_page.get_by_role("button", name="DEM average").click()
    app_page.get_by_text("traj DEM average (profile, DEM average)", exact=False).first.wait_for()
    deadline = time.monotonic() + TIMEOUT_S
    while time.monotonic() < deadline and "traj DEM average" not in curves(app_page, columns[0]):
        time.sleep(0.2)
    assert "traj DEM average" in curves(app_page, columns[0])
    app_page.screenshot(path=app_page.shots / "simulated.png", full_page=True)


def test_download_csv_equals_granmri_process(app_page, served, tmp_path):
    from granmri_core.cli import main

    with app_page.expect_download() as info:
        app_page.get_by_role("button", name="Profile CSV").click()
    download = info.value
    # named after the scene (the served folder holding the file) and the data set
    assert download.suggested_filename == f"{served['data'].name}_experiment_profile.csv"
    got = tmp_path / "download.csv"
    download.save_as(got)
    cli_out = tmp_path / "cli.csv"
    assert main(["process", str(served["data"] / "experiment.h5"), "-o", str(cli_out),
                 "--p-max", "120"]) == 0
    assert got.read_bytes() == cli_out.read_bytes()
    app_page.screenshot(path=app_page.shots / "final.png", full_page=True)


def _browser_signal(n_voxel=48, n_p=48, p_max=330.0, rng=7):
    return scene_signal(n_voxel=n_voxel, n_p=n_p, p_max=p_max, noise=0.002, rng=rng, phase=0.3)


def test_zipped_scan_folder_upload_with_instrument_options(app_page):
    """Issue 17: a zipped ParaVision-style scan, read with the options the page asks for."""
    import io
    import zipfile

    from conftest import REPO

    folder = REPO / "example_experiments" / "d060_U41_mu05" / "paravision_scan"
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for p in folder.iterdir():
            zf.writestr(f"paravision_scan/{p.name}", p.read_bytes())
    app_page.get_by_role("button", name="Instrument scan folder").click()  # expand the card
    app_page.get_by_label("Gradient list parameter (custom method)").fill("GranEncGrad")
    app_page.get_by_label("Gradient list parameter (custom method)").press("Enter")
    app_page.get_by_label("Gradient units").select_option("mT/m")
    for label, value in (("δ parameter (ms)", "GranDelta"), ("Δ parameter (ms)", "GranDELTA")):
        app_page.get_by_label(label, exact=True).fill(value)
        app_page.get_by_label(label, exact=True).press("Enter")
    time.sleep(0.5)  # the text inputs reach the server on Enter / blur
    app_page.locator("input[type=file]").first.set_input_files(files=[{
        "name": "scan.zip", "mimeType": "application/zip", "buffer": buf.getvalue()}])
    app_page.get_by_text("scan.zip: loaded as scan", exact=False).wait_for()
    app_page.screenshot(path=app_page.shots / "zip_upload.png", full_page=True)


def test_scan_folder_picked_from_the_picker_shows_its_profile(app_page, served):
    """Issue 17: the bundled ParaVision-style scan folder, served, picked as one entry of the
    file picker, read with the instrument options and fitted: its plotted velocity profile
    is the core's (the new data set starts from the window shown: |p| <= 120 s/m)."""
    from granmri_core.formats import read_paravision

    folder = served["data"] / "d060" / "paravision_scan"
    options = {"grad_param": "GranEncGrad", "grad_units": "mT/m", "delta_param": "GranDelta",
               "Delta_param": "GranDELTA"}
    key = f"{served['data'].name}/d060/paravision_scan"
    picker = app_page.locator("select").first
    assert key in picker.evaluate("s => Array.from(s.options).map(o => o.value)")
    picker.select_option(key)
    card = app_page.get_by_label("Gradient list parameter (custom method)")
    if not card.is_visible():  # the card opens for a picked folder; else open it
        app_page.get_by_role("button", name="Instrument scan folder").click()
    card.fill(options["grad_param"])
    card.press("Enter")
    app_page.get_by_label("Gradient units").select_option(options["grad_units"])
    for label, value in (("δ parameter (ms)", options["delta_param"]),
                         ("Δ parameter (ms)", options["Delta_param"])):
        app_page.get_by_label(label, exact=True).fill(value)
        app_page.get_by_label(label, exact=True).press("Enter")
    time.sleep(0.5)  # the text inputs reach the server on Enter / blur
    app_page.get_by_role("button", name="Load").click()
    app_page.get_by_text("Loaded paravision_scan (", exact=False).wait_for()
    want = process(read_paravision(folder, **options), p_max=120.0).to_dataframe()
    wait_for_curve(app_page, "paravision_scan", "velocity_mm_per_s",
                   want["position_mm"].to_numpy(), want["velocity_mm_per_s"].to_numpy())
    wait_for_curve(app_page, "paravision_scan", "variance_mm2_per_s2",
                   want["position_mm"].to_numpy(), want["variance_mm2_per_s2"].to_numpy())
    app_page.screenshot(path=app_page.shots / "scan_folder_picked.png", full_page=True)
