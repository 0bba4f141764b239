"""granmri: MRI velocimetry of granular flows.

Signal models (:mod:`granmri_core.signal.models`), file formats (:mod:`granmri_core.formats.hdf5`),
processing of measured signals, simulated acquisition from DEM trajectories
and direct averaging of DEM data.
"""

from .compare import Comparison, compare
from .dem.average import DEMProfile, average
from .dem.dump import import_dump, read_dump
from .errors import Cancelled, FileFormatError, GranmriError, InputError
from .formats.hdf5 import (
    Geometry,
    PFGSignal,
    Trajectories,
    read_signal,
    read_trajectories,
    trajectory_info,
    write_signal,
    write_trajectories,
)
from .formats.lab_exports import read_signal_export
from .geometry.roi import ROI, make_roi
from .processing.process import Profile, process, read_profile_csv
from .signal.models import (
    GAMMA_PROTON,
    apparent_rotational_variance,
    rotation_attenuation,
    rotation_series,
    rotation_truncated,
    signal,
    translation_attenuation,
)
from .simulation.sequence import Sequence
from .simulation.simulate import simulate
from .simulation.synth import idealised_scene

__all__ = [
    "compare",
    "Comparison",
    "process",
    "Profile",
    "read_profile_csv",
    "simulate",
    "Sequence",
    "idealised_scene",
    "average",
    "DEMProfile",
    "import_dump",
    "read_dump",
    "read_signal_export",
    "ROI",
    "make_roi",
    "Cancelled",
    "FileFormatError",
    "GranmriError",
    "InputError",
    "Geometry",
    "PFGSignal",
    "Trajectories",
    "read_signal",
    "read_trajectories",
    "trajectory_info",
    "write_signal",
    "write_trajectories",
    "GAMMA_PROTON",
    "apparent_rotational_variance",
    "rotation_attenuation",
    "rotation_series",
    "rotation_truncated",
    "signal",
    "translation_attenuation",
]
__version__ = "0.1.0"
