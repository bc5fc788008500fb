"""The gap to DP by step (phev_ems.dp.gap): DP's advantage of each step of a run splits the run's
gap to DP exactly, is ~0 for DP's own run and >= 0 (up to DP's interpolation) for any other."""

from __future__ import annotations

import numpy as np
import pytest

from phev_ems import load_cycle, simulate
from phev_ems.dp import solve_dp_each
from phev_ems.dp.gap import GAP_PARTS, cost_to_go_of, gap_breakdown, step_advantages_cny
from phev_ems.errors import InputError

SOC0S = (0.8, 0.3)
STEP_TOL_CNY = 0.01
"""How far below 0 one step's advantage may fall: DP's interpolation of its cost-to-go in SOC on
the default 241-point grid. Measured on 1xWLTC: -0.0028 CNY at worst for DP's own replay, and
-0.0063 for ECMS from SOC0 0.3, on a step at SOC 0.3008, inside DP's first SOC cell above the
floor, where the cost-to-go bends most."""


@pytest.fixture(scope="module")
def wltc_dp(veh):
    cyc = load_cycle("wltc")
    return cyc, dict(zip(SOC0S, solve_dp_each(veh, cyc, SOC0S)))


def _gap_pct(summary, sol):
    return 100.0 * (summary["cost_corrected_cny"] / sol.dp_cost_cny - 1.0)


@pytest.mark.parametrize("soc0", SOC0S)
def test_dp_has_no_advantage_over_itself(wltc_dp, soc0):
    _, sols = wltc_dp
    sol = sols[soc0]
    adv = step_advantages_cny(sol, sol.result.trajectory)
    assert adv.shape == (sol.result.trajectory["soc"].shape[0],)
    assert np.isfinite(adv).all()
    assert abs(adv.sum()) / sol.dp_cost_cny < 1e-3      # DP's replay error, ~0.002 %
    assert adv.min() > -STEP_TOL_CNY
    assert np.mean(np.abs(adv) < 1e-3) > 0.99           # DP's action: no cost beyond DP's best


@pytest.mark.parametrize("strategy", ["cdcs", "ecms", "ecms-trip"])
@pytest.mark.parametrize("soc0", SOC0S)
def test_the_steps_split_the_gap_to_dp_exactly(veh, wltc_dp, strategy, soc0):
    cyc, sols = wltc_dp
    sol = sols[soc0]
    run = simulate(veh, cyc, strategy, soc0)
    adv = step_advantages_cny(sol, run.trajectory)
    b = gap_breakdown(sol, run.trajectory)
    assert b["gap_pct"] == pytest.approx(_gap_pct(run.summary, sol), abs=2e-3)
    assert b["gap_pct"] > -0.01                        # never cheaper than DP
    if strategy == "cdcs":
        assert b["gap_pct"] > 1.0                      # a rule is measurably off DP
    assert sum(b[p] for p in GAP_PARTS) == pytest.approx(b["gap_pct"], abs=1e-9)
    assert sum(b["steps"].values()) == adv.shape[0]
    assert b["steps"]["starts"] == run.summary["engine_starts"]
    assert b["steps"]["stops"] in (b["steps"]["starts"], b["steps"]["starts"] - 1)
    assert adv.min() > -STEP_TOL_CNY                   # no step beats DP's best from its state
    # the worker's lean copy gives the same numbers
    assert gap_breakdown(cost_to_go_of(sol), run.trajectory) == b


def test_a_run_of_another_cycle_is_refused(veh, wltc_dp):
    _, sols = wltc_dp
    other = simulate(veh, load_cycle("nedc"), "cdcs", 0.8)
    with pytest.raises(InputError, match="DP of the run's own cycle"):
        step_advantages_cny(sols[0.8], other.trajectory)
