"""Exact signal of spheres cut by the x and z faces of the paper's bar ROI.

The paper's region of interest is a bar |x| <= w/2, |z - z_c| <= h/2 across the
gap, with voxels along the profile direction e_q (perpendicular to x and z).
A sphere piece in a voxel is then ball ∩ {eta_1 <= e_q.r <= eta_2} ∩ bar. Slicing
perpendicular to e_q, each slice is a disk D of radius rho(eta) = sqrt(R^2 - eta^2)
cut by the bar's lines. With S_f = D ∩ {n_f.r > d_f} the circular segment beyond
face f (n_f = +e_x, -e_x, +e_z, -e_z in the slice plane),

    D ∩ bar = D - sum_f S_f + sum_{x face f, z face g} (S_f ∩ S_g)

(the two x segments, like the two z segments, lie on opposite sides of the bar and
never overlap). The full-disk term is the ball-slab integral of
:mod:`~granmri_core.simulation.sphere`; this module gives the segment and corner terms,
each a 2-D integral made analytic by two substitutions:

- eta = Y sin(psi), Y the half-extent of the segment (Y^2 = R^2 - d^2) or of the
  corner (Y^2 = R^2 - d_f^2 - d_g^2): the segment's size ~ (Y^2 - eta^2)^(3/2) becomes
  smooth in psi, and voxel limits map to psi limits (cumulative Gauss-Legendre
  weights, as for the slabs);
- inside a slice, x = rho cos(theta) with theta over [0, acos(d/rho)] (segment) or
  [asin(d_g/rho), acos(d_f/rho)] (corner), scaled to [0, 1] for Gauss-Legendre; the
  integral across the chord is closed form, written as a difference of two phasors,
  exp(i s p) sinc(s c) = (exp(i s (p + c)) - exp(i s (p - c))) / (2 i s c), so that every
  amplitude s of an equispaced set costs one complex product per node (:func:`_chord_sum`).

At b = 0 the slice areas are closed forms; the segments' volumes are closed forms also
after the eta integral (:func:`_segment_volume`), the corners' take the psi integral
(:func:`face_volume_correction`). Negative distances (a centre outside the bar) are
reduced to positive ones by complements, S(n, d) = D - S(-n, -d) and the analogous
identities for corners. All integrals are normalised by the ball volume (volume
fractions at b = 0). No cos or sin is evaluated per chord node: the node angles and the
first amplitude's phasors have arguments below 1 and take the Taylor series
(:func:`_expi`).

Accuracy against quasi-Monte-Carlo truth is tested in
``tests/simulation/test_simulate.py``, convergence in the node count in
``tests/simulation/test_bar_faces.py``; with the automatic node counts the worst error over
600 random spheres with one to four cut faces (|b| R <= 6, 32 amplitudes) was 3e-5 of a
sphere, the median 3e-7 (against 96 nodes); on the test's 600 spheres the worst is 1.1e-4,
the median 3.3e-7. The psi direction (the voxel limits' partial ranges) dominates both;
the tau and amplitude counts leave median errors one to five orders below it.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from scipy import sparse

from .sphere import _is_arithmetic as _is_arithmetic_array
from .sphere import _legendre_integrals, _rule, _sigma_rule, phasors

__all__ = ["FACE_LADDER", "face_nodes", "face_correction", "face_volume_correction"]

#: Node counts the face integrals use (rounded up: fewer batches).
FACE_LADDER = (8, 10, 12, 14, 16, 20, 24, 32, 40, 48, 64, 96, 128, 192, 256, 384, 512)

_NORM = 3.0 / (4.0 * math.pi)


@lru_cache(maxsize=16)
def _unit_rule(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Gauss-Legendre nodes and weights on [0, 1]."""
    x, w = np.polynomial.legendre.leggauss(n)
    return 0.5 * (x + 1.0), 0.5 * w


def face_nodes(n_nodes) -> np.ndarray:
    """Round node counts up to :data:`FACE_LADDER`."""
    ladder = np.asarray(FACE_LADDER)
    return ladder[np.minimum(np.searchsorted(ladder, n_nodes), ladder.size - 1)]


# Largest rows x inner x columns of one matrix product. OpenBLAS hands bigger products
# to all its threads, which on a machine whose cores are busy (the simulations run next
# to DEM jobs) costs more in waiting than it saves; row blocks below this size stay on
# the calling thread and give the same dot products.
_GEMM_BLOCK = 200_000


