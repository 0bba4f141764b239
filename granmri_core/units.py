"""Units at the edges (CSV columns, CLI flags, plots) and physical constants, each defined once.

Inside granmri everything is SI. A constant here is the SI value of one edge unit: multiply a
value in that unit by it to get SI (``radius_mm * MM``), multiply an SI value by its inverse
``1 / MM`` to get the edge unit. All inverses used (1e3, 1e6) are exact in binary floating
point, so ``x * (1 / MM)`` is the same number as ``x * 1e3``.
"""

from __future__ import annotations

__all__ = ["MM", "MM2", "MM_PER_S", "MM2_PER_S2", "MS", "UM", "MIB", "GAMMA_PROTON",
           "EQ14_FACTOR"]

#: One millimetre, m.
MM = 1e-3
#: One micrometre, m.
UM = 1e-6
#: One square millimetre, m^2.
MM2 = MM * MM
#: One millisecond, s.
MS = 1e-3
#: One mm/s, m/s.
MM_PER_S = MM
#: One mm^2/s^2, m^2/s^2.
MM2_PER_S2 = MM2
#: One mebibyte (2^20 bytes): the "MB" of sizes and caps.
MIB = 2**20

#: Gyromagnetic ratio of 1H, rad s^-1 T^-1.
GAMMA_PROTON = 2.6752218708e8
#: Eq. 14: the apparent rotational variance is EQ14_FACTOR R^2 <omega^2> (2/5, a solid sphere).
EQ14_FACTOR = 0.4
