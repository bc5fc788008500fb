"""Curated bad inputs (vehicle TOML, map CSVs, cycle files, OS errors): each one gives ONE
InputError line naming the problem; plus the new cycle formats and the strict schema."""

import hashlib
import json
import pathlib
import struct
from importlib import resources
from pathlib import Path

import jax
import numpy as np
import pytest
from conftest import write_csv
from numpy.testing import assert_allclose
from scipy.io import savemat

from phev_ems import DriveCycle, InputError, load_cycle, load_vehicle, vehicle_schema
from phev_ems.vehicle_schema import Num, validate

DATA = resources.files("phev_ems") / "data"
TOML = (DATA / "vehicles" / "byd_dmi.toml").read_text()
FUEL = "maps/engine_advisor_prius_jpn_1nz_fuel.csv"
WOT = "maps/engine_advisor_prius_jpn_1nz_wot.csv"
MOTOR = "maps/motor_advisor_prius_jpn_mg2_eff.csv"
MOTOR_ENV = "maps/motor_advisor_prius_jpn_mg2_maxtorque.csv"
GEN = "maps/generator_advisor_prius_jpn_mg1_eff.csv"
OCV = "battery/lfp_cell_sony_us26650_ocv.csv"
RINT = "battery/lfp_cell_sony_us26650_rint.csv"


def one_line_error(call, *fragments):
    with pytest.raises(InputError) as exc:
        call()
    msg = str(exc.value)
    assert "\n" not in msg, msg
    for f in fragments:
        assert f in msg, (f, msg)
    return msg


# --------------------------------------------------------------------------- built-in vehicle


def _digest(leaf) -> str:
    a = np.asarray(leaf)
    head = f"{type(leaf).__name__}|{a.dtype}|{a.shape}|".encode()
    return hashlib.sha256(head + a.tobytes()).hexdigest()[:20]


def test_builtin_vehicle_bit_for_bit_unchanged():
    # Digests of every leaf (type, dtype, shape, bytes) of load_vehicle() as loaded by the code
    # before the strict loader (main at a62bbb9); regenerated only for intended model changes:
    # the usable floor soc_min 0.2 -> 0.3 and the end-of-trip energy worth (issue #10).
    ref = json.loads((Path(__file__).parent / "data" / "builtin_vehicle_digest.json").read_text())
    veh = load_vehicle()
    got = {jax.tree_util.keystr(k): _digest(x)
           for k, x in jax.tree_util.tree_flatten_with_path(veh)[0]}
    assert veh.name == ref.pop("name")
    assert set(ref) <= set(got)
    changed = [k for k in ref if got[k] != ref[k]]
    assert not changed, changed


# --------------------------------------------------------------------------- vehicle TOML


