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

import jax
import jax.numpy as jnp
import numpy as np

from ..defaults import INFEASIBLE_COST_CNY as BIG
from ..defaults import POWER_TOL_W, TORQUE_POINTS
from ..errors import InputError
from ..powertrain.controls import at_soc, control_grid, tabulate
from ..powertrain.step import start_cost_cny
from .base import Action, Observation, Strategy, static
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

    def __post_init__(self):
        tp = self.torque_points
        if isinstance(tp, bool) or not isinstance(tp, (int, np.integer)) or tp < 2:
            raise InputError(f"ecms: torque_points must be an integer >= 2, got {tp!r}")
        checks = (("lambda0", lambda v: v >= 0.0, ">= 0"),
                  ("k_soc", lambda v: v >= 0.0, ">= 0"),
                  ("soc_target", lambda v: (v > 0.0) & (v < 1.0), "in (0, 1)"))
        for label, ok, what in checks:
            raw = getattr(self, label)
            v = _number(label, raw)
            if v is not None and not (np.all(np.isfinite(v)) and np.all(ok(v))):
                raise InputError(f"ecms: {label} must be a finite number {what}, got {raw!r}")

    def prepare(self, veh, obs: Observation):
        torque, clutch = control_grid(veh, self.torque_points)
        return tabulate(veh, obs.wheel_speed_rad_per_s[:, None], obs.demand_torque_nm[:, None],
                        torque[None, :], clutch[None, :], obs.dt_s)

    def equivalence_factor(self, soc):
        """lambda(SOC) [-], the weight on the electricity cost."""
        return jnp.maximum(self.lambda0 + self.k_soc * (self.soc_target - soc), 0.0)

    def act(self, veh, state, obs: Observation):
        table = obs.prep
        torque, clutch = control_grid(veh, self.torque_points)
        a = at_soc(veh, table, obs.soc, obs.dt_s)
        j = table.fuel_cny + self.equivalence_factor(obs.soc) * a.electricity_cny
        # A control that starts the engine pays the start (the model's own start cost).
        was_on = jnp.asarray(False if obs.engine_on is None else obs.engine_on, bool)
        j = j + jnp.where(table.engine_on & ~was_on, start_cost_cny(veh), 0.0)
        score = jnp.where(a.feasible, jnp.minimum(j, BIG / 2), BIG)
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
        return state, Action(jnp.asarray(torque)[u], jnp.asarray(clutch)[u])
