"""Dynamic Programming: a correct Bellman recursion, never beaten, replay consistent."""

import itertools
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import generated_cycle
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

import phev_ems
from phev_ems.cycles import cycle_from_arrays
from phev_ems.dp import DPConfig, solve_dp, solve_dp_each
from phev_ems.powertrain import join_start_fuel, start_cost_cny, step
from phev_ems.powertrain.controls import control_grid
from phev_ems.simulation import cycle_arrays


@pytest.fixture(scope="module")
def veh():
    return phev_ems.load_vehicle()


def _brute_force(veh, cyc, soc0, start_fuels_g, torque_points=4):
    """Cost (eq. 26, engine starts included), SOC_N and lowest SOC of every action sequence on a
    short cycle (cost inf when a step is infeasible), by stepping the common step with the
    engine state carried exactly as the simulator does (one scanned step, compiled once for all
    the start fuels [g] of ``start_fuels_g``, as the simulator takes them): {start fuel: (costs,
    SOC_N, lowest SOC)}."""
    base = veh.without_start_fuel
    torque, clutch = control_grid(base, torque_points)
    ca = cycle_arrays(base, cyc)
    n = ca.speed_mps.size
    seqs = np.array(list(itertools.product(range(torque.size), repeat=n)))
    torque, clutch = jnp.asarray(torque), jnp.asarray(clutch)
    xs = (jnp.asarray(ca.wheel_speed_rad_per_s), jnp.asarray(ca.demand_torque_nm))

    def total(seq, start_fuel_g):
        v = join_start_fuel(base, start_fuel_g)

        def body(carry, x):
            soc, on, cost, ok, soc_min = carry
            (w, td), u = x
            o = step(v, soc, w, td, torque[u], clutch[u], 1.0, on)
            soc = o.batt.soc_next
            return (soc, o.mech.engine_on, cost + o.cost_cny, ok & o.feasible,
                    jnp.minimum(soc_min, soc)), None

        soc = jnp.float32(soc0)
        init = (soc, jnp.asarray(False), jnp.float32(0.0), jnp.asarray(True), soc)
        (soc, _, cost, ok, soc_min), _ = jax.lax.scan(body, init, (xs, seq))
        return jnp.where(ok, cost, jnp.inf), soc, soc_min

    run = jax.jit(jax.vmap(total, in_axes=(0, None)))
    return {g: tuple(np.asarray(a) for a in run(jnp.asarray(seqs), np.float32(g)))
            for g in start_fuels_g}


TINY = dict(time_s=np.arange(5.0), speed_kmh=[50.0, 56.0, 62.0, 66.0, 68.0])
_TINY_BRUTE: dict = {}
"""The brute force of the tiny problem by start cost: the same for every terminal and objective."""


START_FUELS_G = (0.0, 1.0, 5.0)


@pytest.mark.parametrize("start_fuel_g", START_FUELS_G)
@pytest.mark.parametrize("quantile,objective", [(None, "raw"), (None, "corrected"),
                                                (0.5, "raw"), (0.9, "corrected")])
def test_dp_equals_brute_force_on_tiny_problem(veh, start_fuel_g, quantile, objective):
    """4 steps x 8 controls, with the engine state: DP's replayed cost equals the best of all
    8^4 action sequences, with starts at several costs, free and binding terminal constraints,
    and both objectives (the corrected one subtracts the worth of the energy left)."""
    from phev_ems.powertrain import end_soc_credit_cny

    v = replace(veh, engine=replace(veh.engine, start_fuel_g=start_fuel_g))
    cyc = cycle_from_arrays("tiny", TINY["time_s"], TINY["speed_kmh"])
    if not _TINY_BRUTE:
        _TINY_BRUTE.update(_brute_force(veh, cyc, 0.5, START_FUELS_G))
    costs, soc_end, _ = _TINY_BRUTE[start_fuel_g]
    # A binding terminal constraint: SOC_N >= about a quantile of the feasible sequences' SOC_N,
    # placed in a gap between their end SOCs (no sequence ends within the tolerances of it).
    terminal = "free"
    if quantile is not None:
        vals = np.unique(soc_end[np.isfinite(costs)])
        j = int(quantile * vals.size)
        while vals[j + 1] - vals[j] < 2e-5:
            j += 1
        terminal = f">={0.5 * (vals[j] + vals[j + 1]):.7f}"
    lo, hi = DPConfig(terminal=terminal).resolved(v).terminal_interval(0.5)
    admissible = (soc_end >= lo - 1e-6) & (soc_end <= hi + 1e-6)
    if objective == "corrected":
        costs = costs - np.asarray(end_soc_credit_cny(v, jnp.asarray(soc_end)))
    best = np.min(np.where(admissible, costs, np.inf))
    assert np.isfinite(best) and np.sum(admissible & np.isfinite(costs)) < costs.size
    cfg = DPConfig(soc_points=241, torque_points=4, terminal=terminal, objective=objective)
    sol = solve_dp(v, cyc, 0.5, config=cfg)
    s = sol.result.summary
    replayed = s["cost_corrected_cny"] if objective == "corrected" else s["cost_cny"]
    assert_allclose(replayed, best, rtol=1e-5, atol=1e-7)
    if quantile is None:  # the backward value itself: exact without a bound inside the window
        assert_allclose(sol.dp_cost_cny, best, rtol=1e-3)
    else:                 # with one, the replay above is the optimum; the value is within 1 %
        assert_allclose(sol.dp_cost_cny, best, rtol=1e-2)


