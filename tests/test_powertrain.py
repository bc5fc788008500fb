"""The common powertrain step: limits, projections, balances and battery, by property tests.

Every property test draws a whole batch of operating points per example and evaluates them with one
jitted call of fixed shape (one compile per function), so that hypothesis stays fast.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import (
    AUX_W,
    ELEC_PRICE,
    ENGINE_MAX_SPEED,
    ENGINE_MIN_ENGAGE,
    ETA_B,
    ETA_CHR,
    ETA_EG,
    ETA_T,
    FUEL_DENSITY,
    FUEL_PRICE,
    I_CHG_MAX,
    I_DIS_MAX,
    I_ENGINE,
    I_GEN,
    I_MOTOR,
    Q_C,
    SOC_MAX,
    SOC_MIN,
)
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from numpy.testing import assert_allclose

from phev_ems.powertrain import (
    ENGINE_DIRECT,
    EV,
    MECH_BRAKE,
    PARALLEL,
    REGEN,
    SERIES,
    battery,
    mechanics,
    step,
    step_cost_cny,
)

N = 64  # operating points per hypothesis example
DT = 1.0
PROPS = settings(max_examples=60, deadline=None, derandomize=True,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def batch(lo, hi):
    lo, hi = float(np.float32(lo)), float(np.float32(hi))
    return hnp.arrays(np.float32, N, elements=st.floats(lo, hi, allow_nan=False, width=32))


clutches = hnp.arrays(np.float32, N, elements=st.sampled_from([0.0, 1.0]))


@pytest.fixture(scope="module")
def jstep(veh):
    return jax.jit(lambda soc, w, td, te, kc: step(veh, soc, w, td, te, kc, DT))


@pytest.fixture(scope="module")
def jbattery(veh):
    return jax.jit(lambda soc, p: battery(veh, soc, p, DT))


def as_dict(out):
    m, b = out.mech, out.batt
    d = {k: np.asarray(v) for k, v in m._asdict().items()}
    d["battery_power_w"] = np.asarray(b.power_w)
    d["current_a"] = np.asarray(b.current_a)
    d["ocv_v"] = np.asarray(b.ocv_v)
    d["soc_next"] = np.asarray(b.soc_next)
    d["batt_ok"] = np.asarray(b.ok)
    d["cost_cny"] = np.asarray(out.cost_cny)
    d["feasible"] = np.asarray(out.feasible)
    d["requested_battery_power_w"] = np.asarray(m.battery_power_w)
    d["projected"] = np.asarray(out.projected)
    return d


def wheel_balance_residual(d, demand):
    """demand = engine at the wheel + motor at the wheel - brake + shortfall  [N m]."""
    te, kc, tm = d["engine_torque_nm"], d["clutch"], d["motor_torque_nm"]
    t_engine = te * I_ENGINE * ETA_T * kc
    t_motor = np.where(tm > 0, tm * I_MOTOR * ETA_T, tm * I_MOTOR / ETA_T)
    return t_engine + t_motor - d["brake_torque_nm"] + d["shortfall_nm"] - demand


# --------------------------------------------------------------------------- property tests


@PROPS
@given(soc=batch(0.35, 0.85), w=batch(0.0, 200.0), td=batch(-4000.0, 4000.0),
       te=batch(0.0, 150.0), kc=clutches)
def test_no_limit_exceeded_for_random_actions(jstep, limits, ref, soc, w, td, te, kc):
    d = as_dict(jstep(soc, w, td, te, kc))
    limits(d, "random action")

    # Applied torque is the request projected into [0, limit]; infeasible requests are flagged.
    # (Requests that cannot meet the demand are replaced by the step: checked elsewhere.)
    keep = ~d["projected"]
    d = {k: v[keep] for k, v in d.items()}
    w, te, kc = w[keep], te[keep], kc[keep]
    t_app = d["engine_torque_nm"]
    assert np.all(t_app <= te + 1e-4)
    projected = te > t_app + 1e-2
    assert not np.any(projected & d["engine_ok"])
    # Clutched: the engine turns with the wheels; outside [1200, 6000] rpm it cannot run.
    w_coupled = w * I_ENGINE
    cl = kc > 0.5
    # (atol: XLA flushes subnormal speeds such as 1e-45 rad/s to zero)
    assert_allclose(d["engine_speed_rad_per_s"][cl], w_coupled[cl], rtol=1e-5, atol=1e-30)
    outside = cl & ((w_coupled < ENGINE_MIN_ENGAGE * (1 - 1e-5))
                    | (w_coupled > ENGINE_MAX_SPEED * (1 + 1e-5)))
    assert np.all(t_app[outside] == 0.0)
    assert not np.any(d["engine_ok"][outside])
    inside = cl & (w_coupled > ENGINE_MIN_ENGAGE * 1.001) & (w_coupled < ENGINE_MAX_SPEED * 0.999)
    # Inside the window, a request below WOT is applied as is.
    below = inside & (te < ref.wot_nm(w_coupled) - 0.5)
    assert_allclose(t_app[below], te[below], rtol=1e-5, atol=1e-4)
    # Open clutch and engine on: the generator turns at i_g w_e with T_g = T_e eta_eg / i_g.
    ser = ~cl & (t_app > 0)
    assert_allclose(d["generator_speed_rad_per_s"][ser], I_GEN * d["engine_speed_rad_per_s"][ser],
                    rtol=1e-5)
    assert_allclose(d["generator_torque_nm"][ser], t_app[ser] * ETA_EG / I_GEN, rtol=1e-5, atol=1e-6)
    assert np.all(d["generator_torque_nm"][cl] == 0.0)
    assert np.all(d["generator_speed_rad_per_s"][t_app == 0] == 0.0)


@PROPS
@given(soc=batch(0.35, 0.85), w=batch(0.0, 170.0), td=batch(-4000.0, 4000.0),
       te=batch(0.0, 150.0), kc=clutches)
def test_wheel_torque_and_power_balance(jstep, soc, w, td, te, kc):
    d = as_dict(jstep(soc, w, td, te, kc))
    assert_allclose(wheel_balance_residual(d, td), 0.0, atol=0.05)
    # Brake only while the motor path receives negative torque; shortfall only while driving.
    tm = d["motor_torque_nm"]
    assert np.all(d["brake_torque_nm"][tm > 0] == 0.0)
    assert np.all(d["shortfall_nm"][tm < 0] == 0.0)
    # Electrical power of the motor: above its mechanical power (motoring) / below (generating).
    p_mech = tm * d["motor_speed_rad_per_s"]
    p_el = d["motor_power_w"]
    assert np.all(p_el >= p_mech - 1e-2)
    assert np.all(np.abs(p_el) <= np.abs(p_mech) / 0.5 + 1e-2)  # efficiency clipped >= 0.5
    # Generator output below its mechanical input.
    p_gm = d["generator_torque_nm"] * d["generator_speed_rad_per_s"]
    assert np.all(d["generator_power_w"] <= p_gm + 1e-2)
    assert np.all(d["generator_power_w"] >= 0.5 * p_gm - 1e-2)
    # Battery terminal power: motor + auxiliaries - generator.
    assert_allclose(d["requested_battery_power_w"], p_el + AUX_W - d["generator_power_w"],
                    rtol=1e-5, atol=1e-2)


@PROPS
@given(soc=batch(0.35, 0.85), w=batch(0.0, 200.0), td=batch(-6000.0, 0.0),
       te=batch(0.0, 150.0), kc=clutches)
def test_regeneration_within_motor_envelope(jstep, ref, veh, soc, w, td, te, kc):
    d = as_dict(jstep(soc, w, td, te, kc))
    keep = ~d["projected"]
    d = {k: v[keep] for k, v in d.items()}
    td, kc = td[keep], kc[keep]
    tm, wm = d["motor_torque_nm"], d["motor_speed_rad_per_s"]
    env = ref.motor_envelope_nm(wm)
    assert np.all(tm >= -env - 0.5)
    # Regeneration absorbs what it can; the mechanical brake takes only the rest.
    t_mb = td - d["engine_torque_nm"] * I_ENGINE * ETA_T * kc
    regen = t_mb <= 0
    need = -t_mb[regen] * ETA_T / I_MOTOR   # motor torque that would absorb it all
    absorbed = -tm[regen]
    assert np.all(absorbed <= need + 1e-3)
    # Less than both only where the battery's charge-current limit binds: the model caps the
    # motor's electric output at 200 A x 320 V + aux - generator output, computed with the map's
    # best efficiency (conservative), and never lets the battery clip.
    short = absorbed < np.minimum(need, env[regen] - 0.5) - 1e-3
    eta_max = float(np.max(np.asarray(veh.motor.efficiency.values)))
    room = 200.0 * 320.0 + 300.0 - np.asarray(d["generator_power_w"])[regen][short]
    wm_r = np.asarray(wm)[regen][short]
    assert_allclose(absorbed[short] * wm_r * eta_max, room, rtol=2e-3)
    assert np.all(np.asarray(d["current_a"])[regen] >= -200.0 * (1 + 1e-6))
    assert np.all(d["brake_torque_nm"] >= -1e-3)


@PROPS
@given(soc=batch(0.9, 0.99), w=batch(1.0, 150.0), td=batch(-4000.0, -1.0))
def test_no_regeneration_at_or_above_soc_max(jstep, soc, w, td):
    zeros = np.zeros(N)
    d = as_dict(jstep(soc, w, td, zeros, zeros))
    assert np.all(d["motor_torque_nm"] >= 0.0)
    assert_allclose(d["brake_torque_nm"], -td, rtol=1e-5)
    assert np.all(d["mode"] == MECH_BRAKE)
    assert np.all(d["requested_battery_power_w"] >= AUX_W - 1e-3)


@PROPS
@given(soc=batch(0.0, 1.0), w=batch(0.0, 1e4), td=batch(-1e7, 1e7), te=batch(-1e3, 1e4),
       kc=clutches)
def test_absurd_requests_stay_finite(jstep, limits, soc, w, td, te, kc):
    d = as_dict(jstep(soc, w, td, te, kc))
    for k, v in d.items():
        assert np.all(np.isfinite(np.asarray(v, float))), k
    limits(d, "absurd request")
    assert not np.any(d["engine_ok"][te < 0])
    assert not np.any(d["feasible"][(td > 0) & (d["shortfall_nm"] > 1e-3)])


@PROPS
@given(soc=batch(0.0, 1.0), p=batch(-1e12, 1e12))
def test_battery_finite_and_consistent(jbattery, ref, soc, p):
    b = jbattery(soc, p)
    nxt, cur, voc, pw, ok, short = (np.asarray(x, float) for x in b)
    ok = ok.astype(bool)
    for x in (cur, voc, pw, nxt, short):
        assert np.all(np.isfinite(x))
    # Requests beyond the limits are projected: the current never leaves its limits, SOC never
    # leaves [min(soc, soc_min), max(soc, soc_max)], and the undelivered power is reported.
    assert np.all(cur <= I_DIS_MAX * (1 + 1e-6)) and np.all(cur >= -I_CHG_MAX * (1 + 1e-6))
    assert np.all(nxt >= np.minimum(soc, SOC_MIN) - 1e-6)
    assert np.all(nxt <= np.maximum(soc, SOC_MAX) + 1e-6)
    assert_allclose(short, p - pw, rtol=1e-5, atol=1.0)
    assert np.all(short[ok] == 0.0)
    r = ref.resistance_ohm(soc, p)
    p_peak = ref.ocv_v(soc) ** 2 / (4 * r)
    # The delivered power never exceeds the peak; beyond it the step is flagged.
    assert np.all(pw <= p_peak * (1 + 1e-3))
    assert not np.any(ok & (p > p_peak * (1 + 1e-3)))
    # Rint: P = Voc I - R I^2 for the delivered power; SOC falls by I dt / Q.
    assert_allclose(voc * cur - r * cur ** 2, pw, rtol=2e-3, atol=1.0)
    assert_allclose(nxt, soc - cur * DT / Q_C, atol=1e-6)
    within = (cur <= I_DIS_MAX) & (cur >= -I_CHG_MAX) & (nxt >= SOC_MIN) & (nxt <= SOC_MAX)
    assert not np.any(ok & ~within)


@PROPS
@given(soc=batch(0.35, 0.85), p=batch(-60e3, 80e3))
def test_battery_in_normal_range(jbattery, ref, soc, p):
    nxt, cur, voc, pw, ok, _ = (np.asarray(x, float) for x in jbattery(soc, p))
    ok = ok.astype(bool)
    assert_allclose(voc, ref.ocv_v(soc), atol=0.05)
    assert_allclose(pw, p, rtol=1e-6, atol=1e-2)
    # Discharging draws more charge than the lossless P / Voc, charging stores less.
    assert np.all(cur >= p / voc - 1e-4)
    big = np.abs(p) > 1.0
    assert np.all(np.sign(cur[big]) == np.sign(p[big]))
    # 80 kW and 60 kW stay inside 300 A / 200 A in this SOC range.
    assert np.all(ok)


def test_battery_limits_flagged(jbattery):
    soc = np.array([0.5, 0.5, 0.5, SOC_MIN + 1e-4, 0.5], np.float32)
    p = np.array([95e3, -80e3, 3e5, 5e4, 1e3], np.float32)
    nxt, cur, voc, pw, ok, short = (np.asarray(x) for x in jbattery(soc, p))
    # Over the discharge / charge current limit: projected onto the limit and flagged.
    assert_allclose(cur[:2], [I_DIS_MAX, -I_CHG_MAX], rtol=1e-6)
    assert not ok[0] and short[0] > 0
    assert not ok[1] and short[1] < 0
    assert not ok[2] and pw[2] < 3e5 and short[2] > 0   # beyond V^2/4R: clipped and flagged
    assert_allclose(nxt[3], SOC_MIN, atol=1e-6)         # stops at the SOC floor
    assert not ok[3] and short[3] > 0
    assert ok[4] and short[4] == 0


@pytest.fixture(scope="module")
def jstep_scalar(veh):
    return jax.jit(lambda soc, w, td, te, kc: step(veh, jnp.float32(soc), jnp.float32(w),
                                                   jnp.float32(td), jnp.float32(te),
                                                   jnp.float32(kc), DT))


def f32(lo, hi):
    return st.floats(float(np.float32(lo)), float(np.float32(hi)), width=32)


@settings(max_examples=150, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(soc=f32(0.35, 0.85), w=f32(0.0, 200.0), td=f32(-4000.0, 4000.0), te=f32(0.0, 150.0),
       kc=st.sampled_from([0.0, 1.0]))
def test_scalar_step_within_limits(jstep_scalar, limits, soc, w, td, te, kc):
    """Scalar inputs (as inside the simulation scan) obey the same limits and balance."""
    out = jstep_scalar(soc, w, td, te, kc)
    d = {k: np.atleast_1d(v) for k, v in as_dict(out).items()}
    limits(d, f"scalar step soc={soc} w={w} td={td} te={te} kc={kc}")
    assert_allclose(wheel_balance_residual(d, np.float32(td)), 0.0, atol=0.05)
    if not d["projected"][0]:
        assert d["engine_torque_nm"][0] <= te + 1e-4
    else:  # replaced because it could not meet the demand: the replacement misses less
        assert d["shortfall_nm"][0] <= float(td) + 1e-3


# --------------------------------------------------------------------------- fixed cases


def test_ev_drive_point(jstep, veh):
    # 50 km/h, 400 N m wheel demand, EV: the motor alone, no fuel, no brake.
    v = 50 / 3.6
    w = v / 0.3382
    d = as_dict(jstep(np.full(N, 0.6), np.full(N, w), np.full(N, 400.0), np.zeros(N), np.zeros(N)))
    assert_allclose(d["motor_torque_nm"][0], 400.0 / (I_MOTOR * ETA_T), rtol=1e-5)
    assert_allclose(d["motor_speed_rad_per_s"][0], w * I_MOTOR, rtol=1e-6)
    eta = float(veh.motor.efficiency(jnp.float32(w * I_MOTOR), jnp.float32(400.0 / (I_MOTOR * ETA_T))))
    assert 0.5 < eta < 0.99
    assert_allclose(d["motor_power_w"][0], 400.0 / (I_MOTOR * ETA_T) * w * I_MOTOR / eta, rtol=1e-4)
    assert d["fuel_rate_g_per_s"][0] == 0.0 and d["mode"][0] == EV and d["feasible"][0]


def test_modes(jstep):
    w_fast = 100 / 3.6 / 0.3382   # 100 km/h: engine at 2.8 * 82 rad/s = 2196 rpm
    cases = [  # (w, demand, te, kc) -> mode
        (w_fast, 500.0, 0.0, 0.0, EV),
        (w_fast, 500.0, 60.0, 0.0, SERIES),
        (w_fast, 500.0, 30.0, 1.0, PARALLEL),          # motor adds the rest
        (w_fast, 60.0 * I_ENGINE * ETA_T, 60.0, 1.0, ENGINE_DIRECT),
        (w_fast, 100.0, 80.0, 1.0, PARALLEL),          # motor absorbs the excess (charging)
        (w_fast, -500.0, 0.0, 0.0, REGEN),
    ]
    arr = np.array([c[:4] for c in cases] + [cases[0][:4]] * (N - len(cases)))
    d = as_dict(jstep(np.full(N, 0.6), arr[:, 0], arr[:, 1], arr[:, 2], arr[:, 3]))
    assert list(d["mode"][:len(cases)]) == [c[4] for c in cases]
    assert d["motor_torque_nm"][4] < 0  # engine excess charges through the motor


def test_step_cost_formula(veh):
    fuel = np.array([0.0, 1.0, 1.0])
    p = np.array([10e3, 0.0, -5e3])
    c = np.asarray(step_cost_cny(veh, fuel, p, 2.0), float)
    hand = (FUEL_PRICE * fuel * 2.0 / 1000 / FUEL_DENSITY
            + ELEC_PRICE * p * 2.0 / 3.6e6 / (ETA_B * ETA_CHR))
    assert_allclose(c, hand, rtol=1e-6)
    assert c[2] < c[1]  # charging is credited


def test_mechanics_regen_cut_flag(veh):
    m_on = mechanics(veh, 50.0, -800.0, 0.0, 0.0, regen_ok=True)
    m_off = mechanics(veh, 50.0, -800.0, 0.0, 0.0, regen_ok=False)
    assert float(m_on.motor_torque_nm) < 0 and float(m_on.brake_torque_nm) >= 0
    assert float(m_off.motor_torque_nm) == 0.0
    assert_allclose(float(m_off.brake_torque_nm), 800.0, rtol=1e-6)


def test_clutch_outside_window_is_infeasible_even_at_zero_torque(jstep):
    w_slow = 20 / 3.6 / 0.3382  # 20 km/h: 440 rpm at the engine
    d = as_dict(jstep(np.full(N, 0.6), np.full(N, w_slow), np.full(N, 100.0), np.zeros(N),
                      np.ones(N)))
    assert not d["engine_ok"][0] and not d["feasible"][0]
    assert d["engine_torque_nm"][0] == 0.0


def test_projection_meets_the_demand_at_the_floor(jstep, veh):
    """EV at the usable floor cannot take power from the battery: the step runs the engine in
    series so the demand is met, marks the step projected, and the request infeasible."""
    v = 50 / 3.6
    w = np.full(N, v / 0.3382, np.float32)
    td = np.full(N, 300.0, np.float32)
    at_floor = np.full(N, SOC_MIN, np.float32)
    d = as_dict(jstep(at_floor, w, td, np.zeros(N), np.zeros(N)))
    assert np.all(d["projected"]) and not np.any(d["feasible"])
    assert np.all(d["engine_torque_nm"] > 0) and np.all(d["clutch"] == 0)
    assert np.all(d["shortfall_nm"] <= 1e-3)
    assert np.all(d["battery_power_w"] <= 1.0)          # nothing more from the battery
    assert np.all(d["soc_next"] >= SOC_MIN - 1e-6)
    # Above the floor the same request is served as it is.
    d = as_dict(jstep(np.full(N, 0.6, np.float32), w, td, np.zeros(N), np.zeros(N)))
    assert not np.any(d["projected"]) and np.all(d["engine_torque_nm"] == 0)


def test_projection_switches_a_capped_clutched_engine_to_series(veh):
    """At 100 km/h the engine clutched to the wheel gives at most ~99 N m; with the battery at its
    floor the motor's share of a 417 N m demand cannot be served. The projection raising the
    clutched torque to T_max still misses ~4 kW (found on 3xCLTC); the step's rescue instead runs
    series at the generator's full power, which meets the demand and charges the battery."""
    import jax.numpy as jnp

    from phev_ems.powertrain.step import _evaluate, _fallback, step

    w, d, soc = jnp.float32(82.298), jnp.float32(417.25), 0.3004
    out = step(veh, soc, w, d, 99.3, 1.0, 1.0)
    assert bool(out.projected) and float(out.mech.clutch) == 0.0
    assert float(out.mech.shortfall_nm) <= 1e-3 and float(out.batt.shortfall_w) <= 1.0
    assert float(out.batt.power_w) < 0.0                     # the surplus charges the battery
    assert float(out.batt.soc_next) >= SOC_MIN
    req, met, lack = _evaluate(veh, soc, w, d, 99.3, 1.0, 1.0)
    t, k = _fallback(veh, soc, w, req.mech, 1.0, rescue=False)
    capped, _, lack_capped = _evaluate(veh, soc, w, d, t, k, 1.0)
    assert not bool(met) and float(k) == 1.0 and float(lack_capped) > 3000.0

