"""The DM-i energy-management environment: a pure functional core on the common step, and a
Gymnasium wrapper registered as ``phev_ems/DMi-v0``.

Functional API (pure, jit/vmap-able)::

    params = make_env_params(vehicle, cycle, EnvConfig(soc0_low=0.3, soc0_high=0.8))
    state, obs = reset(params, key, soc0=None)        # soc0 None: drawn from U(soc0_low, soc0_high)
    state, obs, reward, done, info = step(params, state, k, x)

``k`` is the clutch (discrete action, 0 open / 1 engaged) and ``x`` the continuous parameters of
both discrete actions in [-1, 1]^2 (P-DQN's x_k); only ``x[k]`` is used.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..cycles import DriveCycle
from ..defaults import (
    OBSERVATIONS,
    PAPER_SOC_HIGH,
    PAPER_SOC_LOW,
    POWER_TOL_W,
    SHAPINGS,
    TORQUE_TOL_NM,
)
from ..errors import InputError
from ..powertrain import mechanics, step_cost_cny
from ..powertrain import step as pt_step
from ..runfolder import save_npz, verify_npz
from ..simulation import CycleArrays, check_soc0, cycle_arrays
from ..vehicle import Vehicle
from .actions import (  # noqa: F401
    RESERVE_SOC,
    burst_seen,
    decode_action,
    decode_agent_action,
    decode_with_reserve,
    keep_charging,
    keep_running,
    to_env_action,
)

SPEED_SCALE_MPS = 40.0
"""Observation scaling of the speed [m/s] (144 km/h -> 1)."""
TORQUE_SCALE_NM = 2000.0
"""Observation scaling of the wheel demand torque [N m]."""
SOC_HIGH = PAPER_SOC_HIGH
SOC_LOW = PAPER_SOC_LOW
P_MAX = 0.1
"""Paper eqs. (27)-(28): p_soc = p_max (SOC - SOC_h)/(1 - SOC_h) above SOC_h,
p_max (SOC_l - SOC)/SOC_l below SOC_l (sign corrected), 0 between [CNY]."""
P_INFEASIBLE = 0.05
"""Penalty of an infeasible action, the paper's p_omega_e, applied once per step [CNY]."""
P_SHORTFALL = 0.5
"""Extra penalty of a step whose demand is not met (battery empty or beyond its limits, motor
beyond its envelope) [CNY]: the car must follow the cycle, about 100x a step's fuel cost."""
TRIP_SCALE_M = 100_000.0
"""Observation scaling of the trip distances [m] (100 km -> 1)."""
ENERGY_PER_KM_SCALE_KWH = 0.2
"""Observation scaling of the battery energy per remaining km [kWh/km]."""
HISTORY_WINDOWS_S = (60.0, 300.0)
"""Windows of the ``history`` observation's past mean speeds [s] (one and five minutes)."""
DEMAND_WINDOW_S = 5.0
"""Window of the ``demand`` observation's past mean wheel demand torque [s]."""
MAX_TRIP_ENDS = 24
"""Most trip ends of EnvConfig.trip_ends (each costs a DP solve with shaping ``dp``)."""
MAX_JITTER_COPIES = 7
"""Most jittered copies of EnvConfig.jitter_copies (each costs trip_ends DP solves)."""
CAUSAL_DR_M = 250.0
"""Remaining-distance spacing of shaping ``causal``'s potential [m] (:func:`causal_potential`;
a step of the cycles drives at most ~40 m)."""
MIN_REMAINING_KM = 1.0
"""Floor of the remaining distance in the energy per remaining km [km] (finite at the end)."""
RANGE_PRIOR_KM = 2.0
"""The ``range`` observation's electric consumption so far starts from RANGE_PRIOR_KWH_PER_KM
as if driven over this distance [km]: a trip's first metres say little of its consumption."""
RANGE_PRIOR_KWH_PER_KM = 0.15
"""Prior of the ``range`` observation's electric consumption [kWh/km] (a compact PHEV's, ~15
kWh/100 km; the built-in car's EV figure on WLTC is close)."""
RANGE_RATIO_MAX = 4.0
"""Clip of the ``range`` observation's electric range per remaining distance [-]."""


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class EnvParams:
    """Per-step cycle arrays and episode settings (a pytree; the vehicle stays static)."""

    speed_mps: jax.Array
    accel_mps2: jax.Array
    wheel_speed_rad_per_s: jax.Array
    demand_torque_nm: jax.Array
    baseline_cost_cny: jax.Array
    """Reward-priced cost of each step in EV mode: subtracted in the reward (see step)."""
    soc0_low: float
    soc0_high: float
    reward_scale: float
    equivalence_factor: float
    """Weight of the electricity cost in the reward at SOC <= equivalence_soc_low (1: paper)."""
    equivalence_soc_low: float
    equivalence_soc_high: float
    dt_s: float = field(metadata=dict(static=True))
    vehicle: Vehicle = field(metadata=dict(static=True))
    distance_m: jax.Array = None
    """Distance driven before each step [m], n_steps + 1 values (the last: the trip's total)."""
    trip_gain: float = 0.0
    """Trip-based electricity weight (:func:`trip_electricity_weight`): the weight falls by this
    much per kWh/km of battery energy above equivalence_soc_low per remaining km (0: SOC only)."""
    floor_gain: float = 0.0
    """Extra electricity weight per unit of SOC below equivalence_soc_low (0: none)."""
    observation: str = field(default="paper", metadata=dict(static=True))
    """``paper``, ``trip`` or ``history`` (OBSERVATIONS)."""
    min_on_s: float = 0.0
    """Minimum engine on-time [s] (actions.keep_running; 0: none)."""
    trip_start_max: float = 0.0
    """Episodes start at a step drawn from the first ``trip_start_max`` of the cycle (0: step 0)."""
    potential_cny: jax.Array = None
    """Shaping ``dp``: DP's cost-to-go [CNY] (trip ends, n_steps + 1, 2, soc points) by trip end
    (``trip_end_steps``), step, engine state before the step (0 off, 1 on) and SOC
    (:func:`potential`); shaping ``causal``: its average over the training trips (remaining
    distance points, 2, soc points) by remaining distance (``potential_dr_m`` apart), engine
    state and SOC (:func:`causal_potential`); None: no shaping."""
    potential_soc: jax.Array = None
    """The SOC grid of ``potential_cny`` [-]."""
    trip_end_steps: jax.Array = None
    """Steps where a trip may end (EnvConfig.trip_ends), the cycle's end first (int32); None:
    the cycle's end only."""
    charge_band: float = 0.0
    """The charging hysteresis above the reserve band [-] (actions.keep_charging; 0: none)."""
    demand_sum_nms: jax.Array = None
    """The wheel demand torque summed over the steps before each step, times the step [N m s],
    n_steps + 1 values (the ``demand`` observation's past mean)."""
    ev_energy_sum_j: jax.Array = None
    """The battery energy an all-electric drive of the cycle needs, summed over the steps before
    each step [J] (n_steps + 1 values; regeneration negative): the ``range`` observation's
    electric consumption so far (:func:`ev_consumption_kwh_per_km`)."""
    trip_begin_steps: jax.Array = None
    """First step of the copy of the cycle each trip end belongs to (EnvConfig.jitter_copies:
    the copies lie one after the other along the step axis; int32, like trip_end_steps); None:
    0 for every end (the cycle alone)."""
    n_copies: int = field(default=1, metadata=dict(static=True))
    """Copies of the training cycle along the step axis: the cycle and its jittered copies
    (EnvConfig.jitter_copies + 1), each of n_steps / n_copies steps."""
    reserve_soc: float = field(default=RESERVE_SOC, metadata=dict(static=True))
    """The charge reserve above the usable floor [-] (EnvConfig.reserve_soc; 0: none)."""
    burst_reserve_soc: float = field(default=0.0, metadata=dict(static=True))
    """The charge reserve once the trip has asked for a burst [-] (EnvConfig.burst_reserve_soc;
    0: none, and 0 where no step of the cycle asks for one: :func:`make_env_params`)."""
    potential_dr_m: float = 0.0
    """Shaping ``causal``: the remaining-distance spacing of ``potential_cny``'s rows [m]
    (CAUSAL_DR_M; 0: shaping ``dp`` or none)."""

    @property
    def n_steps(self) -> int:
        return self.speed_mps.shape[0]


