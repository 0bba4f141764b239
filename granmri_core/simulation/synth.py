"""Synthetic scenes: the paper's idealised test of the signal model (its Section 4.1).

:func:`idealised_scene` draws non-interacting spheres in a box with Gaussian
translational and angular velocities that stay constant during encoding,
sampled at 0.1 ms frames over 4.5 ms (the paper's simulated sequence). A scene
simulated with :func:`granmri_core.simulation.simulate.simulate` reproduces the exact
models of :mod:`granmri_core.signal.models` within Monte-Carlo error when the
velocity components are independent (the paper's Figs. 4-5), and departs from
them when omega_y = omega_z (its "correlated" case, Fig. 4b).

Only the encoded component u_x and the angular velocities are drawn (u_y =
u_z = 0, as in the paper), so the spheres do not move across the voxels along y.

Heterogeneous agitation (SPEC section 8): with ``temperature_log_sd`` sigma_tau > 0 every
grain of every sample gets a 'temperature' tau, lognormal with E[tau] = 1 and log-sd
sigma_tau (ln tau ~ N(-sigma_tau^2/2, sigma_tau^2)), and its translational and angular
velocities are drawn with variances scaled by it: u ~ N(0, tau <u^2>), omega_i ~
N(0, tau <omega_i^2>). The ensemble variances are unchanged (E[tau] = 1), but agitation is
correlated between translation and rotation and varies from grain to grain: the ensemble
signal is the mixture E_tau[exp(-p^2 tau <u^2>/2) Rot(p; R, tau <omega^2>)], and u has
E[u^4] / E[u^2]^2 = 3 exp(sigma_tau^2) (excess kurtosis 3 (exp(sigma_tau^2) - 1)).
"""

from __future__ import annotations

import math

import numpy as np

from .._validate import is_number, number
from .._validate import rng as check_rng
from ..errors import InputError
from ..formats.hdf5 import Geometry, Trajectories

__all__ = ["IDEALISED_DEFAULTS", "idealised_scene"]

#: Defaults of the idealised scene (SI units).
IDEALISED_DEFAULTS = {
    "n_particles": 10000,
    "radius": 0.3e-3,
    "box_size": 10e-3,
    "n_frames": 46,
    "frame_interval": 1e-4,
    "n_samples": 1,
}


