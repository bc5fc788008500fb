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
from functools import cached_property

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
from ..powertrain.step import start_cost_cny
from ..simulation import SimResult, check_inputs, check_soc0, cycle_arrays, simulate
from ..strategies import ActionSequence
from ..vehicle import Vehicle
from .boundary import bounds_newton, window_binds, window_binds_each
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
    """Cost-to-go [CNY] at the start of every step and the end, by engine state before the step
    (0 off, 1 on) and SOC (n_steps + 1, 2, soc_points); ``>= BIG`` marks infeasible states."""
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


def _q_values(veh, soc, table: ControlTable, dt_s, window, futures, off_idx, start_cny):
    """Total cost of each control at each SOC, from engine off and from engine on:
    stage cost + start cost (from off, for a control that runs the engine) + cost-to-go of the
    next (SOC, engine state). ``soc`` (S,), table fields (U,); ``futures = (off, on)`` give the
    cost-to-go of each next engine state; ``off_idx`` are the engine-off controls (torque 0).
    Returns two arrays (S, U): from off, from on."""
    a = at_soc(veh, table, soc[:, None], dt_s)
    nxt = a.batt.soc_next
    ok = a.feasible & (nxt >= window[0] - SOC_TOL) & (nxt <= window[1] + SOC_TOL)
    fut_off, fut_on = futures
    off = jnp.asarray(off_idx)
    v_next = fut_on(nxt).at[:, off].set(fut_off(nxt[:, off]))
    q = jnp.where(ok, jnp.minimum(a.cost_cny + v_next, BIG), BIG)
    start = jnp.full(q.shape[-1], start_cny, q.dtype).at[off].set(0.0)
    return jnp.where(ok, jnp.minimum(q + start, BIG), BIG), q


def _terminal_fn(veh, lo, hi, corrected: bool):
    """Terminal cost of SOC_N [CNY]: BIG outside [lo, hi]; inside, minus the worth of the energy
    left above the usable floor (objective ``corrected``) or 0 (``raw``)."""
    def term(soc):
        v = -end_soc_credit_cny(veh, soc) if corrected else jnp.zeros_like(soc)
        return jnp.where((soc >= lo - SOC_TOL) & (soc <= hi + SOC_TOL), v, BIG)
    return term


def _futures(values, bnd, grid, quadratic, bounded):
    """Cost-to-go functions (engine off, engine on) of the next step from its grid values (2, S)
    and its feasible interval (lo, v_lo (2,), hi, v_hi (2,))."""
    soc0, dsoc = grid[0], (grid[-1] - grid[0]) / (grid.shape[0] - 1)

    def f(e):
        b = (bnd[0], bnd[1][e], bnd[2], bnd[3][e]) if bounded else None
        return lambda s: interp_value(values[e], s, soc0, dsoc, quadratic, b)
    return f(0), f(1)


def _step_values(veh, grid, table, dt_s, window, nxt_bounds, futures, off_idx, start_cny,
                 bounded=True):
    """One Bellman step: cost-to-go (2, S) on the grid (engine off, on), and the exact feasible
    SOC interval of the step with the cost-to-go at its ends (boundary-line method).
    ``bounded=False``: the interval is known to be the window (see
    :func:`phev_ems.dp.boundary.window_binds`)."""
    lo1, hi1 = nxt_bounds[0], nxt_bounds[2]

    def values(socs):
        q_off, q_on = _q_values(veh, socs, table, dt_s, window, futures, off_idx, start_cny)
        return jnp.stack([jnp.min(q_off, axis=1), jnp.min(q_on, axis=1)])

    v = values(grid)
    if not bounded:
        return v, (lo1, v[:, 0], hi1, v[:, -1])
    lo, hi = bounds_newton(veh, lo1, hi1, lo1, hi1, table, dt_s, window)

    # The bounds need refining, and their values computing, only where one is inside the window.
    def refine():
        lo2, hi2 = bounds_newton(veh, lo1, hi1, lo, hi, table, dt_s, window)
        vb = values(jnp.stack([lo2, hi2]))
        return lo2, vb[:, 0], hi2, vb[:, 1]

    active = (lo > grid[0] + EDGE_TOL) | (hi < grid[-1] - EDGE_TOL)
    bnd = jax.lax.cond(active, refine, lambda: (lo, v[:, 0], hi, v[:, -1]))
    return v, bnd