class EnvState(NamedTuple):
    t: jax.Array          # step index
    soc: jax.Array        # state of charge [-]
    ep_cost: jax.Array    # cost so far in this episode [CNY]
    ep_return: jax.Array  # reward so far in this episode
    engine_on: jax.Array = False  # the engine ran on the previous step (a start costs fuel)
    engine_on_s: jax.Array = 0.0  # time the engine has run since its last start [s]
    d0: jax.Array = 0.0           # distance of the cycle before the trip's start [m]
    end: jax.Array = 0            # index of the trip's end in EnvParams.trip_end_steps (0: the cycle's)
    t0: jax.Array = 0             # step where the car started (the ``history`` observation's past)
    burst: jax.Array = False      # the trip asked for a burst before this step (powertrain.
    # burst_seen; tracked only where the burst reserve can apply, EnvParams.burst_reserve_soc)


@dataclass(frozen=True)
class EnvConfig:
    """Settings of the environment: the episode (cycle, SOC0 draw) and the reward.

    Separate from the agent's settings (:class:`phev_ems.rl.pdqn_td3.Config` holds one as
    ``env``); saved in a run's config.json under ``"env"``.
    """

    cycle: str = "wltc"
    """Episode cycle (built-in name or CSV path)."""
    repeat: int = 3
    """Copies of the cycle per episode (paper: 3 x WLTC)."""
    soc0_low: float = 0.3
    """Lower end of the SOC0 randomization U(soc0_low, soc0_high) (paper Section 5.1) [-]."""
    soc0_high: float = 0.8
    """Upper end of the SOC0 randomization [-]."""
    reward_scale: float = 10.0
    """Reward multiplier (CNY per step are ~1e-3; not in the paper)."""
    equivalence_factor: float = 1.0
    """Weight of the electricity cost in the reward at SOC <= equivalence_soc_low, falling
    linearly to 1 at equivalence_soc_high (:func:`electricity_weight`); 1: the paper's reward."""
    equivalence_soc_low: float = 0.31
    """SOC where the reward's electricity weight reaches equivalence_factor [-]."""
    equivalence_soc_high: float = 0.8
    """SOC where the reward's electricity weight is 1 (the tariff) [-]."""
    observation: str = "paper"
    """What the agent observes (OBSERVATIONS): ``paper`` (speed, demand torque, SOC; eq. (24))
    or ``trip`` (plus trip distance, distance so far, battery energy per remaining km and
    whether the engine ran on the previous step; :func:`observe_trip`) or ``history`` (``trip``
    plus the mean speeds of the last 60 and 300 s driven; :func:`observe_history`) or ``runs``
    (``trip`` plus the engine's time on since its last start; :func:`observe_runs`) or
    ``demand`` (``trip`` plus the mean wheel demand torque of the last 5 s;
    :func:`observe_demand`) or ``range`` (``trip`` plus the trip's electric consumption so far
    and the electric range left per remaining km; :func:`observe_range`)."""
    trip_gain: float = 0.0
    """Trip-based electricity weight of the reward (:func:`trip_electricity_weight`): the weight
    falls by this much per kWh/km of battery energy above equivalence_soc_low per remaining km;
    0: SOC only (:func:`electricity_weight`)."""
    floor_gain: float = 0.0
    """Extra electricity weight per unit of SOC below equivalence_soc_low
    (:func:`trip_electricity_weight`); 0: none."""
    min_on_s: float = 0.0
    """Minimum on-time of a started engine [s]: while the engine has run less than this since
    its start, a request that stops it runs series at the lowest series power instead
    (:func:`~phev_ems.rl.actions.keep_running`); 0: none (the agent may stop it on any step).
    The trained policy applies the same rule."""
    trip_start_max: float = 0.0
    """Trips of varying length: each episode starts at a step drawn uniformly from the first
    ``trip_start_max`` (a fraction in [0, 1)) of the cycle and runs to its end, and the trip
    observation and reward see the trip from there (its distance is the rest of the cycle). 0:
    every episode is the whole cycle (the paper's)."""
    trip_ends: int = 1
    """Trips that end inside the cycle: each episode ends at one of ``trip_ends`` steps spaced
    evenly over the cycle (step ``n k / trip_ends``, k = 1 .. trip_ends), drawn uniformly at every
    reset; its start is then drawn from the first ``trip_start_max`` of the trip's part of the
    cycle. 1: every trip ends at the cycle's end. With shaping ``dp`` DP is solved once per
    end."""
    jitter_copies: int = 0
    """Jittered copies of the training cycle to train on beside it (0: the cycle alone). Copy
    ``i`` (1 .. jitter_copies) is :func:`phev_ems.cycles.jittered` of the cycle with seed ``i``
    and ``jitter_mps``: the same trace driven less smoothly. Every reset draws one of the cycle
    and its copies uniformly (through the trip end: each copy has ``trip_ends`` ends of its
    own), and with shaping ``dp`` DP is solved on each copy. The agent's checkpoints are still
    chosen on the cycle itself."""
    jitter_mps: float = 0.3
    """Standard deviation of the jittered copies' speed noise [m/s] (jitter_copies)."""
    reserve_soc: float = RESERVE_SOC
    """The charge reserve above the usable floor [-] (:func:`~phev_ems.rl.actions.
    decode_with_reserve`): below ``soc_min + reserve_soc`` a traction request that draws on the
    battery is replaced by the step's correction with no battery power allowed; 0: no reserve
    (the common step's projection alone keeps the floor). The trained policy applies the same
    rule."""
    burst_reserve_soc: float = 0.0
    """The charge reserve [-] once the trip has asked for a burst, a wheel power above
    :func:`~phev_ems.powertrain.burst_power_w` (80 % of the generator's full power: no standard
    cycle of this project comes near it, US06 does within 90 s); from that step to the trip's end
    it replaces ``reserve_soc`` if larger (:func:`~phev_ems.powertrain.trip_reserve_soc`). A trip
    that asks for one asks for more (US06, the logged drives of docs/results/other_cycles.md),
    and with the battery at its floor the engine-generator alone cannot follow them. 0: none.
    The trained policy applies the same rule."""
    charge_band: float = 0.0
    """Charging hysteresis [-]: a running engine whose SOC is below the usable floor plus the
    charge reserve plus ``charge_band`` keeps running, an engine-off request replaced by series
    at its most efficient power (:func:`~phev_ems.rl.actions.keep_charging`); 0: none. The
    trained policy applies the same rule."""
    shaping: str = "none"
    """``none``: the reward above (eqs. 25-28 with this project's weight). ``dp``: potential-based
    reward shaping (Ng et al. 1999) with DP's cost-to-go of the training cycle as the potential:
    the step's reward is minus (its corrected cost + V(t+1, engine, SOC') - V(t, engine, SOC)
    + penalties), i.e. minus DP's advantage of the action, zero for DP's own action and positive
    for every other (:func:`potential`). The return of an episode is still minus its corrected
    cost, shifted by V at its start (which no action changes). DP sees the training cycle only;
    the observation stays causal, and no other cycle is ever solved. The electricity weight,
    its trip and floor terms and the EV baseline are then not used. ``causal``: the same with V
    DP's cost-to-go averaged over the states the training visits at the same remaining
    distance (:func:`causal_potential`): a function of what the agent observes (the remaining
    distance, the engine's state and SOC), not of the step, which it does not."""

    def validate(self) -> "EnvConfig":
        lo, hi = check_soc0(self.soc0_low), check_soc0(self.soc0_high)
        if lo > hi:
            raise InputError("soc0_low must not exceed soc0_high")
        if isinstance(self.repeat, bool) or not isinstance(self.repeat, int) or self.repeat < 1:
            raise InputError(f"repeat must be an integer >= 1, got {self.repeat!r}")
        ef = float(self.equivalence_factor)
        if not (np.isfinite(ef) and ef >= 1.0):
            raise InputError(f"equivalence_factor must be >= 1 (1: the paper's reward), got {ef}")
        e_lo, e_hi = float(self.equivalence_soc_low), float(self.equivalence_soc_high)
        if not 0.0 < e_lo < e_hi < 1.0:
            raise InputError(f"equivalence SOCs must satisfy 0 < low < high < 1, got "
                             f"({e_lo}, {e_hi})")
        if not (np.isfinite(self.reward_scale) and self.reward_scale > 0):
            raise InputError(f"reward_scale must be a positive number, got {self.reward_scale}")
        if self.observation not in OBSERVATIONS:
            raise InputError(f"unknown observation '{self.observation}' (available: "
                             f"{', '.join(OBSERVATIONS)})")
        if self.shaping not in SHAPINGS:
            raise InputError(f"unknown shaping '{self.shaping}' (available: "
                             f"{', '.join(SHAPINGS)})")
        if (isinstance(self.trip_ends, bool) or not isinstance(self.trip_ends, int)
                or not 1 <= self.trip_ends <= MAX_TRIP_ENDS):
            raise InputError(f"trip_ends must be an integer in [1, {MAX_TRIP_ENDS}], got "
                             f"{self.trip_ends!r}")
        if not 0.0 <= float(self.trip_start_max) < 1.0:
            raise InputError(f"trip_start_max must be in [0, 1), got {self.trip_start_max}")
        if (isinstance(self.jitter_copies, bool) or not isinstance(self.jitter_copies, int)
                or not 0 <= self.jitter_copies <= MAX_JITTER_COPIES):
            raise InputError(f"jitter_copies must be an integer in [0, {MAX_JITTER_COPIES}], "
                             f"got {self.jitter_copies!r}")
        if not (np.isfinite(float(self.jitter_mps)) and 0.0 < float(self.jitter_mps) <= 5.0):
            raise InputError(f"jitter_mps must be in (0, 5] m/s, got {self.jitter_mps!r}")
        if not 0.0 <= float(self.charge_band) <= 0.2:
            raise InputError(f"charge_band must be in [0, 0.2], got {self.charge_band}")
        for name in ("reserve_soc", "burst_reserve_soc"):
            r = float(getattr(self, name))
            if not 0.0 <= r <= 0.2:
                raise InputError(f"{name} must be in [0, 0.2], got {getattr(self, name)}")
        for name in ("trip_gain", "floor_gain", "min_on_s"):
            g = float(getattr(self, name))
            if not (np.isfinite(g) and g >= 0.0):
                raise InputError(f"{name} must be >= 0, got {getattr(self, name)}")
        return self


