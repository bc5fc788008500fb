"""The Rint battery (paper eqs. 12-14): one step at a given SOC, and its power limits.

SOC in [0, 1], power in W (> 0 discharging), current in A (> 0 discharging), time in s.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from ..maps import Table1D
from ..units import J_PER_KWH
from ..vehicle import Vehicle


class BatteryStep(NamedTuple):
    soc_next: jnp.ndarray
    current_a: jnp.ndarray
    ocv_v: jnp.ndarray
    power_w: jnp.ndarray   # terminal power actually exchanged [W]
    ok: jnp.ndarray        # the requested power was deliverable within every battery limit
    shortfall_w: jnp.ndarray  # requested minus exchanged power (> 0: demand not met) [W]


def current_limits(veh: Vehicle, soc, dt_s):
    """(lowest, highest) current [A] of a step from ``soc``: the charge and discharge current
    limits, and the currents that would take SOC out of the usable window [soc_min, soc_max]
    within the step (the window every strategy is held to)."""
    b = veh.battery
    q = b.capacity_c / dt_s
    i_hi = jnp.minimum(b.max_discharge_current_a, jnp.maximum((soc - b.soc_min) * q, 0.0))
    i_lo = jnp.maximum(-b.max_charge_current_a, jnp.minimum((soc - b.soc_max) * q, 0.0))
    return i_lo, i_hi


def power_limits(veh: Vehicle, soc, dt_s):
    """(most charging, most discharging) terminal power [W] the battery exchanges on a step from
    ``soc``, from its current limits (:func:`current_limits`) and its peak power ``V_oc^2 / 4R``.

    The first is <= 0 (charging), the second >= 0; a request between them is served exactly by
    :func:`battery`.
    """
    b = veh.battery
    soc = jnp.asarray(soc, jnp.float32)
    voc = b.ocv_v(soc)
    i_lo, i_hi = current_limits(veh, soc, dt_s)
    r_d = b.r_discharge_ohm(soc)
    p_hi = jnp.where(i_hi < voc / (2.0 * r_d), voc * i_hi - r_d * i_hi * i_hi,
                     voc * voc / (4.0 * r_d))
    p_lo = voc * i_lo - b.r_charge_ohm(soc) * i_lo * i_lo
    return p_lo, p_hi


def battery(veh: Vehicle, soc, power_w, dt_s) -> BatteryStep:
    """One step of the Rint battery, paper eqs. (12)-(14).

    ``P_b = V_oc I - R I^2`` is solved for the current with the numerically stable root
    ``I = 2 P_b / (V_oc + sqrt(V_oc^2 - 4 R P_b))``; SOC falls by ``I dt / Q``. A request the
    battery cannot serve (beyond the maximum power ``V_oc^2 / 4R``, the current limits, or a SOC
    leaving the usable window [soc_min, soc_max]) is projected: the current is clipped to what the
    limits allow, the power actually exchanged follows from it, ``ok`` is False and the difference
    is reported as ``shortfall_w``. SOC therefore never leaves [min(soc, soc_min),
    max(soc, soc_max)] and no NaN can appear. ``ok`` is also False for a step that ends outside
    the window (a battery started outside it).
    """
    b = veh.battery
    soc = jnp.asarray(soc, jnp.float32)
    p = jnp.asarray(power_w, jnp.float32)
    voc = b.ocv_v(soc)
    r = jnp.where(p >= 0, b.r_discharge_ohm(soc), b.r_charge_ohm(soc))
    p_peak = voc * voc / (4.0 * r)
    disc = jnp.maximum(voc * voc - 4.0 * r * jnp.minimum(p, p_peak), 0.0)
    i_req = 2.0 * jnp.minimum(p, p_peak) / (voc + jnp.sqrt(disc))
    q = b.capacity_c / dt_s
    i_lo, i_hi = current_limits(veh, soc, dt_s)
    current = jnp.clip(i_req, i_lo, i_hi)
    clipped = (current != i_req) | (p > p_peak)
    p_used = jnp.where(clipped, voc * current - r * current * current, p)
    soc_next = soc - current / q
    ok = ~clipped & (soc_next >= b.soc_min) & (soc_next <= b.soc_max)
    return BatteryStep(soc_next, current, voc, p_used, ok, p - p_used)


def stored_energy_kwh(veh: Vehicle, soc_from, soc_to):
    """Chemical energy between two SOCs, ``Q * integral of V_oc dSOC`` [kWh] (> 0 when
    ``soc_to > soc_from``): exact for the piecewise-linear OCV table up to the linear
    interpolation of its running integral."""
    b = veh.battery
    ocv = b.ocv_v
    v = ocv.values
    cum = jnp.concatenate([jnp.zeros(1, v.dtype), jnp.cumsum(0.5 * (v[1:] + v[:-1]) * ocv.dx)])
    integral = Table1D(ocv.x0, ocv.dx, cum)
    return b.capacity_c * (integral(jnp.asarray(soc_to, jnp.float32))
                           - integral(jnp.asarray(soc_from, jnp.float32))) / J_PER_KWH


def end_soc_credit_cny(veh: Vehicle, soc_end):
    """What the SOC-corrected cost subtracts from the eq. (26) cost for a trip ending at
    ``soc_end`` [CNY]: the energy above the usable floor ``soc_min`` valued at its worth
    ``end_soc_worth_cny_per_kwh`` minus the grid price that eq. (26) already credits."""
    c = veh.cost
    return (c.end_soc_worth_cny_per_kwh - c.grid_energy_cny_per_kwh) * stored_energy_kwh(
        veh, veh.battery.soc_min, soc_end)