def _backward_chunk(veh, quadratic, bounded, off_idx, grid, table, v_next, bounds_next, dt_s,
                    window, start_cny):
    """Backward recursion over a chunk of steps (table fields of shape (C, U)), from its last
    step."""

    def body(carry, tbl):
        v, bnd = carry
        fut = _futures(v, bnd, grid, quadratic, bounded)
        v_new, bnd_new = _step_values(veh, grid, tbl, dt_s, window, bnd, fut, off_idx, start_cny,
                                      bounded)
        return (v_new, bnd_new), (v_new, bnd_new)

    first, (vs, bs) = jax.lax.scan(body, (v_next, bounds_next), table, reverse=True)
    return first, vs, bs


_backward_chunk_jit = jax.jit(_backward_chunk, static_argnums=(0, 1, 2, 3))
_cycle_table_jit = jax.jit(cycle_table, static_argnums=0)


def _forward(veh, quadratic, bounded, corrected, off_idx, grid, values, bounds, table, soc_start,
             dt_s, window, term_lo_hi, start_cny):
    """Forward pass from the actual SOC0, engine off: index of the best control on every
    step."""
    n = table.fuel_cny.shape[0]
    term = _terminal_fn(veh, *term_lo_hi, corrected)

    def body(carry, x):
        soc, on = carry
        k, tbl, v_next, bnd = x
        fut = _futures(v_next, bnd, grid, quadratic, bounded)
        fut = tuple((lambda s, f=f: jnp.where(k == n - 1, term(s), f(s))) for f in fut)
        q_off, q_on = _q_values(veh, soc[None], tbl, dt_s, window, fut, off_idx, start_cny)
        q = jnp.where(on, q_on[0], q_off[0])
        u = jnp.argmin(q)
        row = jax.tree_util.tree_map(lambda a: a[u], tbl)
        soc_next = battery(veh, soc, battery_request_w(veh, row, soc), dt_s).soc_next
        return (soc_next, row.engine_on), (u, q[u])

    xs = (jnp.arange(n), table, values[1:], tuple(x[1:] for x in bounds))
    carry0 = (jnp.asarray(soc_start, jnp.float32), jnp.asarray(False))
    _, (u, q) = jax.lax.scan(body, carry0, xs)
    return u, q


_forward_jit = jax.jit(_forward, static_argnums=(0, 1, 2, 3, 4))


def _last_step_values(veh, corrected, off_idx, grid, table, dt, window, lo, hi, start_cny):
    """Cost-to-go at the last step: the exact terminal cost on the continuous next SOC.

    Also returns the feasible interval of the last step and the values at its ends."""
    lo = jnp.clip(jnp.float32(lo), window[0], window[1])
    hi = jnp.clip(jnp.float32(hi), window[0], window[1])
    term = _terminal_fn(veh, lo, hi, corrected)
    ends = (lo, jnp.stack([term(lo)] * 2), hi, jnp.stack([term(hi)] * 2))
    return _step_values(veh, grid, table, dt, window, ends, (term, term), off_idx, start_cny)


_last_step_values_jit = jax.jit(_last_step_values, static_argnums=(0, 1, 2))