def make_env_params(vehicle: Vehicle, cycle: DriveCycle, settings: EnvConfig | None = None,
                    potential_file=None) -> EnvParams:
    """Environment on ``cycle`` (``settings.cycle`` and ``repeat`` are not used here: the caller
    loads the cycle); each episode starts at SOC0 ~ U(soc0_low, soc0_high) unless given.
    ``potential_file``: where the DP potential of shaping ``dp`` is kept for other processes
    (:func:`dp_potential`)."""
    from ..cycles import jittered

    s = (settings or EnvConfig()).validate()
    cycles = [cycle] + [jittered(cycle, i, s.jitter_mps) for i in range(1, s.jitter_copies + 1)]
    arrays = [cycle_arrays(vehicle, c) for c in cycles]
    ca = CycleArrays(*(np.concatenate([getattr(a, k) for a in arrays])
                       for k in ("speed_mps", "accel_mps2", "wheel_speed_rad_per_s",
                                 "demand_torque_nm")), arrays[0].dt_s)
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    ev = mechanics(vehicle, f(ca.wheel_speed_rad_per_s), f(ca.demand_torque_nm), 0.0, 0.0)
    ef = float(s.equivalence_factor)
    base = ef * step_cost_cny(vehicle, 0.0, ev.battery_power_w, ca.dt_s)
    dist = trip_distance_m(ca.speed_mps, ca.dt_s)
    n = int(arrays[0].speed_mps.shape[0])      # steps of one copy
    ends = [round(n * (s.trip_ends - k) / s.trip_ends) for k in range(s.trip_ends)]
    if min(ends) < 2:
        raise InputError(f"trip_ends = {s.trip_ends} leaves trips of fewer than 2 steps on this "
                         f"{n}-step cycle")
    # No step of the cycle (or of its copies) asks for a burst: the burst reserve can never
    # apply, so it is not traced (the same numbers; on the built-in cycles the step and the
    # teacher's candidates then skip the reserve rule's second pass through the mechanics).
    burst_reserve = float(s.burst_reserve_soc)
    if burst_reserve > 0.0 and not bool(jnp.any(burst_seen(
            vehicle, False, f(ca.wheel_speed_rad_per_s), f(ca.demand_torque_nm)))):
        burst_reserve = 0.0
    pot, pot_soc = (None, None) if s.shaping == "none" else dp_potential(
        vehicle, cycles, ends, potential_file)
    # The copies one after the other: copy c's ends (and the trips that end there) lie in its
    # own steps c n .. (c + 1) n, the cycle's own first (end 0: the cycle's end).
    all_ends = [c * n + e for c in range(len(cycles)) for e in ends]
    all_begins = [c * n for c in range(len(cycles)) for _ in ends]
    begins = None if len(cycles) == 1 else jnp.asarray(all_begins, jnp.int32)
    dr = 0.0
    if s.shaping == "causal":
        pot = causal_potential(pot, dist, all_ends, all_begins, float(s.trip_start_max))
        dr = CAUSAL_DR_M
    return EnvParams(f(ca.speed_mps), f(ca.accel_mps2), f(ca.wheel_speed_rad_per_s),
                     f(ca.demand_torque_nm), f(base), float(s.soc0_low), float(s.soc0_high),
                     float(s.reward_scale), ef, float(s.equivalence_soc_low),
                     float(s.equivalence_soc_high), float(ca.dt_s), vehicle, f(dist),
                     float(s.trip_gain), float(s.floor_gain), s.observation, float(s.min_on_s),
                     float(s.trip_start_max), pot, pot_soc, jnp.asarray(all_ends, jnp.int32),
                     float(s.charge_band),
                     f(trip_distance_m(ca.demand_torque_nm, ca.dt_s)),  # the same running sum
                     f(trip_distance_m(ev.battery_power_w, ca.dt_s)),
                     begins, len(cycles), float(s.reserve_soc), burst_reserve, dr)


def causal_potential(values_cny, distance_m, ends, begins, trip_start_max: float,
                     dr_m: float = CAUSAL_DR_M):
    """Shaping ``causal``'s potential: DP's cost-to-go ``values_cny`` [CNY] (trip ends,
    steps + 1, 2, S; :func:`dp_potential`, each end's steps from its copy's first) averaged
    over the states the training visits at the same remaining distance, on a grid of
    remaining distances ``dr_m`` apart [m]: (R, 2, S), by remaining distance, engine state
    before the step and SOC.

    DP's own potential is a function of the step, which the agent does not observe (its trips
    start anywhere and end at one of several points). This one is a function of what it does
    observe: the remaining distance (the trip's distance minus the distance driven), the
    engine's state and SOC. Each (end k, step t) state counts as often as the training visits
    it: an episode ends at each end equally often and starts at a step drawn uniformly from
    the first ``trip_start_max`` of its part of the cycle, so step t of end k is visited with
    probability (min(t - b_k, L_k) + 1) / (L_k + 1), L_k = floor(trip_start_max (E_k - b_k)).
    A state's remaining distance r (``distance_m`` [m], n_steps + 1 values) is spread on the two
    grid points around it (linear weights). The point r = 0 is DP's terminal value (every end
    has the same: the end-of-trip accounting), so an episode's shaped return is still minus its
    corrected cost, shifted by the potential at its start."""
    v = np.asarray(values_cny, np.float64)
    dist = np.asarray(distance_m, np.float64)
    r_max = max(dist[e] - dist[b] for e, b in zip(ends, begins))
    n_r = int(np.floor(r_max / dr_m)) + 2   # the last point beyond the longest trip
    num = np.zeros((n_r,) + v.shape[2:])
    den = np.zeros(n_r)
    for k, (e, b) in enumerate(zip(ends, begins)):
        t = np.arange(b, e + 1)
        last = int(np.floor(trip_start_max * (e - b)))
        w = (np.minimum(t - b, last) + 1.0) / (last + 1.0)
        u = (dist[e] - dist[t]) / dr_m
        j = np.minimum(np.floor(u).astype(int), n_r - 2)
        f = u - j
        rows = v[k, t - b]
        for jj, ww in ((j, w * (1.0 - f)), (j + 1, w * f)):
            np.add.at(num, jj, ww[:, None, None] * rows)
            np.add.at(den, jj, ww)
    seen = den > 0
    out = num[seen] / den[seen][:, None, None]
    out[0] = np.mean([v[k, e - b] for k, (e, b) in enumerate(zip(ends, begins))], axis=0)
    r = np.arange(n_r)
    full = np.empty_like(num)          # a grid point no state came near: between its neighbours
    for i in range(v.shape[2]):
        for m in range(v.shape[3]):
            full[:, i, m] = np.interp(r, r[seen], out[:, i, m])
    return jnp.asarray(full, jnp.float32)


