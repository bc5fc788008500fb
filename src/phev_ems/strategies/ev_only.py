"""EV-only: the engine stays off whenever the battery allows it."""

from __future__ import annotations

import jax.numpy as jnp

from .base import Action, Observation, Strategy, ev_battery_power, series_engine_torque
from .registry import register_strategy


@register_strategy("ev-only")
class EVOnly(Strategy):
    """Engine off and clutch open, until SOC falls to ``soc_floor`` (default: the battery's
    ``soc_min`` + 0.02). Below it the engine runs in series mode on the optimal line, covering the
    demand plus ``charge_power_w`` so that the battery never crosses its floor."""

    soc_floor: float | None = None
    charge_power_w: float = 5000.0

    def prepare(self, veh, obs: Observation):
        return series_engine_torque(veh, ev_battery_power(veh, obs) + self.charge_power_w)

    def act(self, veh, state, obs: Observation):
        floor = veh.battery.soc_min + 0.02 if self.soc_floor is None else self.soc_floor
        low = obs.soc < floor
        t = jnp.where(low & (obs.speed_mps > 0), obs.prep, 0.0)
        return state, Action(t, jnp.zeros_like(t))
