"""Processing of measured (or simulated) 1D-resolved PFG signals into profiles.

- :mod:`.prepare` - sort and merge p, receiver phase, S0 and noise.
- :mod:`.windows` - the fit-window scan and its plateau rule.
- :mod:`.decompose` - translational inputs and the rotational decomposition.
- :mod:`.profile` - the :class:`Profile` result and its CSV.
- :mod:`.process` - :func:`process`, the entry point.
"""

from .decompose import TranslationalProfile, read_translational_profile
from .process import FLAGS, Profile, process, read_profile_csv

__all__ = [
    "FLAGS",
    "Profile",
    "TranslationalProfile",
    "process",
    "read_profile_csv",
    "read_translational_profile",
]