def dp_potential(vehicle: Vehicle, cycle, ends=None, file=None):
    """DP's cost-to-go on ``cycle`` (a DriveCycle, or a list of cycles of one length: their
    values one after the other along the first axis; the first is the training cycle, the
    others its jittered copies, see :func:`_solve_potential`) for the reward shaping ``dp``:
    (values [CNY] (len(ends), n_steps + 1, 2, S) by trip end, step, engine state before the
    step and SOC; the SOC grid (S,) [-]), on the default DP problem (the usable window, the
    corrected cost, 1 g per start) of the cycle's first ``end`` steps for each end (default:
    the cycle's end only). One backward pass gives the cost-to-go from every step and SOC, so it
    serves every SOC0 and every trip start; rows after an end repeat its terminal row (never read). Kept in this process for the
    next call, and in ``file`` (an .npz, written atomically) when given: the processes that
    train the other seeds of a run read it instead of solving DP again (a file of another
    vehicle, cycle or ends is not used)."""
    cycles = [cycle] if isinstance(cycle, DriveCycle) else list(cycle)
    n = cycles[0].time_s.shape[0] - 1
    if any(c.time_s.shape[0] - 1 != n for c in cycles):
        raise InputError("the cycles of one DP potential must have the same number of steps")
    ends = list(ends or [n])
    h = hashlib.sha256(vehicle.fingerprint.encode() + repr(ends).encode())
    for c in cycles:
        for a in (c.time_s, c.speed_mps, c.grade_rad):
            h.update(np.asarray(a, float).tobytes())
    key = h.hexdigest()
    if key not in _POTENTIALS:      # the seeds one process trains share it
        got = _read_potential(file, key)
        _POTENTIALS.clear()         # keep one (tens of MB)
        solve = got is None
        if solve:
            solved = [_solve_potential(vehicle, c, ends, fill_low=i > 0)
                      for i, c in enumerate(cycles)]
            got = (jnp.concatenate([v for v, _ in solved]) if len(solved) > 1 else solved[0][0],
                   solved[0][1])
        _POTENTIALS[key] = got
        if solve and file is not None:
            _write_potential(file, key, *_POTENTIALS[key])
    return _POTENTIALS[key]


def _solve_potential(vehicle: Vehicle, cycle: DriveCycle, ends, fill_low: bool = False):
    """:func:`dp_potential` solved: (values (len(ends), n_steps + 1, 2, S), SOC grid (S,)).
    A state DP cannot drive on from (a demand beyond the engine-generator with the battery at
    its floor) is an InputError, unless ``fill_low`` (the jittered copies of a training cycle,
    whose noise can ask for more than the car gives at the floor): then such a state takes the
    value of the nearest feasible SOC above it at its step plus P_SHORTFALL, the environment's
    price of a step that misses the demand (only a state with none above is still an error). Any potential keeps shaping
    policy-invariant; this one tells the agent what the floor costs there."""
    from ..dp import BIG, DPConfig, cost_to_go

    n = cycle.time_s.shape[0] - 1
    grid, values = cost_to_go(vehicle, cycle, DPConfig(refine_above_pct=None), ends)
    out = []
    for end, v in zip(ends, values):
        v = np.array(v, float)
        bad = ~np.isfinite(v) | (v >= BIG / 2)
        if bad.any() and fill_low:
            was = bad.copy()
            for i in range(v.shape[-1] - 2, -1, -1):    # from the top down: the lowest SOCs
                up = v[..., i + 1] + np.where(was[..., i + 1], 0.0, P_SHORTFALL)
                v[..., i] = np.where(bad[..., i] & ~bad[..., i + 1], up, v[..., i])
                bad[..., i] &= bad[..., i + 1]
        if bad.any():
            raise InputError(f"the DP potential of this cycle has {int(bad.sum())} infeasible "
                             "(step, SOC) states; shaping 'dp' needs a cycle the car can drive "
                             "from every SOC of its window")
        out.append(np.concatenate([v, np.repeat(v[-1:], n - end, axis=0)]))
    return jnp.asarray(np.stack(out), jnp.float32), jnp.asarray(grid, jnp.float32)