def idealised_scene(n_particles: int = 10000, variance: float = 0.0, omega_var: float = 0.0,
                    omega_var_z: float | None = None, omega_var_x: float = 0.0,
                    correlated: bool = False, radius: float = 0.3e-3, box_size: float = 10e-3,
                    n_frames: int = 46, frame_interval: float = 1e-4, n_samples: int = 1,
                    rng=None, temperature_log_sd: float = 0.0) -> Trajectories:
    """Non-interacting spheres with Gaussian, constant velocities (paper Section 4.1).

    Parameters
    ----------
    n_particles : int
        Spheres per sample.
    variance : float
        Variance <u_x^2> of the translational velocity along x (encoding), m^2/s^2.
    omega_var : float
        Variance of omega_y (and of omega_z unless ``omega_var_z``), rad^2/s^2.
    omega_var_z : float, optional
        Variance of omega_z, rad^2/s^2 (anisotropic scenes).
    omega_var_x : float
        Variance of omega_x, rad^2/s^2 (0, as in the paper; rotation about the
        encoding axis alone does not change the phase).
    correlated : bool
        omega_z = sqrt(<w_z^2>/<w_y^2>) omega_y (perfectly correlated, the paper's
        failing case) instead of independent draws.
    radius : float
        Sphere radius, m.
    box_size : float
        Edge of the cubic box [0, L]^3, m; centres are drawn at least ``radius``
        from every face.
    n_frames, frame_interval : int, float
        Frames per sample and their spacing, s (46 x 0.1 ms: 4.5 ms).
    n_samples : int
        Independent draws (samples).
    rng : numpy.random.Generator or int or None
    temperature_log_sd : float
        Log-sd sigma_tau of the per-grain temperature tau (lognormal, E[tau] = 1) that scales
        each grain's translational and angular velocity variances; 0 (default): every grain
        tau = 1, the homogeneous Gaussian scene (and the same draws for a given seed).

    Returns
    -------
    Trajectories
        Geometry ``box``; positions x0 + v t, constant omega, ``velocity`` set.
    """
    n = number("n_particles", n_particles, integer=True, minimum=1)
    var_u = number("variance", variance, minimum=0)
    var_y = number("omega_var", omega_var, minimum=0)
    var_z = var_y if omega_var_z is None else number("omega_var_z", omega_var_z, minimum=0)
    var_x = number("omega_var_x", omega_var_x, minimum=0)
    r = number("radius", radius, positive=True)
    size = number("box_size", box_size, positive=True)
    if size <= 2 * r:
        raise InputError("box_size", size, f"> 2 radius = {2 * r:g} m")
    n_f = number("n_frames", n_frames, integer=True, minimum=2)
    dt = number("frame_interval", frame_interval, positive=True)
    n_s = number("n_samples", n_samples, integer=True, minimum=1)
    sigma_tau = number("temperature_log_sd", temperature_log_sd, minimum=0.0)
    if sigma_tau > 5.0:
        raise InputError("temperature_log_sd", sigma_tau, "at most 5 (log-sd of tau)")
    if correlated and var_y == 0 and var_z > 0:
        raise InputError("omega_var", var_y, "> 0 for a correlated scene (omega_z follows omega_y)")
    gen = check_rng(rng)

    t = np.arange(n_f) * dt
    x0 = gen.uniform(r, size - r, (n_s, n, 3))
    v = np.zeros((n_s, n, 3))
    v[..., 0] = gen.normal(0.0, math.sqrt(var_u), (n_s, n))
    w = np.zeros((n_s, n, 3))
    w[..., 0] = gen.normal(0.0, math.sqrt(var_x), (n_s, n))
    w[..., 1] = gen.normal(0.0, math.sqrt(var_y), (n_s, n))
    if correlated:
        w[..., 2] = w[..., 1] * (math.sqrt(var_z / var_y) if var_y > 0 else 0.0)
    else:
        w[..., 2] = gen.normal(0.0, math.sqrt(var_z), (n_s, n))
    if sigma_tau > 0:  # drawn last: sigma_tau = 0 keeps the homogeneous scene's draws
        tau = np.exp(gen.normal(-0.5 * sigma_tau**2, sigma_tau, (n_s, n)))
        root = np.sqrt(tau)[..., None]
        v *= root
        w *= root
    position = x0[:, None] + t[None, :, None, None] * v[:, None]
    omega = np.broadcast_to(w[:, None], position.shape).copy()
    velocity = np.broadcast_to(v[:, None], position.shape).copy()
    attrs = {
        "generator": "granmri synth idealised",
        "description": "non-interacting spheres, Gaussian velocities constant during "
                       "encoding (Clarke et al. 2019, Section 4.1)",
        "variance_m2_per_s2": var_u, "omega_var_x_rad2_per_s2": var_x,
        "omega_var_y_rad2_per_s2": var_y, "omega_var_z_rad2_per_s2": var_z,
        "correlated": bool(correlated), "frame_interval_s": dt,
        "temperature_log_sd": sigma_tau,
        "temperature": ("per grain and sample tau = 1 (homogeneous)" if sigma_tau == 0 else
                        "per grain and sample tau lognormal, E[tau] = 1, log-sd "
                        f"{sigma_tau:g}; u ~ N(0, tau <u^2>), omega_i ~ N(0, tau <omega_i^2>)"),
    }
    if is_number(rng):  # a seed (check_rng refused anything else that is not a Generator)
        attrs["seed"] = int(rng)
    return Trajectories(time=np.broadcast_to(t, (n_s, n_f)).copy(), position=position,
                        omega=omega, radius=np.full(n, r),
                        geometry=Geometry("box", box_min=(0.0, 0.0, 0.0),
                                          box_max=(size, size, size)),
                        velocity=velocity, attrs=attrs)
