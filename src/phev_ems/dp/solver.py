"""Dynamic Programming: the global optimum of the energy-management problem on a known cycle.

A Bellman recursion in the manner of Sundstrom and Guzzella's dpm: SOC is the state, clutch x
engine torque on a grid are the controls, the stage cost is the simulator's step cost (paper
eq. 26), infeasible pairs are excluded, SOC stays in [soc_low, soc_high] on every step and the
terminal constraint is configurable.

* The model is the simulator's, through :mod:`phev_ems.powertrain.controls`: everything that
  does not depend on SOC (operating points, fuel, battery terminal power, mechanical
  feasibility) is tabulated once per (step, control) by :func:`~phev_ems.powertrain.controls.
  tabulate`; :func:`~phev_ems.powertrain.controls.at_soc` adds the battery and the step cost per
  (SOC grid point, control).
* Backward pass: the cost-to-go is interpolated at the continuous next SOC; next states outside
  the step's feasible SOC interval and infeasible pairs cost ``BIG``. The last step checks the
  terminal constraint on the exact next SOC (no interpolation). Earlier steps carry the exact
  feasible interval [lo_k, hi_k] (the SOCs from which the terminal constraint can still be met,
  by a Newton step on the most-charging / most-discharging control) and the cost-to-go at its
  ends: the boundary-line method of Sundstrom, Ambuhl and Guzzella (2010). Interpolation never
  mixes a feasible grid value with an infeasible (BIG) one, which would turn the constraint into
  a smeared penalty of ~BIG per grid cell whenever a bound falls between grid points (a terminal
  constraint inside the SOC window, or steps that must discharge from the window floor); the
  grid study (``phev-ems dp-study``) shows the remaining grid dependence. When the interval is
  provably the window on every step (the default problem: terminal bound = window edge, and
  every step can hold the SOC at either edge) the tracking is skipped, at no cost.
* Forward pass from the actual SOC0, re-choosing the control at the actual SOC with the
  interpolated cost-to-go; the action sequence is then replayed through
  :func:`~phev_ems.simulate` so that the summary comes from the same pipeline as every strategy.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import jax
import jax.numpy as jnp
import numpy as np

from ..cycles import DriveCycle
from ..errors import InputError
from ..powertrain.battery import battery, end_soc_credit_cny
from ..powertrain.controls import (
    ControlTable,
    at_soc,
    battery_request_w,
    control_grid,
    cycle_table,
)
from ..simulation import SimResult, check_inputs, check_soc0, cycle_arrays, simulate
from ..strategies import ActionSequence
from ..vehicle import Vehicle
from .boundary import bounds_newton, window_binds
from .interp import interp_value, value_at
from .problem import BIG, EDGE_TOL, SOC_TOL, DPConfig

CHUNK = 450
"""Backward-pass steps per compiled chunk (the progress bar advances per chunk)."""


@dataclass
class DPSolution:
    """Result of :func:`solve_dp`."""

    soc_grid: np.ndarray
    """SOC grid [-] (soc_points,)."""
    value_cny: np.ndarray
    """Cost-to-go [CNY] at the start of every step and the end (n_steps + 1, soc_points);
    ``>= BIG`` marks infeasible states."""
    engine_torque_nm: np.ndarray
    """Optimal engine torque sequence [N m] (n_steps,)."""
    clutch: np.ndarray
    """Optimal clutch sequence, 0/1 (n_steps,)."""
    dp_cost_cny: float
    """Backward-pass optimal value at SOC0 [CNY]."""
    result: SimResult
    """The replay of the action sequence through :func:`~phev_ems.simulate`."""
    backward_s: float
    forward_s: float
    soc_lower: np.ndarray | None = None
    """Lower end of the exact feasible SOC interval at the start of every step and the end
    (n_steps + 1,): below it the terminal constraint cannot be met [-]."""
    soc_upper: np.ndarray | None = None
    """Upper end of the feasible SOC interval (n_steps + 1,) [-]."""


def _q_values(veh, soc, table: ControlTable, dt_s, window, future):
    """Total cost of each control at each SOC: stage cost + cost-to-go of the next SOC.

    ``soc`` has shape (S,) and the table fields (U,); ``future(soc_next)`` gives the cost-to-go.
    """
    a = at_soc(veh, table, soc[:, None], dt_s)
    nxt = a.batt.soc_next
    ok = a.feasible & (nxt >= window[0] - SOC_TOL) & (nxt <= window[1] + SOC_TOL)
    q = a.cost_cny + future(nxt)
    return jnp.where(ok, jnp.minimum(q, BIG), BIG)


def _terminal_fn(veh, lo, hi, corrected: bool):
    """Terminal cost of SOC_N [CNY]: BIG outside [lo, hi]; inside, minus the worth of the energy
    left above the usable floor (objective ``corrected``) or 0 (``raw``)."""
    def term(soc):
        v = -end_soc_credit_cny(veh, soc) if corrected else jnp.zeros_like(soc)
        return jnp.where((soc >= lo - SOC_TOL) & (soc <= hi + SOC_TOL), v, BIG)
    return term


def _step_values(veh, grid, table, dt_s, window, nxt_bounds, future, bounded=True):
    """One Bellman step: cost-to-go on the grid, and the exact feasible SOC interval of the step
    with the cost-to-go at its ends (boundary-line method). ``bounded=False``: the interval is
    known to be the window (see :func:`phev_ems.dp.boundary.window_binds`)."""
    lo1, hi1 = nxt_bounds[0], nxt_bounds[2]
    v = jnp.min(_q_values(veh, grid, table, dt_s, window, future), axis=1)
    if not bounded:
        return v, (lo1, v[0], hi1, v[-1])
    lo, hi = bounds_newton(veh, lo1, hi1, lo1, hi1, table, dt_s, window)

    # The bounds need refining, and their values computing, only where one is inside the window.
    def refine():
        lo2, hi2 = bounds_newton(veh, lo1, hi1, lo, hi, table, dt_s, window)
        vb = jnp.min(_q_values(veh, jnp.stack([lo2, hi2]), table, dt_s, window, future), axis=1)
        return lo2, vb[0], hi2, vb[1]

    active = (lo > grid[0] + EDGE_TOL) | (hi < grid[-1] - EDGE_TOL)
    bnd = jax.lax.cond(active, refine, lambda: (lo, v[0], hi, v[-1]))
    return v, bnd


def _backward_chunk(veh, quadratic, bounded, grid, table, v_next, bounds_next, dt_s, window):
    """Backward recursion over a chunk of steps (table fields of shape (C, U)), from its last
    step."""
    soc0, dsoc = grid[0], (grid[-1] - grid[0]) / (grid.shape[0] - 1)

    def body(carry, tbl):
        v, bnd = carry
        v_new, bnd_new = _step_values(veh, grid, tbl, dt_s, window, bnd,
                                      lambda s: interp_value(v, s, soc0, dsoc, quadratic,
                                                             bnd if bounded else None), bounded)
        return (v_new, bnd_new), (v_new, bnd_new)

    first, (vs, bs) = jax.lax.scan(body, (v_next, bounds_next), table, reverse=True)
    return first, vs, bs


_backward_chunk_jit = jax.jit(_backward_chunk, static_argnums=(0, 1, 2))
_cycle_table_jit = jax.jit(cycle_table, static_argnums=0)


def _forward(veh, quadratic, bounded, corrected, grid, values, bounds, table, soc_start, dt_s,
             window, term_lo_hi):
    """Forward pass from the actual SOC0: index of the best control on every step."""
    soc0, dsoc = grid[0], (grid[-1] - grid[0]) / (grid.shape[0] - 1)
    n = table.fuel_cny.shape[0]
    term = _terminal_fn(veh, *term_lo_hi, corrected)

    def body(soc, x):
        k, tbl, v_next, bnd = x
        q = _q_values(veh, soc[None], tbl, dt_s, window,
                      lambda s: jnp.where(k == n - 1, term(s),
                                          interp_value(v_next, s, soc0, dsoc, quadratic,
                                                       bnd if bounded else None)))[0]
        u = jnp.argmin(q)
        p = battery_request_w(veh, jax.tree_util.tree_map(lambda a: a[u], tbl), soc)
        soc_next = battery(veh, soc, p, dt_s).soc_next
        return soc_next, (u, q[u])

    xs = (jnp.arange(n), table, values[1:], tuple(x[1:] for x in bounds))
    _, (u, q) = jax.lax.scan(body, jnp.asarray(soc_start, jnp.float32), xs)
    return u, q


_forward_jit = jax.jit(_forward, static_argnums=(0, 1, 2, 3))


def _last_step_values(veh, corrected, grid, table, dt, window, lo, hi):
    """Cost-to-go at the last step: the exact terminal cost on the continuous next SOC.

    Also returns the feasible interval of the last step and the values at its ends."""
    lo = jnp.clip(jnp.float32(lo), window[0], window[1])
    hi = jnp.clip(jnp.float32(hi), window[0], window[1])
    term = _terminal_fn(veh, lo, hi, corrected)
    return _step_values(veh, grid, table, dt, window, (lo, term(lo), hi, term(hi)), term)


_last_step_values_jit = jax.jit(_last_step_values, static_argnums=(0, 1))


def _backward(veh, cfg: DPConfig, table: ControlTable, grid, dt, window, term, progress):
    """The whole backward pass: cost-to-go (n + 1, S) and the feasible intervals (4 arrays of
    n + 1: lower bound, its value, upper bound, its value); also whether bounds were tracked."""
    term_lo, term_hi = term
    n = table.fuel_cny.shape[0]
    quad = cfg.interpolation == "quadratic"
    corrected = cfg.objective == "corrected"
    # Last step: exact terminal cost at the continuous next SOC. Every step also carries its
    # exact feasible SOC interval and the cost-to-go at its ends (boundary-line method).
    last = jax.tree_util.tree_map(lambda t: t[n - 1], table)
    v_last, b_last = _last_step_values_jit(veh, corrected, grid, last, dt, window, term_lo,
                                           term_hi)
    terminal = _terminal_fn(veh, term_lo, term_hi, corrected)
    v_terminal = terminal(grid)
    t_lo, t_hi = max(term_lo, cfg.soc_low), min(term_hi, cfg.soc_high)
    b_terminal = (t_lo, float(terminal(jnp.float32(t_lo))), t_hi,
                  float(terminal(jnp.float32(t_hi))))
    # Track the feasible interval only if it can differ from the window (the default problem
    # never needs it: its terminal bound is the window edge, which every step can hold).
    bounded = (b_terminal[0] > cfg.soc_low + EDGE_TOL or b_terminal[2] < cfg.soc_high - EDGE_TOL
               or bool(window_binds(veh, table, dt, window)))

    # Steps n-2 .. 0 in chunks of CHUNK steps; the first chunk is padded at its start with
    # neutral steps (zero power, zero cost, feasible) whose values are discarded.
    m = n - 1
    n_chunks = max(1, math.ceil(m / CHUNK)) if m > 0 else 0
    pad = n_chunks * CHUNK - m
    neutral = ControlTable(*(jnp.zeros((pad, t.shape[1]), t.dtype) for t in table))
    neutral = neutral._replace(engine_ok=~neutral.engine_ok)
    padded = jax.tree_util.tree_map(lambda a, t: jnp.concatenate([a, t[: n - 1]]), neutral, table)
    values, bounds = [None] * n_chunks, [None] * n_chunks
    v, bnd = v_last, b_last
    bar = _progress(n_chunks, progress, cfg)
    for j in reversed(range(n_chunks)):
        chunk = jax.tree_util.tree_map(lambda t: t[j * CHUNK:(j + 1) * CHUNK], padded)
        (v, bnd), vs, bs = _backward_chunk_jit(veh, quad, bounded, grid, chunk, v, bnd, dt,
                                               window)
        values[j], bounds[j] = vs, bs
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    tail = [jnp.stack([jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32)])
            for x, y in zip(b_last, b_terminal)]
    if n_chunks:
        value = jnp.concatenate([jnp.concatenate(values)[pad:], v_last[None], v_terminal[None]])
        bound = tuple(jnp.concatenate([jnp.concatenate([bs[i] for bs in bounds])[pad:], tail[i]])
                      for i in range(4))
    else:
        value = jnp.stack([v_last, v_terminal])
        bound = tuple(tail)
    return jax.block_until_ready(value), bound, bounded


def solve_dp(vehicle: Vehicle, cycle: DriveCycle, soc0: float, soc_points: int | None = None,
             torque_points: int | None = None, config: DPConfig | None = None,
             progress: bool = False) -> DPSolution:
    """Solve the DP problem on ``cycle`` from ``soc0`` and replay the optimal actions.

    ``soc_points`` / ``torque_points`` override those of ``config``. The replayed summary carries
    the extra keys ``dp_cost_cny`` (backward value at SOC0) and ``dp_replay_error_pct``.
    """
    cycle = check_inputs(vehicle, cycle)
    cfg = (config or DPConfig()).resolved(vehicle)
    if soc_points is not None or torque_points is not None:
        cfg = replace(cfg, soc_points=soc_points or cfg.soc_points,
                      torque_points=torque_points or cfg.torque_points)
    soc0 = check_soc0(soc0)
    term = cfg.validate(soc0)
    t_start = time.perf_counter()
    ca = cycle_arrays(vehicle, cycle)
    dt = ca.dt_s
    torque, clutch = control_grid(vehicle, cfg.torque_points)
    grid = jnp.linspace(cfg.soc_low, cfg.soc_high, cfg.soc_points, dtype=jnp.float32)
    window = (cfg.soc_low, cfg.soc_high)
    table = _cycle_table_jit(vehicle, ca.wheel_speed_rad_per_s, ca.demand_torque_nm, torque,
                             clutch, dt)
    value, bound, bounded = _backward(vehicle, cfg, table, grid, dt, window, term, progress)
    t_back = time.perf_counter() - t_start

    t1 = time.perf_counter()
    u, _ = _forward_jit(vehicle, cfg.interpolation == "quadratic", bounded,
                        cfg.objective == "corrected", grid, value, bound, table, soc0, dt, window,
                        term)
    u = np.asarray(u)
    t_fwd = time.perf_counter() - t1
    value_np = np.asarray(value, float)
    grid_np = np.asarray(grid, float)
    bound_np = [np.asarray(x, float) for x in bound]
    dp_cost = value_at(grid_np, value_np[0], *(x[0] for x in bound_np), soc0)
    if dp_cost >= BIG / 2:
        raise InputError(f"DP found no feasible solution from SOC0 {soc0:g} with terminal "
                         f"constraint '{cfg.terminal}' on this cycle")
    res = _replay(vehicle, cycle, soc0, torque[u], clutch[u], dp_cost, t_start, cfg)
    res.extra.update(dp_backward_s=t_back, dp_forward_s=t_fwd, soc_points=cfg.soc_points,
                     torque_points=cfg.torque_points, terminal=cfg.terminal,
                     objective=cfg.objective)
    return DPSolution(grid_np, value_np, torque[u], clutch[u], dp_cost, res, t_back, t_fwd,
                      bound_np[0], bound_np[2])


def _replay(vehicle, cycle, soc0, torque, clutch, dp_cost, t_start, cfg) -> SimResult:
    """The optimal actions replayed through :func:`~phev_ems.simulate`, with the DP keys:
    ``dp_cost_cny`` (the backward value at SOC0, of the DP's objective) and
    ``dp_replay_error_pct`` (the replay's cost of that objective relative to it)."""
    res = simulate(vehicle, cycle, ActionSequence.from_arrays(torque, clutch, name="dp"), soc0)
    s = res.summary
    replayed = s["cost_corrected_cny"] if cfg.objective == "corrected" else s["cost_cny"]
    s["wall_s"] = time.perf_counter() - t_start
    s["dp_cost_cny"] = dp_cost
    s["dp_replay_error_pct"] = abs(replayed - dp_cost) / max(abs(dp_cost), 1e-9) * 100
    return res


def _progress(total: int, enabled: bool, cfg: DPConfig):
    if not enabled or total < 2:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=f"DP backward {cfg.soc_points}x{cfg.torque_points}x2",
                unit="chunk", leave=False)
