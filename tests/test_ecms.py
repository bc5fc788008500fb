"""ECMS baseline: beats CD-CS, never beats DP on DP's problem, behaves monotonically in lambda0,
picks the minimum of its objective over the common step, rejects bad parameters."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phev_ems
from phev_ems import InputError, simulate
from phev_ems.cli import main
from phev_ems.cycles import cycle_from_arrays, load_cycle
from phev_ems.dp import solve_dp
from phev_ems.powertrain import mechanics, step_cost_cny
from phev_ems.powertrain.controls import control_grid
from phev_ems.simulation import cycle_arrays
from phev_ems.strategies import ECMS, Observation, available, get_strategy


@pytest.fixture(scope="module")
def wltc():
    return phev_ems.load_cycle("wltc")


def obs_of(veh, cycle):
    """Whole-cycle observations as simulate() builds them (soc None)."""
    ca = cycle_arrays(veh, cycle)
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return Observation(jnp.arange(ca.speed_mps.size), f(ca.speed_mps), f(ca.accel_mps2),
                       f(ca.wheel_speed_rad_per_s), f(ca.demand_torque_nm), None, None,
                       ca.dt_s), ca


def test_registered():
    s = get_strategy("ecms")
    assert isinstance(s, ECMS) and s.name == "ecms" and "ecms" in available()
    assert (s.lambda0, s.k_soc, s.soc_target, s.torque_points) == (2.0, 2.0, 0.31, 121)
    # lambda falls to about the tariff (1) at SOC 0.8 and is lambda0 at the target.
    assert float(s.equivalence_factor(0.8)) == pytest.approx(1.02)
    assert float(s.equivalence_factor(0.31)) == pytest.approx(2.0)


@pytest.mark.parametrize("soc0", [0.8, 0.3])
def test_beats_cdcs_within_limits(veh, wltc, limits, soc0):
    """1 x WLTC: cheaper than CD-CS, demand always met, SOC inside [soc_min, 1]."""
    res = simulate(veh, wltc, "ecms", soc0)
    s, cd = res.summary, simulate(veh, wltc, "cdcs", soc0).summary
    assert s["cost_cny"] < cd["cost_cny"] - 0.5, (s["cost_cny"], cd["cost_cny"])
    assert s["shortfall_s"] == 0
    assert np.all(res.trajectory["feasible"])
    assert veh.battery.soc_min <= s["soc_min"] and s["soc_max"] <= 1.0
    if soc0 == 0.3:
        assert abs(s["soc_end"] - ECMS().soc_target) < 0.01  # charge sustaining near soc_target
    limits(res.trajectory, f"ecms {soc0}")


@pytest.mark.parametrize("soc0", [0.8, 0.5])
def test_dp_never_beaten_by_ecms(veh, soc0):
    """1 x NEDC: DP's replayed cost <= ECMS's when ECMS's whole SOC path stays in DP's window
    [0.3, 0.9] and ends at >= 0.3 (as in test_dp.py). From SOC0 0.3 ECMS dips below 0.3 (its
    target is 0.31, the dips are brief) and so solves a looser problem; that case is not compared.
    """
    cyc = phev_ems.load_cycle("nedc")
    e = simulate(veh, cyc, "ecms", soc0).summary
    assert e["soc_min"] >= 0.3 - 5e-4 and e["soc_max"] <= 0.9 and e["soc_end"] >= 0.3
    assert e["shortfall_s"] == 0
    dp = solve_dp(veh, cyc, soc0).result.summary
    assert dp["cost_cny"] <= e["cost_cny"] + 1e-6, (dp["cost_cny"], e["cost_cny"])


def test_larger_lambda0_burns_more_fuel_and_keeps_more_charge(veh, wltc):
    lo = simulate(veh, wltc, ECMS(lambda0=1.8), 0.5).summary
    hi = simulate(veh, wltc, ECMS(lambda0=2.2), 0.5).summary
    assert hi["fuel_l"] > lo["fuel_l"] + 0.1
    assert hi["soc_end"] > lo["soc_end"] + 0.05
    assert lo["shortfall_s"] == hi["shortfall_s"] == 0


def one_step(obs, prep, t, soc):
    """Step ``t``'s observation at ``soc``, with its slice of ``prep``."""
    pick = lambda a: a[t]  # noqa: E731
    return Observation(obs.t[t], obs.speed_mps[t], obs.accel_mps2[t],
                       obs.wheel_speed_rad_per_s[t], obs.demand_torque_nm[t], jnp.float32(soc),
                       jax.tree.map(pick, prep), obs.dt_s)


