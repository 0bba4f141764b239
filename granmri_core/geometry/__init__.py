"""Geometry: regions of interest, encoding frames and exact sphere volume fractions.

- :mod:`.roi` - :class:`ROI` (paper bar, annulus, box), frames, voxel overlaps.
- :mod:`.volume` - exact sphere-box and sphere-shell volumes.
"""

from .roi import DEFAULT_VOXEL_SIZE, ROI, ROI_KINDS, make_roi

__all__ = ["DEFAULT_VOXEL_SIZE", "ROI", "ROI_KINDS", "make_roi"]
