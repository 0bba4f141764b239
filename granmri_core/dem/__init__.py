"""DEM data: dump import and direct averages per voxel.

- :mod:`.dump_reader` - LAMMPS/LIGGGHTS text dump frames.
- :mod:`.dump` - dumps to trajectory files (windows of frames).
- :mod:`.average` - volume-fraction-weighted direct averages (:class:`DEMProfile`).
- :mod:`.settings` - :class:`AverageOptions`, the typed settings of an average.
- :mod:`.spin` - spin-resolved (MRI-consistent) voxel cumulants: the kappa2 an MRI of the run sees.
"""

from .average import DEMProfile, average, read_dem_profile
from .dump import import_dump, read_dump
from .settings import AverageOptions

__all__ = ["AverageOptions", "DEMProfile", "average", "import_dump", "read_dem_profile",
           "read_dump"]
