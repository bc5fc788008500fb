"""Strategies by name: the registry, :func:`register_strategy`, and user strategies loaded from a
Python file or module (``FILE.py:NAME``, ``package.module:NAME``)."""

from __future__ import annotations

import difflib
import hashlib
import importlib
import importlib.util
import sys
from pathlib import Path

from ..defaults import ALGOS
from ..errors import InputError
from .base import Strategy, strategy_dataclass

_REGISTRY: dict[str, type] = {}


def register_strategy(arg=None):
    """Class decorator: make a :class:`Strategy` subclass a strategy of the common simulator
    (:func:`~phev_ems.strategies.base.strategy_dataclass`) and register it under a name, so that
    ``get_strategy(name)``, ``simulate(veh, cycle, name, soc0)`` and
    ``phev-ems simulate --strategy name`` find it (with its default parameters).

    ``@register_strategy`` names it after the class (``MyRule`` -> ``my-rule``);
    ``@register_strategy("name")`` gives the name.
    """
    if isinstance(arg, type):
        return _register(arg, None)
    return lambda cls: _register(cls, arg)


def _register(cls, name):
    if name is not None and not (isinstance(name, str) and name.strip()):
        raise InputError(f"strategy name must be a non-empty string, got {name!r}")
    cls = strategy_dataclass(cls, name=name.strip().lower() if name else None)
    key = cls.__dataclass_fields__["name"].default
    if key in ("dp", *ALGOS):
        raise InputError(f"'{key}' is a reserved strategy name")
    _REGISTRY[key] = cls
    return cls


def get_strategy(name_or_strategy) -> Strategy:
    """A strategy object from a registered name (``cdcs``, ``ecms``, ``ev-only``, or one of
    :func:`register_strategy`; default parameters), a ``FILE.py:NAME`` / ``module:NAME``
    reference (:func:`load_strategy`), or a :class:`Strategy` as is."""
    if isinstance(name_or_strategy, Strategy):
        return name_or_strategy
    if not isinstance(name_or_strategy, str):
        raise InputError(f"strategy must be a name or a phev_ems.Strategy, got "
                         f"{type(name_or_strategy).__name__}")
    key = name_or_strategy.strip().lower()
    if key == "dp":
        raise InputError("'dp' is not a causal strategy: solve it with phev_ems.solve_dp(vehicle, "
                         "cycle, soc0) (CLI: phev-ems simulate --strategy dp)")
    if key in ALGOS:
        raise InputError(f"'{key}' needs a trained policy: phev_ems.rl.policy.load_policy(PATH) "
                         f"(CLI: phev-ems simulate --strategy {key} --policy PATH)")
    if key in _REGISTRY:
        return _REGISTRY[key]()
    if ":" in name_or_strategy:
        return load_strategy(name_or_strategy)
    near = difflib.get_close_matches(key, available(), n=1)
    hint = f"; did you mean '{near[0]}'?" if near else ""
    raise InputError(f"unknown strategy '{name_or_strategy}' (available: {', '.join(available())}"
                     f", or FILE.py:NAME / package.module:NAME{hint})")


def available() -> list[str]:
    """Names accepted by :func:`get_strategy` and ``phev-ems simulate --strategy``."""
    return sorted(_REGISTRY) + ["dp", "pdqn-td3"]


def _import(source: str):
    """The module of a ``FILE.py`` path or a dotted module name."""
    try:
        if source.endswith(".py") or "/" in source or "\\" in source:
            path = Path(source)
            if not path.is_file():
                raise InputError(f"strategy file not found: {source}")
            mod_name = "phev_ems_user_" + hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:12]
            spec = importlib.util.spec_from_file_location(mod_name, path)
            module = importlib.util.module_from_spec(spec)
            sys.modules[mod_name] = module
            spec.loader.exec_module(module)
            return module
        return importlib.import_module(source)
    except InputError:
        raise
    except ModuleNotFoundError as exc:
        raise InputError(f"cannot import strategy module '{source}': {exc}") from None
    except Exception as exc:  # the user's code failed while importing
        raise InputError(f"error while importing '{source}': {type(exc).__name__}: {exc}") from None


def load_strategy(ref: str) -> Strategy:
    """A user strategy from ``FILE.py:NAME`` or ``package.module:NAME``, where NAME is a
    :class:`Strategy` subclass (instantiated with its defaults; made a strategy dataclass if it
    is not one yet), a Strategy instance, or a zero-argument factory returning one."""
    source, sep, attr = ref.rpartition(":")
    if not sep or not source or not attr.isidentifier():
        raise InputError(f"strategy reference '{ref}' must be FILE.py:NAME or module:NAME")
    module = _import(source)
    if not hasattr(module, attr):
        found = [n for n, v in vars(module).items() if not n.startswith("_") and (
            isinstance(v, Strategy) or (isinstance(v, type) and issubclass(v, Strategy)))]
        raise InputError(f"'{source}' has no '{attr}' (strategies defined there: "
                         f"{', '.join(found) or 'none'})")
    obj = getattr(module, attr)
    try:
        if isinstance(obj, type) and issubclass(obj, Strategy):
            obj = strategy_dataclass(obj)()
        elif not isinstance(obj, Strategy) and callable(obj):
            obj = obj()
    except Exception as exc:
        raise InputError(f"cannot build strategy '{ref}': {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, Strategy):
        raise InputError(f"'{ref}' is a {type(obj).__name__}, not a phev_ems.Strategy subclass, "
                         "instance or factory")
    return obj
