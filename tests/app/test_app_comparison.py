"""The dashboard's comparison view (granmri_app.comparison), headless: no browser.

The view must show the core's answer, not its own: the ranking and the χ²/dof in the score
table are those of an independent :func:`granmri_core.compare` call with the same arguments,
and a scene whose acquisition cannot be matched shows the core's one-line error. The
experiment is synthetic (the bundled d060 trimmed trajectories through the paper ROI, 0-3 mm,
SNR 150, the recipe of ``tests/test_compare.py``), served from a folder of its own beside the
bundled scenes.
"""

from __future__ import annotations

import asyncio
import dataclasses
import importlib
import math
import shutil
import threading
import time

import h5py
import numpy as np
import pytest
from conftest import EXAMPLES

from granmri_app.comparison import (
    BUNDLED_SCENES,
    QUANTITY_LABELS,
    SYNTHETIC,
    ComparisonState,
    ComparisonView,
    profile_element,
    residual_element,
)
from granmri_app.data import FileCatalog
from granmri_app.store import DataStore
from granmri_core import compare
from granmri_core.errors import Cancelled, InputError
from granmri_core.formats.hdf5 import read_trajectories, write_signal
from granmri_core.geometry.roi import make_roi, particle_z_range
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.simulate import simulate

D060 = EXAMPLES / "d060_U41_mu05"
ROLLING = EXAMPLES / "d060_U41_mu05_mur005"
SCENE_KEYS = ["example_experiments/d060_U41_mu05", "example_experiments/d060_U41_mu05_mur005"]
# the module itself: the package attribute granmri_core.compare is the function
COMPARE_MODULE = importlib.import_module("granmri_core.compare")


def _experiment(path):
    traj = read_trajectories(D060 / "trajectories_trimmed.h5")
    roi = make_roi(traj.geometry, "paper", 127e-6, z_range=particle_z_range(traj.position))
    roi = dataclasses.replace(roi, edges=roi.edges[:25])
    seq = Sequence.bipolar(delta=1e-3, Delta=3e-3, g_max=0.34, n_steps=32)
    exp = simulate(traj, seq, case="both", roi=roi, snr=150.0, rng=7, progress=False)
    exp.attrs.update(source="experiment", description="synthetic test experiment",
                     inner_radius_m=traj.geometry.inner_radius,
                     outer_radius_m=traj.geometry.outer_radius)  # the cell it was measured in
    exp.attrs.pop("case", None)
    write_signal(path, exp)


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    root = tmp_path_factory.mktemp("served")
    (root / "lab").mkdir()
    _experiment(root / "lab" / "experiment.h5")
    # a scene of another cell: inner radius 15 mm instead of the experiment's 16 mm
    bad = root / "other_cell"
    bad.mkdir()
    shutil.copy(D060 / "trajectories_trimmed.h5", bad / "trajectories_trimmed.h5")
    with h5py.File(bad / "trajectories_trimmed.h5", "r+") as h5:
        h5.attrs["inner_radius_m"] = 0.015
    return root


@pytest.fixture(scope="module")
def state(served):
    st = ComparisonState(FileCatalog([EXAMPLES, served]))
    st.experiment = f"{served.name}/lab/experiment.h5"
    st.scenes = list(reversed(SCENE_KEYS))  # the order chosen is not the ranking
    assert st.run(), st.error
    return st


def test_choices_are_the_served_signals_and_scene_folders(served):
    st = ComparisonState(FileCatalog([EXAMPLES, served]))
    scenes = st.param.scenes.objects
    assert {*SCENE_KEYS, "example_experiments/d044_U17_mu01",
            "example_experiments/d060_U41_mu05_mur050", f"{served.name}/other_cell"} == set(scenes)
    exps = st.param.experiment.objects
    assert f"{served.name}/lab/experiment.h5" in exps
    assert "example_experiments/d060_U41_mu05/simulated_both.h5" in exps
    assert not any(k.endswith("trajectories_trimmed.h5") for k in exps)
    assert SYNTHETIC + SCENE_KEYS[0] in exps


def test_ranking_shown_is_the_cores(state, served):
    core = compare(served / "lab" / "experiment.h5", [ROLLING, D060], noise="match", rng=1,
                   progress=False)
    table = state.score_table()
    assert list(table["scene"]) == [s.name for s in core.scenes]
    assert list(table["rank"]) == [s.rank for s in core.scenes] == [1, 2]
    assert table["scene"].iloc[0] == "d060_U41_mu05"  # the generating scene
    np.testing.assert_allclose(table["total χ²/dof"], [s.total_chi2_dof for s in core.scenes])
    for q, (label, _) in QUANTITY_LABELS.items():
        chi = [s.scores[q].chi2_dof if q in s.scores else math.nan for s in core.scenes]
        np.testing.assert_allclose(table[f"{label}: χ²/dof"], chi)
        assert list(table[f"{label}: |z| > 3σ"]) == [
            s.scores[q].n_outliers if q in s.scores else 0 for s in core.scenes]
    assert state.error == "" and "best: d060_U41_mu05" in state.message


