"""Which DEM run matches the experiment: like-with-like comparison and agreement scores.

For every scene (a trajectory file, or a folder holding one) :func:`compare`

1. simulates the scene with the experiment's own acquisition
   (:func:`~granmri_core.simulation.like.acquisition_like`: p values, waveform, voxels, ROI),
   keeping the per-sample signals so that the simulation carries its ensemble error,
2. averages it directly (MRI-consistent, spin-resolved, on the same ROI and sequence; SPEC §8):
   the scene's translational part kappa2_translational and cross term, for the decomposition,
3. processes the experiment and the simulation with identical settings
   (:func:`granmri_core.process`; the simulation's errors include the jackknife over samples),
4. scores agreement per quantity over the voxels valid on both sides.

A caller can follow and stop the run: ``report(done, total, text)`` is called before every
step (the experiment's processing for its SNR, then simulate / average / process of each
scene: "scene 2/4 d044_U17_mu01: simulating"), and a set ``cancel`` raises
:class:`~granmri_core.errors.Cancelled` at the next step (the step running finishes first;
nothing is returned, so nothing is written).

Scores
------
For a quantity x (velocity, apparent variance kappa2, excess kurtosis, <omega^2>) and a voxel i
valid on both sides (finite values and errors), the normalised residual is

    z_i = (x_exp,i - x_sim,i) / sqrt(sigma_exp,i^2 + sigma_sim,i^2)

(kurtosis and <omega^2> not where either side flags ``zero_variance``: wall-glued voxels)

chi^2/dof = sum z_i^2 / n (no fitted parameters: dof = n), and the voxels with |z_i| > 3 are
the ones disagreeing beyond 3 sigma. Scenes are ranked by the total chi^2/dof over the ranked
quantities (sum of chi^2 over sum of dof).

<omega^2> needs a translational part. With an independent translational input for the
experiment (``translational=``) both sides are decomposed and <omega^2> is ranked. Without one,
both sides are decomposed with the *scene's* own DEM translational part: the score then asks
"does the scene's rotation explain the experiment, given the scene's translation", carries
little information beyond kappa2 and is reported but left out of the ranking. Voxels are treated
as independent (neighbouring voxels thinner than a grain are not quite), so chi^2/dof is a
relative measure between scenes first.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._atomic import atomic_paths
from ._validate import choice
from ._validate import rng as check_rng
from .errors import Cancelled, FileFormatError, InputError
from .formats import tables
from .formats.hdf5 import PFGSignal, read_signal, trajectory_info
from .processing.decompose import TranslationalProfile
from .processing.process import Profile, process
from .scale import average_file, simulate_file
from .simulation.like import acquisition_like, check_trimmed, file_z_range, like_attrs
from .units import MM, MM2_PER_S2, MM_PER_S

__all__ = [
    "QUANTITIES",
    "OUTLIER_SIGMA",
    "NOISE_MODELS",
    "experiment_snr",
    "QuantityScore",
    "SceneComparison",
    "Comparison",
    "compare",
    "find_scene",
    "scores",
    "translational_from_dem",
    "COMPARISON_COLUMNS",
    "Report",
]

#: Progress hook of :func:`compare`: ``report(done, total, text)``, ``done`` of ``total``
#: steps finished and ``text`` the step starting ("scene 2/4 d044_U17_mu01: simulating").
Report = Callable[[int, int, str], None]

#: Quantity -> (Profile value attribute, its error attribute, CSV factor, CSV unit, meaning).
QUANTITIES: dict[str, tuple[str, str, float, str, str]] = {
    "velocity": ("velocity", "velocity_err", 1 / MM_PER_S, "mm/s", "mean velocity"),
    "variance": ("variance", "variance_err", 1 / MM2_PER_S2, "mm^2/s^2",
                 "apparent variance kappa2 (second cumulant of the spin velocities)"),
    "kurtosis": ("kurtosis", "kurtosis_err", 1.0, "", "excess kurtosis k4/k2^2"),
    "omega2": ("omega_variance", "omega_variance_err", 1.0, "rad^2/s^2",
               "<omega^2> of the decomposition"),
}
#: Noise of the simulated acquisitions (:func:`compare`).
NOISE_MODELS = ("match", "none")
# Quantities that are ratios to, or parts of, the variance: undefined where it is ~0 (voxels
# flagged zero_variance, e.g. wall-glued grains), so such voxels are not scored for them.
_NEED_VARIANCE = ("kurtosis", "omega2")
#: |z| beyond which a voxel disagrees.
OUTLIER_SIGMA = 3.0


@dataclass(frozen=True)
class QuantityScore:
    """Agreement of one quantity between the experiment and one scene.

    Attributes
    ----------
    quantity : str
        Key of :data:`QUANTITIES`.
    chi2 : float
        sum of z^2 over the voxels valid on both sides.
    dof : int
        Number of those voxels.
    chi2_dof : float
        chi2 / dof (NaN when dof = 0).
    n_outliers : int
        Voxels with |z| > :data:`OUTLIER_SIGMA`.
    outlier_positions : tuple of float
        Their positions, m.
    ranked : bool
        Whether the quantity enters the scene's total.
    """

    quantity: str
    chi2: float
    dof: int
    chi2_dof: float
    n_outliers: int
    outlier_positions: tuple[float, ...]
    ranked: bool = True


@dataclass(frozen=True)
class SceneComparison:
    """One scene against the experiment.

    Attributes
    ----------
    name : str
        Scene name (its folder's name, or the trajectory file's stem).
    trajectory_file : str
    rank : int
        1 = best (lowest ``total_chi2_dof``; NaN totals rank last).
    total_chi2_dof : float
        Sum of chi^2 over sum of dof of the ranked quantities.
    scores : mapping of str to QuantityScore
    residuals : mapping of str to dict of ndarray
        Per quantity: ``experiment``, ``experiment_err``, ``simulation``, ``simulation_err``,
        ``z`` (NaN where not valid on both sides), ``valid`` (bool), shape (n_voxel,), SI.
    simulation : Profile
        The processed like-with-like simulation.
    experiment : Profile
        The experiment processed with the same settings (and, for <omega^2>, this scene's
        translational part unless an independent one was given).
    dem : DEMProfile or None
        The scene's direct averages on the same ROI and sequence (None: ``decompose=False``).
    timings_s : mapping of str to float
        ``simulate``, ``average``, ``process`` wall times.
    """

    name: str
    trajectory_file: str
    rank: int
    total_chi2_dof: float
    scores: Mapping[str, QuantityScore]
    residuals: Mapping[str, Mapping[str, np.ndarray]] = field(repr=False)
    simulation: Profile = field(repr=False)
    experiment: Profile = field(repr=False)
    dem: Any = field(repr=False)
    timings_s: Mapping[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Comparison:
    """Result of :func:`compare`: scenes best first.

    Attributes
    ----------
    experiment_file : str
    position : ndarray, shape (n_voxel,)
        The experiment's voxel centres, m.
    scenes : tuple of SceneComparison
        Sorted by rank.
    settings : mapping
        Processing settings (identical on both sides), acquisition, score definitions.
    timings_s : mapping of str to float
        Totals of ``simulate``, ``average``, ``process`` over the scenes, and ``total``.
    """

    experiment_file: str
    position: np.ndarray = field(repr=False)
    scenes: tuple[SceneComparison, ...]
    settings: Mapping[str, Any] = field(repr=False)
    timings_s: Mapping[str, float] = field(default_factory=dict)

    @property
    def best(self) -> SceneComparison:
        """The first-ranked scene."""
        return self.scenes[0]

    def scene(self, name: str) -> SceneComparison:
        """The scene called ``name``."""
        for s in self.scenes:
            if s.name == name:
                return s
        raise InputError("scene", name, f"one of {[s.name for s in self.scenes]}")

    def table(self) -> dict[str, np.ndarray]:
        """One row per scene (rank order): the columns of :data:`COMPARISON_COLUMNS`."""
        rows: dict[str, list] = {"rank": [], "scene": [], "total_chi2_dof": [],
                                 "trajectory_file": []}
        for q in QUANTITIES:
            for part in ("chi2_dof", "dof", "n_outliers"):
                rows[f"{q}_{part}"] = []
        for s in self.scenes:
            rows["rank"].append(s.rank)
            rows["scene"].append(s.name)
            rows["total_chi2_dof"].append(s.total_chi2_dof)
            rows["trajectory_file"].append(s.trajectory_file)
            for q in QUANTITIES:
                sc = s.scores.get(q)
                rows[f"{q}_chi2_dof"].append(math.nan if sc is None else sc.chi2_dof)
                rows[f"{q}_dof"].append(0 if sc is None else sc.dof)
                rows[f"{q}_n_outliers"].append(0 if sc is None else sc.n_outliers)
        return {k: np.asarray(v) for k, v in rows.items()}

    def to_csv(self, path: str | os.PathLike) -> Path:
        """Write the score table and its JSON sidecar (settings) atomically."""
        return tables.write_table(path, COMPARISON_COLUMNS, self.table(), self._sidecar())

    def residuals_json(self) -> dict:
        """Per-voxel residuals of every scene and quantity (CSV units), strict-JSON ready."""
        out = {"experiment_file": self.experiment_file, "position_mm": self.position / MM,
               "outlier_sigma": OUTLIER_SIGMA, "units": {q: v[3] for q, v in QUANTITIES.items()},
               "scenes": []}
        for s in self.scenes:
            entry = {"name": s.name, "rank": s.rank, "trajectory_file": s.trajectory_file,
                     "total_chi2_dof": s.total_chi2_dof, "timings_s": dict(s.timings_s),
                     "scores": {}, "residuals": {}}
            for q, sc in s.scores.items():
                entry["scores"][q] = {
                    "chi2": sc.chi2, "dof": sc.dof, "chi2_dof": sc.chi2_dof,
                    "n_outliers": sc.n_outliers, "ranked": sc.ranked,
                    "outlier_positions_mm": [x / MM for x in sc.outlier_positions]}
                factor = QUANTITIES[q][2]
                r = s.residuals[q]
                entry["residuals"][q] = {
                    "experiment": r["experiment"] * factor,
                    "experiment_err": r["experiment_err"] * factor,
                    "simulation": r["simulation"] * factor,
                    "simulation_err": r["simulation_err"] * factor,
                    "z": r["z"], "valid": r["valid"]}
            out["scenes"].append(entry)
        return tables.jsonable(_nan_to_none(out))

    def write(self, csv: str | os.PathLike, json_path: str | os.PathLike | None = None,
              png: str | os.PathLike | None = None) -> dict[str, Path]:
        """Write the CSV (+ sidecar), the residual JSON and the PNG, each atomically.

        The JSON and PNG are made first and renamed into place only after the CSV (and its
        sidecar) was written, so a failure while making any of them replaces none.
        """
        csv = Path(csv)
        outs = {"csv": csv}
        extra = [("json", json_path), ("png", png)]
        extra = [(k, Path(p)) for k, p in extra if p is not None]
        with atomic_paths(*(p for _, p in extra)) as temps:
            for (kind, _), tmp in zip(extra, temps, strict=True):
                if kind == "json":
                    tmp.write_text(json.dumps(self.residuals_json(), indent=1) + "\n")
                else:
                    self.plot(tmp)
            self.to_csv(csv)
        outs.update({k: p for k, p in extra})
        return outs

    def plot(self, path: str | os.PathLike) -> Path:
        """PNG of the profiles (experiment and every scene) and the normalised residuals."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        qs = [q for q in QUANTITIES if any(q in s.scores for s in self.scenes)]
        fig, axes = plt.subplots(2, len(qs), figsize=(4.6 * len(qs), 7.2), squeeze=False,
                                 sharex=True)
        x = self.position / MM
        for j, q in enumerate(qs):
            _, _, factor, unit, meaning = QUANTITIES[q]
            top, bottom = axes[0, j], axes[1, j]
            first = True
            for k, s in enumerate(self.scenes):
                if q not in s.residuals:
                    continue
                r = s.residuals[q]
                color = f"C{k % 10}"
                if first:
                    ok = np.isfinite(r["experiment"])
                    top.errorbar(x[ok], r["experiment"][ok] * factor,
                                 _bars(r["experiment_err"][ok]) * factor, fmt="o", ms=3,
                                 color="k", lw=0.8, label="experiment", zorder=5)
                    first = False
                sim, err = r["simulation"] * factor, _bars(r["simulation_err"]) * factor
                top.plot(x, sim, "-", color=color, lw=1.2,
                         label=f"{s.rank}. {s.name} (χ²/dof {s.scores[q].chi2_dof:.3g})")
                top.fill_between(x, sim - err, sim + err, color=color, alpha=0.2, lw=0)
                z = np.where(r["valid"], r["z"], np.nan)
                bottom.plot(x, z, "o-", color=color, ms=3, lw=0.8, label=s.name)
            _robust_ylim(top, [s.residuals[q][k] * factor for s in self.scenes
                               if q in s.residuals for k in ("experiment", "simulation")])
            bottom.axhspan(-OUTLIER_SIGMA, OUTLIER_SIGMA, color="0.85", zorder=0)
            bottom.axhline(0, color="k", lw=0.6)
            top.set_ylabel(f"{q} ({unit})" if unit else q)
            top.set_title(meaning, fontsize=9)
            top.legend(fontsize=7)
            top.grid(alpha=0.3)
            bottom.set_ylabel("(exp − sim) / σ")
            bottom.set_xlabel("distance from inner wall (mm)")
            bottom.grid(alpha=0.3)
            ymax = np.nanmax(np.abs([np.nanmax(np.abs(np.where(s.residuals[q]["valid"],
                                                                  s.residuals[q]["z"], 0)))
                                     for s in self.scenes if q in s.residuals] + [4.0]))
            bottom.set_ylim(-min(ymax, 50) * 1.1, min(ymax, 50) * 1.1)
        fig.suptitle(f"{Path(self.experiment_file).name}: like-with-like simulations of "
                     f"{len(self.scenes)} scene(s); grey band ±{OUTLIER_SIGMA:g}σ")
        fig.tight_layout(rect=(0, 0, 1, 0.96))
        fig.savefig(path, dpi=90, format="png")
        plt.close(fig)
        return Path(path)

    def _sidecar(self) -> dict:
        return {"made_by": "granmri compare", "experiment_file": self.experiment_file,
                "columns": tables.describe(COMPARISON_COLUMNS), **dict(self.settings),
                "timings_s": dict(self.timings_s)}


