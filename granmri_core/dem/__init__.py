"""DEM data: dump import and direct averages per voxel.

- :mod:`.dump_reader` - LAMMPS/LIGGGHTS text dump frames.
- :mod:`.dump` - dumps to trajectory files (windows of frames).
- :mod:`.average` - volume-fraction-weighted direct averages (:class:`DEMProfile`).
- :mod:`.spin` - spin-resolved (MRI-consistent) voxel cumulants: the kappa2 an MRI of the run sees.
"""

from .average import DEMProfile, average, read_dem_profile
from .dump import import_dump, read_dump

__all__ = ["DEMProfile", "average", "import_dump", "read_dem_profile", "read_dump"]
