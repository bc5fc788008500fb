"""The common powertrain step: written once, vectorized, used by every strategy.

The step is split in two pure functions so that Dynamic Programming and ECMS can evaluate the
SOC-independent part once per (time step, control) (:mod:`phev_ems.powertrain.controls`):

* :func:`mechanics` turns (wheel speed, wheel demand, engine torque request, clutch) into the
  operating points of engine, generator, drive motor and brake, the fuel rate and the battery
  terminal power. It does not depend on SOC except through the flag ``regen_ok``
  (:func:`regen_allowed`).
* :func:`~phev_ems.powertrain.battery.battery` integrates the Rint battery over one step at a
  given SOC.

:func:`step` composes them. All inputs broadcast, all outputs are arrays of the broadcast shape.
Speeds in rad/s, torques in N m, powers in W, SOC in [0, 1], time in s.
"""

from __future__ import annotations

from dataclasses import replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..defaults import DIRECT_DRIVE_TOL_NM, POWER_TOL_W, TORQUE_TOL_NM
from ..units import G_PER_KG, J_PER_KWH
from ..vehicle import Vehicle
from .battery import BatteryStep, battery, power_limits

# Operating modes reported on every step.
EV, SERIES, PARALLEL, ENGINE_DIRECT, REGEN, MECH_BRAKE = range(6)
MODE_NAMES = ("ev", "series", "parallel", "engine_direct", "regen", "mech_brake")


class Mechanics(NamedTuple):
    """SOC-independent operating point of one step (all arrays)."""

    engine_speed_rad_per_s: jnp.ndarray
    engine_torque_nm: jnp.ndarray      # applied (projected into its limits)
    engine_on: jnp.ndarray
    clutch: jnp.ndarray                 # 0/1 as float
    fuel_rate_g_per_s: jnp.ndarray
    generator_speed_rad_per_s: jnp.ndarray
    generator_torque_nm: jnp.ndarray    # >= 0 generating
    generator_power_w: jnp.ndarray      # electrical output, >= 0
    motor_speed_rad_per_s: jnp.ndarray
    motor_torque_nm: jnp.ndarray        # > 0 motoring, < 0 generating
    motor_power_w: jnp.ndarray          # electrical input, < 0 when generating
    brake_torque_nm: jnp.ndarray        # mechanical brake at the wheel, >= 0
    shortfall_nm: jnp.ndarray           # positive wheel demand not delivered, >= 0
    battery_power_w: jnp.ndarray        # terminal power, > 0 discharging (incl. auxiliaries)
    engine_ok: jnp.ndarray              # request within the engine's speed and torque limits
    mode: jnp.ndarray


def engine_limits(veh: Vehicle, wheel_speed_rad_per_s, engine_torque_nm, clutch):
    """Engine speed [rad/s] for a request and the largest torque [N m] allowed at that speed.

    Clutch engaged: the engine turns with the wheel, eq. (5), and must be inside
    [min_engage_speed, max_speed]. Disengaged: the engine runs on the optimal operating line at the
    requested torque and drives the generator, whose envelope also bounds the engine torque.
    """
    e, tr, gen = veh.engine, veh.transmission, veh.generator
    engaged = clutch > 0.5
    coupled_speed = wheel_speed_rad_per_s * tr.engine_to_wheel_ratio
    t_req = jnp.clip(engine_torque_nm, 0.0, e.max_torque_nm)
    ool_speed = e.ool_speed_rad_per_s(t_req)
    speed = jnp.where(engaged, coupled_speed, ool_speed)
    speed_ok = jnp.where(
        engaged,
        (coupled_speed >= e.min_engage_speed_rad_per_s) & (coupled_speed <= e.max_speed_rad_per_s),
        True,
    )
    t_max = jnp.where(speed_ok, e.max_torque_curve_nm(speed), 0.0)
    gen_speed = speed * tr.engine_to_generator_ratio
    gen_limit = jnp.where(
        gen_speed <= gen.max_speed_rad_per_s,
        gen.max_torque_curve_nm(gen_speed) * tr.engine_to_generator_ratio
        / tr.engine_generator_efficiency,
        0.0,
    )
    t_max = jnp.where(engaged, t_max, jnp.minimum(t_max, gen_limit))
    return speed, t_max, speed_ok


