"""Drive cycles: built-in figures, repetition, user CSV files, grade and input validation."""

import numpy as np
import pytest
from conftest import F_ROLL, MASS, R_WHEEL, G, write_csv
from numpy.testing import assert_allclose

import phev_ems
from phev_ems import InputError, load_cycle
from phev_ems.powertrain import wheel_demand


@pytest.mark.parametrize("name, duration_s, distance_km", [
    ("wltc", 1800.0, 23.27),
    ("nedc", 1180.0, 11.01),
    ("cltc", 1800.0, 14.48),
])
def test_builtin_cycle_figures(name, duration_s, distance_km):
    c = load_cycle(name)
    assert_allclose(c.duration_s, duration_s, atol=1e-9)
    assert c.n_steps == int(duration_s)  # 1 Hz: one step per second
    assert_allclose(c.dt_s, 1.0, atol=1e-12)
    assert_allclose(c.distance_m / 1000.0, distance_km, atol=0.01)
    # Distance is the trapezoid integral of the speed (independent computation).
    v = c.speed_mps
    assert_allclose(c.distance_m, np.trapezoid(v, c.time_s), rtol=1e-12)
    assert c.speed_mps[0] == 0.0 and c.speed_mps[-1] == 0.0
    assert np.all(c.grade_rad == 0.0)


def test_builtin_list_and_case_insensitive_names():
    assert set(phev_ems.BUILTIN_CYCLES) == {"wltc", "nedc", "cltc", "udds", "hwfet"}
    a, b = load_cycle("WLTC"), load_cycle(" wltc ")
    assert_allclose(a.speed_mps, b.speed_mps, rtol=0, atol=0)
    assert_allclose(load_cycle("wltc").max_speed_mps * 3.6, 131.3, atol=0.05)


def test_repeat_three_wltc():
    one = load_cycle("wltc")
    three = load_cycle("wltc", repeat=3)
    assert three.n_steps == 5400
    assert three.repeat == 3
    assert three.label == "3xwltc"
    assert_allclose(three.distance_m, 3.0 * one.distance_m, rtol=1e-12)
    assert_allclose(three.duration_s, 5400.0, atol=1e-9)
    # Uniform 1 s time axis starting at 0, each copy identical to the base trace.
    assert_allclose(np.diff(three.time_s), 1.0, atol=1e-12)
    assert_allclose(three.speed_mps[1800:3601], one.speed_mps, atol=0)
    assert_allclose(three.speed_mps[3600:], one.speed_mps, atol=0)


@pytest.mark.parametrize("bad", [0, -1, 1.5, True, "2"])
def test_repeat_must_be_positive_integer(bad):
    with pytest.raises(InputError, match="repeat"):
        load_cycle("wltc", repeat=bad)


def test_user_csv_without_grade(tmp_path):
    rows = [(0, 0), (1, 18), (2, 36), (3, 36), (4, 0)]
    path = write_csv(tmp_path / "mine.csv", "time_s,speed_kmh", rows)
    c = load_cycle(path)
    assert c.name == "mine"
    assert c.n_steps == 4
    assert_allclose(c.speed_mps, [0, 5, 10, 10, 0], atol=1e-12)
    # trapezoid: 2.5 + 7.5 + 10 + 5 = 25 m
    assert_allclose(c.distance_m, 25.0, atol=1e-9)
    assert np.all(c.grade_rad == 0.0)


def test_user_csv_time_offset_and_two_second_step(tmp_path):
    rows = [(10, 0), (12, 36), (14, 36), (16, 0)]
    c = load_cycle(write_csv(tmp_path / "slow.csv", "time_s,speed_kmh", rows))
    assert_allclose(c.time_s, [0, 2, 4, 6], atol=1e-12)
    assert_allclose(c.dt_s, 2.0, atol=1e-12)
    assert_allclose(c.distance_m, 10 + 20 + 10, atol=1e-9)


def test_user_csv_columns_in_any_order_and_grade(tmp_path):
    rows = [(5, 0, 0), (5, 1, 36), (5, 2, 36), (5, 3, 36)]
    c = load_cycle(write_csv(tmp_path / "hill.csv", "grade_pct,time_s,speed_kmh", rows))
    assert_allclose(c.grade_rad, np.arctan(0.05), rtol=1e-12)
    assert_allclose(c.speed_mps, [0, 10, 10, 10], atol=1e-12)


