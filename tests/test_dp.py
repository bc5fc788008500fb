"""Dynamic Programming: a correct Bellman recursion, never beaten, replay consistent."""

import itertools
from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.testing import assert_allclose

import phev_ems
from phev_ems.cycles import cycle_from_arrays
from phev_ems.dp import DPConfig, solve_dp
from phev_ems.powertrain import step
from phev_ems.powertrain.controls import control_grid
from phev_ems.simulation import cycle_arrays
from phev_ems.strategies import CDCS, EVOnly, get_strategy


@pytest.fixture(scope="module")
def veh():
    return phev_ems.load_vehicle()


@pytest.fixture(scope="module")
def tiny(veh):
    """A 4-step cycle and, for SOC0 0.5 and 4 torque points (8 controls), the cost, final SOC and
    lowest SOC of all 8^4 action sequences (cost inf when infeasible or SOC leaves [0.3, 0.9])."""
    cyc = cycle_from_arrays("tiny", np.arange(5.0), [50.0, 56.0, 62.0, 66.0, 68.0])
    torque, clutch = control_grid(veh, 4)
    ca = cycle_arrays(veh, cyc)
    seqs = np.array(list(itertools.product(range(torque.size), repeat=4)))  # (4096, 4)

    def total(seq):
        soc = jnp.float32(0.5)
        cost, ok, soc_min = 0.0, True, soc
        for k in range(4):
            o = step(veh, soc, ca.wheel_speed_rad_per_s[k], ca.demand_torque_nm[k],
                     jnp.asarray(torque)[seq[k]], jnp.asarray(clutch)[seq[k]], 1.0)
            cost = cost + o.cost_cny
            ok = ok & o.feasible & (o.batt.soc_next >= 0.3) & (o.batt.soc_next <= 0.9)
            soc = o.batt.soc_next
            soc_min = jnp.minimum(soc_min, soc)
        return jnp.where(ok, cost, jnp.inf), soc, soc_min

    costs, soc_end, soc_min = jax.jit(jax.vmap(total))(jnp.asarray(seqs))
    return cyc, np.asarray(costs), np.asarray(soc_end), np.asarray(soc_min)


def test_dp_equals_brute_force_on_tiny_problem(veh, tiny):
    """4 steps x 8 controls: DP's replayed cost equals the best of all 8^4 action sequences."""
    cyc, costs, _, _ = tiny
    cfg = DPConfig(soc_points=241, torque_points=4, terminal="free", soc_low=0.3, soc_high=0.9)
    sol = solve_dp(veh, cyc, 0.5, config=cfg)
    best = costs.min()
    assert np.isfinite(best)
    assert_allclose(sol.result.summary["cost_cny"], best, rtol=1e-5, atol=1e-7)
    assert_allclose(sol.dp_cost_cny, best, rtol=1e-3)


@pytest.mark.parametrize("kwargs,lo,hi,floor", [
    (dict(terminal=">=0.4955"), 0.4955, np.inf, 0.3),
    (dict(terminal="band:0.0048"), 0.4952, 0.5048, 0.3),
    (dict(soc_low=0.4955), 0.4955, np.inf, 0.4955),
])
def test_dp_bound_between_grid_points_on_tiny_problem(veh, tiny, kwargs, lo, hi, floor):
    """Regression: a terminal bound, or a window floor that the discharge must approach, lying
    between grid points, with only 10-64 feasible sequences (every sequence discharges, to SOC
    0.4939-0.4958). DP used to interpolate the cost-to-go between infeasible (BIG) and feasible
    grid values, so it called these feasible problems infeasible; with the exact feasible
    interval of every step (boundary-line method) it finds the brute-force optimum."""
    cyc, costs, soc_end, soc_min = tiny
    ok = (soc_end >= lo - 1e-6) & (soc_end <= hi + 1e-6) & (soc_min >= floor - 1e-6)
    costs = np.where(ok, costs, np.inf)
    assert 0 < np.isfinite(costs).sum() < 100
    sol = solve_dp(veh, cyc, 0.5, config=DPConfig(soc_points=241, torque_points=4, **kwargs))
    s = sol.result.summary
    assert_allclose(s["cost_cny"], costs.min(), rtol=1e-5, atol=1e-7)
    assert lo - 1e-6 <= s["soc_end"] <= hi + 1e-6 and s["soc_min"] >= floor - 1e-6
    assert s["dp_replay_error_pct"] < 1.5


