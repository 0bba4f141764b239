"""Processing of measured (or simulated) 1D-resolved PFG signals into profiles.

- :mod:`.prepare` - sort and merge p, receiver phase, S0 and noise.
- :mod:`.windows` - the fit-window scan and its plateau rule.
- :mod:`.decompose` - translational inputs and the rotational decomposition.
- :mod:`.profile` - the :class:`Profile` result and its CSV.
- :mod:`.process` - :func:`process`, the entry point.
- :func:`reuse_fits` - keep the radius-free part of exact-Rot fits between calls (dashboard).
"""

from .decompose import TranslationalProfile, read_translational_profile
from . import _memo
from .process import FLAGS, Profile, process, read_profile_csv


def reuse_fits(on: bool = True, *, forget: bool = True) -> bool:
    """Keep the window fits of the exact-Rot model (and cumulant scans) between calls.

    The model depends on the particle radius R and <omega^2> only through R^2 <omega^2>, so
    :func:`process` calls that differ only in the radius share one fit (a new radius is then
    a rescaling, not a re-fit); the cumulant scan of a signal (the default model, and the
    model-free check of every exact-Rot decomposition) is the same whatever the radius or
    the translational reference. Results are those of a fresh call (tested). Off by default
    (each call fits); the dashboard switches it on. Returns the previous state;
    ``reuse_fits(False)`` also forgets the kept fits (unless ``forget=False``: a benchmark
    timing a fresh fit in between).
    """
    return _memo.enable(on, forget=forget)


__all__ = [
    "FLAGS",
    "Profile",
    "TranslationalProfile",
    "process",
    "read_profile_csv",
    "read_translational_profile",
    "reuse_fits",
]
