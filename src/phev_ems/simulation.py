"""Run a strategy over a drive cycle with the common powertrain step (a jitted lax.scan, run in
blocks of steps)."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .cycles import DriveCycle
from .defaults import POWER_TOL_W, TORQUE_TOL_NM
from .errors import InputError
from .powertrain import (
    MODE_NAMES,
    end_soc_credit_cny,
    join_start_fuel,
    split_start_fuel,
    step,
    wheel_demand,
)
from .runfolder import write_json
from .strategies import ActionSequence, Observation, Strategy, get_strategy
from .strategies.base import trip_total_m
from .units import G_PER_KG, J_PER_KWH
from .vehicle import Vehicle

SUMMARY_KEYS = (
    "strategy", "cycle", "repeat", "soc0", "soc_end", "soc_min", "soc_max", "distance_km",
    "duration_s",
    "fuel_l", "fuel_l_per_100km", "electricity_kwh", "cost_cny", "cost_corrected_cny",
    "end_soc_credit_cny", "clutch_engaged_pct",
    "engine_on_pct", "engine_starts", "engine_starts_per_100km", "engine_on_run_median_s",
    "shortfall_s", "projected_s", "wall_s",
)

TRAJECTORY_COLUMNS = (
    "time_s", "speed_mps", "accel_mps2", "demand_torque_nm", "wheel_speed_rad_per_s",
    "engine_speed_rad_per_s", "engine_torque_nm", "engine_torque_request_nm", "clutch",
    "generator_speed_rad_per_s", "generator_torque_nm", "generator_power_w",
    "motor_speed_rad_per_s", "motor_torque_nm", "motor_power_w", "brake_torque_nm",
    "shortfall_nm", "battery_shortfall_w", "mode", "battery_power_w", "current_a", "ocv_v", "soc", "soc_next",
    "fuel_rate_g_per_s", "cost_cny", "feasible", "projected", "engine_start",
)


@dataclass(frozen=True)
class CycleArrays:
    """Per-step inputs derived from a cycle (length n_steps)."""

    speed_mps: np.ndarray
    accel_mps2: np.ndarray
    wheel_speed_rad_per_s: np.ndarray
    demand_torque_nm: np.ndarray
    dt_s: float


def cycle_arrays(veh: Vehicle, cycle: DriveCycle) -> CycleArrays:
    """Step-mean speed, acceleration, wheel speed and wheel demand torque of a cycle."""
    vm, a, w, t, _ = wheel_demand(veh.body, cycle.speed_mps, cycle.grade_rad, cycle.dt_s)
    return CycleArrays(vm, a, w, t, cycle.dt_s)


def rollout(veh: Vehicle, strategy: Strategy, speed, accel, wheel, demand, soc0, dt_s,
            trip_m=None):
    """The simulation proper, pure and jittable: returns a dict of per-step arrays. ``trip_m``:
    the trip's distance [m] the strategies see (default: the sum over the given steps).

    Three parts (:func:`_prepare`, :func:`_loop`, :func:`_record`): the strategy's per-step
    quantities over the whole cycle; the scan, which carries only what is sequential (SOC, the
    engine state and the strategy's state) and records the actions and SOC; and every other
    per-step quantity, recomputed by the same vectorized :func:`~phev_ems.powertrain.step` over
    all steps at once (identical numbers, fewer ops in the loop). :func:`simulate` compiles
    them apart (:data:`loop_compiled`).
    """
    prep = _prepare(veh, strategy, speed, accel, wheel, demand, dt_s, trip_m)
    carry = _initial_carry(strategy, soc0, batched=False)
    _, rec = _loop(veh, strategy, carry, (jnp.arange(speed.shape[0]), speed, accel, wheel,
                                          demand, prep), dt_s, batched=False)
    return _record(veh, *rec, wheel, demand, dt_s)


def _prepare(veh, strategy, speed, accel, wheel, demand, dt_s, trip_m=None):
    """The strategy's SOC-independent per-step quantities (Strategy.prepare) of the whole cycle."""
    ts = jnp.arange(speed.shape[0])
    return strategy.prepare(veh, Observation(ts, speed, accel, wheel, demand, None, None, dt_s,
                                             trip_m=trip_m))


def _initial_carry(strategy, soc0, batched: bool):
    """(SOC, engine on, strategy state) at the start: the engine is off at the start of a trip,
    so a first start is charged like any other. ``batched``: ``soc0`` of shape (B,)."""
    soc0 = jnp.asarray(soc0, jnp.float32)
    state0 = strategy.init_state()
    if batched:
        state0 = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, soc0.shape + jnp.shape(x)),
                                        state0)
    return soc0, jnp.zeros(soc0.shape, bool), state0