def regen_allowed(veh: Vehicle, soc):
    """The regeneration rule: the drive motor may generate while SOC < ``soc_max`` (paper
    Section 5.3); at and above it the mechanical brake takes all negative torque."""
    return jnp.asarray(soc) < veh.battery.soc_max


def _peak(values):
    """The largest value of a map, computed once while tracing when the map is concrete (a static
    vehicle): left in the program, XLA constant-folds the reduction over the whole map on every
    compilation, > 1 s each time ("Constant folding an instruction is taking > 1s")."""
    if isinstance(values, jax.core.Tracer):
        return jnp.max(values)
    return jnp.float32(np.max(np.asarray(values)))


def _generator_point(veh: Vehicle, engine_speed, engine_torque, k_c):
    """Generator speed [rad/s], torque [N m] and electric output [W], eqs. (10)-(11) in
    power-consistent form: omega_g = i_g omega_e, T_g = T_e eta / i_g (clutch open only)."""
    tr = veh.transmission
    gen_speed = engine_speed * tr.engine_to_generator_ratio * (1.0 - k_c)
    gen_torque = engine_torque * tr.engine_generator_efficiency / tr.engine_to_generator_ratio * (
        1.0 - k_c)
    gen_power = gen_torque * gen_speed * veh.generator.efficiency(gen_speed, gen_torque)
    return gen_speed, gen_torque, gen_power


def _motor_and_brake(veh: Vehicle, wheel, demand, engine_torque, k_c, gen_power, regen_ok):
    """Drive motor and mechanical brake split, eqs. (6)-(9): (motor speed [rad/s], motor torque
    [N m], motor electric power [W], brake torque at the wheel [N m], shortfall at the wheel
    [N m], > 0 when the positive demand is not met)."""
    tr, mot, b = veh.transmission, veh.motor, veh.battery
    t_mb = demand - engine_torque * tr.engine_to_wheel_ratio * tr.efficiency * k_c  # at the wheel
    m_speed = wheel * tr.motor_to_wheel_ratio
    t_env = jnp.where(m_speed <= mot.max_speed_rad_per_s, mot.max_torque_curve_nm(m_speed), 0.0)
    # Generating torque: the envelope, and no more than the battery can take at its charge-current
    # limit (at nominal voltage, a conservative power: the terminal voltage is higher when
    # charging); the mechanical brake takes the rest.
    p_room = jnp.maximum(b.max_charge_current_a * b.nominal_voltage_v + b.aux_power_w - gen_power,
                         0.0)
    # With the map's best efficiency the electric power T w eta(T) can never exceed the room.
    t_batt = p_room / (jnp.maximum(m_speed, 1e-3) * _peak(mot.efficiency.values))
    t_gen_env = jnp.where(regen_ok, jnp.minimum(t_env, t_batt), 0.0)
    drive = t_mb > 0
    t_m_drive = jnp.minimum(t_mb / (tr.motor_to_wheel_ratio * tr.efficiency), t_env)
    t_m_regen = jnp.maximum(t_mb * tr.efficiency / tr.motor_to_wheel_ratio, -t_gen_env)
    t_m = jnp.where(drive, t_m_drive, t_m_regen)
    shortfall = jnp.where(drive, t_mb - t_m * tr.motor_to_wheel_ratio * tr.efficiency, 0.0)
    brake = jnp.where(drive, 0.0, t_m * tr.motor_to_wheel_ratio / tr.efficiency - t_mb)
    eta_m = mot.efficiency(m_speed, t_m)
    p_mech = t_m * m_speed
    m_power = jnp.where(p_mech > 0, p_mech / eta_m, p_mech * eta_m)
    return m_speed, t_m, m_power, brake, jnp.maximum(shortfall, 0.0)


