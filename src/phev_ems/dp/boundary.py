"""The boundary-line method (Sundstrom, Ambuhl and Guzzella 2010): the exact feasible SOC interval
of every step, tracked backwards from the terminal constraint."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from ..powertrain.battery import battery, power_limits
from ..powertrain.controls import ControlTable, at_soc, battery_request_w
from .problem import EDGE_TOL, SOC_TOL

BISECTIONS = 24
"""Bisection steps for a lower bound set by the battery's power rather than by the SOC it can
reach: the window (0.6 wide) to 4e-8 [-]."""


def _reaches(veh, s, lo1, hi1, table: ControlTable, dt_s):
    """Whether some control is feasible at SOC ``s`` (scalar) and lands in [lo1, hi1]."""
    a = at_soc(veh, table, jnp.reshape(s, (1, 1)), dt_s)
    nxt = a.batt.soc_next[0]
    return jnp.any(a.feasible[0] & (nxt >= lo1 - SOC_TOL) & (nxt <= hi1 + SOC_TOL))


def _lowest_reaching(veh, below, above, lo1, hi1, table: ControlTable, dt_s):
    """Bisection for the lowest SOC from which :func:`_reaches` holds, between ``below`` (where
    it does not) and ``above`` (where it does); returns a SOC where it holds, within
    (above - below) / 2**BISECTIONS of the edge."""
    def body(_, ab):
        a, b = ab
        m = 0.5 * (a + b)
        ok = _reaches(veh, m, lo1, hi1, table, dt_s)
        return jnp.where(ok, a, m), jnp.where(ok, m, b)
    return jax.lax.fori_loop(0, BISECTIONS, body, (below, above))[1]


def bounds_newton(veh, lo1, hi1, s_lo, s_hi, table: ControlTable, dt_s, window):
    """One Newton step, from ``s_lo`` / ``s_hi``, for the feasible SOC interval [lo, hi] of a step
    given that of the next step, [lo1, hi1].

    ``lo`` solves ``max_u soc_next(lo, u) = lo1`` (the most-charging feasible control) and ``hi``
    solves ``min_u soc_next(hi, u) = hi1`` (the most-discharging one), with unit slope:
    d soc_next / d soc = 1 - O(1e-4), so one step from ``lo1`` / ``hi1`` is off by ~3e-7 (on the
    safe side) and a second one by float32 rounding. Both are clipped to the window.

    The lower bound can also be set by the battery's power: below some SOC its voltage is too
    low for the power a demand beyond the engine-generator needs, and no control is feasible at
    all (an aggressive trip started near the floor). There the unit-slope step does not apply
    (or lands where nothing is feasible), and ``lo`` is found by bisection between that point and
    the upper edge (:func:`_lowest_reaching`): the lowest SOC from which some feasible control
    lands in [lo1, hi1]. Until stop 41 ``lo`` stayed on the infeasible point, with the value BIG,
    and the interpolation blended that wall into the grid's first cells as a huge but finite
    cost (replays 2-9 % from DP's value at 241 points on US06, NREL13 and CMAP days, mostly
    from SOC0 0.3). Where no control is feasible even at the upper edge, the interval is empty:
    the bound stays and its value is BIG.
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
    top = jnp.float32(window[1])

    def search():   # only where lo is not feasible (rare): the top's check, then the bisection
        return jax.lax.cond(_reaches(veh, top, lo1, hi1, table, dt_s),
                            lambda: _lowest_reaching(veh, lo, top, lo1, hi1, table, dt_s),
                            lambda: lo)
    lo = jax.lax.cond(_reaches(veh, lo, lo1, hi1, table, dt_s), lambda: lo, search)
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
