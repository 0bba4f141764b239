"""SimulationOptions: the typed settings record behind simulate and plan_simulation (settings.py).

Truths: the keyword entry point :func:`simulate` (the record path must give the same signal,
bit for bit, since it is the same computation) and the InputError rules of the keywords.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from granmri_core.errors import InputError
from granmri_core.geometry.roi import make_roi, particle_z_range
from granmri_core.simulation import SimulationOptions as Exported
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.settings import DEFAULT_SATELLITES, SimulationOptions
from granmri_core.simulation.simulate import finalise, plan_simulation, simulate, simulate_partial
from granmri_core.simulation.synth import idealised_scene

SEQ = Sequence.bipolar(n_steps=8)


@pytest.fixture(scope="module")
def traj():
    return idealised_scene(60, variance=1e-4, omega_var=400.0, n_samples=2, rng=3)


def test_defaults_are_those_of_simulate():
    o = SimulationOptions()
    assert (o.sequence, o.case, o.method, o.n_satellites, o.roi, o.snr, o.quad_nodes) == (
        None, "both", "exact", DEFAULT_SATELLITES, None, None, None)
    assert (o.omega_model, o.time_model, o.faces, o.weights, o.store_samples) == (
        "mean", "continuous", "exact", "sphere", False)
    assert Exported is SimulationOptions


def test_record_is_frozen_and_checked_once():
    o = SimulationOptions(case="all")
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.case = "both"
    assert o.checked() is o and o.checked() is o  # a checked record is returned as it is
    assert o.cases == ("translation", "rotation", "both")
    bad = dataclasses.replace(o, method="magic")  # a variant is checked afresh
    with pytest.raises(InputError, match="method"):
        bad.checked()
    assert o == SimulationOptions(case="all")  # the checked mark does not count in equality
    assert "_valid" not in repr(o)


@pytest.mark.parametrize("kwargs, match", [
    ({"sequence": "bipolar"}, "sequence"), ({"case": "spin"}, "case"),
    ({"method": "magic"}, "method"), ({"omega_model": "right"}, "omega_model"),
    ({"time_model": "discrete"}, "time_model"), ({"faces": "none"}, "faces"),
    ({"method": "satellites", "n_satellites": 0}, "n_satellites"),
    ({"quad_nodes": 7}, "quad_nodes"), ({"quad_nodes": -2}, "quad_nodes"),
    ({"snr": -1.0}, "snr"), ({"weights": "mass"}, "weights"),
    ({"store_samples": 1}, "store_samples"),
    ({"weights": "volume", "method": "satellites"}, "weights"),
    ({"quad_tol": -1.0}, "quad_tol"),
])
def test_checked_refuses_what_simulate_refuses(traj, kwargs, match):
    with pytest.raises(InputError, match=match):
        SimulationOptions(**kwargs).checked()
    with pytest.raises(InputError, match=match):
        simulate(traj, **kwargs)


def test_region_checks_the_roi_against_the_geometry(traj):
    o = SimulationOptions(roi="annulus")
    with pytest.raises(InputError, match="roi"):
        o.region(traj.geometry, (0.0, 1e-3))  # an annulus in a box
    with pytest.raises(InputError, match="z_range"):
        SimulationOptions().region(traj.geometry, None)
    with pytest.raises(InputError, match="voxel_size"):
        SimulationOptions(voxel_size=-1.0).region(traj.geometry, (0.0, 1e-3))
    roi = make_roi(traj.geometry, "box", 1e-3)
    assert SimulationOptions(roi=roi).region(traj.geometry, None) is roi


def test_plan_simulation_takes_the_record(traj):
    with pytest.raises(InputError, match="options"):
        plan_simulation(traj.geometry, traj.radius, traj.n_sample, {"case": "all"})
    plan = plan_simulation(traj.geometry, traj.radius, traj.n_sample, None,
                           z_range=(0.0, 1e-2))
    assert plan.case == "both" and plan.method == "exact"


@pytest.mark.parametrize("kwargs", [
    {"case": "all", "snr": 20.0, "voxel_size": 1e-3},
    {"method": "satellites", "n_satellites": 50, "omega_model": "left", "roi": "box"},
    {"time_model": "paper", "weights": "volume", "store_samples": True, "quad_nodes": 8},
])
def test_the_record_path_equals_the_keywords(traj, kwargs):
    want = simulate(traj, SEQ, rng=5, progress=False, **kwargs)
    options = SimulationOptions(sequence=SEQ, **kwargs)
    gen = np.random.default_rng(5)
    plan = plan_simulation(traj.geometry, traj.radius, traj.n_sample, options, gen,
                           z_range=particle_z_range(traj.position))
    got = finalise(simulate_partial(traj, plan, progress=False), plan, gen)
    want = want if isinstance(want, dict) else {"one": want}
    got = got if isinstance(got, dict) else {"one": got}
    assert got.keys() == want.keys()
    for case, sig in want.items():
        np.testing.assert_array_equal(got[case].signal, sig.signal)
        np.testing.assert_array_equal(got[case].s0, sig.s0)
        np.testing.assert_equal(got[case].attrs, sig.attrs)
        if sig.samples is not None:
            np.testing.assert_array_equal(got[case].samples, sig.samples)
