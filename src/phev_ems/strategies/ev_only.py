"""EV-only: the engine stays off whenever the battery allows it."""

from __future__ import annotations

import jax.numpy as jnp

from .base import Action, Observation, Strategy, ev_battery_power, series_engine_torque
from .registry import register_strategy


@register_strategy("ev-only")
class EVOnly(Strategy):
    """Engine off and clutch open, until SOC falls below ``soc_floor`` (default: the battery's
    ``soc_min`` + 0.02). Then the engine runs in series mode on the optimal line, covering the
    demand plus ``charge_power_w`` so that the battery never crosses its floor, until SOC is back
    above ``soc_floor + hysteresis``: the band keeps the engine from starting again at every step
    of a SOC that hovers at the floor, so that the number of starts does not depend on the
    cycle's time step. ``hysteresis = 0`` is the plain floor rule."""

    soc_floor: float | None = None
    charge_power_w: float = 5000.0
    hysteresis: float = 0.005

    def init_state(self):
        return jnp.asarray(False)

    def prepare(self, veh, obs: Observation):
        return series_engine_torque(veh, ev_battery_power(veh, obs) + self.charge_power_w)

    def act(self, veh, charging, obs: Observation):
        floor = veh.battery.soc_min + 0.02 if self.soc_floor is None else self.soc_floor
        charging = jnp.where(charging, obs.soc < floor + self.hysteresis, obs.soc < floor)
        t = jnp.where(charging & (obs.speed_mps > 0), obs.prep, 0.0)
        return charging, Action(t, jnp.zeros_like(t))
