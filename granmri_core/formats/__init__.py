"""File formats: the project's HDF5 signal and trajectory files, and lab exports.

- :mod:`.hdf5` - :class:`PFGSignal` (S(y, p)), :class:`Trajectories` with their
  :class:`Geometry`; validated readers and atomic writers.
- :mod:`.lab_exports` - ``.npz`` / ``.mat`` / long CSV exports of measured signals, and the
  format detection of every lab input (:func:`read_lab_signal`).
- :mod:`.paravision`, :mod:`.topspin`, :mod:`.mrd` - instrument data: Bruker ParaVision scan
  folders, Bruker TopSpin PFG folders, ISMRMRD files (the ``instruments`` extra).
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
from .lab_exports import detect_format, read_lab_signal, read_signal_export
from .mrd import read_mrd
from .paravision import read_paravision
from .topspin import read_topspin

__all__ = [
    "SCHEMA_VERSION",
    "Geometry",
    "PFGSignal",
    "Trajectories",
    "detect_format",
    "read_lab_signal",
    "read_mrd",
    "read_paravision",
    "read_signal",
    "read_signal_export",
    "read_topspin",
    "read_trajectories",
    "trajectory_info",
    "write_signal",
    "write_trajectories",
]