def test_grade_increases_demand(tmp_path, veh):
    speeds = [0, 18, 36, 54, 54, 54, 36, 0]
    rows_flat = [(t, v) for t, v in enumerate(speeds)]
    rows_up = [(t, v, 6.0) for t, v in enumerate(speeds)]
    flat = load_cycle(write_csv(tmp_path / "flat.csv", "time_s,speed_kmh", rows_flat))
    up = load_cycle(write_csv(tmp_path / "up.csv", "time_s,speed_kmh,grade_pct", rows_up))
    *_, t_flat, _ = wheel_demand(veh.body, flat.speed_mps, flat.grade_rad, flat.dt_s)
    *_, t_up, _ = wheel_demand(veh.body, up.speed_mps, up.grade_rad, up.dt_s)
    assert np.all(t_up > t_flat)  # every step moves
    # The difference is exactly the grade force plus the cosine change of rolling resistance.
    th = np.arctan(0.06)
    expected = MASS * G * (np.sin(th) + F_ROLL * np.cos(th) - F_ROLL) * R_WHEEL
    assert_allclose(t_up - t_flat, expected, rtol=1e-9)
    # and the simulator sees it: the uphill trip costs more
    r_flat = phev_ems.simulate(veh, flat, "ev-only", 0.8)
    r_up = phev_ems.simulate(veh, up, "ev-only", 0.8)
    assert r_up.summary["electricity_kwh"] > r_flat.summary["electricity_kwh"] + 1e-4


def test_downhill_grade_is_negative(tmp_path, veh):
    rows = [(t, 36, -8.0) for t in range(5)]
    c = load_cycle(write_csv(tmp_path / "down.csv", "time_s,speed_kmh,grade_pct", rows))
    *_, torque, force = wheel_demand(veh.body, c.speed_mps, c.grade_rad, c.dt_s)
    assert np.all(force < 0)  # -8 % at 36 km/h: gravity beats rolling + aero


@pytest.mark.parametrize("header, rows, message", [
    ("time,speed", [(0, 0), (1, 1)], "missing column 'time_s'"),
    ("time_s,speed", [(0, 0), (1, 1)], "needs exactly one speed column of speed_kmh, speed_mph, speed_mps; found none"),
    ("time_s,speed_kmh", [(0, 0), (1, "fast")], "line 3: speed_kmh is not a number"),
    ("time_s,speed_kmh", [(0, 0), (1,)], "line 3: speed_kmh is not a number"),
    ("time_s,speed_kmh", [(0, 0), (1, "nan")], "NaN or infinite"),
    ("time_s,speed_kmh", [(0, 0), (1, "inf")], "NaN or infinite"),
    ("time_s,speed_kmh,grade_pct", [(0, 0, 0), (1, 1, "nan")], "line 3: grade_pct is NaN or infinite"),
    ("time_s,speed_kmh", [(0, 0), (1, -3)], "negative speed -3 km/h at t = 1"),
    ("time_s,speed_kmh", [(0, 0), (1, 1), (3, 1)], "uniform step"),
    ("time_s,speed_kmh", [(0, 0), (1, 1), (1, 2)], "strictly increasing"),
    ("time_s,speed_kmh", [(0, 0), (2, 1), (1, 2)], "strictly increasing"),
    ("time_s,speed_kmh", [(0, 0)], "at least 2 samples"),
    ("time_s,speed_kmh", [], "at least 2 samples"),
    ("time_s,speed_kmh,grade_pct", [(0, 0, 0), (1, 1, 100)], "grade_pct"),
])
def test_bad_csv_raises_input_error(tmp_path, header, rows, message):
    path = write_csv(tmp_path / "bad.csv", header, rows)
    with pytest.raises(InputError) as exc:
        load_cycle(path)
    assert message in str(exc.value)
    assert "\n" not in str(exc.value)


def test_empty_csv(tmp_path):
    p = tmp_path / "empty.csv"
    p.write_text("\n\n")
    with pytest.raises(InputError, match="empty"):
        load_cycle(p)


def test_unknown_name_and_missing_file(tmp_path):
    with pytest.raises(InputError, match="unknown cycle 'nope'"):
        load_cycle("nope")
    with pytest.raises(InputError, match="cycle file not found"):
        load_cycle(tmp_path / "absent.csv")


def test_synthetic_trips_are_seeded_and_within_their_limits():
    """smooth_trip and noisy_trip: the same trip for the same seed, standstill at both ends,
    speeds and accelerations inside what they promise; the noisy trip's demand flips sign far
    more often than WLTC's."""
    from phev_ems.cycles import noisy_trip, smooth_trip

    for seed in (1, 8):
        a, b = smooth_trip(seed), smooth_trip(seed)
        assert np.array_equal(a.speed_mps, b.speed_mps) and a.duration_s == 2399.0
        assert a.speed_mps[0] == 0.0 and a.speed_mps[-1] == 0.0
        assert a.speed_mps.max() * 3.6 <= 130.0 + 1e-9
        acc = np.diff(a.speed_mps)[:-1]          # the last step is the forced stop
        assert np.abs(acc).max() <= 2.0 + 0.15 * seed + 0.2 + 1e-9   # + the cruise noise
    assert not np.array_equal(smooth_trip(1).speed_mps, smooth_trip(2).speed_mps)
    n = noisy_trip(11)
    assert n.duration_s == 3600.0 and n.speed_mps.max() * 3.6 <= 110.0 + 1e-9
    flips = lambda c: np.mean(np.diff(np.sign(np.diff(c.speed_mps))) != 0)  # noqa: E731
    assert flips(n) > 3 * flips(phev_ems.load_cycle("wltc"))
