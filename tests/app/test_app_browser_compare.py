"""Cancel of a running comparison in the served dashboard (headless Debian chromium).

One server (in this process, so the test can lengthen the core's simulation step and read
the view's own clock) serving the bundled examples, with the page's bundled first choice
cut to two scenes: the synthetic d060 experiment against d060 and d044.
A first comparison gives a result; a second one is cancelled while its second scene
simulates: it stops before that scene's next step, the page says so and still shows the
first result.
"""

from __future__ import annotations

import importlib
import os
import time

import pytest
from conftest import EXAMPLES
from test_app_browser import CHROMIUM, CHROMIUM_ARGS, TIMEOUT_S, serve_threaded

from granmri_core.errors import Cancelled

pytestmark = pytest.mark.browser

# the module itself: the package attribute granmri_core.compare is the function
COMPARE_MODULE = importlib.import_module("granmri_core.compare")
#: Seconds every scene's simulation step is lengthened by (as a large scene's would be), so
#: that the Cancel click lands while scene 2 simulates whatever the machine's load.
STEP_S = 3.0


@pytest.fixture(scope="module")
def served():
    """A running server of the bundled examples; ``dashboards`` collects its sessions."""

    from granmri_app.main import create_app

    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"{CHROMIUM} not installed (apt-get install chromium)")
    dashboards = []

    def session():
        dash = create_app([EXAMPLES])
        st = dash.comparison.state
        assert st.choose_bundled()
        st.scenes = st.scenes[:2]  # d060 (the generating scene) and d044
        dashboards.append(dash)
        return dash

    url, server = serve_threaded(session)
    yield {"url": url, "dashboards": dashboards}
    server.stop()


def score_rows(pg) -> list[list[str]]:
    """The score table as the browser shows it: one list of cell texts per scene."""
    return [[c.strip() for c in row.locator("td").all_inner_texts()]
            for row in pg.locator("table.dataframe tbody tr").all()]


def test_cancel_stops_the_comparison_and_keeps_the_previous_result(served, monkeypatch,
                                                                   tmp_path):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        pg = browser.new_page(viewport={"width": 1600, "height": 1250})
        pg.set_default_timeout(TIMEOUT_S * 1000)
        try:
            pg.goto(served["url"])
            pg.wait_for_function("window.Bokeh !== undefined && Bokeh.documents.length > 0")
            pg.get_by_text("Compare DEM scenes", exact=True).click()  # the second tab
            compare = pg.get_by_role("button", name="Compare", exact=True)
            compare.click()
            pg.get_by_text("Compared 2 scene(s) with synthetic from", exact=False).wait_for()
            first = score_rows(pg)
            assert [r[1] for r in first] == ["d060_U41_mu05", "d044_U17_mu01"]
            view = served["dashboards"][-1].comparison
            previous = view.state.result

            real_simulate = COMPARE_MODULE.simulate_file

            def long_simulate(*args, **kwargs):
                time.sleep(STEP_S)
                return real_simulate(*args, **kwargs)

            monkeypatch.setattr(COMPARE_MODULE, "simulate_file", long_simulate)
            compare.click()
            # the bar's text names the scene and the step running
            pg.get_by_text("Comparing: scene 2/2 d044_U17_mu01: simulating",
                           exact=False).wait_for()
            clicked = time.perf_counter()
            pg.get_by_role("button", name="Cancel").click()
            pg.get_by_text("Comparison cancelled", exact=False).first.wait_for()
            seen_s = time.perf_counter() - clicked
            pg.screenshot(path=tmp_path / "cancelled.png", full_page=True)

            worker = view._worker
            assert worker.done()  # stopped, not burning CPU in the background
            assert isinstance(worker.exception(), Cancelled)
            # within the step running at the click (its added sleep, the simulation itself,
            # the page's 0.25 s polls and the websocket round trips)
            assert view.last_cancel_s is not None and view.last_cancel_s < STEP_S + 3.0
            # the page says so promptly: the table and plots of the kept result are not redrawn
            assert seen_s < STEP_S + 8.0
            text = pg.locator("p", has_text="Comparison cancelled").first.inner_text()
            assert "before scene 2/2 d044_U17_mu01: averaging" in text, text
            assert "Still shown: the previous result" in text
            # the first result is what the page still shows
            assert view.state.result is previous
            assert score_rows(pg) == first
            assert compare.is_enabled()
            assert not pg.get_by_role("button", name="Cancel").is_visible()
        finally:
            browser.close()
