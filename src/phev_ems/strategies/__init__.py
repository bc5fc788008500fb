"""Energy-management strategies. Each maps an :class:`Observation` to an :class:`Action`."""

from __future__ import annotations

from ..errors import InputError
from .base import Action, Observation, Strategy
from .cdcs import CDCS
from .ecms import ECMS
from .ev_only import EVOnly
from .replay import ActionSequence

_REGISTRY = {"cdcs": CDCS, "ecms": ECMS, "ev-only": EVOnly}


def get_strategy(name_or_strategy) -> Strategy:
    """A strategy object from a name (``cdcs``, ``ecms``, ``ev-only``; default parameters) or a
    :class:`Strategy` as is."""
    if isinstance(name_or_strategy, Strategy):
        return name_or_strategy
    key = str(name_or_strategy).strip().lower()
    if key == "dp":
        raise InputError("'dp' is not a causal strategy: solve it with phev_ems.solve_dp(vehicle, "
                         "cycle, soc0) (CLI: phev-ems simulate --strategy dp)")
    if key in ("pdqn-td3", "pdqn", "mp-dqn"):
        raise InputError(f"'{key}' needs a trained policy: phev_ems.rl.policy.load_policy(PATH) "
                         f"(CLI: phev-ems simulate --strategy {key} --policy PATH)")
    if key not in _REGISTRY:
        raise InputError(
            f"unknown strategy '{name_or_strategy}' (available: {', '.join(available())})")
    return _REGISTRY[key]()


def available() -> list[str]:
    """Names accepted by :func:`get_strategy` and ``phev-ems simulate --strategy``."""
    return sorted(_REGISTRY) + ["dp", "pdqn-td3"]


__all__ = ["Action", "Observation", "Strategy", "CDCS", "ECMS", "EVOnly", "ActionSequence",
           "get_strategy", "available"]
