"""Rule-based charge-depleting / charge-sustaining strategy (paper Section 4)."""

from __future__ import annotations

import jax.numpy as jnp

from .base import (
    Action,
    Observation,
    Strategy,
    coupled_engine_limit,
    engine_equivalent_torque,
    ev_battery_power,
    kmh,
    series_engine_torque,
)
from .registry import register_strategy


@register_strategy("cdcs")
class CDCS(Strategy):
    """CD-CS rules of the paper (Section 4).

    Charge depleting (SOC above ``soc_cs``): EV while the demand at the engine shaft T_d is below
    the engine's optimal torque; above it, series below ``switch_speed_mps``; at or above it
    parallel (engine torque = T_d, the motor adds the rest), except that a demand beyond the
    engine's maximum torque at the coupled speed (T_d > T_e,max) runs series.
    Charge sustaining (entered at SOC <= ``soc_cs``, left at SOC > ``soc_cs + hysteresis``):
    series below the switch speed; at or above it engine direct drive, except series when
    T_d > T_e,max or T_d < T_e,min (``min_direct_torque_fraction`` of T_e,max: too light a load
    for the engine alone); both with a proportional charging power
    ``charge_gain_w (soc_cs + hysteresis - SOC)``. Braking: engine off, clutch open,
    regeneration. Standstill: engine off. The clutch closes only where the engine speed allows
    it; otherwise the series rule applies.

    ``soc_cs`` None is the vehicle's usable floor ``soc_min`` plus ``reserve`` (0.02): the floor
    is hard in this model (the battery holds it for every strategy), so charge sustaining keeps
    a small reserve above it for the accelerations the engine alone cannot cover.
    """

    soc_cs: float | None = None
    reserve: float = 0.02
    hysteresis: float = 0.02
    switch_speed_mps: float = kmh(60.0)
    optimal_torque_nm: float | None = None  # None: the engine map's best-efficiency torque
    min_direct_torque_fraction: float = 0.3
    charge_gain_w: float = 5e5

    def init_state(self):
        return jnp.asarray(False)

    def prepare(self, veh, obs: Observation):
        t_shaft = engine_equivalent_torque(veh, obs.demand_torque_nm)
        can_engage, t_max = coupled_engine_limit(veh, obs)
        w_e = obs.wheel_speed_rad_per_s * veh.transmission.engine_to_wheel_ratio
        return dict(t_shaft=t_shaft, can_engage=can_engage, t_max=t_max, w_e=w_e,
                    p_ev=ev_battery_power(veh, obs))

    def act(self, veh, cs, obs: Observation):
        p = obs.prep
        soc_cs = veh.battery.soc_min + self.reserve if self.soc_cs is None else self.soc_cs
        cs = jnp.where(cs, obs.soc <= soc_cs + self.hysteresis, obs.soc <= soc_cs)
        charge_w = jnp.where(cs, self.charge_gain_w * (soc_cs + self.hysteresis - obs.soc), 0.0)
        charge_w = jnp.maximum(charge_w, 0.0)
        t_opt = (veh.engine.best_efficiency_torque_nm if self.optimal_torque_nm is None
                 else self.optimal_torque_nm)
        beyond = p["t_shaft"] > p["t_max"]                       # T_d > T_e,max
        light = p["t_shaft"] < self.min_direct_torque_fraction * p["t_max"]  # T_d < T_e,min
        fast = (obs.speed_mps >= self.switch_speed_mps) & p["can_engage"] & ~beyond
        fast = fast & ~(cs & light)
        # Parallel / direct drive: engine torque from the shaft demand plus the charging torque.
        t_coupled = jnp.minimum(p["t_shaft"] + charge_w / jnp.maximum(p["w_e"], 1.0), p["t_max"])
        t_series = series_engine_torque(veh, p["p_ev"] + charge_w)
        want_engine = jnp.where(cs, True, p["t_shaft"] >= t_opt)
        driving = (obs.demand_torque_nm > 0) & (obs.speed_mps > 0)
        engine = want_engine & driving
        clutch = engine & fast
        torque = jnp.where(engine, jnp.where(clutch, t_coupled, t_series), 0.0)
        return cs, Action(torque, clutch.astype(jnp.float32))
