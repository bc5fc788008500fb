"""Example plug-in strategies for phev-ems (see README.md, "Your own strategy").

    phev-ems simulate --strategy examples/plugin_strategy.py:SeriesAbove --cycle wltc --repeat 3
    phev-ems simulate --strategy examples/plugin_strategy.py:MyCDCS --cycle wltc     # = cdcs
    phev-ems simulate --strategy examples/plugin_strategy.py:tuned_cdcs --cycle wltc
"""

import jax.numpy as jnp

import phev_ems
from phev_ems.strategies.base import ev_battery_power, series_engine_torque


@phev_ems.register_strategy("series-above")
class SeriesAbove(phev_ems.Strategy):
    """EV driving, with the engine in series on its optimal line whenever the electric drive
    would draw more than ``threshold_w`` [W] from the battery or SOC is below ``soc_floor``."""

    threshold_w: float = 30_000.0
    soc_floor: float = 0.32

    def act(self, veh, state, obs):
        p_ev = ev_battery_power(veh, obs)  # battery power of this step in EV mode [W]
        engine = (obs.demand_torque_nm > 0) & ((p_ev > self.threshold_w) | (obs.soc < self.soc_floor))
        torque = jnp.where(engine, series_engine_torque(veh, p_ev + 5_000.0), 0.0)
        return state, phev_ems.Action(torque, jnp.zeros_like(torque))


class MyCDCS(phev_ems.CDCS):
    """The built-in CD-CS as a user's subclass (no decorator needed: the CLI makes it a strategy):
    it gives exactly the built-in's result."""


def tuned_cdcs():
    """A zero-argument factory: CD-CS with a lower mode-switch speed (50 km/h)."""
    return phev_ems.CDCS(switch_speed_mps=50.0 / 3.6)
