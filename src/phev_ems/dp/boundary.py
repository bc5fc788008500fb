"""The boundary-line method (Sundstrom, Ambuhl and Guzzella 2010): the exact feasible SOC interval
of every step, tracked backwards from the terminal constraint."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..powertrain.battery import battery, power_limits
from ..powertrain.controls import ControlTable, at_soc, battery_request_w
from .problem import EDGE_TOL, SOC_TOL


def bounds_newton(veh, lo1, hi1, s_lo, s_hi, table: ControlTable, dt_s, window):
    """One Newton step, from ``s_lo`` / ``s_hi``, for the feasible SOC interval [lo, hi] of a step
    given that of the next step, [lo1, hi1].

    ``lo`` solves ``max_u soc_next(lo, u) = lo1`` (the most-charging feasible control) and ``hi``
    solves ``min_u soc_next(hi, u) = hi1`` (the most-discharging one), with unit slope:
    d soc_next / d soc = 1 - O(1e-4), so one step from ``lo1`` / ``hi1`` is off by ~3e-7 (on the
    safe side) and a second one by float32 rounding. Both are clipped to the window. Where no
    control is feasible at the start point the bound stays there; its value is then BIG.
    """
    s = jnp.stack([s_lo, s_hi])[:, None]
    a = at_soc(veh, table, s, dt_s)
    nxt = a.batt.soc_next
    up = jnp.max(jnp.where(a.feasible[0] & (nxt[0] <= hi1 + SOC_TOL), nxt[0], -jnp.inf))
    down = jnp.min(jnp.where(a.feasible[1] & (nxt[1] >= lo1 - SOC_TOL), nxt[1], jnp.inf))
    lo = jnp.where(jnp.isfinite(up), s_lo + (lo1 - up), s_lo)
    hi = jnp.where(jnp.isfinite(down), s_hi + (hi1 - down), s_hi)
    lo = jnp.clip(lo, window[0], window[1]).astype(jnp.float32)
    hi = jnp.clip(hi, window[0], window[1]).astype(jnp.float32)
    return lo, hi


def _window_binds(veh, table: ControlTable, dt_s, window):
    """Whether the feasible interval can leave the window edges on some step (tables of shape
    (N, U)): :func:`window_binds_each` on any step."""
    return jnp.any(_window_binds_each(veh, table, dt_s, window))


def _window_binds_each(veh, table: ControlTable, dt_s, window):
    """Whether the feasible interval can leave the window edges, step by step (N,). It cannot
    if on every step, started at the lower (upper) edge, some feasible control keeps the SOC
    within ``EDGE_TOL`` below (above) it: then, with the terminal interval equal to the window,
    every step's feasible interval is the window and the bounds need no tracking.

    Cheap: per step only the most-charging (most-discharging) control that the battery accepts
    with a margin (its power limits, :func:`~phev_ems.powertrain.battery.power_limits`) is
    checked, through :func:`~phev_ems.powertrain.battery.battery`. The margin makes the test err
    only towards "binds" (exact tracking), never the other way.
    """
    binds = []
    for edge, charging in ((window[0], True), (window[1], False)):
        s = jnp.float32(edge)
        p = battery_request_w(veh, table, s)
        p_charge, p_discharge = power_limits(veh, s, dt_s)
        if charging:  # the battery accepts p >= p_charge; take the smallest such p
            p_lim = p_charge * (1.0 - 1e-5)
            cand = jnp.min(jnp.where(table.drive_ok & (p >= p_lim), p, jnp.inf), axis=1)
        else:  # p <= p_discharge; take the largest
            p_lim = p_discharge * (1.0 - 1e-5)
            cand = jnp.max(jnp.where(table.drive_ok & (p <= p_lim), p, -jnp.inf), axis=1)
        ok_cand = jnp.isfinite(cand)
        bs = battery(veh, s, jnp.where(ok_cand, cand, 0.0), dt_s)
        inside = (bs.soc_next >= window[0] - SOC_TOL) & (bs.soc_next <= window[1] + SOC_TOL)
        holds = (bs.soc_next >= s - EDGE_TOL) if charging else (bs.soc_next <= s + EDGE_TOL)
        binds.append(~(ok_cand & bs.ok & inside & holds))
    return binds[0] | binds[1]


window_binds = jax.jit(_window_binds, static_argnums=0)
window_binds_each = jax.jit(_window_binds_each, static_argnums=0)
