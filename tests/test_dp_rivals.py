"""DP is never beaten: on every built-in cycle and on generated ones, no rival strategy that
meets the demand in the same SOC window is cheaper than DP on DP's objective (its own file, so
that the test processes share the DP tests evenly)."""

from dataclasses import replace

import numpy as np
import pytest
from conftest import generated_cycle

import phev_ems
from phev_ems.dp import DPConfig, solve_dp
from phev_ems.strategies import CDCS, EVOnly


@pytest.fixture(scope="module")
def veh():
    return phev_ems.load_vehicle()


def _rivals(seed: int):
    rng = np.random.default_rng(seed)
    rivals = ["cdcs", "ecms", "ecms-trip", "ev-only", CDCS(soc_cs=0.31),
              EVOnly(soc_floor=0.305)]
    for _ in range(3):
        rivals.append(CDCS(soc_cs=float(rng.uniform(0.31, 0.5)),
                           hysteresis=float(rng.uniform(0.01, 0.05)),
                           switch_speed_mps=float(rng.uniform(8, 25)),
                           optimal_torque_nm=float(rng.uniform(20, 115)),
                           charge_gain_w=float(rng.uniform(1e5, 1e6))))
    return rivals


def _assert_dp_never_beaten(veh, cyc, soc0, seed=0):
    """DP's replay is no dearer than any rival on the corrected cost (its objective) and the
    paper's DP no dearer on the raw cost; every rival meets the demand in the same window.
    Checked with the grid's self-check at 1 % (the default until stop 40): the default's 0.1 %
    solves the same grids and more and keeps the cheapest replay, so it is never dearer, and
    the coarser DP is the harder test (and the quicker one)."""
    lenient = DPConfig(refine_above_pct=1.0)
    dp_sol = solve_dp(veh, cyc, soc0, config=lenient)
    dp = dp_sol.result.summary
    raw_sol = solve_dp(veh, cyc, soc0, config=replace(lenient, objective="raw"))
    dp_raw = raw_sol.result.summary
    compared = 0
    for r in _rivals(seed):
        s = phev_ems.simulate(veh, cyc, r, soc0).summary
        assert s["soc_min"] >= veh.battery.soc_min - 1e-6, (r, s)
        if s["shortfall_s"] > 0:  # reached the floor where the engine alone cannot cover the
            continue              # demand: it delivered less, not comparable
        compared += 1
        assert dp["cost_corrected_cny"] <= s["cost_corrected_cny"] + 1e-6, (r, s, dp)
        assert dp_raw["cost_cny"] <= s["cost_cny"] + 1e-6, (r, s, dp_raw)
    assert compared >= 5 and dp["shortfall_s"] == 0
    # DP ends at the floor: its raw cost is the paper's DP's, on the same grid (a finer grid's
    # paper DP is up to ~0.2 % cheaper: on 1xWLTC from 0.3, 241 points are 0.18 % above 961).
    n = dp_sol.soc_grid.size
    raw_same_grid = dp_raw if raw_sol.soc_grid.size == n else solve_dp(
        veh, cyc, soc0, config=DPConfig(objective="raw", soc_points=n,
                                        refine_above_pct=None)).result.summary
    assert dp["cost_cny"] <= raw_same_grid["cost_cny"] * 1.002


@pytest.mark.slow
@pytest.mark.parametrize("name", ["wltc", "nedc", "cltc", "udds", "hwfet"])
@pytest.mark.parametrize("soc0", [0.8, 0.3])
def test_dp_never_beaten_on_builtin_cycles(veh, name, soc0):
    _assert_dp_never_beaten(veh, phev_ems.load_cycle(name), soc0)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_dp_never_beaten_on_generated_cycles(veh, seed):
    soc0 = float(np.random.default_rng(seed).uniform(0.3, 0.9))
    _assert_dp_never_beaten(veh, generated_cycle(seed), soc0, seed)
