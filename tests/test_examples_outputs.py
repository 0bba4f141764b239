"""Every CLI command reproduces the committed outputs of the bundled examples.

``granmri process`` runs on each shipped signal with the settings recorded in the committed
``profile_*.csv.json`` sidecar and must give the committed ``profile_*.csv`` numbers (relative
1e-9, NaN where NaN, the same flags). The expected values are read from the committed files,
so the test keeps working when they are regenerated (``example_experiments/build_examples.py``).

``dem_profile.csv`` was averaged from the full trajectories, which are not shipped: ``granmri
average`` on ``trajectories_trimmed.h5`` must write the same columns and flag vocabulary, and
the committed file must survive a read/write round trip through :class:`DEMProfile` unchanged.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from granmri_core.cli import main
from granmri_core.dem.average import FLAGS as DEM_FLAGS
from granmri_core.dem.average import DEMProfile, read_dem_profile

ROOT = Path(__file__).resolve().parents[1] / "example_experiments"
SCENES = sorted(p for p in ROOT.iterdir() if (p / "provenance.json").is_file())
PROFILES = ("experiment", "translation", "rotation", "both")
RTOL = 1e-9


def _read(path: Path) -> pd.DataFrame:
    # An independent reader (plain pandas), not the code under test.
    return pd.read_csv(path, keep_default_na=False, na_values=["nan"], dtype={"flag": str})


def _flags(settings: dict) -> list[str]:
    """The ``granmri process`` flags that reproduce a profile's recorded settings."""
    args = ["--model", settings["model"], "--fit-on", settings["fit_on"]]
    if settings.get("p_max_fixed") is not None:
        args += ["--p-max", repr(float(settings["p_max_fixed"]))]
    if settings.get("radius_source") == "argument":
        args += ["--radius-mm", repr(float(settings["radius_m"]) * 1e3)]
    if settings.get("translation_term", "").startswith("joint"):
        args += ["--joint"]
    unsupported = {"translational_source": settings.get("translational_source") is not None,
                   "noise_sigma": str(settings.get("noise_method", "")).startswith("given")}
    bad = [k for k, v in unsupported.items() if v]
    if bad:
        pytest.fail(f"the committed profile records settings this test cannot replay: {bad}")
    return args


def _compare(got: pd.DataFrame, expected: pd.DataFrame, what: str) -> None:
    assert list(got.columns) == list(expected.columns), what
    assert len(got) == len(expected), what
    for col in expected.columns:
        if col == "flag":
            assert got[col].tolist() == expected[col].tolist(), f"{what}: flags"
            continue
        x, y = got[col].to_numpy(np.float64), expected[col].to_numpy(np.float64)
        same = np.isclose(x, y, rtol=RTOL, atol=0.0, equal_nan=True)
        assert same.all(), (f"{what}: {col} differs in rows {np.flatnonzero(~same)[:5]}: "
                            f"{x[~same][:3]} vs {y[~same][:3]}")


@pytest.mark.parametrize("scene", SCENES, ids=lambda p: p.name)
def test_process_reproduces_committed_profiles(scene, tmp_path, capsys):
    for name in PROFILES:
        committed = scene / f"profile_{name}.csv"
        settings = json.loads(Path(str(committed) + ".json").read_text())
        signal = scene / ("experiment.h5" if name == "experiment" else f"simulated_{name}.h5")
        out = tmp_path / committed.name
        assert main(["process", str(signal), "-o", str(out), *_flags(settings)]) == 0
        _compare(_read(out), _read(committed), f"{scene.name}/{committed.name}")
        written = json.loads(Path(str(out) + ".json").read_text())
        assert {k: written[k] for k in ("model", "fit_on", "p_max_fixed")} == {
            k: settings[k] for k in ("model", "fit_on", "p_max_fixed")}
    capsys.readouterr()


@pytest.mark.parametrize("scene", SCENES, ids=lambda p: p.name)
def test_average_matches_committed_format(scene, tmp_path, capsys):
    committed = scene / "dem_profile.csv"
    expected = _read(committed)
    settings = json.loads(Path(str(committed) + ".json").read_text())
    out = tmp_path / "dem_profile.csv"
    assert main(["average", str(scene / "trajectories_trimmed.h5"), "-o", str(out),
                 "--roi", settings["roi"]]) == 0
    capsys.readouterr()
    got = _read(out)
    # every committed profile is a full-run spin-resolved average (the trimmed trajectories
    # cannot remake its numbers, only its format): the same columns, in order
    assert list(got.columns) == list(expected.columns)
    assert {"kappa2_mm2_per_s2", "kappa2_translational_mm2_per_s2",
            "kappa2_cross_mm2_per_s2"} <= set(got.columns)
    assert len(got) == len(expected) == settings["n_voxel"]
    np.testing.assert_allclose(got["position_mm"], expected["position_mm"], rtol=RTOL)
    for frame in (got, expected):
        used = {part for f in frame["flag"] for part in f.replace("|", ";").split(";")}
        assert used <= set(DEM_FLAGS)
    # the committed numbers survive reading into a DEMProfile and writing again
    profile = read_dem_profile(committed)
    assert isinstance(profile, DEMProfile)
    again = profile.to_csv(tmp_path / "again.csv")
    written = _read(again)
    assert list(written.columns) == list(expected.columns)
    _compare(written[list(expected.columns)], expected, f"{scene.name}/dem_profile.csv round trip")
