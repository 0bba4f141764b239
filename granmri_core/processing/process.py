"""Processing a 1D-resolved PFG signal S(y, p) into profiles across the gap.

:func:`process` turns a :class:`~granmri_core.formats.hdf5.PFGSignal` into a
:class:`Profile`: mean velocity, velocity variance, the fit window and
uncertainties per voxel, optionally the rotational decomposition (SPEC
section 3). Every voxel is processed at once (vectorised), the automatic scan
over fit windows included.

Window rule (automatic): for nested windows |p| <= p_max on a grid of the
sampled |p| values, the variance V(p_max) is fitted in every window (all at
once); the chosen window is the widest of the unbroken run of windows, from the
smallest up, whose variance stays consistent with the variance of every smaller
window,

    |V(p_j) - V(p_i)| <= max(n_sigma sqrt(err(p_i)^2 - err(p_j)^2), rel_tol |V(p_i)|)

for all i < j (the plateau of the paper's Figs. 7 and 9; for nested fits the
variance of the difference is the difference of the variances). The default
n_sigma = 4 allows for the ~100 correlated comparisons: about 0.5 % of voxels
stop early on data the model fits exactly. A fixed ``p_max`` is used as given
and flagged ``beyond_plateau`` if it lies past the automatic choice. The rule
limits the bias of a wrong model (e.g. ``gaussian`` on rotating particles) to
about n_sigma errors of the windows before the drift; only the right model
(``rotation``) removes it.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .._blas import serial_blas
from .._validate import number
from ..errors import FileFormatError, InputError
from ..formats.hdf5 import PFGSignal, read_signal
from ..signal import fitting
from .cumulant_scan import AITKEN_MAX_RATIO, DEFAULT_POOL, scan_cumulants
from .decompose import (
    CROSS_TERM_REL_ERR,
    TranslationalProfile,
    interpolate_translational,
    linear_decomposition,
    read_translational_profile,
    rolling_cross_term,
)
from .prepare import fit_line, prepare_signal, unwrap_against_line, wrap
from .profile import FLAGS, OK, Profile, read_profile_csv
from .settings import ProcessSettings
from .windows import CHI2_PVALUE as _CHI2_PVALUE
from . import _memo
from .windows import fit_windows as _fit_windows
from .windows import misfit_pvalue as _misfit_pvalue
from .windows import scan_grid as _grid

#: Models :func:`process` accepts: the batch-fit models and the cumulant estimator.
MODELS = ("cumulant", *fitting.MODELS)

__all__ = ["FLAGS", "Profile", "process", "read_profile_csv"]  # Profile & co re-exported



# --------------------------------------------------------------------------- entry point
@serial_blas
def process(signal: PFGSignal | str | os.PathLike, p_max: float | None = None,
            model: str = "cumulant", radius: float | None = None, translational=None,
            fit_on: str = "real", noise_sigma=None, *, joint: bool | None = None,
            amplitude: str = "free", n_sigma: float = 4.0, rel_tol: float = 0.01,
            min_points: int = 5, max_windows: int = 16, min_snr: float = 3.0,
            s0_points: int = 6, model_tol: float = 1e-3,
            n_sigma_cumulant: float = 3.0, homogeneous_translation: bool = False,
            ensemble_errors: bool = True, truncation_pool: int = DEFAULT_POOL) -> Profile:
    """Velocity, variance, fit window, errors (and rotation) per voxel of a PFG signal.

    Parameters
    ----------
    signal : PFGSignal or path
        S(y, p), shape (n_voxel, n_p); p in any order, duplicates allowed.
    p_max : float, optional
        Fixed fit window |p| <= p_max, s/m; default: automatic (module notes).
    model : {"gaussian", "parabola", "rotation", "cumulant"}
        Attenuation model: exp(-p^2 V/2) (Eq. 6), 1 - p^2 V/2 (Eq. 7/13),
        exp(-p^2 <u^2>/2) Rot(p; R, <omega^2>) with the exact isotropic Rot, or the cumulant
        estimator (:mod:`~granmri_core.processing.cumulant_scan`): the second cumulant k2 of
        the spin velocities with k4 as a nuisance where the data need it, the window and order
        chosen per voxel with the truncation error in the uncertainty, the excess kurtosis,
        and the velocity as the first cumulant.
    radius : float, optional
        Particle radius R, m; default the file's ``particle_radius_m``. Needed by
        ``rotation`` and by a decomposition.
    translational : TranslationalProfile, PFGSignal or path, optional
        Independent translational variance (CSV, e.g. from ``granmri average``) or
        translational signal (HDF5; S_total / S_trans = Rot is fitted) for the
        rotational decomposition. Positions are interpolated (CSV) or must match (signal).
    fit_on : {"real", "magnitude"}
        Fit the phase-corrected real part (no Rician noise bias) or |S| (the paper).
    noise_sigma : float or ndarray (n_voxel,), optional
        Noise per real/imaginary component of one scan, signal units; default the
        file's recorded ``noise_sigma`` attribute, else estimated from the Hermitian
        symmetry of the +p/-p pairs (:func:`~granmri_core.processing.prepare.pair_noise`),
        else from the imaginary part after phase correction.
    joint : bool, optional
        ``rotation`` only: fit <u^2> and <omega^2> together from this signal (the
        p^4 signature). Default: joint unless a translational input is given or
        the file's ``case`` is ``"rotation"`` (then <u^2> = 0).
    amplitude : {"free", "fixed"}
        Fit the amplitude of S/S0 (default; noise in S0 then does not enter the
        variance) or fix it to 1 - only for an exact S0 (the file's ``s0`` of a
        noise-free simulation): the noise of a measured S0 is then not propagated.
    n_sigma, rel_tol : float
        Window rule thresholds (module notes).
    min_points : int
        Points in the smallest window of the scan.
    max_windows : int
        Windows in the scan (evenly thinned from the sampled |p| levels).
    min_snr : float
        Points below this many noise standard deviations are left out of the
        phase line; a voxel whose S0 is below it is flagged ``low_snr``.
    s0_points : int
        Lowest-|p| points of the S0 estimate when p = 0 was not sampled.
    model_tol : float
        Misfits below this fraction of S0 are not flagged (noise-free data); for the cumulant
        model, shifts below this fraction of k2 pass the truncation test.
    n_sigma_cumulant : float
        Truncation-test threshold of the cumulant model, in standard errors of the shift.
    truncation_pool : int
        Cumulant model: the truncation error of a voxel's k2 is the larger of the mean
        next-order shift over the voxels within this many positions of it (heterogeneity of
        agitation varies smoothly across a gap, the noise of one voxel's shift does not) and
        its own shift beyond 2 of its standard errors. 0: every voxel's own full shift (more
        conservative, ~20-40 % larger errors on Gaussian data).
    ensemble_errors : bool
        If the signal carries per-sample signals (``PFGSignal.samples``, written by
        ``granmri simulate``), add the jackknife over samples to the errors of velocity,
        variance, kurtosis and <omega^2>: the fluctuation of a finite DEM ensemble, which a
        noise-free simulated signal's fit error does not contain.
    homogeneous_translation : bool
        Joint fit only: state that the translational velocities in each voxel are one
        homogeneous Gaussian ensemble (true of idealised scenes, not of sheared beds). Only
        then can the p^4 term separate <u^2> from <omega^2>; without it every joint voxel is
        flagged ``unseparated`` (values kept, never ``ok``).

    Returns
    -------
    Profile

    Raises
    ------
    InputError
        Bad arguments, files or inconsistent translational input.

    Notes
    -----
    Velocity: Eq. 19 point-wise, and the weighted slope of the unwrapped phase
    (the paper's Fig. 10c). Variance: fit of the chosen model; Eq. 14 converts
    rotation to an apparent variance (2/5) R^2 <omega^2>. Errors come from the
    fit covariance with the noise estimate, scaled by sqrt(chi^2/dof) only
    where the chi-square test fails (flagged).
    """
    sig = signal if isinstance(signal, PFGSignal) else read_signal(signal)
    if not isinstance(ensemble_errors, (bool, np.bool_)):
        raise InputError("ensemble_errors", ensemble_errors, "True or False")
    if ensemble_errors and sig.samples is not None and sig.samples.shape[0] >= 2:
        kwargs = dict(p_max=p_max, model=model, radius=radius, translational=translational,
                      fit_on=fit_on, noise_sigma=noise_sigma, joint=joint, amplitude=amplitude,
                      n_sigma=n_sigma, rel_tol=rel_tol, min_points=min_points,
                      max_windows=max_windows, min_snr=min_snr, s0_points=s0_points,
                      model_tol=model_tol, n_sigma_cumulant=n_sigma_cumulant,
                      homogeneous_translation=homogeneous_translation,
                      truncation_pool=truncation_pool)
        return _with_ensemble_errors(sig, kwargs)
    cfg = ProcessSettings.checked(
        MODELS, model=model, p_max=p_max, fit_on=fit_on, amplitude=amplitude, n_sigma=n_sigma,
        rel_tol=rel_tol, min_points=min_points, max_windows=max_windows, min_snr=min_snr,
        model_tol=model_tol, n_sigma_cumulant=n_sigma_cumulant,
        truncation_pool=truncation_pool,
        homogeneous_translation=bool(homogeneous_translation)
        if isinstance(homogeneous_translation, np.bool_) else homogeneous_translation)
    s0_points = number("s0_points", s0_points, integer=True, minimum=2,
                       expected="an integer >= 2")
    trans = _resolve_translational(translational)
    radius, radius_source = _resolve_radius(sig, radius, model == "rotation" or trans is not None)
    v_mode = _translation_mode(model, joint, trans, sig)
    cfg = dataclasses.replace(cfg, radius=radius, v_mode=v_mode)

    # Diverging fits and near-total attenuation overflow to inf/NaN on purpose: such voxels
    # are flagged (fit_failed, low_snr, ...), so numpy's warnings would only be noise.
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        noise, recorded = _noise_of(sig, _check_noise(noise_sigma, sig.n_voxel))
        prep = prepare_signal(sig.p, sig.signal, s0=sig.s0, noise_sigma=noise,
                              min_snr=min_snr, s0_points=s0_points)
        if recorded:
            prep.noise_method = ("recorded in the file (attrs noise_sigma: the noise the "
                                 "simulation or acquisition added)")
        cfg = dataclasses.replace(cfg, noise_dof=None if noise is not None else prep.noise_dof)
        settings = _settings(sig, cfg, prep, radius_source, trans)
        settings["_position"] = sig.position

        tin = _translational_input(sig, trans, _source_of(translational), cfg, min_snr,
                                   s0_points)
        res = _analyse(prep, cfg, prior=(tin.variance, tin.err) if v_mode == "prior" else None)
        # the model-free second cumulant of the same signal: the check of the Rot shape (only
        # its k2 is used, so a fixed window needs no scan beyond it)
        if v_mode == "zero":
            tin = dataclasses.replace(tin, kappa=_analyse_cumulant(
                prep, dataclasses.replace(cfg, model="cumulant", v_mode="free"),
                beyond_fixed=False))
        if v_mode == "prior":
            tin = dataclasses.replace(
                tin, kappa=_analyse_cumulant(prep, dataclasses.replace(
                    cfg, model="cumulant", v_mode="free"), beyond_fixed=False),
                dwdu=_omega_sensitivity(cfg, res, tin.variance))
        flags = res.flags
        s0 = prep.s0.copy()
        if prep.s0_method.startswith("parabola"):
            # no p = 0 sample and no file s0: the fitted model extrapolates S0 best
            a = res.amplitude
            good = np.isfinite(a) & (a > 0)
            s0 = np.where(good, s0 * a, s0)
            res.normalised = res.normalised / np.where(good, a, 1.0)[:, None]
            res.amplitude = np.where(good, 1.0, a)
            settings["s0_method"] += ("; then multiplied by the fitted amplitude (the model's "
                                      "extrapolation to p = 0)")
        extra = _decompose(cfg, prep, res, tin, flags, settings)
        settings.pop("_position")
    return Profile(
        position=sig.position.copy(), velocity=res.velocity, velocity_err=res.velocity_err,
        variance=res.variance, variance_err=res.variance_err, p_max=res.p_max,
        n_points=res.n_points, flag=_join_flags(flags), s0=s0,
        noise_sigma=prep.sigma, phase_offset=res.phase_offset, amplitude=res.amplitude,
        chi2_red=res.chi2_red, p=prep.p, signal_normalised=res.normalised,
        phase_unwrapped=res.phase_unwrapped, velocity_pointwise=res.velocity_pointwise,
        scan_p_max=res.grid, scan_variance=res.scan_variance,
        scan_variance_err=res.scan_variance_err, settings=settings,
        **_cumulant_fields(res), **extra)


def _cumulant_fields(res) -> dict:
    if res.kurtosis is None:
        return {}
    return {key: getattr(res, key) for key in ("kurtosis", "kurtosis_err", "cumulant_order",
                                               "variance_truncation_err",
                                               "velocity_cubic_shift")}


# --------------------------------------------------------------------------- ensemble
#: Fields whose jackknife error is added, as (value, error) attribute names.
_JACKKNIFE_FIELDS = (("velocity", "velocity_err"), ("variance", "variance_err"),
                     ("kurtosis", "kurtosis_err"), ("omega_variance", "omega_variance_err"),
                     ("rotational_variance", "rotational_variance_err"))


def _with_ensemble_errors(sig: PFGSignal, kwargs: dict) -> Profile:
    """The profile of the whole signal, its errors widened by a jackknife over samples.

    Leave-one-sample-out replicates (signal - samples[k], s0 - s0_samples[k]) are processed
    with the same settings; var_jack = (n - 1)/n sum_k (theta_k - mean)^2. The fit error
    (noise) and the jackknife (noise and ensemble) overlap, so the statistical part becomes
    max(fit, jackknife); a truncation part stays on top of it.
    """
    samples, s0s = sig.samples, sig.s0_samples
    n = samples.shape[0]
    base = dataclasses.replace(sig, samples=None, s0_samples=None)
    full = process(base, ensemble_errors=False, **kwargs)
    reps = []
    for k in range(n):
        loo = dataclasses.replace(base, signal=sig.signal - samples[k], s0=sig.s0 - s0s[k])
        reps.append(process(loo, ensemble_errors=False, **kwargs))
    trunc = full.variance_truncation_err
    for value, error in _JACKKNIFE_FIELDS:
        v = getattr(full, value)
        if v is None:
            continue
        stack = np.stack([getattr(r, value) for r in reps])
        with np.errstate(invalid="ignore"):
            jack = _jackknife_sd(stack)
            err = getattr(full, error)
            if value == "variance" and trunc is not None:
                stat = np.sqrt(np.maximum(err**2 - trunc**2, 0.0))
                new = np.sqrt(np.fmax(stat, jack) ** 2 + trunc**2)
            else:
                new = np.fmax(err, jack)
        setattr(full, error, np.where(np.isfinite(v), new, err))
    full.settings["ensemble_errors"] = (f"jackknife over the file's {n} samples (leave one out, "
                                        "same settings): statistical error = max(fit, "
                                        "jackknife), truncation part added")
    shift = full.velocity_cubic_shift
    if shift is not None:
        # the cubic phase term is tested against the ensemble's fluctuation of its own shift:
        # a noise-free simulation resolves any cubic term, which a finite ensemble need not
        # support (the velocity stays the cubic fit's, an unbiased value either way)
        stack = np.stack([r.velocity_cubic_shift for r in reps])
        with np.errstate(invalid="ignore"):
            jack = _jackknife_sd(stack)
            within = np.isfinite(shift) & np.isfinite(jack) & (
                np.abs(shift) <= _n_sigma_cumulant(kwargs) * jack)
        drop = full.flagged("nonlinear_phase") & within
        if drop.any():
            full.flag = np.array([_without_flag(f, "nonlinear_phase") if d else f
                                  for f, d in zip(full.flag, drop, strict=True)], dtype=object)
        full.settings["ensemble_errors"] += (
            "; nonlinear_phase kept only where the cubic term's shift of the velocity exceeds "
            f"{_n_sigma_cumulant(kwargs):g} jackknife standard errors ({int(drop.sum())} "
            "voxel(s) cleared)")
    return full


def _jackknife_sd(stack: np.ndarray) -> np.ndarray:
    """Leave-one-out jackknife standard error over axis 0 (n replicates)."""
    n = stack.shape[0]
    return np.sqrt((n - 1) / n * np.sum((stack - stack.mean(axis=0)) ** 2, axis=0))


def _n_sigma_cumulant(kwargs) -> float:
    value = kwargs.get("n_sigma_cumulant")
    return float(ProcessSettings.n_sigma_cumulant if value is None else value)


def _without_flag(flag: str, name: str) -> str:
    rest = [f for f in flag.split(";") if f != name]
    return ";".join(rest) if rest else OK


# --------------------------------------------------------------------------- validation
def _check_noise(noise_sigma, n_voxel):
    if noise_sigma is None:
        return None
    arr = np.asarray(noise_sigma, dtype=np.float64)
    if arr.shape not in ((), (n_voxel,)) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise InputError("noise_sigma", noise_sigma,
                         f"a finite non-negative number or {n_voxel} of them (signal units)")
    return arr


def _noise_of(sig, noise_sigma):
    """The noise to use: given, else recorded in the file's attrs, else None (estimate).

    A simulated (or synthetic) signal records the noise it was given; its noise-free
    mixture voxels have a real non-linear phase that an estimate from the data would count
    as noise (issue: 0.2-11 % of S0 on the bundled noise-free files).
    """
    if noise_sigma is not None:
        return noise_sigma, False
    rec = sig.attrs.get("noise_sigma")
    if isinstance(rec, (int, float, np.floating, np.integer)) and not isinstance(rec, bool) \
            and np.isfinite(rec) and rec >= 0:
        return np.float64(rec), True
    return None, False


def _resolve_translational(translational):
    if translational is None or isinstance(translational, (TranslationalProfile, PFGSignal)):
        return translational
    if isinstance(translational, (str, os.PathLike)):
        path = Path(translational)
        if path.suffix.lower() in (".h5", ".hdf5", ".hdf"):
            return read_signal(path)
        return read_translational_profile(path)
    raise InputError("translational", type(translational).__name__,
                     "a TranslationalProfile, a PFGSignal or a CSV/HDF5 path")


def _resolve_radius(sig, radius, needed):
    if radius is None and "particle_radius_m" in sig.attrs:
        radius, source = float(sig.attrs["particle_radius_m"]), "file attrs particle_radius_m"
    else:
        source = "argument"
    if radius is None:
        if needed:
            raise InputError("radius", None, "a particle radius in m (argument, --radius-mm, "
                             "or the file's particle_radius_m) for the rotation model or a "
                             "decomposition")
        return None, "none"
    if not isinstance(radius, (int, float, np.floating, np.integer)) or not np.isfinite(radius) \
            or radius <= 0:
        raise InputError("radius", radius, "a finite positive particle radius (m)")
    return float(radius), source


def _translation_mode(model, joint, trans, sig):
    if joint and model != "rotation":
        raise InputError("joint", joint, "model='rotation' (the joint fit needs the exact model)")
    if joint and trans is not None:
        raise InputError("joint", joint, "no translational input (joint fits <u^2> itself)")
    if model != "rotation":
        return "free"
    if trans is not None:
        return "prior"
    if joint is None:
        return "zero" if sig.attrs.get("case") == "rotation" else "joint"
    return "joint" if joint else "zero"


def _source_of(translational) -> str | None:
    """The file a translational input came from (for error messages), if it was a path."""
    return str(translational) if isinstance(translational, (str, os.PathLike)) else None


def _check_same_grid(sig, trans, source=None):
    if trans.n_voxel != sig.n_voxel or not np.allclose(trans.position, sig.position,
                                                        rtol=0, atol=1e-9):
        raise FileFormatError("translational positions", f"{trans.n_voxel} voxels",
                              f"the signal's {sig.n_voxel} voxel positions", source)
    if trans.n_p != sig.n_p or not np.allclose(np.sort(trans.p), np.sort(sig.p),
                                               rtol=1e-9, atol=0):
        raise FileFormatError("translational p", f"{trans.n_p} values",
                              "the signal's p values", source)


def _settings(sig, cfg, prep, radius_source, trans) -> dict:
    rule = ("fixed p_max" if cfg.p_max is not None else
            "auto: widest window j of the run from the smallest in which |V_j - V_i| <= "
            "max(n_sigma sqrt(err_i^2 - err_j^2), rel_tol |V_i|) for every smaller window i")
    if cfg.model == "cumulant":
        rule = ("cumulant: per voxel the (order, window) of smallest total error among those "
                "where the next order moves k2 by <= n_sigma_cumulant sd + model_tol |k2| and "
                "k2 agrees with every smaller window; truncation part in the error: the larger of "
                f"the mean next-order shift over +-{cfg.truncation_pool} neighbouring voxels and "
                "the voxel's own shift beyond 2 sd (0 neighbours: its own full shift); order 2 "
                "with a converging geometric tail of the shifts over orders 1-3 (ratio < "
                f"{AITKEN_MAX_RATIO}): k2 of order 3 plus the tail (Aitken), order 3 reported"
                + ("; window fixed" if cfg.p_max is not None else ""))
    trans_src = None
    if isinstance(trans, TranslationalProfile):
        trans_src = trans.source
    elif isinstance(trans, PFGSignal):
        trans_src = trans.attrs.get("description", "translational signal")
    return {
        "kind": "granmri_profile", "model": cfg.model, "fit_on": cfg.fit_on,
        "amplitude": cfg.amplitude, "window_rule": rule, "p_max_fixed": cfg.p_max,
        "n_sigma": cfg.n_sigma, "rel_tol": cfg.rel_tol, "min_points": cfg.min_points,
        "max_windows": cfg.max_windows, "min_snr": cfg.min_snr,
        "model_tol": cfg.model_tol, "chi2_pvalue": _CHI2_PVALUE,
        "n_sigma_cumulant": cfg.n_sigma_cumulant, "truncation_pool": cfg.truncation_pool,
        "s0_method": prep.s0_method, "noise_method": prep.noise_method,
        "phase": "line phi0 + v p, unwrapped outward from p = 0 then against the line, "
                 "weights |S|^2/sigma^2, points above min_snr in the fit window",
        "radius_m": cfg.radius, "radius_source": radius_source,
        "translation_term": {"free": "apparent total variance", "zero": "none (<u^2> = 0)",
                             "joint": "joint fit of <u^2> and <omega^2>",
                             "prior": "independent translational input"}[cfg.v_mode],
        "translational_source": trans_src, "n_p_input": int(sig.n_p),
        "homogeneous_translation": cfg.homogeneous_translation,
        "n_p_merged": int(len(prep.p)), "flags": FLAGS, "signal_attrs": dict(sig.attrs),
    }


# --------------------------------------------------------------------------- analysis
def _free_params(cfg, v_mode):
    return (cfg.amplitude == "free", v_mode in ("free", "joint", "prior"),
            cfg.model == "rotation")


def _analyse(prep, cfg, prior=None) -> VoxelFit:
    """Fit one prepared signal: normalise, scan windows, velocity, flags."""
    if cfg.model == "cumulant":
        return _analyse_cumulant(prep, cfg)
    n_vox, n_u = prep.data.shape
    p, mult = prep.p, prep.mult
    model, v_mode = cfg.model, cfg.v_mode
    min_snr = cfg.min_snr
    flags = {name: np.zeros(n_vox, dtype=bool) for name in FLAGS}
    s0, sigma = prep.s0, prep.sigma
    with np.errstate(invalid="ignore"):
        s0_ok = np.isfinite(s0) & (s0 > 0)
        valid = ~prep.empty & np.isfinite(prep.velocity) & s0_ok
        flags["empty"] = prep.empty.copy()
        flags["low_snr"] = ~prep.empty & (~valid | (s0 < min_snr * sigma))
    free = _free_params(cfg, v_mode)
    k = sum(free)
    grid, fixed_index = _grid(p, cfg, k)
    radius = np.full(n_vox, cfg.radius if cfg.radius is not None else 0.0)
    fixed = np.zeros((n_vox, 3))
    fixed[:, 0] = 1.0
    prior_mean = prior_sd = None
    if prior is not None:
        tv, te = prior
        known = np.isfinite(tv)
        prior_mean = np.zeros((n_vox, 3))
        prior_sd = np.full((n_vox, 3), np.inf)
        prior_mean[:, 1] = np.where(known, tv, 0.0)
        # the translational value is data with its own error, not a prior the p^4 structure of
        # this signal may override (audit: posterior 3.96 against DEM 4.99 +- 0.14): <u^2> is
        # held at it, and its error is propagated into <omega^2> by the decomposition
        prior_sd[:, 1] = np.where(known, _held_sd(tv), np.inf)

    out = VoxelFit.empty(n_vox, n_u, grid, flags, k)
    idx = np.flatnonzero(valid)
    if len(grid) == 0:
        flags["too_few_points"] |= ~prep.empty
        return out
    if len(idx) == 0:
        return out
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = prep.corrected()[idx] / s0[idx, None]
        y = corr.real if cfg.fit_on == "real" else np.abs(prep.data[idx]) / s0[idx, None]
        sig_n = sigma[idx] / s0[idx]
    w = mult[None, :] / sig_n[:, None] ** 2

    def sub(a):
        return None if a is None else a[idx]

    fw = _fit_windows(cfg, p, y, w, grid, fixed_index, radius[idx], free, fixed[idx],
                      sub(prior_mean), sub(prior_sd))
    par, ok = fw.params, fw.ok
    pm = grid[fw.index] if fixed_index is None else np.full(len(idx), cfg.p_max)
    inwin = np.abs(p)[None, :] <= grid[fw.index][:, None] * (1 + 1e-12)
    with np.errstate(invalid="ignore", over="ignore"):
        mag = np.abs(fitting.model_curve(model, p, par[:, 0], par[:, 1], par[:, 2], radius[idx]))
    snr = mag * np.sqrt(mult)[None, :] / sig_n[:, None]
    vel = _velocity(prep, idx, inwin & (snr >= min_snr), mult * (mag / sig_n[:, None]) ** 2, cfg)

    fail = ~ok | ~np.isfinite(fw.total)
    flags["fit_failed"][idx] = fail
    flags["too_few_points"][idx] = np.count_nonzero(inwin & (snr >= 1.0), axis=1) < k + 2
    flags["no_plateau"][idx] = fw.no_plateau & (fixed_index is None) & ~fail
    flags["beyond_plateau"][idx] = (fixed_index is not None) & (fw.index > fw.plateau) & ~fail
    with np.errstate(invalid="ignore"):
        dof = np.maximum(fw.dof, 1)
        excess = np.sqrt(np.maximum(fw.chi2 / dof - 1.0, 0.0)) * sig_n
        flags["non_parabolic"][idx] = (fw.pval < _CHI2_PVALUE) & (excess > cfg.model_tol) \
            & ~fail
        variance = np.where(fail, np.nan, fw.total)
        err = np.where(fail, np.nan, fw.err)
        flags["zero_variance"][idx] = ~fail & (variance <= np.maximum(2 * err, fw.abs_tol))
    flags["nonlinear_phase"][idx] = vel["nonlinear"]
    scan = fw.scan_total
    out.p_max = _put(out.p_max, idx, pm)
    out.n_points = _put(out.n_points, idx, np.count_nonzero(inwin, axis=1))
    for key, value in (("variance", variance), ("variance_err", err),
                       ("amplitude", np.where(fail, np.nan, par[:, 0])),
                       ("chi2_red", fw.chi2 / dof), ("velocity", vel["v"]),
                       ("velocity_err", vel["err"]), ("phase_offset", vel["phi0"])):
        getattr(out, key)[idx] = value
    out.scan_variance[idx] = scan
    out.scan_variance_err[idx] = fw.scan_err
    out.separated[idx] = fw.separated & ~fail
    out.params[idx] = np.where(fail[:, None], np.nan, par)
    out.cov[idx] = np.where(fail[:, None, None], np.nan, fw.cov)
    return _with_display_arrays(out, prep)


def _with_display_arrays(out: VoxelFit, prep) -> VoxelFit:
    """Unwrapped phase, Eq. 19 point-wise velocity and S e^{-i phi0} / S0 of a result."""
    p, s0 = prep.p, prep.s0
    with np.errstate(invalid="ignore", divide="ignore"):
        phi0 = out.phase_offset
        unw = unwrap_against_line(p, np.angle(prep.data), phi0, out.velocity) - phi0[:, None]
        out.phase_unwrapped = unw
        out.velocity_pointwise = np.where(p != 0, unw / np.where(p != 0, p, 1.0), np.nan)
        out.normalised = prep.data * np.exp(-1j * phi0)[:, None] / s0[:, None]
    return out


def _analyse_cumulant(prep, cfg, beyond_fixed: bool = True) -> VoxelFit:
    """The cumulant estimator: k1 and k2 (+k4) per voxel, window and order by the rule.

    ``beyond_fixed=False``: with a fixed window, the windows beyond it are not fitted. Its k2
    (window, order and truncation error) is the same, since the rule looks at the smaller
    windows only; the kurtosis window, which may lie beyond, is then at most the fixed one.
    """
    n_vox, n_u = prep.data.shape
    p, mult = prep.p, prep.mult
    flags = {name: np.zeros(n_vox, dtype=bool) for name in FLAGS}
    s0, sigma = prep.s0, prep.sigma
    with np.errstate(invalid="ignore"):
        s0_ok = np.isfinite(s0) & (s0 > 0)
        valid = ~prep.empty & np.isfinite(prep.velocity) & s0_ok
        flags["empty"] = prep.empty.copy()
        flags["low_snr"] = ~prep.empty & (~valid | (s0 < cfg.min_snr * sigma))
    # the smallest window holds >= 8 points: the order-3 check (4 parameters) keeps 4 spare
    grid, fixed_index = _grid(p, cfg, 6)
    if fixed_index is not None and not beyond_fixed:
        grid = grid[:fixed_index + 1]
    out = VoxelFit.empty(n_vox, n_u, grid, flags, 3, cumulant=True)
    idx = np.flatnonzero(valid)
    if len(grid) == 0:
        flags["too_few_points"] |= ~prep.empty
        return out
    if len(idx) == 0:
        return out
    data = prep.data[idx]
    with np.errstate(invalid="ignore", divide="ignore"):
        unw = unwrap_against_line(p, np.angle(data), prep.phase_offset[idx], prep.velocity[idx])
        sig = sigma[idx, None]
        mag = np.abs(data)
        weight = mult[None, :] * (s0[idx, None] / sig) ** 2
        phase_w = np.where(mag * np.sqrt(mult) >= cfg.min_snr * sig,
                           mult * (mag / sig) ** 2, 0.0)
    scan_kw = dict(n_sigma=cfg.n_sigma_cumulant, rel_tol=cfg.model_tol,
                   fixed_index=fixed_index, magnitude=cfg.fit_on == "magnitude",
                   pool=cfg.truncation_pool)
    # kept between calls when reuse_fits() is on: the model-free check of an exact-Rot fit
    # is the same scan whatever the radius or the translational reference (nothing below
    # modifies ``cs``: its values are copied into ``out``)
    key = _memo.digest("scan_cumulants", p, data, s0[idx], weight, unw, phase_w, grid,
                       sorted(scan_kw.items())) if _memo.enabled() else None
    cs = None if key is None else _memo.lookup(key)
    if cs is None:
        cs = scan_cumulants(p, data, s0[idx], weight, unw, phase_w, grid, **scan_kw)
        if key is not None:
            _memo.store(key, cs)
    fail = ~cs.ok
    flags["fit_failed"][idx] = fail
    flags["truncation"][idx] = ~cs.admissible & ~fail
    flags["nonlinear_phase"][idx] = cs.k1_nonlinear
    pm = grid[cs.index]
    inwin = np.abs(p)[None, :] <= pm[:, None] * (1 + 1e-12)
    with np.errstate(invalid="ignore"):
        dof = np.maximum(cs.dof, 1)
        flags["zero_variance"][idx] = ~fail & (cs.k2 <= 2 * cs.k2_err)
        phi0 = wrap(cs.offset)
    out.p_max = _put(out.p_max, idx, np.where(fail, np.nan, pm))
    out.n_points = _put(out.n_points, idx, np.count_nonzero(inwin, axis=1))
    for key, value in (("variance", cs.k2), ("variance_err", cs.k2_err),
                       ("amplitude", cs.amplitude), ("chi2_red", cs.chi2 / dof),
                       ("velocity", cs.k1), ("velocity_err", cs.k1_err), ("phase_offset", phi0),
                       ("kurtosis", cs.kurtosis), ("kurtosis_err", cs.kurtosis_err),
                       ("variance_truncation_err", cs.k2_trunc_err),
                       ("cumulant_order", cs.order), ("velocity_cubic_shift", cs.k1_shift)):
        getattr(out, key)[idx] = value
    out.scan_variance[idx] = cs.scan_k2
    out.scan_variance_err[idx] = cs.scan_err
    out.params[idx, 0] = cs.amplitude
    out.params[idx, 1] = cs.k2
    out.params[idx, 2] = 0.0
    return _with_display_arrays(out, prep)


def _velocity(prep, idx, use, weight, cfg) -> dict:
    """Final phase line over the fit window; falls back to the preparation's points."""
    p, mult = prep.p, prep.mult
    data = prep.data[idx]
    phase = np.angle(data)
    unw = unwrap_against_line(p, phase, prep.phase_offset[idx], prep.velocity[idx])
    wt = np.where(use, weight, 0.0)
    b0, b1, _, vb1, _, chi2, n = fit_line(p, unw, wt)
    lacking = n < 2
    if np.any(lacking):   # window too attenuated: measured |S| above min_snr anywhere
        mag = np.abs(data)
        sig = prep.sigma[idx, None]
        alt = np.where(mag * np.sqrt(mult) >= cfg.min_snr * sig, mult * (mag / sig) ** 2, 0.0)
        wt = np.where(lacking[:, None], alt, wt)
        b0, b1, _, vb1, _, chi2, n = fit_line(p, unw, wt)
    with np.errstate(invalid="ignore", divide="ignore"):
        dof = np.maximum(n - 2, 1)
        pval = np.where(n > 2, _misfit_pvalue(chi2, dof, cfg.noise_dof), 1.0)
        signif = pval < _CHI2_PVALUE
        infl = np.where(signif, np.maximum(np.sqrt(chi2 / dof), 1.0), 1.0)
        typical = np.sqrt(n / np.sum(wt, axis=1))      # rad, a typical point's phase noise
        excess = np.sqrt(np.maximum(chi2 / dof - 1.0, 0.0)) * typical
        good = n >= 2
    return {"v": np.where(good, b1, np.nan), "err": np.where(good, np.sqrt(vb1) * infl, np.nan),
            "phi0": np.where(good, wrap(b0), np.nan),
            "nonlinear": good & signif & (excess > cfg.model_tol)}


def _put(arr, idx, values):
    arr = arr.copy()
    arr[idx] = values
    return arr


@dataclass
class VoxelFit:
    """Per-voxel results of one analysed signal, filled in by :func:`_analyse`.

    Arrays are over the signal's n_voxel voxels (SI units); ``scan_*`` (n_voxel, n_window),
    ``params``/``cov`` (n_voxel, 3) / (n_voxel, 3, 3) of (a, V, W), display arrays
    (n_voxel, n_u). The cumulant fields are None for the other models.
    """

    grid: np.ndarray
    flags: dict
    n_params: int
    separated: np.ndarray
    variance: np.ndarray
    variance_err: np.ndarray
    velocity: np.ndarray
    velocity_err: np.ndarray
    phase_offset: np.ndarray
    amplitude: np.ndarray
    chi2_red: np.ndarray
    p_max: np.ndarray
    n_points: np.ndarray
    scan_variance: np.ndarray
    scan_variance_err: np.ndarray
    params: np.ndarray
    cov: np.ndarray
    phase_unwrapped: np.ndarray
    velocity_pointwise: np.ndarray
    normalised: np.ndarray
    kurtosis: np.ndarray | None = None
    kurtosis_err: np.ndarray | None = None
    variance_truncation_err: np.ndarray | None = None
    cumulant_order: np.ndarray | None = None
    velocity_cubic_shift: np.ndarray | None = None

    @classmethod
    def empty(cls, n_vox, n_u, grid, flags, n_params, *, cumulant=False) -> VoxelFit:
        """All-NaN results (nothing fitted yet)."""
        n_w = len(grid)

        def nan(*shape):
            return np.full((n_vox, *shape), np.nan)

        extra = {}
        if cumulant:
            extra = dict(kurtosis=nan(), kurtosis_err=nan(), variance_truncation_err=nan(),
                         cumulant_order=np.zeros(n_vox, dtype=int), velocity_cubic_shift=nan())
        return cls(grid=grid, flags=flags, n_params=n_params,
                   separated=np.zeros(n_vox, dtype=bool), variance=nan(), variance_err=nan(),
                   velocity=nan(), velocity_err=nan(), phase_offset=nan(), amplitude=nan(),
                   chi2_red=nan(), p_max=nan(), n_points=np.zeros(n_vox, dtype=int),
                   scan_variance=nan(n_w), scan_variance_err=nan(n_w), params=nan(3),
                   cov=nan(3, 3), phase_unwrapped=nan(n_u), velocity_pointwise=nan(n_u),
                   normalised=np.full((n_vox, n_u), np.nan + 0j), **extra)


def _join_flags(flags: dict) -> np.ndarray:
    n = len(next(iter(flags.values())))
    out = np.full(n, "", dtype=object)
    for name, mask in flags.items():
        out = np.where(mask, out + ";" + name, out)
    out = np.array([s[1:] if s else OK for s in out], dtype=object)
    return out.astype(str)


# --------------------------------------------------------------------------- decomposition
@dataclass(frozen=True)
class _Translational:
    """The translational input of a decomposition, as resolved by :func:`process`.

    ``source`` is the TranslationalProfile or translational PFGSignal (None: none given);
    ``variance``, ``err``, ``covered`` its values on the signal's voxels; ``prep``/``res``
    the analysed translational signal; ``kappa`` the cumulant analysis of the total signal
    and ``dwdu`` d<omega^2>/d<u^2> of the Rot fit (rotation model with a translational
    profile: the check of the Rot shape and the propagation of the profile's error).
    """

    source: object = None
    variance: np.ndarray | None = None
    err: np.ndarray | None = None
    covered: np.ndarray | None = None
    prep: object = None
    res: VoxelFit | None = None
    kappa: VoxelFit | None = None
    dwdu: np.ndarray | None = None


def _translational_input(sig, trans, source, cfg, min_snr, s0_points) -> _Translational:
    """The translational reference on the signal's voxels: analysed signal or interpolated CSV."""
    if isinstance(trans, PFGSignal):
        _check_same_grid(sig, trans, source)
        t_prep = prepare_signal(trans.p, trans.signal, s0=trans.s0, min_snr=min_snr,
                                s0_points=s0_points)
        t_cfg = dataclasses.replace(cfg, model="gaussian" if cfg.model == "rotation"
                                    else cfg.model, v_mode="free", noise_dof=t_prep.noise_dof)
        t_res = _analyse(t_prep, t_cfg)
        return _Translational(source=trans, variance=t_res.variance, err=t_res.variance_err,
                              covered=np.isfinite(t_res.variance), prep=t_prep, res=t_res)
    if isinstance(trans, TranslationalProfile):
        value, err, covered = interpolate_translational(trans, sig.position)
        return _Translational(source=trans, variance=value, err=err, covered=covered)
    return _Translational()


def _decompose(cfg, prep, res: VoxelFit, tin: _Translational, flags, settings) -> dict:
    """Rotational decomposition fields of the profile (empty dict if none asked for).

    Sets decomposition flags in ``flags`` and records the route in ``settings``.
    """
    trans, trans_v, trans_err, covered = tin.source, tin.variance, tin.err, tin.covered
    t_prep, t_res = tin.prep, tin.res
    model, v_mode, radius = cfg.model, cfg.v_mode, cfg.radius
    if model != "rotation" and trans is None:
        return {}
    n_vox = len(prep.s0)
    scale = 0.4 * radius**2
    out = {}
    par, cov = res.params, res.cov
    if model == "rotation":
        with np.errstate(invalid="ignore", divide="ignore"):
            out["translational_variance"] = par[:, 1].copy()
            out["translational_variance_err"] = np.sqrt(cov[:, 1, 1])
            out["omega_variance"] = par[:, 2].copy()
            out["omega_variance_err"] = np.sqrt(cov[:, 2, 2])
            if v_mode in ("joint", "prior"):
                out["u_omega_correlation"] = cov[:, 1, 2] / np.sqrt(cov[:, 1, 1] * cov[:, 2, 2])
            if v_mode == "joint":
                valid = np.isfinite(res.variance)
                sep = res.separated
                for key in out:
                    out[key] = np.where(sep, out[key], np.nan)
                weak = scale * out["omega_variance_err"] > np.abs(res.variance)
                # <u^2> and <omega^2> separate only through p^4, which heterogeneous agitation
                # moves too (SPEC section 8): the split is trusted only when the user states
                # that the translation is a homogeneous Gaussian ensemble, and never with an
                # impossible or unidentifiable pair
                with np.errstate(invalid="ignore"):
                    corr = np.abs(out.get("u_omega_correlation", np.zeros(n_vox)))
                    impossible = (out["translational_variance"] < 0) \
                        | (out["omega_variance"] < 0) | (corr > 0.99)
                flags["unseparated"] |= valid & (~sep | weak | impossible
                                                 | (not cfg.homogeneous_translation))
    if model == "cumulant" and trans is not None:
        # second cumulants subtract exactly; what is left is rotation plus the cross term
        cross, cross_err = rolling_cross_term(prep_position(settings), res.velocity, radius)
        cross_src = ("cross term from the measured shear rate, grains rolling at half the "
                     f"vorticity (-gamma_dot^2 R^2 / 5, +-{CROSS_TERM_REL_ERR:.0%} of it in the "
                     "error)")
        if isinstance(trans, TranslationalProfile) and trans.cross is not None:
            pos = prep_position(settings)
            ok = np.isfinite(trans.cross)
            if ok.any():
                dem_x = np.interp(pos, trans.position[ok], trans.cross[ok])
                ce = trans.cross_err if trans.cross_err is not None else np.zeros_like(trans.cross)
                dem_e = np.interp(pos, trans.position[ok], np.where(np.isfinite(ce), ce, 0.0)[ok])
                cross = np.where(covered, dem_x, np.nan)
                cross_err = np.where(covered, dem_e, np.nan)
                cross_src = "cross term from the DEM's own spin-resolved kappa2_cross (its error)"
        with np.errstate(invalid="ignore"):
            rot = res.variance - trans_v - cross
            rot_err = np.sqrt(res.variance_err**2 + trans_err**2 + cross_err**2)
        out["omega_variance"], out["omega_variance_err"] = rot / scale, rot_err / scale
        out["translational_variance"] = trans_v.copy()
        out["translational_variance_err"] = trans_err.copy()
        out["cross_term"] = cross
        flags["decomposition_failed"] |= np.isfinite(res.variance) & covered \
            & ~np.isfinite(out["omega_variance"])
        settings["decomposition"] = (
            "second cumulants: <omega^2> = (k2_total - k2_translational - cross) / (0.4 R^2); "
            + cross_src + "; "
            + ("translational k2 from the translational signal (same estimator)"
               if isinstance(trans, PFGSignal) else "translational input: " + trans.definition))
    elif isinstance(trans, PFGSignal):
        ratio = _ratio_fit(cfg, prep, res, t_prep, t_res)
        with np.errstate(invalid="ignore"):
            out["omega_variance"] = ratio["total"] / scale
            out["omega_variance_err"] = ratio["err"] / scale
        out["translational_variance"] = trans_v.copy()
        out["translational_variance_err"] = trans_err.copy()
        bad = np.isfinite(res.variance) & covered & ~np.isfinite(out["omega_variance"])
        flags["decomposition_failed"] |= bad
        settings["decomposition"] = (f"ratio S_total/S_trans fitted with the {cfg.model} "
                                     "model (rotation: exact Rot, <u^2> = 0)")
    elif isinstance(trans, TranslationalProfile):
        if model != "rotation":
            w, w_err, rot, rot_err = linear_decomposition(res.variance, res.variance_err,
                                                          trans_v, trans_err, radius)
            out["omega_variance"], out["omega_variance_err"] = w, w_err
            out["translational_variance"] = trans_v.copy()
            out["translational_variance_err"] = trans_err.copy()
            settings["decomposition"] = ("linear: <omega^2> = (V_total - <u^2>) / (0.4 R^2), "
                                         "errors added in quadrature")
        else:
            _prior_route(out, res, tin, flags, cfg, scale, settings)
    else:
        settings["decomposition"] = ("joint fit of <u^2> and <omega^2>" if v_mode == "joint"
                                     else "rotation-only signal (<u^2> = 0)")
        if v_mode == "zero":
            out["translational_variance"] = np.where(np.isfinite(par[:, 2]), 0.0, np.nan)
            out["translational_variance_err"] = out["translational_variance"].copy()
            if tin.kappa is not None:
                # the isotropic Rot against the model-free k2 / (0.4 R^2) of the same signal
                # (exact whatever the anisotropy; audit: isotropic Rot 2-5 % low on 200 / 1800)
                model_e2, mismatch = _rot_shape_check(
                    out["omega_variance"], out["omega_variance_err"],
                    tin.kappa.variance / scale, tin.kappa.variance_err / scale)
                out["omega_variance_err"] = np.sqrt(out["omega_variance_err"]**2 + model_e2)
                flags["shape_mismatch"] |= mismatch & np.isfinite(out["omega_variance"])
                settings["decomposition"] += (
                    "; isotropic exact Rot checked against the model-free kappa2 / (0.4 R^2) "
                    "of the same signal (exact for anisotropic or sliced grains): the squared "
                    "difference beyond its noise added to the error, beyond 3 sd flagged "
                    "shape_mismatch")
    if covered is not None:
        lost = ~covered & np.isfinite(res.variance)
        flags["no_translational"] |= lost
        for key in out:
            out[key] = np.where(covered, out[key], np.nan)
    with np.errstate(invalid="ignore"):
        out["rotational_variance"] = scale * out["omega_variance"]
        out["rotational_variance_err"] = scale * out["omega_variance_err"]
    out.pop("cross_term", None)
    for key in out:
        out[key] = np.asarray(out[key], dtype=np.float64).reshape(n_vox)
    return out


def _held_sd(value):
    """Prior sd that holds <u^2> at a translational value (data, not a soft prior)."""
    return 1e-9 * np.abs(value) + 1e-16


def _omega_sensitivity(cfg, res, trans_v) -> np.ndarray:
    """d<omega^2>/d<u^2> per voxel of the Rot fit with <u^2> held, from its covariance.

    The Rot shape's p^4 term makes it differ from the second-cumulant -1 / (0.4 R^2) (by
    ~20 % on homogeneous scenes). <u^2> is held by a prior of precision P at mu, so at the
    minimum d theta / d mu = H^-1 P e_u (implicit function theorem, H the Gauss-Newton
    Hessian with the prior, whose inverse is the fit's covariance): d<omega^2>/d<u^2> =
    cov[W, V] P, in the chosen window and at no extra cost. (It replaced a forward-difference
    refit, which it matches: median ratio 0.9990-1.0000, 5-95 % 0.99-1.02 on the bundled
    scenes, and which doubled the time of a reference change.) Where it is not finite or
    implausible (outside 0.2 ... 5 times the second-cumulant value) that value stands in.
    """
    scale = 0.4 * cfg.radius**2
    with np.errstate(invalid="ignore", divide="ignore"):
        d = res.cov[:, 2, 1] / _held_sd(trans_v) ** 2
        plausible = np.isfinite(d) & (-d * scale > 0.2) & (-d * scale < 5.0)
    return np.where(plausible, d, -1.0 / scale)


def _prior_route(out, res, tin, flags, cfg, scale, settings) -> None:
    """Rotation model with <u^2> held at a translational profile's value (issue: data, not prior).

    <omega^2> from the exact Rot shape with <u^2> fixed; the profile's error enters through
    d<omega^2>/d<u^2> of the fit (:func:`_omega_sensitivity`); the model-free
    second-cumulant decomposition of the same signal, (kappa2 - <u^2> - cross) / (0.4 R^2),
    checks the Rot shape: their squared difference beyond its noise is added as the model
    error, and a difference beyond 3 standard errors flags ``shape_mismatch``. The total
    variance's error in ``res`` gets the profile's error too.
    """
    kap = tin.kappa
    with np.errstate(invalid="ignore", divide="ignore"):
        w_fit = out["omega_variance"]
        e_fit = out["omega_variance_err"]
        e_prop = np.abs(tin.dwdu) * tin.err
        cross, cross_err = rolling_cross_term(prep_position(settings), kap.velocity, cfg.radius)
        w_k = (kap.variance - tin.variance - cross) / scale
        e_k = np.sqrt(kap.variance_err**2 + cross_err**2) / scale
        model_e2, mismatch = _rot_shape_check(w_fit, e_fit, w_k, e_k)
        out["omega_variance_err"] = np.sqrt(e_fit**2 + e_prop**2 + model_e2)
        # the total <u^2> + (2/5) R^2 <omega^2> moves by (1 + 0.4 R^2 dwdu) per unit <u^2>
        res.variance_err = np.sqrt(res.variance_err**2
                                   + ((1.0 + scale * tin.dwdu) * tin.err) ** 2)
        out["translational_variance"] = tin.variance.copy()
        out["translational_variance_err"] = tin.err.copy()
        out["u_omega_correlation"] = np.where(out["omega_variance_err"] > 0,
                                              -e_prop / out["omega_variance_err"], np.nan)
    flags["shape_mismatch"] |= mismatch & np.isfinite(w_fit)
    settings["decomposition"] = (
        "exact rotation model with <u^2> held at the translational profile's value (data, "
        "not a prior: its error propagated through d<omega^2>/d<u^2> of the fit); checked "
        "against the model-free decomposition (kappa2 - <u^2> - cross)/(0.4 R^2) of the same "
        "signal (cross term: measured shear rate, rolling at half the vorticity): the squared "
        "difference beyond its noise added to the error, beyond 3 sd flagged shape_mismatch")


def _rot_shape_check(w_fit, e_fit, w_k, e_k):
    """Model error of an exact-Rot <omega^2> against the model-free k2 value of the same signal.

    Returns the squared difference beyond its noise (e_fit^2 + e_k^2, conservative: the two are
    positively correlated), 0 where either is missing, and where the difference exceeds 3 of
    those standard errors (``shape_mismatch``).
    """
    with np.errstate(invalid="ignore"):
        d = w_fit - w_k
        var_d = e_k**2 + e_fit**2
        model_e2 = np.where(np.isfinite(d), np.maximum(d**2 - var_d, 0.0), 0.0)
        mismatch = np.isfinite(d) & (np.abs(d) > 3.0 * np.sqrt(var_d))
    return model_e2, mismatch


def prep_position(settings) -> np.ndarray:
    return settings["_position"]


def _ratio_fit(cfg, prep, res, t_prep, t_res) -> dict:
    """Fit S_total/S_trans (= Rot) with the chosen model; returns apparent variance + err."""
    n_vox = len(prep.s0)
    p, mult = prep.p, prep.mult
    out = {"total": np.full(n_vox, np.nan), "err": np.full(n_vox, np.nan)}
    both = np.isfinite(res.variance) & np.isfinite(t_res.variance)
    idx = np.flatnonzero(both)
    if len(idx) == 0:
        return out
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        c_tot = prep.corrected(res.phase_offset, res.velocity)[idx] / prep.s0[idx, None]
        c_tr = t_prep.corrected(t_res.phase_offset, t_res.velocity)[idx] \
            / t_prep.s0[idx, None]
        r = c_tot / c_tr
        y = r.real if cfg.fit_on == "real" else np.abs(r)
        sn_tot = (prep.sigma / prep.s0)[idx, None]
        sn_tr = (t_prep.sigma / t_prep.s0)[idx, None]
        var = (sn_tot**2 + np.abs(r) ** 2 * sn_tr**2) / (np.abs(c_tr) ** 2 * mult)
        use = np.abs(c_tr) * np.sqrt(mult) / sn_tr >= max(5.0, cfg.min_snr)
        w = np.where(use & np.isfinite(var) & (var > 0), 1.0 / np.where(var > 0, var, 1.0), 0.0)
    y = np.where(w > 0, y, 0.0)
    model = cfg.model
    free = (cfg.amplitude == "free", model != "rotation", model == "rotation")
    grid, fixed_index = _grid(p, cfg, sum(free))
    radius = np.full(len(idx), cfg.radius)
    fixed = np.zeros((len(idx), 3))
    fixed[:, 0] = 1.0
    fw = _fit_windows(cfg, p, y, w, grid, fixed_index, radius, free, fixed)
    good = fw.ok & np.isfinite(fw.total)
    out["total"][idx] = np.where(good, fw.total, np.nan)
    out["err"][idx] = np.where(good, fw.err, np.nan)
    return out
