"""Dynamic Programming: the global optimum of the energy-management problem on a known cycle.

A Bellman recursion in the manner of Sundstrom and Guzzella's dpm: SOC is the state, clutch x
engine torque on a grid are the controls, the stage cost is the simulator's step cost (paper
eq. 26), infeasible pairs are excluded, SOC stays in [soc_low, soc_high] on every step and the
terminal constraint is configurable.

* Everything that does not depend on SOC (demand, engine/generator/motor operating points, fuel
  rate, battery terminal power, mechanical feasibility) is computed once per (step, control) with
  the common vectorized :func:`~phev_ems.powertrain.mechanics`; only
  :func:`~phev_ems.powertrain.battery` is evaluated per (SOC grid point, control).
* Backward pass: the cost-to-go is linearly interpolated at the continuous next SOC; next states
  off the grid and infeasible pairs cost ``BIG``. The last step checks the terminal constraint on
  the exact next SOC (no interpolation), which removes the terminal border error; the grid study
  (``phev-ems dp-study``) shows the remaining grid dependence.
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


def _interp(values, soc, soc0, dsoc, quadratic=True):
    """Cost-to-go at ``soc`` from its grid values; BIG off the grid.

    Linear interpolation, corrected by the local quadratic through the nearest grid point and its
    two neighbours and clipped to their range. Plain linear interpolation of a convex cost-to-go
    overestimates it by ~curvature * dsoc * |dSOC| on every step, an error that accumulates over
    thousands of steps (about 1 % on 3xWLTC at 61 SOC points); the quadratic term removes the
    first-order part. Where a neighbour is infeasible (>= BIG / 2) it falls back to linear.
    """
    n = values.shape[0]
    u = (soc - soc0) / dsoc
    inside = (u >= -1e-4) & (u <= n - 1 + 1e-4)
    u = jnp.clip(u, 0.0, n - 1.0)
    i = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, n - 2)
    f = u - i
    lin = values[i] * (1.0 - f) + values[i + 1] * f
    if not quadratic:
        return jnp.where(inside, lin, BIG)
    j = jnp.clip(jnp.round(u).astype(jnp.int32), 1, n - 2)
    g = u - j
    vm, v0, vp = values[j - 1], values[j], values[j + 1]
    quad = v0 + 0.5 * g * (vp - vm) + 0.5 * g * g * (vp - 2.0 * v0 + vm)
    quad = jnp.clip(quad, jnp.minimum(jnp.minimum(vm, v0), vp), jnp.maximum(jnp.maximum(vm, v0), vp))
    finite = jnp.maximum(jnp.maximum(vm, v0), vp) < BIG / 2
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
    ok = b.ok & (b.soc_next >= window[0] - 1e-6) & (b.soc_next <= window[1] + 1e-6)
    q = c + future(b.soc_next)
    return jnp.where(ok & (c < BIG), jnp.minimum(q, BIG), BIG)


def _terminal_fn(lo, hi):
    def term(soc):
        return jnp.where((soc >= lo - 1e-6) & (soc <= hi + 1e-6), 0.0, BIG)
    return term


def _backward_chunk(veh, quadratic, grid, p_on, c_on, p_off, c_off, v_next, dt_s, window):
    """Backward recursion over a chunk of steps (arrays of shape (C, U)), from its last step."""
    soc0, dsoc = grid[0], (grid[-1] - grid[0]) / (grid.shape[0] - 1)

    def body(v, tables):
        q = _q_values(veh, grid, *tables, dt_s, window,
                      lambda s: _interp(v, s, soc0, dsoc, quadratic))
        v_new = jnp.min(q, axis=1)
        return v_new, v_new

    v_first, vs = jax.lax.scan(body, v_next, (p_on, c_on, p_off, c_off), reverse=True)
    return v_first, vs


_backward_chunk_jit = jax.jit(_backward_chunk, static_argnums=(0, 1))
_stage_tables_jit = jax.jit(_stage_tables, static_argnums=0)


def _forward(veh, quadratic, grid, values, p_on, c_on, p_off, c_off, soc_start, dt_s, window,
             term_lo_hi):
    """Forward pass from the actual SOC0: index of the best control on every step."""
    soc0, dsoc = grid[0], (grid[-1] - grid[0]) / (grid.shape[0] - 1)
    n = p_on.shape[0]
    term = _terminal_fn(*term_lo_hi)

    def body(soc, x):
        k, a, b, c, d, v_next = x
        q = _q_values(veh, soc[None], a, b, c, d, dt_s, window,
                      lambda s: jnp.where(k == n - 1, term(s),
                                          _interp(v_next, s, soc0, dsoc, quadratic)))[0]
        u = jnp.argmin(q)
        regen = soc < veh.battery.soc_max
        p = jnp.where(regen, a[u], c[u])
        soc_next = battery(veh, soc, p, dt_s).soc_next
        return soc_next, (u, q[u])

    xs = (jnp.arange(n), p_on, c_on, p_off, c_off, values[1:])
    _, (u, q) = jax.lax.scan(body, jnp.asarray(soc_start, jnp.float32), xs)
    return u, q


_forward_jit = jax.jit(_forward, static_argnums=(0, 1))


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

    # Last step: exact terminal constraint at the continuous next SOC.
    term = _terminal_fn(term_lo, term_hi)
    last = [t[n - 1] for t in tables]
    v_last = _last_step_values_jit(vehicle, grid, *last, dt, window, term_lo, term_hi)
    v_terminal = term(grid)

    # Steps n-2 .. 0 in chunks of CHUNK steps; the first chunk is padded at its start with
    # neutral steps (zero power, zero cost) whose values are discarded.
    m = n - 1
    n_chunks = max(1, math.ceil(m / CHUNK)) if m > 0 else 0
    pad = n_chunks * CHUNK - m
    padded = [jnp.concatenate([jnp.zeros((pad, t.shape[1]), t.dtype), t[: n - 1]]) for t in tables]
    values = [None] * n_chunks
    v = v_last
    bar = _progress(n_chunks, progress, cfg)
    for j in reversed(range(n_chunks)):
        sl = slice(j * CHUNK, (j + 1) * CHUNK)
        v, vs = _backward_chunk_jit(vehicle, quad, grid, *(t[sl] for t in padded), v, dt, window)
        values[j] = vs
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    if n_chunks:
        v_all = jnp.concatenate(values)[pad:]
        value = jnp.concatenate([v_all, v_last[None], v_terminal[None]])
    else:
        value = jnp.stack([v_last, v_terminal])
    value = jax.block_until_ready(value)
    t_back = time.perf_counter() - t_start

    t1 = time.perf_counter()
    u, _ = _forward_jit(vehicle, quad, grid, value, *tables, soc0, dt, window, (term_lo, term_hi))
    u = np.asarray(u)
    t_fwd = time.perf_counter() - t1
    value_np = np.asarray(value, float)
    grid_np = np.asarray(grid, float)
    dp_cost = float(np.interp(soc0, grid_np, value_np[0]))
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
    return DPSolution(grid_np, value_np, torque[u], clutch[u], dp_cost, res, t_back, t_fwd)


def _last_step_values(veh, grid, p_on, c_on, p_off, c_off, dt, window, lo, hi):
    """Cost-to-go at the last step: the exact terminal constraint on the continuous next SOC."""
    q = _q_values(veh, grid, p_on, c_on, p_off, c_off, dt, window, _terminal_fn(lo, hi))
    return jnp.min(q, axis=-1)


_last_step_values_jit = jax.jit(_last_step_values, static_argnums=0)


def _progress(total: int, enabled: bool, cfg: DPConfig):
    if not enabled or total < 2:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=f"DP backward {cfg.soc_points}x{cfg.torque_points}x2",
                unit="chunk", leave=False)