def _backward(veh, cfg: DPConfig, table: ControlTable, grid, dt, window, term, off_idx,
              start_cny, progress, binds: bool | None = None):
    """The whole backward pass: cost-to-go (n + 1, 2, S) by (step, engine off/on, SOC) and the
    feasible intervals (lower bound (n + 1,), its values (n + 1, 2), upper bound, its values);
    also whether bounds were tracked. ``binds``: :func:`window_binds` of ``table`` if known.

    The table is cut into chunks and the results joined on the host (NumPy): copies, the same
    numbers, and no small program compiled for every table length (trip ends)."""
    term_lo, term_hi = term
    table = ControlTable(*(np.asarray(t) for t in table))
    n = table.fuel_cny.shape[0]
    quad = cfg.interpolation == "quadratic"
    corrected = cfg.objective == "corrected"
    # Last step: exact terminal cost at the continuous next SOC. Every step also carries its
    # exact feasible SOC interval and the cost-to-go at its ends (boundary-line method).
    last = ControlTable(*(t[n - 1] for t in table))
    v_last, b_last = _last_step_values_jit(veh, corrected, off_idx, grid, last, dt, window,
                                           term_lo, term_hi, start_cny)
    terminal = _terminal_fn(veh, term_lo, term_hi, corrected)
    v_terminal = np.stack([np.asarray(terminal(grid))] * 2)
    t_lo, t_hi = max(term_lo, cfg.soc_low), min(term_hi, cfg.soc_high)
    b_terminal = (t_lo, np.stack([np.asarray(terminal(jnp.float32(t_lo)))] * 2), t_hi,
                  np.stack([np.asarray(terminal(jnp.float32(t_hi)))] * 2))
    # Track the feasible interval only if it can differ from the window (the default problem
    # never needs it: its terminal bound is the window edge, which every step can hold).
    if binds is None:
        binds = bool(window_binds(veh, table, dt, window))
    bounded = t_lo > cfg.soc_low + EDGE_TOL or t_hi < cfg.soc_high - EDGE_TOL or binds

    # Steps n-2 .. 0 in chunks of CHUNK steps; the first chunk is padded at its start with
    # neutral steps (zero power, zero cost, feasible) whose values are discarded.
    m = n - 1
    n_chunks = max(1, math.ceil(m / CHUNK)) if m > 0 else 0
    pad = n_chunks * CHUNK - m
    neutral = ControlTable(*(np.zeros((pad, t.shape[1]), t.dtype) for t in table))
    neutral = neutral._replace(engine_ok=~neutral.engine_ok)
    padded = ControlTable(*(np.concatenate([a, t[: n - 1]]) for a, t in zip(neutral, table)))
    values, bounds = [None] * n_chunks, [None] * n_chunks
    v, bnd = v_last, b_last
    bar = _progress(n_chunks, progress, cfg)
    for j in reversed(range(n_chunks)):
        chunk = ControlTable(*(t[j * CHUNK:(j + 1) * CHUNK] for t in padded))
        (v, bnd), vs, bs = _backward_chunk_jit(veh, quad, bounded, off_idx, grid, chunk, v, bnd,
                                               dt, window, start_cny)
        values[j], bounds[j] = vs, bs
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    tail = [np.stack([np.asarray(x, np.float32), np.asarray(y, np.float32)])
            for x, y in zip(b_last, b_terminal)]
    v_last = np.asarray(v_last)
    if n_chunks:
        value = np.concatenate([np.concatenate([np.asarray(v) for v in values])[pad:],
                                v_last[None], v_terminal[None]])
        bound = tuple(np.concatenate([np.concatenate([np.asarray(bs[i]) for bs in bounds])[pad:],
                                      tail[i]]) for i in range(4))
    else:
        value = np.stack([v_last, v_terminal])
        bound = tuple(tail)
    return value, bound, bounded


def _check_memory(n_steps: int, cfg: DPConfig):
    """Refuse, before any work, a grid whose tables would not fit in this machine's memory: the
    control tables (8 per step x control), the cost-to-go (step x 2 engine states x SOC) and the
    working set of one step (~40 arrays of SOC x control) [bytes, float32]."""
    import os

    u, s = 2 * cfg.torque_points, cfg.soc_points
    need = 4 * (8 * n_steps * u + 2 * (n_steps + 1) * s + 40 * s * u)
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return
    if need > 0.7 * total:
        raise InputError(f"DP grid {cfg.soc_points} SOC x {cfg.torque_points} torque points on "
                         f"{n_steps} steps needs about {need / 2**30:.1f} GiB, more than this "
                         f"machine can give ({total / 2**30:.1f} GiB); use fewer grid points")


MAX_REFINED_SOC_POINTS = 961
"""Finest SOC grid the self-check of DPConfig.refine_above_pct goes to (241 -> 481 -> 961)."""
MAX_REFINEMENTS = 2
"""Most doublings of the given SOC grid by the self-check (241 -> 481 -> 961; a coarse grid
asked for on purpose, e.g. 31 points for a quick study, goes to 121 at most)."""


def solve_dp(vehicle: Vehicle, cycle: DriveCycle, soc0: float, soc_points: int | None = None,
             torque_points: int | None = None, config: DPConfig | None = None,
             progress: bool = False) -> DPSolution:
    """Solve the DP problem on ``cycle`` from ``soc0`` and replay the optimal actions.

    ``soc_points`` / ``torque_points`` override those of ``config``. The replayed summary carries
    the extra keys ``dp_cost_cny`` (backward value at SOC0) and ``dp_replay_error_pct``.
    """
    cfg = (config or DPConfig())
    if soc_points is not None or torque_points is not None:
        cfg = replace(cfg, soc_points=soc_points or cfg.soc_points,
                      torque_points=torque_points or cfg.torque_points)
    return solve_dp_each(vehicle, cycle, [soc0], config=cfg, progress=progress)[0]