def _toml(tmp_path, old=None, new=None, text=None):
    text = TOML if text is None else text
    if old is not None:
        assert old in text, old
        text = text.replace(old, new, 1)
    p = tmp_path / "car.toml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("old, new, fragments", [
    ("mass_kg = 1500.0", "mas_kg = 1500.0",
     ["[body] unknown key 'mas_kg' (did you mean 'mass_kg'?)"]),
    ("[body]", "[bodyy]", ["unknown section [bodyy] (did you mean [body]?)"]),
    ("name = ", "nmae = ", ["unknown key 'nmae' (did you mean 'name'?)"]),
    ('name = "BYD DM-i (phev-ems built-in)"', "name = 5", ["name must be a non-empty string"]),
    ("[cost]", "[cost]\nextra = 1", ["[cost] unknown key 'extra'"]),
    ("cells_in_series = 100", "cells_in_series = 0.4",
     ["cells_in_series = 0.4 is not physical (must be an integer >= 1"]),
    ("cells_in_series = 100", "cells_in_series = 100.5", ["cells_in_series = 100.5 is not physical"]),
    ("cells_in_series = 100", "cells_in_series = 0", ["cells_in_series = 0 is not physical"]),
    ("soc_min = 0.3", "soc_min = 0.9", ["soc_min must be below soc_max (got 0.9 >= 0.9)"]),
    ("motor_to_wheel_ratio = 10.126", "motor_to_wheel_ratio = 0",
     ["motor_to_wheel_ratio = 0 is not physical"]),
    ("efficiency = 0.96", "efficiency = 0", ["[transmission] efficiency = 0 is not physical",
                                             "(must be > 0 and <= 1)"]),
    ("battery_efficiency = 0.95", "battery_efficiency = 1.01",
     ["battery_efficiency = 1.01 is not physical"]),
    ("mass_kg = 1500.0", "mass_kg = 1e30", ["mass_kg = 1e+30 is not physical"]),
    ("mass_kg = 1500.0", "mass_kg = " + "9" * 400, ["mass_kg must be a finite number"]),
    ("mass_kg = 1500.0", "mass_kg = inf", ["mass_kg must be a finite number"]),
    ("mass_kg = 1500.0", "mass_kg = [1500.0]", ["mass_kg must be a finite number"]),
    ("max_speed_rpm = 6000.0", "max_speed_rpm = 1000.0",
     ["min_engage_speed_rpm must be below max_speed_rpm"]),
    ('wot_csv = "maps/engine_advisor_prius_jpn_1nz_wot.csv"', "wot_csv = 1",
     ["[engine] wot_csv must be a file name"]),
    ('wot_csv = "maps/engine_advisor_prius_jpn_1nz_wot.csv"', f'wot_csv = "{MOTOR}"',
     ["missing column 'max_torque_nm'", MOTOR]),
    ('wot_csv = "maps/engine_advisor_prius_jpn_1nz_wot.csv"', 'wot_csv = "maps"',
     ["map file not found: maps"]),
    # The engine's optimal line runs at >= 1500 rpm, i.e. >= 3105 rpm at the generator.
    ("max_speed_rpm = 13000.0", "max_speed_rpm = 3000.0",
     ["no series operation possible", "[generator] max_speed_rpm"]),
    ("mass_kg = 1500.0", "mass_kg = = 1", ["not valid TOML"]),
    ("mass_kg = 1500.0", "mass_kg = " + "9" * 5000, ["not valid TOML", "4300 digits"]),
    ("mass_kg = 1500.0", "mass_kg = " + "[" * 3000 + "]" * 3000, ["not valid TOML"]),
])
def test_bad_vehicle_toml(tmp_path, old, new, fragments):
    one_line_error(lambda: load_vehicle(_toml(tmp_path, old, new)), *fragments)


def test_vehicle_toml_missing_and_non_table_sections(tmp_path):
    start = TOML.index("[cost]")
    one_line_error(lambda: load_vehicle(_toml(tmp_path, text=TOML[:start])), "missing section [cost]")
    text = "cost = 5\n" + TOML[:start]
    one_line_error(lambda: load_vehicle(_toml(tmp_path, text=text)), "[cost] must be a section")


def test_optional_schema_key_takes_its_default(monkeypatch):
    # Adding an optional key is one schema line; absent -> its default, present -> validated.
    raw = json.loads(json.dumps(__import__("tomllib").loads(TOML)))
    monkeypatch.setitem(vehicle_schema.SCHEMA["engine"], "idle_fuel_g", Num(ge=0, default=0.25))
    cfg, _ = validate(raw, "car.toml")
    assert cfg["engine"]["idle_fuel_g"] == 0.25
    raw["engine"]["idle_fuel_g"] = 1.5
    assert validate(raw, "car.toml")[0]["engine"]["idle_fuel_g"] == 1.5
    raw["engine"]["idle_fuel_g"] = -1
    one_line_error(lambda: validate(raw, "car.toml"), "[engine] idle_fuel_g = -1 is not physical")


# --------------------------------------------------------------------------- map CSVs


def _edit_map(tmp_path, rel, edit):
    """A copy of the built-in TOML with a local, edited copy of the map ``rel`` next to it."""
    target = tmp_path / rel
    target.parent.mkdir(parents=True, exist_ok=True)
    lines = (DATA / rel).read_text().splitlines()
    out = edit(lines)
    if isinstance(out, bytes):
        target.write_bytes(out)
    else:
        target.write_text("\n".join(out) + "\n")
    return _toml(tmp_path)


def _cell(line: int, col: int, value: str):
    """Edit: set the cell at file line ``line`` (1 = header), column ``col`` (1-based)."""
    def edit(lines):
        cells = lines[line - 1].split(",")
        cells[col - 1] = value
        lines[line - 1] = ",".join(cells)
        return lines
    return edit