@pytest.mark.parametrize("soc0,kwargs", [
    (0.3, dict(soc_low=0.25, terminal=">=0.3")),
    (0.5, dict(terminal=">=0.6")),
    (0.8, dict(terminal="band:0.05")),
])
def test_dp_terminal_bound_inside_window(veh, soc0, kwargs):
    """Regression, 1 x NEDC: with the terminal bound inside the SOC window (not on its edge) the
    backward value at SOC0 used to be far off the replay (2.59 vs 3.33 CNY, 1.85 vs 5.02, 1.78 vs
    3.25) and the replay far from optimal. Now both agree, and widening the window from
    [0.3, 0.9] to [0.25, 0.9] with the same terminal bound 0.3 can only lower the cost (it was
    3.33 against 3.29)."""
    cyc = phev_ems.load_cycle("nedc")
    cfg = DPConfig(**kwargs)
    lo, hi = cfg.validate(soc0)
    sol = solve_dp(veh, cyc, soc0, config=cfg)
    s = sol.result.summary
    assert lo - 1e-5 <= s["soc_end"] <= hi + 1e-5
    assert s["soc_min"] >= cfg.soc_low - 1e-5 and s["shortfall_s"] == 0
    assert np.all(sol.result.trajectory["feasible"])
    if cfg.soc_low < 0.3:
        tight = solve_dp(veh, cyc, soc0, config=replace(cfg, soc_low=0.3)).result.summary
        assert s["cost_cny"] <= tight["cost_cny"], (s["cost_cny"], tight["cost_cny"])
    assert s["dp_replay_error_pct"] <= 1.0


def test_dp_not_beaten_by_ecms_on_wider_window(veh):
    """The reported case: from SOC0 0.3 with window [0.25, 0.9] and terminal >= 0.3, the ECMS
    path (min 0.287, end 0.309, 3.21 CNY) is feasible, so DP's replay must not cost more (it was
    3.33 CNY; now about 3.13)."""
    cyc = phev_ems.load_cycle("nedc")
    e = phev_ems.simulate(veh, cyc, get_strategy("ecms"), 0.3).summary
    # The ECMS path is feasible for this DP problem (else the comparison would say nothing).
    assert e["soc_min"] >= 0.25 and e["soc_end"] >= 0.3 and e["shortfall_s"] == 0, e
    dp = solve_dp(veh, cyc, 0.3, config=DPConfig(soc_low=0.25, terminal=">=0.3")).result.summary
    assert dp["cost_cny"] <= e["cost_cny"], (dp["cost_cny"], e["cost_cny"])


@pytest.mark.parametrize("name,soc0", [("wltc", 0.3), ("wltc", 0.8), ("nedc", 0.3), ("nedc", 0.8)])
def test_dp_never_beaten(veh, name, soc0):
    """On 1x WLTC / NEDC, DP's replayed cost <= cdcs, ev-only and randomized rule variants whose
    SOC stays in DP's window (a strategy that leaves the window solves a looser problem; 5e-4 of
    slack, about 4 Wh, covers the first idle seconds of a run started at the bound)."""
    cyc = phev_ems.load_cycle(name)
    dp = solve_dp(veh, cyc, soc0).result.summary
    rng = np.random.default_rng(0)
    rivals = [CDCS(), CDCS(soc_cs=0.31), EVOnly(soc_floor=0.305)]
    for _ in range(6):
        rivals.append(CDCS(soc_cs=float(rng.uniform(0.31, 0.5)), hysteresis=float(rng.uniform(0.01, 0.05)),
                           switch_speed_mps=float(rng.uniform(8, 25)),
                           optimal_torque_nm=float(rng.uniform(20, 115)),
                           charge_gain_w=float(rng.uniform(1e5, 1e6))))
    compared = 0
    for r in rivals:
        s = phev_ems.simulate(veh, cyc, r, soc0).summary
        if s["soc_min"] < 0.3 - 5e-4 or s["shortfall_s"] > 0:
            continue
        compared += 1
        assert dp["cost_cny"] <= s["cost_cny"] + 1e-6, (r, s["cost_cny"], dp["cost_cny"])
    assert compared >= 3


def test_replay_error_small_and_shrinking_bounds_hold(veh):
    cyc = phev_ems.load_cycle("wltc", repeat=3)
    errs = []
    for ns in (61, 241):
        sol = solve_dp(veh, cyc, 0.8, soc_points=ns)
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
                 "--soc-points", "41", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert {"dp_cost_cny", "dp_replay_error_pct", "cost_cny"} <= set(s)
