"""EV-only: the engine stays off whenever the battery allows it."""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp

from .base import Action, Observation, Strategy, ev_battery_power, series_engine_torque


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class EVOnly(Strategy):
    """Engine off and clutch open, until SOC falls to ``soc_floor`` (default: the battery's
    ``soc_min`` + 0.02). Below it the engine runs in series mode on the optimal line, covering the
    demand plus ``charge_power_w`` so that the battery never crosses its floor."""

    soc_floor: float | None = None
    charge_power_w: float = 5000.0
    name: str = field(default="ev-only", metadata=dict(static=True))

    def prepare(self, veh, obs: Observation):
        return series_engine_torque(veh, ev_battery_power(veh, obs) + self.charge_power_w)

    def act(self, veh, state, obs: Observation):
        floor = veh.battery.soc_min + 0.02 if self.soc_floor is None else self.soc_floor
        low = obs.soc < floor
        t = jnp.where(low & (obs.speed_mps > 0), obs.prep, 0.0)
        return state, Action(t, jnp.zeros_like(t))