def _matmul_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` for 2-D ``a`` (rows, K) and ``b`` (K, N), in single-threaded row blocks."""
    step = max(1, _GEMM_BLOCK // max(1, a.shape[1] * b.shape[1]))
    if a.shape[0] <= step:
        return a @ b
    out = np.empty((a.shape[0], b.shape[1]), dtype=np.result_type(a, b))
    for lo in range(0, a.shape[0], step):
        np.matmul(a[lo:lo + step], b, out=out[lo:lo + step])
    return out


@lru_cache(maxsize=256)
def _arithmetic_bytes(raw: bytes) -> bool:
    return _is_arithmetic_array(np.frombuffer(raw))


def _is_arithmetic(values: np.ndarray) -> bool:
    """:func:`sphere._is_arithmetic`, cached (the same few amplitude sets recur per block)."""
    return _arithmetic_bytes(np.ascontiguousarray(values, dtype=np.float64).tobytes())


# --------------------------------------------------------------------------- requests
def _requests(faces: np.ndarray):
    """Terms of D ∩ bar - D as (coefficient, row, kind, parameters), all distances >= 0.

    ``faces`` (4, n) outward distances in units of R. Returns
    - full: (n,) coefficient of the full-disk term,
    - segments: rows, face index f, sign of n (+1 or -1 for the mirror), d, coefficient,
    - corners: rows, f, g, sign_f, sign_g, d_f, d_g, coefficient.
    """
    n = faces.shape[1]
    full = np.zeros(n)
    seg = [[], [], [], [], []]
    cor = [[], [], [], [], [], [], [], []]

    def add_seg(rows, f, sign, d, coef):
        keep = d < 1.0
        for lst, val in zip(seg, (rows, np.full(rows.size, f), np.full(rows.size, sign), d,
                                  np.full(rows.size, coef)), strict=True):
            lst.append(val[keep])

    for f in range(4):
        d = faces[f]
        pos = np.nonzero((d >= 0) & (d < 1))[0]
        add_seg(pos, f, 1.0, d[pos], -1.0)
        neg = np.nonzero(d < 0)[0]  # -S = -(D - S(-n, -d))
        np.add.at(full, neg, -1.0)
        add_seg(neg, f, -1.0, -d[neg], 1.0)
    for f in (0, 1):
        for g in (2, 3):
            df, dg = faces[f], faces[g]
            live = (np.maximum(df, 0) ** 2 + np.maximum(dg, 0) ** 2 < 1.0) & (df < 1) & (dg < 1)
            for cf in (False, True):
                for cg in (False, True):
                    rows = np.nonzero(live & ((df < 0) == cf) & ((dg < 0) == cg))[0]
                    if rows.size == 0:
                        continue
                    sf, sg = (-1.0 if cf else 1.0), (-1.0 if cg else 1.0)
                    a, c = sf * df[rows], sg * dg[rows]
                    ok = a * a + c * c < 1.0
                    # corner term +C(n_f, n_g), expanded by complements
                    sign = 1.0 if cf == cg else -1.0
                    r = rows[ok]
                    for lst, val in zip(cor, (r, np.full(r.size, f), np.full(r.size, g),
                                              np.full(r.size, sf), np.full(r.size, sg),
                                              a[ok], c[ok], np.full(r.size, sign)), strict=True):
                        lst.append(val)
                    if cf and cg:  # D - S(-n_f) - S(-n_g) + C(-,-)
                        np.add.at(full, rows, 1.0)
                        add_seg(rows, f, -1.0, -df[rows], -1.0)
                        add_seg(rows, g, -1.0, -dg[rows], -1.0)
                    elif cf:  # S_g - C(-n_f, n_g)
                        add_seg(rows, g, 1.0, dg[rows], 1.0)
                    elif cg:  # S_f - C(n_f, -n_g)
                        add_seg(rows, f, 1.0, df[rows], 1.0)
    seg = [np.concatenate(x) if x else np.zeros(0) for x in seg]
    cor = [np.concatenate(x) if x else np.zeros(0) for x in cor]
    return full, seg, cor


def _scatter(n_rows: int, rows: np.ndarray, coef: np.ndarray, values: np.ndarray) -> np.ndarray:
    """sum over requests of coef * values into their rows: (n_rows,) + values.shape[1:]."""
    m = rows.size
    mat = sparse.csr_matrix((coef, (rows.astype(np.int64), np.arange(m))), shape=(n_rows, m))
    flat = np.ascontiguousarray(values).reshape(m, -1)
    if np.iscomplexobj(flat):
        flat = flat.view(np.float64)
        return (mat @ flat).view(np.complex128).reshape((n_rows,) + values.shape[1:])
    return (mat @ flat).reshape((n_rows,) + values.shape[1:])


# --------------------------------------------------------------------------- geometry
def _psi_nodes(n_nodes: int):
    psi = 0.5 * math.pi * _rule(n_nodes)[0]
    return psi, np.cos(psi), np.sin(psi)


def _psi_weights(y_half: np.ndarray, t_edges: np.ndarray, n_nodes: int) -> np.ndarray:
    """Cumulative psi weights of each voxel piece: (n, k, M)."""
    n, k1 = t_edges.shape
    safe = np.where(y_half > 0, y_half, 1.0)[:, None]
    lim = np.where(y_half[:, None] > 0, np.clip(t_edges / safe, -1.0, 1.0), 0.0)
    # limits at the term's ends (most voxel edges) have the trivial weights 0 and w
    weights = _rule(n_nodes)[1]
    q = np.where((lim >= 1.0)[:, :, None], weights, 0.0)
    inner = np.abs(lim) < 1.0
    if inner.any():
        s_lim = np.arcsin(lim[inner]) * (2.0 / math.pi)
        q[inner] = _matmul_rows(_legendre_integrals(s_lim, n_nodes).T, _rule(n_nodes)[2])
    return q[:, 1:] - q[:, :-1]


def _segment_geometry(d, n_nodes):
    psi, cos_psi, sin_psi = _psi_nodes(n_nodes)
    y_half = np.sqrt(np.maximum(1.0 - d * d, 0.0))
    yc = y_half[:, None] * cos_psi[None, :]  # Y cos(psi) = sqrt(rho^2 - d^2)
    rho2 = d[:, None] ** 2 + yc * yc
    theta_d = np.arctan2(yc, d[:, None])  # acos(d / rho)
    return y_half, y_half[:, None] * sin_psi[None, :], np.sqrt(rho2), rho2, yc, theta_d


def _corner_geometry(d_a, d_c, n_nodes):
    psi, cos_psi, sin_psi = _psi_nodes(n_nodes)
    y_half = np.sqrt(np.maximum(1.0 - d_a * d_a - d_c * d_c, 0.0))
    yc = y_half[:, None] * cos_psi[None, :]
    rho2 = d_a[:, None] ** 2 + d_c[:, None] ** 2 + yc * yc
    rho = np.sqrt(rho2)
    safe = np.where(rho > 0, rho, 1.0)
    th_lo = np.arcsin(np.clip(d_c[:, None] / safe, 0.0, 1.0))
    th_hi = np.arccos(np.clip(d_a[:, None] / safe, 0.0, 1.0))
    return y_half, y_half[:, None] * sin_psi[None, :], rho, rho2, yc, th_lo, np.maximum(
        th_hi, th_lo)


# --------------------------------------------------------------------------- volumes
def face_volume_correction(faces: np.ndarray, t_edges: np.ndarray, n_nodes: int = 32, *,
                           requests=None) -> np.ndarray:
    """Volume fraction to add to each slab piece for the part inside the bar: (n, k).

    Segment terms in closed form (:func:`_segment_volume`, rounding only); corner terms by
    their closed-form slice areas integrated over psi, where 32 nodes give ~2e-10 (worst of
    2000 random spheres against 256 nodes).
    ``requests``: ``_requests(faces)`` if already at hand (shared with
    :func:`face_correction`).
    """
    n, k1 = t_edges.shape
    full, (s_rows, _, _, s_d, s_coef), cor = _requests(faces) if requests is None else requests
    c_rows, _, _, _, _, c_a, c_c, c_coef = cor
    rows, coef, pieces = [], [], []
    if s_rows.size:
        cum = _segment_volume(s_d, t_edges[s_rows.astype(np.int64)])
        pieces.append(cum[:, 1:] - cum[:, :-1])
        rows.append(s_rows)
        coef.append(s_coef)
    if c_rows.size:
        y_half, _, rho, rho2, yc, lo, hi = _corner_geometry(c_a, c_c, n_nodes)
        area = (rho2 * (0.5 * (hi - lo) - 0.25 * (np.sin(2 * hi) - np.sin(2 * lo)))
                - c_c[:, None] * rho * (np.cos(lo) - np.cos(hi)))
        vals = area * yc * (0.5 * math.pi * _NORM)
        pieces.append(_psi_integrals(y_half, t_edges[c_rows.astype(np.int64)], n_nodes, vals))
        rows.append(c_rows)
        coef.append(c_coef)
    out = full[:, None] * _full_fraction(t_edges)
    if pieces:
        out += _scatter(n, np.concatenate(rows), np.concatenate(coef), np.concatenate(pieces))
    return out


def _segment_volume(d: np.ndarray, t_edges: np.ndarray) -> np.ndarray:
    """Volume fraction of the segment terms {x > d} of the unit ball below each edge: (n, k + 1).

    Closed form of int_{-Y}^{t} A(eta) d eta, A = rho^2 acos(d / rho) - d sqrt(rho^2 - d^2) the
    circular segment of the slice (rho^2 = 1 - eta^2, Y^2 = 1 - d^2), with w = sqrt(Y^2 - t^2):

        V(t) = (t - t^3/3) atan2(w, d) - d (2 + Y^2)/3 atan2(t, w) - 2/3 d t w
               + 2/3 atan2(t d, w),

    every angle as an atan2 of well-scaled arguments (no acos near 1 at the segment's ends).
    V(Y) - V(-Y) is the cap volume pi (1 - d)^2 (2 + d) / 3.
    """
    y2 = np.maximum(1.0 - d * d, 0.0)
    y = np.sqrt(y2)
    v_top = (math.pi / 3.0 - (math.pi / 6.0) * d * (2.0 + y2))[:, None]  # V(Y) = -V(-Y)
    v = np.where(t_edges >= y[:, None], v_top, np.where(t_edges <= -y[:, None], -v_top, 0.0))
    ri, ci = np.nonzero(np.abs(t_edges) < y[:, None])  # edges inside the segment's range
    if ri.size:
        t, dd, yy, yy2 = t_edges[ri, ci], d[ri], y[ri], y2[ri]
        w = np.sqrt(np.maximum((yy - t) * (yy + t), 0.0))
        # acos(d / rho); at d = 0 it is pi/2 also where rho = 0 (atan2(0, 0) would give 0)
        theta = np.where(dd > 0.0, np.arctan2(w, dd), 0.5 * math.pi)
        v[ri, ci] = ((t - t**3 / 3.0) * theta - dd * (2.0 + yy2) / 3.0 * np.arctan2(t, w)
                     - (2.0 / 3.0) * dd * t * w + (2.0 / 3.0) * np.arctan2(t * dd, w))
    return v * _NORM


def _psi_integrals(y_half: np.ndarray, t_edges: np.ndarray, n_nodes: int, vals: np.ndarray
                   ) -> np.ndarray:
    """sum_m dq[:, :, m] vals[:, m] with dq = :func:`_psi_weights`, contracted first: (n, k).

    The interpolant's integral from -1 to each limit is L(limit) . (g vals), with the
    Legendre coefficients g vals of each term computed once (no (n, k + 1, M) weights).
    """
    n, k1 = t_edges.shape
    _, weights, g, _ = _rule(n_nodes)
    safe = np.where(y_half > 0, y_half, 1.0)[:, None]
    lim = np.where(y_half[:, None] > 0, np.clip(t_edges / safe, -1.0, 1.0), 0.0)
    cum = np.zeros((n, k1))
    top = lim >= 1.0
    cum[top] = np.broadcast_to(np.einsum("nm,m->n", vals, weights)[:, None], (n, k1))[top]
    ri, ci = np.nonzero(np.abs(lim) < 1.0)
    if ri.size:
        coef = _matmul_rows(vals, g.T)  # (n, M): Legendre coefficients of the interpolant
        s_lim = np.arcsin(lim[ri, ci]) * (2.0 / math.pi)
        leg = _legendre_integrals(s_lim, n_nodes)  # (M, P)
        cum[ri, ci] = np.einsum("jp,pj->p", leg, coef[ri])
    return cum[:, 1:] - cum[:, :-1]


def _full_fraction(t_edges: np.ndarray) -> np.ndarray:
    """Slab volume fractions of the unit ball between the edges: (n, k)."""
    cap = 0.75 * (t_edges - t_edges**3 / 3.0)
    return cap[:, 1:] - cap[:, :-1]


# --------------------------------------------------------------------------- signals
# Up to this many amplitude nodes the face terms use equispaced (midpoint) nodes in
# s/s_max, whose phasors come from one complex exponential and a recurrence; the
# Lebesgue constant there is < 1e5 (rounding stays below 1e-11). Beyond, Chebyshev.
_EQUISPACED_MAX = 24


@lru_cache(maxsize=64)
def _equispaced_rule(n: int, targets: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Midpoint nodes (2i+1)/n - 1 on [-1, 1] and the folded interpolation matrix."""
    pts = (2 * np.arange(n) + 1) / n - 1.0  # ascending, pts[n-1-i] = -pts[i]
    diff = pts[:, None] - pts[None, :]
    np.fill_diagonal(diff, 1.0)
    bary = 1.0 / np.prod(diff, axis=1)
    tgt = np.asarray(targets)
    d = tgt[:, None] - pts[None, :]
    hit = np.abs(d) < 1e-14
    with np.errstate(divide="ignore", invalid="ignore"):
        c = bary[None, :] / d
        mat = c / c.sum(axis=1, keepdims=True)
    rows = hit.any(axis=1)
    mat[rows] = hit[rows].astype(float)
    half = n // 2
    pos = mat[:, half:]  # the positive nodes, ascending
    neg = mat[:, half - 1::-1]  # neg[:, i] multiplies the value at -pts[half + i]
    fold = np.zeros((2 * half, 2 * tgt.size))
    fold[:half, 0::2] = (pos + neg).T
    fold[half:, 1::2] = (pos - neg).T
    return pts[half:].copy(), fold


def _amplitudes(mags: np.ndarray, n_nodes: int):
    """Amplitudes to evaluate at and the fold back to ``mags`` (None: direct)."""
    s_max = float(mags.max())
    if n_nodes > _EQUISPACED_MAX and _is_arithmetic(mags):
        # Chebyshev nodes would cost a cos/sin per node and amplitude; the equispaced
        # magnitudes themselves cost one product each (and need no interpolation)
        return mags, None
    if n_nodes // 2 < mags.size and s_max > 0:
        rule = _equispaced_rule if n_nodes <= _EQUISPACED_MAX else _sigma_rule
        sig, fold = rule(n_nodes, tuple(mags / s_max))
        return s_max * sig, fold
    return mags, None


def _integrate(re, im, y_half, t_edges, n_nodes, fold, n_mag):
    """psi-node values (real and imaginary parts, (n, M, S) each) -> voxel pieces (n, k, n_mag)."""
    dq = _psi_weights(y_half, t_edges, n_nodes)  # (n, k, M)
    s = re.shape[-1]
    nodes = np.empty(dq.shape[:2] + (2 * s,))
    if fold is None:  # interleaved (Re, Im): the complex layout
        np.matmul(dq, re, out=nodes[..., 0::2])
        np.matmul(dq, im, out=nodes[..., 1::2])
        return nodes.view(np.complex128)
    np.matmul(dq, re, out=nodes[..., :s])
    np.matmul(dq, im, out=nodes[..., s:])
    # one product for all the pieces (not one per term), in single-threaded row blocks
    out = _matmul_rows(nodes.reshape(-1, 2 * s), fold)
    return out.reshape(dq.shape[:2] + (-1,)).view(np.complex128)


def _chord_sum(base, phase, chord, svals):
    """sum over tau of base exp(i s phase) sinc(s chord), amplitude first: (S, n, M).

    base, phase, chord: (n, M, T); svals (S,). With the chord integral written as
    exp(i s phase) sinc(s chord) = [exp(i s (phase + chord)) - exp(i s (phase - chord))]
    / (2 i s chord), each amplitude is one weighted sum of phasors, and for the equispaced
    amplitude nodes one product per node gives the next amplitude (:func:`_chord_sum_split`).
    Rows whose chord phase s_min max|chord| is too small for that difference (b nearly
    normal to the chord, where it would cancel) take the sinc's power series
    (:func:`_chord_sum_series`), or the direct products of :func:`_chord_sum_direct`.
    """
    positive = svals[svals > 0.0]
    if positive.size == 0 or svals.min() < 0.0:
        return _chord_sum_direct(base, phase, chord, svals)
    # the split form's rounding is ~eps / (s max|chord|) of the term (chord = k_t x the chord
    # half-length): below ~2e-13 when s_min max|chord| >= _SPLIT_MIN (3 % of the terms fall back)
    k_eff = np.max(np.abs(chord), axis=(1, 2)) * positive.min()
    ok = k_eff >= _SPLIT_MIN
    # the split form for every row (no copies of the ~97 % that take it); the rest are then
    # replaced: the sinc's series where every chord phase is small, else direct products
    with np.errstate(over="ignore", invalid="ignore"):
        out = _chord_sum_split(base, phase, chord, svals)
    if ok.all():
        return out
    rest = np.flatnonzero(~ok)
    small = np.max(np.abs(chord[rest]), axis=(1, 2)) * svals.max() <= _SERIES_MAX
    if _is_arithmetic(svals) and small.any():
        r = rest[small]
        out[:, r] = _chord_sum_series(base[r], phase[r], chord[r], svals)
        rest = rest[~small]
    if rest.size:
        out[:, rest] = _chord_sum_direct(base[rest], phase[rest], chord[rest], svals)
    return out


# Smallest s_min max|chord| of a term for the split (difference) form of the chord integral.
_SPLIT_MIN = 1e-3


def _chord_sum_split(base, phase, chord, svals):
    """:func:`_chord_sum` for amplitudes >= 0 and chords not too small.

    The 2T node values are laid out node-first, (2T, n M), and weighted once; for equispaced
    amplitudes the next amplitude is one product per node by exp(i (s_1 - s_0) z), otherwise
    one cos/sin evaluation per node and amplitude. s = 0 is the plain sum of ``base``.
    """
    n, m, t = base.shape
    # tau-first (T, n, M) views: no transposes when the terms are laid out so (``*_terms``)
    base_t, phase_t, chord_t = (a.transpose(2, 0, 1) for a in (base, phase, chord))
    z = np.empty((2 * t, n, m))
    weight = np.empty((2 * t, n, m))
    np.add(phase_t, chord_t, out=z[:t])
    np.subtract(phase_t, chord_t, out=z[t:])
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(0.5 * base_t, chord_t, out=weight[:t])
    weight[:t][chord_t == 0.0] = 0.0
    np.negative(weight[:t], out=weight[t:])
    z = z.reshape(2 * t, n * m)
    weight = weight.reshape(2 * t, n * m)
    out = np.empty((svals.size, n * m), dtype=np.complex128)
    arithmetic = _is_arithmetic(svals)
    e = np.empty(z.shape, dtype=np.complex128)
    ratio = e
    for j in range(svals.size):
        if j and arithmetic:
            e *= ratio
        else:
            _expi(svals[j] * z, e)
            if arithmetic:
                step = svals[1] - svals[0]
                if abs(step - 2.0 * svals[0]) <= 1e-12 * step:  # midpoints: e^2
                    ratio = e * e
                else:
                    ratio = _expi(step * z, np.empty(z.shape, dtype=np.complex128))
            e *= weight
        e.sum(axis=0, out=out[j])
    zero = svals == 0.0
    out *= (-1j / np.where(zero, 1.0, svals))[:, None]
    if zero.any():
        out[zero] = np.ascontiguousarray(base).sum(axis=-1).reshape(n * m)
    return out.reshape(svals.size, n, m)


# Taylor coefficients of sin; below |x| = 1 the series (and cos from it) is cheaper than
# numpy's cos and sin (~8 against ~25 ns a value on this kind of machine) and as accurate.
_SIN_SERIES = tuple((-1.0) ** k / math.factorial(2 * k + 1) for k in range(12))


def _expi(x: np.ndarray, out: np.ndarray) -> np.ndarray:
    """exp(i x) into the complex ``out`` (same shape as the real ``x``); returns ``out``.

    For max |x| <= 1, sin x by its Taylor series in x^2 (Horner) to the first term below
    2e-17 (x^(2K+1) / (2K+1)!, K <= 10) and cos x = sqrt(1 - sin^2 x) (positive there, and no
    cancellation: cos^2 >= 0.29); else numpy's cos and sin.
    """
    x_max = float(np.max(np.abs(x))) if x.size else 0.0
    if not x_max <= 1.0:
        np.cos(x, out=out.real)
        np.sin(x, out=out.imag)
        return out
    k = 1
    while k < 10 and x_max ** (2 * k + 1) / math.factorial(2 * k + 1) >= 2e-17:
        k += 1
    x2 = x * x
    sn = np.empty(x.shape)
    sn.fill(_SIN_SERIES[k])
    for j in range(k - 1, -1, -1):
        sn *= x2
        sn += _SIN_SERIES[j]
    sn *= x
    out.imag = sn
    np.multiply(sn, sn, out=x2)
    np.subtract(1.0, x2, out=x2)
    np.sqrt(x2, out=out.real)
    return out


# Largest chord phase s |chord| of the sinc series; 8 terms leave < 1e-19 there.
_SERIES_MAX = 0.5
_SINC_SERIES = tuple((-1.0) ** p / math.factorial(2 * p + 1) for p in range(8))


def _chord_sum_series(base, phase, chord, svals):
    """:func:`_chord_sum` for equispaced amplitudes and chord phases s |chord| <= 0.5."""
    n, m, t = base.shape
    z = phase.transpose(2, 0, 1).reshape(t, n * m)
    w = base.transpose(2, 0, 1).reshape(t, n * m)
    k2 = (chord * chord).transpose(2, 0, 1).reshape(t, n * m)
    e = np.exp((1j * svals[0]) * z)
    ratio = np.exp((1j * (svals[1] - svals[0])) * z) if svals.size > 1 else e
    out = np.empty((svals.size, n * m), dtype=np.complex128)
    for j in range(svals.size):
        if j:
            e *= ratio
        x2 = (svals[j] * svals[j]) * k2
        sinc = np.full(x2.shape, _SINC_SERIES[-1])
        for c in _SINC_SERIES[-2::-1]:  # Horner in x^2
            sinc *= x2
            sinc += c
        sinc *= w
        (e * sinc).sum(axis=0, out=out[j])
    return out.reshape(svals.size, n, m)


def _chord_sum_direct(base, phase, chord, svals):
    """:func:`_chord_sum` by products of phasors and sincs (any amplitudes, any chord)."""
    base, phase, chord = (np.ascontiguousarray(a) for a in (base, phase, chord))
    e = phasors(phase, svals, mags_first=True)  # (S, n, M, T)
    arg = svals[:, None, None, None] * chord
    sinc = np.divide(phasors(chord, svals, mags_first=True).imag, arg, out=np.ones_like(arg),
                     where=arg != 0.0)
    sinc *= base
    e *= sinc
    return e.sum(axis=-1)


def _segment_terms(b_q, k_n, k_t, d, n_nodes, n_tau):
    """Node values of segment terms: base, phase, chord (T, n, M), Y, and the phase shift.

    The segment beyond n.r = d (0 <= d < 1, unit ball); b_q, k_n, k_t: b R along e_q, along
    n and along the face line (unit amplitude). The node values are laid out tau-first, as
    the chord sums use them (:func:`_chord_sum_split`); the shift (n,) multiplies the
    amplitude in the phasor applied after the psi integral (phases are taken about the
    segment's middle).
    """
    tau, w_tau = _unit_rule(n_tau)
    w_tau = w_tau[:, None, None]
    y_half, eta, rho, _, yc, theta_d = _segment_geometry(d, n_nodes)
    x_c = 0.5 * (1.0 + d)  # phases about the segment's middle: smaller amplitude bandwidth
    # rho exp(i theta) at theta = theta_d tau: the lower half of the symmetric tau nodes by the
    # series (theta <= pi/4), the upper half theta_d (1 - tau) by rotating their conjugates by
    # rho exp(i theta_d) = d + i Y cos(psi)
    h = (n_tau + 1) // 2
    low = _expi(theta_d[None] * tau[:h, None, None], np.empty((h,) + rho.shape, np.complex128))
    x = np.empty((n_tau,) + rho.shape)
    c = np.empty((n_tau,) + rho.shape)  # chord half-length
    np.multiply(rho[None], low.real, out=x[:h])
    np.multiply(rho[None], low.imag, out=c[:h])
    up = low[n_tau - h - 1::-1] if n_tau > h else low[:0]
    x[h:] = d[None, :, None] * up.real + yc[None] * up.imag
    c[h:] = yc[None] * up.real - d[None, :, None] * up.imag
    x -= x_c[None, :, None]
    # 2c (chord) * c dtheta (dx) * theta_d w_tau * Y cos(psi) * pi/2 / (4 pi / 3)
    base = (2.0 * c * c) * (theta_d * yc * (0.5 * math.pi * _NORM))[None] * w_tau
    phase = b_q[None, :, None] * eta[None] + k_n[None, :, None] * x
    return base, phase, k_t[None, :, None] * c, y_half, k_n * x_c


def _corner_terms(b_q, k_a, k_c, d_a, d_c, n_nodes, n_tau):
    """:func:`_segment_terms` of corners {a > d_a, c > d_c} (d_a, d_c >= 0, d_a^2 + d_c^2 < 1)."""
    tau, w_tau = _unit_rule(n_tau)
    w_tau = w_tau[:, None, None]
    y_half, eta, rho, _, yc, th_lo, th_hi = _corner_geometry(d_a, d_c, n_nodes)
    span = th_hi - th_lo
    # phases about the middle of the corner's bounding box
    a_c = 0.5 * (d_a + np.sqrt(np.maximum(1.0 - d_c * d_c, 0.0)))
    c_c = 0.5 * (d_c + np.sqrt(np.maximum(1.0 - d_a * d_a, 0.0)))
    # rho exp(i theta), theta = th_lo + span tau, as for the segments: the lower half of the
    # tau nodes rotates rho exp(i th_lo) = sqrt(d_a^2 + Y^2 cos^2) + i d_c by exp(i span tau)
    # (series), the upper half rho exp(i th_hi) = d_a + i sqrt(d_c^2 + Y^2 cos^2) back by the same
    h = (n_tau + 1) // 2
    rot = _expi(span[None] * tau[:h, None, None], np.empty((h,) + rho.shape, np.complex128))
    da, dc = d_a[:, None], d_c[:, None]
    lo_x, hi_y = np.sqrt(da * da + yc * yc), np.sqrt(dc * dc + yc * yc)
    a = np.empty((n_tau,) + rho.shape)
    top = np.empty((n_tau,) + rho.shape)
    a[:h] = lo_x[None] * rot.real - dc[None] * rot.imag
    top[:h] = lo_x[None] * rot.imag + dc[None] * rot.real
    up = rot[n_tau - h - 1::-1] if n_tau > h else rot[:0]
    a[h:] = da[None] * up.real + hi_y[None] * up.imag
    top[h:] = hi_y[None] * up.real - da[None] * up.imag
    a -= a_c[None, :, None]
    height = np.maximum(top - d_c[None, :, None], 0.0)  # c from d_c to the circle
    mid = 0.5 * (top + d_c[None, :, None])
    # height * (rho sin theta dtheta) * span w_tau * Y cos(psi) * pi/2 / (4 pi / 3)
    base = height * top * (span * yc * (0.5 * math.pi * _NORM))[None] * w_tau
    phase = (b_q[None, :, None] * eta[None] + k_a[None, :, None] * a
             + k_c[None, :, None] * (mid - c_c[None, :, None]))
    return base, phase, 0.5 * k_c[None, :, None] * height, y_half, k_a * a_c + k_c * c_c


def _terms_pieces(parts, t_edges, mags, n_nodes, n_sigma):
    """Voxel pieces (n, k, n_mag) of face terms of one (psi, amplitude) node-count group.

    ``parts``: (maker, arguments, n_tau) triples, ``maker`` one of :func:`_segment_terms` and
    :func:`_corner_terms`, ``arguments`` its per-term arrays and ``n_tau`` their node count
    across the chords; the rows of the result follow the parts. Node values are made and
    summed over the chords in row blocks whose work arrays stay in cache
    (:data:`_CHORD_BLOCK`); psi weights and the amplitude fold are done for all the terms at
    once.
    """
    svals, fold = _amplitudes(mags, n_sigma)
    m = n_nodes
    n = sum(args[0].size for _, args, _ in parts)
    re, im = np.empty((n, m, svals.size)), np.empty((n, m, svals.size))  # psi-node values
    y_half, shift = np.empty(n), np.empty(n)
    row = 0
    for maker, args, n_tau in parts:
        step = max(16, _CHORD_BLOCK // (m * n_tau * svals.size))
        for lo in range(0, args[0].size, step):
            terms = maker(*(a[lo:lo + step] for a in args), n_nodes, n_tau)
            base, phase, chord = (a.transpose(1, 2, 0) for a in terms[:3])  # (n, M, T)
            sl = slice(row, row + base.shape[0])
            values = _chord_sum(base, phase, chord, svals).transpose(1, 2, 0)  # (n, M, S)
            re[sl], im[sl] = values.real, values.imag
            y_half[sl], shift[sl] = terms[3:]
            row = sl.stop
    out = _integrate(re, im, y_half, t_edges, n_nodes, fold, mags.size)
    arg = np.multiply.outer(shift, mags)  # exp(i arg) by cos and sin: cheaper than complex exp
    rot = np.empty(arg.shape, dtype=np.complex128)
    np.cos(arg, out=rot.real)
    np.sin(arg, out=rot.imag)
    out *= rot[:, None, :]
    return out


# Node values x amplitudes (rows x M x T x S) of one block of face terms: the block's node
# values and phasor work arrays, (T, rows, M) and (2T, rows M), then stay in cache.
_CHORD_BLOCK = 400_000


def face_correction(b_q, b_x, b_z, faces, t_edges, full, mags, n_nodes=None,
                    tol: float = 1e-8, *, requests=None) -> np.ndarray:
    """Correction turning full-slice voxel pieces into pieces inside the bar.

    Parameters
    ----------
    b_q, b_x, b_z : ndarray, shape (n,)
        b R along e_q, e_x, e_z at unit amplitude.
    faces : ndarray, shape (4, n)
        Outward distances of the faces +x, -x, +z, -z from the sphere centre in units of
        R (the outside of face f is n_f.r > d_f, n_f = +e_x, -e_x, +e_z, -e_z).
    t_edges : ndarray, shape (n, k + 1)
        Voxel limits along e_q in units of R.
    full : ndarray, complex, shape (n, k, n_mag)
        The full-slice pieces (ball-slab integrals) of the same spheres.
    mags : ndarray, shape (n_mag,)
        Amplitude magnitudes multiplying b.
    n_nodes : int or tuple of 3 ints, optional
        Even Gauss-Legendre node count in psi and amplitude for every term (and
        ``max(4, n_nodes // 4 + 2)`` across the chords), or the three counts (psi, chord
        position tau, amplitude); default per term from its own phase bandwidth
        (:func:`_node_counts`).
    tol : float
        Target of the automatic node counts (absolute, units of one sphere).
    requests : tuple, optional
        ``_requests(faces)`` if already at hand (shared with :func:`face_volume_correction`).

    Returns
    -------
    ndarray, complex, shape (n, k, n_mag)
        Add to ``full`` for the pieces of ball ∩ slab ∩ bar.

    Notes
    -----
    Terms (segments and corners of all the spheres) are grouped by their node counts; each
    group is one vectorised evaluation (no loop over spheres or faces), with only the chord
    sums in cache-sized row blocks.
    """
    n = faces.shape[1]
    full_coef, (s_rows, s_f, s_sign, s_d, s_coef), cor = (_requests(faces) if requests is None
                                                          else requests)
    out = full_coef[:, None, None] * full
    s_max = float(np.max(mags)) if mags.size else 0.0
    # (k_n, k_t) of each face: normals +x, -x, +z, -z; the tangent is the other axis
    k_norm = np.stack([b_x, -b_x, b_z, -b_z])
    k_tan = np.stack([b_z, b_z, b_x, b_x])
    r = s_rows.astype(np.int64)
    f = s_f.astype(np.int64)
    kn, kt = s_sign * k_norm[f, r], k_tan[f, r]
    y = np.sqrt(np.maximum(1.0 - s_d * s_d, 0.0))
    # phase half-ranges over each term's region along eta, the normal and the face line
    s_q = np.stack([np.abs(b_q[r]) * y, np.abs(kn) * 0.5 * (1.0 - s_d), np.abs(kt) * y]) * s_max
    c_rows, c_f, c_g, c_sf, c_sg, c_a, c_c, c_coef = cor
    rc = c_rows.astype(np.int64)
    fc, gc = c_f.astype(np.int64), c_g.astype(np.int64)
    ka, kc = c_sf * k_norm[fc, rc], c_sg * k_norm[gc, rc]
    y = np.sqrt(np.maximum(1.0 - c_a * c_a - c_c * c_c, 0.0))
    c_q = np.stack([np.abs(b_q[rc]) * y, np.abs(ka) * 0.5 * (np.sqrt(1.0 - c_c * c_c) - c_a),
                    np.abs(kc) * 0.5 * (np.sqrt(1.0 - c_a * c_a) - c_c)]) * s_max
    s_counts = _node_counts(s_q, n_nodes, tol, "seg")
    c_counts = _node_counts(c_q, n_nodes, tol, "cor")
    # groups of equal psi and amplitude counts (psi weights and amplitude fold shared), in
    # runs of equal tau counts (chord sums)
    s_key, c_key = s_counts[0] * 1000 + s_counts[2], c_counts[0] * 1000 + c_counts[2]
    t_rows, t_coef, t_vals = [], [], []  # every term's pieces, scattered once at the end
    for key in np.unique(np.concatenate([s_key, c_key])):
        m_p, m_s = int(key // 1000), int(key % 1000)
        i = np.flatnonzero(s_key == key)
        i = i[np.argsort(s_counts[1][i], kind="stable")]
        j = np.flatnonzero(c_key == key)
        j = j[np.argsort(c_counts[1][j], kind="stable")]
        parts = []
        for sel, tau, maker, args in ((i, s_counts[1], _segment_terms, (b_q[r], kn, kt, s_d)),
                                      (j, c_counts[1], _corner_terms,
                                       (b_q[rc], ka, kc, c_a, c_c))):
            if sel.size == 0:
                continue
            taus = tau[sel]
            cuts = np.flatnonzero(np.diff(taus)) + 1
            for run in np.split(np.arange(sel.size), cuts):
                pick = sel[run]
                parts.append((maker, tuple(a[pick] for a in args), int(taus[run[0]])))
        rows = np.concatenate([r[i], rc[j]])
        t_vals.append(_terms_pieces(parts, t_edges[rows], mags, m_p, m_s))
        t_rows.append(rows)
        t_coef.append(np.concatenate([s_coef[i], c_coef[j]]))
    if t_vals:
        out += _scatter(n, np.concatenate(t_rows), np.concatenate(t_coef),
                        np.concatenate(t_vals))
    return out


def _node_counts(q: np.ndarray, n_nodes, tol: float, kind: str = "seg"):
    """Psi, tau and amplitude node counts of each term: (m_psi, m_tau, m_sigma), int arrays.

    ``q`` (3, n): phase half-ranges (times the largest amplitude) along eta, the normal
    and the face line (segments) or the second normal (corners); ``kind``: "seg" or "cor".

    All three follow need = reach + 3.2 sqrt(reach) + 9 + (log10(1/tol) - 10), reach the sum
    of ``q`` (the slab rule of :func:`~granmri_core.simulation.sphere.nodes_for`); psi at
    least :data:`_GEOMETRY_NODES`, tau ``m_psi // 4 + 2``. Segments take
    :data:`_SEGMENT_SIGMA_OFFSET` fewer amplitude nodes: each direction alone (the others at 96
    psi, 48 tau, 96 amplitude nodes; 400 random segments, |b| R <= 8, tol 1e-8), their
    amplitude error is 1.4e-8 worst and 2e-11 median there, against 6.5e-8 median for psi;
    corners keep the full count (their amplitude error is already the largest part of their
    worst case).
    """
    reach = q.sum(axis=0)
    if isinstance(n_nodes, tuple):
        return tuple(np.full(reach.size, int(v), dtype=np.int64) for v in n_nodes)
    if n_nodes is not None:
        full = np.full(reach.size, int(n_nodes), dtype=np.int64)
        return full, np.maximum(4, full // 4 + 2), full
    need = reach + 3.2 * np.sqrt(reach) + 9.0 + (math.log10(1.0 / tol) - 10.0)
    sig_need = need - _SEGMENT_SIGMA_OFFSET if kind == "seg" else need
    m_sig = face_nodes(np.maximum(sig_need, 8)).astype(np.int64)
    m_psi = face_nodes(np.maximum(need, _GEOMETRY_NODES)).astype(np.int64)
    return m_psi, np.maximum(4, m_psi // 4 + 2), m_sig


#: Fewest psi nodes of a face term: the slice geometry alone needs them (b = 0).
_GEOMETRY_NODES = 14
#: Amplitude nodes fewer than ``need`` for segment terms (:func:`_node_counts`).
_SEGMENT_SIGMA_OFFSET = 3.0


