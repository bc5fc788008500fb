"""ECMS: the equivalent consumption minimization strategy, a causal baseline.

On every step the strategy evaluates all controls of DP's grid (clutch open/engaged x engine
torque) at the current SOC and takes the one with the smallest equivalent cost

    J(u) = C_fuel(u) + lambda(SOC) C_el(u) + C_start(u),
    lambda(SOC) = lambda0 + k_soc (SOC_target - SOC),

where ``C_fuel`` and ``C_el`` are the fuel and electricity parts of the simulator's step cost
(paper eq. 26) [CNY], ``C_start`` the model's start cost for a control that starts the engine [CNY] and ``lambda`` [-] weighs the electricity (negative when charging) against
the fuel. Controls that are mechanically infeasible, or that the battery cannot serve at this SOC,
are excluded.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..defaults import BURST_RESERVE_SOC, POWER_TOL_W, TORQUE_POINTS
from ..defaults import INFEASIBLE_COST_CNY as BIG
from ..errors import InputError
from ..powertrain.controls import at_soc, control_grid, tabulate
from ..powertrain.step import burst_seen, hold_reserve, start_cost_cny, trip_reserve_soc
from .base import Action, Observation, Strategy, static, trip_distances_m
from .registry import register_strategy


def _number(label: str, value):
    """``value`` as a float array for validation; None for a tracer or a pytree placeholder."""
    if isinstance(value, jax.core.Tracer):
        return None
    if isinstance(value, str):
        raise InputError(f"ecms: {label} must be a number, got {value!r}")
    if isinstance(value, (bool, int, float, np.number, np.ndarray, jax.Array)):
        return np.asarray(value, float)
    # jit, vmap and tree_map rebuild the dataclass with tracers, None or sentinel objects.
    return None


@register_strategy("ecms")
class ECMS(Strategy):
    """Equivalent consumption minimization with a linear SOC feedback on the equivalence factor.

    Parameters
    ----------
    lambda0 : float, default 2.0 [-]
        Equivalence factor at ``soc_target``: the weight on the electricity cost [CNY per CNY of
        grid electricity at the tariff]. 2.0 is the charge-sustaining value, the weight at which
        the strategy just sustains charge on 3 x WLTC started at the target (docs/model.md,
        "ECMS baseline"). 1.0 would value battery energy at the tariff.
    k_soc : float, default 2.0 [1/SOC, i.e. per unit SOC]
        SOC feedback gain: ``lambda = lambda0 + k_soc (soc_target - SOC)``, clipped at 0. With the
        defaults the weight falls to ~1 (the tariff) at SOC 0.8, so a charged battery is spent
        almost as cheaply as grid electricity, and rises as SOC drops below the target.
    soc_target : float, default 0.31 [-]
        SOC the feedback holds in charge sustaining (just above DP's 0.3 floor).
    torque_points : int, default 121 (static)
        Engine torque grid points over [0, max torque], as in DP's control grid
        (:func:`phev_ems.powertrain.controls.control_grid`): 2 x ``torque_points`` controls per step.
    burst_reserve_soc : float, default 0.01 (static) [-]
        Once the trip has asked for a burst (a wheel power above 80 % of the generator's full
        power, :func:`phev_ems.powertrain.burst_seen`), the chosen control is passed through the
        charge-reserve rule :func:`phev_ems.powertrain.hold_reserve` with this reserve above
        ``soc_min`` to the trip's end: below it, the engine covers all the traction it can. The
        trained agent's rule (its ``burst_reserve_soc``); no built-in cycle asks for a burst.
        0: none (the strategy before stop 33).
    min_on_s : float, default 20.0 [s]
        A started engine keeps running at least this long (while a control with it running is
        admissible), as in :class:`ECMSTrip`. 0: the myopic choice of every step (the strategy
        before stop 34), which chatters at the SOC floor: in charge sustaining it restarted the
        engine 263 times per 3 x WLTC trip, and its cost grew with the cycle's sampling rate
        (WLTC from SOC0 0.3: 8.61 CNY at a 1 s step, 15.39 CNY and 759 starts at 0.1 s; with
        20 s, 7.84 and 7.84; docs/model.md, "ECMS baseline").

    Per step, the controls are tabulated once for the whole cycle in :meth:`prepare`
    (:func:`phev_ems.powertrain.controls.tabulate`: fuel cost, battery power with and without
    regeneration, mechanical feasibility); :meth:`act` evaluates them at the current SOC
    (:func:`phev_ems.powertrain.controls.at_soc`). Excluded controls: engine request outside its limits, unmet wheel demand,
    a battery request beyond its limits, or SOC ending below ``soc_min``. Ties go to the first
    control (clutch open, then lower torque). If no control is admissible: below ``soc_min`` (a
    run started there) the least ``J`` among the controls the battery serves as requested, i.e.
    charging; otherwise the one leaving the least power undelivered (EV on a tie).
    """

    lambda0: float = 2.0
    k_soc: float = 2.0
    soc_target: float = 0.31
    torque_points: int = static(TORQUE_POINTS)
    burst_reserve_soc: float = static(BURST_RESERVE_SOC)
    min_on_s: float = 20.0

    def __post_init__(self):
        tp = self.torque_points
        if isinstance(tp, bool) or not isinstance(tp, (int, np.integer)) or tp < 2:
            raise InputError(f"{self.name}: torque_points must be an integer >= 2, got {tp!r}")
        r = self.burst_reserve_soc
        if (isinstance(r, (bool, str)) or not isinstance(r, (int, float, np.number))
                or not 0.0 <= float(r) <= 0.2):
            raise InputError(f"{self.name}: burst_reserve_soc must be a number in [0, 0.2], "
                             f"got {r!r}")
        for label, ok, what in self._checks():
            raw = getattr(self, label)
            v = _number(label, raw)
            if v is not None and not (np.all(np.isfinite(v)) and np.all(ok(v))):
                raise InputError(f"{self.name}: {label} must be a finite number {what}, got {raw!r}")

    def _checks(self):
        """(parameter, test, what it must be) of every numeric parameter."""
        return (("lambda0", lambda v: v >= 0.0, ">= 0"),
                ("k_soc", lambda v: v >= 0.0, ">= 0"),
                ("soc_target", lambda v: (v > 0.0) & (v < 1.0), "in (0, 1)"),
                ("min_on_s", lambda v: v >= 0.0, ">= 0"))

    def prepare(self, veh, obs: Observation):
        torque, clutch = control_grid(veh, self.torque_points)
        return tabulate(veh, obs.wheel_speed_rad_per_s[:, None], obs.demand_torque_nm[:, None],
                        torque[None, :], clutch[None, :], obs.dt_s)

    def equivalence_factor(self, soc):
        """lambda(SOC) [-], the weight on the electricity cost."""
        return jnp.maximum(self.lambda0 + self.k_soc * (self.soc_target - soc), 0.0)

    def init_state(self):
        # (time the engine has run since its start [s]; a burst asked for before the step)
        return jnp.float32(0.0), jnp.asarray(False)

    def act(self, veh, state, obs: Observation):
        on_s, burst = state
        return self.decide(veh, obs.prep, obs, self.equivalence_factor(obs.soc), on_s, burst)

    def decide(self, veh, table, obs: Observation, lam, on_s, burst):
        """One step of both ECMS variants: :meth:`choose` with the electricity weight ``lam``,
        a running engine kept on while it has run less than ``min_on_s`` (``on_s`` [s], its
        time on before the step), then :meth:`hold`. Returns (on_s after the step, burst,
        action)."""
        act = self.choose(veh, table, obs, lam, keep_on=on_s < self.min_on_s)
        burst, act = self.hold(veh, burst, obs, act)
        on_s = jnp.where(act.engine_torque_nm > 0, on_s + obs.dt_s, 0.0).astype(jnp.float32)
        return (on_s, burst), act

    def hold(self, veh, burst, obs: Observation, act: Action):
        """(whether the trip has asked for a burst up to this step, ``act`` through the
        charge-reserve rule once it has: :func:`~phev_ems.powertrain.hold_reserve` with
        ``burst_reserve_soc``), from ``burst`` before the step; the rule off: both unchanged."""
        if float(self.burst_reserve_soc) <= 0.0:
            return burst, act
        burst = burst_seen(veh, burst, obs.wheel_speed_rad_per_s, obs.demand_torque_nm)
        reserve = trip_reserve_soc(0.0, self.burst_reserve_soc, burst)
        torque, clutch = hold_reserve(veh, obs.soc, obs.wheel_speed_rad_per_s,
                                      obs.demand_torque_nm, act.engine_torque_nm, act.clutch,
                                      obs.dt_s, reserve)
        return burst, Action(torque, clutch)

    def choose(self, veh, table, obs: Observation, lam, keep_on=False) -> Action:
        """The admissible control of least ``J`` with the electricity weight ``lam`` [-];
        ``keep_on``: a running engine is not stopped if a control with it running is
        admissible."""
        torque, clutch = control_grid(veh, self.torque_points)
        a = at_soc(veh, table, obs.soc, obs.dt_s)
        j = table.fuel_cny + lam * a.electricity_cny
        # A control that starts the engine pays the start (the model's own start cost).
        was_on = jnp.asarray(False if obs.engine_on is None else obs.engine_on, bool)
        j = j + jnp.where(table.engine_on & ~was_on, start_cost_cny(veh), 0.0)
        score = jnp.where(a.feasible, jnp.minimum(j, BIG / 2), BIG)
        hold = jnp.asarray(keep_on, bool) & was_on & jnp.any(a.feasible & table.engine_on)
        score = jnp.where(hold & ~table.engine_on, BIG, score)
        u = jnp.argmin(score)
        # Nothing admissible. (a) SOC started below soc_min: the least J among the controls the
        # battery serves as requested (charging ones), which climbs back to the floor.
        served = table.drive_ok & (jnp.abs(a.batt.shortfall_w) <= POWER_TOL_W)
        u_served = jnp.argmin(jnp.where(served, j, jnp.inf))
        # (b) Otherwise the engine-admissible control with the least undelivered power (wheel
        # shortfall plus battery shortfall) [W]; ties go to EV (control 0).
        lack = table.shortfall_nm * obs.wheel_speed_rad_per_s + jnp.abs(a.batt.shortfall_w)
        u_lack = jnp.argmin(jnp.where(table.engine_ok, lack, jnp.inf))
        u = jnp.where(score[u] < BIG, u, jnp.where(jnp.any(served), u_served, u_lack))
        return Action(jnp.asarray(torque)[u], jnp.asarray(clutch)[u])


class TripPrep(NamedTuple):
    """What :class:`ECMSTrip` prepares per step: the control table and the trip's progress."""

    table: object
    progress: jnp.ndarray   # distance driven before the step / the trip's distance [-]


@register_strategy("ecms-trip")
class ECMSTrip(ECMS):
    """Adaptive ECMS on the trip's distance: the causal rival of the trip-aware agent.

    The SOC reference falls linearly with the distance driven, from the trip's SOC0 to
    ``soc_end`` at the trip's end; the equivalence factor is fed back on SOC minus it:

        SOC_ref(d) = SOC0 - (SOC0 - soc_end) d / D,
        lambda = lambda0 + k_soc (SOC_ref(d) - SOC),  clipped at 0,

    with ``d`` the distance driven so far and ``D`` the trip's distance [m] (what a navigation
    system knows; never the future speed trace). So the battery is spent over the whole trip
    (blended), as DP does, instead of first depleted and then sustained. Everything else is
    :class:`ECMS`'s (same controls, exclusions and fallbacks).

    Parameters (beyond :class:`ECMS`'s ``torque_points``)
    ----------
    lambda0 : float, default 2.0 [-]
        Weight on the electricity cost on the reference: the charge-sustaining weight of
        :class:`ECMS`. (1.5, about DP's marginal worth of battery energy, let SOC sag to the
        floor when SOC0 is low: 13.8 % mean gap to DP over the ten cases of 3xWLTC, 5xNEDC,
        3xCLTC, 2xUDDS, 2xHWFET from 0.8 and 0.3, against 6.5 % with 2.0.)
    k_soc : float, default 20.0 [1/SOC]
        Feedback gain: 0.05 SOC below the reference adds 1.0 to the weight.
    soc_end : float, default 0.31 [-]
        SOC the reference reaches at the trip's end (just above the 0.3 floor).
    min_on_s : float, default 20.0 [s]
        As :class:`ECMS`'s. Paying a start only when it happens, the choice of every step stops
        and restarts the engine every few seconds; a stop penalty instead (a restart's cost
        charged to a control that stops the engine) keeps it running for ever, since one more
        second at low torque always costs less than a start.
    """

    lambda0: float = 2.0
    k_soc: float = 20.0
    soc_target: float = 0.31
    soc_end: float = 0.31

    def _checks(self):
        return super()._checks() + (("soc_end", lambda v: (v > 0.0) & (v < 1.0), "in (0, 1)"),)

    def init_state(self):
        # (SOC0, set on the first step [-]; time the engine has run since its start [s]; a
        # burst asked for before the step)
        return jnp.float32(-1.0), jnp.float32(0.0), jnp.asarray(False)

    def prepare(self, veh, obs: Observation):
        done_m, trip_m = trip_distances_m(obs)
        return TripPrep(super().prepare(veh, obs), done_m / jnp.maximum(trip_m, 1.0))

    def act(self, veh, state, obs: Observation):
        soc0, on_s, burst = state
        soc0 = jnp.where(soc0 < 0, obs.soc, soc0)
        ref = soc0 - (soc0 - self.soc_end) * obs.prep.progress
        lam = jnp.maximum(self.lambda0 + self.k_soc * (ref - obs.soc), 0.0)
        (on_s, burst), act = self.decide(veh, obs.prep.table, obs, lam, on_s, burst)
        return (soc0, on_s, burst), act
