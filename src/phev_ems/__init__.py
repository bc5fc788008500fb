"""phev-ems: energy management of a series-parallel (BYD DM-i) plug-in hybrid.

Public API::

    veh = load_vehicle()                       # built-in DM-i, or load_vehicle("my.toml")
    cyc = load_cycle("wltc", repeat=3)         # or a CSV path
    res = simulate(veh, cyc, "cdcs", soc0=0.8)
    res.summary["cost_cny"]
    dp = solve_dp(veh, cyc, soc0=0.8)          # the global optimum, DPConfig for its settings

Your own strategy: subclass :class:`Strategy`, decorate it with :func:`register_strategy`.
``import phev_ems`` registers the Gymnasium environment ``phev_ems/DMi-v0``.
"""

from .cycles import BUILTIN_CYCLES, DriveCycle, load_cycle
from .dp import DPConfig, DPSolution, solve_dp
from .errors import InputError
from .simulation import SUMMARY_KEYS, SimResult, simulate
from .strategies import (
    CDCS,
    ECMS,
    Action,
    ActionSequence,
    EVOnly,
    Observation,
    Strategy,
    get_strategy,
    load_strategy,
    register_strategy,
    static,
)
from .vehicle import Vehicle, load_vehicle

__version__ = "0.1.0"

__all__ = [
    "load_vehicle", "load_cycle", "simulate", "solve_dp", "DPConfig", "DPSolution", "Vehicle",
    "DriveCycle", "SimResult", "Strategy", "Observation", "Action", "CDCS", "ECMS", "EVOnly",
    "ActionSequence", "get_strategy", "load_strategy", "register_strategy", "static",
    "InputError", "BUILTIN_CYCLES", "SUMMARY_KEYS",
]

def _register_envs():
    """Register ``phev_ems/DMi-v0`` with Gymnasium (the entry point string keeps it lazy)."""
    import gymnasium

    if "phev_ems/DMi-v0" not in gymnasium.registry:
        gymnasium.register(id="phev_ems/DMi-v0", entry_point="phev_ems.rl.env:DMiEnv")


_register_envs()