def test_start_cost_zero_gives_the_model_without_starts(veh):
    """start_fuel_g = 0: DP's controls and every number equal the model that charges nothing."""
    cyc = phev_ems.load_cycle("nedc")
    v0 = replace(veh, engine=replace(veh.engine, start_fuel_g=0.0))
    one = DPConfig(refine_above_pct=None)   # the grid's self-check may refine one and not both
    a = solve_dp(v0, cyc, 0.4, config=one).result
    programs = _program_counts()
    b = solve_dp(veh, cyc, 0.4, config=one).result
    # The start's fuel is traced in every compiled program: nothing compiled again for it.
    assert _program_counts() == programs
    assert a.summary["engine_starts"] > b.summary["engine_starts"] > 0
    assert b.summary["cost_corrected_cny"] > a.summary["cost_corrected_cny"]
    # With 0 g the start flag changes nothing: replay the same actions with and without it.
    seq = phev_ems.ActionSequence.from_arrays(a.trajectory["engine_torque_request_nm"],
                                              a.trajectory["clutch"])
    again = phev_ems.simulate(v0, cyc, seq, 0.4).summary
    assert again["cost_cny"] == a.summary["cost_cny"]
    assert again["fuel_l"] == a.summary["fuel_l"]
    # The same actions with 1 g per start: the same run, each start charged; DP does better.
    charged = phev_ems.simulate(veh, cyc, seq, 0.4).summary
    starts = a.summary["engine_starts"]
    assert charged["engine_starts"] == starts
    assert_allclose(charged["cost_cny"] - a.summary["cost_cny"], starts * start_cost_cny(veh),
                    rtol=1e-4)
    assert b.summary["cost_corrected_cny"] < charged["cost_corrected_cny"]


def _program_counts() -> list[int]:
    """How many programs DP's compiled passes and the simulation hold."""
    from phev_ems import simulation as S
    from phev_ems.dp import solver

    return [f._cache_size() for f in (solver._cycle_table_jit, solver._last_step_values_jit,
                                      solver._backward_chunk_jit, solver._forward_jit,
                                      S.prepare_compiled, S.loop_compiled, S.record_compiled)]


def test_replay_error_small_and_shrinking_bounds_hold(veh):
    cyc = phev_ems.load_cycle("wltc", repeat=3)
    errs = []
    for ns in (61, 241):    # each grid's own replay error: no self-check's refinement
        sol = solve_dp(veh, cyc, 0.8, config=DPConfig(soc_points=ns, refine_above_pct=None))
        s = sol.result.summary
        errs.append(s["dp_replay_error_pct"])
        assert s["shortfall_s"] == 0
        assert s["soc_min"] >= 0.3 - 1e-5 and s["soc_max"] <= 0.9 + 1e-5
        assert s["soc_end"] >= 0.3 - 1e-5
        assert np.all(sol.result.trajectory["feasible"])
    assert errs[0] <= 0.5
    assert errs[1] < errs[0]
    cd = phev_ems.simulate(veh, cyc, "cdcs", 0.8).summary
    assert s["cost_cny"] < cd["cost_cny"]


@pytest.mark.parametrize("terminal,check", [
    (">=0.6", lambda s: s["soc_end"] >= 0.6 - 1e-5),
    ("band:0.02", lambda s: abs(s["soc_end"] - 0.5) <= 0.02 + 1e-5),
])
def test_terminal_constraints(veh, terminal, check):
    cyc = phev_ems.load_cycle("nedc")
    sol = solve_dp(veh, cyc, 0.5, config=DPConfig(terminal=terminal))
    assert check(sol.result.summary)


