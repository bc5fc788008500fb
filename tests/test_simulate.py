"""Full simulations on 3 x WLTC: energy balance, limits, SOC behaviour, replay, summary and output."""

import functools
import json

import numpy as np
import pytest
from conftest import (
    AREA,
    AUX_W,
    CD,
    ELEC_PRICE,
    ETA_B,
    ETA_CHR,
    ETA_EG,
    ETA_T,
    F_ROLL,
    FUEL_DENSITY,
    FUEL_PRICE,
    I_ENGINE,
    LHV,
    MASS,
    Q_C,
    RHO,
    SOC_MIN,
    G,
)
from numpy.testing import assert_allclose

import phev_ems
from phev_ems import SUMMARY_KEYS, ActionSequence, InputError, simulate
from phev_ems.powertrain import MECH_BRAKE, REGEN, SERIES
from phev_ems.simulation import TRAJECTORY_COLUMNS

RUNS = [("cdcs", 0.8), ("cdcs", 0.3), ("ev-only", 0.8), ("ev-only", 0.3)]
PNGS = ("speed_soc.png", "engine_points.png", "motor_points.png")


def wheel_energy_from_cycle(cycle):
    """Wheel energy demand [J] from the speed trace alone: sum of F vmean dt with eq. (2)."""
    v = np.asarray(cycle.speed_mps, float)
    dt = cycle.dt_s
    vm = 0.5 * (v[1:] + v[:-1])
    a = np.diff(v) / dt
    f_roll = np.where(vm > 0, MASS * G * F_ROLL, 0.0)
    f_aero = 0.5 * RHO * CD * AREA * vm ** 2
    e_total = np.sum((MASS * a + f_roll + f_aero) * vm * dt)
    # The inertial part telescopes to the kinetic-energy change, which is 0 over whole cycles.
    ke = 0.5 * MASS * (v[-1] ** 2 - v[0] ** 2)
    e_parts = ke + np.sum(f_roll * vm * dt) + np.sum(f_aero * vm * dt)
    assert_allclose(e_total, e_parts, rtol=1e-9)
    return e_total, ke


def energy_balance(traj, cycle):
    """(inputs, outputs + losses, table of terms) in J, every term from the trajectory."""
    tr = {k: np.asarray(v, float) for k, v in traj.items()}
    dt = cycle.dt_s
    te, we, kc = tr["engine_torque_nm"], tr["engine_speed_rad_per_s"], tr["clutch"]
    p_eng = te * we
    tm, wm = tr["motor_torque_nm"], tr["motor_speed_rad_per_s"]
    p_motor_mech = tm * wm
    terms = dict(
        engine=np.sum(p_eng) * dt,
        battery=np.sum(tr["battery_power_w"]) * dt,
        wheel=wheel_energy_from_cycle(cycle)[0],
        transmission_engine=np.sum(p_eng * (1 - ETA_T) * kc) * dt,
        motor=np.sum(np.abs(tr["motor_power_w"] - p_motor_mech)) * dt,
        engine_generator_gear=np.sum(p_eng * (1 - ETA_EG) * (1 - kc)) * dt,
        generator=np.sum(p_eng * ETA_EG * (1 - kc) - tr["generator_power_w"]) * dt,
        # motor path: eta_t applied in the direction of the power flow
        transmission_motor=np.sum(np.where(p_motor_mech > 0, p_motor_mech * (1 - ETA_T),
                                           -p_motor_mech * (1 / ETA_T - 1))) * dt,
        brake=np.sum(tr["brake_torque_nm"] * tr["wheel_speed_rad_per_s"]) * dt,
        aux=AUX_W * tr["time_s"].size * dt,
    )
    inputs = terms["engine"] + terms["battery"]
    outputs = sum(v for k, v in terms.items() if k not in ("engine", "battery"))
    return inputs, outputs, terms


