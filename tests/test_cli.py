"""The phev-ems command line: bad input gives one line on stderr and exit status 2."""

import json
import subprocess
import sys
from importlib import resources

import pytest
from conftest import write_csv

from phev_ems import BUILTIN_CYCLES, SUMMARY_KEYS
from phev_ems.cli import main

TOML = resources.files("phev_ems") / "data" / "vehicles" / "byd_dmi.toml"


def run_cli(argv, capsys):
    """(exit status, stdout, stderr) of ``main(argv)``; argparse errors exit via SystemExit."""
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def assert_one_line_error(code, err, *fragments):
    assert code == 2
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("phev-ems")
    assert "error" in lines[0]
    for f in fragments:
        assert f in lines[0], (f, lines[0])


def vehicle_copy(tmp_path, old, new):
    text = TOML.read_text()
    assert old in text
    p = tmp_path / "car.toml"
    p.write_text(text.replace(old, new, 1))
    return str(p)


@pytest.mark.parametrize("header, rows, fragment", [
    ("t,v", [(0, 0), (1, 1)], "missing column 'time_s'"),
    ("time_s,speed_kmh", [(0, 0), (1, "x")], "speed_kmh is not a number"),
    ("time_s,speed_kmh", [(0, 0), (1, "nan")], "NaN or infinite"),
    ("time_s,speed_kmh", [(0, 0), (1, "inf")], "NaN or infinite"),
    ("time_s,speed_kmh", [(0, 0), (1, -5)], "negative speed"),
    ("time_s,speed_kmh", [(0, 0), (1, 1), (2.5, 1)], "uniform step"),
    ("time_s,speed_kmh", [(0, 0), (1, 1), (0, 1)], "strictly increasing"),
    ("time_s,speed_kmh", [(0, 0)], "at least 2 samples"),
])
def test_bad_cycle_csv(tmp_path, capsys, header, rows, fragment):
    path = write_csv(tmp_path / "c.csv", header, rows)
    code, out, err = run_cli(["simulate", "--cycle", path], capsys)
    assert_one_line_error(code, err, fragment)
    assert out == ""


def test_unknown_cycle_and_missing_file(tmp_path, capsys):
    code, _, err = run_cli(["simulate", "--cycle", "moon"], capsys)
    assert_one_line_error(code, err, "unknown cycle 'moon'", "wltc")
    code, _, err = run_cli(["simulate", "--cycle", str(tmp_path / "gone.csv")], capsys)
    assert_one_line_error(code, err, "cycle file not found", "gone.csv")


@pytest.mark.parametrize("value, fragment", [
    ("0", "soc0"), ("1.5", "soc0"), ("abc", "--soc0"), ("nan", "soc0"), ("-0.2", "soc0"),
])
def test_bad_soc0(capsys, value, fragment):
    code, _, err = run_cli(["simulate", f"--soc0={value}"], capsys)
    assert_one_line_error(code, err, fragment)


@pytest.mark.parametrize("value", ["0", "-2", "two"])
def test_bad_repeat(capsys, value):
    code, _, err = run_cli(["simulate", f"--repeat={value}"], capsys)
    assert_one_line_error(code, err, "--repeat")


@pytest.mark.parametrize("old, new, fragment", [
    ("mass_kg = 1500.0", "", "missing key [body] mass_kg"),
    ("mass_kg = 1500.0", "mass_kg = -1500.0", "mass_kg = -1500 is not physical"),
    ("capacity_ah = 26.0", "capacity_ah = 0", "capacity_ah = 0 is not physical"),
])
def test_bad_vehicle(tmp_path, capsys, old, new, fragment):
    path = vehicle_copy(tmp_path, old, new)
    code, _, err = run_cli(["simulate", "--vehicle", path], capsys)
    assert_one_line_error(code, err, fragment)


def test_missing_vehicle_file(tmp_path, capsys):
    code, _, err = run_cli(["simulate", "--vehicle", str(tmp_path / "none.toml")], capsys)
    assert_one_line_error(code, err, "vehicle file not found")


