"""Signal models of one voxel and the vectorised fits built on them.

- :mod:`.models` - exact and truncated translation and rotation attenuations (SPEC section 2).
- :mod:`.fitting` - batch Levenberg-Marquardt fits of those models over voxels and windows.
- :mod:`.lmfit_models` - the same curves as lmfit ``Model`` s (per-voxel reference fits).
"""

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
    "GAMMA_PROTON",
    "apparent_rotational_variance",
    "rotation_attenuation",
    "rotation_series",
    "rotation_truncated",
    "signal",
    "translation_attenuation",
]