def _swap_ocv(lines):
    lines[10], lines[11] = (f"{lines[10].split(',')[0]},{lines[11].split(',')[1]}",
                            f"{lines[11].split(',')[0]},{lines[10].split(',')[1]}")
    return lines


@pytest.mark.parametrize("rel, edit, fragments", [
    (FUEL, lambda lines: [], [FUEL, "empty file"]),
    (FUEL, lambda lines: [lines[0].replace("speed_rpm", "speed")] + lines[1:],
     ["missing column 'speed_rpm'", "rename 'speed' to 'speed_rpm'"]),
    (FUEL, _cell(5, 5, "abc"), [FUEL, "line 5: efficiency is not a number ('abc', column 5)"]),
    (FUEL, _cell(5, 5, "nan"), ["line 5: efficiency is NaN or infinite"]),
    (FUEL, _cell(5, 5, ""), ["line 5: efficiency is not a number (empty cell"]),
    (FUEL, _cell(3, 6, "0.5"), ["line 3: within_wot = 0.5 must be 0 or 1"]),
    (FUEL, lambda lines: [ln if not ln.startswith("1000,") else ln[:-1] + "0" for ln in lines],
     ["no point within WOT (within_wot = 1) at speed_rpm = 1000"]),
    (FUEL, lambda lines: lines[:7] + lines[8:], ["not a full rectilinear grid", "got 143"]),
    (FUEL, lambda lines: lines + [lines[3]], ["line 146: point speed_rpm = 1000", "appears twice"]),
    (MOTOR, _cell(4, 4, "1.2"), [MOTOR, "line 4: eff_with_inverter = 1.2 must be in (0, 1]"]),
    (MOTOR, _cell(4, 4, "-0.3"), ["line 4: eff_with_inverter = -0.3 must be in (0, 1]"]),
    (MOTOR, _cell(4, 4, "0"), ["line 4: eff_with_inverter = 0 must be in (0, 1]"]),
    (MOTOR, lambda lines: lines[:3], ["too few points", "got 1 x 2"]),
    (GEN, lambda lines: [ln for ln in lines if not ln.split(",")[1].lstrip("-").isdigit()
                         or int(ln.split(",")[1]) <= 0],
     ["too few points with speed_rpm >= 0 and torque_nm > 0", "got 0 x 0"]),
    (MOTOR_ENV, _cell(3, 1, "0"), ["line 3: speed_rpm = 0 must be above the previous row's 0"]),
    (WOT, _cell(4, 2, "-5"), ["line 4: max_torque_nm = -5 must be > 0"]),
    (OCV, _swap_ocv, [OCV, "line 12: ocv_v", "(strictly increasing)"]),
    (OCV, lambda lines: lines[:2], ["too few points: needs at least 2 data rows, got 1"]),
    (OCV, _cell(3, 1, "1.5"), ["line 3: soc = 1.5 must be in [0, 1]"]),
    (RINT, _cell(3, 4, "0"), [RINT, "line 3: r_discharge_ohm = 0 must be > 0"]),
    (RINT, _cell(3, 3, "-0.01"), ["line 3: r_charge_ohm = -0.01 must be > 0"]),
    (RINT, lambda lines: lines[0:1] + [ln for ln in lines[1:] if ",298.15," not in ln][:5]
     + [ln for ln in lines if ",298.15," in ln][:1], ["needs at least 2 points at temp_k = 298.15"]),
    (OCV, lambda lines: "\n".join(lines).encode("latin-1") + "é".encode("latin-1"),
     ["line 202: byte 0xe9 is not UTF-8 text"]),
    (OCV, lambda lines: b"\x00\x01\x02binary", ["binary data (NUL byte)"]),
    (FUEL, lambda lines: [lines[0]] + [ln.replace(",0.1388,", ",1e-300,") for ln in lines[1:]],
     ["give non-finite values in engine.fuel_rate_g_per_s.values"]),
    (OCV, lambda lines: lines[:5] + ['0.1,"2.9'] + lines[6:], ["line 6: not a CSV row", "unbalanced quote"]),
])
def test_bad_map_csv(tmp_path, rel, edit, fragments):
    one_line_error(lambda: load_vehicle(_edit_map(tmp_path, rel, edit)), *fragments)


def test_map_path_is_a_directory(tmp_path):
    (tmp_path / OCV).mkdir(parents=True)
    one_line_error(lambda: load_vehicle(_toml(tmp_path)), "is a directory, not a map file")