# Mild and hard acceleration, clutchable speeds (> 54.6 km/h), cruise, braking, standstill, and
# 0 -> 60 km/h in 1 s at the end, which no control can deliver.
SMALL_KMH = [0.0, 8.0, 20.0, 35.0, 50.0, 62.0, 70.0, 70.0, 65.0, 45.0, 20.0, 0.0, 0.0, 60.0, 60.0]


def test_act_is_the_argmin_over_the_common_step(veh):
    """On every step of a short cycle and at SOC 0.3 ... 0.9, the action equals the minimum of
    fuel + lambda electricity + start cost, evaluated control by control with the model's parts
    (mechanics with the regeneration rule, battery), composed here independently of
    powertrain.controls. On the step where nothing is feasible, it is the engine-admissible
    control leaving the least power undelivered (wheel plus battery)."""
    from phev_ems.powertrain import battery, mechanics, regen_allowed
    from phev_ems.powertrain.step import start_cost_cny

    strat = ECMS(burst_reserve_soc=0.0)   # the choice alone: this trip asks for bursts
    cyc = cycle_from_arrays("small", np.arange(len(SMALL_KMH), dtype=float), SMALL_KMH)
    obs, ca = obs_of(veh, cyc)
    prep = jax.jit(strat.prepare, static_argnums=0)(veh, obs)
    torque, clutch = control_grid(veh, strat.torque_points)
    act = jax.jit(strat.act, static_argnums=0)
    impossible = 0
    for t in range(ca.speed_mps.size):
        for soc in (0.3, 0.31, 0.5, 0.8, 0.9):
            _, a = act(veh, strat.init_state(), one_step(obs, prep, t, soc))  # engine off before
            m = mechanics(veh, ca.wheel_speed_rad_per_s[t], ca.demand_torque_nm[t], torque,
                          clutch, regen_allowed(veh, soc))
            b = battery(veh, jnp.float32(soc), m.battery_power_w, ca.dt_s)
            feas = np.asarray(m.engine_ok & (m.shortfall_nm <= 1e-3) & b.ok)
            if feas.any():
                fuel = step_cost_cny(veh, m.fuel_rate_g_per_s, 0.0, ca.dt_s)
                elec = step_cost_cny(veh, 0.0, m.battery_power_w, ca.dt_s)
                start = np.where(np.asarray(m.engine_on), float(start_cost_cny(veh)), 0.0)
                j = np.asarray(fuel + strat.equivalence_factor(soc) * elec) + start
                score = np.where(feas, j, np.inf)
            else:
                impossible += 1
                score = np.asarray(m.shortfall_nm * ca.wheel_speed_rad_per_s[t] + b.shortfall_w)
                score = np.where(np.asarray(m.engine_ok), score, np.inf)
            u = int(np.argmin(score))
            assert np.isfinite(score[u]), (t, soc)
            assert (float(a.engine_torque_nm), float(a.clutch)) == (torque[u], clutch[u]), (t, soc)
    assert impossible >= 5  # the last step, at every SOC


def test_soc0_outside_the_window_is_refused_and_the_floor_is_held(veh):
    """SOC0 below the usable floor is an input error (no strategy is run outside the window);
    from the floor itself ECMS sustains charge without missing the demand."""
    with pytest.raises(phev_ems.InputError, match="usable SOC window"):
        simulate(veh, phev_ems.load_cycle("nedc"), "ecms", 0.15)
    s = simulate(veh, phev_ems.load_cycle("nedc"), "ecms", veh.battery.soc_min).summary
    assert s["shortfall_s"] == 0 and s["soc_min"] >= veh.battery.soc_min - 1e-6


def test_only_battery_power_depends_on_regen(veh, wltc):
    """prepare() keeps one fuel / feasibility table: regen_ok changes only the battery power."""
    _, ca = obs_of(veh, wltc)
    torque, clutch = control_grid(veh, 121)
    w, d = ca.wheel_speed_rad_per_s[:, None], ca.demand_torque_nm[:, None]
    mech = jax.jit(mechanics, static_argnums=0)
    on = mech(veh, w, d, torque[None], clutch[None], jnp.asarray(True))
    off = mech(veh, w, d, torque[None], clutch[None], jnp.asarray(False))
    for k in ("fuel_rate_g_per_s", "engine_ok", "shortfall_nm"):
        assert np.array_equal(np.asarray(getattr(on, k)), np.asarray(getattr(off, k))), k
    assert not np.array_equal(np.asarray(on.battery_power_w), np.asarray(off.battery_power_w))


