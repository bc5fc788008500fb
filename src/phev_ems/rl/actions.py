"""The hybrid action: how the environment decodes it, and how the agent's discrete actions map onto
it. One module used by the environment, the agent and the trained-policy strategy.

The environment's action is ``(k, x)``: the clutch ``k`` (0 open, 1 engaged) and one parameter
per clutch state in [-1, 1] (P-DQN's ``x_k``), decoded by :func:`decode_action` into an engine
torque request [N m] and a clutch. The agent may use 2 discrete actions (the paper's: the clutch
states) or 3 (EV, series, clutch engaged), mapped onto ``(k, x)`` by :func:`to_env_action`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from ..powertrain import (  # noqa: F401  (burst_power_w: the rule's threshold, for callers)
    burst_power_w,
    burst_seen,
    engine_limits,
    hold_reserve,
    mechanics,
    trip_reserve_soc,
)
from ..vehicle import Vehicle

N_DISCRETE = 2
"""Discrete actions of the environment (the clutch)."""
PARAM_DIM = 2
"""Continuous parameters of the environment's action (one per clutch state)."""
MODE_PARAMS = {2: ((1.0, 0.0), (0.0, 1.0)), 3: ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0))}
"""Which parameter each of the agent's discrete actions uses (the multi-pass masks): with 2, the
clutch states and their x_k; with 3, EV (none), series (x_0) and clutch engaged (x_1)."""
ENGINE_OFF_FRACTION = 0.1
"""With the clutch open, the lowest 10 % of the parameter's range means engine off (EV)."""
SERIES_MIN_POWER_W = 20_000.0
"""Lowest generator power of series operation [W]. Along the optimal line the fuel per electric
kWh is 236 g at 40 kW, 256 g at 20 kW, 284 g at 10 kW and 360 g at 5 kW: below ~20 kW, running
the engine part of the time at an efficient power and driving EV otherwise is always cheaper, so
that part of the range only adds a poor local optimum next to the engine-off band."""

RESERVE_SOC = 0.01
"""The agent's charge reserve above the usable floor [-] (:func:`decode_with_reserve`): 0.01 of
the built-in 8.5 kWh battery is ~85 Wh, some 10 s of a 30 kW deficit beyond what the generator
gives (docs/pdqn_td3.md, "Aggressive and noisy trips": 0.02 was measured and not kept)."""


def decode_with_reserve(veh: Vehicle, soc, wheel_speed_rad_per_s, demand_torque_nm, k, x, dt_s,
                        keep_on=False, charge=False, reserve_soc=RESERVE_SOC):
    """:func:`decode_action`, then (``charge`` True: the engine keeps charging, see
    :func:`keep_charging`) an engine-off request replaced by series at its most efficient power
    (:func:`charge_level`), then (``keep_on`` True: the engine must keep running, see
    :func:`keep_running`) an engine-off request replaced by series at its lowest power, then
    the reserve rule of :func:`~phev_ems.powertrain.hold_reserve` (``reserve_soc`` [-] above
    ``soc_min``, RESERVE_SOC unless given; 0: no reserve): the action the environment and the
    trained policy apply. Returns (engine torque [N m], clutch, projected)."""
    torque, clutch, projected = decode_action(veh, wheel_speed_rad_per_s, k, x)
    efficient = series_torque_nm(veh, charge_level(veh))
    torque = jnp.where(jnp.asarray(charge, bool) & (torque <= 0.0), efficient, torque)
    lowest = series_torque_nm(veh, 0.0)
    torque = jnp.where(jnp.asarray(keep_on, bool) & (torque <= 0.0), lowest, torque)
    if isinstance(reserve_soc, jax.Array) or float(reserve_soc) > 0.0:  # 0 (static): no rule
        torque, clutch = hold_reserve(veh, soc, wheel_speed_rad_per_s, demand_torque_nm, torque,
                                      clutch, dt_s, reserve_soc)
    return torque, clutch, projected


def decode_agent_action(veh: Vehicle, soc, wheel_speed_rad_per_s, demand_torque_nm, k, x, dt_s,
                        engine_on, engine_on_s, min_on_s, charge_band, reserve_soc,
                        burst_reserve_soc=0.0, burst=False):
    """The action the environment and the trained policy apply, one rule for both: from the
    engine's state before the step (``engine_on``, and since its start ``engine_on_s`` [s]),
    :func:`decode_with_reserve` with the minimum on-time (:func:`keep_running`, ``min_on_s``
    [s]), the charging hysteresis (:func:`keep_charging`, ``charge_band`` [-]) and the charge
    reserve of the training: ``reserve_soc`` [-], or ``burst_reserve_soc`` [-] once the trip
    has asked for a burst (``burst``, :func:`burst_seen` up to this step; :func:`trip_reserve_soc`).
    Returns (engine torque [N m], clutch, projected)."""
    reserve_soc = trip_reserve_soc(reserve_soc, burst_reserve_soc, burst)
    hold = keep_running(engine_on, engine_on_s, min_on_s)
    charge = keep_charging(veh, engine_on, soc, charge_band, reserve_soc)
    return decode_with_reserve(veh, soc, wheel_speed_rad_per_s, demand_torque_nm, k, x, dt_s,
                               hold, charge, reserve_soc)


def keep_running(engine_on, engine_on_s, min_on_s):
    """Whether a running engine must keep running: it ran on the previous step and has run for
    less than ``min_on_s`` [s] since its start (``engine_on_s`` [s]). A minimum on-time: a
    short-horizon agent that pays each start only when it happens stops and restarts the engine
    every few seconds (as the myopic ECMS does); ``min_on_s = 0`` never holds."""
    return jnp.asarray(engine_on, bool) & (engine_on_s < min_on_s)