def _read_potential(file, key):
    """The potential kept in ``file`` if it is there, whole (its checksum) and of ``key``;
    else None."""
    if file is None:
        return None
    try:
        with np.load(file, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            verify_npz(z, meta, file)
            if meta.get("key") != key:
                return None
            return jnp.asarray(z["value"], jnp.float32), jnp.asarray(z["soc"], jnp.float32)
    except Exception:  # absent, being written, damaged: solve it again
        return None


def _write_potential(file, key, value, soc):
    try:
        save_npz(Path(file), dict(key=key), dict(value=value, soc=soc))
    except OSError:   # a read-only or full folder, or another process writing it: fine
        pass


_POTENTIALS: dict = {}


def potential(p: EnvParams, t, engine_on, soc, end=0):
    """DP's cost-to-go V(t, engine state, SOC) [CNY] of the trip ending at
    ``trip_end_steps[end]``, linear in SOC between grid points (SOC is held inside the grid's
    window by the battery)."""
    grid = p.potential_soc                       # uniform (DP's linspace)
    ds = (grid[-1] - grid[0]) / (grid.shape[0] - 1)
    u = jnp.clip((soc - grid[0]) / ds, 0.0, grid.shape[0] - 1.0)
    i = jnp.minimum(jnp.floor(u).astype(jnp.int32), grid.shape[0] - 2)
    e = jnp.asarray(engine_on, jnp.int32)
    pot = p.potential_cny
    if pot.ndim == 3:                       # shaping "causal": by the remaining distance
        ur = jnp.clip((p.distance_m[end_step(p, end)] - p.distance_m[t]) / p.potential_dr_m,
                      0.0, pot.shape[0] - 1.0)
        j = jnp.minimum(jnp.floor(ur).astype(jnp.int32), pot.shape[0] - 2)
        row = pot[j, e] + (ur - j) * (pot[j + 1, e] - pot[j, e])
    else:                                   # shaping "dp": by the step, in the copy's own steps
        row = pot[end, t if p.trip_begin_steps is None else t - p.trip_begin_steps[end], e]
    return row[i] + (u - i) * (row[i + 1] - row[i])


def trip_distance_m(speed_mps, dt_s):
    """Distance driven before each step [m]: ``n_steps + 1`` values from 0 to the trip's total
    (the step-mean speeds times the step, i.e. the cycle's trapezoid distance)."""
    return np.concatenate([[0.0], np.cumsum(np.asarray(speed_mps, float) * float(dt_s))])


def battery_energy_per_km(veh: Vehicle, soc, distance_m, trip_m, soc_floor):
    """Battery energy above ``soc_floor`` per remaining km of the trip [kWh/km] (negative below
    the floor); the remaining distance is floored at MIN_REMAINING_KM."""
    remaining_km = jnp.maximum((trip_m - distance_m) / 1000.0, MIN_REMAINING_KM)
    return (soc - soc_floor) * veh.battery.energy_kwh / remaining_km


def electricity_weight(p: EnvParams, soc):
    """Weight of the electricity cost in the reward, an ECMS-style equivalence factor [-].

    ``1 + (ef - 1) (soc_high - SOC) / (soc_high - soc_low)``, never below 1: battery energy is
    priced at its tariff at ``soc_high`` (the top of the SOC0 range: plenty to spend) and at
    ``ef`` times its tariff at ``soc_low`` (charge sustaining: what it costs to make it with the
    engine), rising on below. With ``ef = 1`` the weight is 1 everywhere (the paper's reward).
    """
    u = (p.equivalence_soc_high - soc) / (p.equivalence_soc_high - p.equivalence_soc_low)
    return 1.0 + (p.equivalence_factor - 1.0) * jnp.maximum(u, 0.0)


def end_step(p: EnvParams, end=0):
    """The step where the trip of end index ``end`` ends (the cycle's end for 0)."""
    if p.trip_end_steps is None:
        return p.n_steps
    return p.trip_end_steps[end]


def trip_electricity_weight(p: EnvParams, soc, t, d0=0.0, end=0):
    """The reward's electricity weight: with ``trip_gain > 0`` an adaptive ECMS on the trip's
    distance, ``max(1, ef - trip_gain e)`` with ``e`` the battery energy above
    equivalence_soc_low per remaining km [kWh/km] (:func:`battery_energy_per_km`; negative
    below that SOC, so the weight rises above ``ef`` there). Energy that would be left at the
    trip's end gets ever cheaper as the end nears, so the battery is spent over the whole trip
    (blended) instead of first depleted and then sustained; with an empty battery (``e <= 0``)
    the weight is the charge-sustaining ``ef``. Only the trip's distances are used (what a
    navigation system knows), never the future speed trace. ``trip_gain = 0``:
    :func:`electricity_weight` (SOC only). Either way ``floor_gain (soc_low - SOC)`` is added
    below ``soc_low = equivalence_soc_low``: a steep rise that makes sustaining charge below the
    floor clearly costly in the step's own reward (the SOC penalty p_soc hardly differs between
    the actions of one step, so a short-horizon agent barely feels it)."""
    w_soc = electricity_weight(p, soc)
    below = p.floor_gain * jnp.maximum(p.equivalence_soc_low - soc, 0.0)
    if p.distance_m is None:
        return w_soc + below
    e = battery_energy_per_km(p.vehicle, soc, p.distance_m[t] - d0,
                              p.distance_m[end_step(p, end)] - d0, p.equivalence_soc_low)
    w_trip = jnp.maximum(p.equivalence_factor - p.trip_gain * e, 1.0)
    return jnp.where(p.trip_gain > 0, w_trip, w_soc) + below


OBS_LOW = np.array([0.0, -5.0, 0.0], np.float32)
OBS_HIGH = np.array([2.5, 5.0, 1.0], np.float32)


def observe(speed_mps, demand_torque_nm, soc):
    """Normalized observation, paper eq. (24): (v / 40 m/s, T_d / 2000 N m, SOC), clipped to
    [OBS_LOW, OBS_HIGH] (100 m/s, +-10 kN m)."""
    o = jnp.stack([jnp.asarray(speed_mps, jnp.float32) / SPEED_SCALE_MPS,
                   jnp.asarray(demand_torque_nm, jnp.float32) / TORQUE_SCALE_NM,
                   jnp.asarray(soc, jnp.float32)], axis=-1)
    return jnp.clip(o, OBS_LOW, OBS_HIGH)


TRIP_OBS_LOW = np.array([0.0, -5.0, 0.0, 0.0, 0.0, -2.0, 0.0], np.float32)
TRIP_OBS_HIGH = np.array([2.5, 5.0, 1.0, 10.0, 10.0, 10.0, 1.0], np.float32)


def observe_trip(veh: Vehicle, speed_mps, demand_torque_nm, soc, distance_m, trip_m, engine_on):
    """Trip observation: :func:`observe`'s three plus the trip's total distance / 100 km, the
    distance driven so far / 100 km, the battery energy above SOC_LOW per remaining km /
    0.2 kWh/km (:func:`battery_energy_per_km`) and 1 if the engine ran on the previous step
    (else 0: a start in this step costs fuel), clipped to [TRIP_OBS_LOW, TRIP_OBS_HIGH]. The
    distances are what a navigation system knows; the future speed trace is never used."""
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    soc, distance_m, trip_m = f(soc), f(distance_m), f(trip_m)
    trip = jnp.stack([jnp.broadcast_to(trip_m, distance_m.shape) / TRIP_SCALE_M,
                      distance_m / TRIP_SCALE_M,
                      battery_energy_per_km(veh, soc, distance_m, trip_m, SOC_LOW)
                      / ENERGY_PER_KM_SCALE_KWH,
                      jnp.broadcast_to(f(engine_on), distance_m.shape)], axis=-1)
    o = jnp.concatenate([observe(speed_mps, demand_torque_nm, soc), trip], axis=-1)
    return jnp.clip(o, TRIP_OBS_LOW, TRIP_OBS_HIGH)


HISTORY_OBS_LOW = np.concatenate([TRIP_OBS_LOW, np.zeros(len(HISTORY_WINDOWS_S), np.float32)])
HISTORY_OBS_HIGH = np.concatenate([TRIP_OBS_HIGH,
                                   np.full(len(HISTORY_WINDOWS_S), 2.5, np.float32)])


def past_mean_speed_mps(distance_m, t, start, window_s, dt_s):
    """Mean speed of the steps ``max(start, t + 1 - window_s / dt_s) .. t`` [m/s]: the last
    ``window_s`` [s] of driving up to and including step ``t`` (never before ``start``, the step
    where the car started), from ``distance_m`` [m], the distance driven before each step
    (``n_steps + 1`` values). What the car has driven, never its future."""
    n = jnp.maximum(1, jnp.round(window_s / jnp.asarray(dt_s, jnp.float32))).astype(jnp.int32)
    w0 = jnp.maximum(jnp.asarray(start, jnp.int32), t + 1 - n)
    return (distance_m[t + 1] - distance_m[w0]) / ((t + 1 - w0).astype(jnp.float32) * dt_s)


def observe_history(trip_obs, past_mps):
    """History observation: :func:`observe_trip`'s seven plus the past mean speeds
    (:func:`past_mean_speed_mps` over HISTORY_WINDOWS_S, ``past_mps`` [m/s], last axis) / 40 m/s,
    clipped to [HISTORY_OBS_LOW, HISTORY_OBS_HIGH]."""
    past = jnp.asarray(past_mps, jnp.float32) / SPEED_SCALE_MPS
    o = jnp.concatenate([trip_obs, jnp.broadcast_to(past, trip_obs.shape[:-1] + past.shape[-1:])],
                        axis=-1)
    return jnp.clip(o, HISTORY_OBS_LOW, HISTORY_OBS_HIGH)


RUN_SCALE_S = 60.0
"""Observation scaling of the engine's time on since its last start [s] (one minute -> 1)."""
RUNS_OBS_LOW = np.concatenate([TRIP_OBS_LOW, np.zeros(1, np.float32)])
RUNS_OBS_HIGH = np.concatenate([TRIP_OBS_HIGH, np.full(1, 5.0, np.float32)])


def observe_runs(trip_obs, engine_on_s):
    """Runs observation: :func:`observe_trip`'s seven plus the time the engine has run since its
    last start, up to and including the previous step (0 when it was off), ``engine_on_s`` [s]
    / 60 s, clipped to [RUNS_OBS_LOW, RUNS_OBS_HIGH] (5 minutes and more: 5). A start costs
    fuel, and DP runs the engine in long runs: how long a run has lasted is what the engine
    state of ``trip`` alone does not tell."""
    run = jnp.asarray(engine_on_s, jnp.float32) / RUN_SCALE_S
    o = jnp.concatenate([trip_obs, jnp.broadcast_to(run, trip_obs.shape[:-1])[..., None]],
                        axis=-1)
    return jnp.clip(o, RUNS_OBS_LOW, RUNS_OBS_HIGH)


DEMAND_OBS_LOW = np.concatenate([TRIP_OBS_LOW, np.full(1, -5.0, np.float32)])
DEMAND_OBS_HIGH = np.concatenate([TRIP_OBS_HIGH, np.full(1, 5.0, np.float32)])


def observe_demand(trip_obs, past_demand_nm):
    """Demand observation: :func:`observe_trip`'s seven plus the mean wheel demand torque of
    the last DEMAND_WINDOW_S driven, up to and including this step and never before the trip's
    start (:func:`past_mean_speed_mps` of the summed demand), ``past_demand_nm`` [N m] / 2000 N m,
    clipped to [DEMAND_OBS_LOW, DEMAND_OBS_HIGH]. What the car has just been asked for, never
    its future: one second of braking amid driving and the start of a deceleration look alike
    to the step's own demand, not to its recent mean."""
    d = jnp.asarray(past_demand_nm, jnp.float32) / TORQUE_SCALE_NM
    o = jnp.concatenate([trip_obs, jnp.broadcast_to(d, trip_obs.shape[:-1])[..., None]],
                        axis=-1)
    return jnp.clip(o, DEMAND_OBS_LOW, DEMAND_OBS_HIGH)


RANGE_OBS_LOW = np.concatenate([TRIP_OBS_LOW, np.array([0.0, -1.0], np.float32)])
RANGE_OBS_HIGH = np.concatenate([TRIP_OBS_HIGH, np.array([3.0, RANGE_RATIO_MAX], np.float32)])


def ev_consumption_kwh_per_km(ev_energy_j, distance_m):
    """Electric consumption of the trip so far [kWh/km], a trip computer's average: the battery
    energy an all-electric drive of the steps driven needed, ``ev_energy_j`` [J], over the
    distance driven, ``distance_m`` [m], starting from RANGE_PRIOR_KWH_PER_KM as if driven over
    RANGE_PRIOR_KM; never below 0.01 kWh/km (a trip of downhill regeneration)."""
    kwh = jnp.asarray(ev_energy_j, jnp.float32) / 3.6e6 + RANGE_PRIOR_KWH_PER_KM * RANGE_PRIOR_KM
    km = jnp.asarray(distance_m, jnp.float32) / 1000.0 + RANGE_PRIOR_KM
    return jnp.maximum(kwh / km, 0.01)


def observe_range(trip_obs, veh: Vehicle, soc, distance_m, trip_m, ev_energy_j):
    """Range observation: :func:`observe_trip`'s seven plus the trip's electric consumption so
    far (:func:`ev_consumption_kwh_per_km`) / ENERGY_PER_KM_SCALE_KWH, and the electric range
    left at that consumption per remaining km of the trip (the battery energy above SOC_LOW
    per remaining km over the consumption; above 1 the battery covers the rest of the trip
    driven as so far), clipped to [RANGE_OBS_LOW, RANGE_OBS_HIGH]. What a car's range display
    and its navigation system know; never the future speed trace."""
    c = ev_consumption_kwh_per_km(ev_energy_j, distance_m)
    ratio = battery_energy_per_km(veh, jnp.asarray(soc, jnp.float32),
                                  jnp.asarray(distance_m, jnp.float32),
                                  jnp.asarray(trip_m, jnp.float32), SOC_LOW) / c
    extra = jnp.stack([c / ENERGY_PER_KM_SCALE_KWH, ratio], axis=-1)
    o = jnp.concatenate([trip_obs, jnp.broadcast_to(extra, trip_obs.shape[:-1] + (2,))], axis=-1)
    return jnp.clip(o, RANGE_OBS_LOW, RANGE_OBS_HIGH)


OBS_BOUNDS = {"paper": (OBS_LOW, OBS_HIGH), "trip": (TRIP_OBS_LOW, TRIP_OBS_HIGH),
              "history": (HISTORY_OBS_LOW, HISTORY_OBS_HIGH), "runs": (RUNS_OBS_LOW, RUNS_OBS_HIGH),
              "demand": (DEMAND_OBS_LOW, DEMAND_OBS_HIGH), "range": (RANGE_OBS_LOW, RANGE_OBS_HIGH)}
"""Low and high clip bounds of each observation (OBSERVATIONS), one value per input."""


def obs_dim(observation: str) -> int:
    """Length of the observation vector of ``observation`` (OBSERVATIONS)."""
    return len(OBS_BOUNDS[observation][0])


def _obs_at(p: EnvParams, t, soc, engine_on=False, d0=0.0, end=0, t0=0, engine_on_s=0.0):
    i = jnp.minimum(t, p.n_steps - 1)
    if p.observation in ("trip", "history", "runs", "demand", "range"):
        o = observe_trip(p.vehicle, p.speed_mps[i], p.demand_torque_nm[i], soc,
                         p.distance_m[t] - d0, p.distance_m[end_step(p, end)] - d0, engine_on)
        if p.observation == "trip":
            return o
        if p.observation == "runs":
            return observe_runs(o, engine_on_s)
        if p.observation == "range":
            return observe_range(o, p.vehicle, soc, p.distance_m[t] - d0,
                                 p.distance_m[end_step(p, end)] - d0,
                                 p.ev_energy_sum_j[t] - p.ev_energy_sum_j[t0])
        if p.observation == "demand":   # the window mean of a running sum, as for speeds
            return observe_demand(o, past_mean_speed_mps(p.demand_sum_nms, i, t0,
                                                         DEMAND_WINDOW_S, p.dt_s))
        past = jnp.stack([past_mean_speed_mps(p.distance_m, i, t0, w, p.dt_s)
                          for w in HISTORY_WINDOWS_S])
        return observe_history(o, past)
    return observe(p.speed_mps[i], p.demand_torque_nm[i], soc)


def soc_penalty(soc):
    """p_soc of eqs. (27)-(28) with the low-SOC sign corrected [CNY]: the upper penalty
    divides by 1 - SOC_h as in the paper."""
    hi = P_MAX * (soc - SOC_HIGH) / (1.0 - SOC_HIGH)
    lo = P_MAX * (SOC_LOW - soc) / SOC_LOW
    return jnp.where(soc > SOC_HIGH, hi, jnp.where(soc < SOC_LOW, lo, 0.0))


def reset(p: EnvParams, key, soc0=None):
    """Start an episode at step 0; SOC0 drawn from U(soc0_low, soc0_high) when ``soc0`` is None."""
    if soc0 is None:
        soc0 = jax.random.uniform(key, (), jnp.float32, p.soc0_low, p.soc0_high)
    soc0 = jnp.asarray(soc0, jnp.float32)
    # Trips of varying length (trip_start_max > 0): a start step from the cycle's first part.
    # Trips that end inside the cycle (trip_ends > 1): an end drawn from the candidates.
    n_ends = 1 if p.trip_end_steps is None else p.trip_end_steps.shape[0]
    end = (jax.random.randint(jax.random.fold_in(key, 2), (), 0, n_ends) if n_ends > 1
           else jnp.int32(0)).astype(jnp.int32)
    first = 0 if p.trip_begin_steps is None else p.trip_begin_steps[end]
    last = jnp.floor(p.trip_start_max * (end_step(p, end) - first)).astype(jnp.int32)
    t0 = jax.random.randint(jax.random.fold_in(key, 1), (), 0, last + 1)
    t0 = (first + jnp.where(p.trip_start_max > 0, t0, 0)).astype(jnp.int32)
    d0 = p.distance_m[t0] if p.distance_m is not None else jnp.float32(0.0)
    s = EnvState(t0, soc0, jnp.float32(0.0), jnp.float32(0.0), jnp.asarray(False),
                 jnp.float32(0.0), jnp.asarray(d0, jnp.float32), end, t0, jnp.asarray(False))
    return s, _obs_at(p, s.t, soc0, s.engine_on, s.d0, s.end, s.t0, s.engine_on_s)


def step_outcome(veh: Vehicle, soc, wheel_speed_rad_per_s, demand_torque_nm, k, x, dt_s,
                 engine_on, engine_on_s, burst, min_on_s, charge_band, reserve_soc,
                 burst_reserve_soc):
    """The environment's action ``(k, x)`` decoded by the agent's rules
    (:func:`~phev_ems.rl.actions.decode_agent_action`) and applied by the common step from SOC
    ``soc`` [-] on a step of wheel speed [rad/s] and demand torque [N m]: (StepOut, infeasible,
    penalty [CNY]: the infeasibility, shortfall and SOC penalties of :func:`step`)."""
    torque, clutch, projected = decode_agent_action(veh, soc, wheel_speed_rad_per_s,
                                                    demand_torque_nm, k, x, dt_s, engine_on,
                                                    engine_on_s, min_on_s, charge_band,
                                                    reserve_soc, burst_reserve_soc, burst)
    out = pt_step(veh, soc, wheel_speed_rad_per_s, demand_torque_nm, torque, clutch, dt_s,
                  engine_on)
    infeasible = projected | ~out.feasible
    unmet = (out.mech.shortfall_nm > TORQUE_TOL_NM) | (out.batt.shortfall_w > POWER_TOL_W)
    penalty = (jnp.where(infeasible, P_INFEASIBLE, 0.0) + jnp.where(unmet, P_SHORTFALL, 0.0)
               + soc_penalty(out.batt.soc_next))
    return out, infeasible, penalty


def action_terms(veh: Vehicle, soc, wheel_speed_rad_per_s, demand_torque_nm, engine_on,
                 engine_on_s, burst, x, n_modes: int, dt_s, min_on_s, charge_band, reserve_soc,
                 burst_reserve_soc):
    """What the common step says of each of the agent's ``n_modes`` discrete actions at the
    parameters ``x`` (2,) from one state: (priced [CNY], the step's cost plus its penalties,
    and the battery energy it adds [kWh], (SOC_next - SOC) x the battery's energy), each of
    shape (n_modes,). The Hamiltonian critic's exact part (pdqn_td3, ``critic_form``)."""
    def one(k):
        ke, xe = to_env_action(n_modes, k, x)
        out, _, penalty = step_outcome(veh, soc, wheel_speed_rad_per_s, demand_torque_nm, ke, xe,
                                       dt_s, engine_on, engine_on_s, burst, min_on_s,
                                       charge_band, reserve_soc, burst_reserve_soc)
        return (out.cost_cny + penalty,
                (out.batt.soc_next - soc) * veh.battery.energy_kwh)

    # One pass of the step over the actions (vmap), not one per action: on a CPU the step's
    # cost is mostly in its number of operations, not their size.
    return jax.vmap(one)(jnp.arange(n_modes, dtype=jnp.int32))


def step(p: EnvParams, s: EnvState, k, x):
    """One step (of the cycle's time step): reward R = -(r_c - b_t + p_omega_e + p_soc) * reward_scale, eqs. (25)-(28).

    ``b_t`` is the cost the same step would have in EV mode. It depends only on the drive cycle
    (which no action changes), so it shifts every policy's return from a state by the same amount
    and leaves the optimal policy unchanged; it removes most of the reward's variance (what the
    critics must learn is then the cost relative to EV driving, not the cycle's energy need).

    Returns (state, obs, reward, done, info) with info = dict(cost_cny, infeasible, soc,
    engine_torque_nm, clutch). ``done`` is True on the cycle's last step; the returned state is
    then terminal (call :func:`reset`).
    """
    veh = p.vehicle
    t = s.t
    w = p.wheel_speed_rad_per_s[t]
    td = p.demand_torque_nm[t]
    burst = burst_seen(veh, s.burst, w, td) if p.burst_reserve_soc > 0 else s.burst
    out, infeasible, penalty = step_outcome(veh, s.soc, w, td, k, x, p.dt_s, s.engine_on,
                                            s.engine_on_s, burst, p.min_on_s, p.charge_band,
                                            p.reserve_soc, p.burst_reserve_soc)
    soc_next = out.batt.soc_next
    t_next = t + 1
    if p.potential_cny is None:
        elec = step_cost_cny(veh, 0.0, out.batt.power_w, p.dt_s)
        priced = out.cost_cny + (trip_electricity_weight(p, s.soc, t, s.d0, s.end) - 1.0) * elec
        reward = -(priced - p.baseline_cost_cny[t] + penalty) * p.reward_scale
    else:   # shaping "dp": minus DP's advantage of the action (and the penalties)
        advantage = (out.cost_cny + potential(p, t_next, out.mech.engine_on, soc_next, s.end)
                     - potential(p, t, s.engine_on, s.soc, s.end))
        reward = -(advantage + penalty) * p.reward_scale
    done = t_next >= end_step(p, s.end)
    on_s = jnp.where(out.mech.engine_on, s.engine_on_s + p.dt_s, 0.0).astype(jnp.float32)
    ns = EnvState(t_next, soc_next, s.ep_cost + out.cost_cny, s.ep_return + reward,
                  out.mech.engine_on, on_s, s.d0, s.end, s.t0, burst)
    info = dict(cost_cny=out.cost_cny, infeasible=infeasible, soc=soc_next,
                engine_torque_nm=out.mech.engine_torque_nm, clutch=out.mech.clutch)
    return (ns, _obs_at(p, t_next, soc_next, ns.engine_on, ns.d0, ns.end, ns.t0, ns.engine_on_s),
            reward, done, info)


def teacher_action(p: EnvParams, s: EnvState, points: int):
    """The DP teacher's action at state ``s`` in the agent's 3-action space: (k, x, r) with k 0
    EV, 1 series, 2 clutch engaged and x the 2 parameters (:func:`~phev_ems.rl.actions.
    to_env_action`), the one of highest shaped reward (minus DP's advantage and the penalties,
    :func:`step`) among EV, series on ``points`` levels of x_0 in [-1, 1] and clutched on
    ``points`` of x_1; r (3,) is the highest shaped reward of each discrete action (EV, the best
    series level, the best clutched one) [reward units], r[k] the label's own. Needs
    shaping ``dp`` or ``causal``: DP's cost-to-go of the training cycle, so the teacher exists
    in training only. Acting with it (:func:`teacher_drive`) costs 0.23 % above DP on 3xWLTC
    and at most 0.73 % on the ten cases of issue #12 at 11 points
    (docs/results/teacher_ceiling.md)."""
    if p.potential_cny is None:
        raise InputError("the DP teacher needs shaping 'dp' or 'causal' (DP's cost-to-go)")
    grid = jnp.linspace(-1.0, 1.0, points, dtype=jnp.float32)
    zeros = jnp.zeros_like(grid)
    ks = jnp.concatenate([jnp.zeros(1, jnp.int32), jnp.full(points, 1, jnp.int32),
                          jnp.full(points, 2, jnp.int32)])
    xs = jnp.concatenate([jnp.zeros((1, 2), jnp.float32), jnp.stack([grid, zeros], 1),
                          jnp.stack([zeros, grid], 1)])
    k_env, x_env = to_env_action(3, ks, xs)
    rewards = jax.vmap(lambda k, x: step(p, s, k, x)[2])(k_env, x_env)
    best = jnp.argmax(rewards)
    per_action = jnp.stack([rewards[0], jnp.max(rewards[1:1 + points]),
                            jnp.max(rewards[1 + points:])])
    return ks[best], xs[best], per_action


def teacher_drive(p: EnvParams, soc0: float, points: int = 11):
    """The DP teacher (:func:`teacher_action`) driving an episode of ``p`` from its first step
    (:func:`reset` with PRNG key 0: with ``trip_ends`` 1 and ``trip_start_max`` 0 the whole
    cycle) at SOC0 ``soc0``: the engine torque request [N m], clutch (0/1) and discrete action
    of every step, as NumPy arrays. Replayed through the simulator
    (:class:`~phev_ems.strategies.replay.ActionSequence`), this is the clairvoyant teacher's
    cost in the agent's own action space: a floor for the trained agent
    (examples/teacher_ceiling.py)."""
    s, _ = reset(p, jax.random.PRNGKey(0), soc0)
    return tuple(np.asarray(a) for a in _teacher_scan(p, s, points))


@partial(jax.jit, static_argnums=2)
def _teacher_scan(p: EnvParams, s: EnvState, points: int):
    """:func:`teacher_drive`'s episode, compiled once per environment shape and ``points``."""
    def body(s, _):
        k, x, _ = teacher_action(p, s, points)
        s, _, _, _, info = step(p, s, *to_env_action(3, k, x))
        return s, (info["engine_torque_nm"], info["clutch"], k)

    return jax.lax.scan(body, s, None, length=p.n_steps)[1]


# --------------------------------------------------------------------------- Gymnasium wrapper

import gymnasium as gym  # noqa: E402
from gymnasium import spaces  # noqa: E402


class DMiEnv(gym.Env):
    """DM-i PHEV energy management with clutch engagement control (``phev_ems/DMi-v0``).

    ## Description
    A series-parallel plug-in hybrid (BYD DM-i layout) follows a drive cycle step by step. The
    agent chooses the clutch state and the engine torque; the drive motor covers the rest of the
    wheel demand and the battery balances the electric power. Same model as
    :func:`phev_ems.simulate`.

    ## Observation Space
    ``observation="paper"`` (default): ``Box(low=[0, -5, 0], high=[2.5, 5, 1], shape=(3,),
    float32)``, paper eq. (24), clipped. ``observation="trip"``: ``shape=(7,)``, low
    ``[0, -5, 0, 0, 0, -2, 0]``, high ``[2.5, 5, 1, 10, 10, 10, 1]``, the three plus the trip as
    a navigation system knows it (never the future speed trace) and the engine state:

    | index | observation | unit | scaling |
    |---|---|---|---|
    | 0 | vehicle speed (step mean) | m/s | / 40 |
    | 1 | wheel demand torque | N m | / 2000 |
    | 2 | battery state of charge | - | none |
    | 3 | trip distance (trip only) | m | / 100 km |
    | 4 | distance driven so far (trip only) | m | / 100 km |
    | 5 | battery energy above SOC 0.3 per remaining km (trip only; remaining >= 1 km) | kWh/km | / 0.2 |
    | 6 | engine on before this step, 0/1 (trip only; a start costs fuel) | - | none |
    | 7 | mean speed of the last 60 s (``history`` only: shape (9,)) | m/s | / 40 |
    | 8 | mean speed of the last 300 s (``history`` only) | m/s | / 40 |
    | 7 | engine time on since its last start (``runs`` only, instead: shape (8,)) | s | / 60 |
    | 7 | mean wheel demand of the last 5 s (``demand`` only, instead: (8,)) | N m | / 2000 |

    ## Action Space
    ``Tuple(Discrete(2), Box(-1, 1, (2,), float32))``: the clutch k (0 open: EV or series;
    1 engaged: parallel or engine direct drive) and one engine-torque parameter per clutch state
    (P-DQN's x_k), f = (x_k + 1) / 2 (see :func:`decode_action`):

    | k | f | engine |
    |---|---|---|
    | 0 | < 0.1 | off (EV, or energy recovery when braking) |
    | 0 | 0.1 - 1 | series on the optimal line, generator power 20 kW - P_max, linear in f |
    | 1 | 0 - 1 | coupled to the wheels, torque (0.1 + 0.9 f) T_max(omega_e) |

    A clutch request outside the engine's speed window is projected to open (and penalized).

    ## Reward
    ``-(r_c + (w(SOC) - 1) r_el - b_t + p_omega_e + p_soc) * reward_scale``: r_c the step cost in
    CNY (fuel 7.6 CNY/L, engine starts included, plus battery energy at 1.0 CNY/kWh over
    eta_b eta_chr), r_el its electricity part, w(SOC) the electricity weight of
    :func:`trip_electricity_weight` (1 everywhere with ``equivalence_factor=1``,
    ``trip_gain=0`` and ``floor_gain=0``, the paper's reward), b_t the reward-priced cost of the same
    step in EV mode (a cycle-only baseline that leaves the optimal policy unchanged),
    p_omega_e = 0.05 CNY on an infeasible step (plus 0.5 CNY when the demand is not met),
    p_soc = 0.1 (SOC - 0.9)/(1 - 0.9) above 0.9 and 0.1 (0.3 - SOC)/0.3 below 0.3.
    ``info["cost_cny"]`` is r_c, the true cost.

    ``shaping="dp"`` (the trained agent's reward): ``-(r_c + V(t+1, s') - V(t, s) + p_omega_e
    + p_soc) * reward_scale`` with V DP's cost-to-go of this cycle (engine state and SOC; the
    corrected cost, engine starts included): minus DP's advantage of the action, potential-based
    shaping whose episode return is still minus the corrected cost (shifted by V at the start).
    The weight w, its trip and floor terms and b_t are then not used. Solving DP on the cycle
    takes a few seconds when the environment is made. ``shaping="causal"``: the same with V
    averaged over the cycle's states at the same remaining distance (engine state and SOC).

    ## Starting State
    Step 0 of the cycle, SOC0 drawn uniformly from ``soc0_range`` (or fixed by ``soc0``); with
    ``jitter_copies``, step 0 of the cycle or of one of its jittered copies, drawn uniformly.

    ## Episode End
    Terminated after the cycle's last step; never truncated.

    ## Arguments
    ``cycle="wltc"``, ``repeat=3``, ``soc0=None`` (fixed SOC0) or ``soc0_range=(0.3, 0.8)``,
    ``vehicle=None`` (built-in DM-i, or a Vehicle, or a TOML path), ``reward_scale=10``,
    ``equivalence_factor=1.0``, ``equivalence_soc=(0.31, 0.8)``, ``trip_gain=0.0`` and
    ``floor_gain=0.0`` (the electricity weight), ``observation="paper"``, ``"trip"``,
    ``"history"``, ``"runs"``, ``"demand"`` or ``"range"``,
    ``min_on_s=0.0`` (minimum engine on-time [s]), ``shaping="none"``, ``"dp"`` or ``"causal"``,
    ``charge_band=0.0`` (the charging hysteresis [-], :func:`~phev_ems.rl.actions.keep_charging`),
    ``reserve_soc=0.01`` (the charge reserve above the floor [-], EnvConfig; 0: none),
    ``burst_reserve_soc=0.0`` (the reserve once the trip has asked for a burst [-], EnvConfig),
    ``jitter_copies=0`` (jittered copies of the cycle to draw episodes from, EnvConfig).

    ## Version History
    v0: initial version.
    """

    metadata = {"render_modes": []}

    def __init__(self, cycle="wltc", repeat=3, soc0=None, soc0_range=(0.3, 0.8), vehicle=None,
                 reward_scale=10.0, equivalence_factor=1.0, equivalence_soc=(0.31, 0.8),
                 observation="paper", trip_gain=0.0, floor_gain=0.0, min_on_s=0.0,
                 shaping="none", charge_band=0.0, jitter_copies=0, reserve_soc=RESERVE_SOC,
                 burst_reserve_soc=0.0):
        from ..cycles import load_cycle
        from ..vehicle import load_vehicle

        veh = vehicle if isinstance(vehicle, Vehicle) else load_vehicle(vehicle)
        cyc = cycle if isinstance(cycle, DriveCycle) else load_cycle(cycle, repeat)
        self._fixed_soc0 = None if soc0 is None else check_soc0(soc0)
        settings = EnvConfig(cycle=cyc.name, repeat=cyc.repeat, soc0_low=soc0_range[0],
                             soc0_high=soc0_range[1], reward_scale=reward_scale,
                             equivalence_factor=equivalence_factor,
                             equivalence_soc_low=equivalence_soc[0],
                             equivalence_soc_high=equivalence_soc[1], observation=observation,
                             trip_gain=trip_gain, floor_gain=floor_gain, min_on_s=min_on_s,
                             shaping=shaping, charge_band=charge_band,
                             jitter_copies=jitter_copies, reserve_soc=reserve_soc,
                             burst_reserve_soc=burst_reserve_soc)
        self.params = make_env_params(veh, cyc, settings)
        lo, hi = OBS_BOUNDS[observation]
        self.observation_space = spaces.Box(low=lo, high=hi, dtype=np.float32)
        self.action_space = spaces.Tuple(
            (spaces.Discrete(2), spaces.Box(-1.0, 1.0, (2,), np.float32)))
        self._step = jax.jit(step)
        self._reset = jax.jit(reset)
        self._state = None

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        soc0 = (options or {}).get("soc0", self._fixed_soc0)
        if soc0 is None:
            soc0 = float(self.np_random.uniform(self.params.soc0_low, self.params.soc0_high))
        key = jax.random.PRNGKey(int(self.np_random.integers(2**31)))  # which copy (jitter_copies)
        self._state, obs = self._reset(self.params, key, jnp.float32(soc0))
        return np.asarray(obs, np.float32), {"soc": float(soc0)}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        k, x = action
        self._state, obs, r, done, info = self._step(
            self.params, self._state, jnp.asarray(int(k)), jnp.asarray(x, jnp.float32))
        info = {key: float(v) for key, v in info.items()}
        return np.asarray(obs, np.float32), float(r), bool(done), False, info
