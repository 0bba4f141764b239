"""Peers: granmri's exact and satellite methods on one scene, and other simulators if installed.

Scene: 300 spheres (R = 0.22 mm) in a box (the whole box is the region of interest, so
every voxel integral of the exact method is exact), one sample, 46 frames, the default
bipolar sequence with 64 amplitudes, the rotation case (every sphere spins with its own
constant angular velocity, ~30 rad/s fluctuations on a 50 rad/s mean spin). Truth: the
exact method at ``quad_tol = 1e-14``. Rows: the exact method at its default tolerance, the
satellites with 3500 points per sphere (the paper's count) and each peer that runs, with
time (wall; granmri's the best of 3, a peer's of ``PEER_REPEAT`` runs), isochromat-encodings
per second (spheres x points x amplitudes / time; the exact method is counted with the
satellites' 3500 points, the work it replaces) and the RMS error of S over voxels and
amplitudes relative to the largest s0.

Peer simulators (optional, never CI dependencies; a peer that is not importable is skipped
with a one-line note):

``MRzeroCore`` (adapter: :func:`mrzero_signal`)
    Install into a venv of its own, beside granmri::

        python3 -m venv peervenv
        peervenv/bin/pip install -e .            # granmri itself (numpy, scipy, h5py, ...)
        peervenv/bin/pip install MRzeroCore      # pulls PyTorch; run on the CPU here

    and run ``peervenv/bin/python -m benchmarks.peers``. What the adapter feeds it
    (:func:`peer_inputs`, the same for any peer):

    - *points*: granmri's satellites of this scene, the very same ones as the satellite row
      (``_satellite_points`` with the key that ``simulate(..., rng=1)`` draws), 3500 per
      sphere, one MRzero "voxel" (isochromat) each, proton density 1/3500 (a sphere sums
      to 1, granmri's unit);
    - *motion*: each point's lab position at the 46 frames, its sphere's centre (frozen, the
      rotation case) plus its offset turned by the sphere's spin, an exact rotation per frame
      step (omega the mean of the two frames, granmri's ``omega_model="mean"``), given to
      ``SimData(voxel_motion=...)`` as a function linear between frames (MRzero asks for
      positions at the middle of each event);
    - *waveform*: one single-repetition sequence per amplitude (``Sequence(normalized_grads=
      False)``: SI gradient moments), an ideal 90 degree excitation, one event per frame
      interval (split at the waveform's switching times) whose moment is
      gamma / (2 pi) A int_event shape(t) dt in cycles/m, and one ADC sample at the end of
      the waveform; executed with ``fid_graph`` (one transverse state: exact for a single
      excitation). No relaxation (T1, T2, T2' = 1e6 s; D at MRzero's floor, an attenuation
      below 1e-7), no B0, B1 = 1, no intra-voxel dephasing: pure phase accumulation;
    - *voxels*: one receive coil per profile voxel, sensitivity 1 for the points binned in it
      at the frame nearest the end of the waveform (the satellites' binning), 0 elsewhere,
      so one run gives every voxel's signal.

    MRzero's phase is exp(-2 pi i k.x) (its sign since 1.0), granmri's exp(+i gamma int g.x
    dt): the adapter returns the complex conjugate. The event-midpoint rule on positions
    linear between frames is the exact integral of the piecewise-constant waveform against
    them (``Sequence.frame_weights``), so the peer's error against the truth is the points'
    Monte-Carlo error (plus MRzero's float32); :func:`reference_signal` is the same sum in
    float64 numpy, the check of what the peer was given.
``cmrsim`` (adapter: :func:`cmrsim_signal`)
    Install into a venv of its own too (cmrsim 0.31 pins TensorFlow 2.15 and numpy < 2,
    which pandas 3 refuses: take pandas 2)::

        python3 -m venv cmrsimvenv               # Python 3.11 (TensorFlow 2.15 has wheels)
        cmrsimvenv/bin/pip install -e .
        cmrsimvenv/bin/pip install cmrsim        # pulls TensorFlow 2.15.1, numpy 1.26
        cmrsimvenv/bin/pip install "pandas>=2.0,<3"

    and run ``cmrsimvenv/bin/python -m benchmarks.peers`` (CPU, TensorFlow's default
    threads). The adapter feeds it the same :func:`peer_inputs`:

    - *points*: the same satellites, the points binned in a voxel only (a point outside the
      ROI is not simulated), proton density 1/3500 as ``M0``;
    - *motion*: each point's trajectory at the :func:`cmrsim_grid` times, linear between the
      46 frames (interpolated in TensorFlow, per batch, inside the timed run);
    - *waveform*: cmrsim's analytic ``PhaseTracking`` module (in a ``CompositeSignalModel``,
      the forward model of cmrsim's ``AnalyticSimulation``), ``wave_form`` (64, T, [t, gx, gy,
      gz]) in ms and mT/m, one repetition per amplitude, ``gamma`` in rad/ms/mT; the grid has
      both ends of every event (T = 90: each frame between two events twice, an interval of
      zero width), so the module's trapezoidal rule of g.r(t) is the exact integral of the
      piecewise-constant waveform against positions linear between frames, the same sum as
      MRzero's event midpoints (:meth:`CmrsimGrid.phase_weights` is
      :meth:`PeerInputs.frame_weights`). ``PhaseTracking`` has no relaxation, B0 or
      dephasing of its own: pure phase accumulation;
    - *voxels*: instead of a coil per voxel, each batch's per-point transverse magnetisation
      (complex64) is summed per voxel with ``tf.math.unsorted_segment_sum`` in complex128,
      the satellites' binning; batches of :data:`CMRSIM_BATCH` points.

    cmrsim's ``PhaseTracking`` factor is exp(+i gamma int G.r dt), granmri's sign: no
    conjugate (the conjugate is 1.7 s0 away on the test scene). Its phases and the wave
    form's times are float32 (a lobe's phase is ~90 rad at the largest amplitude): against
    :func:`reference_signal` it agrees to 1e-8 RMS of the largest s0 on this scene (the lobe
    ends, 0, 1, 3.5, 4.5 ms, are exact in float32), to ~1e-5 with lobe ends that are not
    (tests/test_peers.py), so its error against the truth is the points' Monte-Carlo error.
    Unlike MRzero it needs no run per amplitude: the 64 amplitudes are repetitions of one
    call.

Run alone with ``python -m benchmarks.peers [--quick]``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import importlib.util
import math
import time
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from granmri_core.formats.hdf5 import Geometry, Trajectories
from granmri_core.geometry.roi import particle_z_range
from granmri_core.simulation.rotation import RotationPlan
from granmri_core.simulation.satellites import satellite_voxels
from granmri_core.simulation.sequence import Sequence
from granmri_core.simulation.settings import SimulationOptions
from granmri_core.simulation.simulate import _satellite_points, plan_simulation, simulate
from granmri_core.units import GAMMA_PROTON

from ._common import fmt, markdown_table

__all__ = ["run", "peer_scene", "peer_inputs", "reference_signal", "mrzero_signal",
           "cmrsim_grid", "cmrsim_signal", "PeerInputs", "CmrsimGrid", "PEERS"]

RADIUS = 0.22e-3
N_POINTS = 3500
N_SPHERES = 300
#: (display name, import name, how to install, adapter or None)
PEERS = (("cmrsim", "cmrsim", "`pip install cmrsim`, needs TensorFlow", "cmrsim_signal"),
         ("MRzeroCore", "MRzeroCore", "`pip install MRzeroCore`, needs PyTorch",
          "mrzero_signal"))
#: runs per peer (its time is the best of them): a peer takes minutes on the full scene
PEER_REPEAT = 1
# "no relaxation" for MRzero: its tensors are float32, 1e6 s gives factors of exactly 1
_NO_RELAXATION = 1e6


def peer_scene(n_spheres: int = N_SPHERES, seed: int = 0) -> Trajectories:
    """Spinning spheres at rest in a box (rotation case); randomness from ``seed`` only."""
    rng = np.random.default_rng(seed)
    size = np.array([1e-3, 2.54e-3, 1e-3])
    t = np.arange(46) * 1e-4
    x0 = RADIUS + rng.uniform(0, 1, (1, n_spheres, 3)) * (size - 2 * RADIUS)
    omega = rng.normal(0, 30.0, (1, n_spheres, 3))
    omega[..., 2] += 50.0
    return Trajectories(time=t[None].copy(), position=np.repeat(x0[:, None], t.size, axis=1),
                        omega=np.repeat(omega[:, None], t.size, axis=1),
                        radius=np.full(n_spheres, RADIUS),
                        geometry=Geometry("box", box_min=(0, 0, 0), box_max=tuple(size)))


# --------------------------------------------------------------------------- peer inputs
@dataclass(frozen=True)
class PeerInputs:
    """What an adapter feeds a peer: points, their motion, the waveform, the binning.

    Attributes
    ----------
    frame_times : ndarray, shape (F,)
        Frames up to the one holding the end of the waveform, s (from the first frame).
    positions : ndarray, shape (F, M, 3)
        Lab position of every point at every frame, m (points sphere-major: sphere i owns
        points ``i * n_points ... (i + 1) * n_points - 1``).
    weight : float
        Weight of one point, 1 / n_points (a whole sphere sums to 1).
    voxel : ndarray of int, shape (M,)
        Profile voxel of each point at the binning frame, -1 outside the ROI.
    n_voxel : int
    event_edges : ndarray, shape (E + 1,)
        Event boundaries, s: the frame times and the waveform's switching times, up to
        its end.
    event_moment : ndarray, shape (E,)
        Integral of the unit waveform over each event, s (gradient moment per T/m).
    amplitudes : ndarray, shape (n_amp,)
        Gradient amplitudes, T/m (gradient along x).
    """

    frame_times: np.ndarray
    positions: np.ndarray
    weight: float
    voxel: np.ndarray
    n_voxel: int
    event_edges: np.ndarray
    event_moment: np.ndarray
    amplitudes: np.ndarray

    def frame_weights(self) -> np.ndarray:
        """w (F,), s: the events' moments at their midpoints, linear between frames.

        sum_k w_k x(t_k) is what a peer sampling each event at its middle computes; it
        equals :meth:`Sequence.frame_weights` (the exact integral against positions linear
        between frames).
        """
        t = self.frame_times
        mid = 0.5 * (self.event_edges[:-1] + self.event_edges[1:])
        j = np.clip(np.searchsorted(t, mid, side="right") - 1, 0, t.size - 2)
        frac = (mid - t[j]) / (t[j + 1] - t[j])
        w = np.zeros(t.size)
        np.add.at(w, j, self.event_moment * (1.0 - frac))
        np.add.at(w, j + 1, self.event_moment * frac)
        return w


def peer_inputs(traj: Trajectories, n_points: int = N_POINTS, sequence: Sequence | None = None,
                rng=1) -> PeerInputs:
    """The satellites of ``simulate(traj, case="rotation", method="satellites", rng=rng)``
    and their motion, for a peer (one sample, box ROI, rotation case).

    The points are the satellite row's own (same Philox streams); their positions at the
    frames are the binning-frame centres plus the offsets turned by an exact rotation per
    frame step (omega the mean of the step's two frames), not the satellites' first-order
    Eq. 18 products.
    """
    if traj.n_sample != 1 or traj.geometry.kind != "box":
        raise ValueError("peer_inputs: one sample in a box geometry")
    seq = Sequence.bipolar() if sequence is None else sequence
    plan = plan_simulation(traj.geometry, traj.radius, 1,
                           SimulationOptions(sequence=seq, case="rotation", method="satellites",
                                             n_satellites=n_points), rng,
                           z_range=lambda: particle_z_range(traj.position))
    n = traj.n_particle
    t = traj.time[0] - traj.time[0, 0]
    rplan = RotationPlan(t, seq)
    last = rplan.n_interval  # the frame at or after the end of the waveform
    t = t[: last + 1]
    r0 = _satellite_points(traj.radius, n_points, plan.satellite_key, np.zeros(n, np.int64),
                           np.arange(n))
    centre = traj.position[0, rplan.near]  # rotation case: centres frozen at the binning frame
    omega = traj.omega[0]
    positions = np.empty((t.size, n, n_points, 3))
    turn = Rotation.identity(n)
    for k in range(t.size):
        if k:
            step = 0.5 * (omega[k - 1] + omega[k]) * (t[k] - t[k - 1])
            turn = Rotation.from_rotvec(step) * turn  # lab-frame omega: left product
        positions[k] = centre[:, None, :] + np.einsum("nij,nsj->nsi", turn.as_matrix(), r0)
    positions = positions.reshape(t.size, n * n_points, 3)
    voxel = satellite_voxels(positions[rplan.near], plan.roi)
    edges = np.unique(np.concatenate([t[t < seq.end], seq.times[seq.times < seq.end],
                                      [seq.end]]))
    edges = edges[edges >= 0.0]
    cum = np.concatenate([[0.0], np.cumsum(seq.shape * np.diff(seq.times))])
    moment = np.diff(np.interp(edges, seq.times, cum, left=0.0, right=cum[-1]))
    return PeerInputs(frame_times=t, positions=positions, weight=1.0 / n_points, voxel=voxel,
                      n_voxel=plan.roi.n_voxel, event_edges=edges, event_moment=moment,
                      amplitudes=seq.amplitudes.copy())


def reference_signal(inputs: PeerInputs, weights: np.ndarray | None = None) -> np.ndarray:
    """Signal (n_voxel, n_amp) of the inputs in float64 numpy, granmri's sign.

    S_v(A) = weight sum over the points binned in v of exp(i gamma A sum_k w_k x_k), w the
    events' midpoint rule (:meth:`PeerInputs.frame_weights`) unless ``weights`` is given
    (e.g. ``Sequence.left_point_weights``, the satellites' rule).
    """
    w = inputs.frame_weights() if weights is None else np.asarray(weights, dtype=np.float64)
    phase1 = GAMMA_PROTON * np.tensordot(w, inputs.positions[:, :, 0], axes=1)  # rad per T/m
    keep = inputs.voxel >= 0
    vox, phase1 = inputs.voxel[keep], phase1[keep]
    out = np.empty((inputs.n_voxel, inputs.amplitudes.size), dtype=np.complex128)
    for j, amp in enumerate(inputs.amplitudes):
        z = np.exp(1j * amp * phase1)
        out[:, j] = (np.bincount(vox, z.real, inputs.n_voxel)
                     + 1j * np.bincount(vox, z.imag, inputs.n_voxel))
    return inputs.weight * out


# --------------------------------------------------------------------------- MRzeroCore
def mrzero_signal(inputs: PeerInputs) -> np.ndarray:
    """Signal (n_voxel, n_amp) of the inputs simulated by MRzeroCore (CPU), granmri's sign.

    See the module docstring for what it is fed. Needs ``MRzeroCore`` (and so PyTorch).
    """
    import MRzeroCore as mr0
    import torch

    n_pt = inputs.positions.shape[1]
    frames = torch.as_tensor(inputs.positions, dtype=torch.float32)  # (F, M, 3)
    t_frames = torch.as_tensor(inputs.frame_times)
    cache: dict[tuple, torch.Tensor] = {}

    def voxel_motion(time: torch.Tensor) -> torch.Tensor:
        """(E,) times -> (E, M, 3) positions, linear between frames."""
        key = tuple(np.round(time.detach().cpu().double().numpy(), 12))
        if key not in cache:
            tt = time.detach().to(torch.float64).cpu()
            j = torch.clamp(torch.searchsorted(t_frames, tt, right=True) - 1, 0,
                            t_frames.numel() - 2)
            frac = ((tt - t_frames[j]) / (t_frames[j + 1] - t_frames[j])).float()
            cache[key] = (frames[j] * (1.0 - frac)[:, None, None]
                          + frames[j + 1] * frac[:, None, None])
        return cache[key]

    inside = np.nonzero(inputs.voxel >= 0)[0]
    coil = torch.zeros((inputs.n_voxel, n_pt), dtype=torch.float32)
    coil[torch.as_tensor(inputs.voxel[inside]), torch.as_tensor(inside)] = 1.0
    ones = torch.ones(n_pt, dtype=torch.float32)
    data = mr0.SimData(
        PD=ones * inputs.weight, T1=ones * _NO_RELAXATION, T2=ones * _NO_RELAXATION,
        T2dash=ones * _NO_RELAXATION, D=torch.zeros(n_pt), B0=torch.zeros(n_pt),
        B1=ones[None].clone(), coil_sens=coil,
        size=torch.as_tensor(np.ptp(inputs.positions[0], axis=0), dtype=torch.float32),
        affine=torch.eye(4), voxel_pos=frames[0].clone(),
        nyquist=torch.full((3,), math.inf),
        dephasing_func=lambda k, nyquist: torch.ones(k.shape[0]),  # point isochromats
        voxel_motion=voxel_motion)
    dt = torch.as_tensor(np.diff(inputs.event_edges), dtype=torch.float32)
    out = np.empty((inputs.n_voxel, inputs.amplitudes.size), dtype=np.complex128)
    for j, amp in enumerate(inputs.amplitudes):
        seq = mr0.Sequence(normalized_grads=False)
        rep = seq.new_rep(dt.numel())
        rep.pulse.usage = mr0.PulseUsage.EXCIT
        # excitation -i e^{i phase} (MRzero): phase pi/2 makes the transverse magnetisation 1
        rep.pulse.angle = torch.tensor([0.5 * math.pi])
        rep.pulse.phase = torch.tensor([0.5 * math.pi])
        rep.event_time[:] = dt
        rep.gradm[:, 0] = torch.as_tensor(GAMMA_PROTON / (2 * math.pi) * amp
                                          * inputs.event_moment, dtype=torch.float32)
        rep.adc_usage[-1] = 1  # sample at the end of the last event: the whole waveform
        signal = mr0.execute_graph(mr0.fid_graph(seq), seq, data, print_progress=False)
        out[:, j] = np.conj(signal[0].numpy().astype(np.complex128))
    return out


# --------------------------------------------------------------------------- cmrsim
@dataclass(frozen=True)
class CmrsimGrid:
    """The time grid :func:`cmrsim_signal` gives cmrsim's ``PhaseTracking``.

    Every event contributes its two ends (a switching time or frame is repeated, the interval
    between the copies of zero width), so the waveform is constant between consecutive grid
    times of one event and the trapezoidal rule of ``PhaseTracking`` over positions linear
    between frames is the exact integral: the events' midpoint rule, as for MRzero.

    Attributes
    ----------
    times : ndarray, shape (T,)
        Grid times, s (T = 2 x events).
    gradient : ndarray, shape (T,)
        Unit waveform at the grid times (the event's mean: constant over it), dimensionless;
        the gradient is ``amplitude * gradient`` along x, T/m.
    frame : ndarray of int, shape (T,)
        Frame j with ``frame_times[j] <= times < frame_times[j + 1]`` (clipped).
    frac : ndarray, shape (T,)
        Position of the time between frames j and j + 1 (0 ... 1): the points' position there
        is ``(1 - frac) positions[j] + frac positions[j + 1]``.
    """

    times: np.ndarray
    gradient: np.ndarray
    frame: np.ndarray
    frac: np.ndarray

    def phase_weights(self) -> np.ndarray:
        """w (F,), s: ``PhaseTracking``'s trapezoidal rule on this grid as weights on the frames.

        sum_k w_k x(t_k) is the phase per (gamma A) cmrsim computes; it equals
        :meth:`PeerInputs.frame_weights`.
        """
        dt = np.diff(self.times)
        gw = np.zeros(self.times.size)  # trapezoid weight of g(t_i) x(t_i)
        gw[:-1] += 0.5 * dt
        gw[1:] += 0.5 * dt
        gw *= self.gradient
        n_frame = int(self.frame.max()) + 2
        w = np.zeros(n_frame)
        np.add.at(w, self.frame, gw * (1.0 - self.frac))
        np.add.at(w, self.frame + 1, gw * self.frac)
        return w


def cmrsim_grid(inputs: PeerInputs) -> CmrsimGrid:
    """The grid of the inputs' events for cmrsim (numpy, no cmrsim needed)."""
    edges = inputs.event_edges
    dt = np.diff(edges)
    times = np.stack([edges[:-1], edges[1:]], axis=1).ravel()
    gradient = np.repeat(inputs.event_moment / dt, 2)
    t = inputs.frame_times
    frame = np.clip(np.searchsorted(t, times, side="right") - 1, 0, t.size - 2)
    frac = (times - t[frame]) / (t[frame + 1] - t[frame])
    return CmrsimGrid(times=times, gradient=gradient, frame=frame, frac=frac)


#: points per cmrsim batch: its (points, amplitudes, grid) float32 product is ~0.4 GB
CMRSIM_BATCH = 16384


def cmrsim_signal(inputs: PeerInputs, batch: int = CMRSIM_BATCH) -> np.ndarray:
    """Signal (n_voxel, n_amp) of the inputs simulated by cmrsim (CPU), granmri's sign.

    cmrsim's analytic ``PhaseTracking`` module (inside a ``CompositeSignalModel``, as an
    ``AnalyticSimulation`` calls it) on the :func:`cmrsim_grid` time grid, one repetition per
    amplitude; the points binned per voxel (``tf.math.unsorted_segment_sum``) batch by batch.
    See the module docstring. Needs ``cmrsim`` (and so TensorFlow).
    """
    import tensorflow as tf
    from cmrsim.analytic import CompositeSignalModel
    from cmrsim.analytic.contrast import PhaseTracking

    grid = cmrsim_grid(inputs)
    n_amp, n_t = inputs.amplitudes.size, grid.times.size
    wave = np.zeros((n_amp, n_t, 4))
    wave[..., 0] = grid.times * 1e3  # ms
    wave[..., 1] = inputs.amplitudes[:, None] * grid.gradient[None] * 1e3  # mT/m
    model = CompositeSignalModel(PhaseTracking(expand_repetitions=True,
                                               wave_form=wave.astype(np.float32),
                                               gamma=GAMMA_PROTON * 1e-6))  # rad/ms/mT
    model.update()
    inside = np.nonzero(inputs.voxel >= 0)[0]
    frames = tf.constant(inputs.positions[:, inside].astype(np.float32))  # (F, M, 3)
    voxel = tf.constant(inputs.voxel[inside].astype(np.int32))
    j, j1 = tf.constant(grid.frame.astype(np.int32)), tf.constant(grid.frame.astype(np.int32) + 1)
    frac = tf.constant(grid.frac.astype(np.float32))[:, None, None]
    m0 = tf.constant(inputs.weight, tf.complex64)

    @tf.function(input_signature=[tf.TensorSpec((None, None, 3), tf.float32),
                                  tf.TensorSpec((None,), tf.int32)])
    def voxel_sum(pos, vox):
        """(F, B, 3) frame positions and voxels of B points -> (n_voxel, n_amp) sums."""
        traj = tf.gather(pos, j) * (1.0 - frac) + tf.gather(pos, j1) * frac  # (T, B, 3)
        traj = tf.transpose(traj, (1, 0, 2))[:, None, None]  # (B, 1, 1, T, 3)
        m = model(tf.fill((tf.shape(pos)[1], 1, 1), m0), trajectory=traj)  # (B, n_amp, 1)
        # the binning (ours, not cmrsim's) sums in float64: a float32 sum over a batch
        # would add its own error, growing with the batch (3e-5 at 65536 points)
        return tf.math.unsorted_segment_sum(tf.cast(m[..., 0], tf.complex128), vox,
                                            inputs.n_voxel)

    out = np.zeros((inputs.n_voxel, n_amp), dtype=np.complex128)
    with warnings.catch_warnings():
        # AutoGraph re-parses PhaseTracking's source, whose docstrings hold invalid escapes
        # ("\*"): a DeprecationWarning that, as an error (-W error, pytest's filter here),
        # would make AutoGraph give up and the untransformed module fail in the graph
        warnings.simplefilter("ignore", DeprecationWarning)
        warnings.simplefilter("ignore", SyntaxWarning)
        for start in range(0, inside.size, batch):
            stop = min(start + batch, inside.size)
            out += voxel_sum(frames[:, start:stop], voxel[start:stop]).numpy()
    return out


# --------------------------------------------------------------------------- benchmark
def _best(func, repeat=3):
    best, out = math.inf, None
    for _ in range(repeat):
        start = time.perf_counter()
        out = func()
        best = min(best, time.perf_counter() - start)
    return best, out


def _rms(signal: np.ndarray, ref) -> float:
    return float(np.sqrt(np.mean(np.abs(signal - ref.signal) ** 2)) / ref.s0.max())


def _err(sig, ref) -> float:
    return _rms(sig.signal, ref)


def _peers() -> list[tuple[str, str, object]]:
    """(name, status, adapter or None) of every peer: importable with an adapter or not."""
    out = []
    for name, module, install, adapter in PEERS:
        if importlib.util.find_spec(module) is None:
            out.append((name, f"not installed ({install}): skipped", None))
            continue
        try:
            version = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            version = "?"
        if adapter is None:
            out.append((name, f"{version} installed, but no adapter in this tree yet: skipped",
                        None))
            continue
        try:
            importlib.import_module(module)
        except Exception as exc:  # noqa: BLE001 - any import failure skips the peer
            out.append((name, f"{version} installed but not importable "
                              f"({type(exc).__name__}: {exc}): skipped", None))
            continue
        out.append((name, version, globals()[adapter]))
    return out


def run(quick: bool = False) -> str:
    """Measure granmri's rows and every importable peer's; return a Markdown section."""
    n_spheres = 100 if quick else N_SPHERES
    traj = peer_scene(n_spheres)
    truth = simulate(traj, case="rotation", quad_tol=1e-14)
    n_amp = truth.signal.shape[-1]
    n_enc = n_spheres * N_POINTS * n_amp
    rows = []
    for label, kwargs in (("granmri exact (default tol)", {}),
                          (f"granmri satellites N={N_POINTS}",
                           {"method": "satellites", "n_satellites": N_POINTS, "rng": 1})):
        elapsed, sig = _best(lambda kw=kwargs: simulate(traj, case="rotation", **kw))
        rows.append([label, fmt(elapsed), fmt(n_enc / elapsed), fmt(_err(sig, truth))])
    notes, inputs, ref = [], None, None
    for name, status, adapter in _peers():
        if adapter is None:
            notes.append(f"- {name}: {status}")
            continue
        if inputs is None:  # the same inputs for every peer, not timed
            start = time.perf_counter()
            inputs = peer_inputs(traj, N_POINTS, rng=1)
            prep = time.perf_counter() - start
            ref = reference_signal(inputs)
        elapsed, sig = _best(lambda a=adapter, x=inputs: a(x), repeat=PEER_REPEAT)
        rows.append([f"{name} {status} N={N_POINTS}", fmt(elapsed), fmt(n_enc / elapsed),
                     fmt(_rms(sig, truth))])
        runs = "one run" if PEER_REPEAT == 1 else f"best of {PEER_REPEAT}"
        if adapter is cmrsim_signal:
            how = (f"cmrsim's PhaseTracking on {cmrsim_grid(inputs).times.size} grid times "
                   f"(both ends of each event), all {n_amp} amplitudes as repetitions of one "
                   f"wave form, batches of {CMRSIM_BATCH} points")
        else:
            how = f"one run per amplitude (all {n_amp}, no conjugate symmetry)"
        notes.append(
            f"- {name} {status} (CPU, float32, {runs}): the satellite row's points and "
            f"their positions at the {inputs.frame_times.size} frames (built in {prep:.2g} s, "
            f"not timed), {inputs.event_moment.size} gradient events, {how}. Against the "
            f"float64 phase sum of the same inputs: {fmt(_rms(sig - ref + truth.signal, truth))}"
            f"; that sum against the truth: {fmt(_rms(ref, truth))}.")
    table = markdown_table(["method", "time (s)", "isochromat-encodings/s",
                            "error vs truth (RMS / max s0)"], rows, align="lrrr")
    print(table)
    print("\n".join(notes))
    return "\n".join([
        "## Peers",
        "",
        f"{n_spheres} spinning spheres x {N_POINTS} points, {n_amp} amplitudes, one sample; "
        "truth: the exact method at quad_tol = 1e-14. Wall times, granmri best of 3.",
        "",
        table,
        "",
        *notes,
        "",
    ])


if __name__ == "__main__":  # pragma: no cover
    parser = argparse.ArgumentParser(prog="python -m benchmarks.peers")
    parser.add_argument("--quick", action="store_true")
    run(parser.parse_args().quick)