def test_two_second_cycle(veh, wltc):
    """A 2-s cycle: the strategy gets the cycle's step from the simulator (battery check and SOC
    per step of 2 s), meets the demand and keeps SOC in its window."""
    coarse = cycle_from_arrays("wltc2s", wltc.time_s[::2], wltc.speed_mps[::2] * 3.6)
    assert obs_of(veh, coarse)[0].dt_s == pytest.approx(2.0)
    s = phev_ems.simulate(veh, coarse, "ecms", 0.5).summary
    assert s["shortfall_s"] == 0 and veh.battery.soc_min <= s["soc_min"] <= s["soc_max"] <= 1.0
    one = phev_ems.simulate(veh, wltc, "ecms", 0.5).summary
    assert s["fuel_l"] == pytest.approx(one["fuel_l"], rel=0.35, abs=0.05)


@pytest.mark.parametrize("kwargs, fragment", [
    (dict(lambda0=-0.1), "lambda0"),
    (dict(lambda0=float("nan")), "lambda0"),
    (dict(lambda0="2"), "lambda0"),
    (dict(k_soc=float("inf")), "k_soc"),
    (dict(k_soc=-1.0), "k_soc"),
    (dict(soc_target=0.0), "soc_target"),
    (dict(soc_target=1.0), "soc_target"),
    (dict(soc_target=float("nan")), "soc_target"),
    (dict(torque_points=1), "torque_points"),
    (dict(torque_points=2.5), "torque_points"),
    (dict(burst_reserve_soc=-0.01), "burst_reserve_soc"),
    (dict(burst_reserve_soc=0.5), "burst_reserve_soc"),
    (dict(burst_reserve_soc="0.01"), "burst_reserve_soc"),
])
def test_bad_parameters(kwargs, fragment):
    with pytest.raises(InputError, match=fragment) as exc:
        ECMS(**kwargs)
    assert "\n" not in str(exc.value)


@pytest.mark.parametrize("name", ["ecms", "ecms-trip"])
def test_burst_reserve_holds_charge_after_a_burst(veh, name):
    """Once the trip has asked for a burst (conftest.bursty_cycle's first acceleration), ECMS
    and ECMS-trip keep ~0.01 of SOC above the floor on the cruise that follows (without the rule
    both sustain at the floor itself), so the battery is there for the second burst; before the
    first burst they drive alike, and on a built-in cycle (no burst) the rule changes nothing."""
    from conftest import bursty_cycle

    cyc = bursty_cycle()
    kind = type(get_strategy(name))
    assert kind().burst_reserve_soc == 0.01
    runs = [simulate(veh, cyc, kind(burst_reserve_soc=r), 0.34) for r in (0.0, 0.01)]
    (bare, kept) = (np.asarray(r.trajectory["soc_next"]) for r in runs)
    cruise = slice(60, 645)
    assert np.min(bare[cruise]) < veh.battery.soc_min + 0.002
    assert np.min(kept[cruise]) > veh.battery.soc_min + 0.008
    assert np.array_equal(bare[:15], kept[:15])
    assert runs[1].summary["shortfall_s"] == 0
    nedc = phev_ems.load_cycle("nedc")
    a, b = (simulate(veh, nedc, kind(burst_reserve_soc=r), 0.3).summary for r in (0.0, 0.01))
    assert a["cost_corrected_cny"] == pytest.approx(b["cost_corrected_cny"], rel=1e-9)


