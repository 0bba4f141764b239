"""AverageOptions: the typed settings record behind average and plan_average (dem/settings.py).

Truths: the keyword entry point :func:`average` (the record path is the same computation, so
the same profile bit for bit) and the InputError rules of the keywords.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from granmri_core.dem import AverageOptions as Exported
from granmri_core.dem.average import (
    AverageOptions,
    average,
    average_partial,
    finalise,
    plan_average,
)
from granmri_core.errors import InputError
from granmri_core.formats.hdf5 import Geometry
from granmri_core.geometry.roi import QUADRATURE_TOL, make_roi
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.synth import idealised_scene

COUETTE = Geometry("couette", inner_radius=0.016, outer_radius=0.02365)


@pytest.fixture(scope="module")
def traj():
    return idealised_scene(80, variance=1e-4, omega_var=400.0, n_samples=3, rng=8)


def test_defaults_are_those_of_average():
    o = AverageOptions()
    assert (o.roi, o.include_fixed, o.z_center, o.height, o.tol, o.sequence) == (
        None, False, None, None, QUADRATURE_TOL, None)
    assert (o.omega_model, o.spin_weights) == ("mean", "volume")
    assert Exported is AverageOptions


def test_record_is_frozen_and_checked_once():
    o = AverageOptions(tol=1e-4)
    with pytest.raises(dataclasses.FrozenInstanceError):
        o.tol = 1e-3
    assert o.checked() is o and o.checked() is o
    with pytest.raises(InputError, match="tol"):
        dataclasses.replace(o, tol=0.5).checked()
    assert o == AverageOptions(tol=1e-4) and "_valid" not in repr(o)


@pytest.mark.parametrize("kwargs, match", [
    ({"tol": 1.0}, "tol"), ({"tol": 0.0}, "tol"), ({"sequence": "bipolar"}, "sequence"),
    ({"omega_model": "right"}, "omega_model"), ({"spin_weights": "mass"}, "spin_weights"),
])
def test_checked_refuses_what_average_refuses(traj, kwargs, match):
    with pytest.raises(InputError, match=match):
        AverageOptions(**kwargs).checked()
    with pytest.raises(InputError, match=match):
        average(traj, progress=False, **kwargs)


def test_region_and_plan_take_the_record(traj):
    other = make_roi(COUETTE, "annulus", 1e-3)
    with pytest.raises(InputError, match="roi"):
        AverageOptions(roi=other).region(traj.geometry, (0.0, 1e-3))
    with pytest.raises(InputError, match="roi"):
        AverageOptions(roi="paper").region(traj.geometry, (0.0, 1e-3))  # paper in a box
    with pytest.raises(InputError, match="options"):
        plan_average(traj.geometry, traj.radius, (0.0, 1e-3), {"roi": "box"})
    plan = plan_average(traj.geometry, traj.radius, (0.0, 1e-3))
    assert plan.roi.kind == "box" and plan.settings["z_center_source"] == (
        "middle of the first sample's particle z range")


@pytest.mark.parametrize("kwargs", [
    {},
    {"voxel_size": 1e-3, "include_fixed": True, "omega_model": "left",
     "spin_weights": "sphere", "sequence": Sequence.bipolar(delta=1e-3, Delta=3e-3)},
])
def test_the_record_path_equals_the_keywords(traj, kwargs):
    want = average(traj, progress=False, **kwargs)
    z_end = traj.position[0, -1, :, 2]
    plan = plan_average(traj.geometry, traj.radius, (float(z_end.min()), float(z_end.max())),
                        AverageOptions(**kwargs), fixed=traj.fixed, attrs=dict(traj.attrs))
    got = finalise(average_partial(traj, plan), plan)
    for name in ("position", "n_eff", "volume_fraction", "velocity", "variance", "variance_err",
                 "omega_variance", "kappa2", "kappa2_err"):
        np.testing.assert_allclose(getattr(got, name), getattr(want, name), rtol=1e-12,
                                   atol=0.0, err_msg=name)
    assert list(got.flag) == list(want.flag)
    np.testing.assert_equal(got.settings, want.settings)
