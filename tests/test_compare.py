"""`phev-ems compare --quick` end to end: files, keys, tables, figures, DP cheapest."""

import json
import os
import re

import jax
import numpy as np
import pytest
from conftest import TINY_TRAIN

from phev_ems.cli import main
from phev_ems.dp.gap import GAP_PARTS
from phev_ems.report import figures
from phev_ems.report.compare import comparable
from phev_ems.simulation import SUMMARY_KEYS


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    assert main(["compare", "--quick", "--seeds", "0,1", "--out", str(out)]) == 0
    return out


def test_quick_training_is_the_tests_tiny_training():
    """The quick compare trains conftest.TINY_TRAIN (2 chunks), so that it and the tests of the
    training machinery share one compiled training chunk (only the seed and the number of steps
    are not compiled in): if this fails after a change of either, change both."""
    from phev_ems.report.compare import CompareConfig, train_config
    from phev_ems.rl.pdqn_td3 import Config, configure

    quick = train_config(CompareConfig(quick=True))
    assert quick == configure(Config(), **TINY_TRAIN, total_steps=2 * 1180)
    assert not quick.teacher and quick.n_envs == 1


def test_every_file_written(quick_run):
    for name in ("summary.json", "tables.md", "report.md", "cycles.png", "training_return.png",
                 "soc_wltc_0.8.png", "soc_wltc_0.3.png", "engine_points_wltc_0.8.png",
                 "engine_points_wltc_0.3.png", "motor_points_wltc_0.8.png",
                 "motor_points_wltc_0.3.png", "gap_wltc_0.8.png", "gap_wltc_0.3.png"):
        assert (quick_run / name).is_file(), name
    assert (quick_run / "report.md").read_text().splitlines()[0].startswith("**QUICK RUN")


def test_pngs_valid(quick_run):
    pngs = list(quick_run.glob("*.png"))
    assert len(pngs) >= 8
    for p in pngs:
        data = p.read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", p
        assert len(data) > 10_000, p


def test_summary_json_has_every_key(quick_run):
    doc = json.loads((quick_run / "summary.json").read_text())
    # what decides the last bits besides the code (phev_ems.machine)
    assert doc["meta"]["jax"] == jax.__version__ and "xla_flags" in doc["meta"]
    isa = doc["meta"]["cpu_vector_isa"]
    assert f"({isa}), JAX {jax.__version__}" in (quick_run / "report.md").read_text()
    runs = doc["runs"]
    assert set(runs) == {"wltc", "nedc"}  # quick: 1x each
    for label, by_soc in runs.items():
        assert set(by_soc) == {"0.8", "0.3"}
        for soc0, row in by_soc.items():
            assert set(row) == {"dp", "dp_paper", "cdcs", "ecms", "ecms-trip", "pdqn-td3"}
            assert set(row["pdqn-td3"]) == {"0", "1"}
            for s in [row["dp"], row["cdcs"], row["ecms"], row["ecms-trip"],
                      *row["pdqn-td3"].values()]:
                assert set(SUMMARY_KEYS) <= set(s)
            assert {"dp_cost_cny", "dp_replay_error_pct"} <= set(row["dp"])
            # One problem for every strategy: all comparable, and DP is the cheapest on the
            # corrected cost it minimizes and on the raw cost (the paper's DP on its own).
            for s in [row["cdcs"], row["ecms"], row["ecms-trip"], *row["pdqn-td3"].values()]:
                assert s["comparable_with_dp"] is True, (label, soc0, s)
                assert row["dp"]["cost_corrected_cny"] <= s["cost_corrected_cny"] + 1e-6
                assert row["dp_paper"]["cost_cny"] <= s["cost_cny"] + 1e-6
            # The no-start-cost and calibration runs are there too.
            assert doc["no_starts"][label][soc0]["dp"]["engine_starts"] >= row["dp"]["engine_starts"]
            assert doc["calibration"][label][soc0]["cost_cny"] > row["dp"]["cost_cny"]
    assert doc["meta"]["quick"] is True
    assert doc["meta"]["training"] == {"steps": 2360, "cycle": "nedc", "repeat": 1,
                                       "soc0_low": 0.3, "soc0_high": 0.8, "trip_start_max": 0.8,
                                       "trip_ends": 12, "shaping": "dp",
                                       "charge_band": 0.005, "reserve_soc": 0.0,
                                       "burst_reserve_soc": 0.01,
                                       "policy_critic": "mean"}
    assert doc["dp_study"] and "cost_cny" in doc["dp_study"][0]


