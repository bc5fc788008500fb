"""phev-ems: energy management of a series-parallel (BYD DM-i) plug-in hybrid.

Public API::

    veh = load_vehicle()                       # built-in DM-i, or load_vehicle("my.toml")
    cyc = load_cycle("wltc", repeat=3)         # or a CSV path
    res = simulate(veh, cyc, "cdcs", soc0=0.8)
    res.summary["cost_cny"]
"""

from .cycles import BUILTIN_CYCLES, DriveCycle, load_cycle
from .errors import InputError
from .simulation import SUMMARY_KEYS, SimResult, simulate
from .strategies import CDCS, Action, ActionSequence, EVOnly, Observation, Strategy, get_strategy
from .vehicle import Vehicle, load_vehicle

__version__ = "0.1.0"

__all__ = [
    "load_vehicle", "load_cycle", "simulate", "solve_dp", "Vehicle", "DriveCycle", "SimResult",
    "Strategy", "Observation", "Action", "CDCS", "EVOnly", "ActionSequence", "get_strategy",
    "InputError", "BUILTIN_CYCLES", "SUMMARY_KEYS",
]


def __getattr__(name):
    if name == "solve_dp":
        from .dp import solve_dp

        return solve_dp
    raise AttributeError(name)
