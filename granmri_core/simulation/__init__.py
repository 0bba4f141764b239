"""Simulated acquisition: the PFG signal an MRI experiment would record from DEM trajectories.

- :mod:`.sequence` - gradient waveforms and their phase weights.
- :mod:`.rotation` - the orientation moment b of a rotating sphere.
- :mod:`.sphere`, :mod:`.bar_faces` - exact ball, ball-slab and bar-face signal integrals.
- :mod:`.satellites` - the paper's satellite-point method (reference).
- :mod:`.settings` - :class:`SimulationOptions`, the typed settings of a simulation.
- :mod:`.simulate` - :func:`simulate`, the entry point.
- :mod:`.synth` - synthetic trajectory scenes.
"""

from .sequence import Sequence
from .settings import SimulationOptions
from .simulate import CASES, METHODS, simulate
from .synth import idealised_scene

__all__ = ["CASES", "METHODS", "Sequence", "SimulationOptions", "idealised_scene", "simulate"]
