"""Dynamic Programming: the global optimum of the energy-management problem on a known cycle.

* :mod:`.problem`: :class:`DPConfig` (grids, SOC window, terminal constraint).
* :mod:`.interp`: cost-to-go interpolation.
* :mod:`.boundary`: the exact feasible SOC interval (boundary-line method).
* :mod:`.solver`: backward and forward passes, :func:`solve_dp` (:func:`solve_dp_each`: several SOC0, one backward pass); the backward pass alone, :func:`cost_to_go`.
* :mod:`.study`: grid-convergence study (``phev-ems dp-study``).
* :mod:`.gap`: where a strategy's gap to DP accrues, step by step (DP's advantage of each of its
  actions; ``phev-ems simulate --gap``, the compare report's table).
"""

from .problem import BIG, DPConfig
from .solver import DPSolution, cost_to_go, solve_dp, solve_dp_each

__all__ = ["DPConfig", "DPSolution", "cost_to_go", "solve_dp", "solve_dp_each", "BIG"]
