"""The DP problem: grids, SOC window and terminal constraint, validated."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from ..defaults import (
    INFEASIBLE_COST_CNY,
    SOC_POINTS,
    SOC_TOL,
    TORQUE_POINTS,
)
from ..errors import InputError
from ..vehicle import Vehicle

BIG = INFEASIBLE_COST_CNY
"""Cost of an infeasible (step, SOC, control) [CNY]; finite so interpolation stays defined."""
EDGE_TOL = 5e-7
"""A bound this close to a grid point or window edge is taken as on it [-]: a grid point this far
outside the feasible interval still counts as feasible (it is, within ``SOC_TOL``); farther out
the interpolation replaces it by the bound."""

__all__ = ["BIG", "EDGE_TOL", "SOC_TOL", "DPConfig"]


@dataclass(frozen=True)
class DPConfig:
    """Grids and constraints of the DP problem."""

    soc_points: int = SOC_POINTS
    """SOC grid points over [soc_low, soc_high] (paper: 61)."""
    torque_points: int = TORQUE_POINTS
    """Engine torque grid points over [0, max torque]; torque 0 = engine off (paper: 121)."""
    soc_low: float | None = None
    """Lower SOC bound, held on every step [-]; None: the vehicle's usable floor ``soc_min``,
    which the battery model holds for every strategy (so DP solves their problem)."""
    soc_high: float | None = None
    """Upper SOC bound, held on every step [-]; None: the vehicle's ``soc_max``."""
    terminal: str = "min"
    """Terminal constraint: ``min`` (SOC_N >= soc_low), ``free``, ``>=VALUE`` or ``band:WIDTH``
    (|SOC_N - SOC0| <= WIDTH)."""
    objective: str = "corrected"
    """``corrected``: the SOC-corrected cost every strategy is ranked by (eq. 26 minus the worth
    of the energy left above the usable floor, :func:`phev_ems.powertrain.end_soc_credit_cny`);
    ``raw``: eq. (26) alone, the paper's DP."""
    interpolation: str = "quadratic"
    """Cost-to-go interpolation: ``linear`` (as in dpm) or ``quadratic`` (linear plus a clipped
    local quadratic correction, see :func:`phev_ems.dp.interp.interp_value`; 4x smaller replay
    error at 61 points)."""
    refine_above_pct: float | None = 0.1
    """Self-check of the grid: when the replayed cost differs from DP's own backward value by
    more than this [%], DP is solved again with twice the SOC resolution (2 n - 1 points), at
    most twice (MAX_REFINEMENTS) and up to MAX_REFINED_SOC_POINTS, and the cheapest replay of
    the grids solved is kept. On logged real-world drives a replay error of 0.2-1.3 % at 241
    points came with a replay 0.2-0.8 % dearer than the 481- or 961-point one: the forward pass
    settles near the SOC floor where the quadratic correction of the cost-to-go undershoots
    (docs/results/dp_convergence.md, "Logged drives"), so the check asks for the 0.1 % the
    standard cycles meet at 241 points (until stop 40: 1 %).
    None: solve on the given grid only (the grid study)."""

    def window(self, veh: Vehicle) -> tuple[float, float]:
        """The SOC window held on every step (lo, hi) [-]."""
        b = veh.battery
        return (float(b.soc_min if self.soc_low is None else self.soc_low),
                float(b.soc_max if self.soc_high is None else self.soc_high))

    def resolved(self, veh: Vehicle) -> "DPConfig":
        """This configuration with the window taken from the vehicle where it is None."""
        lo, hi = self.window(veh)
        return replace(self, soc_low=lo, soc_high=hi)

    def validate(self, soc0: float) -> tuple[float, float]:
        """Check the configuration (resolved, see :meth:`resolved`); returns the terminal SOC
        interval (lo, hi)."""
        if self.soc_low is None or self.soc_high is None:
            raise ValueError("DPConfig.validate needs a resolved window (DPConfig.resolved)")
        for name in ("soc_points", "torque_points"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise InputError(f"DP {name} must be an integer, got {v!r}")
        if self.soc_points < 3:
            raise InputError("DP needs at least 3 SOC grid points")
        if self.torque_points < 2:
            raise InputError("DP needs at least 2 engine torque grid points")
        if self.objective not in ("corrected", "raw"):
            raise InputError(f"unknown DP objective '{self.objective}' (corrected, raw)")
        if not (math.isfinite(self.soc_low) and math.isfinite(self.soc_high)
                and 0.0 < self.soc_low < self.soc_high < 1.0):
            raise InputError("DP SOC window must satisfy 0 < soc_low < soc_high < 1")
        if not self.soc_low <= soc0 <= self.soc_high:
            raise InputError(f"soc0 = {soc0:g} is outside the DP SOC window "
                             f"[{self.soc_low:g}, {self.soc_high:g}]")
        r = self.refine_above_pct
        if r is not None and (isinstance(r, bool) or not isinstance(r, (int, float))
                              or not r > 0 or r != r or r == float("inf")):
            raise InputError(f"DP refine_above_pct must be a positive number or None, got {r!r}")
        if self.interpolation not in ("linear", "quadratic"):
            raise InputError(f"unknown DP interpolation '{self.interpolation}' (linear, quadratic)")
        lo, hi = self.terminal_interval(soc0)
        if lo > self.soc_high or hi < self.soc_low:
            raise InputError(f"terminal constraint '{self.terminal}' is outside the SOC window")
        return lo, hi

    def terminal_interval(self, soc0: float) -> tuple[float, float]:
        """The terminal constraint as an interval (lo, hi) of SOC_N [-]."""
        t = str(self.terminal).strip().lower()
        try:
            if t == "min":
                return self.soc_low, self.soc_high
            if t == "free":
                return -math.inf, math.inf
            if t.startswith(">="):
                lo = float(t[2:])
                if not math.isfinite(lo):
                    raise ValueError
                return lo, math.inf
            if t.startswith("band:"):
                w = float(t[5:])
                if not (math.isfinite(w) and w > 0):
                    raise ValueError
                return soc0 - w, soc0 + w
        except ValueError:
            pass
        raise InputError(f"unknown terminal constraint '{self.terminal}' "
                         "(min, free, >=VALUE or band:WIDTH)")
