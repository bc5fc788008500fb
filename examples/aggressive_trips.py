"""Every strategy on synthetic trips no one tuned on: does the car follow the trace, and how far
from DP? One markdown table (gaps to the default DP on the SOC-corrected cost, seconds of demand
missed).

    python examples/aggressive_trips.py results --out results/aggressive.md  # compare's --out
    python examples/aggressive_trips.py --out aggressive.md                  # baselines only

Two families of seeded one-off trips, made here and never seen by training or by a screen:

* ``smooth`` (:func:`phev_ems.cycles.smooth_trip`, seeds 1-8, 40 min each): stops and cruises
  at random speeds up to 130 km/h, joined by accelerations and decelerations of random strength
  up to 2.15-3.2 m/s^2. More aggressive than any built-in cycle (WLTC's largest acceleration is
  1.6 m/s^2).
* ``noisy`` (:func:`phev_ems.cycles.noisy_trip`, seeds 11 and 12, one hour each): random target
  speeds of 20-110 km/h and stops, approached at up to 1.5 m/s^2 with 0.15 m/s^2 of noise on
  every second's acceleration: the wheel demand changes sign ~45 times per 100 s (WLTC: 8).

Where DP finds no feasible solution (a hard acceleration right after a start at the SOC floor,
beyond what the engine-generator gives), no strategy can follow the trace and the row says so.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

import phev_ems
from phev_ems.cycles import noisy_trip, smooth_trip
from phev_ems.dp import DPConfig, solve_dp_each
from phev_ems.errors import InputError
from phev_ems.rl.policy import load_policy

BASELINES = ("ecms-trip", "ecms", "cdcs")
SOC0S = (0.8, 0.5, 0.3)
KEY = "cost_corrected_cny"


def trips():
    return [smooth_trip(s) for s in range(1, 9)] + [noisy_trip(s) for s in (11, 12)]


def rows_of(veh, policies: dict) -> list:
    rows = []
    for cyc in trips():
        try:
            dps = solve_dp_each(veh, cyc, SOC0S, config=DPConfig())
        except InputError:      # infeasible from the lowest SOC0: solve the others alone
            dps = []
            for soc0 in SOC0S:
                try:
                    dps.append(solve_dp_each(veh, cyc, (soc0,), config=DPConfig())[0])
                except InputError:
                    dps.append(None)
        for soc0, dp in zip(SOC0S, dps):
            row = dict(case=f"{cyc.name} ({cyc.distance_m / 1000:.0f} km)", soc0=soc0,
                       dp=None if dp is None else dp.result.summary[KEY])
            for b in BASELINES:
                s = phev_ems.simulate(veh, cyc, b, soc0).summary
                row[b] = (s[KEY], s["shortfall_s"])
            runs = [phev_ems.simulate(veh, cyc, p, soc0).summary for p in policies.values()]
            row["pdqn-td3"] = [(r[KEY], r["shortfall_s"]) for r in runs]
            rows.append(row)
            print(f"{cyc.name} SOC0 {soc0}: done", flush=True)
    return rows


def _gap(cost, dp):
    return "n/a" if dp is None else f"{(cost - dp) / dp * 100.0:.1f}"


def table(rows: list, n_seeds: int) -> str:
    head = ["trip", "SOC0", "DP"]
    if n_seeds:
        head.append(f"PDQN-TD3 gap % (mean of {n_seeds}) / missed s (sum)")
    head += [f"{b} gap % / missed s" for b in BASELINES]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    missed = {b: 0.0 for b in ("pdqn-td3", *BASELINES)}
    for r in rows:
        cells = [r["case"], f"{r['soc0']:g}",
                 "no feasible solution" if r["dp"] is None else f"{r['dp']:.2f} CNY"]
        if n_seeds:
            costs = [c for c, _ in r["pdqn-td3"]]
            short = sum(s for _, s in r["pdqn-td3"])
            cells.append(f"{_gap(float(np.mean(costs)), r['dp'])} / {short:g}")
            if r["dp"] is not None:
                missed["pdqn-td3"] += short
        for b in BASELINES:
            c, s = r[b]
            cells.append(f"{_gap(c, r['dp'])} / {s:g}")
            if r["dp"] is not None:
                missed[b] += s
        lines.append("| " + " | ".join(cells) + " |")
    feasible = [r for r in rows if r["dp"] is not None]
    lines.append("")
    lines.append(f"Seconds of demand missed on the {len(feasible)} trips DP can follow: "
                 + ", ".join(f"{k} {v:g}" for k, v in missed.items()
                             if k != "pdqn-td3" or n_seeds)
                 + (f" (PDQN-TD3: summed over {n_seeds} seeds)" if n_seeds else "") + ".")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", nargs="?", help="a phev-ems compare --out folder (its policies)")
    ap.add_argument("--out", required=True, help="markdown file to write")
    args = ap.parse_args()
    veh = phev_ems.load_vehicle()
    policies = {}
    if args.run:
        for f in sorted(Path(args.run, "training").glob("seed_*/best_policy.npz")):
            policies[f.parent.name] = load_policy(f)
        if not policies:
            raise SystemExit(f"no training/seed_*/best_policy.npz under {args.run}")
    text = ("# Every strategy on aggressive and noisy synthetic trips\n\n"
            "Made by `python examples/aggressive_trips.py RUN --out FILE` (see its docstring for "
            "the trips). Gaps to the default DP on the corrected cost, %; missed s: seconds of "
            "demand not delivered (`shortfall_s`).\n\n"
            + table(rows_of(veh, policies), len(policies)))
    Path(args.out).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
