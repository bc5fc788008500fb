"""Dynamic Programming: the global optimum of the energy-management problem on a known cycle.

* :mod:`.problem`: :class:`DPConfig` (grids, SOC window, terminal constraint).
* :mod:`.interp`: cost-to-go interpolation.
* :mod:`.boundary`: the exact feasible SOC interval (boundary-line method).
* :mod:`.solver`: backward and forward passes, :func:`solve_dp`.
* :mod:`.study`: grid-convergence study (``phev-ems dp-study``).
"""

from .problem import BIG, DPConfig
from .solver import DPSolution, solve_dp

__all__ = ["DPConfig", "DPSolution", "solve_dp", "BIG"]