def test_profiles_and_residuals_are_the_cores_in_display_units(state):
    r = state.result
    d = state.profiles("velocity")
    assert [x["scene"] for x in d] == [s.name for s in r.scenes]
    best = r.scenes[0].residuals["velocity"]
    np.testing.assert_allclose(d[0]["x"], r.position * 1e3)
    np.testing.assert_allclose(d[0]["simulation"], best["simulation"] * 1e3)
    np.testing.assert_allclose(d[0]["z"], best["z"], equal_nan=True)
    # z by hand from what is shown: (exp - sim) / sqrt(err_exp^2 + err_sim^2)
    v = d[0]["valid"]
    z = (d[0]["experiment"] - d[0]["simulation"]) / np.hypot(d[0]["experiment_err"],
                                                             d[0]["simulation_err"])
    np.testing.assert_allclose(d[0]["z"][v], z[v], rtol=1e-9)
    assert state.quantities()[:3] == ["velocity", "variance", "kurtosis"]
    assert "omega2" in state.quantities() and not state.ranked("omega2")


def test_panels_say_what_is_shown(state):
    import holoviews as hv

    hv.extension("bokeh", logo=False)
    for q in state.quantities():
        title = profile_element(state, q).opts.get().kwargs["title"]
        assert QUANTITY_LABELS[q][0] in title
    for q in ("variance", "omega2"):  # the one with one experiment, the one with one per scene
        hv.render(profile_element(state, q), backend="bokeh")
        hv.render(residual_element(state, q), backend="bokeh")
    assert "apparent variance κ₂" in state.title("variance")
    assert "both sides processed alike" in state.title("velocity")
    assert "not ranked" in state.title("omega2")


def test_unmatchable_scene_shows_the_cores_one_line_error(served):
    st = ComparisonState(FileCatalog([EXAMPLES, served]))
    st.experiment = f"{served.name}/lab/experiment.h5"
    st.scenes = [f"{served.name}/other_cell", SCENE_KEYS[0]]
    with pytest.raises(InputError, match="different geometry") as core:
        compare(served / "lab" / "experiment.h5", [served / "other_cell"], progress=False)
    assert not st.run()
    assert st.error == f"Comparison failed: {core.value}"
    assert "\n" not in st.error and st.result is None and st.score_table().empty
    # in the page, the server's folders are shown by their labels
    store = DataStore([EXAMPLES, served])
    try:
        paged = ComparisonState(store.catalog, public=store.public)
        paged.param.update(experiment=st.experiment, scenes=st.scenes)
        assert not paged.run()
    finally:
        store.close()
    assert str(served) in st.error and str(served) not in paged.error
    assert "different geometry" in paged.error and "\n" not in paged.error


def test_nothing_chosen_is_said(served):
    st = ComparisonState(FileCatalog([served]))
    st.experiment = f"{served.name}/lab/experiment.h5"
    assert not st.run()
    assert "one or more DEM scenes" in st.error


def test_bundled_first_choice_is_comparable():
    st = ComparisonState(FileCatalog([EXAMPLES]))
    assert st.choose_bundled()
    assert st.experiment == SYNTHETIC + SCENE_KEYS[0]
    assert st.scenes == [f"example_experiments/{n}" for n in BUNDLED_SCENES]
    req = st.request()
    assert req["synthetic_from"] == D060 / "trajectories_trimmed.h5"
    assert [p.name for p in req["scenes"]] == list(BUNDLED_SCENES)


def test_view_runs_in_a_worker_and_shows_the_state(state, served):
    from granmri_app.main import create_app

    st = ComparisonState(FileCatalog([served, EXAMPLES]))
    st.param.update(experiment=state.experiment, scenes=SCENE_KEYS[:1])
    view = ComparisonView(state=st)
    try:
        assert list(view.profile_panes) == list(QUANTITY_LABELS)
        asyncio.run(view._run())
    finally:
        view.close()
    assert not st.busy and st.error == "" and not view.status.visible
    assert not view.progress.visible
    assert list(view.table.object["scene"]) == ["d060_U41_mu05"]
    assert view.table.object.equals(st.score_table())
    dash = create_app([served])  # the page has the view as its second tab
    try:
        assert isinstance(dash.comparison, ComparisonView)
        dash.__panel__()
    finally:
        dash.close()