def keep_charging(veh: Vehicle, engine_on, soc, charge_band, reserve_soc=RESERVE_SOC):
    """Whether a running engine must keep charging: it ran on the previous step and SOC is
    below ``soc_min + reserve_soc + charge_band`` [-] (``charge_band`` 0: never; ``reserve_soc``
    RESERVE_SOC unless given). A hysteresis
    above the reserve band: once the engine runs at a low SOC it charges the battery at its most
    efficient series power up to that SOC, as DP does (a few long charging runs at ~45 kW),
    instead of the reserve rule's load following (the generator at the motor's power, low and
    inefficient, with a start every time SOC leaves the band)."""
    top = veh.battery.soc_min + reserve_soc + charge_band
    return jnp.asarray(engine_on, bool) & (soc < top) & (charge_band > 0)


def charge_level(veh: Vehicle) -> float:
    """The series level (:func:`series_torque_nm`) of the least fuel per kWh of generator output
    at standstill (the built-in DM-i: level 0.49, 40.5 kW, 234 g/kWh), on 101 levels."""
    # Cached by the vehicle without its start fuel, which plays no part here: inside a
    # simulation the vehicle holds it traced (phev_ems.powertrain.join_start_fuel), unhashable.
    return _charge_level(veh.without_start_fuel)


@functools.lru_cache(maxsize=16)
def _charge_level(veh: Vehicle) -> float:
    with jax.ensure_compile_time_eval():
        levels = jnp.linspace(0.0, 1.0, 101)
        # One compiled program, evaluated now even inside a trace: op by op, each of its ~70
        # operations compiled apart, ~6 s of every new process.
        return float(levels[int(_least_fuel_per_kwh(veh, levels))])


@jax.jit
def _least_fuel_per_kwh(veh: Vehicle, levels):
    """The index of the series level of least fuel per kWh of generator output."""
    t = series_torque_nm(veh, levels)
    zero = jnp.zeros_like(t)
    m = mechanics(veh, zero, zero, t, zero)
    return jnp.argmin(m.fuel_rate_g_per_s / jnp.maximum(m.generator_power_w, 1.0))


def series_torque_nm(veh: Vehicle, level):
    """Engine torque [N m] of series operation at ``level`` in [0, 1] of the generator's range
    [SERIES_MIN_POWER_W, P_max] on the optimal line."""
    series = veh.engine.series_torque_by_power_nm
    p_max = series.x0 + series.dx * (series.values.shape[0] - 1)
    p_min = jnp.minimum(SERIES_MIN_POWER_W, p_max)
    return series(p_min + level * (p_max - p_min))


def decode_action(veh: Vehicle, wheel_speed_rad_per_s, k, x):
    """Hybrid action -> (engine torque [N m], clutch, projected).

    The clutch request ``k`` is projected to open where the engine speed would leave its window
    with the clutch engaged (``projected`` True: the paper's p_omega_e case). The parameter
    ``x[k]`` in [-1, 1] gives the fraction f = (x + 1) / 2.

    * Clutch engaged (parallel or engine direct drive, both with the engine running):
      torque = (0.1 + 0.9 f) T_max(omega_e) at the wheel-coupled engine speed.
    * Clutch open: f below ENGINE_OFF_FRACTION (0.1) is EV (engine off, torque 0); above it the
      level l = (f - 0.1) / 0.9 runs series on the optimal line at the engine torque whose
      generator output is l P_max, so that the parameter is linear in power (along the optimal
      line torque is very non-linear in power: 90 N m is 14 kW, 115 N m is 58 kW).

    An engaged clutch with the engine off would only duplicate EV driving; leaving it out
    removes a flat region of the clutched parameter where the actor's gradient vanishes. The
    series floor SERIES_MIN_POWER_W removes the engine's inefficient low-power end.
    """
    k = jnp.asarray(k, jnp.int32)
    # Clutched, the limit depends only on the wheel-coupled speed: one call gives both.
    _, t_max_c, can_engage = engine_limits(veh, wheel_speed_rad_per_s, 0.0, 1.0)
    clutch = jnp.where(can_engage, k, 0)
    projected = (k == 1) & ~can_engage
    xk = jnp.take_along_axis(x, clutch[..., None], axis=-1)[..., 0] if x.ndim > 1 else x[clutch]
    frac = (jnp.clip(xk, -1.0, 1.0) + 1.0) * 0.5
    level = jnp.clip((frac - ENGINE_OFF_FRACTION) / (1.0 - ENGINE_OFF_FRACTION), 0.0, 1.0)
    t_series = jnp.where(frac >= ENGINE_OFF_FRACTION, series_torque_nm(veh, level), 0.0)
    t_clutched = (ENGINE_OFF_FRACTION + (1.0 - ENGINE_OFF_FRACTION) * frac) * t_max_c
    torque = jnp.where(clutch == 1, t_clutched, t_series)
    return torque, clutch.astype(jnp.float32), projected


def to_env_action(n: int, k, x):
    """The agent's (discrete action, parameters) as the environment's (clutch, x).

    With 2 actions they are the same. With 3: EV is (0, x_0 = -1), series is (0, x_0) with the
    agent's x_0 in [-1, 1] mapped onto the environment's series range (-0.8, 1] (above the
    engine-off band), clutch engaged is (1, x_1)."""
    if n == 2:
        return k, x
    x_off = 2.0 * ENGINE_OFF_FRACTION - 1.0   # top of the engine-off band of the env's x_0
    series = x_off + 0.5 * (1.0 - x_off) * (x[..., 0] + 1.0)
    x0 = jnp.where(k == 0, -1.0, jnp.maximum(series, x_off + 1e-4))
    return (k == 2).astype(jnp.int32), jnp.stack([x0, x[..., 1]], axis=-1)
