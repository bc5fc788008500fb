"""Where a strategy's gap to DP accrues: DP's advantage of each of its steps.

DP's backward pass gives the cost-to-go ``V(t, e, SOC)`` of the whole problem [CNY] from the
start of every step ``t``, engine state ``e`` before the step (0 off, 1 on) and SOC. For any run
of a strategy on the same cycle (a :func:`phev_ems.simulate` trajectory), the step's advantage

    A_t = c_t + V(t + 1, e_{t+1}, SOC_{t+1}) - V(t, e_t, SOC_t)     [CNY]

(``c_t`` the step's cost, engine start included) is what that step's action cost beyond DP's
best from the state the strategy was in: 0 for DP's own action, > 0 for a worse one (up to the
grid's interpolation error). The sum over the steps telescopes to the run's corrected cost minus
DP's value at SOC0, so the steps' advantages split the gap to DP exactly: by mode, by engine
start and stop, along the cycle. :func:`step_advantages_cny` computes them,
:func:`gap_breakdown` sums them by kind of step.

A step's advantage can be slightly negative: ``V`` is interpolated between DP's SOC grid points,
and least exactly in the first cell above the SOC floor, where the cost-to-go bends most
(measured on 1xWLTC from SOC0 0.3 with the default 241 points: -0.006 CNY at worst on one step,
-0.14 CNY over the trip for ECMS, which holds charge at the floor). The sum stays exact.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from ..powertrain import MODE_NAMES
from .interp import interp_value
from .problem import BIG
from .solver import DPSolution

GAP_PARTS = ("starts", "stops", "ev", "series", "clutched", "braking")
"""The kinds of steps of :func:`gap_breakdown`, each step in exactly one: a step that starts the
engine, one that stops it (it ran on the step before), and the others by mode (``clutched``:
parallel and engine direct drive; ``braking``: energy recovery and mechanical braking)."""


class CostToGo(NamedTuple):
    """What :func:`step_advantages_cny` needs of a DP solution (a :class:`DPSolution` has it
    too): small enough to hand from a worker process to another."""

    soc_grid: np.ndarray
    """SOC grid [-] (S,)."""
    value_cny: np.ndarray
    """Cost-to-go [CNY] (n_steps + 1, 2, S), as :attr:`DPSolution.value_cny`."""
    dp_cost_cny: float
    """DP's value at the run's SOC0 [CNY]."""


def cost_to_go_of(solution: DPSolution) -> CostToGo:
    """The :class:`CostToGo` of a DP solution."""
    return CostToGo(solution.soc_grid, solution.value_cny, float(solution.dp_cost_cny))


_PART_OF_MODE = {"ev": "ev", "series": "series", "parallel": "clutched",
                 "engine_direct": "clutched", "regen": "braking", "mech_brake": "braking"}


def engine_states(trajectory: dict) -> tuple[np.ndarray, np.ndarray]:
    """Whether the engine runs in each step (engine torque > 0, as the run's summary counts it),
    and whether it ran before it (off before the trip's first step)."""
    on = np.asarray(trajectory["engine_torque_nm"]) > 0
    return on, np.concatenate([[False], on[:-1]])


@jax.jit
def _values_at(value_cny, soc0, dsoc, t, engine, soc):
    return jax.vmap(lambda ti, ei, si: interp_value(value_cny[ti, ei], si, soc0, dsoc))(
        t, engine, soc)


def step_advantages_cny(solution: DPSolution | CostToGo, trajectory: dict) -> np.ndarray:
    """DP's advantage of every step of a run [CNY] (n_steps,): ``A_t = c_t + V(t + 1, e_{t+1},
    SOC_{t+1}) - V(t, e_t, SOC_t)``, with ``V`` the cost-to-go of ``solution`` (DP of the same
    vehicle, cycle and problem; interpolated in SOC as DP does) and ``e_t`` the engine state
    before step ``t`` (off at the trip's start). Their sum is the run's corrected cost minus
    DP's value at SOC0 (for a problem with the end-of-trip credit, DP's default). NaN on steps
    where the run is in a state DP rules out (its value there is infeasible)."""
    n = int(solution.value_cny.shape[0]) - 1
    soc = np.asarray(trajectory["soc"], float)
    if soc.shape[0] != n:
        raise InputError(f"the run has {soc.shape[0]} steps, the DP solution {n}: "
                         "a gap by step needs DP of the run's own cycle")
    soc_next = np.asarray(trajectory["soc_next"], float)
    on, before = engine_states(trajectory)
    grid = np.asarray(solution.soc_grid, float)
    dsoc = (grid[-1] - grid[0]) / (grid.shape[0] - 1)
    t = np.arange(n + 1)
    v = np.asarray(_values_at(jnp.asarray(solution.value_cny), grid[0], dsoc, jnp.asarray(t),
                              jnp.asarray(np.concatenate([before, on[-1:]]).astype(np.int32)),
                              jnp.asarray(np.concatenate([soc, soc_next[-1:]]))), float)
    v = np.where(v >= BIG / 2, np.nan, v)
    return np.asarray(trajectory["cost_cny"], float) + v[1:] - v[:-1]


def gap_breakdown(solution: DPSolution | CostToGo, trajectory: dict, adv=None) -> dict:
    """The run's gap to DP split by kind of step (:data:`GAP_PARTS`), in % of DP's cost:
    ``{"gap_pct": the sum, <part>: its steps' share, "steps": {<part>: count}}``. The parts add
    up to ``gap_pct``, which equals the run's corrected cost over DP's value at SOC0, minus one
    (up to DP's interpolation in SOC). ``adv``: the run's :func:`step_advantages_cny`, if
    already computed."""
    adv = step_advantages_cny(solution, trajectory) if adv is None else adv
    on, before = engine_states(trajectory)
    mode = np.asarray(trajectory["mode"]).astype(int)
    part = np.array([_PART_OF_MODE[MODE_NAMES[m]] for m in mode], dtype=object)
    part[on & ~before] = "starts"
    part[before & ~on] = "stops"
    scale = 100.0 / float(solution.dp_cost_cny)
    out = dict(gap_pct=float(np.sum(adv)) * scale)
    for p in GAP_PARTS:
        out[p] = float(np.sum(adv[part == p])) * scale
    out["steps"] = {p: int(np.sum(part == p)) for p in GAP_PARTS}
    return out
