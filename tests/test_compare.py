"""granmri_core.compare: like-with-like scores of DEM scenes against an experiment.

The synthetic experiment is the bundled d060 scene's trimmed trajectories acquired through the
paper ROI (first 24 voxels, 0-3 mm: the shear band) with complex noise at SNR 150 (noise seed
7; the simulations' matched noise uses seed 1).

What chi^2/dof to expect for the generating scene: the experiment and its simulation share the
*same* DEM ensemble, so the ensemble fluctuation that the simulation's jackknife error
sigma_ens carries is not in the residual; only the two noise realisations (and the estimator's
reaction to them) are. With sigma_sim^2 ~ sigma_noise^2 + sigma_ens^2 and sigma_exp ~
sigma_noise, E[chi^2/dof] ~ mean_i 2 sigma_exp,i^2 / (sigma_exp,i^2 + sigma_sim,i^2) < 1
(0.1-0.6 here, where sigma_ens dominates); an independent DEM realisation of the same physics
would give ~1. Other scenes are off by their physics: d044 (a different grain size and wall
speed) by orders of magnitude for velocity and kappa2; the rolling-friction run mu_R = 0.05
(less rotation, kappa2 lower in the shear band) by chi^2/dof ~2-3 in kappa2 - its ensemble error
(trimmed trajectories) is as large as the rotation it lost.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import threading
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import EXAMPLES

from granmri_core import compare as compare_api
from granmri_core.compare import COMPARISON_COLUMNS, OUTLIER_SIGMA, find_scene, scores
from granmri_core.errors import Cancelled, InputError
from granmri_core.formats.hdf5 import PFGSignal, read_trajectories, write_signal
from granmri_core.formats.tables import read_table
from granmri_core.geometry.roi import make_roi, particle_z_range
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.simulate import simulate

D060 = EXAMPLES / "d060_U41_mu05"
D044 = EXAMPLES / "d044_U17_mu01"
ROLLING = sorted(EXAMPLES.glob("d060_U41_mu05_mur*"))
# the module itself: the package attribute granmri_core.compare is the function
COMPARE_MODULE = importlib.import_module("granmri_core.compare")
N_VOXEL = 24


def synthetic_experiment(path, snr=150.0, seed=7) -> PFGSignal:
    """d060 trimmed trajectories through the paper ROI, 0-3 mm, 32 p steps, Delta 3 ms."""
    traj = read_trajectories(D060 / "trajectories_trimmed.h5")
    roi = make_roi(traj.geometry, "paper", 127e-6, z_range=particle_z_range(traj.position))
    roi = dataclasses.replace(roi, edges=roi.edges[: N_VOXEL + 1])
    seq = Sequence.bipolar(delta=1e-3, Delta=3e-3, g_max=0.34, n_steps=32)
    exp = simulate(traj, seq, case="both", roi=roi, snr=snr, rng=seed)
    exp.attrs.update(source="experiment", description="synthetic test experiment")
    exp.attrs.pop("case", None)
    write_signal(path, exp)
    return exp


@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    path = tmp_path_factory.mktemp("compare") / "experiment.h5"
    synthetic_experiment(path)
    return path


@pytest.fixture(scope="module")
def result(experiment):
    return compare_api(experiment, [D044, D060, *ROLLING], rng=1, progress=False)


def test_generating_scene_ranks_first(result):
    assert result.best.name == "d060_U41_mu05"
    assert [s.rank for s in result.scenes] == list(range(1, len(result.scenes) + 1))
    totals = [s.total_chi2_dof for s in result.scenes]
    assert totals == sorted(totals)
    assert result.settings["ranked_quantities"] == ["velocity", "variance", "kurtosis"]


def test_chi2_of_the_generating_scene_is_the_shared_ensemble_expectation(result):
    best = result.best
    assert 0.01 < best.total_chi2_dof < 1.0
    for q, sc in best.scores.items():
        r = best.residuals[q]
        v = r["valid"]
        assert sc.dof == int(v.sum()) and sc.dof >= 12, q
        se2, ss2 = r["experiment_err"][v] ** 2, r["simulation_err"][v] ** 2
        w = 2 * se2 / (se2 + ss2)
        expected = w.mean()
        sd = math.sqrt(2 * np.sum(w**2)) / v.sum()
        # the bound of the module notes (noise-only residual over both sides' errors)
        assert sc.chi2_dof < expected + 4 * sd, (q, sc.chi2_dof, expected, sd)
        assert sc.n_outliers == 0, q


def test_other_scenes_are_clearly_worse(result):
    best = result.best.total_chi2_dof
    best_var = result.best.scores["variance"].chi2_dof
    for s in result.scenes[1:]:
        assert s.total_chi2_dof > 4 * best, s.name
    for s in result.scenes:
        if s.name.startswith("d060_U41_mu05_mur"):
            # kappa2 is the quantity that tells rolling friction apart
            assert s.scores["variance"].chi2_dof > 10 * best_var, s.name
            # less rotation (and a looser, differently sheared bed); with trimmed
            # trajectories (756 spheres x 4-8 windows) the ensemble error is large,
            # so mu_R = 0.05 is ~2-3 in chi^2/dof, not orders of magnitude
            assert s.scores["variance"].chi2_dof > 2.0, s.name
    d044 = result.scene("d044_U17_mu01")
    assert d044.total_chi2_dof > 100  # measured 532 (velocity errors with truncation part)
    assert d044.scores["velocity"].n_outliers >= 10
    assert d044.scores["variance"].chi2_dof > 50


def test_omega2_is_scored_with_the_scene_translation_but_not_ranked(result):
    best = result.best
    assert "omega2" in best.scores and not best.scores["omega2"].ranked
    assert "not ranked" in result.settings["omega2"]


def test_outputs_csv_json_png(result, tmp_path):
    csv = tmp_path / "cmp.csv"
    out = result.write(csv, tmp_path / "res.json", tmp_path / "cmp.png")
    table, sidecar = read_table(out["csv"], COMPARISON_COLUMNS)
    assert list(table["scene"]) == [s.name for s in result.scenes]
    assert list(table["rank"]) == [s.rank for s in result.scenes]
    assert np.allclose(table["variance_chi2_dof"],
                       [s.scores["variance"].chi2_dof for s in result.scenes])
    assert sidecar["made_by"] == "granmri compare"

    def no_nan(text):
        raise AssertionError(f"non-strict JSON constant {text}")

    res = json.loads((tmp_path / "res.json").read_text(), parse_constant=no_nan)
    assert len(res["position_mm"]) == N_VOXEL
    z = res["scenes"][0]["residuals"]["velocity"]["z"]
    assert len(z) == N_VOXEL and any(x is not None for x in z)
    assert (tmp_path / "cmp.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob(".*.tmp"))


def test_scores_by_hand():
    pos = np.arange(5) * 1e-4
    ok = np.array(["ok"] * 5)
    a = SimpleNamespace(position=pos, flag=ok, velocity=np.array([1.0, 2, 3, 4, np.nan]),
                        velocity_err=np.array([0.1, 0.1, 0.1, 0.1, 0.1]))
    b = SimpleNamespace(position=pos, flag=ok, velocity=np.array([1.0, 2.5, 3, 3.0, 5]),
                        velocity_err=np.array([0.1, 0.0, np.nan, 0.2, 0.1]))
    sc, res = scores(a, b, ["velocity"])
    # voxels 0, 1, 3 valid (2: no error on one side, 4: no value): z = 0, 5, 1/sqrt(0.05)
    z3 = 1.0 / math.sqrt(0.05)
    assert sc["velocity"].dof == 3
    assert sc["velocity"].chi2 == pytest.approx(25 + z3**2)
    assert sc["velocity"].chi2_dof == pytest.approx((25 + z3**2) / 3)
    assert sc["velocity"].n_outliers == 2 and OUTLIER_SIGMA == 3.0
    assert sc["velocity"].outlier_positions == pytest.approx((1e-4, 3e-4))
    assert np.isnan(res["velocity"]["z"][2]) and res["velocity"]["valid"].tolist() == [
        True, True, False, True, False]


def _shifted(experiment, tmp_path, **changes):
    from granmri_core.formats.hdf5 import read_signal

    exp = read_signal(experiment)
    attrs = {**exp.attrs, **changes.pop("attrs", {})}
    sig = PFGSignal(signal=exp.signal, p=exp.p, position=changes.pop("position", exp.position),
                    attrs=attrs)
    path = tmp_path / "bad.h5"
    write_signal(path, sig)
    return path


def test_unmatchable_scene_is_one_input_error(experiment, tmp_path):
    bad_r = _shifted(experiment, tmp_path, attrs={"inner_radius_m": 0.015})
    with pytest.raises(InputError, match="inner_radius_m = 0.015.*different geometry"):
        compare_api(bad_r, [D060], progress=False)
    from granmri_core.formats.hdf5 import read_signal

    pos = read_signal(experiment).position + 6e-3  # 6-9 mm: beyond the 7.65 mm gap
    outside = _shifted(experiment, tmp_path, position=pos)
    with pytest.raises(InputError, match="field of view"):
        compare_api(outside, [D060], progress=False)


def test_scene_resolution(tmp_path):
    assert find_scene(D060) == D060 / "trajectories_trimmed.h5"
    with pytest.raises(InputError, match="exactly one trajectory file"):
        find_scene(tmp_path)
    with pytest.raises(InputError, match="trajectory file or a folder"):
        find_scene(tmp_path / "missing")
    with pytest.raises(InputError, match="one or more"):
        compare_api(D060 / "experiment.h5", [], progress=False)


def test_independent_translational_input_ranks_omega2(experiment, tmp_path):
    """With a translational measurement of the experiment, <omega^2> enters the ranking."""
    traj = read_trajectories(D060 / "trajectories_trimmed.h5")
    from granmri_core.formats.hdf5 import read_signal

    exp = read_signal(experiment)
    from granmri_core.simulation.like import acquisition_like

    seq, roi = acquisition_like(exp, traj.geometry, particle_z_range(traj.position))
    trans = simulate(traj, seq, case="translation", roi=roi, snr=150.0, rng=8)
    trans.attrs["source"] = "experiment"
    res = compare_api(experiment, [D060], translational=trans, rng=1, progress=False)
    sc = res.best.scores["omega2"]
    assert sc.ranked and sc.dof >= 12
    assert "omega2" in res.settings["ranked_quantities"]
    assert res.best.total_chi2_dof < 1.0


# --------------------------------------------------------------------------- cancel, report
def test_report_counts_every_step_of_every_scene(experiment):
    calls = []
    res = compare_api(experiment, [D060, ROLLING[0]], rng=1, progress=False,
                      report=lambda done, total, text: calls.append((done, total, text)))
    # 1 step for the experiment's SNR, then simulate / average / process per scene, then done
    assert [c[0] for c in calls] == list(range(8))
    assert {c[1] for c in calls} == {7}
    assert [c[2] for c in calls] == [
        "experiment: processing (its signal-to-noise ratio)",
        "scene 1/2 d060_U41_mu05: simulating", "scene 1/2 d060_U41_mu05: averaging",
        "scene 1/2 d060_U41_mu05: processing",
        f"scene 2/2 {ROLLING[0].name}: simulating", f"scene 2/2 {ROLLING[0].name}: averaging",
        f"scene 2/2 {ROLLING[0].name}: processing", "compared 2 scene(s)"]
    assert res.best.name == "d060_U41_mu05"
    # without the averages and the SNR step: 2 steps per scene
    calls.clear()
    compare_api(experiment, [D060], decompose=False, noise="none", progress=False,
                report=lambda done, total, text: calls.append((done, total, text)))
    assert [(c[0], c[1]) for c in calls] == [(0, 2), (1, 2), (2, 2)]
    assert calls[1][2] == "scene 1/1 d060_U41_mu05: processing"


def test_cancel_after_the_first_scene_stops_before_the_next_step(experiment, tmp_path,
                                                                   monkeypatch):
    """Set from the report callback when scene 2 starts: its simulation never runs, and the
    caller writing after compare() (as the CLI does) writes nothing."""
    simulated = []
    real_simulate = COMPARE_MODULE.simulate_file

    def counting_simulate(path, *args, **kwargs):
        simulated.append(path)
        return real_simulate(path, *args, **kwargs)

    monkeypatch.setattr(COMPARE_MODULE, "simulate_file", counting_simulate)
    cancel = threading.Event()
    calls = []

    def report(done, total, text):
        calls.append((done, total, text))
        if text.startswith("scene 2/"):
            cancel.set()

    csv = tmp_path / "cmp.csv"
    with pytest.raises(Cancelled, match=r"^comparison cancelled$"):
        compare_api(experiment, [D060, ROLLING[0]], rng=1, progress=False, cancel=cancel,
                    report=report).write(csv, tmp_path / "res.json", tmp_path / "cmp.png")
    assert simulated == [D060 / "trajectories_trimmed.h5"]  # scene 2 was never simulated
    assert calls[-1] == (4, 7, f"scene 2/2 {ROLLING[0].name}: simulating")
    assert [c[0] for c in calls] == sorted(c[0] for c in calls)
    assert list(tmp_path.iterdir()) == []  # no output, no temporary file


def test_cancel_during_the_last_step_or_before_the_first_is_honoured(experiment, monkeypatch):
    cancel = threading.Event()
    real_scores = COMPARE_MODULE.scores

    def scores_then_cancel(*args, **kwargs):  # the last thing a scene does
        cancel.set()
        return real_scores(*args, **kwargs)

    monkeypatch.setattr(COMPARE_MODULE, "scores", scores_then_cancel)
    with pytest.raises(Cancelled, match="comparison cancelled"):
        compare_api(experiment, [D060], noise="none", progress=False, cancel=cancel)
    processed = []
    monkeypatch.setattr(COMPARE_MODULE, "process", lambda *a, **k: processed.append(a))
    with pytest.raises(Cancelled, match="comparison cancelled"):
        compare_api(experiment, [D060], progress=False, cancel=cancel)  # already set
    assert processed == []  # not even the experiment's SNR


def test_bad_hooks_are_input_errors(experiment):
    with pytest.raises(InputError, match=r"cancel = True: expected None or an object with "
                                         r"is_set\(\)"):
        compare_api(experiment, [D060], progress=False, cancel=True)
    with pytest.raises(InputError, match="report = 3: expected None or a callable"):
        compare_api(experiment, [D060], progress=False, report=3)
