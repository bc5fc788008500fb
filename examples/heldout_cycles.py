"""The trained agent on cycles compare does not run: every case of a compare run plus held-out
cycles, against DP and the causal baselines, as one markdown table (issue #12's table).

    python examples/heldout_cycles.py results --out results/heldout.md   # a compare --out folder

Each seed's best checkpoint (``training/seed_*/best_policy.npz``, chosen on the training cycle,
never on these) is simulated on every case; gaps are to the default DP on the SOC-corrected
cost, as in ``phev-ems compare``. The compare cases are read from its summary.json; only the
held-out cycles are solved here.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

import phev_ems
from phev_ems.dp import DPConfig
from phev_ems.rl.policy import load_policy

HELD_OUT = (("udds", 2), ("hwfet", 2))
BASELINES = ("ecms-trip", "ecms", "cdcs")
KEY = "cost_corrected_cny"


def _gap(cost: float, dp: float) -> float:
    return (cost - dp) / dp * 100.0


def held_out_rows(veh, policies: dict) -> dict:
    """{case: {"dp": CNY, baseline: CNY, "pdqn-td3": [CNY per seed], "shortfall_s": max}}."""
    rows = {}
    for name, repeat in HELD_OUT:
        cyc = phev_ems.load_cycle(name, repeat)
        for soc0 in (0.8, 0.3):
            row = {"dp": phev_ems.solve_dp(veh, cyc, soc0, config=DPConfig()).result.summary[KEY]}
            for b in BASELINES:
                row[b] = phev_ems.simulate(veh, cyc, b, soc0).summary[KEY]
            runs = [phev_ems.simulate(veh, cyc, p, soc0).summary for p in policies.values()]
            row["pdqn-td3"] = [r[KEY] for r in runs]
            row["shortfall_s"] = max(r["shortfall_s"] for r in runs)
            rows[f"{cyc.label} (held out)@{soc0}"] = row
            print(f"{cyc.label} SOC0 {soc0}: done", flush=True)
    return rows


def compare_rows(summary: dict) -> dict:
    rows = {}
    for label, by_soc in summary["runs"].items():
        for soc0, r in by_soc.items():
            pol = list(r["pdqn-td3"].values())
            rows[f"{label}@{soc0}"] = dict(
                dp=r["dp"][KEY], **{b: r[b][KEY] for b in BASELINES},
                **{"pdqn-td3": [p[KEY] for p in pol],
                   "shortfall_s": max(p["shortfall_s"] for p in pol)})
    return rows


def table(rows: dict) -> str:
    lines = ["| case | SOC0 | PDQN-TD3 gap % mean (seeds) | ECMS-trip % | ECMS % | CD-CS % | "
             "PDQN-TD3 cheaper than ECMS-trip | shortfall s |", "|---|---|---|---|---|---|---|---|"]
    gaps, cheaper = [], 0
    for case, r in rows.items():
        label, soc0 = case.rsplit("@", 1)
        g = [_gap(c, r["dp"]) for c in r["pdqn-td3"]]
        gaps.append(np.mean(g))
        wins = np.mean(r["pdqn-td3"]) < r["ecms-trip"]
        cheaper += wins
        lines.append(f"| {label} | {soc0} | {np.mean(g):.1f} ({min(g):.1f} to {max(g):.1f}) | "
                     + " | ".join(f"{_gap(r[b], r['dp']):.1f}" for b in BASELINES)
                     + f" | {'yes' if wins else 'no'} | {r['shortfall_s']:g} |")
    lines += ["", f"Mean PDQN-TD3 gap over the {len(rows)} cases: {np.mean(gaps):.1f} %; cheaper "
              f"than ECMS-trip (5-seed mean cost) on {cheaper} of {len(rows)}."]
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a phev-ems compare --out folder (summary.json, training/)")
    ap.add_argument("--out", help="markdown file to write (default: print only)")
    ap.add_argument("--vehicle", help="the vehicle TOML the run used (default: the built-in)")
    args = ap.parse_args()
    run = Path(args.run)
    summary = json.loads((run / "summary.json").read_text())
    veh = phev_ems.load_vehicle(args.vehicle)
    seeds = sorted(run.glob("training/seed_*/best_policy.npz"))
    if not seeds:
        raise SystemExit(f"{run}/training/seed_*/best_policy.npz: no trained policies")
    policies = {p.parent.name: load_policy(p) for p in seeds}
    rows = {**compare_rows(summary), **held_out_rows(veh, policies)}
    text = (f"# PDQN-TD3 on the compare cases and held-out cycles\n\nMade by `python "
            f"examples/heldout_cycles.py RUN --out FILE` from a `phev-ems compare` run "
            f"({len(policies)} seeds, each seed's best checkpoint on the training cycle). Gaps to "
            f"the default DP on the corrected cost, %.\n\n{table(rows)}\n")
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
