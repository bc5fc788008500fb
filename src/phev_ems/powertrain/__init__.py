"""The DM-i powertrain model: road load, the common step and its parts."""

from .road_load import wheel_demand
from .step import (EV, ENGINE_DIRECT, MECH_BRAKE, MODE_NAMES, PARALLEL, REGEN, SERIES,
                   Mechanics, StepOut, battery, engine_limits, mechanics, step, step_cost_cny)

__all__ = [
    "wheel_demand", "mechanics", "battery", "step", "step_cost_cny", "engine_limits",
    "Mechanics", "StepOut", "MODE_NAMES", "EV", "SERIES", "PARALLEL", "ENGINE_DIRECT", "REGEN",
    "MECH_BRAKE",
]
