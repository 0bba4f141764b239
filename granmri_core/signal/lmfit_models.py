"""lmfit ``Model`` wrappers of the PFG signal models, for fitting single curves.

For users who fit one voxel's curve interactively (and for the per-voxel
reference that checks the vectorised path of :mod:`granmri_core.signal.fitting`).
All models are built on :mod:`granmri_core.signal.models` and use SI units: p in s/m,
variances in m^2/s^2, <omega^2> in rad^2/s^2, radius in m.

Real models of the phase-corrected (or magnitude) normalised signal:

- :class:`GaussianModel`   a exp(-p^2 V / 2)                       (Eq. 6/7)
- :class:`ParabolaModel`   a (1 - p^2 V / 2)                       (Eq. 7/13)
- :class:`RotationModel`   a exp(-p^2 V / 2) Rot(p; R, <omega^2>)  (exact isotropic Rot)

and the complex :class:`PFGSignalModel`, a e^{i(phi0 + v p)} exp(-p^2 V/2) Rot(p).

Example
-------
>>> m = GaussianModel()
>>> params = m.guess(y, p=p)
>>> result = m.fit(y, params, p=p, weights=1 / sigma)
"""

from __future__ import annotations

import numpy as np
from lmfit import Model

from . import models

__all__ = [
    "gaussian_curve",
    "parabola_curve",
    "rotation_curve",
    "complex_signal",
    "GaussianModel",
    "ParabolaModel",
    "RotationModel",
    "PFGSignalModel",
    "reference_fit",
]


def gaussian_curve(p, amplitude=1.0, variance=0.0):
    """a exp(-p^2 V / 2) (Eq. 6/7)."""
    return amplitude * models.translation_attenuation(p, variance)


def parabola_curve(p, amplitude=1.0, variance=0.0):
    """a (1 - p^2 V / 2) (Eq. 7 truncated, the paper's polynomial fit)."""
    return amplitude * models.translation_attenuation(p, variance, truncated=True)


def rotation_curve(p, amplitude=1.0, variance=0.0, omega_variance=0.0, radius=2.2e-4):
    """a exp(-p^2 V / 2) Rot(p; R, <omega^2>) with the exact isotropic Rot."""
    return (amplitude * models.translation_attenuation(p, variance)
            * models.rotation_attenuation(p, radius, omega_variance))


def complex_signal(p, amplitude=1.0, phase=0.0, velocity=0.0, variance=0.0,
                   omega_variance=0.0, radius=2.2e-4):
    """Complex a e^{i phi0} S/S0 with S/S0 from :func:`granmri_core.signal.models.signal`."""
    return amplitude * np.exp(1j * phase) * models.signal(p, velocity, variance, radius,
                                                          omega_variance)


