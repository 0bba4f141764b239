"""Region of interest, local encoding frames and voxels (shared by simulate and average).

The MRI experiment encodes velocity along a fixed lab axis and resolves the
signal along a perpendicular axis. In a Couette cell the paper selects a
1 mm x 1 mm bar across the gap where the wall velocity is along the encoding
axis, on both sides of the cell, and folds both sides onto the distance from
the inner wall. Here every particle-sample is carried by a *proper rotation
about the cell axis* into one canonical frame:

- encoding axis  x  = the azimuthal direction e_theta (counter-clockwise seen from +z),
- profile axis   q  = distance from the inner wall (radial),
- z                 = the cell axis.

The canonical bar sits at azimuth -90 deg, i.e. lab point (0, -r, z), where
e_theta = +x and e_r = -y. Because the map is a rotation, angular velocities
transform as vectors and the sense of the wall velocity is kept: an inner wall
turning counter-clockwise moves along +x in the canonical frame on both sides.

ROI kinds
---------
``paper``
    The two 1 mm x 1 mm bars (|x| <= w/2, |z - z_c| <= h/2); side chosen by the
    particle's end position; rotation by 0 or pi.
``annulus``
    Every particle, rotated by its own end azimuth onto the bar (statistically
    equivalent by the cell's symmetry; ~50x the particles). Its voxels are
    cylindrical shells; the profile coordinate is r - R_i.
``box``
    ``geometry = "box"``: the whole box, no rotation, q = y - box_min[1].

Volume fractions
----------------
:func:`voxel_overlaps` gives sphere-slab fractions along q (closed form). :func:`roi_overlaps`
gives the fraction of each sphere in each voxel of the ROI itself: sphere-box for the paper
bar (its x and z faces included), sphere-shell for annulus voxels, sphere-slab for a box.
The sphere-box volumes (:mod:`~granmri_core.geometry.volume`) are 1D integrals of closed-form
section areas by adaptive Gauss-Kronrod, exact to :data:`QUADRATURE_TOL`; the sphere-shell
volumes are closed form (complete elliptic integrals), exact to a few ulp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._validate import choice, number
from ..errors import InputError
from ..formats.hdf5 import Geometry
from ..units import MM
from .volume import (
    QUADRATURE_TOL,
    _cut_cylinder_volume,
    cylinder_volume,
    disk_rectangle_area,
    prism_slices,
    sphere_box_volume_fraction,
    sphere_shell_volume_fraction,
)

__all__ = [
    "ROI_KINDS",
    "DEFAULT_VOXEL_SIZE",
    "ROI",
    "make_roi",
    "particle_z_range",
    "frame_angles",
    "rotate_about_z",
    "profile_coordinate",
    "slab_volume_fraction",
    "voxel_overlaps",
    "QUADRATURE_TOL",
    "disk_rectangle_area",
    "sphere_box_volume_fraction",
    "sphere_shell_volume_fraction",
    "roi_overlaps",
    "voxel_volumes",
]

ROI_KINDS = ("paper", "annulus", "box")
#: The experiment's pixel, 127 um.
DEFAULT_VOXEL_SIZE = 127e-6


@dataclass(frozen=True)
class ROI:
    """A region of interest with its voxels along the profile axis q.

    Attributes
    ----------
    kind : {"paper", "annulus", "box"}
    geometry : Geometry
    edges : ndarray, shape (n_voxel + 1,)
        Voxel edges along q, m (q = 0 at the inner wall or at ``box_min[1]``).
    bar_width, bar_height : float
        Paper bar extent along x and z, m (``paper`` only).
    z_center : float
        Bar centre along z, m (``paper`` only).
    """

    kind: str
    geometry: Geometry
    edges: np.ndarray
    bar_width: float = MM
    bar_height: float = MM
    z_center: float = 0.0

    @property
    def n_voxel(self) -> int:
        return self.edges.size - 1

    @property
    def voxel_size(self) -> float:
        return float(self.edges[1] - self.edges[0])

    @property
    def centres(self) -> np.ndarray:
        """Voxel centres along q, m, shape (n_voxel,)."""
        return 0.5 * (self.edges[1:] + self.edges[:-1])

    def describe(self) -> dict:
        """Settings to record in outputs."""
        out = {"roi": self.kind, "voxel_size_m": self.voxel_size, "n_voxel": self.n_voxel}
        if self.kind == "paper":
            out.update(bar_width_m=self.bar_width, bar_height_m=self.bar_height,
                       bar_z_center_m=self.z_center)
        return out


def make_roi(geometry: Geometry, kind: str | None = None, voxel_size: float = DEFAULT_VOXEL_SIZE,
             *, bar_width: float = MM, bar_height: float = MM,
             z_center: float | None = None, z_range: tuple[float, float] | None = None) -> ROI:
    """Build the ROI and its voxel edges.

    Parameters
    ----------
    geometry : Geometry
    kind : {"paper", "annulus", "box"}, optional
        Default ``"paper"`` for a Couette cell, ``"box"`` for a box.
    voxel_size : float
        Voxel size along q, m (default 127 um). The last voxel is cut at the wall.
    z_center : float, optional
        Bar centre along z for ``paper``; default the middle of ``z_range``.
    z_range : (float, float), optional
        Extent of the particles along z (used for the default ``z_center``).
    """
    kind = kind or ("paper" if geometry.kind == "couette" else "box")
    choice("roi", kind, ROI_KINDS)
    if (geometry.kind == "box") != (kind == "box"):
        raise InputError("roi", kind,
                         "'box' for a box geometry, 'paper' or 'annulus' for a Couette cell")
    voxel_size = number("voxel_size", voxel_size, positive=True,
                        expected="a positive voxel size in m")
    if geometry.kind == "couette":
        extent = geometry.outer_radius - geometry.inner_radius
    else:
        extent = geometry.box_max[1] - geometry.box_min[1]
    n_voxel = max(1, math.ceil(extent / voxel_size - 1e-9))
    if n_voxel > 100_000:
        raise InputError("voxel_size", voxel_size, f"at most 100000 voxels across {extent:g} m")
    edges = np.minimum(np.arange(n_voxel + 1) * voxel_size, extent)
    for name, value in (("bar_width", bar_width), ("bar_height", bar_height)):
        number(name, value, positive=True, expected="a positive length in m")
    if z_center is None:
        z_center = 0.5 * (z_range[0] + z_range[1]) if z_range is not None else 0.0
    return ROI(kind, geometry, edges, float(bar_width), float(bar_height), float(z_center))


def particle_z_range(position: np.ndarray) -> tuple[float, float]:
    """Extent of the particle centres along z over all samples and frames, m.

    The one definition of the default paper-bar centre (its middle), shared by simulate
    and average (in memory and chunked: the extent of the chunks' extents).

    Parameters
    ----------
    position : ndarray, shape (..., 3)
        Lab positions, m.
    """
    z = np.asarray(position)[..., 2]
    return float(z.min()), float(z.max())


def frame_angles(end_position: np.ndarray, roi: ROI) -> np.ndarray:
    """Rotation angle about z carrying each particle into the canonical frame.

    Parameters
    ----------
    end_position : ndarray, shape (..., 3)
        Lab positions at the end of the encoding window (binning positions), m.

    Returns
    -------
    ndarray, shape (...)
        Angles beta, rad; apply with :func:`rotate_about_z`.
    """
    x, y = end_position[..., 0], end_position[..., 1]
    if roi.kind == "box":
        return np.zeros(x.shape)
    if roi.kind == "paper":
        return np.where(y > 0.0, math.pi, 0.0)
    return -0.5 * math.pi - np.arctan2(y, x)


def rotate_about_z(vectors: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """Rotate 3-vectors about z by ``beta`` (broadcast over leading axes).

    Parameters
    ----------
    vectors : ndarray, shape (..., 3)
    beta : ndarray, broadcastable to ``vectors.shape[:-1]``
    """
    c, s = np.cos(beta), np.sin(beta)
    out = np.empty(np.broadcast_shapes(vectors.shape, np.shape(beta) + (3,)))
    out[..., 0] = c * vectors[..., 0] - s * vectors[..., 1]
    out[..., 1] = s * vectors[..., 0] + c * vectors[..., 1]
    out[..., 2] = vectors[..., 2]
    return out


def profile_coordinate(local_position: np.ndarray, roi: ROI) -> np.ndarray:
    """Profile coordinate q of positions already in the canonical frame, m.

    ``paper``: q = -y - R_i (distance from the inner wall along the bar);
    ``annulus``: q = r - R_i (cylindrical; equals -y - R_i on the bar line);
    ``box``: q = y - box_min[1].
    """
    g = roi.geometry
    if roi.kind == "box":
        return local_position[..., 1] - g.box_min[1]
    if roi.kind == "annulus":
        return np.hypot(local_position[..., 0], local_position[..., 1]) - g.inner_radius
    return -local_position[..., 1] - g.inner_radius


def _cap_volume(eta: np.ndarray, radius: np.ndarray) -> np.ndarray:
    """Volume of a sphere below the plane at signed distance eta from its centre."""
    e = np.clip(eta, -radius, radius)
    return math.pi * (radius**2 * e - e**3 / 3.0) + (2.0 / 3.0) * math.pi * radius**3


def slab_volume_fraction(centre, radius, lo, hi) -> np.ndarray:
    """Fraction of a sphere's volume between two parallel planes (exact).

    Parameters
    ----------
    centre, radius, lo, hi : array_like (broadcast)
        Sphere centre and plane positions along the slab normal, and radius, m.

    Notes
    -----
    The sphere-slab volume is pi [R^2 eta - eta^3/3] between the limits, with
    eta measured from the centre (SPEC section 5).
    """
    centre = np.asarray(centre, dtype=np.float64)
    radius = np.asarray(radius, dtype=np.float64)
    upper = _cap_volume(np.asarray(hi) - centre, radius)
    lower = _cap_volume(np.asarray(lo) - centre, radius)
    return np.maximum(upper - lower, 0.0) / ((4.0 / 3.0) * math.pi * radius**3)


def voxel_overlaps(q_centre: np.ndarray, radius: np.ndarray, edges: np.ndarray,
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Voxels each sphere overlaps along q, with exact slab volume fractions.

    Parameters
    ----------
    q_centre, radius : ndarray, shape (n,)
        Sphere centres along q and radii, m.
    edges : ndarray, shape (n_voxel + 1,)

    Returns
    -------
    index : ndarray of int, shape (n, k)
        Voxel indices (clipped into range; check ``fraction > 0``).
    fraction : ndarray, shape (n, k)
        Volume fraction of each sphere in each of its k candidate voxels;
        zero where the candidate voxel lies outside the grid or the sphere.
        Rows sum to the fraction of the sphere inside [edges[0], edges[-1]].
    """
    q_centre = np.asarray(q_centre, dtype=np.float64)
    radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), q_centre.shape)
    n_voxel = edges.size - 1
    width = float(edges[1] - edges[0])
    k = int(math.ceil(2.0 * float(radius.max(initial=0.0)) / width)) + 1
    first = np.floor((q_centre - radius - edges[0]) / width).astype(np.int64)
    index = first[:, None] + np.arange(k)[None, :]
    valid = (index >= 0) & (index < n_voxel)
    clipped = np.clip(index, 0, n_voxel - 1)
    frac = slab_volume_fraction(q_centre[:, None], radius[:, None],
                                edges[clipped], edges[clipped + 1])
    return clipped, np.where(valid, frac, 0.0)