def test_cli_simulate_ecms_json(capsys):
    assert main(["simulate", "--strategy", "ecms", "--cycle", "nedc", "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["strategy"] == "ecms" and s["cycle"] == "nedc" and s["shortfall_s"] == 0
    assert np.isfinite(s["cost_cny"]) and s["cost_cny"] > 0


# ----------------------------------------------------------------------------- ecms-trip


def test_ecms_trip_registered_and_rejects_bad_parameters():
    s = get_strategy("ecms-trip")
    assert s.name == "ecms-trip" and "ecms-trip" in available()
    assert (s.lambda0, s.k_soc, s.soc_end, s.min_on_s) == (2.0, 20.0, 0.31, 20.0)
    for kwargs, fragment in ((dict(soc_end=1.0), "soc_end"), (dict(min_on_s=-1.0), "min_on_s"),
                             (dict(k_soc=float("nan")), "k_soc")):
        with pytest.raises(InputError, match=f"ecms-trip: {fragment}"):
            get_strategy("ecms-trip").__class__(**kwargs)


@pytest.fixture(scope="module")
def wltc3():
    return phev_ems.load_cycle("wltc", repeat=3)


def test_ecms_trip_blends_over_the_trip(veh, wltc3):
    """From a full battery ECMS depletes first and then sustains; ECMS-trip follows its SOC
    reference, spending the battery over the whole trip, and reaches about soc_end at the trip's
    end. (It was cheaper than ECMS until ECMS kept a started engine on as well, stop 34: on
    3xWLTC from 0.8 it now costs 19.05 against ECMS's 18.85 CNY; docs/model.md.)"""
    trip = simulate(veh, wltc3, "ecms-trip", 0.8)
    ecms = simulate(veh, wltc3, "ecms", 0.8)
    dist = np.cumsum(np.asarray(trip.trajectory["speed_mps"], float)) * wltc3.dt_s
    soc = np.asarray(trip.trajectory["soc"], float)
    ref = 0.8 - (0.8 - 0.31) * dist / dist[-1]
    assert np.max(np.abs(soc - ref)) < 0.06
    half = np.searchsorted(dist, dist[-1] / 2)
    assert soc[half] > np.asarray(ecms.trajectory["soc"])[half] + 0.1
    assert abs(trip.summary["soc_end"] - 0.31) < 0.03
    assert trip.summary["shortfall_s"] == 0


@pytest.mark.parametrize("name", ["ecms", "ecms-trip"])
def test_ecms_keeps_a_started_engine_on(veh, wltc3, name):
    """min_on_s (20 s for both): a started engine runs >= min_on_s (while it can), so far fewer
    starts than the myopic choice of every step (min_on_s 0) in charge sustaining, at a lower
    cost."""
    kind = type(get_strategy(name))
    s = simulate(veh, wltc3, kind(), 0.3)
    on = np.asarray(s.trajectory["engine_torque_nm"]) > 0
    edges = np.flatnonzero(np.diff(np.r_[0, on.astype(int), 0]))
    runs = (edges[1::2] - edges[::2]) * wltc3.dt_s
    assert np.mean(runs[:-1] >= 20.0) > 0.9
    myopic = simulate(veh, wltc3, kind(min_on_s=0.0), 0.3).summary
    assert s.summary["engine_starts"] < 0.5 * myopic["engine_starts"]
    assert s.summary["cost_corrected_cny"] < myopic["cost_corrected_cny"]


@pytest.mark.parametrize("name", ["ecms", "ecms-trip"])
def test_ecms_cost_does_not_depend_on_the_sampling_rate(veh, name):
    """The same trace sampled at 1 s and at 0.1 s costs the same to within 1 % from the SOC
    floor (measured: 0.1 % for ECMS, 0.6 % for ECMS-trip), where the myopic choice of every step
    (min_on_s 0) chatters: its cost grows by more than a third at 0.1 s (measured: +79 % and
    +54 %, 759 and 536 starts on one WLTC)."""
    wltc = load_cycle("wltc")
    t = np.arange(0.0, wltc.time_s[-1] + 1e-9, 0.1)
    fine = cycle_from_arrays("wltc_10hz", t, np.interp(t, wltc.time_s, wltc.speed_mps) * 3.6)
    kind = type(get_strategy(name))
    for strat, same in ((kind(), True), (kind(min_on_s=0.0), False)):
        a, b = (simulate(veh, c, strat, 0.3).summary for c in (wltc, fine))
        assert a["shortfall_s"] == b["shortfall_s"] == 0
        ratio = b["cost_corrected_cny"] / a["cost_corrected_cny"]
        assert (abs(ratio - 1) < 0.01) if same else ratio > 1.35, (name, strat.min_on_s, ratio)


def test_ecms_trip_is_causal(veh, wltc):
    """Two trips of the same distance with the same first half: the same actions on it (only
    the trip's distance and the trace so far are used, never the future trace)."""
    v = np.asarray(wltc.speed_mps, float) * 3.6
    n = int(np.flatnonzero(v[v.size // 2:] == 0)[0]) + v.size // 2   # a stop near the middle
    assert v[-1] == 0
    t = np.arange(v.size) * wltc.dt_s
    a = cycle_from_arrays("a", t, v)
    b = cycle_from_arrays("b", t, np.r_[v[:n], v[n:][::-1]])
    assert abs(a.distance_m - b.distance_m) < 1e-6 * a.distance_m
    ta = simulate(veh, a, "ecms-trip", 0.6).trajectory
    tb = simulate(veh, b, "ecms-trip", 0.6).trajectory
    for key in ("engine_torque_nm", "clutch", "soc"):
        np.testing.assert_array_equal(np.asarray(ta[key])[:n - 1], np.asarray(tb[key])[:n - 1])
    assert not np.array_equal(np.asarray(ta["engine_torque_nm"]), np.asarray(tb["engine_torque_nm"]))