def test_component_efficiencies_match_packaged_maps(run, ref):
    for strategy, soc0 in (("cdcs", 0.8), ("ev-only", 0.8)):
        tr = {k: np.asarray(v, float) for k, v in run(strategy, soc0).trajectory.items()}
        tm, wm, pm = tr["motor_torque_nm"], tr["motor_speed_rad_per_s"], tr["motor_power_w"]
        p_mech = tm * wm
        act = np.abs(p_mech) > 100.0
        eta = ref.motor_efficiency(wm[act], tm[act])
        expected = np.where(p_mech[act] > 0, p_mech[act] / eta, p_mech[act] * eta)
        assert_allclose(pm[act], expected, rtol=1.5e-2)
        tg, wg, pg = (tr[k] for k in ("generator_torque_nm", "generator_speed_rad_per_s",
                                      "generator_power_w"))
        act = tg * wg > 100.0
        assert act.sum() > 100
        assert_allclose(pg[act], tg[act] * wg[act] * ref.generator_efficiency(wg[act], tg[act]),
                        rtol=2e-3)


@pytest.mark.parametrize("strategy, soc0", RUNS + [("ev-only", 0.9)])
def test_energy_balance(run, wltc3, ref, strategy, soc0):
    res = run(strategy, soc0)
    tr = res.trajectory
    assert np.all(tr["shortfall_nm"] <= 1e-3)  # otherwise the cycle demand was not all delivered
    e_in, e_out, terms = energy_balance(tr, wltc3)
    total_in = terms["engine"] + max(terms["battery"], 0.0)
    assert e_in > 0
    assert abs(e_in - e_out) <= 1e-3 * total_in, (e_in - e_out, terms)
    # every loss term is a loss
    for k in ("transmission_engine", "motor", "engine_generator_gear", "generator",
              "transmission_motor", "brake"):
        assert terms[k] >= -1e-6 * total_in, k
    # Same balance with the motor and generator losses taken from the packaged maps instead of
    # the trajectory's electric powers.
    tr64 = {k: np.asarray(v, float) for k, v in tr.items()}
    p_m = tr64["motor_torque_nm"] * tr64["motor_speed_rad_per_s"]
    eta_m = ref.motor_efficiency(tr64["motor_speed_rad_per_s"], tr64["motor_torque_nm"])
    loss_m = np.sum(np.where(p_m > 0, p_m / eta_m - p_m, -p_m * (1 - eta_m))) * wltc3.dt_s
    p_g = tr64["generator_torque_nm"] * tr64["generator_speed_rad_per_s"]
    eta_g = ref.generator_efficiency(tr64["generator_speed_rad_per_s"],
                                     tr64["generator_torque_nm"])
    loss_g = np.sum(p_g * (1 - eta_g)) * wltc3.dt_s
    e_out_ref = e_out - terms["motor"] - terms["generator"] + loss_m + loss_g
    assert abs(e_in - e_out_ref) <= 1e-3 * total_in, (e_in - e_out_ref, terms, loss_m, loss_g)
    # kinetic energy change of the whole cycle is 0, and the wheel work is positive
    assert wheel_energy_from_cycle(wltc3)[1] == 0.0
    assert terms["wheel"] > 0


def test_energy_balance_sees_mechanical_braking_at_high_soc(veh):
    from phev_ems.cycles import cycle_from_arrays

    # Braking from 80 km/h to rest and going again, started at the top of the window.
    speed = np.concatenate([np.linspace(80, 0, 21), np.linspace(0, 60, 16)[1:],
                            np.linspace(60, 0, 16)[1:]])
    cyc = cycle_from_arrays("brake", np.arange(speed.size, dtype=float), speed)
    tr = simulate(veh, cyc, "ev-only", 0.9).trajectory
    high = tr["soc"] >= 0.9
    braking = tr["demand_torque_nm"] < 0
    assert np.any(high & braking)
    # Regeneration is cut at SOC >= soc_max: the mechanical brake takes all of it.
    assert np.all(tr["motor_torque_nm"][high & braking] >= 0)
    assert np.all(tr["mode"][high & braking] == MECH_BRAKE)
    assert_allclose(tr["brake_torque_nm"][high & braking], -tr["demand_torque_nm"][high & braking],
                    rtol=1e-5)
    assert np.any(tr["mode"][~high & braking] == REGEN)


