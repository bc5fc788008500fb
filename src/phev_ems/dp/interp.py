"""Cost-to-go interpolation of the DP solver (linear with a clipped quadratic correction, and the
exact feasible interval of the boundary-line method)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .problem import BIG, EDGE_TOL, SOC_TOL


def interp_value(values, soc, soc0, dsoc, quadratic=True, bounds=None):
    """Cost-to-go at ``soc`` from its grid values; BIG off the grid or outside ``bounds``.

    Linear interpolation, corrected by the local quadratic through the nearest grid point and its
    two neighbours and clipped to their range. Plain linear interpolation of a convex cost-to-go
    overestimates it by ~curvature * dsoc * |dSOC| on every step, an error that accumulates over
    thousands of steps (about 1 % on 3xWLTC at 61 SOC points); the quadratic term removes the
    first-order part.

    ``bounds = (lo, v_lo, hi, v_hi)`` is the exact feasible SOC interval of this step and the
    cost-to-go at its ends (boundary-line method, see :func:`phev_ems.dp.boundary.bounds_newton`). Outside it the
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


def value_at(grid, values, lo, v_lo, hi, v_hi, soc):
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
