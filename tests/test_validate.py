"""One validation rule at every public boundary (granmri_core/_validate.py, units.py)."""

from __future__ import annotations

import numpy as np
import pytest

import granmri_core
from granmri_core import _validate, units
from granmri_core.dem.average import average
from granmri_core.errors import InputError
from granmri_core.formats.hdf5 import Geometry
from granmri_core.geometry.roi import make_roi
from granmri_core.signal import models
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.synth import idealised_scene


@pytest.mark.parametrize("value", [True, False, np.bool_(True), "1", None, [1.0], np.nan,
                                   np.inf, -np.inf])
def test_number_refuses_bools_text_and_non_finite(value):
    with pytest.raises(InputError, match="size = .*expected a finite number"):
        _validate.number("size", value)


@pytest.mark.parametrize("value", [3, 3.0, np.int32(3), np.int64(3), np.float32(3.0),
                                   np.float64(3.0)])
def test_number_accepts_python_and_numpy_scalars(value):
    out = _validate.number("n", value, positive=True, integer=True)
    assert out == 3 and type(out) is int
    assert type(_validate.number("x", value)) is float


def test_number_bounds_and_messages():
    assert _validate.number("x", None, allow_none=True) is None
    with pytest.raises(InputError, match="expected a finite positive number"):
        _validate.number("x", 0.0, positive=True)
    with pytest.raises(InputError, match="expected a finite number >= 2"):
        _validate.number("x", 1.5, minimum=2)
    with pytest.raises(InputError, match="expected an integer >= 1"):
        _validate.number("n", 2.5, integer=True, minimum=1)
    with pytest.raises(InputError, match="<= 5"):
        _validate.number("x", 6, maximum=5)
    with pytest.raises(InputError, match="my words"):
        _validate.number("x", -1, minimum=0, expected="my words")


def test_choice_and_rng():
    assert _validate.choice("roi", "box", ("paper", "box")) == "box"
    for bad in ("disc", True, ["box"], np.array(["a", "b"])):
        with pytest.raises(InputError, match="roi = .*expected one of"):
            _validate.choice("roi", bad, ("paper", "box"))
    gen = np.random.default_rng(1)
    assert _validate.rng(gen) is gen
    assert _validate.rng(np.int64(5)).integers(1000) == np.random.default_rng(5).integers(1000)
    for bad in (True, -1, 2.5, "seed"):
        with pytest.raises(InputError, match="rng"):
            _validate.rng(bad)


@pytest.mark.parametrize("call", [
    lambda: Sequence.bipolar(delta=True),
    lambda: idealised_scene(n_particles=True),
    lambda: make_roi(Geometry("box", box_min=(0, 0, 0), box_max=(1e-2,) * 3), "box",
                     voxel_size=True),
    lambda: idealised_scene(10, rng=True),
], ids=["sequence", "synth", "roi", "synth-rng"])
def test_bools_refused_at_every_boundary(call):
    with pytest.raises(InputError):
        call()


def test_numpy_scalars_accepted_at_every_boundary():
    seq = Sequence.bipolar(delta=np.float32(1e-3), Delta=np.float64(3.5e-3), n_steps=np.int64(8))
    assert seq.amplitudes.size == 8
    traj = idealised_scene(np.int64(20), radius=np.float64(3e-4), n_samples=np.int32(1), rng=1)
    assert average(traj, voxel_size=np.float64(1e-3), chunk_samples=np.int64(1)).n_voxel == 10


def test_constants_defined_once():
    assert models.GAMMA_PROTON is units.GAMMA_PROTON is granmri_core.GAMMA_PROTON
    # inverses used at the edges are exact: x * (1 / MM) is x * 1e3
    assert 1 / units.MM == 1e3 and 1 / units.MM2_PER_S2 == 1e6 and units.MM2 == 1e-6
    assert models.apparent_rotational_variance(2.0, 3.0) == pytest.approx(
        units.EQ14_FACTOR * 12.0, rel=1e-15)