def test_cancel_of_a_step_that_does_not_end_frees_the_page(state, served, monkeypatch):
    """A step longer than the view's grace (here: a core call blocked on an event): the page
    is free after the grace (not busy, no result, no error), a cancel before the core starts
    stops it from starting, and the next comparison runs."""
    from granmri_app.main import _extension

    _extension()  # HoloViews' Bokeh back end, as the page loads it
    started = threading.Event()
    release = threading.Event()
    real = COMPARE_MODULE.compare

    def slow_compare(**kw):
        started.set()
        release.wait(10.0)
        return real(**kw)

    monkeypatch.setattr(COMPARE_MODULE, "compare", slow_compare)
    st = ComparisonState(FileCatalog([served, EXAMPLES]))
    st.param.update(experiment=state.experiment, scenes=SCENE_KEYS[:1])
    view = ComparisonView(state=st)
    view.cancel_grace_s = 0.3
    try:
        async def run_and_cancel():
            task = asyncio.ensure_future(view._run())
            while not started.is_set():
                await asyncio.sleep(0.02)
            assert st.busy and view.cancel_button.visible
            view._cancel()
            await task

        asyncio.run(run_and_cancel())
        assert not st.busy and st.result is None and st.error == ""
        assert "cancelled" in st.message and "ends in the background" in st.message
        assert "No result" in st.message and not view.cancel_button.visible
        release.set()
        # the abandoned call sees the set event and stops before its first step
        with pytest.raises(Cancelled, match="comparison cancelled"):
            view._worker.result(timeout=30)
        # cancelled before the core starts: it never runs
        event = threading.Event()
        event.set()
        with pytest.raises(Cancelled, match="comparison cancelled"):
            ComparisonState.compute(st.request(), event)
        monkeypatch.setattr(COMPARE_MODULE, "compare", real)
        asyncio.run(view._run())
        assert st.error == "" and st.result is not None
    finally:
        release.set()
        view.close()


def test_state_cancel_keeps_the_previous_result(state, served):
    """Headless, no timing: a cancel set when scene 2 starts stops the run there; the result
    shown is still the previous one and the message says so."""
    st = ComparisonState(FileCatalog([served, EXAMPLES]))
    st.param.update(experiment=state.experiment, scenes=SCENE_KEYS[:1])
    assert st.run(), st.error
    previous, revision = st.result, st.revision
    st.scenes = list(SCENE_KEYS)
    cancel, seen = threading.Event(), []

    def report(done, total, text):
        seen.append((done, total, text))
        if text.startswith("scene 2/"):
            cancel.set()

    assert not st.run(cancel=cancel, report=report)
    assert st.result is previous and st.error == "" and not st.busy
    assert st.revision == revision + 1  # the page redraws to say so
    assert st.message.startswith("**Comparison cancelled** before scene 2/2 "
                                 "d060_U41_mu05_mur005: simulating.")
    assert "Still shown: the previous result. Compared 1 scene(s)" in st.message
    assert seen[-1] == (4, 7, "scene 2/2 d060_U41_mu05_mur005: simulating")
    assert list(st.score_table()["scene"]) == ["d060_U41_mu05"]


def test_view_cancel_stops_the_running_comparison_within_a_step(state, served, monkeypatch):
    """Cancel while scene 2 simulates: the worker stops before scene 2's next step (within
    one step), the bar showed which scene and step ran, the old result stays shown."""
    from granmri_app.main import _extension

    _extension()
    st = ComparisonState(FileCatalog([served, EXAMPLES]))
    st.param.update(experiment=state.experiment, scenes=SCENE_KEYS[:1])
    view = ComparisonView(state=st)
    step_s = 1.0
    real_simulate = COMPARE_MODULE.simulate_file

    def long_simulate(*args, **kwargs):  # a scene step as long as a large scene's
        time.sleep(step_s)
        return real_simulate(*args, **kwargs)

    try:
        asyncio.run(view._run())
        previous = st.result
        assert previous is not None and view.table.object["scene"].tolist() == ["d060_U41_mu05"]
        monkeypatch.setattr(COMPARE_MODULE, "simulate_file", long_simulate)
        st.scenes = list(SCENE_KEYS)
        shown = []

        async def run_and_cancel():
            task = asyncio.ensure_future(view._run())
            while "scene 2/2" not in view.progress_text.object:
                if st.busy:  # the task has started (the bar holds the last run's until then)
                    shown.append((view.progress.value, view.progress_text.object))
                await asyncio.sleep(0.05)
            view._cancel()
            await task

        asyncio.run(run_and_cancel())
        assert view._worker.done()  # stopped, not left running in the background
        with pytest.raises(Cancelled, match="comparison cancelled"):
            view._worker.result()
        # within the one step running at the Cancel (its sleep and its simulation)
        assert view.last_cancel_s is not None and view.last_cancel_s < step_s + 2.0
        assert st.result is previous and st.error == "" and not st.busy
        assert view.table.object["scene"].tolist() == ["d060_U41_mu05"]  # still shown
        # the worker stopped before scene 2's next step: its averaging
        assert "**Comparison cancelled** before scene 2/2 d060_U41_mu05_mur005: averaging " \
               f"(stopped {view.last_cancel_s:.1f} s after Cancel)" in view.info.object
        texts = [t for _, t in shown]
        assert any(t.startswith("Comparing: scene 1/2 d060_U41_mu05: simulating (step 2 of 7)")
                   for t in texts), texts
        assert [v for v, _ in shown if v != -1] == sorted(v for v, _ in shown if v != -1)
        assert not view.progress.visible and not view.cancel_button.visible
    finally:
        view.close()