def _guess_decay(data, p):
    """Amplitude and apparent total variance from a log-linear fit of the top of the curve."""
    p = np.asarray(p, dtype=np.float64)
    y = np.real(np.asarray(data))
    order = np.argsort(np.abs(p))
    a0 = float(np.mean(y[order[: max(2, len(p) // 16)]]))
    keep = y > 0.2 * a0
    if a0 <= 0 or np.count_nonzero(keep) < 3:
        return max(a0, 1e-12), 0.0
    slope, icpt = np.polyfit(p[keep] ** 2, np.log(y[keep]), 1, w=y[keep])
    return float(np.exp(icpt)), float(max(-2.0 * slope, 0.0))


class GaussianModel(Model):
    """lmfit model a exp(-p^2 V/2); parameters ``amplitude``, ``variance`` (m^2/s^2)."""

    def __init__(self, **kwargs):
        kwargs.setdefault("independent_vars", ["p"])
        super().__init__(gaussian_curve, **kwargs)

    def guess(self, data, p=None, **kwargs):
        a, v = _guess_decay(data, p)
        return self.make_params(amplitude=a, variance=v)


class ParabolaModel(Model):
    """lmfit model a (1 - p^2 V/2); parameters ``amplitude``, ``variance``."""

    def __init__(self, **kwargs):
        kwargs.setdefault("independent_vars", ["p"])
        super().__init__(parabola_curve, **kwargs)

    def guess(self, data, p=None, **kwargs):
        p2 = np.asarray(p, dtype=np.float64) ** 2
        c2, c0 = np.polyfit(p2, np.real(np.asarray(data)), 1)
        return self.make_params(amplitude=c0, variance=-2.0 * c2 / c0 if c0 else 0.0)


class RotationModel(Model):
    """lmfit model a exp(-p^2 V/2) Rot(p; R, <omega^2>) (exact isotropic rotation).

    Parameters ``amplitude``, ``variance``, ``omega_variance`` (bounded at 0: the
    closed form is for non-negative variances) and ``radius``, fixed at the value
    given to :meth:`guess` or :meth:`make_params`. Fitting ``variance`` and
    ``omega_variance`` together relies on the p^4 signature and is strongly
    correlated (inspect ``result.covar``); fix one of them if it is known.
    """

    def __init__(self, **kwargs):
        kwargs.setdefault("independent_vars", ["p"])
        super().__init__(rotation_curve, **kwargs)
        self.set_param_hint("radius", vary=False)
        self.set_param_hint("omega_variance", min=0.0)

    def guess(self, data, p=None, radius=2.2e-4, translational=None, **kwargs):
        """Start values; ``translational`` (m^2/s^2) given means <u^2> is fixed to it."""
        a, vtot = _guess_decay(data, p)
        per_omega_var = float(models.apparent_rotational_variance(radius, 1.0))  # Eq. 14
        if translational is None:
            params = self.make_params(amplitude=a, variance=0.5 * vtot,
                                      omega_variance=0.5 * vtot / per_omega_var,
                                      radius=radius)
        else:
            params = self.make_params(amplitude=a, variance=translational,
                                      omega_variance=max(vtot - translational, 0.0)
                                      / per_omega_var, radius=radius)
            params["variance"].set(vary=False)
        return params


class PFGSignalModel(Model):
    """Complex lmfit model a e^{i(phi0 + v p)} exp(-p^2 V/2) Rot(p).

    Parameters ``amplitude``, ``phase`` (rad), ``velocity`` (m/s), ``variance``,
    ``omega_variance`` (fixed at 0 by default) and ``radius`` (fixed). lmfit fits
    complex data by stacking real and imaginary parts.
    """

    def __init__(self, **kwargs):
        kwargs.setdefault("independent_vars", ["p"])
        super().__init__(complex_signal, **kwargs)
        self.set_param_hint("radius", vary=False)
        self.set_param_hint("omega_variance", value=0.0, vary=False, min=0.0)

    def guess(self, data, p=None, **kwargs):
        p = np.asarray(p, dtype=np.float64)
        s = np.asarray(data)
        order = np.argsort(p)
        ps, ss = p[order], s[order]
        prod = ss[1:] * np.conj(ss[:-1])
        v = float(np.sum(np.abs(prod) * np.angle(prod) * np.diff(ps))
                  / np.sum(np.abs(prod) * np.diff(ps) ** 2))
        phase = float(np.angle(np.sum(s * np.exp(-1j * v * p))))
        corrected = np.real(s * np.exp(-1j * (phase + v * p)))
        a, vtot = _guess_decay(corrected, p)
        return self.make_params(amplitude=a, phase=phase, velocity=v, variance=vtot, **kwargs)


_MODELS = {"gaussian": GaussianModel, "parabola": ParabolaModel, "rotation": RotationModel}


def reference_fit(model: str, p, y, weights, *, radius=2.2e-4, free=(True, True, False),
                  fixed=(1.0, 0.0, 0.0), start=None, fit_kws=None) -> dict:
    """Per-voxel lmfit fits (a Python loop): the reference for the vectorised path.

    Parameters
    ----------
    model : {"gaussian", "parabola", "rotation"}
    p : ndarray, shape (n_p,)
    y, weights : ndarray, shape (n_voxel, n_p)
        Data and inverse variances (0 excludes a point), as for
        :func:`granmri_core.signal.fitting.fit_curves`.
    radius : float
    free, fixed : tuple of 3
        Which of (amplitude, variance, omega_variance) vary; values of the others.
    start : ndarray, shape (n_voxel, 3), optional
        Start values (default: each model's ``guess``).
    fit_kws : dict, optional
        Passed to the least-squares solver (e.g. ``{"xtol": 1e-14, "ftol": 1e-14}`` for a
        reference converged well below the vectorised fit's tolerance).

    Returns
    -------
    dict with ``params`` and ``errors`` (n_voxel, 3) and ``chi2`` (n_voxel,);
    errors are unscaled (``scale_covar=False``: the weights are inverse variances).
    """
    names = ("amplitude", "variance", "omega_variance")
    lm = _MODELS[model]()
    y = np.asarray(y, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    n = y.shape[0]
    params_out = np.full((n, 3), np.nan)
    err_out = np.zeros((n, 3))
    chi2 = np.full(n, np.nan)
    for i in range(n):
        use = w[i] > 0
        pi, yi, si = p[use], y[i, use], np.sqrt(w[i, use])
        if model == "rotation":
            pars = lm.guess(yi, p=pi, radius=radius)
        else:
            pars = lm.guess(yi, p=pi)
        for j, name in enumerate(names):
            if name not in pars:
                continue
            if start is not None:
                pars[name].set(value=start[i, j])
            if not free[j]:
                pars[name].set(value=fixed[j], vary=False)
            elif name == "omega_variance":
                pars[name].set(vary=True)
            if name == "variance" and free[j]:
                pars[name].set(vary=True)
        res = lm.fit(yi, pars, p=pi, weights=si, scale_covar=False, fit_kws=fit_kws)
        for j, name in enumerate(names):
            if name in res.params:
                params_out[i, j] = res.params[name].value
                err_out[i, j] = res.params[name].stderr or 0.0
            else:
                params_out[i, j] = 0.0
        chi2[i] = res.chisqr
    return {"params": params_out, "errors": err_out, "chi2": chi2}
