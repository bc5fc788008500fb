"""The DM-i powertrain model: road load, the common step and its parts, and the evaluation of a
control grid on a whole cycle (:mod:`.controls`)."""

from .battery import (
                   BatteryStep,
                   battery,
                   end_soc_credit_cny,
                   power_limits,
                   stored_energy_kwh,
)
from .road_load import wheel_demand
from .step import (
                   ENGINE_DIRECT,
                   EV,
                   MECH_BRAKE,
                   MODE_NAMES,
                   PARALLEL,
                   REGEN,
                   SERIES,
                   Mechanics,
                   StepOut,
                   burst_power_w,
                   burst_seen,
                   engine_limits,
                   hold_reserve,
                   join_start_fuel,
                   mechanics,
                   regen_allowed,
                   split_start_fuel,
                   start_cost_cny,
                   step,
                   step_cost_cny,
                   trip_reserve_soc,
)

__all__ = [
    "wheel_demand", "mechanics", "battery", "power_limits", "stored_energy_kwh", "end_soc_credit_cny", "step", "step_cost_cny",
    "engine_limits", "hold_reserve", "burst_power_w", "burst_seen", "trip_reserve_soc",
    "regen_allowed", "Mechanics", "StepOut", "BatteryStep", "MODE_NAMES", "EV",
    "SERIES", "PARALLEL", "ENGINE_DIRECT", "REGEN", "MECH_BRAKE",
    "split_start_fuel", "join_start_fuel", "start_cost_cny",
]