def _loop(veh, strategy, carry, xs, dt_s, batched: bool):
    """The sequential part over the steps of ``xs`` = (step index, speed, acceleration, wheel
    speed, demand, the strategy's prepared slice): (final carry, (SOC, engine on before the
    step, engine torque request [N m], clutch) per step). ``batched``: a batch of vehicles (SOC
    of shape (B,)) stepped together: the strategy is vmapped, the step evaluates the whole batch
    at once (so its correction runs only on the steps where some vehicle of the batch needs it);
    the records are then (n, B)."""
    def act(state, obs):
        return strategy.act(veh, state, obs)

    def body(carry, x):
        soc, on, state = carry
        t, v, a, w, td, prep = x
        if batched:
            state, a_ = jax.vmap(lambda st, s_, o_: act(st, Observation(t, v, a, w, td, s_, prep,
                                                                          dt_s, o_)))(state, soc, on)
        else:
            state, a_ = act(state, Observation(t, v, a, w, td, soc, prep, dt_s, on))
        out = step(veh, soc, w, td, a_.engine_torque_nm, a_.clutch, dt_s, on,
                   lazy_correction=True)
        return (out.batt.soc_next, out.mech.engine_on, state), (soc, on, a_.engine_torque_nm,
                                                                 a_.clutch)

    return jax.lax.scan(body, carry, xs, unroll=UNROLL)


def _record(veh, soc, was_on, torque_req, clutch, wheel, demand, dt_s):
    """Every per-step quantity of the trajectory from the loop's records, by one vectorized
    :func:`~phev_ems.powertrain.step` over all steps (a batch: SOC etc. of shape (B, n), wheel
    speed and demand of shape (1, n))."""
    torque_req = jnp.asarray(torque_req, jnp.float32)
    out = step(veh, soc, wheel, demand, torque_req, clutch, dt_s, was_on, lazy_correction=True)
    m, b = out.mech, out.batt
    return dict(
        engine_speed_rad_per_s=m.engine_speed_rad_per_s, engine_torque_nm=m.engine_torque_nm,
        engine_torque_request_nm=jnp.broadcast_to(torque_req, soc.shape),
        clutch=m.clutch, generator_speed_rad_per_s=m.generator_speed_rad_per_s,
        generator_torque_nm=m.generator_torque_nm, generator_power_w=m.generator_power_w,
        motor_speed_rad_per_s=m.motor_speed_rad_per_s, motor_torque_nm=m.motor_torque_nm,
        motor_power_w=m.motor_power_w, brake_torque_nm=m.brake_torque_nm,
        shortfall_nm=m.shortfall_nm, battery_shortfall_w=b.shortfall_w, mode=m.mode,
        battery_power_w=b.power_w,
        current_a=b.current_a, ocv_v=b.ocv_v, soc=soc, soc_next=b.soc_next,
        fuel_rate_g_per_s=m.fuel_rate_g_per_s, cost_cny=out.cost_cny, feasible=out.feasible,
        projected=out.projected, engine_start=out.started,
    )


UNROLL = 1

LENGTH_BUCKET = 1024
"""The compiled simulation runs a cycle padded at its end with standstill to a whole number of
blocks of this many steps, then cuts the padding off (every strategy is causal, and standstill
adds no distance to the trip, so the padding changes no number before it). The loop
(:data:`loop_compiled`) runs one block per call, carrying SOC, the engine state and the
strategy's state from block to block: one program serves a strategy on a vehicle for cycles of
every length. Only the strategy's ``prepare`` and the record (vectorized, quick to compile) are
compiled per length, and the record is shared by every strategy. The numbers are those of one
scan over the whole cycle, to the bit (tests/test_simulate.py)."""


