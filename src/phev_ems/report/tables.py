"""The tables of ``phev-ems compare`` (Markdown), from its summary dictionary.

Every gap to DP is on the SOC-corrected cost (``cost_corrected_cny``): eq. (26) minus the worth of
the energy left above the usable floor, the objective DP minimizes, so that no strategy can beat
DP and the ranking does not depend on where a strategy happens to end its trip.
"""

from __future__ import annotations

import numpy as np

from ..defaults import EVAL_SOC0
from ..dp.gap import GAP_PARTS
from ..dp.study import format_study
from . import paper

NAMES = {"dp": "DP", "dp_paper": "DP, paper's problem", "pdqn-td3": "PDQN-TD3", "cdcs": "CD-CS",
         "ecms": "ECMS", "ecms-trip": "ECMS-trip"}
BASELINES = ("cdcs", "ecms", "ecms-trip")
TABLE3_ORDER = ("pdqn-td3", "cdcs", "ecms", "ecms-trip", "dp", "dp_paper")
NC = "†"
"""Mark on a gap whose run (for PDQN-TD3: any seed) is not comparable with DP."""


def runs_of(row: dict, name: str) -> list[dict]:
    """The summaries of a strategy in a table row (every seed for PDQN-TD3)."""
    x = row.get(name)
    if x is None:
        return []
    return list(x.values()) if name == "pdqn-td3" else [x]


def stat(row: dict, name: str, key: str) -> tuple[float, float]:
    """Mean and standard deviation of ``key`` over a strategy's runs (seeds)."""
    vals = np.array([s[key] for s in runs_of(row, name)], float)
    return float(vals.mean()), float(vals.std())


def gap(cost: float, dp: float) -> float:
    """Gap to DP [%]."""
    return (cost - dp) / dp * 100.0


def gaps(row: dict, name: str) -> np.ndarray:
    """Gap to DP of every run of a strategy on the corrected cost [%]."""
    dp = row["dp"]["cost_corrected_cny"]
    return np.array([gap(s["cost_corrected_cny"], dp) for s in runs_of(row, name)])


def mark(row: dict, name: str) -> str:
    ok = all(x.get("comparable_with_dp", True) for x in runs_of(row, name))
    return "" if ok else f" {NC}"


def _pm(mean: float, std: float, n: int, fmt: str) -> str:
    return f"{mean:{fmt}} +- {std:{fmt}}" if n > 1 else f"{mean:{fmt}}"


def _table3_row(row: dict, name: str, soc0: float) -> str:
    n = len(runs_of(row, name))
    cells = [_pm(*stat(row, name, "cost_cny"), n, ".2f"),
             _pm(*stat(row, name, "cost_corrected_cny"), n, ".2f"),
             _pm(*stat(row, name, "fuel_l"), n, ".3f"),
             f"{stat(row, name, 'soc_end')[0]:.3f}",
             f"{stat(row, name, 'engine_starts_per_100km')[0]:.1f}",
             f"{stat(row, name, 'shortfall_s')[0]:.0f}"]
    g = gaps(row, name)
    cells.append(("0.0" if name == "dp" else _pm(g.mean(), g.std(), n, ".1f")) + mark(row, name))
    p = paper.TABLE3[soc0].get("dp" if name == "dp_paper" else name)
    cells.append(f"{p[0]:.2f} | {p[1]:.2f} | {p[2]:.1f}" if p and name != "dp" else "n/a | n/a | n/a")
    return f"| {soc0} | {NAMES[name]} | " + " | ".join(cells) + " |"


def table3(summary: dict, wl: str) -> list[str]:
    lines = [f"### Table 3: cost on {wl} (ours beside the paper)", "",
             "| SOC0 | strategy | cost CNY (eq. 26) | corrected CNY | fuel L | SOC end | "
             "starts /100 km | shortfall s | gap to DP % (corrected) | paper cost CNY | "
             "paper fuel L | paper gap % |", "|" + "---|" * 12]
    for soc0 in EVAL_SOC0:
        row = summary[wl][str(soc0)]
        lines += [_table3_row(row, name, soc0) for name in TABLE3_ORDER if name in row]
    n_out = sum(not x.get("comparable_with_dp", True) for lab in summary
                for row in summary[lab].values() for name in ("pdqn-td3", *BASELINES)
                for x in runs_of(row, name))
    lines += ["", "Every strategy is held to the vehicle's usable SOC window by the battery model, "
              "and DP solves exactly that problem: the same window, the same model (engine starts "
              "included), and the SOC-corrected cost as its objective. \"DP, paper's problem\" is "
              "DP on eq. (26) alone with the terminal constraint SOC_N >= the floor (the paper's "
              f"DP), a second reference. Runs not comparable with DP: {n_out}"
              + (f" (marked {NC})." if n_out else "."), ""]
    for base in BASELINES:
        lines += _improvement(summary, wl, base)
    return lines