# --------------------------------------------------------------------------- OS errors


def test_vehicle_os_errors(tmp_path, monkeypatch):
    one_line_error(lambda: load_vehicle(tmp_path / "none.toml"), "vehicle file not found")
    one_line_error(lambda: load_vehicle(tmp_path), "is a directory, not a vehicle file")
    one_line_error(lambda: load_vehicle(5), "vehicle must be a TOML file path")
    p = tmp_path / "latin1.toml"
    p.write_bytes(TOML.replace("BYD", "BYD é").encode("latin-1"))
    one_line_error(lambda: load_vehicle(p), "is not UTF-8 text")
    p.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    one_line_error(lambda: load_vehicle(p), "binary data")
    one_line_error(lambda: load_vehicle("x" * 5000 + ".toml"), "File name too long")
    ok = _toml(tmp_path)

    def denied(self):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(pathlib.Path, "read_bytes", denied)  # root ignores chmod: simulate it
    one_line_error(lambda: load_vehicle(ok), "cannot read the vehicle file: permission denied")
    one_line_error(lambda: load_cycle(tmp_path / "c.csv"), "permission denied")


# --------------------------------------------------------------------------- cycles


@pytest.mark.parametrize("header, rows, fragments", [
    ("time_s,speed_kmh", [(0, 0), (1, 1000), (2, 0)],
     ["speed 1000 km/h at t = 1 s is above the plausible limit of 300 km/h (check the unit)"]),
    ("time_s,speed_kmh", [(0, 0), (1, 300), (2, 300.1)], ["speed 300.1 km/h at t = 2 s"]),
    ("time_s,speed_mph", [(0, 0), (1, 100), (2, 200)],
     ["speed 200 mph at t = 2 s is above the plausible limit of 186.411 mph = 300 km/h"]),
    ("time_s,speed_mps", [(0, 0), (1, 90)], ["speed 90 m/s at t = 1 s", "83.3333 m/s"]),
    ("time_s,speed_kmh,speed_mph", [(0, 0, 0), (1, 1, 1)],
     ["exactly one speed column", "found speed_kmh, speed_mph"]),
    ("time_s,speed_kmh", [(0, 0), (1, 1), (3, 1)], ["uniform step", "2 s at t = 1 s"]),
    ("time_s,speed_kmh,grade_pc", [(0, 0, 5), (1, 1, 5)],
     ["unknown column 'grade_pc' (did you mean 'grade_pct'?)"]),
    ("cycSecs,cycGrade", [(0, 0), (1, 0)], ["missing column 'cycMps' (the header has cycSecs, "
                                            "cycGrade)"]),
    ("cycSecs,cycMps,cycGrade", [(0, 0, 0), (1, 1, 1.5)], ["cycGrade must be within (-1, 1)"]),
    ("time_s,speed_kmh,time_s", [(0, 0, 0), (1, 1, 1)], ["column 'time_s' appears twice"]),
])
def test_bad_cycle_csv(tmp_path, header, rows, fragments):
    path = write_csv(tmp_path / "bad.csv", header, rows)
    one_line_error(lambda: load_cycle(path), *fragments)


def test_bad_cycle_arguments_and_files(tmp_path):
    one_line_error(lambda: load_cycle(None), "cycle must be a built-in name", "got NoneType")
    one_line_error(lambda: load_cycle(3.5), "got float")
    one_line_error(lambda: load_cycle(""), "unknown cycle ''")
    one_line_error(lambda: load_cycle(tmp_path), "is a directory, not a cycle file")
    p = tmp_path / "c.csv"
    p.write_bytes("time_s,speed_kmh\n0,0\n1,0 # vitesse é\n".encode("latin-1"))
    one_line_error(lambda: load_cycle(p), "line 3: byte 0xe9 is not UTF-8 text")
    p.write_bytes(b"")
    one_line_error(lambda: load_cycle(p), "empty file")
    one_line_error(lambda: load_cycle(tmp_path / "gone.mat"), "cycle file not found")
    one_line_error(lambda: load_cycle("x" * 5000), "unknown cycle")
    one_line_error(lambda: load_cycle("x" * 5000 + ".csv"), "File name too long")
    one_line_error(lambda: load_cycle(write_csv(p, "time_s,speed_kmh", [(-1e308, 0), (1e308, 0)])),
                   "time_s spans more than a float can hold")


