"""Rule-based charge-depleting / charge-sustaining strategy (paper Section 5.3)."""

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
    """CD-CS rules.

    Charge depleting (SOC above ``soc_cs``): EV while the demand at the engine shaft is below the
    engine's optimal torque; above it, series below ``switch_speed_mps`` and parallel above it
    (engine torque = demand at the shaft, capped at the engine maximum, the motor adds the rest).
    Charge sustaining (entered at SOC <= ``soc_cs``, left at SOC > ``soc_cs + hysteresis``):
    series below the switch speed, engine direct drive above it, both with a proportional
    charging power ``charge_gain_w (soc_cs + hysteresis - SOC)``. Braking: engine off, clutch
    open, regeneration (the model cuts it for the mechanical brake at SOC >= soc_max).
    Standstill: engine off. The clutch closes only where the engine speed allows it; otherwise
    the series rule applies.
    """

    soc_cs: float = 0.3
    hysteresis: float = 0.02
    switch_speed_mps: float = kmh(60.0)
    optimal_torque_nm: float | None = None  # None: the engine map's best-efficiency torque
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
        cs = jnp.where(cs, obs.soc <= self.soc_cs + self.hysteresis, obs.soc <= self.soc_cs)
        fast = (obs.speed_mps >= self.switch_speed_mps) & p["can_engage"]
        charge_w = jnp.where(cs, self.charge_gain_w * (self.soc_cs + self.hysteresis - obs.soc), 0.0)
        charge_w = jnp.maximum(charge_w, 0.0)
        # Parallel / direct drive: engine torque from the shaft demand plus the charging torque.
        t_coupled = jnp.minimum(p["t_shaft"] + charge_w / jnp.maximum(p["w_e"], 1.0), p["t_max"])
        t_series = series_engine_torque(veh, p["p_ev"] + charge_w)
        t_opt = (veh.engine.best_efficiency_torque_nm if self.optimal_torque_nm is None
                 else self.optimal_torque_nm)
        want_engine = jnp.where(cs, True, p["t_shaft"] >= t_opt)
        driving = (obs.demand_torque_nm > 0) & (obs.speed_mps > 0)
        engine = want_engine & driving
        clutch = engine & fast
        torque = jnp.where(engine, jnp.where(clutch, t_coupled, t_series), 0.0)
        return cs, Action(torque, clutch.astype(jnp.float32))