@pytest.mark.parametrize("strategy, soc0", [("cdcs", 0.8), ("ev-only", 0.8), ("cdcs", 0.3)])
def test_fuel_energy_times_map_efficiency_is_engine_work(run, ref, strategy, soc0):
    tr = run(strategy, soc0).trajectory
    on = tr["engine_torque_nm"] > 0
    assert on.sum() > 100
    te = tr["engine_torque_nm"][on].astype(float)
    we = tr["engine_speed_rad_per_s"][on].astype(float)
    fuel_power = tr["fuel_rate_g_per_s"][on].astype(float) * LHV / 1000.0
    eta = ref.engine_efficiency(we, te)
    assert np.all((eta > 0.0) & (eta <= 0.43 + 1e-9))
    assert_allclose(fuel_power * eta, te * we, rtol=1e-2)
    assert_allclose(np.sum(fuel_power * eta), np.sum(te * we), rtol=2e-3)


@pytest.mark.parametrize("strategy, soc0", RUNS)
def test_trajectory_within_limits_and_feasible(run, limits, strategy, soc0):
    res = run(strategy, soc0)
    tr = res.trajectory
    limits(tr, f"{strategy} from {soc0}")
    # Every request is feasible, or was projected onto an action that meets the demand.
    ok = tr["feasible"].astype(bool) | tr["projected"].astype(bool)
    assert np.all(ok), np.flatnonzero(~ok)[:10]
    assert np.all(tr["shortfall_nm"] == 0.0)
    assert res.summary["shortfall_s"] == 0.0
    assert np.all(tr["current_a"] <= 300.0) and np.all(tr["current_a"] >= -200.0)
    assert np.all(tr["soc_next"] >= SOC_MIN)


@pytest.mark.parametrize("strategy, soc0", RUNS)
def test_soc_bookkeeping(run, strategy, soc0):
    tr = run(strategy, soc0).trajectory
    soc = np.asarray(tr["soc"], float)
    nxt = np.asarray(tr["soc_next"], float)
    assert np.all((soc > 0) & (soc < 1)) and np.all((nxt > 0) & (nxt < 1))
    assert_allclose(soc[0], soc0, atol=1e-7)
    assert_allclose(soc[1:], nxt[:-1], atol=1e-6)
    # Coulomb counting: the SOC change is the integrated current over the capacity.
    assert_allclose(soc0 - nxt[-1], np.sum(tr["current_a"].astype(float)) / Q_C, atol=2e-5)
    # Discharge current exceeds the lossless P/Voc (internal resistance losses).
    p, i, voc = (tr[k].astype(float) for k in ("battery_power_w", "current_a", "ocv_v"))
    assert np.all(i * voc >= p - 1e-2 * np.abs(p) - 1e-3)