# --------------------------------------------------------------------------- ROI voxels
# spheres per block of roi_overlaps (bounds the quadrature's temporaries to ~100 MB)
_ROI_BLOCK = 4096
# spheres per block of the annulus fractions (closed form: ~1 kB of temporaries per sphere)
_ANNULUS_BLOCK = 65536


def roi_overlaps(local_position: np.ndarray, radius: np.ndarray, roi: ROI, *,
                 tol: float = QUADRATURE_TOL, shell_method: str = "closed",
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Voxels each sphere overlaps and the exact fraction of its volume in each.

    Unlike :func:`voxel_overlaps` (slabs along q only), the voxel here is the ROI's own:
    ``paper`` a box (bar width x bar height x voxel size; sphere-box volumes), ``annulus`` a
    full-height cylindrical shell (sphere-shell volumes), ``box`` a slab across the whole box
    (sphere-slab, closed form).

    Parameters
    ----------
    local_position : ndarray, shape (n, 3)
        Sphere centres already in the canonical frame (see :func:`frame_angles`), m.
    radius : ndarray, shape (n,) or scalar
        Radii, m.
    roi : ROI
    tol : float
        Absolute error target of each fraction (``paper`` quadrature; ``box`` and ``annulus``
        are closed form unless ``shell_method="quadrature"``).
    shell_method : {"closed", "quadrature"}
        ``annulus`` sphere-cylinder volumes (:func:`~granmri_core.geometry.volume.cylinder_volume`);
        ``"quadrature"`` is the previous method, kept as a reference.

    Returns
    -------
    index : ndarray of int, shape (n, k)
        Candidate voxel indices (clipped into range; check ``fraction > 0``).
    fraction : ndarray, shape (n, k)
        Volume fraction of each sphere in each candidate voxel, zero outside the grid.
        Rows sum to the fraction of the sphere inside the ROI.
    """
    pos = np.atleast_2d(np.asarray(local_position, dtype=np.float64))
    n = pos.shape[0]
    radius = np.ascontiguousarray(np.broadcast_to(np.asarray(radius, dtype=np.float64), (n,)))
    q = profile_coordinate(pos, roi)
    if roi.kind == "box":
        return voxel_overlaps(q, radius, roi.edges)
    edges = roi.edges
    n_voxel = roi.n_voxel
    width = float(edges[1] - edges[0])
    k = int(math.ceil(2.0 * float(radius.max(initial=0.0)) / width)) + 1
    first = np.floor((q - radius - edges[0]) / width).astype(np.int64)
    index = first[:, None] + np.arange(k)[None, :]
    valid = (index >= 0) & (index < n_voxel)
    fraction = np.zeros((n, k))
    reach = (q + radius > edges[0]) & (q - radius < edges[-1])
    if roi.kind == "paper":
        hx, hz = 0.5 * roi.bar_width, 0.5 * roi.bar_height
        reach &= np.abs(pos[:, 0]) < hx + radius
        reach &= np.abs(pos[:, 2] - roi.z_center) < hz + radius
    cand = np.flatnonzero(reach)
    if roi.kind == "annulus":
        _annulus_fractions(pos, radius, first, cand, roi, k, fraction, tol, shell_method)
        return np.clip(index, 0, n_voxel - 1), np.where(valid, fraction, 0.0)
    edge_at = edges[np.clip(index[cand][:, :, None] + np.array([0, 1]), 0, n_voxel)]  # (m, k, 2)
    for s in range(0, cand.size, _ROI_BLOCK):
        b = cand[s:s + _ROI_BLOCK]
        e = edge_at[s:s + _ROI_BLOCK]
        r, qc = radius[b], q[b]
        cuts = np.concatenate([e[:, :, 0], e[:, -1:, 1]], axis=1) - qc[:, None]
        row, z_mid, vol = prism_slices(pos[b, 0], pos[b, 2], r, -hx, hx, roi.z_center - hz,
                                       roi.z_center + hz, cuts, tol)
        where = qc[row] + z_mid
        vox = np.searchsorted(edges, where, side="right") - 1
        inside = (vox >= 0) & (vox < n_voxel)
        slot = vox - first[b][row]
        inside &= (slot >= 0) & (slot < k)
        frac = np.zeros((b.size, k))
        np.add.at(frac, (row[inside], slot[inside]),
                  vol[inside] / ((4.0 / 3.0) * math.pi * r[row[inside]] ** 3))
        fraction[b] = np.clip(frac, 0.0, 1.0)
    return np.clip(index, 0, n_voxel - 1), np.where(valid, fraction, 0.0)


def _annulus_fractions(pos, radius, first, cand, roi, k, fraction, tol, shell_method):
    """Fill ``fraction[cand]`` with sphere-shell fractions: differences of the volume inside
    consecutive edge cylinders (closed form; only the cylinders cutting a sphere cost)."""
    n_voxel = roi.n_voxel
    inner = roi.geometry.inner_radius
    slots = np.arange(k + 1)
    for s in range(0, cand.size, _ANNULUS_BLOCK):
        b = cand[s:s + _ANNULUS_BLOCK]
        d = np.hypot(pos[b, 0], pos[b, 1])
        r = radius[b]
        radii = inner + roi.edges[np.clip(first[b, None] + slots, 0, n_voxel)]  # (m, k + 1)
        inside = (radii >= (d + r)[:, None]).astype(np.float64)
        rows, cols = np.nonzero(np.abs(radii - d[:, None]) < r[:, None])
        if rows.size:
            rr, dd, cc = r[rows], d[rows], radii[rows, cols]
            if shell_method == "closed" and np.all(cc > 0.0):  # all cut: skip the dispatch
                vol = _cut_cylinder_volume(dd, rr, cc, tol)
            else:
                vol = cylinder_volume(dd, rr, cc, tol, method=shell_method)
            inside[rows, cols] = vol / ((4.0 / 3.0) * math.pi * rr**3)
        fraction[b] = np.clip(np.diff(inside, axis=1), 0.0, 1.0)


def voxel_volumes(roi: ROI, height: float | None = None) -> np.ndarray:
    """Volume of each voxel of ``roi``, m^3, shape (n_voxel,).

    ``paper``: two bars (one each side of the cell) of bar width x bar height x voxel
    thickness; ``box``: the box's x and z extents x
    thickness; ``annulus``: shell cross-section x ``height`` (the extent of the bed along z,
    required).
    """
    dq = np.diff(roi.edges)
    g = roi.geometry
    if roi.kind == "paper":
        return 2.0 * roi.bar_width * roi.bar_height * dq
    if roi.kind == "box":
        return (g.box_max[0] - g.box_min[0]) * (g.box_max[2] - g.box_min[2]) * dq
    number("height", height, positive=True,
           expected="the bed height along z in m (annulus voxel volume)")
    r = g.inner_radius + roi.edges
    return math.pi * (r[1:] ** 2 - r[:-1] ** 2) * height
