"""Vehicle loading (TOML validation, map resolution) and the road-load model, eqs. (2)-(3)."""

import shutil
from importlib import resources

import numpy as np
import pytest
from conftest import (
    AREA,
    CD,
    ENGINE_MAX_SPEED,
    ENGINE_MIN_ENGAGE,
    ETA_EG,
    ETA_T,
    F_ROLL,
    I_ENGINE,
    I_GEN,
    I_MOTOR,
    MASS,
    Q_C,
    R_WHEEL,
    RHO,
    RPM,
    G,
)
from numpy.testing import assert_allclose

import phev_ems
from phev_ems import InputError, load_vehicle
from phev_ems.powertrain import start_cost_cny, wheel_demand
from phev_ems.vehicle import Body

TOML = resources.files("phev_ems") / "data" / "vehicles" / "byd_dmi.toml"


@pytest.fixture
def body():
    return Body(mass_kg=MASS, frontal_area_m2=AREA, drag_coefficient=CD, tyre_radius_m=R_WHEEL,
                rolling_coefficient=F_ROLL, air_density_kg_per_m3=RHO, rotating_mass_factor=1.0)


# --------------------------------------------------------------------------- road load


def test_wheel_demand_against_hand_computation(body):
    # Step 1: 10 -> 12 m/s in 1 s.  vmean = 11 m/s, a = 2 m/s^2
    #   m a            = 1500 * 2                      = 3000
    #   m g f          = 1500 * 9.81 * 0.012           =  176.58
    #   1/2 rho Cd A v2 = 0.5 * 1.2 * 0.28 * 2.36 * 121 =   47.97408
    #   F = 3224.55408 N,  T = F r = 3224.55408 * 0.3382 = 1090.54419 N m
    # Step 2: 12 -> 7 m/s in 1 s.  vmean = 9.5 m/s, a = -5 m/s^2
    #   F = -7500 + 176.58 + 0.39648 * 90.25 = -7287.63768 N, T = -2464.67906 N m
    # Step 3: 7 -> 0 m/s (stop); step 4: 0 -> 0 m/s, standstill, demand 0.
    v = np.array([10.0, 12.0, 7.0, 0.0, 0.0])
    vm, a, w, torque, force = wheel_demand(body, v, np.zeros_like(v), 1.0)
    assert_allclose(vm, [11.0, 9.5, 3.5, 0.0], rtol=1e-12)
    assert_allclose(a, [2.0, -5.0, -7.0, 0.0], rtol=1e-12)
    assert_allclose(w, [11.0 / 0.3382, 9.5 / 0.3382, 3.5 / 0.3382, 0.0], rtol=1e-12)
    assert_allclose(force[:2], [3224.55408, -7287.63768], rtol=1e-9)
    assert_allclose(torque[:2], [1090.54419, -2464.67906], rtol=1e-7)
    # 7 -> 0: -10500 + 176.58 + 0.39648 * 12.25 = -10318.56312 N
    assert_allclose(force[2], -10318.56312, rtol=1e-9)
    assert_allclose(torque[3], 0.0, atol=1e-12)  # standstill: the brake holds the car
    assert_allclose(torque, force * 0.3382, rtol=1e-12)


def test_wheel_demand_with_dt_and_grade(body):
    # 2 s step, 0 -> 4 m/s on a 10 % grade: vmean 2, a 2; grade angle atan(0.1)
    th = np.arctan(0.1)
    v = np.array([0.0, 4.0])
    *_, force = wheel_demand(body, v, np.full(2, th), 2.0)
    hand = 1500 * 2 + 1500 * 9.81 * (0.012 * np.cos(th) + np.sin(th)) + 0.39648 * 4.0
    assert_allclose(force, [hand], rtol=1e-9)


def test_inertial_work_is_kinetic_energy_change(body):
    rng = np.random.default_rng(1)
    v = np.abs(np.cumsum(rng.normal(0, 1.0, 400))) + 0.5
    vm, a, *_ = wheel_demand(body, v, np.zeros_like(v), 1.0)
    assert_allclose(np.sum(MASS * a * vm), 0.5 * MASS * (v[-1] ** 2 - v[0] ** 2), rtol=1e-10)


