"""The strategy interface: observation in, action out, optionally with a state.

A strategy is a frozen dataclass registered as a JAX pytree: its numeric parameters are leaves and
its ``name`` is static, so :func:`phev_ems.simulate` can run it inside one jitted ``lax.scan``.
``act`` must be written with ``jax.numpy`` (no Python branching on values).
"""

from __future__ import annotations

from typing import Any, NamedTuple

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


class Action(NamedTuple):
    """Control of one step: engine torque [N m] (0 = engine off) and clutch (1 = engaged)."""

    engine_torque_nm: jnp.ndarray
    clutch: jnp.ndarray


class Strategy:
    """Base class. Subclasses are frozen pytree dataclasses with a static ``name`` field."""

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