def _mode(engine_on, k_c, demand, motor_torque):
    """Operating mode of each step (EV, SERIES, PARALLEL, ENGINE_DIRECT, REGEN, MECH_BRAKE)."""
    direct = jnp.abs(motor_torque) < DIRECT_DRIVE_TOL_NM
    mode = jnp.where(
        engine_on,
        jnp.where(k_c > 0, jnp.where(direct, ENGINE_DIRECT, PARALLEL), SERIES),
        jnp.where(demand < 0, jnp.where(motor_torque < 0, REGEN, MECH_BRAKE), EV),
    )
    return mode.astype(jnp.int32)


def mechanics(veh: Vehicle, wheel_speed_rad_per_s, demand_torque_nm, engine_torque_nm, clutch,
              regen_ok=True) -> Mechanics:
    """Operating point of every component for one step (paper eqs. 4-11).

    Parameters
    ----------
    wheel_speed_rad_per_s : wheel speed, step mean [rad/s]
    demand_torque_nm : torque demanded at the wheels, eq. (3) [N m]
    engine_torque_nm : requested engine torque [N m]; 0 means engine off
    clutch : 1 engaged (engine coupled to the wheels), 0 open (engine drives the generator)
    regen_ok : False stops the drive motor from generating (the battery is full, see
        :func:`regen_allowed`); the mechanical brake then takes all negative torque.
    """
    wheel = jnp.asarray(wheel_speed_rad_per_s, jnp.float32)
    demand = jnp.asarray(demand_torque_nm, jnp.float32)
    t_req = jnp.asarray(engine_torque_nm, jnp.float32)
    k_c = (jnp.asarray(clutch) > 0.5).astype(jnp.float32)

    # Engine: speed from eq. (5) or the optimal line, torque projected into its limits, eq. (4).
    speed_req, t_max, speed_ok = engine_limits(veh, wheel, t_req, k_c)
    t_e = jnp.clip(t_req, 0.0, t_max)
    on = t_e > 0.0
    eng_speed = jnp.where(on | (k_c > 0), speed_req, 0.0)
    fuel = jnp.where(on, veh.engine.fuel_rate_g_per_s(eng_speed, t_e), 0.0)
    # The clutch may only close inside the engine's speed window, whatever the torque.
    engine_ok = (t_req <= t_e + TORQUE_TOL_NM) & (t_req >= 0.0) & speed_ok

    gen_speed, gen_torque, gen_power = _generator_point(veh, eng_speed, t_e, k_c)
    m_speed, t_m, m_power, brake, shortfall = _motor_and_brake(veh, wheel, demand, t_e, k_c,
                                                              gen_power, regen_ok)
    p_batt = m_power + veh.battery.aux_power_w - gen_power
    return Mechanics(
        engine_speed_rad_per_s=eng_speed, engine_torque_nm=t_e, engine_on=on, clutch=k_c,
        fuel_rate_g_per_s=fuel, generator_speed_rad_per_s=gen_speed, generator_torque_nm=gen_torque,
        generator_power_w=gen_power, motor_speed_rad_per_s=m_speed, motor_torque_nm=t_m,
        motor_power_w=m_power, brake_torque_nm=brake, shortfall_nm=shortfall,
        battery_power_w=p_batt, engine_ok=engine_ok, mode=_mode(on, k_c, demand, t_m),
    )


def step_cost_cny(veh: Vehicle, fuel_rate_g_per_s, battery_power_w, dt_s):
    """Cost of one step, paper eq. (26): fuel plus electricity (charging credited alike) [CNY]."""
    c, e = veh.cost, veh.engine
    fuel_l = fuel_rate_g_per_s * dt_s / G_PER_KG / e.fuel_density_kg_per_l
    elec_kwh = battery_power_w * dt_s / J_PER_KWH / (c.battery_efficiency * c.charger_efficiency)
    return c.fuel_price_cny_per_l * fuel_l + c.electricity_price_cny_per_kwh * elec_kwh


class StepOut(NamedTuple):
    mech: Mechanics
    batt: BatteryStep
    cost_cny: jnp.ndarray
    feasible: jnp.ndarray
    """The requested action was feasible as given: engine request inside its limits, demand met
    and the battery inside its limits (then it was applied unchanged)."""
    projected: jnp.ndarray
    """The requested action could not meet the demand and was replaced (see :func:`step`)."""
    started: jnp.ndarray = None
    """The engine started on this step (off before, on now); its start fuel is in the cost."""