def test_unknown_strategy(capsys):
    code, _, err = run_cli(["simulate", "--strategy", "warp-drive"], capsys)
    assert_one_line_error(code, err, "unknown strategy 'warp-drive'", "cdcs")


def test_unknown_command_and_option(capsys):
    code, _, err = run_cli(["fly"], capsys)
    assert_one_line_error(code, err)
    code, _, err = run_cli(["simulate", "--colour", "red"], capsys)
    assert_one_line_error(code, err, "--colour")


def test_speed_beyond_reach_reports_shortfall(tmp_path, capsys):
    # 0 -> 300 km/h in 30 s, then 300 km/h: beyond the motor's 16000 rpm (201 km/h).
    rows = [(t, min(300, 10 * t)) for t in range(60)] + [(60, 0)]
    path = write_csv(tmp_path / "fast.csv", "time_s,speed_kmh", rows)
    out_dir = tmp_path / "out"
    code, out, err = run_cli(["simulate", "--cycle", path, "--json", "--out", str(out_dir)], capsys)
    assert code == 0, err
    assert "Traceback" not in err
    s = json.loads(out)
    assert set(SUMMARY_KEYS) <= set(s)
    assert s["shortfall_s"] > 0
    assert s["cycle"] == "fast"
    assert "could not meet the demand" in err
    assert (out_dir / "summary.json").is_file() and (out_dir / "trajectory.csv").is_file()
    assert json.loads((out_dir / "summary.json").read_text())["shortfall_s"] == s["shortfall_s"]


def test_simulate_text_output(tmp_path, capsys):
    rows = [(t, v) for t, v in enumerate([0, 10, 20, 30, 30, 20, 10, 0])]
    path = write_csv(tmp_path / "short.csv", "time_s,speed_kmh", rows)
    code, out, err = run_cli(["simulate", "--cycle", path, "--strategy", "ev-only",
                              "--soc0", "0.6", "--repeat", "2"], capsys)
    assert code == 0, err
    assert err == ""
    assert out.splitlines()[0] == "ev-only on 2xshort from SOC 0.600"
    assert "demand shortfall" in out and "0 s" in out


def test_cycles_command_lists_builtins(capsys):
    code, out, err = run_cli(["cycles"], capsys)
    assert code == 0 and err == ""
    lines = out.strip().splitlines()
    names = [ln.split()[0] for ln in lines[1:]]
    assert names == list(BUILTIN_CYCLES)
    assert len(names) == 5
    wltc = next(ln for ln in lines if ln.startswith("wltc"))
    assert "1800" in wltc and "23.266" in wltc