def test_builtin_vehicle_matches_table1(veh):
    b, tr = veh.body, veh.transmission
    assert_allclose([b.mass_kg, b.frontal_area_m2, b.drag_coefficient, b.tyre_radius_m,
                     b.rolling_coefficient, b.air_density_kg_per_m3, b.gravity_m_per_s2],
                    [MASS, AREA, CD, R_WHEEL, F_ROLL, RHO, G], rtol=1e-12)
    assert_allclose([tr.motor_to_wheel_ratio, tr.engine_to_wheel_ratio,
                     tr.engine_to_generator_ratio, tr.efficiency, tr.engine_generator_efficiency],
                    [I_MOTOR, I_ENGINE, I_GEN, ETA_T, ETA_EG], rtol=1e-12)
    assert_allclose(veh.engine.max_speed_rad_per_s, ENGINE_MAX_SPEED, rtol=1e-12)
    assert_allclose(veh.engine.min_engage_speed_rad_per_s, ENGINE_MIN_ENGAGE, rtol=1e-12)
    assert_allclose(veh.motor.max_speed_rad_per_s, 16000 * RPM, rtol=1e-12)
    assert_allclose(veh.battery.capacity_c, Q_C, rtol=1e-12)
    assert_allclose(veh.battery.energy_kwh, 8.32, rtol=1e-9)


def test_builtin_maps_are_physical(veh, ref):
    e = veh.engine
    # Fuel table = T w / (eta LHV): peak brake efficiency 0.43 (within resampling).
    t = e.fuel_rate_g_per_s
    s, q = np.meshgrid(t.x, t.y, indexing="ij")
    fuel = np.asarray(t.values, float)
    wot = ref.wot_nm(s)
    ok = (q > 1) & (q <= wot) & (s >= e.min_map_speed_rad_per_s)
    eta = s[ok] * q[ok] / (fuel[ok] * e.fuel_lhv_j_per_kg / 1000.0)
    assert 0.42 < eta.max() <= 0.43 + 1e-4
    assert np.all(fuel >= 0) and np.all(np.isfinite(fuel))
    # Optimal operating line stays under WOT and inside the speed range.
    ool_t = e.ool_speed_rad_per_s.x
    ool_w = np.asarray(e.ool_speed_rad_per_s.values, float)
    assert np.all(ool_t <= ref.wot_nm(ool_w) + 1e-3)
    assert np.all(ool_w <= ENGINE_MAX_SPEED * (1 + 1e-6))
    assert np.all(np.diff(ool_w) >= 0)
    # Motor: 325 N m low-speed torque, ~145 kW rated power.
    w = np.linspace(1, 16000 * RPM, 400).astype(np.float32)
    env = np.asarray(veh.motor.max_torque_curve_nm(w), float)
    assert_allclose(env[w < 3000 * RPM], 325.0, rtol=1e-5)
    assert_allclose(np.max(env * w), 145e3, rtol=0.02)
    eff = np.asarray(veh.motor.efficiency.values)
    assert np.all((eff >= 0.5 - 1e-6) & (eff <= 0.99 + 1e-6))


# --------------------------------------------------------------------------- TOML validation


def _copy_toml(tmp_path, edit=None):
    text = TOML.read_text()
    if edit:
        old, new = edit
        assert old in text, old
        text = text.replace(old, new, 1)
    p = tmp_path / "car.toml"
    p.write_text(text)
    return p


def test_copied_toml_resolves_maps_against_package_data(tmp_path, veh):
    # The copy has relative map paths that do not exist next to it: the packaged maps are used.
    v2 = load_vehicle(_copy_toml(tmp_path, ("mass_kg = 1500.0", "mass_kg = 1650.0")))
    assert_allclose(v2.body.mass_kg, 1650.0)
    assert_allclose(np.asarray(v2.engine.fuel_rate_g_per_s.values),
                    np.asarray(veh.engine.fuel_rate_g_per_s.values), rtol=1e-6)


def test_local_map_file_takes_precedence(tmp_path):
    src = resources.files("phev_ems") / "data" / "battery"
    (tmp_path / "battery").mkdir()
    for f in ("lfp_cell_sony_us26650_ocv.csv", "lfp_cell_sony_us26650_rint.csv"):
        shutil.copy(src / f, tmp_path / "battery" / f)
    ocv = tmp_path / "battery" / "lfp_cell_sony_us26650_ocv.csv"
    lines = ocv.read_text().splitlines()
    # Shift the local OCV by +0.1 V per cell: the loaded pack OCV moves by +10 V.
    out = [lines[0]] + [f"{s},{float(v) + 0.1:.5f}" for s, v in (ln.split(",") for ln in lines[1:] if ln)]
    ocv.write_text("\n".join(out) + "\n")
    v_local = load_vehicle(_copy_toml(tmp_path))
    v_pkg = load_vehicle()
    assert_allclose(np.asarray(v_local.battery.ocv_v.values) - np.asarray(v_pkg.battery.ocv_v.values),
                    10.0, atol=1e-3)