def _evaluate(veh: Vehicle, soc, wheel, demand, engine_torque_nm, clutch, dt_s):
    """Mechanics, battery, cost and feasibility of one action as requested."""
    mech = mechanics(veh, wheel, demand, engine_torque_nm, clutch, regen_allowed(veh, soc))
    batt = battery(veh, soc, mech.battery_power_w, dt_s)
    cost = step_cost_cny(veh, mech.fuel_rate_g_per_s, batt.power_w, dt_s)
    feasible = mech.engine_ok & (mech.shortfall_nm <= TORQUE_TOL_NM) & batt.ok
    met = (mech.shortfall_nm <= TORQUE_TOL_NM) & (batt.shortfall_w <= POWER_TOL_W)
    lack_w = mech.shortfall_nm * wheel + jnp.maximum(batt.shortfall_w, 0.0)
    return StepOut(mech, batt, cost, feasible, jnp.zeros_like(feasible)), met, lack_w


def _fallback(veh: Vehicle, soc, wheel, m: Mechanics, dt_s, p_max_w=None, rescue=True):
    """The correction of an action that leaves demand undelivered: (engine torque [N m], clutch).

    The engine's output is raised by what is missing, in the action's own clutch state: clutch
    open (EV or series), the generator is set to the electric power the motor and the auxiliaries
    need beyond what the battery can give at this SOC (its power limit,
    :func:`~phev_ems.powertrain.battery.power_limits`); clutched, or where the motor alone cannot
    deliver the wheel torque, the engine torque is raised by the motor power the battery cannot
    serve and the torque the motor cannot deliver, up to T_max. 1 % + 100 W of margin keep the
    corrected request inside the battery limit. ``p_max_w`` [W] replaces the battery's discharge
    limit (:func:`hold_reserve`: 0, the engine covers all it can).

    ``rescue``: a clutched request whose engine, at the speed the wheel imposes, cannot cover
    what is missing even at T_max (and whose motor could deliver the wheel torque alone) is
    corrected to series at the generator's full power instead, the engine then free to run at
    the speed of its power (found on 3xCLTC: a clutched engine at 99 N m and 99 km/h with the
    battery at its floor missed 3.5 kW, series delivered it with 7 kW to spare).
    """
    tr, b = veh.transmission, veh.battery
    p_max = power_limits(veh, soc, dt_s)[1] if p_max_w is None else p_max_w
    allowed = p_max * 0.99 - 100.0 - b.aux_power_w          # motor power the battery can serve
    need_gen = jnp.maximum(m.motor_power_w - allowed, 0.0)   # from the generator, clutch open
    t_series = jnp.where(need_gen > 0, veh.engine.series_torque_by_power_nm(need_gen),
                         m.engine_torque_nm * (1.0 - m.clutch))
    _, t_max, can_engage = engine_limits(veh, wheel, 0.0, 1.0)
    w_e = jnp.maximum(wheel * tr.engine_to_wheel_ratio, 1.0)
    excess = jnp.maximum(m.motor_power_w - allowed, 0.0) + (1.0 - m.clutch) * m.generator_power_w
    need = (m.engine_torque_nm * m.clutch + excess / (w_e * tr.efficiency)
            + m.shortfall_nm / (tr.engine_to_wheel_ratio * tr.efficiency))
    motor_short = m.shortfall_nm > TORQUE_TOL_NM
    capped = rescue & can_engage & (m.clutch > 0.5) & (need > t_max) & ~motor_short
    t_series = jnp.where(capped, veh.engine.series_torque_by_power_nm.values[-1], t_series)
    clutched = can_engage & (((m.clutch > 0.5) & ~capped) | motor_short)
    t = jnp.where(clutched, jnp.minimum(need, t_max), t_series)
    return t, clutched.astype(jnp.float32)