def test_console_module_via_subprocess(tmp_path):
    ok = subprocess.run([sys.executable, "-m", "phev_ems.cli", "cycles"], capture_output=True,
                        text=True, timeout=120, cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr
    for name in BUILTIN_CYCLES:
        assert name in ok.stdout
    bad = subprocess.run([sys.executable, "-m", "phev_ems.cli", "simulate", "--soc0", "1.5"],
                         capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert bad.returncode == 2
    assert "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1 and "soc0" in bad.stderr


@pytest.mark.parametrize("argv, fragment", [
    (["--teacher-weight", "1", "--shaping", "none"], "teacher needs shaping 'dp'"),
    (["--teacher-weight", "-1"], "teacher_weight must be >= 0"),
    (["--teacher-weight", "x"], "--teacher-weight"),
    (["--jitter-copies", "8"], "jitter_copies must be an integer in [0, 7]"),
    (["--jitter-mps", "0"], "jitter_mps must be in (0, 5]"),
    (["--reserve-soc", "0.5"], "reserve_soc must be in [0, 0.2]"),
    (["--burst-reserve-soc", "-0.01"], "burst_reserve_soc must be in [0, 0.2]"),
])
def test_train_teacher_settings_refused_in_one_line(tmp_path, capsys, argv, fragment):
    code, out, err = run_cli(["train", "--out", str(tmp_path / "run"), *argv], capsys)
    assert_one_line_error(code, err, fragment)
    assert not (tmp_path / "run").exists()


def test_simulate_gap_splits_the_runs_gap_to_dp(tmp_path, capsys):
    """``simulate --gap``: DP on the same cycle and SOC0, and the run's gap to it by kind of
    step, in the JSON summary (and summary.json) and in the text output."""
    code, out, err = run_cli(["simulate", "--cycle", "nedc", "--strategy", "cdcs", "--soc0",
                              "0.4", "--gap", "--json", "--out", str(tmp_path / "o")], capsys)
    assert code == 0, err
    s = json.loads(out)
    g = s["gap_to_dp"]
    assert g["gap_pct"] == pytest.approx(100 * (s["cost_corrected_cny"] / g["dp_cost_cny"] - 1),
                                         abs=2e-3)
    assert g["gap_pct"] > 1.0                      # CD-CS is measurably off DP
    assert sum(g[p] for p in ("starts", "stops", "ev", "series", "clutched", "braking")) == \
        pytest.approx(g["gap_pct"], abs=1e-9)
    assert g["steps"]["starts"] == s["engine_starts"]
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["gap_to_dp"] == g
    rows = (tmp_path / "o" / "gap.csv").read_text().splitlines()
    assert rows[0] == "time_s,dp_advantage_cny,cumulative_cny"
    last = [float(v) for v in rows[-1].split(",")]
    assert len(rows) - 1 == len((tmp_path / "o" / "trajectory.csv").read_text().splitlines()) - 1
    assert last[2] == pytest.approx(g["gap_pct"] / 100 * g["dp_cost_cny"], rel=1e-6)
    assert (tmp_path / "o" / "gap.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    code, out, err = run_cli(["simulate", "--cycle", "nedc", "--strategy", "cdcs", "--soc0",
                              "0.4", "--gap"], capsys)
    assert code == 0, err
    assert "gap to DP (corrected)" in out and "engine starts" in out


def test_simulate_gap_refused_for_dp_and_for_a_run_that_missed_the_demand(tmp_path, capsys):
    code, _, err = run_cli(["simulate", "--strategy", "dp", "--gap"], capsys)
    assert_one_line_error(code, err, "--gap", "another --strategy")
    rows = [(t, min(300, 10 * t)) for t in range(60)] + [(60, 0)]
    path = write_csv(tmp_path / "fast.csv", "time_s,speed_kmh", rows)
    code, _, err = run_cli(["simulate", "--cycle", path, "--gap"], capsys)
    assert code == 2 and "missed the demand" in err and "Traceback" not in err


def test_simulate_jitter_drives_the_cycle_less_smoothly(capsys):
    """``simulate --jitter``: the same cycle with a seeded speed noise (phev_ems.cycles.jittered,
    seed 101 unless --jitter-seed), a different run; bad values refused in one line."""
    base = ["simulate", "--cycle", "nedc", "--strategy", "cdcs", "--soc0", "0.5", "--json"]
    code, out, err = run_cli(base, capsys)
    smooth = json.loads(out)
    code, out, err = run_cli(base + ["--jitter", "0.3"], capsys)
    assert code == 0, err
    rough = json.loads(out)
    assert rough["cycle"] == "nedc~101"
    assert rough["distance_km"] == pytest.approx(smooth["distance_km"], rel=0.02)
    assert rough["engine_starts"] > smooth["engine_starts"]       # CD-CS's rules chatter
    code, out, err = run_cli(base + ["--jitter", "0.3", "--jitter-seed", "7"], capsys)
    assert json.loads(out)["cycle"] == "nedc~7"
    code, out, err = run_cli(base + ["--jitter", "-1"], capsys)
    assert_one_line_error(code, err, "sigma_mps")
    code, out, err = run_cli(base + ["--jitter-seed", "7"], capsys)
    assert_one_line_error(code, err, "--jitter-seed")