def test_gap_by_step_splits_each_runs_gap_to_dp(quick_run):
    """The first cycle's gap to DP by kind of step (phev_ems.dp.gap), for every strategy at both
    SOC0: its parts add up to it, and it is the run's own gap on the corrected cost (for
    PDQN-TD3, each seed's, and their mean); the table and the figures are in the report."""
    doc = json.loads((quick_run / "summary.json").read_text())
    assert set(doc["gap_by_step"]) == {"wltc"}
    for soc0, parts in doc["gap_by_step"]["wltc"].items():
        row = doc["runs"]["wltc"][soc0]
        dp = row["dp"]["dp_cost_cny"]
        assert set(parts) == {"dp", "cdcs", "ecms", "ecms-trip", "pdqn-td3"}
        for name, b in parts.items():
            assert sum(b[p] for p in GAP_PARTS) == pytest.approx(b["gap_pct"], abs=1e-9)
            runs = [row[name]] if name != "pdqn-td3" else list(row[name].values())
            want = [100 * (r["cost_corrected_cny"] / dp - 1) for r in runs]
            assert b["gap_pct"] == pytest.approx(np.mean(want), abs=2e-3), (soc0, name)
            assert b["steps"]["starts"] == pytest.approx(np.mean([r["engine_starts"]
                                                                 for r in runs]))
        seeds = parts["pdqn-td3"]["per_seed_gap_pct"]
        assert seeds.keys() == row["pdqn-td3"].keys()
        assert abs(parts["dp"]["gap_pct"]) < 0.5     # DP's own run: its replay and grid error
    text = (quick_run / "tables.md").read_text()
    assert "### Where the gap to DP accrues (wltc)" in text
    report = (quick_run / "report.md").read_text()
    assert "![gap 0.8](gap_wltc_0.8.png)" in report and "![gap 0.3](gap_wltc_0.3.png)" in report


def test_tables_parse(quick_run):
    text = (quick_run / "tables.md").read_text()
    tables = re.split(r"\n\s*\n", text)
    n_tables = 0
    for block in tables:
        rows = [r for r in block.splitlines() if r.startswith("|")]
        if not rows:
            continue
        n_tables += 1
        widths = {r.count("|") for r in rows}
        assert len(widths) == 1, block          # every row has the header's column count
        assert set(rows[1].replace("|", "")) <= set("-: ")
        for r in rows[2:]:
            cells = [c.strip() for c in r.strip("|").split("|")]
            assert all(cells), r
    assert n_tables >= 5
    for title in ("Table 3", "Table 4", "Table 5", "Compute cost", "DP grid study"):
        assert title in text


def test_ecms_rows(quick_run):
    """ECMS runs on every cycle and SOC0 and never beats DP on DP's problem."""
    doc = json.loads((quick_run / "summary.json").read_text())
    for label, by_soc in doc["runs"].items():
        for soc0, row in by_soc.items():
            ec = row["ecms"]
            assert ec["strategy"] == "ecms", (label, soc0)
            assert ec["soc0"] == pytest.approx(float(soc0))
            assert ec["cycle"] == row["cdcs"]["cycle"] == row["dp"]["cycle"]
            assert ec["comparable_with_dp"] is comparable(ec, doc["meta"]["dp"]["soc_low"])
            assert row["dp"]["cost_corrected_cny"] <= ec["cost_corrected_cny"] + 1e-6
    assert doc["meta"]["ecms"] == {"lambda0": 2.0, "k_soc": 2.0, "soc_target": 0.31,
                                   "torque_points": 121, "min_on_s": 20.0}