@pytest.mark.parametrize("terminal, passes", [("min", 1), ("band:0.02", 3)])
def test_solve_dp_each_shares_the_backward_pass_and_gives_solve_dps_solutions(
        veh, monkeypatch, terminal, passes):
    """Several SOC0 on one cycle: one backward pass when the terminal interval does not depend
    on SOC0 (``min``), one per SOC0 when it does (a band around SOC0); either way every
    solution is solve_dp's, to the bit (actions, value, replayed cost)."""
    import phev_ems.dp.solver as S

    cyc = phev_ems.load_cycle("nedc")
    cfg = DPConfig(soc_points=61, torque_points=31, terminal=terminal, refine_above_pct=None)
    soc0s = (0.8, 0.5, 0.35)
    alone = [solve_dp(veh, cyc, s, config=cfg) for s in soc0s]
    calls = []
    real = S._backward
    monkeypatch.setattr(S, "_backward", lambda *a: calls.append(1) or real(*a))
    each = solve_dp_each(veh, cyc, soc0s, config=cfg)
    assert len(calls) == passes and len(each) == len(soc0s)
    for a, b in zip(alone, each):
        assert np.array_equal(a.engine_torque_nm, b.engine_torque_nm)
        assert np.array_equal(a.clutch, b.clutch) and np.array_equal(a.value_cny, b.value_cny)
        assert a.dp_cost_cny == b.dp_cost_cny
        assert a.result.summary["cost_corrected_cny"] == b.result.summary["cost_corrected_cny"]
    with pytest.raises(phev_ems.InputError, match="soc0"):
        solve_dp_each(veh, cyc, (0.5, 1.2), config=cfg)


def test_linear_interpolation_option_converges(veh):
    cyc = phev_ems.load_cycle("nedc")
    a = solve_dp(veh, cyc, 0.8, config=DPConfig(interpolation="linear")).result.summary
    b = solve_dp(veh, cyc, 0.8).result.summary
    assert_allclose(a["cost_cny"], b["cost_cny"], rtol=5e-3)


@pytest.mark.parametrize("kwargs,msg", [
    (dict(terminal="sometimes"), "terminal"),
    (dict(soc_points=2), "SOC grid"),
    (dict(interpolation="cubic"), "interpolation"),
])
def test_bad_dp_config(veh, kwargs, msg):
    with pytest.raises(phev_ems.InputError, match=msg):
        solve_dp(veh, phev_ems.load_cycle("nedc"), 0.5, config=DPConfig(**kwargs))


def test_dp_soc0_outside_window(veh):
    with pytest.raises(phev_ems.InputError, match="window"):
        solve_dp(veh, phev_ems.load_cycle("nedc"), 0.95)


