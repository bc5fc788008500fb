"""The strategy interface: observation in, action out, optionally with a state.

A strategy is a small class::

    @register_strategy("my-rule")
    class MyRule(Strategy):
        power_w: float = 20_000.0          # parameters: fields with defaults
        def act(self, veh, state, obs):    # jax.numpy only (no Python branching on values)
            ...
            return state, Action(engine_torque_nm, clutch)

:func:`register_strategy` (or :func:`strategy_dataclass` without a registry name) turns it into a
frozen dataclass registered as a JAX pytree: its numeric parameters are leaves and its ``name``
(and any field made with :func:`static`) is static, so :func:`phev_ems.simulate` runs it inside one
jitted ``lax.scan``.
"""

from __future__ import annotations

import dataclasses
import re
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from ..powertrain import engine_limits, mechanics
from ..units import KMH_PER_MPS
from ..vehicle import Vehicle


class Observation(NamedTuple):
    """What a strategy sees at the start of step ``t``."""

    t: jnp.ndarray                      # step index [-]
    speed_mps: jnp.ndarray              # step-mean vehicle speed [m/s]
    accel_mps2: jnp.ndarray             # step acceleration [m/s^2]
    wheel_speed_rad_per_s: jnp.ndarray  # step-mean wheel speed [rad/s]
    demand_torque_nm: jnp.ndarray       # wheel torque demand, eq. (3) [N m]
    soc: jnp.ndarray                    # battery state of charge at the start of the step [-]
    prep: Any = None                    # this step's slice of Strategy.prepare(...), if any
    dt_s: Any = None                    # the cycle's time step [s]
    engine_on: Any = None               # the engine ran on the previous step (off at t = 0)
    trip_m: Any = None                  # the trip's distance [m], if given (else from the speeds)


def trip_distances_m(obs: Observation):
    """(distance driven before each step, the trip's distance) [m] from a whole-cycle observation
    (``prepare``'s): the step-mean speeds times the step, what a navigation system knows of the
    trip (never the future speed trace)."""
    step_m = obs.speed_mps * obs.dt_s
    done_m = jnp.cumsum(step_m) - step_m
    trip_m = trip_total_m(obs.speed_mps, obs.dt_s) if obs.trip_m is None else obs.trip_m
    return done_m, jnp.broadcast_to(trip_m, done_m.shape)


def trip_total_m(speed_mps, dt_s):
    """The trip's distance [m] as :func:`trip_distances_m` sums it from the step-mean speeds
    [m/s] and the step [s] (float32, the same reduction)."""
    return jnp.sum(speed_mps * dt_s)


class Action(NamedTuple):
    """Control of one step: engine torque [N m] (0 = engine off) and clutch (1 = engaged)."""

    engine_torque_nm: jnp.ndarray
    clutch: jnp.ndarray


class Strategy:
    """Base class of every strategy. Subclasses implement :meth:`act` (and optionally
    :meth:`init_state` and :meth:`prepare`) and are made frozen pytree dataclasses with a static
    ``name`` field by :func:`register_strategy` or :func:`strategy_dataclass`."""

    name: str

    def init_state(self) -> Any:
        """Initial strategy state (a pytree; ``()`` for a stateless strategy)."""
        return ()

    def prepare(self, veh: Vehicle, obs: Observation) -> Any:
        """SOC-independent per-step quantities, computed once for all steps (vectorized) before the
        sequential loop; ``obs`` holds whole-cycle arrays and ``soc`` None. The loop then hands
        step ``t``'s slice to :meth:`act` as ``obs.prep``. Default: nothing."""
        return None

    def act(self, veh: Vehicle, state: Any, obs: Observation) -> tuple[Any, Action]:
        raise NotImplementedError


def static(default):
    """A strategy field that is static under jit (hashed, not traced), e.g. a grid size: use it
    for every parameter that decides array shapes or Python control flow."""
    return dataclasses.field(default=default, metadata=dict(static=True))


def _kebab(name: str) -> str:
    """``SeriesAbove`` -> ``series-above``, ``MyCDCS`` -> ``my-cdcs``, ``EVOnly`` -> ``ev-only``."""
    return re.sub(r"(?<=[a-z0-9])(?=[A-Z])|(?<=[A-Z])(?=[A-Z][a-z])", "-", name).lower()


def strategy_dataclass(cls=None, *, name: str | None = None):
    """Make a :class:`Strategy` subclass a frozen dataclass and a JAX pytree, with a static
    ``name`` field (default ``name``, else the class's own default, else its name in kebab case).
    A class that is already one is returned as is."""
    if cls is None:
        return lambda c: strategy_dataclass(c, name=name)
    if not (isinstance(cls, type) and issubclass(cls, Strategy)):
        raise TypeError(f"{cls!r} is not a subclass of phev_ems.Strategy")
    if "__dataclass_fields__" in cls.__dict__:
        return cls
    own = dict(cls.__dict__.get("__annotations__", {}))
    if "name" not in own or name is not None:
        default = name or cls.__dict__.get("name") or _kebab(cls.__name__)
        own["name"] = str
        cls.__annotations__ = own
        cls.name = static(default)
    cls = dataclasses.dataclass(frozen=True)(cls)
    return jax.tree_util.register_dataclass(cls)


# --------------------------------------------------------------------------- shared rule helpers


def engine_equivalent_torque(veh: Vehicle, demand_torque_nm):
    """Wheel demand expressed at the engine shaft through the direct-drive gear [N m].

    ``T_d / (i_e eta_t)``: the engine torque that alone would meet the demand with the clutch
    engaged. The rule-based strategies compare this with engine torques.
    """
    tr = veh.transmission
    return demand_torque_nm / (tr.engine_to_wheel_ratio * tr.efficiency)


def ev_battery_power(veh: Vehicle, obs: Observation):
    """Battery power of the step in EV mode: motor plus auxiliaries [W]."""
    return mechanics(veh, obs.wheel_speed_rad_per_s, obs.demand_torque_nm, 0.0, 0.0).battery_power_w


def series_engine_torque(veh: Vehicle, electric_power_w):
    """Engine torque [N m] on the optimal line whose generator output is ``electric_power_w`` [W].

    One lookup in the vehicle's series table (engine-generator gear and generator map included,
    capped by the generator envelope); 0 (engine off) for a power <= 0.
    """
    p = jnp.asarray(electric_power_w)
    return jnp.where(p > 0, veh.engine.series_torque_by_power_nm(p), 0.0)


def coupled_engine_limit(veh: Vehicle, obs: Observation):
    """(clutch can engage, max engine torque [N m]) at the step's wheel speed."""
    _, t_max, speed_ok = engine_limits(veh, obs.wheel_speed_rad_per_s, 0.0, 1.0)
    return speed_ok, t_max


def kmh(speed_kmh: float) -> float:
    """km/h -> m/s, for strategy parameters given at the edge."""
    return speed_kmh / KMH_PER_MPS
