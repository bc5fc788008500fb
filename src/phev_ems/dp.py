"""Dynamic Programming: the global optimum of the energy-management problem on a known cycle.

A Bellman recursion in the manner of Sundstrom and Guzzella's dpm: SOC is the state, clutch x
engine torque on a grid are the controls, the stage cost is the simulator's step cost (paper
eq. 26), infeasible pairs are excluded, SOC stays in [soc_low, soc_high] on every step and the
terminal constraint is configurable.

* Everything that does not depend on SOC (demand, engine/generator/motor operating points, fuel
  rate, battery terminal power, mechanical feasibility) is computed once per (step, control) with
  the common vectorized :func:`~phev_ems.powertrain.mechanics`; only
  :func:`~phev_ems.powertrain.battery` is evaluated per (SOC grid point, control).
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

from .cycles import DriveCycle
from .errors import InputError
from .powertrain import battery, mechanics, step_cost_cny
from .powertrain.step import TORQUE_TOL_NM
from .simulation import SimResult, check_soc0, cycle_arrays, simulate
from .strategies import ActionSequence
from .vehicle import Vehicle

BIG = 1.0e6
"""Cost of an infeasible (step, SOC, control) [CNY]; finite so interpolation stays defined."""
CHUNK = 450
"""Backward-pass steps per compiled chunk (the progress bar advances per chunk)."""
SOC_TOL = 1e-6
"""Tolerance of the SOC window and terminal constraints [-]."""
EDGE_TOL = 5e-7
"""A bound this close to a grid point or window edge is taken as on it [-]: a grid point this far
outside the feasible interval still counts as feasible (it is, within ``SOC_TOL``); farther out
the interpolation replaces it by the bound."""


@dataclass(frozen=True)
class DPConfig:
    """Grids and constraints of the DP problem."""

    soc_points: int = 61
    """SOC grid points over [soc_low, soc_high] (paper: 61)."""
    torque_points: int = 121
    """Engine torque grid points over [0, max torque]; torque 0 = engine off (paper: 121)."""
    soc_low: float = 0.3
    """Lower SOC bound, held on every step [-]."""
    soc_high: float = 0.9
    """Upper SOC bound, held on every step [-]."""
    terminal: str = "min"
    """Terminal constraint: ``min`` (SOC_N >= soc_low), ``free``, ``>=VALUE`` or ``band:WIDTH``
    (|SOC_N - SOC0| <= WIDTH)."""
    interpolation: str = "quadratic"
    """Cost-to-go interpolation: ``linear`` (as in dpm) or ``quadratic`` (linear plus a clipped
    local quadratic correction, see :func:`_interp`; 4x smaller replay error at 61 points)."""

    def validate(self, soc0: float) -> tuple[float, float]:
        """Check the configuration; returns the terminal SOC interval (lo, hi)."""
        if self.soc_points < 3:
            raise InputError("DP needs at least 3 SOC grid points")
        if self.torque_points < 2:
            raise InputError("DP needs at least 2 engine torque grid points")
        if not 0.0 < self.soc_low < self.soc_high < 1.0:
            raise InputError("DP SOC window must satisfy 0 < soc_low < soc_high < 1")
        if not self.soc_low <= soc0 <= self.soc_high:
            raise InputError(f"soc0 = {soc0:g} is outside the DP SOC window "
                             f"[{self.soc_low:g}, {self.soc_high:g}]")
        if self.interpolation not in ("linear", "quadratic"):
            raise InputError(f"unknown DP interpolation '{self.interpolation}' (linear, quadratic)")
        t = str(self.terminal).strip().lower()
        try:
            if t == "min":
                lo, hi = self.soc_low, self.soc_high
            elif t == "free":
                lo, hi = -math.inf, math.inf
            elif t.startswith(">="):
                lo, hi = float(t[2:]), math.inf
            elif t.startswith("band:"):
                w = float(t[5:])
                if w <= 0:
                    raise ValueError
                lo, hi = soc0 - w, soc0 + w
            else:
                raise ValueError
        except ValueError:
            raise InputError(f"unknown terminal constraint '{self.terminal}' "
                             "(min, free, >=VALUE or band:WIDTH)") from None
        if lo > self.soc_high or hi < self.soc_low:
            raise InputError(f"terminal constraint '{self.terminal}' is outside the SOC window")
        return lo, hi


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


def control_grid(veh: Vehicle, torque_points: int):
    """(engine torque [N m], clutch) of every control: clutch open first, so ties prefer it."""
    t = np.linspace(0.0, float(veh.engine.max_torque_nm), torque_points)
    torque = np.concatenate([t, t]).astype(np.float32)
    clutch = np.concatenate([np.zeros_like(t), np.ones_like(t)]).astype(np.float32)
    return torque, clutch


def _stage_tables(veh: Vehicle, wheel, demand, torque, clutch, dt_s):
    """SOC-independent part per (step, control): battery power with and without regeneration,
    stage cost and mechanical feasibility."""
    w = wheel[:, None]
    d = demand[:, None]
    tables = []
    for regen in (True, False):
        m = mechanics(veh, w, d, torque[None, :], clutch[None, :], regen)
        ok = m.engine_ok & (m.shortfall_nm <= TORQUE_TOL_NM)
        cost = step_cost_cny(veh, m.fuel_rate_g_per_s, m.battery_power_w, dt_s)
        tables.append((m.battery_power_w, jnp.where(ok, cost, BIG)))
    (p_on, c_on), (p_off, c_off) = tables
    return p_on, c_on, p_off, c_off


def _interp(values, soc, soc0, dsoc, quadratic=True, bounds=None):
    """Cost-to-go at ``soc`` from its grid values; BIG off the grid or outside ``bounds``.

    Linear interpolation, corrected by the local quadratic through the nearest grid point and its
    two neighbours and clipped to their range. Plain linear interpolation of a convex cost-to-go
    overestimates it by ~curvature * dsoc * |dSOC| on every step, an error that accumulates over
    thousands of steps (about 1 % on 3xWLTC at 61 SOC points); the quadratic term removes the
    first-order part.

    ``bounds = (lo, v_lo, hi, v_hi)`` is the exact feasible SOC interval of this step and the
    cost-to-go at its ends (boundary-line method, see :func:`_bounds_newton`). Outside it the
    value is BIG; in a cell cut by a bound, the infeasible grid end is replaced by the bound and
    its value, and the quadratic correction is used only where all three grid points are inside
    the interval. Without it, a cell between an infeasible (BIG) and a feasible grid point would
    blend them into a huge but "finite" value: a soft penalty that smears the constraint and that
    the clipped quadratic turns into free SOC (a whole cell per step) next to the wall.
    """
    n = values.shape[0]
    u = (soc - soc0) / dsoc
    if bounds is None:
        inside = (u >= -1e-4) & (u <= n - 1 + 1e-4)
        u = jnp.clip(u, 0.0, n - 1.0)
    else:
        lo, v_lo, hi, v_hi = bounds
        u_lo = jnp.maximum((lo - soc0) / dsoc, 0.0)
        u_hi = jnp.minimum((hi - soc0) / dsoc, n - 1.0)
        inside = (u >= u_lo - 1e-4) & (u <= u_hi + 1e-4)
        u = jnp.clip(u, u_lo, u_hi)
    i = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, n - 2)
    f = u - i
    va, vb = values[i], values[i + 1]
    if bounds is not None:
        # First and last grid points inside [lo, hi]; a cell cut by a bound interpolates between
        # the bound and its feasible grid end (scalars first, so the per-point work stays small).
        e = EDGE_TOL / dsoc
        ia = jnp.ceil(u_lo - e).astype(jnp.int32)
        ib = jnp.floor(u_hi + e).astype(jnp.int32)
        r_lo = 1.0 / jnp.maximum(ia - u_lo, 1e-6)
        r_hi = 1.0 / jnp.maximum(u_hi - ib, 1e-6)
        r_both = 1.0 / jnp.maximum(u_hi - u_lo, 1e-6)
        a_out = i < ia
        b_out = i + 1 > ib
        f = jnp.where(a_out, (u - u_lo) * jnp.where(b_out, r_both, r_lo),
                      jnp.where(b_out, (u - ib) * r_hi, f))
        va = jnp.where(a_out, v_lo, va)
        vb = jnp.where(b_out, v_hi, vb)
    lin = va * (1.0 - f) + vb * f
    if not quadratic:
        return jnp.where(inside, lin, BIG)
    j = jnp.clip(jnp.round(u).astype(jnp.int32), 1, n - 2)
    g = u - j
    vm, v0, vp = values[j - 1], values[j], values[j + 1]
    quad = v0 + 0.5 * g * (vp - vm) + 0.5 * g * g * (vp - 2.0 * v0 + vm)
    quad = jnp.clip(quad, jnp.minimum(jnp.minimum(vm, v0), vp), jnp.maximum(jnp.maximum(vm, v0), vp))
    finite = jnp.maximum(jnp.maximum(vm, v0), vp) < BIG / 2
    if bounds is not None:
        finite = finite & (j - 1 >= ia) & (j + 1 <= ib)
    v = jnp.where(finite, quad, lin)
    return jnp.where(inside, v, BIG)


def _q_values(veh, soc, p_on, c_on, p_off, c_off, dt_s, window, future):
    """Total cost of each control at each SOC: stage cost + cost-to-go of the next SOC.

    ``soc`` has shape (S,) and the tables (U,); ``future(soc_next)`` gives the cost-to-go.
    """
    s = soc[:, None]
    regen = s < veh.battery.soc_max
    p = jnp.where(regen, p_on[None, :], p_off[None, :])
    c = jnp.where(regen, c_on[None, :], c_off[None, :])
    b = battery(veh, s, p, dt_s)
    ok = b.ok & (b.soc_next >= window[0] - SOC_TOL) & (b.soc_next <= window[1] + SOC_TOL)
    q = c + future(b.soc_next)
    return jnp.where(ok & (c < BIG), jnp.minimum(q, BIG), BIG)


def _terminal_fn(lo, hi):
    def term(soc):
        return jnp.where((soc >= lo - SOC_TOL) & (soc <= hi + SOC_TOL), 0.0, BIG)
    return term


def _bounds_newton(veh, lo1, hi1, s_lo, s_hi, p_on, c_on, p_off, c_off, dt_s, window):
    """One Newton step, from ``s_lo`` / ``s_hi``, for the feasible SOC interval [lo, hi] of a step
    given that of the next step, [lo1, hi1].

    ``lo`` solves ``max_u soc_next(lo, u) = lo1`` (the most-charging feasible control) and ``hi``
    solves ``min_u soc_next(hi, u) = hi1`` (the most-discharging one), with unit slope:
    d soc_next / d soc = 1 - O(1e-4), so one step from ``lo1`` / ``hi1`` is off by ~3e-7 (on the
    safe side) and a second one by float32 rounding. Both are clipped to the window. Where no
    control is feasible at the start point the bound stays there; its value is then BIG.
    """
    s = jnp.stack([s_lo, s_hi])[:, None]
    regen = s < veh.battery.soc_max
    p = jnp.where(regen, p_on[None, :], p_off[None, :])
    c = jnp.where(regen, c_on[None, :], c_off[None, :])
    b = battery(veh, s, p, dt_s)
    ok = b.ok & (c < BIG)
    up = jnp.max(jnp.where(ok[0] & (b.soc_next[0] <= hi1 + SOC_TOL), b.soc_next[0], -jnp.inf))
    down = jnp.min(jnp.where(ok[1] & (b.soc_next[1] >= lo1 - SOC_TOL), b.soc_next[1], jnp.inf))
    lo = jnp.where(jnp.isfinite(up), s_lo + (lo1 - up), s_lo)
    hi = jnp.where(jnp.isfinite(down), s_hi + (hi1 - down), s_hi)
    lo = jnp.clip(lo, window[0], window[1]).astype(jnp.float32)
    hi = jnp.clip(hi, window[0], window[1]).astype(jnp.float32)
    return lo, hi


def _window_binds(veh, p_on, c_on, p_off, c_off, dt_s, window):
    """Whether the feasible interval can leave the window edges on some step (tables of shape
    (N, U)). It cannot if on every step, started at the lower (upper) edge, some feasible control
    keeps the SOC within ``EDGE_TOL`` below (above) it: then, with the terminal interval equal to
    the window, every step's feasible interval is the window and the bounds need no tracking.

    Cheap: per step only the most-charging (most-discharging) control that the battery accepts
    with a margin is checked, through :func:`~phev_ems.powertrain.battery`. The margin makes the
    test err only towards "binds" (exact tracking), never the other way.
    """
    b = veh.battery
    q = b.capacity_c / dt_s
    binds = []
    for edge, charging in ((window[0], True), (window[1], False)):
        s = jnp.float32(edge)
        regen = s < b.soc_max
        p = jnp.where(regen, p_on, p_off)
        c = jnp.where(regen, c_on, c_off)
        voc = b.ocv_v(s)
        if charging:  # the battery accepts p >= p_lim (current limit); take the smallest p
            i = jnp.minimum(b.max_charge_current_a, (1.0 - s) * q)
            p_lim = -(voc * i + b.r_charge_ohm(s) * i * i) * (1.0 - 1e-5)
            cand = jnp.min(jnp.where((c < BIG) & (p >= p_lim), p, jnp.inf), axis=1)
        else:  # p <= p_lim (current / SOC limit, peak power); take the largest p
            r = b.r_discharge_ohm(s)
            i = jnp.minimum(b.max_discharge_current_a, jnp.maximum((s - b.soc_min) * q, 0.0))
            p_lim = jnp.where(i < voc / (2.0 * r), voc * i - r * i * i, voc * voc / (4.0 * r))
            p_lim = p_lim * (1.0 - 1e-5)
            cand = jnp.max(jnp.where((c < BIG) & (p <= p_lim), p, -jnp.inf), axis=1)
        ok_cand = jnp.isfinite(cand)
        bs = battery(veh, s, jnp.where(ok_cand, cand, 0.0), dt_s)
        inside = (bs.soc_next >= window[0] - SOC_TOL) & (bs.soc_next <= window[1] + SOC_TOL)
        holds = (bs.soc_next >= s - EDGE_TOL) if charging else (bs.soc_next <= s + EDGE_TOL)
        binds.append(jnp.any(~(ok_cand & bs.ok & inside & holds)))
    return binds[0] | binds[1]


_window_binds_jit = jax.jit(_window_binds, static_argnums=0)


def _step_values(veh, grid, tables, dt_s, window, nxt_bounds, future, bounded=True):
    """One Bellman step: cost-to-go on the grid, and the exact feasible SOC interval of the step
    with the cost-to-go at its ends (boundary-line method). ``bounded=False``: the interval is
    known to be the window (see :func:`_window_binds`)."""
    lo1, hi1 = nxt_bounds[0], nxt_bounds[2]
    v = jnp.min(_q_values(veh, grid, *tables, dt_s, window, future), axis=1)
    if not bounded:
        return v, (lo1, v[0], hi1, v[-1])
    lo, hi = _bounds_newton(veh, lo1, hi1, lo1, hi1, *tables, dt_s, window)

    # The bounds need refining, and their values computing, only where one is inside the window.
    def refine():
        lo2, hi2 = _bounds_newton(veh, lo1, hi1, lo, hi, *tables, dt_s, window)
        vb = jnp.min(_q_values(veh, jnp.stack([lo2, hi2]), *tables, dt_s, window, future), axis=1)
        return lo2, vb[0], hi2, vb[1]

    active = (lo > grid[0] + EDGE_TOL) | (hi < grid[-1] - EDGE_TOL)
    bnd = jax.lax.cond(active, refine, lambda: (lo, v[0], hi, v[-1]))
    return v, bnd


def _backward_chunk(veh, quadratic, bounded, grid, p_on, c_on, p_off, c_off, v_next, bounds_next,
                    dt_s, window):
    """Backward recursion over a chunk of steps (arrays of shape (C, U)), from its last step."""
    soc0, dsoc = grid[0], (grid[-1] - grid[0]) / (grid.shape[0] - 1)

    def body(carry, tables):
        v, bnd = carry
        v_new, bnd_new = _step_values(veh, grid, tables, dt_s, window, bnd,
                                      lambda s: _interp(v, s, soc0, dsoc, quadratic,
                                                        bnd if bounded else None), bounded)
        return (v_new, bnd_new), (v_new, bnd_new)

    first, (vs, bs) = jax.lax.scan(body, (v_next, bounds_next), (p_on, c_on, p_off, c_off),
                                   reverse=True)
    return first, vs, bs


_backward_chunk_jit = jax.jit(_backward_chunk, static_argnums=(0, 1, 2))
_stage_tables_jit = jax.jit(_stage_tables, static_argnums=0)


def _forward(veh, quadratic, bounded, grid, values, bounds, p_on, c_on, p_off, c_off, soc_start,
             dt_s, window, term_lo_hi):
    """Forward pass from the actual SOC0: index of the best control on every step."""
    soc0, dsoc = grid[0], (grid[-1] - grid[0]) / (grid.shape[0] - 1)
    n = p_on.shape[0]
    term = _terminal_fn(*term_lo_hi)

    def body(soc, x):
        k, a, b, c, d, v_next, bnd = x
        q = _q_values(veh, soc[None], a, b, c, d, dt_s, window,
                      lambda s: jnp.where(k == n - 1, term(s),
                                          _interp(v_next, s, soc0, dsoc, quadratic,
                                                  bnd if bounded else None)))[0]
        u = jnp.argmin(q)
        regen = soc < veh.battery.soc_max
        p = jnp.where(regen, a[u], c[u])
        soc_next = battery(veh, soc, p, dt_s).soc_next
        return soc_next, (u, q[u])

    xs = (jnp.arange(n), p_on, c_on, p_off, c_off, values[1:], tuple(x[1:] for x in bounds))
    _, (u, q) = jax.lax.scan(body, jnp.asarray(soc_start, jnp.float32), xs)
    return u, q


_forward_jit = jax.jit(_forward, static_argnums=(0, 1, 2))


def solve_dp(vehicle: Vehicle, cycle: DriveCycle, soc0: float, soc_points: int | None = None,
             torque_points: int | None = None, config: DPConfig | None = None,
             progress: bool = False) -> DPSolution:
    """Solve the DP problem on ``cycle`` from ``soc0`` and replay the optimal actions.

    ``soc_points`` / ``torque_points`` override those of ``config``. The replayed summary carries
    the extra keys ``dp_cost_cny`` (backward value at SOC0) and ``dp_replay_error_pct``.
    """
    cfg = config or DPConfig()
    if soc_points is not None or torque_points is not None:
        cfg = replace(cfg, soc_points=soc_points or cfg.soc_points,
                      torque_points=torque_points or cfg.torque_points)
    soc0 = check_soc0(soc0)
    term_lo, term_hi = cfg.validate(soc0)
    t_start = time.perf_counter()
    ca = cycle_arrays(vehicle, cycle)
    dt = ca.dt_s
    n = ca.speed_mps.size
    torque, clutch = control_grid(vehicle, cfg.torque_points)
    grid = jnp.linspace(cfg.soc_low, cfg.soc_high, cfg.soc_points, dtype=jnp.float32)
    window = (cfg.soc_low, cfg.soc_high)
    quad = cfg.interpolation == "quadratic"
    tables = _stage_tables_jit(vehicle, jnp.asarray(ca.wheel_speed_rad_per_s, jnp.float32),
                               jnp.asarray(ca.demand_torque_nm, jnp.float32), jnp.asarray(torque),
                               jnp.asarray(clutch), dt)

    # Last step: exact terminal constraint at the continuous next SOC. Every step also carries
    # its exact feasible SOC interval and the cost-to-go at its ends (boundary-line method).
    term = _terminal_fn(term_lo, term_hi)
    last = [t[n - 1] for t in tables]
    v_last, b_last = _last_step_values_jit(vehicle, grid, *last, dt, window, term_lo, term_hi)
    v_terminal = term(grid)
    b_terminal = (max(term_lo, cfg.soc_low), 0.0, min(term_hi, cfg.soc_high), 0.0)
    # Track the feasible interval only if it can differ from the window (the default problem
    # never needs it: its terminal bound is the window edge, which every step can hold).
    bounded = (b_terminal[0] > cfg.soc_low + EDGE_TOL or b_terminal[2] < cfg.soc_high - EDGE_TOL
               or bool(_window_binds_jit(vehicle, *tables, dt, window)))

    # Steps n-2 .. 0 in chunks of CHUNK steps; the first chunk is padded at its start with
    # neutral steps (zero power, zero cost) whose values are discarded.
    m = n - 1
    n_chunks = max(1, math.ceil(m / CHUNK)) if m > 0 else 0
    pad = n_chunks * CHUNK - m
    padded = [jnp.concatenate([jnp.zeros((pad, t.shape[1]), t.dtype), t[: n - 1]]) for t in tables]
    values, bounds = [None] * n_chunks, [None] * n_chunks
    v, bnd = v_last, b_last
    bar = _progress(n_chunks, progress, cfg)
    for j in reversed(range(n_chunks)):
        sl = slice(j * CHUNK, (j + 1) * CHUNK)
        (v, bnd), vs, bs = _backward_chunk_jit(vehicle, quad, bounded, grid,
                                               *(t[sl] for t in padded), v, bnd, dt, window)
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
    value = jax.block_until_ready(value)
    t_back = time.perf_counter() - t_start

    t1 = time.perf_counter()
    u, _ = _forward_jit(vehicle, quad, bounded, grid, value, bound, *tables, soc0, dt, window,
                        (term_lo, term_hi))
    u = np.asarray(u)
    t_fwd = time.perf_counter() - t1
    value_np = np.asarray(value, float)
    grid_np = np.asarray(grid, float)
    bound_np = [np.asarray(x, float) for x in bound]
    dp_cost = _value_at(grid_np, value_np[0], *(x[0] for x in bound_np), soc0)
    if dp_cost >= BIG / 2:
        raise InputError(f"DP found no feasible solution from SOC0 {soc0:g} with terminal "
                         f"constraint '{cfg.terminal}' on this cycle")

    seq = ActionSequence.from_arrays(torque[u], clutch[u], name="dp")
    res = simulate(vehicle, cycle, seq, soc0)
    res.summary["wall_s"] = time.perf_counter() - t_start
    res.summary["dp_cost_cny"] = dp_cost
    res.summary["dp_replay_error_pct"] = abs(res.summary["cost_cny"] - dp_cost) / abs(dp_cost) * 100
    res.extra.update(dp_backward_s=t_back, dp_forward_s=t_fwd, soc_points=cfg.soc_points,
                     torque_points=cfg.torque_points, terminal=cfg.terminal)
    return DPSolution(grid_np, value_np, torque[u], clutch[u], dp_cost, res, t_back, t_fwd,
                      bound_np[0], bound_np[2])


def _last_step_values(veh, grid, p_on, c_on, p_off, c_off, dt, window, lo, hi):
    """Cost-to-go at the last step: the exact terminal constraint on the continuous next SOC.

    Also returns the feasible interval of the last step and the values at its ends."""
    lo = jnp.clip(jnp.float32(lo), window[0], window[1])
    hi = jnp.clip(jnp.float32(hi), window[0], window[1])
    zero = jnp.float32(0.0)
    return _step_values(veh, grid, (p_on, c_on, p_off, c_off), dt, window, (lo, zero, hi, zero),
                        _terminal_fn(lo, hi))


_last_step_values_jit = jax.jit(_last_step_values, static_argnums=0)


def _value_at(grid, values, lo, v_lo, hi, v_hi, soc):
    """Cost-to-go at ``soc`` [CNY] (float64, linear, inside the feasible interval [lo, hi] with
    the bound values at its ends; np.interp on the grid where both cell ends are feasible)."""
    if soc < lo - SOC_TOL or soc > hi + SOC_TOL:
        return BIG
    keep = (grid >= lo - EDGE_TOL) & (grid <= hi + EDGE_TOL)
    x, y = grid[keep], values[keep]
    if x.size == 0 or x[0] > lo + EDGE_TOL:
        x, y = np.concatenate([[lo], x]), np.concatenate([[v_lo], y])
    if x[-1] < hi - EDGE_TOL:
        x, y = np.concatenate([x, [hi]]), np.concatenate([y, [v_hi]])
    return float(np.interp(min(max(soc, lo), hi), x, y))


def _progress(total: int, enabled: bool, cfg: DPConfig):
    if not enabled or total < 2:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=f"DP backward {cfg.soc_points}x{cfg.torque_points}x2",
                unit="chunk", leave=False)