def test_cli_simulate_dp_json(capsys):
    import json

    from phev_ems.cli import main

    assert main(["simulate", "--strategy", "dp", "--cycle", "nedc", "--soc0", "0.5",
                 "--soc-points", "241", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert {"dp_cost_cny", "dp_replay_error_pct", "cost_cny"} <= set(s)


def test_dp_grid_too_large_for_memory_is_refused_up_front(veh):
    with pytest.raises(phev_ems.InputError, match="GiB"):
        solve_dp(veh, phev_ems.load_cycle("nedc"), 0.5,
                 config=DPConfig(soc_points=100001, torque_points=10001))



def test_a_floor_the_battery_cannot_drive_from_is_a_bound_of_the_feasible_interval(veh):
    """On a short aggressive generated cycle the battery at its floor cannot give what some
    steps ask beyond the engine-generator: below some SOC no control is feasible at all. The
    feasible interval's lower bound is that SOC (the lowest from which some feasible control
    lands in the next step's interval), not the window's floor. Until stop 41 the bound stayed
    on the floor with the value BIG, and the interpolation blended that wall into the grid's
    first cells: 241 points replayed 46 % from DP's value here and a causal ECMS-trip beat that
    DP. Now 241 points agree with their replay within 0.5 % and beat ECMS-trip."""
    import phev_ems.dp.solver as S
    from phev_ems.dp.boundary import _reaches

    seed = 2
    cyc = generated_cycle(seed)
    soc0 = float(np.random.default_rng(seed).uniform(0.3, 0.9))
    cfg = DPConfig(refine_above_pct=None).resolved(veh)
    sol = solve_dp(veh, cyc, soc0, config=cfg)
    s = sol.result.summary
    assert sol.soc_grid.size == 241 and s["dp_replay_error_pct"] < 0.5 and s["shortfall_s"] == 0
    rival = phev_ems.simulate(veh, cyc, "ecms-trip", soc0).summary["cost_corrected_cny"]
    assert s["cost_corrected_cny"] < rival
    lo, hi = sol.soc_lower, sol.soc_upper
    k = int(np.argmax(lo))
    assert lo[k] > veh.battery.soc_min + 1e-4
    table = S._cycle_table_of(veh, cyc, cfg)[0]
    row = type(table)(*(t[k] for t in table))
    dt = float(cyc.time_s[1] - cyc.time_s[0])
    base = veh.without_start_fuel
    assert bool(_reaches(base, jnp.float32(lo[k]), lo[k + 1], hi[k + 1], row, dt))
    assert not bool(_reaches(base, jnp.float32(lo[k] - 1e-4), lo[k + 1], hi[k + 1], row, dt))
    with pytest.raises(phev_ems.InputError, match="refine_above_pct"):
        solve_dp(veh, cyc, soc0, config=DPConfig(refine_above_pct=0.0))


def test_dp_refines_a_replay_error_of_a_fraction_of_a_percent(veh):
    """The self-check asks for 0.1 %: on 2xUDDS from SOC0 0.3 the default 241-point grid
    replays 0.2 % from its own value (below the 1 % of the check until stop 40), so DP solves
    again on 481 points and keeps the cheaper replay; from 0.8 the grid agrees and is kept."""
    cyc = phev_ems.load_cycle("udds", 2)
    coarse = solve_dp_each(veh, cyc, (0.3, 0.8), config=DPConfig(refine_above_pct=None))
    err = [c.result.summary["dp_replay_error_pct"] for c in coarse]
    assert 0.1 < err[0] < 1.0 and err[1] < 0.1, err
    fine = solve_dp_each(veh, cyc, (0.3, 0.8))
    assert fine[0].soc_grid.size > 241 and fine[1].soc_grid.size == 241
    key = "cost_corrected_cny"
    assert fine[0].result.summary[key] <= coarse[0].result.summary[key]
    assert fine[1].result.summary[key] == coarse[1].result.summary[key]


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(seed=st.integers(0, 10_000), soc0=st.floats(0.3, 0.45))
def test_every_bound_is_the_edge_of_what_can_reach_the_next_step(veh, seed, soc0):
    """On random aggressive trips (some with bursts beyond the engine-generator at the floor),
    every step's bounds are the edges of its feasible interval: from each, some feasible control
    lands in the next step's interval, and from 1e-5 beyond a bound that lies inside the window
    none does (the boundary-line method's Newton steps and, where the battery's power sets the
    lower bound, its bisection). Until stop 41 a floor from which no control was feasible stayed
    the lower bound."""
    import phev_ems.dp.solver as S
    from phev_ems.dp.boundary import _reaches

    cyc = generated_cycle(seed, 600)
    cfg = DPConfig(soc_points=61, torque_points=31, refine_above_pct=None).resolved(veh)
    try:
        sol = solve_dp(veh, cyc, soc0, config=cfg)
    except phev_ems.InputError:     # no feasible solution from this SOC0: nothing to check
        return
    table = S._cycle_table_of(veh, cyc, cfg)[0]
    base, dt = veh.without_start_fuel, float(cyc.time_s[1] - cyc.time_s[0])
    lo, hi = np.asarray(sol.soc_lower, np.float32), np.asarray(sol.soc_upper, np.float32)
    reach = jax.jit(jax.vmap(lambda s, a, b, row: _reaches(base, s, a, b, row, dt)))
    k = np.arange(lo.size - 1)
    for bound, eps, inside in ((lo, -1e-5, lo > cfg.soc_low + 1e-6),
                               (hi, 1e-5, hi < cfg.soc_high - 1e-6)):
        at = np.asarray(reach(jnp.asarray(bound[k]), lo[k + 1], hi[k + 1], table))
        beyond = np.asarray(reach(jnp.asarray(bound[k] + eps, jnp.float32), lo[k + 1],
                                  hi[k + 1], table))
        assert at.all(), k[~at]
        assert not (beyond & inside[k]).any(), k[beyond & inside[k]]
