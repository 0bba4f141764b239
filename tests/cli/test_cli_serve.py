"""`granmri serve` as a real process: SIGTERM stops it cleanly, sessions open or not.

A SIGTERM handler that raises (as the CLI's does elsewhere, so atomic outputs clean up) used
to raise inside whichever Bokeh callback was running; Bokeh logged and swallowed it and the
server kept running. Truth: the process is gone within a few seconds with exit 143 and one
stderr line, no traceback.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
from conftest import EXAMPLES, REPO, scene_signal

from granmri_core.formats.hdf5 import write_signal

pytest.importorskip("panel")

CHROMIUM = "/usr/bin/chromium"
#: Generous for a loaded 2-core machine; on an idle one it takes about a second.
EXIT_WITHIN_S = 10.0
TERMINATED = "granmri serve: terminated (SIGTERM); server stopped"


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class _Served:
    """``granmri serve PATHS --port N`` in a child; killed and its pipes closed at exit."""

    def __init__(self, cwd: Path, *paths: str):
        self.url = f"http://127.0.0.1:{_free_port()}/"
        port = self.url.rsplit(":", 1)[1].strip("/")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "granmri_core", "serve", "--port", port, *paths],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        with self.proc:
            if self.proc.poll() is None:
                self.proc.kill()
            self.proc.communicate()

    def page(self, timeout: float = 120.0) -> str:
        """The first page, once the server listens (one request: each one builds a session)."""
        _wait_listening(self.url, self.proc, timeout)
        with urllib.request.urlopen(self.url, timeout=timeout) as resp:
            return resp.read().decode()

    def terminate(self) -> tuple[float, int, str]:
        """SIGTERM; (seconds until exit, exit status, stderr)."""
        t0 = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        try:
            _, err = self.proc.communicate(timeout=EXIT_WITHIN_S)
        except subprocess.TimeoutExpired:
            pytest.fail(f"granmri serve still running {EXIT_WITHIN_S} s after SIGTERM")
        return time.monotonic() - t0, self.proc.returncode, err


def _wait_listening(url: str, proc: subprocess.Popen, timeout: float) -> None:
    """Until the server accepts connections (slow imports on a loaded machine)."""
    port = int(url.rsplit(":", 1)[1].strip("/"))
    deadline = time.monotonic() + timeout
    while True:
        with socket.socket() as sock:
            if sock.connect_ex(("127.0.0.1", port)) == 0:
                return
        assert proc.poll() is None, proc.communicate()[1]
        assert time.monotonic() < deadline, f"nothing listening on {url} after {timeout} s"
        time.sleep(0.2)


def _check_clean_exit(elapsed: float, code: int, err: str) -> None:
    assert code == 143, err
    assert err.strip().splitlines()[-1] == TERMINATED, err
    assert "Traceback" not in err and "_Terminated" not in err, err
    assert elapsed < EXIT_WITHIN_S


@pytest.mark.slow
def test_sigterm_after_a_page_was_served_stops_the_examples_server(tmp_path):
    """The issue's recipe: serve the examples, fetch the first page, SIGTERM."""
    assert EXAMPLES.is_dir()
    with _Served(REPO) as served:
        assert "granmri dashboard" in served.page()
        time.sleep(1.0)  # the session's first callbacks run now: the signal lands in one
        _check_clean_exit(*served.terminate())


@pytest.mark.slow
@pytest.mark.browser
def test_sigterm_with_a_browser_session_open(tmp_path):
    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"{CHROMIUM} not installed (apt-get install chromium)")
    from playwright.sync_api import sync_playwright

    write_signal(tmp_path / "experiment.h5", scene_signal())
    with _Served(tmp_path, str(tmp_path / "experiment.h5")) as served:
        served.page()
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM,
                                         args=["--headless", "--no-sandbox", "--disable-gpu"])
            try:
                pg = browser.new_page()
                pg.set_default_timeout(30_000)
                pg.goto(served.url)
                pg.wait_for_function("window.Bokeh !== undefined && Bokeh.documents.length > 0")
                pg.get_by_role("button", name="Load").wait_for()  # websocket session live
                _check_clean_exit(*served.terminate())
            finally:
                browser.close()
