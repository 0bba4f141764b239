"""granmri: MRI velocimetry of granular flows.

Signal models (:mod:`granmri_core.models`), file formats (:mod:`granmri_core.io`),
processing of measured signals, simulated acquisition from DEM trajectories
and direct averaging of DEM data.
"""

from .errors import FileFormatError, GranmriError, InputError
from .io import (
    Geometry,
    PFGSignal,
    Trajectories,
    read_signal,
    read_trajectories,
    trajectory_info,
    write_signal,
    write_trajectories,
)
from .models import (
    GAMMA_PROTON,
    apparent_rotational_variance,
    rotation_attenuation,
    rotation_series,
    rotation_truncated,
    signal,
    translation_attenuation,
)

__all__ = [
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
