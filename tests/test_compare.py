"""`phev-ems compare --quick` end to end: files, keys, tables, figures, DP cheapest."""

import json
import re

import pytest

from phev_ems.cli import main
from phev_ems.simulation import SUMMARY_KEYS


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    assert main(["compare", "--quick", "--seeds", "0,1", "--out", str(out)]) == 0
    return out


def test_every_file_written(quick_run):
    for name in ("summary.json", "tables.md", "report.md", "cycles.png", "training_return.png",
                 "soc_wltc_0.8.png", "soc_wltc_0.3.png", "engine_points_wltc_0.8.png",
                 "engine_points_wltc_0.3.png", "motor_points_wltc_0.8.png",
                 "motor_points_wltc_0.3.png"):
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
    runs = doc["runs"]
    assert set(runs) == {"wltc", "nedc"}  # quick: 1x each
    for label, by_soc in runs.items():
        assert set(by_soc) == {"0.8", "0.3"}
        for soc0, row in by_soc.items():
            assert set(row) == {"dp", "cdcs", "pdqn-td3"}
            assert set(row["pdqn-td3"]) == {"0", "1"}
            for s in [row["dp"], row["cdcs"], *row["pdqn-td3"].values()]:
                assert set(SUMMARY_KEYS) <= set(s)
            assert {"dp_cost_cny", "dp_replay_error_pct"} <= set(row["dp"])
            # DP is the cheapest of every run that solved its problem (same SOC window,
            # demand met); runs that left the window are flagged, never silently compared.
            for s in [row["cdcs"], *row["pdqn-td3"].values()]:
                assert isinstance(s["comparable_with_dp"], bool)
                if s["comparable_with_dp"]:
                    assert row["dp"]["cost_cny"] <= s["cost_cny"] + 1e-6, (label, soc0, s)
            # CD-CS dips a little below 0.3 (its hysteresis), and DP still beats it.
            assert row["dp"]["cost_cny"] <= row["cdcs"]["cost_cny"]
    assert doc["meta"]["quick"] is True
    assert doc["dp_study"] and "cost_cny" in doc["dp_study"][0]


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