def test_bad_mat_files(tmp_path):
    p = tmp_path / "c.mat"
    p.write_text("time_s,speed_kmh\n0,0\n")
    one_line_error(lambda: load_cycle(p), "not a readable MATLAB .mat file")
    savemat(p, {"speed": np.zeros(5), "x": np.ones(3)})
    one_line_error(lambda: load_cycle(p), "no drive cycle found", "variables found: speed, x")
    savemat(p, {"cyc_mph": np.zeros((5, 3))})
    one_line_error(lambda: load_cycle(p), "cyc_mph must be a two-column matrix")
    savemat(p, {"cyc_mph": np.c_[np.arange(3.0), [0, 1, 0]], "cyc_grade": [[0, 0.02], [1, 0.02]]})
    one_line_error(lambda: load_cycle(p), "cyc_grade (grade by distance) is not supported")
    savemat(p, {"t": np.arange(3.0), "v": ["a", "b", "c"]})
    one_line_error(lambda: load_cycle(p), "variable v is not a numeric array")
    # An unknown data type code in a tag crashes SciPy's reader (segfault): rejected before.
    savemat(p, {"t": np.arange(30.0), "v": np.ones(30)})
    data = bytearray(p.read_bytes())
    data[data.rfind(struct.pack("<II", 9, 240))] = 83
    p.write_bytes(bytes(data))
    one_line_error(lambda: load_cycle(p), "corrupt MATLAB .mat file (data type code 83 at byte")


def test_cycle_speed_units_and_fastsim(tmp_path):
    mph = load_cycle(write_csv(tmp_path / "a.csv", "time_s,speed_mph", [(0, 0), (1, 10), (2, 0)]))
    assert_allclose(mph.speed_mps, [0, 4.4704, 0], rtol=1e-12)
    mps = load_cycle(write_csv(tmp_path / "b.csv", "speed_mps,time_s", [(0, 5), (7.5, 6)]))
    assert_allclose(mps.speed_mps, [0, 7.5])
    assert_allclose(mps.time_s, [0, 1])
    fast = load_cycle(write_csv(tmp_path / "f.csv", "cycSecs,cycMps,cycGrade,cycRoadType",
                                [(0, 0, 0.05, 1), (1, 2, 0.05, 1), (2, 0, -0.02, 1)]))
    assert_allclose(fast.speed_mps, [0, 2, 0])
    assert_allclose(fast.grade_rad, np.arctan([0.05, 0.05, -0.02]), rtol=1e-12)
    assert fast.source == str(tmp_path / "f.csv")


def test_mat_cycles(tmp_path):
    ref = load_cycle("udds")
    mph = ref.speed_mps / 0.44704
    p = tmp_path / "CYC_UDDS.mat"
    savemat(p, {"cyc_mph": np.c_[ref.time_s, mph], "cyc_description": "UDDS"})
    c = load_cycle(p, repeat=2)
    assert c.name == "CYC_UDDS" and c.repeat == 2 and c.source == str(p)
    assert_allclose(c.speed_mps[:ref.time_s.size], ref.speed_mps, rtol=1e-12, atol=1e-12)
    savemat(p, {"time_s": ref.time_s[None, :], "speed_kmh": ref.speed_mps * 3.6,
                "grade_pct": np.full(ref.time_s.size, 2.0)})
    c = load_cycle(p)
    assert_allclose(c.speed_mps, ref.speed_mps, rtol=1e-12, atol=1e-12)
    assert_allclose(c.grade_rad, np.arctan(0.02), rtol=1e-12)
    savemat(p, {"t": ref.time_s, "v": ref.speed_mps})
    assert_allclose(load_cycle(p).distance_m, ref.distance_m, rtol=1e-12)


def test_cycle_source_is_recorded_and_api_is_compatible(tmp_path):
    assert load_cycle("WLTC").source == "builtin:wltc"
    assert load_cycle("nedc", repeat=3).source == "builtin:nedc"
    path = write_csv(tmp_path / "mine.csv", "time_s,speed_kmh", [(0, 0), (1, 3.6), (2, 0)])
    assert load_cycle(path).source == path
    # Positional construction as before; source defaults to "".
    c = DriveCycle("x", np.arange(3.0), np.zeros(3), np.zeros(3), 1, "d")
    assert c.source == "" and c.description == "d" and c.n_steps == 2