def hold_reserve(veh: Vehicle, soc, wheel_speed_rad_per_s, demand_torque_nm, engine_torque_nm,
                 clutch, dt_s, reserve_soc):
    """A charge reserve above the floor: (engine torque [N m], clutch) to apply.

    Below ``soc_min + reserve_soc`` [-], an action whose motor draws power for traction is
    replaced by :func:`_fallback`'s correction with no battery power allowed: the engine (the
    generator with the clutch open, the engine torque clutched) covers all of the motor's power
    and the auxiliaries that it can, the battery only the rest. So the battery keeps a reserve
    for the moments the engine alone cannot follow the trace; a strategy that meets the floor
    with the clutch open at a demand beyond the generator's power would otherwise miss demand.
    Actions above the band, or not drawing for traction, are returned unchanged. A rule of a
    strategy's action (the trained agent's, :mod:`phev_ems.rl.actions`), not of the physics: the
    returned action is what the simulator applies and records.
    """
    def held():
        w = jnp.asarray(wheel_speed_rad_per_s, jnp.float32)
        d = jnp.asarray(demand_torque_nm, jnp.float32)
        m = mechanics(veh, w, d, engine_torque_nm, clutch, regen_allowed(veh, soc))
        t_f, k_f = _fallback(veh, soc, w, m, dt_s, p_max_w=0.0, rescue=False)
        use = (soc < veh.battery.soc_min + reserve_soc) & (m.motor_power_w > 0) & (
            m.battery_power_w > 0)
        return (jnp.where(use, t_f, engine_torque_nm).astype(jnp.float32),
                jnp.where(use, k_f, jnp.asarray(clutch, jnp.float32)))

    if isinstance(reserve_soc, jax.Array) and jnp.ndim(reserve_soc) == 0:
        # A reserve that one step has and the next has not (trip_reserve_soc): the rule's pass
        # through the mechanics only where there is one (in a sequential simulation the other
        # branch is skipped; under vmap both run). Without one no action is changed.
        unchanged = lambda: (jnp.asarray(engine_torque_nm, jnp.float32),  # noqa: E731
                             jnp.asarray(clutch, jnp.float32))
        return jax.lax.cond(reserve_soc > 0, held, unchanged)
    return held()


BURST_FRACTION = 0.8
"""A trip's demand counts as a burst above this fraction of the generator's full electric power
in series, at the wheel (:func:`burst_power_w`): at the floor the engine-generator alone then
barely follows it, or not at all."""


def burst_power_w(veh: Vehicle):
    """The wheel power [W] above which a step's demand is a burst: BURST_FRACTION of the
    generator's full electric power in series (the built-in DM-i: 0.8 x 61.8 kW = 49.4 kW; the
    peak of 3xWLTC is 41 kW, of US06 82 kW; with the battery at its floor the car meets up to
    ~53 kW)."""
    series = veh.engine.series_torque_by_power_nm
    return BURST_FRACTION * (series.x0 + series.dx * (series.values.shape[0] - 1))


def burst_seen(veh: Vehicle, seen, wheel_speed_rad_per_s, demand_torque_nm):
    """Whether the trip has asked for a burst (:func:`burst_power_w`) up to and including this
    step: ``seen`` (the previous steps') or this step's wheel power above it."""
    power_w = jnp.asarray(wheel_speed_rad_per_s) * jnp.asarray(demand_torque_nm)
    return jnp.asarray(seen, bool) | (power_w > burst_power_w(veh))


def trip_reserve_soc(reserve_soc, burst_reserve_soc, burst):
    """The charge reserve [-] of a step: ``reserve_soc``, or ``burst_reserve_soc`` if larger
    once the trip has asked for a burst (``burst``, :func:`burst_seen`): a trip that asks for
    one asks for more (US06), and with the battery at its floor the engine-generator alone cannot
    follow them. A Python float when ``burst_reserve_soc`` is 0 (static: the rule is traced only
    when it can apply)."""
    if float(burst_reserve_soc) <= 0.0:
        return reserve_soc
    return jnp.where(jnp.asarray(burst, bool), max(float(reserve_soc), float(burst_reserve_soc)),
                     jnp.float32(reserve_soc))


def _pick(use, a, b):
    return jax.tree_util.tree_map(lambda x, y: jnp.where(use, x, y), a, b)


