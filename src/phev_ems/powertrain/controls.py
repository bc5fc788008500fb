"""Every control on every step: the one composition of the physics that DP and ECMS share.

For a whole cycle and a control grid (clutch open / engaged x engine torque), :func:`tabulate`
evaluates the SOC-independent part of the common step (:func:`~phev_ems.powertrain.mechanics`)
once per (step, control): fuel cost, battery terminal power with and without regeneration, and
whether the engine request is inside its limits and the wheel demand is met. :func:`at_soc` then
adds the SOC-dependent part for a given SOC: the regeneration rule, the battery step
(:func:`~phev_ems.powertrain.battery.battery`, with every battery limit), the step cost (paper
eq. 26) and feasibility. The numbers are those of :func:`~phev_ems.powertrain.step` for the same
control at the same SOC: a change of the model is made in the step and its parts, never here.

Shapes: the cycle arrays broadcast against the control arrays; ``(n_steps, 1)`` against ``(U,)``
gives tables of shape ``(n_steps, U)``. Units: N m, rad/s, W, CNY, s.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from ..defaults import TORQUE_POINTS, TORQUE_TOL_NM
from ..vehicle import Vehicle
from .battery import BatteryStep, battery
from .step import mechanics, regen_allowed, step_cost_cny


def control_grid(veh: Vehicle, torque_points: int = TORQUE_POINTS):
    """(engine torque [N m], clutch 0/1) of every control, float32 arrays of length
    ``2 * torque_points``: the torques ``linspace(0, max torque, torque_points)`` with the clutch
    open first (so that an argmin prefers it on ties), then engaged. Torque 0 is engine off."""
    t = np.linspace(0.0, float(veh.engine.max_torque_nm), torque_points)
    torque = np.concatenate([t, t]).astype(np.float32)
    clutch = np.concatenate([np.zeros_like(t), np.ones_like(t)]).astype(np.float32)
    return torque, clutch


class ControlTable(NamedTuple):
    """The SOC-independent evaluation of controls (all arrays of one broadcast shape)."""

    fuel_cny: jnp.ndarray
    """Fuel part of the step cost, eq. (26) [CNY]."""
    cost_regen_cny: jnp.ndarray
    """Step cost, eq. (26), at the requested battery power while regeneration is allowed [CNY]."""
    cost_no_regen_cny: jnp.ndarray
    """Step cost when the battery is full (no regeneration) [CNY]."""
    power_regen_w: jnp.ndarray
    """Battery terminal power requested while regeneration is allowed [W] (> 0 discharging)."""
    power_no_regen_w: jnp.ndarray
    """Battery terminal power requested when the battery is full (no regeneration) [W]."""
    engine_ok: jnp.ndarray
    """The engine request is inside the engine's speed and torque limits."""
    shortfall_nm: jnp.ndarray
    """Positive wheel demand the motor envelope leaves undelivered [N m] (independent of the
    regeneration rule, which only acts while braking)."""
    engine_on: jnp.ndarray
    """The engine runs (applied torque > 0): a step from engine off with it is a start."""

    @property
    def drive_ok(self):
        """Mechanically feasible: engine request inside its limits and the wheel demand met."""
        return self.engine_ok & (self.shortfall_nm <= TORQUE_TOL_NM)


def tabulate(veh: Vehicle, wheel_speed_rad_per_s, demand_torque_nm, engine_torque_nm, clutch,
             dt_s) -> ControlTable:
    """Evaluate :func:`~phev_ems.powertrain.mechanics` for every (step, control) pair, with and
    without regeneration. Inputs broadcast (e.g. cycle arrays ``(n, 1)`` and controls ``(U,)``)."""
    on = mechanics(veh, wheel_speed_rad_per_s, demand_torque_nm, engine_torque_nm, clutch, True)
    off = mechanics(veh, wheel_speed_rad_per_s, demand_torque_nm, engine_torque_nm, clutch, False)
    return ControlTable(
        fuel_cny=step_cost_cny(veh, on.fuel_rate_g_per_s, 0.0, dt_s),
        cost_regen_cny=step_cost_cny(veh, on.fuel_rate_g_per_s, on.battery_power_w, dt_s),
        cost_no_regen_cny=step_cost_cny(veh, off.fuel_rate_g_per_s, off.battery_power_w, dt_s),
        power_regen_w=on.battery_power_w, power_no_regen_w=off.battery_power_w,
        engine_ok=on.engine_ok, shortfall_nm=on.shortfall_nm, engine_on=on.engine_on)


def cycle_table(veh: Vehicle, wheel_speed_rad_per_s, demand_torque_nm, engine_torque_nm, clutch,
                dt_s) -> ControlTable:
    """:func:`tabulate` of whole-cycle arrays (n,) against a control grid (U,): tables (n, U)."""
    return tabulate(veh, jnp.asarray(wheel_speed_rad_per_s, jnp.float32)[:, None],
                    jnp.asarray(demand_torque_nm, jnp.float32)[:, None],
                    jnp.asarray(engine_torque_nm)[None, :], jnp.asarray(clutch)[None, :], dt_s)


def battery_request_w(veh: Vehicle, table: ControlTable, soc):
    """Battery terminal power requested at ``soc`` [W]: the regeneration rule applied."""
    return jnp.where(regen_allowed(veh, soc), table.power_regen_w, table.power_no_regen_w)


class AtSoc(NamedTuple):
    """Controls evaluated at a SOC."""

    power_w: jnp.ndarray
    """Requested battery terminal power [W]."""
    batt: BatteryStep
    """The battery step (next SOC, current, exchanged power, limits respected)."""
    electricity_cny: jnp.ndarray
    """Electricity part of the step cost at the requested power, eq. (26) [CNY]."""
    cost_cny: jnp.ndarray
    """Step cost, eq. (26): fuel plus electricity [CNY]."""
    feasible: jnp.ndarray
    """Mechanically feasible and served by the battery within all its limits."""


def at_soc(veh: Vehicle, table: ControlTable, soc, dt_s) -> AtSoc:
    """The controls of ``table`` at ``soc`` (broadcast: e.g. tables (U,) and SOC (S, 1))."""
    regen = regen_allowed(veh, soc)
    p = jnp.where(regen, table.power_regen_w, table.power_no_regen_w)
    b = battery(veh, soc, p, dt_s)
    cost = jnp.where(regen, table.cost_regen_cny, table.cost_no_regen_cny)
    return AtSoc(p, b, step_cost_cny(veh, 0.0, p, dt_s), cost, table.drive_ok & b.ok)