def _prepare_split(base, start_fuel_g, strategy, speed, accel, wheel, demand, dt_s, trip_m):
    return _prepare(join_start_fuel(base, start_fuel_g), strategy, speed, accel, wheel, demand,
                    dt_s, trip_m)


def _loop_split(base, start_fuel_g, strategy, carry, xs, dt_s, batched):
    return _loop(join_start_fuel(base, start_fuel_g), strategy, carry, xs, dt_s, batched)


def _record_split(base, start_fuel_g, soc, was_on, torque_req, clutch, wheel, demand, dt_s,
                  batched):
    if batched:     # (n, B) -> (B, n), the per-step inputs broadcast over the batch
        soc, was_on, torque_req, clutch = (x.T for x in (soc, was_on, torque_req, clutch))
        wheel, demand = wheel[None, :], demand[None, :]
    return _record(join_start_fuel(base, start_fuel_g), soc, was_on, torque_req, clutch, wheel,
                   demand, dt_s)


prepare_compiled = jax.jit(_prepare_split, static_argnums=0)
loop_compiled = jax.jit(_loop_split, static_argnums=(0, 6))
"""The compiled loop of :data:`LENGTH_BUCKET` steps: the vehicle without its start fuel static,
the start fuel traced (:func:`~phev_ems.powertrain.split_start_fuel`; one program for a vehicle
at any start cost)."""
record_compiled = jax.jit(_record_split, static_argnums=(0, 9))
"""The compiled record: one program per vehicle and length, whatever the strategy."""
_trip_total_jit = jax.jit(trip_total_m)


def _run_compiled(veh, strategy, speed, accel, wheel, demand, soc0, dt_s, trip_m, batched):
    """:func:`rollout` (or over a batch of SOC0) through the compiled parts, as NumPy arrays: the
    cycle padded with standstill to whole blocks (the padding's steps cut off again; every
    strategy is causal, so they change no number before them), the loop run block by block."""
    n = int(np.shape(speed)[0])
    n_run = padded_length(n)
    if trip_m is None:      # the trip of the given steps, before padding
        trip_m = _trip_total_jit(jnp.asarray(speed, jnp.float32), dt_s)
    speed, accel, wheel, demand = (_pad(x, n_run) for x in (speed, accel, wheel, demand))
    strategy = _pad_sequence(strategy, n, n_run)
    base, start_fuel_g = split_start_fuel(veh)
    start_fuel_g = np.float32(start_fuel_g)
    prep = prepare_compiled(base, start_fuel_g, strategy, speed, accel, wheel, demand, dt_s,
                            trip_m)
    # Sliced and joined on the host (views and one copy: no dispatch per block and array).
    xs = jax.device_get((np.arange(n_run, dtype=np.int32), speed, accel, wheel, demand, prep))
    carry = _initial_carry(strategy, soc0, batched)
    recs = []
    for i in range(0, n_run, LENGTH_BUCKET):
        block = jax.tree_util.tree_map(lambda x: x[i:i + LENGTH_BUCKET], xs)
        carry, rec = loop_compiled(base, start_fuel_g, strategy, carry, block, dt_s, batched)
        recs.append(rec)
    rec = [np.concatenate(parts) for parts in zip(*jax.device_get(recs))]
    out = record_compiled(base, start_fuel_g, *rec, wheel, demand, dt_s, batched)
    return {k: v[..., :n] for k, v in jax.device_get(out).items()}


def _rollout_jit(veh, strategy, speed, accel, wheel, demand, soc0, dt_s, trip_m=None):
    """:func:`rollout`, compiled (:func:`_run_compiled`)."""
    return _run_compiled(veh, strategy, speed, accel, wheel, demand, soc0, dt_s, trip_m,
                         batched=False)


def batch_rollout(veh, strategy, speed, accel, wheel, demand, soc0s, dt_s):
    """:func:`rollout` over a batch of initial SOC values (shape (B,)), compiled: a dict of
    (B, n_steps) arrays, the same numbers as B separate rollouts."""
    return _run_compiled(veh, strategy, speed, accel, wheel, demand, soc0s, dt_s, None,
                         batched=True)


