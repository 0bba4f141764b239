"""Shared test factories.

Plain functions (imported by the test modules as ``from conftest import ...``, which pytest's
default ``prepend`` import mode allows because this file sits at the root of ``tests/``) so that
module-level parametrisations can use them too.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest

from granmri_core.formats.hdf5 import PFGSignal
from granmri_core.signal.models import signal as model_signal

REPO = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data"
EXAMPLES = REPO / "example_experiments"


def digest(path: Path) -> str:
    """SHA-256 of a file's bytes (inputs must never change)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def scene_profile(position):
    """Velocity (m/s) and variance (m^2/s^2) of the synthetic dashboard scene."""
    return 0.017 * np.exp(-position / 1.5e-3), 40e-6 * np.exp(-position / 1.2e-3) + 1e-6


def scene_signal(n_voxel=24, n_p=48, p_max=330.0, noise=0.002, rng=0, phase=0.4,
                 radius=0.22e-3, **attrs) -> PFGSignal:
    """Gaussian PFG signal of :func:`scene_profile`, complex noise ``noise * S0`` per channel."""
    gen = np.random.default_rng(rng)
    p = np.linspace(-p_max, p_max, n_p)
    y = np.linspace(0.1e-3, 7.5e-3, n_voxel)
    v, var = scene_profile(y)
    s = 1000.0 * model_signal(p[None, :], v[:, None], var[:, None])
    s = s + noise * 1000.0 * (gen.standard_normal(s.shape) + 1j * gen.standard_normal(s.shape))
    meta = {"source": "experiment", "particle_radius_m": radius, **attrs}
    return PFGSignal(signal=s * np.exp(1j * phase), p=p, position=y, attrs=meta)


# --------------------------------------------------------------------------- run summary
_BROWSER_SKIPPED: set[str] = set()


def pytest_runtest_logreport(report):
    if report.skipped and "browser" in report.keywords:
        _BROWSER_SKIPPED.add(report.nodeid)


def pytest_unconfigure(config):
    """One line at the very end (after the counts) when the browser tests did not run."""
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    if _BROWSER_SKIPPED and reporter is not None:
        reporter.write_line(
            f"browser tests: {len(_BROWSER_SKIPPED)} skipped (no /usr/bin/chromium): "
            "apt-get install chromium, as .ci/run does, to run them", yellow=True)


@pytest.fixture
def store(tmp_path):
    """An empty dashboard data store serving ``tmp_path`` (uploads in ``tmp_path/uploads``)."""
    from granmri_app.store import DataStore

    st = DataStore([tmp_path], upload_dir=tmp_path / "uploads")
    yield st
    st.close()