def _improvement(summary: dict, wl: str, base: str) -> list[str]:
    """Corrected-cost reduction of PDQN-TD3 (mean over seeds) relative to ``base`` [%]."""
    def pct(s):
        row = summary[wl][str(s)]
        return (1 - stat(row, "pdqn-td3", "cost_corrected_cny")[0]
                / row[base]["cost_corrected_cny"]) * 100

    def note(s):
        ref = paper.IMPROVEMENT_OVER_CDCS.get(s) if base == "cdcs" else None
        return f" (paper {ref:.1f} %)" if ref is not None else ""

    tail = "" if base == "cdcs" else " (not in the paper)"
    return [f"Improvement of PDQN-TD3 over {NAMES[base]} (corrected cost): " + ", ".join(
        f"SOC0 {s}: {pct(s):.1f} %{note(s)}" for s in EVAL_SOC0) + tail, ""]


def table4(summary: dict, wl: str) -> list[str]:
    lines = [f"### Table 4: clutch engagement share on {wl} [% of steps]", "",
             "| SOC0 | PDQN-TD3 | CD-CS | ECMS | DP | paper PDQN-TD3 | paper CD-CS | paper DP |",
             "|" + "---|" * 8]
    for soc0 in EVAL_SOC0:
        row = summary[wl][str(soc0)]
        m, s = stat(row, "pdqn-td3", "clutch_engaged_pct")
        p = paper.TABLE4[soc0]
        lines.append(f"| {soc0} | {m:.1f} +- {s:.1f} | {row['cdcs']['clutch_engaged_pct']:.1f} | "
                     f"{row['ecms']['clutch_engaged_pct']:.1f} | "
                     f"{row['dp']['clutch_engaged_pct']:.1f} | {p['pdqn-td3']:.1f} | "
                     f"{p['cdcs']:.1f} | {p['dp']:.1f} |")
    return lines + [""]


def table5(summary: dict, wl: str) -> list[str]:
    lines = ["### Table 5: generalization without retraining (corrected cost CNY, gap to DP %)", "",
             "| cycle | SOC0 | PDQN-TD3 | CD-CS | ECMS | ECMS-trip | DP | PDQN gap % | "
             "CD-CS gap % | ECMS gap % | ECMS-trip gap % | paper PDQN / CD-CS / DP (eq. 26) |",
             "|" + "---|" * 12]
    for label in (k for k in summary if k != wl):
        for soc0 in EVAL_SOC0:
            row = summary[label][str(soc0)]
            m, s = stat(row, "pdqn-td3", "cost_corrected_cny")
            p = paper.TABLE5.get(label, {}).get(soc0)
            ptxt = f"{p['pdqn-td3']:.2f} / {p['cdcs']:.2f} / {p['dp']:.2f}" if p else "n/a"
            g = {n: gaps(row, n).mean() for n in ("pdqn-td3", *BASELINES)}
            lines.append(
                f"| {label} | {soc0} | {m:.2f} +- {s:.2f} | {row['cdcs']['cost_corrected_cny']:.2f}"
                f" | {row['ecms']['cost_corrected_cny']:.2f}"
                f" | {row['ecms-trip']['cost_corrected_cny']:.2f} | {row['dp']['cost_corrected_cny']:.2f}"
                f" | {g['pdqn-td3']:.1f}{mark(row, 'pdqn-td3')} | {g['cdcs']:.1f}"
                f"{mark(row, 'cdcs')} | {g['ecms']:.1f}{mark(row, 'ecms')} | "
                f"{g['ecms-trip']:.1f}{mark(row, 'ecms-trip')} | {ptxt} |")
    return lines + [""]


def starts_table(summary: dict, no_starts: dict, start_fuel_g: float) -> list[str]:
    """The engine-start study: every case at start cost 0 and at the vehicle's default."""
    lines = [f"### Engine starts: start cost 0 and {start_fuel_g:g} g per start", "",
             "| cycle | SOC0 | strategy | corrected CNY (0 / default) | fuel L (0 / default) | "
             "starts /100 km (0 / default) | median on-run s (0 / default) | gap to DP % "
             "(0 / default) |", "|" + "---|" * 8]
    for label in summary:
        for soc0 in EVAL_SOC0:
            a, b = no_starts[label][str(soc0)], summary[label][str(soc0)]
            for name in ("dp", "ecms", "ecms-trip", "cdcs", "pdqn-td3"):
                cell = []
                for key, fmt in (("cost_corrected_cny", ".2f"), ("fuel_l", ".3f"),
                                 ("engine_starts_per_100km", ".1f"),
                                 ("engine_on_run_median_s", ".0f")):
                    cell.append(f"{stat(a, name, key)[0]:{fmt}} / {stat(b, name, key)[0]:{fmt}}")
                cell.append(f"{gaps(a, name).mean():.1f} / {gaps(b, name).mean():.1f}")
                lines.append(f"| {label} | {soc0} | {NAMES[name]} | " + " | ".join(cell) + " |")
    return lines + [""]