def start_cost_cny(veh: Vehicle):
    """Cost of one engine start: ``start_fuel_g`` at the fuel price [CNY] (traced or not: the
    price per gram is a constant, times the start's fuel)."""
    e = veh.engine
    return e.start_fuel_g * (veh.cost.fuel_price_cny_per_l / G_PER_KG / e.fuel_density_kg_per_l)


def split_start_fuel(veh: Vehicle) -> tuple[Vehicle, float]:
    """(``veh`` with ``start_fuel_g`` 0, its ``start_fuel_g`` [g]): what a jitted function takes
    as its static vehicle and as a traced number (:func:`join_start_fuel` puts them together
    inside), so that vehicles that differ only in the start's fuel (compare's starts table at
    0 g) share their compiled programs. The numbers are the same to the bit: the start cost is
    the start's fuel times the same constant price per gram, in float32 either way."""
    return veh.without_start_fuel, float(veh.engine.start_fuel_g)


def join_start_fuel(base: Vehicle, start_fuel_g) -> Vehicle:
    """``base`` (of :func:`split_start_fuel`) with its start fuel [g] (a traced float32 inside a
    jitted function). The result holds a tracer: it is never hashed (it is no static argument
    and no cache key)."""
    return replace(base, engine=replace(base.engine, start_fuel_g=start_fuel_g))


def step(veh: Vehicle, soc, wheel_speed_rad_per_s, demand_torque_nm, engine_torque_nm, clutch,
         dt_s, engine_was_on=True, lazy_correction=None) -> StepOut:
    """The full powertrain step at a given SOC. Regeneration stops at SOC >= ``soc_max``.

    The car follows the trace whenever it physically can: an action that leaves demand
    undelivered (the battery at its floor or power limit, the motor beyond its envelope) is
    projected onto the correction of :func:`_fallback`, which raises the engine's output by what
    is missing, if that misses less. ``projected`` marks such steps and ``feasible`` (the request
    was feasible as given) is then False. An action that meets the demand is applied unchanged.
    (One correction, not a search: a second candidate evaluated on every step makes XLA split
    the simulation loop and run it ten times slower; and evaluated only when needed.)

    ``engine_was_on``: the engine's state before the step; a start (off -> on) adds
    :func:`start_cost_cny` to the cost (True, the default, charges no start).

    ``lazy_correction``: evaluate the correction only when some action of the call misses
    demand (``lax.cond``; the numbers are the same up to XLA's fusion of the branches, ~1e-8
    of a trip's cost). None: for a single vehicle-step (under vmap, e.g. the RL environments,
    the conditional becomes a select), not for arrays, where it costs compile time;
    the simulation passes True (its whole batch per step, and its final recompute).
    """
    w = jnp.asarray(wheel_speed_rad_per_s, jnp.float32)
    d = jnp.asarray(demand_torque_nm, jnp.float32)
    req, met, lack = _evaluate(veh, soc, w, d, engine_torque_nm, clutch, dt_s)

    def corrected():
        t_f, k_f = _fallback(veh, soc, w, req.mech, dt_s)
        alt, _, lack_f = _evaluate(veh, soc, w, d, t_f, k_f, dt_s)
        use = ~met & (lack_f < lack)
        return _pick(use, alt, req), use

    # The correction only where some action misses demand (a few % of steps): skipped in a
    # sequential simulation, where it is most of the step's work; under vmap both branches run.
    lazy = jnp.ndim(met) == 0 if lazy_correction is None else lazy_correction
    if lazy:
        none = jnp.zeros_like(met)
        out, use = jax.lax.cond(jnp.all(met), lambda: (_pick(none, req, req), none), corrected)
    else:
        out, use = corrected()
    out = out._replace(mech=out.mech._replace(engine_ok=req.mech.engine_ok))  # of the request
    started = out.mech.engine_on & ~jnp.asarray(engine_was_on, bool)
    cost = out.cost_cny + jnp.where(started, start_cost_cny(veh), 0.0)
    return out._replace(cost_cny=cost, feasible=req.feasible & ~use, projected=use,
                        started=started)