def test_cdcs_depletes_then_sustains(run):
    res = run("cdcs", 0.8)
    s, soc = res.summary, res.trajectory["soc"]
    # CS is entered at the floor + 0.02 = 0.32 and left above 0.34.
    assert 0.30 <= s["soc_end"] <= 0.36
    assert s["soc_min"] >= SOC_MIN - 1e-6
    n = soc.size
    last = soc[2 * n // 3:]
    assert last.min() >= SOC_MIN - 1e-6 and last.max() <= 0.40
    # Charge depleting first: the SOC falls to 0.32 before the engine has to sustain it.
    k_cs = int(np.argmax(soc <= 0.32))
    assert 0 < k_cs < n
    assert soc[:k_cs].min() > 0.32
    assert s["fuel_l"] > 0 and s["electricity_kwh"] > 0.4 * 8.32 * 0.9


def test_cdcs_rules(run, veh):
    tr = run("cdcs", 0.8).trajectory
    req, kc = tr["engine_torque_request_nm"], tr["clutch"]
    v = tr["speed_mps"]
    # The clutch closes only at >= 60 km/h and inside the engine's speed window.
    assert np.all(v[kc > 0.5] >= 60 / 3.6 - 1e-6)
    w_e = tr["wheel_speed_rad_per_s"][kc > 0.5] * I_ENGINE
    assert np.all(w_e >= veh.engine.min_engage_speed_rad_per_s * (1 - 1e-6))
    # Never the engine when braking or at standstill.
    assert np.all(req[(tr["demand_torque_nm"] <= 0) | (v <= 0)] == 0.0)
    # Charge depleting well above the CS band: EV below the engine's optimal torque.
    cd = tr["soc"] > 0.35
    t_shaft = tr["demand_torque_nm"] / (I_ENGINE * ETA_T)
    assert np.all(req[cd & (t_shaft < veh.engine.best_efficiency_torque_nm - 1e-3)] == 0.0)
    # In CS below 0.32 the engine runs on every driving step.
    tr3 = run("cdcs", 0.3).trajectory
    cs = tr3["soc"] <= 0.32
    driving = (tr3["demand_torque_nm"] > 0) & (tr3["speed_mps"] > 0)
    assert np.all(tr3["engine_torque_nm"][cs & driving] > 0)


def test_ev_only_uses_no_fuel_above_floor(run):
    res = run("ev-only", 0.8)
    tr = res.trajectory
    above = tr["soc"] > SOC_MIN + 0.03
    assert above.sum() > 1000
    assert np.all(tr["fuel_rate_g_per_s"][above] == 0.0)
    assert np.all(tr["engine_torque_nm"][above] == 0.0)
    assert np.all(tr["clutch"] == 0.0)
    # Below the floor it runs the engine in series and never crosses soc_min.
    assert np.any(tr["mode"] == SERIES)
    assert res.summary["soc_min"] >= SOC_MIN
    assert res.summary["soc_end"] < SOC_MIN + 0.05


def test_replay_reproduces_cdcs(run, veh, wltc3):
    ref_res = run("cdcs", 0.8)
    tr = ref_res.trajectory
    seq = ActionSequence.from_arrays(tr["engine_torque_request_nm"], tr["clutch"])
    rep = simulate(veh, wltc3, seq, 0.8)
    assert rep.summary["strategy"] == "replay"
    assert_allclose(rep.summary["cost_cny"], ref_res.summary["cost_cny"], rtol=1e-6)
    assert_allclose(rep.trajectory["soc"], tr["soc"], atol=1e-6)
    assert_allclose(rep.summary["fuel_l"], ref_res.summary["fuel_l"], rtol=1e-6)


def test_batch_rollout_equals_single_rollouts(veh):
    """The batched simulation (one step over all vehicles, its correction only where one of them
    needs it) gives each vehicle the numbers of its own rollout, including the projected steps
    near the SOC floor on a motorway cycle."""
    from phev_ems.simulation import _rollout_jit, batch_rollout, cycle_arrays

    ca = cycle_arrays(veh, phev_ems.load_cycle("hwfet", repeat=2))
    arrays = [np.asarray(a, np.float32) for a in
              (ca.speed_mps, ca.accel_mps2, ca.wheel_speed_rad_per_s, ca.demand_torque_nm)]
    socs = np.array([0.3, 0.5, 0.8], np.float32)
    cdcs = phev_ems.get_strategy("cdcs")
    batch = batch_rollout(veh, cdcs, *arrays, socs, ca.dt_s)
    projected = 0
    for i, soc0 in enumerate(socs):
        one = _rollout_jit(veh, cdcs, *arrays, soc0, ca.dt_s)
        for key in ("cost_cny", "soc", "fuel_rate_g_per_s", "engine_torque_nm", "clutch"):
            assert_allclose(np.asarray(batch[key][i]), np.asarray(one[key]), rtol=1e-5,
                            atol=1e-6, err_msg=key)
        assert np.array_equal(np.asarray(batch["projected"][i]), np.asarray(one["projected"]))
        projected += int(np.sum(one["projected"]))
    assert projected > 0    # the correction was exercised


def test_replay_input_checks():
    with pytest.raises(InputError):
        ActionSequence.from_arrays(np.zeros(3), np.zeros(4))
    with pytest.raises(InputError):
        ActionSequence.from_arrays(np.array([0.0, np.nan]), np.zeros(2))


def test_summary_keys_and_consistency(run, wltc3):
    res = run("cdcs", 0.8)
    s, tr = res.summary, res.trajectory
    assert set(s) == set(SUMMARY_KEYS)
    assert set(tr) == set(TRAJECTORY_COLUMNS)
    assert all(np.asarray(v).shape == (5400,) for v in tr.values())
    assert s["strategy"] == "cdcs" and s["cycle"] == "wltc" and s["repeat"] == 3
    assert_allclose(s["distance_km"], 3 * 23.266, atol=0.01)
    starts = int(np.sum(tr["engine_start"]))
    assert starts == s["engine_starts"] > 0
    fuel_g = np.sum(tr["fuel_rate_g_per_s"].astype(float)) + starts * 1.0   # 1 g per start
    fuel_l = fuel_g / 1000 / FUEL_DENSITY
    assert_allclose(s["fuel_l"], fuel_l, rtol=1e-9)
    assert_allclose(s["fuel_l_per_100km"], fuel_l / s["distance_km"] * 100, rtol=1e-9)
    e_kwh = np.sum(tr["battery_power_w"].astype(float)) / 3.6e6
    assert_allclose(s["electricity_kwh"], e_kwh, rtol=1e-9)
    # Cost, eq. (26), from the totals.
    assert_allclose(s["cost_cny"], FUEL_PRICE * fuel_l + ELEC_PRICE * e_kwh / (ETA_B * ETA_CHR),
                    rtol=1e-5)
    on = tr["engine_torque_nm"] > 0
    assert s["engine_starts"] == int(np.sum(on[1:] & ~on[:-1]) + on[0])
    assert_allclose(s["engine_on_pct"], 100 * on.mean(), rtol=1e-12)
    assert_allclose(s["clutch_engaged_pct"], 100 * np.mean(tr["clutch"] > 0.5), rtol=1e-12)
    assert_allclose(s["soc_end"], tr["soc_next"][-1], atol=1e-7)
    assert s["soc_min"] <= s["soc_end"] <= s["soc_max"]
    assert s["wall_s"] >= 0
    json.dumps(s)  # plain JSON types


def test_write_outputs(run, tmp_path):
    res = run("cdcs", 0.8)
    out = res.write(tmp_path / "out")
    summary = json.loads((out / "summary.json").read_text())
    assert summary == pytest.approx(res.summary)
    lines = (out / "trajectory.csv").read_text().splitlines()
    assert lines[0].split(",") == list(TRAJECTORY_COLUMNS)
    assert len(lines) == 1 + 5400
    data = np.loadtxt(out / "trajectory.csv", delimiter=",", skiprows=1)
    col = {c: i for i, c in enumerate(TRAJECTORY_COLUMNS)}
    assert_allclose(data[:, col["soc"]], res.trajectory["soc"], rtol=1e-5)
    assert_allclose(data[:, col["engine_torque_nm"]], res.trajectory["engine_torque_nm"],
                    rtol=1e-5, atol=1e-4)
    for name in PNGS:
        raw = (out / name).read_bytes()
        assert raw[:8] == b"\x89PNG\r\n\x1a\n", name
        assert len(raw) > 10_000, name
    assert not list(out.glob("*.tmp"))


def test_write_without_plots(run, tmp_path):
    out = run("ev-only", 0.8).write(tmp_path / "np", plots=False)
    assert (out / "summary.json").is_file() and (out / "trajectory.csv").is_file()
    assert not list(out.glob("*.png"))


@pytest.mark.parametrize("soc0", [1.2, 0.0, 1.0, -0.1, float("nan"), "abc", None])
def test_simulate_rejects_bad_soc0(veh, wltc3, soc0):
    with pytest.raises(InputError, match="soc0"):
        simulate(veh, wltc3, "cdcs", soc0)


def test_python_api_bad_inputs(veh, wltc3):
    with pytest.raises(InputError, match="unknown cycle"):
        phev_ems.load_cycle("nope")
    with pytest.raises(InputError, match="not found"):
        phev_ems.load_vehicle("missing.toml")
    with pytest.raises(InputError, match="unknown strategy 'warp'"):
        simulate(veh, wltc3, "warp", 0.5)
    assert phev_ems.get_strategy("CDCS").name == "cdcs"


def test_blocks_and_padding_change_no_number(veh):
    """simulate() runs a cycle padded with standstill to whole blocks of steps, the loop one
    block per call (its state carried over), and cuts the padding off: every trajectory column
    is that of one scan over the unpadded cycle to the bit (the trip's distance too, which
    ecms-trip and a trip policy see), and a cycle of another length compiles no new loop."""
    import jax

    from phev_ems import simulation as S
    from phev_ems.cycles import cycle_from_arrays
    from phev_ems.powertrain import join_start_fuel, split_start_fuel
    from phev_ems.rl import pdqn_td3 as A
    from phev_ems.rl.policy import PolicyStrategy

    cfg = A.configure(A.Config(), observation="trip")
    ag = A.init_agent(cfg, jax.random.PRNGKey(3))
    pol = PolicyStrategy(ag.actor, A.first_critic(ag.critics), observation="trip",
                         charge_band=0.01)
    udds = phev_ems.load_cycle("udds", 2)
    part = cycle_from_arrays("udds1300", udds.time_s[:1301], udds.speed_mps[:1301] * 3.6)
    assert S.padded_length(1300) == 2048 == 2 * S.LENGTH_BUCKET   # two blocks, padded
    assert S.padded_length(700) == 1024 and S.padded_length(1024) == 1024

    @functools.partial(jax.jit, static_argnums=0)
    def one_scan(base, start_fuel_g, strat, *arrays):      # the whole cycle, unpadded
        return S.rollout(join_start_fuel(base, start_fuel_g), strat, *arrays)

    ca = S.cycle_arrays(veh, part)
    base, start_fuel_g = split_start_fuel(veh)
    for strat in (phev_ems.get_strategy("ecms-trip"), pol):
        blocks = simulate(veh, part, strat, 0.32)
        plain = jax.device_get(one_scan(base, np.float32(start_fuel_g), strat, ca.speed_mps,
                                        ca.accel_mps2, ca.wheel_speed_rad_per_s,
                                        ca.demand_torque_nm, 0.32, ca.dt_s))
        for key in plain:
            assert np.array_equal(blocks.trajectory[key], plain[key]), key
        assert blocks.trajectory["soc"].shape == (1300,)
        on = blocks.trajectory["engine_torque_nm"] > 0
        assert on[:1024].any() and on[1024:].any()   # the engine runs in both blocks
    seq = ActionSequence.from_arrays(blocks.trajectory["engine_torque_request_nm"],
                                     blocks.trajectory["clutch"])
    assert simulate(veh, part, seq, 0.32).summary["cost_cny"] == blocks.summary["cost_cny"]
    # 1 x NEDC (1,180 steps) after the 1,300 steps: no new loop, nor for 3 x WLTC (5,400).
    loops = S.loop_compiled._cache_size()
    for cyc in (phev_ems.load_cycle("nedc"), phev_ems.load_cycle("wltc", 3)):
        simulate(veh, cyc, pol, 0.8)
    assert S.loop_compiled._cache_size() == loops
    with pytest.raises(InputError, match="has 3 steps, the cycle 1300"):
        simulate(veh, part, ActionSequence.from_arrays(np.zeros(3), np.zeros(3)), 0.8)


def test_aggressive_trips_followed_where_the_rule_keeps_charge(veh):
    """Synthetic trips with accelerations of 2.15-3.2 m/s^2 up to 130 km/h
    (docs/results/aggressive.md): CD-CS, which keeps charge above its floor, follows every trip
    from SOC0 0.3 but smooth7, where DP has no feasible solution either (a hard acceleration
    soon after a start at the floor: 5 s missed); ECMS-trip follows every one from SOC0 0.8."""
    from phev_ems.cycles import smooth_trip

    for seed in range(1, 9):
        cyc = smooth_trip(seed)
        cdcs = simulate(veh, cyc, "cdcs", 0.3).summary["shortfall_s"]
        assert (cdcs > 0) == (seed == 7), (seed, cdcs)
        assert simulate(veh, cyc, "ecms-trip", 0.8).summary["shortfall_s"] == 0.0, seed