@dataclass
class SimResult:
    """Per-step arrays (``trajectory``, SI units, one row per step of the cycle) and the
    ``summary``."""

    summary: dict
    trajectory: dict[str, np.ndarray]
    cycle: DriveCycle = field(repr=False)
    vehicle: Vehicle = field(repr=False)
    extra: dict = field(default_factory=dict)

    def write(self, out_dir: str | Path, plots: bool = True) -> Path:
        """Write summary.json, trajectory.csv and (optionally) PNG plots into ``out_dir``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "summary.json", self.summary)
        cols = list(self.trajectory)
        data = np.column_stack([np.asarray(self.trajectory[c], float) for c in cols])
        header = ",".join(cols)
        tmp = out / "trajectory.csv.tmp"
        np.savetxt(tmp, data, delimiter=",", header=header, comments="", fmt="%.6g")
        tmp.replace(out / "trajectory.csv")
        if plots:
            from .plots import plot_result

            plot_result(self, out)
        return out


def _atomic_write(path: Path, text: str):
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def check_soc0(soc0, vehicle: Vehicle | None = None) -> float:
    """``soc0`` as a float in (0, 1), and inside the vehicle's usable window
    [soc_min, soc_max] when a vehicle is given; an InputError otherwise."""
    try:
        s = float(soc0)
    except (TypeError, ValueError):
        raise InputError(f"soc0 must be a number in (0, 1), got {soc0!r}") from None
    if not np.isfinite(s) or not 0.0 < s < 1.0:
        raise InputError(f"soc0 must be in (0, 1), got {soc0!r}")
    if vehicle is not None:
        lo, hi = float(vehicle.battery.soc_min), float(vehicle.battery.soc_max)
        if not lo - 1e-9 <= s <= hi + 1e-9:
            raise InputError(f"soc0 = {s:g} is outside the vehicle's usable SOC window "
                             f"[{lo:g}, {hi:g}] (battery soc_min / soc_max)")
    return s


def check_inputs(vehicle, cycle) -> DriveCycle:
    """Type checks of the public API's vehicle and cycle arguments (a cycle may be given by
    name); returns the cycle."""
    if not isinstance(vehicle, Vehicle):
        raise InputError(f"vehicle must be a phev_ems.Vehicle (phev_ems.load_vehicle()), got "
                         f"{type(vehicle).__name__}")
    if isinstance(cycle, (str, Path)):
        from .cycles import load_cycle

        cycle = load_cycle(cycle)
    if not isinstance(cycle, DriveCycle):
        raise InputError(f"cycle must be a phev_ems.DriveCycle (phev_ems.load_cycle('wltc')) or "
                         f"a cycle name, got {type(cycle).__name__}")
    return cycle


def simulate(vehicle: Vehicle, cycle: DriveCycle, strategy: str | Strategy, soc0: float
             ) -> SimResult:
    """Run ``strategy`` (a name such as ``"cdcs"`` or a :class:`Strategy`) over ``cycle`` from
    initial SOC ``soc0`` and return the per-step trajectory and the summary."""
    cycle = check_inputs(vehicle, cycle)
    soc0 = check_soc0(soc0, vehicle)
    strat = get_strategy(strategy)
    t0 = time.perf_counter()
    ca = cycle_arrays(vehicle, cycle)
    # The trip's distance summed over the cycle's own steps, as an unpadded run sums it.
    trip_m = _trip_total_jit(jnp.asarray(ca.speed_mps, jnp.float32), ca.dt_s)
    rec = _rollout_jit(vehicle, strat, ca.speed_mps, ca.accel_mps2, ca.wheel_speed_rad_per_s,
                       ca.demand_torque_nm, soc0, ca.dt_s, trip_m)
    rec = jax.device_get(rec)
    wall = time.perf_counter() - t0
    traj = {
        "time_s": np.asarray(cycle.time_s[:-1], float),
        "speed_mps": ca.speed_mps, "accel_mps2": ca.accel_mps2,
        "demand_torque_nm": ca.demand_torque_nm, "wheel_speed_rad_per_s": ca.wheel_speed_rad_per_s,
    }
    traj.update({k: np.asarray(v) for k, v in rec.items()})
    traj = {k: traj[k] for k in TRAJECTORY_COLUMNS}
    summary = summarize(vehicle, cycle, traj, strat.name, soc0, wall)
    return SimResult(summary, traj, cycle, vehicle)


def padded_length(n_steps: int) -> int:
    """``n_steps`` rounded up to a whole number of :data:`LENGTH_BUCKET` steps."""
    return -(-int(n_steps) // LENGTH_BUCKET) * LENGTH_BUCKET


def _pad(x, n: int):
    """``x`` (1-D) zero-padded at its end to length ``n``, as float32."""
    x = np.asarray(x, np.float32)
    return jnp.asarray(np.concatenate([x, np.zeros(n - x.size, np.float32)]))


def _pad_sequence(strat: Strategy, n_steps: int, n_run: int) -> Strategy:
    """An :class:`ActionSequence` of the cycle's length padded (engine off) to ``n_run``."""
    if not isinstance(strat, ActionSequence):
        return strat
    n_seq = int(strat.engine_torque_nm.shape[0])
    if n_seq != n_steps:
        raise InputError(f"action sequence '{strat.name}' has {n_seq} steps, the cycle "
                         f"{n_steps}")
    return ActionSequence(_pad(strat.engine_torque_nm, n_run), _pad(strat.clutch, n_run),
                          name=strat.name)


