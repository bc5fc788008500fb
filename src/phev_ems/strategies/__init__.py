"""Energy-management strategies. Each maps an :class:`Observation` to an :class:`Action`.

Write your own as a small :class:`Strategy` subclass decorated with :func:`register_strategy`
(see :mod:`.base`); ``phev-ems simulate --strategy FILE.py:NAME`` loads one from a file.
"""

from __future__ import annotations

from .base import Action, Observation, Strategy, static, strategy_dataclass
from .cdcs import CDCS  # noqa: E402  (registers "cdcs")
from .ecms import ECMS, ECMSTrip  # noqa: E402
from .ev_only import EVOnly  # noqa: E402
from .registry import available, get_strategy, load_strategy, register_strategy
from .replay import ActionSequence  # noqa: E402

__all__ = ["Action", "Observation", "Strategy", "CDCS", "ECMS", "ECMSTrip", "EVOnly", "ActionSequence",
           "get_strategy", "available", "load_strategy", "register_strategy", "static",
           "strategy_dataclass"]