def test_tables_and_report(quick_run):
    text = (quick_run / "tables.md").read_text()
    rows = text.splitlines()
    for soc0 in ("0.8", "0.3"):   # Table 3: ECMS and ECMS-trip after CD-CS, then the DP rows
        i = rows.index(next(r for r in rows if r.startswith(f"| {soc0} | CD-CS |")))
        assert rows[i + 1].startswith(f"| {soc0} | ECMS |"), rows[i + 1]
        assert rows[i + 2].startswith(f"| {soc0} | ECMS-trip |"), rows[i + 2]
        assert rows[i + 3].startswith(f"| {soc0} | DP |"), rows[i + 3]
        assert rows[i + 4].startswith(f"| {soc0} | DP, paper's problem |"), rows[i + 4]
    assert "Runs not comparable with DP: 0." in text
    assert "| SOC0 | PDQN-TD3 | CD-CS | ECMS | DP |" in text                       # Table 4
    assert "| cycle | SOC0 | PDQN-TD3 | CD-CS | ECMS | ECMS-trip | DP |" in text   # Table 5
    assert "Improvement of PDQN-TD3 over ECMS (corrected cost)" in text
    assert "Improvement of PDQN-TD3 over ECMS-trip (corrected cost)" in text
    for title in ("Engine starts: start cost 0 and 1 g per start",
                  "The absolute difference to the paper", "ECMS simulation of a whole cycle"):
        assert title in text
    report = (quick_run / "report.md").read_text()
    assert text in report
    assert "2360 training steps each on 1xnedc" in report
    assert "/tmp" not in report and str(quick_run) not in report
    discussion = report.split("## Discussion", 1)[1]
    assert discussion.count("ECMS") >= 2 and "per hour of driving" in discussion


def test_soc_figure_draws_ecms_dashed(tmp_path, monkeypatch):
    """The SOC figure has one line per trajectory, ECMS labelled and in its own line style."""
    seen = {}

    def keep(fig, path):
        seen["fig"] = fig
        return path

    monkeypatch.setattr(figures, "_save", keep)
    soc = np.linspace(0.8, 0.3, 50)
    trajs = {k: {"soc": soc, "soc_next": soc - 1e-3, "time_s": np.arange(50.0)}
             for k in ("dp", "pdqn-td3", "cdcs", "ecms")}
    figures.soc_figure(trajs, "t", tmp_path / "soc.png")
    lines = {ln.get_label(): ln for ln in seen["fig"].axes[0].get_lines()}
    assert set(lines) == {"DP", "PDQN-TD3", "CD-CS", "ECMS"}
    styles = {k: (ln.get_linestyle(), ln.get_color()) for k, ln in lines.items()}
    assert sum(v == styles["ECMS"] for v in styles.values()) == 1
    assert lines["ECMS"].get_linestyle() != lines["DP"].get_linestyle()



def test_background_baseline_job_gives_the_inline_numbers(quick_run):
    """compare runs DP and the baselines in spawned processes while the agent trains: a job run
    there (picklable, module level) gives the numbers the quick run computed inline for the same
    job (its calibration rows on 1xNEDC; the quick run's job held 1xWLTC too). (Here at normal
    priority: at compare's, nice 19, the other test worker would starve it;
    test_background_workers_run_at_the_lowest_priority checks that.)"""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from phev_ems.dp import DPConfig
    from phev_ems.report.compare import baseline_job
    from phev_ems.runner import enable_compile_cache

    job = dict(vehicle=None, kind="calibrated", cycles=[("nedc", 1)], trajectories=False,
               dp=DPConfig(soc_points=31, torque_points=31, refine_above_pct=None))
    with ProcessPoolExecutor(1, mp_context=get_context("spawn"),
                             initializer=enable_compile_cache) as pool:
        there = pool.submit(baseline_job, job).result()
    doc = json.loads((quick_run / "summary.json").read_text())
    (case,) = there["cases"]
    assert set(case["rows"]) == {"0.8", "0.3"}
    for soc0, summary in case["rows"].items():
        for key in ("cost_cny", "cost_corrected_cny", "fuel_l", "soc_end"):
            assert summary[key] == doc["calibration"]["nedc"][soc0][key], (soc0, key)


def test_background_workers_run_at_the_lowest_priority():
    """compare's background processes (runner.background_worker_init) run at nice 19, so that
    the training keeps the cores."""
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from phev_ems.runner import background_worker_init

    with ProcessPoolExecutor(1, mp_context=get_context("spawn"),
                             initializer=background_worker_init) as pool:
        assert pool.submit(os.nice, 0).result() == 19