def summarize(veh: Vehicle, cycle: DriveCycle, traj: dict, strategy: str, soc0: float,
              wall_s: float) -> dict:
    """The summary of a trajectory (keys :data:`SUMMARY_KEYS`), accumulated in float64."""
    dt = cycle.dt_s
    on = np.asarray(traj["engine_torque_nm"]) > 0
    starts = int(np.sum(traj["engine_start"]))
    fuel_g = (float(np.sum(traj["fuel_rate_g_per_s"], dtype=float)) * dt
              + starts * float(veh.engine.start_fuel_g))
    fuel_l = fuel_g / G_PER_KG / veh.engine.fuel_density_kg_per_l
    dist_km = cycle.distance_m / 1000.0
    socs = np.concatenate([np.asarray(traj["soc"], float), np.asarray(traj["soc_next"][-1:], float)])
    cost = float(np.sum(traj["cost_cny"], dtype=float))
    credit = float(end_soc_credit_cny(veh, socs[-1]))
    s = dict(
        strategy=strategy, cycle=cycle.name, repeat=int(cycle.repeat), soc0=soc0,
        soc_end=float(socs[-1]), soc_min=float(socs.min()), soc_max=float(socs.max()),
        distance_km=dist_km, duration_s=float(cycle.duration_s), fuel_l=fuel_l,
        fuel_l_per_100km=fuel_l / dist_km * 100.0 if dist_km > 0 else 0.0,
        electricity_kwh=float(np.sum(traj["battery_power_w"], dtype=float) * dt / J_PER_KWH),
        cost_cny=cost,
        cost_corrected_cny=cost - credit,
        end_soc_credit_cny=credit,
        clutch_engaged_pct=float(np.mean(np.asarray(traj["clutch"]) > 0.5) * 100.0),
        engine_on_pct=float(np.mean(on) * 100.0),
        engine_starts=starts,
        engine_starts_per_100km=starts / dist_km * 100.0 if dist_km > 0 else 0.0,
        engine_on_run_median_s=_median_run_s(on, dt),
        shortfall_s=float(np.sum((np.asarray(traj["shortfall_nm"]) > TORQUE_TOL_NM)
                                 | (np.asarray(traj["battery_shortfall_w"]) > POWER_TOL_W)) * dt),
        projected_s=float(np.sum(np.asarray(traj["projected"]))) * dt,
        wall_s=float(wall_s),
    )
    return {k: s[k] for k in SUMMARY_KEYS}


def _median_run_s(on: np.ndarray, dt_s: float) -> float:
    """Median length of the engine-on runs [s] (0 when the engine never runs)."""
    edges = np.diff(np.concatenate([[0], on.astype(np.int8), [0]]))
    runs = np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)
    return float(np.median(runs) * dt_s) if runs.size else 0.0


def mode_shares(traj: dict) -> dict[str, float]:
    """Share of steps in each operating mode [%]."""
    m = np.asarray(traj["mode"])
    return {name: float(np.mean(m == i) * 100.0) for i, name in enumerate(MODE_NAMES)}
