"""File formats: the project's HDF5 signal and trajectory files, and lab exports.

- :mod:`.hdf5` - :class:`PFGSignal` (S(y, p)), :class:`Trajectories` with their
  :class:`Geometry`; validated readers and atomic writers.
- :mod:`.lab_exports` - ``.npz`` / ``.mat`` / long CSV exports of measured signals.
- :mod:`.tables` - the result CSVs (profiles, DEM averages): column specs, one writer (CSV +
  JSON sidecar, atomic), one validating reader.
"""

from .hdf5 import (
    SCHEMA_VERSION,
    Geometry,
    PFGSignal,
    Trajectories,
    read_signal,
    read_trajectories,
    trajectory_info,
    write_signal,
    write_trajectories,
)
from .lab_exports import read_signal_export

__all__ = [
    "SCHEMA_VERSION",
    "Geometry",
    "PFGSignal",
    "Trajectories",
    "read_signal",
    "read_signal_export",
    "read_trajectories",
    "trajectory_info",
    "write_signal",
    "write_trajectories",
]