def solve_dp_each(vehicle: Vehicle, cycle: DriveCycle, soc0s, config: DPConfig | None = None,
                  progress: bool = False) -> list[DPSolution]:
    """:func:`solve_dp` from each SOC0 of ``soc0s``, in order, with one backward pass for all
    whose terminal constraint is the same interval (with the default ``min``, ``free`` or
    ``>=VALUE``: all of them; the backward pass does not depend on SOC0, only the forward pass
    does). Each solution is the one :func:`solve_dp` gives, to the bit; its ``backward_s`` is
    that of the shared pass, which the summary's ``wall_s`` counts in the first solution only."""
    cycle = check_inputs(vehicle, cycle)
    cfg = (config or DPConfig()).resolved(vehicle)
    backs: dict[tuple, _Backward] = {}     # by (SOC points, terminal interval)

    def solve(c: DPConfig, soc0, term):
        key = (c.soc_points, term)
        shared = key in backs
        if not shared:
            backs[key] = _backward_of(vehicle, cycle, c, term, progress)
        return _solve(vehicle, cycle, soc0, c, backs[key], shared)

    out = []
    for soc0 in soc0s:
        soc0 = check_soc0(soc0)
        term = cfg.validate(soc0)
        sol = best = solve(cfg, soc0, term)
        limit = cfg.refine_above_pct
        fine = cfg
        for _ in range(MAX_REFINEMENTS):
            if (limit is None or sol.result.summary["dp_replay_error_pct"] <= limit
                    or 2 * fine.soc_points - 1 > MAX_REFINED_SOC_POINTS):
                break
            fine = replace(fine, soc_points=2 * fine.soc_points - 1)
            try:
                sol = solve(fine, soc0, term)
            except InputError:      # the finer grid would not fit in memory: keep the best
                break
            if _objective_cny(sol.result.summary, cfg) < _objective_cny(best.result.summary, cfg):
                best = sol
        out.append(best)
    return out


def _objective_cny(summary: dict, cfg: DPConfig) -> float:
    """A run's cost on the objective DP minimizes [CNY] (``cfg.objective``). Every grid's replay
    is a sequence of actions the car can drive, so the cheapest is the closest to the optimum."""
    return summary["cost_corrected_cny"] if cfg.objective == "corrected" else summary["cost_cny"]


def cost_to_go(vehicle: Vehicle, cycle: DriveCycle, config: DPConfig | None = None,
               ends=None) -> tuple[np.ndarray, list[np.ndarray]]:
    """DP's backward pass alone (no forward pass, no replay): the SOC grid (S,) [-] and, for
    each trip end in ``ends`` (steps; default: the cycle's end only), the cost-to-go [CNY]
    (end + 1, 2, S) of the trip of the cycle's first ``end`` steps, by step, engine state before
    the step (0 off, 1 on) and SOC, as :attr:`DPSolution.value_cny`. It does not depend on SOC0.
    The control table is computed once for the whole cycle (one compiled program, whatever the
    ends)."""
    cycle = check_inputs(vehicle, cycle)
    cfg = (config or DPConfig()).resolved(vehicle)
    term = cfg.validate(cfg.soc_low)
    n = cycle.time_s.shape[0] - 1
    ends = [n] if ends is None else [int(e) for e in ends]
    if not all(1 <= e <= n for e in ends):
        raise InputError(f"trip ends must lie in [1, {n}] steps, got {ends}")
    table, grid, dt, window, off_idx, start_cny, _ = _cycle_table_of(vehicle, cycle, cfg)
    table = ControlTable(*(np.asarray(t) for t in table))
    veh = vehicle.without_start_fuel
    binds = np.asarray(window_binds_each(veh, table, dt, window))   # once for every trip end
    values = []
    for e in ends:
        part = ControlTable(*(t[:e] for t in table))
        values.append(np.asarray(_backward(veh, cfg, part, grid, dt, window, term, off_idx,
                                           start_cny, False, bool(binds[:e].any()))[0], float))
    return np.asarray(grid, float), values