@pytest.mark.parametrize("edit, message", [
    (("mass_kg = 1500.0", "# no mass"), "missing key [body] mass_kg"),
    (("mass_kg = 1500.0", "mass_kg = -1500.0"), "mass_kg = -1500 is not physical"),
    (("capacity_ah = 26.0", "capacity_ah = 0.0"), "capacity_ah = 0 is not physical"),
    (("efficiency = 0.96", "efficiency = 1.2"), "efficiency = 1.2 is not physical"),
    (("soc_min = 0.3", "soc_min = 0.95"), "soc_min must be below soc_max"),
    (("mass_kg = 1500.0", 'mass_kg = "heavy"'), "mass_kg must be a finite number"),
    (("mass_kg = 1500.0", "mass_kg = true"), "mass_kg must be a finite number"),
    (("mass_kg = 1500.0", "mass_kg = nan"), "mass_kg must be a finite number"),
    (("[cost]", "[costs]"), "unknown section [costs] (did you mean [cost]?)"),
    (("mass_kg = 1500.0", "mass_kg = = 1"), "not valid TOML"),
    (('wot_csv = "maps/engine_advisor_prius_jpn_1nz_wot.csv"', 'wot_csv = "maps/none.csv"'),
     "map file not found: maps/none.csv"),
])
def test_bad_vehicle_toml(tmp_path, edit, message):
    p = _copy_toml(tmp_path, edit)
    with pytest.raises(InputError) as exc:
        load_vehicle(p)
    assert message in str(exc.value)


def test_missing_vehicle_file():
    with pytest.raises(InputError, match="vehicle file not found: missing.toml"):
        load_vehicle("missing.toml")
    assert issubclass(phev_ems.InputError, ValueError)


def test_vehicles_compare_by_content_and_share_compiled_programs(veh):
    """A vehicle loaded again (or rebuilt with the same values) equals the first and reuses its
    compiled simulation; any changed value (a parameter, one map entry, the name) is another
    vehicle, compiled for itself, except for the start's fuel (traced)."""
    from dataclasses import replace

    import jax.numpy as jnp

    from phev_ems.simulation import loop_compiled

    again = load_vehicle()
    assert again is not veh and again == veh and hash(again) == hash(veh)
    rebuilt = replace(veh, engine=replace(veh.engine, start_fuel_g=float(veh.engine.start_fuel_g)))
    assert rebuilt == veh
    fuel = veh.engine.fuel_rate_g_per_s
    one_entry = replace(veh, engine=replace(veh.engine, fuel_rate_g_per_s=replace(
        fuel, values=jnp.asarray(fuel.values).at[3, 4].add(1e-3))))
    for other in (replace(veh, engine=replace(veh.engine, start_fuel_g=0.25)), one_entry,
                  replace(veh, name="another")):
        assert other != veh
    cyc = phev_ems.load_cycle("nedc")
    a = phev_ems.simulate(veh, cyc, "cdcs", 0.6).summary
    size = loop_compiled._cache_size()
    b = phev_ems.simulate(again, cyc, "cdcs", 0.6).summary
    assert loop_compiled._cache_size() == size           # nothing compiled for the second load
    assert b["cost_cny"] == a["cost_cny"]
    c = phev_ems.simulate(one_entry, cyc, "cdcs", 0.6).summary
    assert loop_compiled._cache_size() == size + 1
    assert np.isfinite(c["cost_cny"])
    # Except the start's fuel, which the compiled simulation takes traced: the same program,
    # and the same run (CD-CS does not look at it) with each start charged at the new price.
    cheap = replace(veh, engine=replace(veh.engine, start_fuel_g=0.25))
    low = phev_ems.simulate(veh, cyc, "cdcs", 0.32).summary
    size = loop_compiled._cache_size()
    d = phev_ems.simulate(cheap, cyc, "cdcs", 0.32).summary
    assert loop_compiled._cache_size() == size
    starts = low["engine_starts"]
    assert d["engine_starts"] == starts > 0
    assert_allclose(low["cost_cny"] - d["cost_cny"],
                    starts * (start_cost_cny(veh) - start_cost_cny(cheap)), rtol=1e-4)
