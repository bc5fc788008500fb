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


def series_engine_torque(veh: Vehicle, obs: Observation, extra_power_w=0.0):
    """Engine torque on the optimal line that covers the electric demand of the step [N m].

    The electric demand is the battery power of the same step in EV mode (motor + auxiliaries) plus
    ``extra_power_w`` (charging). The engine power is that divided by the gear and generator
    efficiencies; the generator efficiency is taken at a first guess and refined once.
    """
    tr, eng, gen = veh.transmission, veh.engine, veh.generator
    ev = mechanics(veh, obs.wheel_speed_rad_per_s, obs.demand_torque_nm, 0.0, 0.0)
    p_elec = jnp.maximum(ev.battery_power_w + extra_power_w, 0.0)
    t0 = eng.ool_torque_by_power_nm(p_elec / (tr.engine_generator_efficiency * 0.9))
    w_g = eng.ool_speed_rad_per_s(t0) * tr.engine_to_generator_ratio
    t_g = t0 * tr.engine_generator_efficiency / tr.engine_to_generator_ratio
    eta_g = gen.efficiency(w_g, t_g)
    t1 = eng.ool_torque_by_power_nm(p_elec / (tr.engine_generator_efficiency * eta_g))
    _, t_max, _ = engine_limits(veh, obs.wheel_speed_rad_per_s, t1, 0.0)
    return jnp.where(p_elec > 0, jnp.minimum(t1, t_max), 0.0)


def coupled_engine_limit(veh: Vehicle, obs: Observation):
    """(clutch can engage, max engine torque [N m]) at the step's wheel speed."""
    _, t_max, speed_ok = engine_limits(veh, obs.wheel_speed_rad_per_s, 0.0, 1.0)
    return speed_ok, t_max


def kmh(speed_kmh: float) -> float:
    """km/h -> m/s, for strategy parameters given at the edge."""
    return speed_kmh / KMH_PER_MPS