def _robust_ylim(ax, arrays) -> None:
    """y range of the values (not of huge error bars of near-empty voxels)."""
    vals = np.concatenate([np.asarray(a, dtype=np.float64).ravel() for a in arrays])
    vals = vals[np.isfinite(vals)]
    if vals.size:
        lo, hi = float(vals.min()), float(vals.max())
        pad = 0.15 * (hi - lo) if hi > lo else 1.0
        ax.set_ylim(lo - pad, hi + pad)


def _bars(err: np.ndarray) -> np.ndarray:
    err = np.asarray(err, dtype=np.float64)
    return np.where(np.isfinite(err), err, 0.0)


def _nan_to_none(obj):
    """NaN -> None (JSON null) in nested containers and arrays."""
    if isinstance(obj, dict):
        return {k: _nan_to_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_nan_to_none(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _nan_to_none(obj.tolist())
    if isinstance(obj, (float, np.floating)) and not math.isfinite(float(obj)):
        return None
    return obj


def _score_columns() -> tuple[tables.Column, ...]:
    cols = [tables.Column("rank", "rank", kind="int", description="1 = best"),
            tables.Column("scene", "scene", kind="text", description="scene name"),
            tables.Column("total_chi2_dof", "total_chi2_dof",
                          description="sum chi^2 / sum dof of the ranked quantities")]
    for q, (_, _, _, _, meaning) in QUANTITIES.items():
        cols += [
            tables.Column(f"{q}_chi2_dof", f"{q}_chi2_dof",
                          description=f"{meaning}: chi^2/dof over voxels valid on both sides"),
            tables.Column(f"{q}_dof", f"{q}_dof", kind="int",
                          description=f"{meaning}: voxels valid on both sides"),
            tables.Column(f"{q}_n_outliers", f"{q}_n_outliers", kind="int",
                          description=f"{meaning}: voxels with |z| > {OUTLIER_SIGMA:g}")]
    cols.append(tables.Column("trajectory_file", "trajectory_file", kind="text",
                              description="the scene's trajectory file"))
    return tuple(cols)


#: Columns of the comparison CSV (one row per scene, rank order).
COMPARISON_COLUMNS = _score_columns()


# --------------------------------------------------------------------------- scoring
def scores(experiment: Profile, simulation: Profile, quantities: Sequence[str] | None = None,
           *, ranked: Sequence[str] | None = None
           ) -> tuple[dict[str, QuantityScore], dict[str, dict[str, np.ndarray]]]:
    """chi^2/dof and 3-sigma outliers of each quantity between two profiles on one grid.

    Parameters
    ----------
    experiment, simulation : Profile
        Same voxels (positions equal to 1e-9 m).
    quantities : sequence of str, optional
        Keys of :data:`QUANTITIES`; default those both profiles have.
    ranked : sequence of str, optional
        Quantities marked as entering the total (default all scored).

    Returns
    -------
    scores : dict of str to QuantityScore
    residuals : dict of str to dict of ndarray, shape (n_voxel,)

    Raises
    ------
    InputError
        Different voxel positions.
    """
    if experiment.position.shape != simulation.position.shape or np.any(
            np.abs(experiment.position - simulation.position) > 1e-9):
        raise InputError("simulation.position", f"{simulation.position.size} voxels",
                         f"the experiment's {experiment.position.size} voxel positions")
    if quantities is None:
        quantities = [q for q, (a, _, _, _, _) in QUANTITIES.items()
                      if getattr(experiment, a) is not None and getattr(simulation, a) is not None]
    ranked = list(quantities) if ranked is None else list(ranked)
    out, res = {}, {}
    for q in quantities:
        attr, err_attr = QUANTITIES[q][:2]
        xe, se = _values(experiment, attr, err_attr)
        xs, ss = _values(simulation, attr, err_attr)
        var = se**2 + ss**2
        with np.errstate(invalid="ignore"):
            valid = np.isfinite(xe) & np.isfinite(xs) & np.isfinite(var) & (var > 0)
        if q in _NEED_VARIANCE:
            valid &= ~(_flagged(experiment, "zero_variance") | _flagged(simulation,
                                                                          "zero_variance"))
        with np.errstate(invalid="ignore"):
            z = np.where(valid, (xe - xs) / np.sqrt(np.where(valid, var, 1.0)), np.nan)
        n = int(valid.sum())
        chi2 = float(np.sum(z[valid] ** 2))
        bad = valid & (np.abs(np.where(valid, z, 0.0)) > OUTLIER_SIGMA)
        out[q] = QuantityScore(q, chi2, n, chi2 / n if n else math.nan, int(bad.sum()),
                               tuple(float(p) for p in experiment.position[bad]), q in ranked)
        res[q] = {"experiment": xe, "experiment_err": se, "simulation": xs,
                  "simulation_err": ss, "z": z, "valid": valid}
    return out, res


def _flagged(profile: Profile, name: str) -> np.ndarray:
    return np.array([name in tables.split_flags(f) for f in profile.flag], dtype=bool)


def _values(profile: Profile, attr: str, err_attr: str) -> tuple[np.ndarray, np.ndarray]:
    n = profile.position.size
    value, err = getattr(profile, attr), getattr(profile, err_attr)
    if value is None:
        return np.full(n, np.nan), np.full(n, np.nan)
    return (np.asarray(value, dtype=np.float64),
            np.full(n, np.nan) if err is None else np.asarray(err, dtype=np.float64))


def _total(sc: Mapping[str, QuantityScore]) -> float:
    chi2 = sum(s.chi2 for s in sc.values() if s.ranked and s.dof)
    dof = sum(s.dof for s in sc.values() if s.ranked)
    return chi2 / dof if dof else math.nan


# --------------------------------------------------------------------------- scenes
def find_scene(scene: str | os.PathLike) -> Path:
    """The trajectory file of a scene: the file itself, or the one trajectory file in a folder.

    Raises
    ------
    InputError
        Missing path, a file that is not a trajectory file, or a folder with none or several.
    """
    path = Path(scene)
    if path.is_file():
        trajectory_info(path)  # FileFormatError if it is not a trajectory file
        return path
    if not path.is_dir():
        raise InputError("scene", str(scene), "a trajectory file or a folder holding one")
    found = []
    for candidate in sorted(path.glob("*.h5")):
        try:
            trajectory_info(candidate)
        except FileFormatError:
            continue
        found.append(candidate)
    if len(found) != 1:
        raise InputError("scene", str(scene), "a folder holding exactly one trajectory file "
                         f"(found {len(found)}: {[p.name for p in found][:4]})")
    return found[0]


def _names(paths: list[Path], given: list) -> list[str]:
    names = [Path(g).name if Path(g).is_dir() else p.stem for g, p in zip(given, paths,
                                                                          strict=True)]
    if len(set(names)) < len(names):
        names = [f"{p.parent.name}/{p.stem}" if not Path(g).is_dir() else Path(g).name
                 for g, p in zip(given, paths, strict=True)]
    if len(set(names)) < len(names):
        names = [str(p) for p in paths]
    return names


def translational_from_dem(dem) -> TranslationalProfile | None:
    """The spin-resolved translational part (and cross term) of a DEM profile, or None.

    MRI-consistent (SPEC §8): kappa2_translational of the same ROI and sequence, every spin of
    every grain slice; voxels without a finite value are left uncovered.
    """
    k2 = getattr(dem, "kappa2_translational", None)
    if k2 is None:
        return None
    k2 = np.asarray(k2, dtype=np.float64)
    err = np.asarray(dem.kappa2_translational_err, dtype=np.float64)
    ok = np.isfinite(k2) & np.isfinite(err)
    if not ok.any():
        return None
    cross = getattr(dem, "kappa2_cross", None)
    cross_err = getattr(dem, "kappa2_cross_err", None)
    use_cross = cross is not None and cross_err is not None and np.all(
        np.isfinite(np.asarray(cross)[ok]) & np.isfinite(np.asarray(cross_err)[ok]))
    return TranslationalProfile(
        position=dem.position[ok], variance=k2[ok], variance_err=err[ok],
        source="granmri compare: the scene's direct average", excluded=dem.position[~ok],
        cross=np.asarray(cross)[ok] if use_cross else None,
        cross_err=np.asarray(cross_err)[ok] if use_cross else None,
        definition="spin-resolved kappa2_translational (MRI-consistent: every spin of every "
                   "grain slice, glued grains and the acquisition's windows)")


# --------------------------------------------------------------------------- compare
def compare(experiment: PFGSignal | str | os.PathLike, scenes: Sequence[str | os.PathLike], *,
            roi: str | None = None, translational=None, decompose: bool = True,
            process_options: Mapping[str, Any] | None = None, weights: str = "sphere",
            noise: str = "match", rng=None, chunk_samples: int | None = None,
            progress: bool | None = None, cancel=None, report: Report | None = None
            ) -> Comparison:
    """Simulate each scene like the experiment, process both alike and score the agreement.

    Parameters
    ----------
    experiment : PFGSignal or path
        The measured (or synthetic) signal; its acquisition is read from its ``p``,
        ``position`` and attributes (:func:`~granmri_core.simulation.like.acquisition_like`).
    scenes : sequence of path
        Trajectory files, or folders holding one each (at least one).
    roi : {"paper", "annulus", "box"}, optional
        ROI kind for an experiment that records none.
    translational : TranslationalProfile, PFGSignal or path, optional
        An independent translational measurement for the experiment; <omega^2> is then ranked.
    decompose : bool
        Average each scene directly and score <omega^2> (needs the spin-resolved averages);
        ``False`` skips the averages.
    process_options : mapping, optional
        Keyword arguments of :func:`granmri_core.process`, used for both sides (not
        ``translational``).
    weights : {"sphere", "volume"}
        Simulation (and spin-resolved average) weight of a sphere.
    noise : {"match", "none"}
        ``"match"`` (default): the simulated acquisition gets complex Gaussian noise at the
        experiment's signal-to-noise ratio, max(S0) / median(noise sigma) of the experiment's
        own processing, so that the estimator (fit windows, truncation rule) meets data of the
        same quality on both sides; its error enters the simulation's fit and jackknife errors.
        ``"none"``: noise-free simulations (their errors are then the ensemble's alone, and
        the two sides' fit windows differ).
    rng : numpy.random.Generator or int or None
        Noise of the simulations (``noise="match"``).
    chunk_samples : int, optional
        Samples per chunk of the file-based simulation and average.
    progress : bool, optional
        tqdm bar over scenes (default: only on a terminal).
    cancel : threading.Event, optional
        Anything with an ``is_set()`` method. Checked before every step (the experiment's
        processing, and simulate / average / process of each scene) and once more before the
        result is made; once set, :class:`~granmri_core.errors.Cancelled` is raised there. The
        step running when it is set finishes first (the core's simulation and average run
        to their end once called): the run stops within one step.
    report : callable, optional
        ``report(done, total, text)`` (:data:`Report`), called from the calling thread before
        every step with the number of steps finished, the number of steps (constant over a
        run: 1 for the experiment's processing with ``noise="match"``, then 3 per scene, 2
        with ``decompose=False``) and what starts, e.g. ``"scene 2/4 d044_U17_mu01:
        simulating"``; a last call with ``done == total`` once every scene is scored.

    Returns
    -------
    Comparison

    Raises
    ------
    InputError
        No scene, a scene that is not a trajectory file (or folder of one), an acquisition that
        cannot be matched (missing attributes, different geometry, voxels outside the scene's
        field of view), frames that do not cover the waveform, bad processing options.
    Cancelled
        ``cancel`` was set (message ``"comparison cancelled"``); no result.
    """
    from tqdm.auto import tqdm

    t_start = time.perf_counter()
    src = "in memory" if isinstance(experiment, PFGSignal) else str(experiment)
    exp = experiment if isinstance(experiment, PFGSignal) else read_signal(experiment)
    if isinstance(scenes, (str, os.PathLike)) or len(scenes) == 0:
        raise InputError("scenes", scenes, "a list of one or more trajectory files or folders")
    if not isinstance(decompose, (bool, np.bool_)):
        raise InputError("decompose", decompose, "True or False")
    options = dict(process_options or {})
    for key in ("translational", "signal"):
        if key in options:
            raise InputError(f"process_options.{key}", options[key],
                             "not a process option here (compare sets it)")
    choice("noise", noise, NOISE_MODELS)
    choice("weights", weights, ("sphere", "volume"))
    if cancel is not None and not callable(getattr(cancel, "is_set", None)):
        raise InputError("cancel", cancel, "None or an object with is_set() "
                         "(threading.Event)")
    if report is not None and not callable(report):
        raise InputError("report", report, "None or a callable report(done, total, text)")
    gen = check_rng(rng)
    paths = [find_scene(s) for s in scenes]
    names = _names(paths, list(scenes))
    step = _Steps(cancel, report, (noise == "match") + len(paths) * (3 if decompose else 2))
    step("experiment: processing (its signal-to-noise ratio)" if noise == "match" else None)
    snr = experiment_snr(process(exp, **options)) if noise == "match" else None
    results = []
    with tqdm(list(zip(names, paths, strict=True)), desc="compare", unit="scene",
              disable=None if progress is None else not progress) as bar:
        for k, (name, path) in enumerate(bar):
            bar.set_postfix_str(name)
            prefix = f"scene {k + 1}/{len(paths)} {name}: "
            results.append(_one_scene(exp, src, name, path, roi, translational, decompose,
                                      options, weights, chunk_samples, snr, gen,
                                      lambda what, prefix=prefix: step(prefix + what)))
    step.finish(f"compared {len(paths)} scene(s)")
    order = sorted(range(len(results)),
                   key=lambda i: (not math.isfinite(results[i].total_chi2_dof),
                                  results[i].total_chi2_dof if math.isfinite(
                                      results[i].total_chi2_dof) else 0.0))
    ranked = tuple(dataclasses.replace(results[i], rank=k + 1) for k, i in enumerate(order))
    totals = {k: float(sum(s.timings_s[k] for s in ranked))
              for k in ("simulate", "average", "process")}
    totals["total"] = time.perf_counter() - t_start
    independent = translational is not None
    settings = {
        "process_options": options, "weights": weights, "noise": noise,
        "simulated_snr": snr,
        "acquisition": ("each scene simulated and averaged like the experiment: its p values "
                        "and gradient waveform (delta, Delta), voxel centres and size, ROI kind "
                        "and bar size; bar z centre = middle of the scene's particles"),
        "score": ("z = (x_exp - x_sim) / sqrt(err_exp^2 + err_sim^2) per voxel valid on both "
                  "sides; chi2_dof = sum z^2 / n; outliers |z| > 3; total = sum chi2 / sum dof "
                  "of the ranked quantities; simulation errors include the jackknife over "
                  "samples (ensemble error)"),
        "ranked_quantities": [q for q in QUANTITIES if q != "omega2" or independent],
        "omega2": ("both sides decomposed; the experiment with the independent translational "
                   "input" if independent else
                   "both sides decomposed with the scene's own DEM translational part "
                   "(kappa2_translational and cross term of the direct average): reported, "
                   "not ranked") if decompose else "not scored (decompose=False)",
    }
    return Comparison(src, np.asarray(exp.position, dtype=np.float64).copy(), ranked, settings,
                      totals)


def experiment_snr(profile: Profile) -> float | None:
    """max(S0) / median(noise sigma) of a processed signal (None if noise-free or unknown)."""
    s0 = np.asarray(profile.s0, dtype=np.float64)
    sigma = np.asarray(profile.noise_sigma, dtype=np.float64)
    ok = np.isfinite(sigma) & (sigma > 0)
    if not ok.any() or not np.any(np.isfinite(s0)):
        return None
    snr = float(np.nanmax(s0)) / float(np.median(sigma[ok]))
    return snr if math.isfinite(snr) and snr > 0 else None


class _Steps:
    """The steps of one :func:`compare` run: each reports, then checks ``cancel``.

    Reporting first lets a caller see which step the cancel stopped before (and set the
    event from its report callback, as the tests do).
    """

    def __init__(self, cancel, report: Report | None, total: int):
        self.cancel, self.report, self.total, self.done = cancel, report, total, 0

    def __call__(self, text: str | None) -> None:
        """A step starts (``None``: only the cancel check, no step counted)."""
        if text is not None:
            if self.report is not None:
                self.report(self.done, self.total, text)
            self.done += 1
        self.check()

    def check(self) -> None:
        if self.cancel is not None and self.cancel.is_set():
            raise Cancelled("comparison")

    def finish(self, text: str) -> None:
        """Every step done: a last check (a cancel during the last step is honoured), then
        the final report."""
        self.check()
        if self.report is not None:
            self.report(self.done, self.total, text)


def _one_scene(exp: PFGSignal, src: str, name: str, path: Path, roi_kind, translational,
               decompose: bool, options: dict, weights: str, chunk_samples, snr, gen,
               step: Callable[[str], None] = lambda what: None) -> SceneComparison:
    step("simulating")
    info = trajectory_info(path)
    kind = exp.attrs.get("roi", roi_kind)
    check_trimmed(info["attrs"], kind, str(path))
    z_range = file_z_range(path, info["n_sample"]) if kind == "paper" else None
    seq, roi = acquisition_like(exp, info["geometry"], z_range, roi=roi_kind, source=src)
    timings = {}
    t0 = time.perf_counter()
    sim = simulate_file(path, seq, case="both", roi=roi, weights=weights, snr=snr, rng=gen,
                        store_samples=info["n_sample"] >= 2, chunk_samples=chunk_samples,
                        progress=False)
    sim.attrs.update(like_attrs(None if src == "in memory" else src, roi))
    timings["simulate"] = time.perf_counter() - t0
    if decompose:
        step("averaging")
    t0 = time.perf_counter()
    # the direct average serves the decomposition (the scene's translational part) only
    dem = average_file(path, roi=roi, sequence=seq, spin_weights=weights,
                       chunk_samples=chunk_samples, progress=False) if decompose else None
    timings["average"] = time.perf_counter() - t0
    step("processing")
    t0 = time.perf_counter()
    scene_trans = translational_from_dem(dem) if decompose else None
    exp_trans = translational if translational is not None else scene_trans
    if decompose and scene_trans is not None:
        sim_prof = process(sim, translational=scene_trans, **options)
        exp_prof = process(exp, translational=exp_trans, **options)
    else:
        sim_prof = process(sim, **options)
        exp_prof = process(exp, **options)
    timings["process"] = time.perf_counter() - t0
    quantities = [q for q in QUANTITIES if q != "omega2"
                  or (decompose and scene_trans is not None)]
    ranked = [q for q in quantities if q != "omega2" or translational is not None]
    sc, res = scores(exp_prof, sim_prof, quantities, ranked=ranked)
    return SceneComparison(name=name, trajectory_file=str(path), rank=0,
                           total_chi2_dof=_total(sc), scores=sc, residuals=res,
                           simulation=sim_prof, experiment=exp_prof, dem=dem, timings_s=timings)