def gap_table(by_step: dict) -> list[str]:
    """Where the gap to DP accrues: each strategy's gap split by kind of step (compare's
    ``gap_by_step``, :func:`phev_ems.dp.gap.gap_breakdown`)."""
    lines = []
    for label, rows in by_step.items():
        lines += [f"### Where the gap to DP accrues ({label})", "",
                  "Each step's cost beyond DP's best from the state the strategy was in (DP's "
                  "advantage of its action: its cost plus DP's cost-to-go after it, minus DP's "
                  "cost-to-go before it); the steps' sum is the gap to DP. In % of DP's cost, "
                  "by kind of step: those that start the engine, those that stop it, the others "
                  "by mode (clutched: parallel and engine direct drive; braking: energy "
                  "recovery and mechanical braking). PDQN-TD3: the mean of its seeds. A part can "
                  "be slightly negative: DP's cost-to-go is interpolated between its SOC grid "
                  "points, least exactly just above the SOC floor, where a strategy that holds "
                  "charge at the floor spends many steps.", "",
                  "| SOC0 | strategy | gap % | starts | stops | EV | series | clutched | braking "
                  "| starts per trip |", "|" + "---|" * 10]
        for soc0, parts in rows.items():
            for name in ("dp", "cdcs", "ecms", "ecms-trip", "pdqn-td3"):
                b = parts[name]
                cells = " | ".join(f"{b[p]:.2f}" for p in GAP_PARTS)
                lines.append(f"| {soc0} | {NAMES[name]} | {b['gap_pct']:.2f} | {cells} | "
                             f"{b['steps']['starts']:.0f} |")
        lines.append("")
    return lines


def calibration_table(summary: dict, calib: dict) -> list[str]:
    """The absolute difference to the paper: DP (paper's problem) per hour of driving, and DP on
    the paper-calibrated vehicle beside the paper's DP."""
    lines = ["### The absolute difference to the paper (DP, eq. 26)", "",
             "| cycle | SOC0 | paper DP CNY | our DP CNY | difference CNY/h | calibrated DP CNY | "
             "calibrated fuel L | paper fuel L |", "|" + "---|" * 8]
    for label in summary:
        for soc0 in EVAL_SOC0:
            ours = summary[label][str(soc0)].get("dp_paper") or summary[label][str(soc0)]["dp"]
            p = (paper.TABLE3[soc0]["dp"][0] if label == next(iter(summary))
                 else paper.TABLE5.get(label, {}).get(soc0, {}).get("dp"))
            pf = paper.TABLE3[soc0]["dp"][1] if label == next(iter(summary)) else None
            c = calib.get(label, {}).get(str(soc0))
            hours = ours["duration_s"] / 3600.0 if "duration_s" in ours else np.nan
            diff = f"{(p - ours['cost_cny']) / hours:.2f}" if p and hours > 0 else "n/a"
            lines.append(f"| {label} | {soc0} | {p if p else 'n/a'} | {ours['cost_cny']:.2f} | "
                         f"{diff} | {c['cost_cny']:.2f} | {c['fuel_l']:.3f} | "
                         f"{pf if pf else 'n/a'} |" if c else
                         f"| {label} | {soc0} | {p} | {ours['cost_cny']:.2f} | {diff} | | | |")
    return lines + [""]


def compute_table(timings: dict, n_controls: int) -> list[str]:
    lines = ["### Compute cost (this machine)", "", "| step | wall time |", "|---|---|"]
    if "training_s" in timings:
        lines.append(f"| PDQN-TD3 training, all seeds | {timings['training_s']:.0f} s |")
    lines += [f"| DP solve (backward + forward + replay, incl. compilation), mean per case | "
              f"{timings['dp_solve_s_mean']:.2f} s |",
              f"| PDQN-TD3 simulation of a whole cycle, mean | "
              f"{timings['simulate_s_mean'] * 1000:.1f} ms |",
              f"| ECMS simulation of a whole cycle ({n_controls} controls per step), mean | "
              f"{timings['simulate_ecms_s_mean'] * 1000:.1f} ms |", "",
              "DP needs the whole future speed trace and a full backward pass before the car "
              "moves; the trained policy is three small matrix products per step, ECMS a search "
              "over DP's control grid at the current SOC only. DP, the baselines and the grid "
              "study run in low-priority background processes beside the training (their times "
              "include waiting for a core); `python benchmarks/bench.py` times DP alone.", ""]
    return lines


def make_tables(doc: dict) -> str:
    """All tables of a compare run (its summary.json as a dictionary)."""
    summary, meta = doc["runs"], doc["meta"]
    wl = next(iter(summary))
    lines = table3(summary, wl) + table4(summary, wl) + table5(summary, wl)
    if doc.get("no_starts"):
        lines += starts_table(summary, doc["no_starts"], meta.get("start_fuel_g", 0.0))
    if doc.get("gap_by_step"):
        lines += gap_table(doc["gap_by_step"])
    if doc.get("calibration"):
        lines += calibration_table(summary, doc["calibration"])
    lines += compute_table(meta["timings"], 2 * meta["ecms"]["torque_points"])
    lines += ["### DP grid study (convergence evidence)", "",
              "DP on the first cycle of Table 3 from SOC0 0.8 on several grids (in the full run "
              "the default 241 x 121, its SOC grid halved twice and its torque grid once): how "
              "far the reference cost moves with the grid. Each grid is solved once; "
              "`phev-ems dp-study` also times them.", "",
              format_study(doc["dp_study"])]
    return "\n".join(lines)