def _cycle_table_of(vehicle, cycle, cfg: DPConfig):
    """The control table of ``cycle`` and the grid: (table, grid, dt, window, off_idx,
    start_cny, (torque, clutch) of the controls).

    Every compiled DP program takes the vehicle without its start fuel as its static argument
    (:attr:`~phev_ems.vehicle.Vehicle.without_start_fuel`) and the start's cost as the traced
    ``start_cny``: vehicles that differ only in it (compare's starts table) share the programs."""
    ca = cycle_arrays(vehicle, cycle)
    _check_memory(ca.speed_mps.size, cfg)
    dt = ca.dt_s
    torque, clutch = control_grid(vehicle, cfg.torque_points)
    grid = jnp.linspace(cfg.soc_low, cfg.soc_high, cfg.soc_points, dtype=jnp.float32)
    window = (cfg.soc_low, cfg.soc_high)
    table = _cycle_table_jit(vehicle.without_start_fuel, ca.wheel_speed_rad_per_s,
                             ca.demand_torque_nm, torque, clutch, dt)
    off_idx = tuple(int(i) for i in np.flatnonzero(torque == 0.0))
    return table, grid, dt, window, off_idx, float(start_cost_cny(vehicle)), (torque, clutch)


@dataclass(frozen=True)
class _Backward:
    """A backward pass and what its forward passes need (:func:`_backward_of`)."""

    term: tuple
    table: ControlTable
    grid: jax.Array
    dt: float
    window: tuple
    off_idx: tuple
    start_cny: float
    controls: tuple
    value: np.ndarray
    bound: tuple
    bounded: bool
    seconds: float

    @cached_property
    def value_np(self) -> np.ndarray:
        """The cost-to-go in float64 (n + 1, 2, S): one array, shared by every solution of this
        backward pass (their ``value_cny``)."""
        return np.asarray(self.value, float)


def _backward_of(vehicle, cycle, cfg: DPConfig, term, progress) -> _Backward:
    """The control table of ``cycle`` and the backward pass to the terminal interval ``term``."""
    t0 = time.perf_counter()
    table, grid, dt, window, off_idx, start_cny, controls = _cycle_table_of(vehicle, cycle, cfg)
    value, bound, bounded = _backward(vehicle.without_start_fuel, cfg, table, grid, dt, window,
                                      term, off_idx, start_cny, progress)
    return _Backward(term, table, grid, dt, window, off_idx, start_cny, controls, value, bound,
                     bounded, time.perf_counter() - t0)


def _solve(vehicle, cycle, soc0, cfg: DPConfig, b: _Backward, shared=False) -> DPSolution:
    """The forward pass from ``soc0`` on the backward pass ``b`` (of ``cfg``), and its replay;
    ``shared``: ``b`` served an earlier solution, whose ``wall_s`` includes it."""
    t_start = time.perf_counter() - (0.0 if shared else b.seconds)
    torque, clutch = b.controls
    t1 = time.perf_counter()
    u, _ = _forward_jit(vehicle.without_start_fuel, cfg.interpolation == "quadratic", b.bounded,
                        cfg.objective == "corrected", b.off_idx, b.grid, b.value, b.bound,
                        b.table, soc0, b.dt, b.window, b.term, b.start_cny)
    u = np.asarray(u)
    t_fwd = time.perf_counter() - t1
    value_np = b.value_np                                  # (n + 1, 2, S): engine off, on
    grid_np = np.asarray(b.grid, float)
    bound_np = [np.asarray(x, float) for x in b.bound]
    lo, v_lo, hi, v_hi = (x[0] for x in bound_np)
    dp_cost = value_at(grid_np, value_np[0, 0], lo, v_lo[0], hi, v_hi[0], soc0)  # engine off
    if dp_cost >= BIG / 2:
        raise InputError(f"DP found no feasible solution from SOC0 {soc0:g} with terminal "
                         f"constraint '{cfg.terminal}' on this cycle")
    res = _replay(vehicle, cycle, soc0, torque[u], clutch[u], dp_cost, t_start, cfg)
    res.extra.update(dp_backward_s=b.seconds, dp_forward_s=t_fwd, soc_points=cfg.soc_points,
                     torque_points=cfg.torque_points, terminal=cfg.terminal,
                     objective=cfg.objective)
    return DPSolution(grid_np, value_np, torque[u], clutch[u], dp_cost, res, b.seconds, t_fwd,
                      bound_np[0], bound_np[2])


def _replay(vehicle, cycle, soc0, torque, clutch, dp_cost, t_start, cfg) -> SimResult:
    """The optimal actions replayed through :func:`~phev_ems.simulate`, with the DP keys:
    ``dp_cost_cny`` (the backward value at SOC0, of the DP's objective) and
    ``dp_replay_error_pct`` (the replay's cost of that objective relative to it)."""
    res = simulate(vehicle, cycle, ActionSequence.from_arrays(torque, clutch, name="dp"), soc0)
    s = res.summary
    replayed = _objective_cny(s, cfg)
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
