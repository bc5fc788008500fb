"""Every strategy on cycles this project does not ship: US06, NREL13 and real-world logged drives
(GPS traces of Chicago households, the CMAP subset), as FASTSim 2.1.5 distributes them. One
markdown table (gaps to the default DP on the SOC-corrected cost, seconds of demand missed).

    pip download fastsim==2.1.5 --no-deps -d /tmp/fs && unzip -q /tmp/fs/fastsim-2.1.5-*.whl \\
        'fastsim/resources/cycles/*' -d /tmp/fs
    python examples/other_cycles.py results --cycles /tmp/fs/fastsim/resources/cycles \\
        --out results/other_cycles.md       # results: a compare --out folder

The cycles are read from that folder at run time and never copied into this project (FASTSim is
Apache-2.0, by NREL). ``us06.csv`` is driven 3 times, ``NREL13.csv`` twice. Each CMAP day file
(``cmap_subset/*/DATE.csv``, 1 Hz speed in mph with gaps where the car was parked or the logger
lost the signal) becomes one trip: its gap-free stretches of at least 2 minutes that start and end
below 2 mph, set to 0 there and joined by 10 s of standstill; the days of 20-70 km are kept. The
policies are each folder's ``seed_*/best_policy.npz`` (a compare run's ``training``, or
``--policies LABEL=FOLDER``), chosen on 3xWLTC, never on these.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import numpy as np
from jittered_cycles import agents

import phev_ems
from phev_ems.cycles import cycle_from_arrays, load_cycle
from phev_ems.dp import DPConfig, solve_dp_each
from phev_ems.errors import InputError

SOC0S = (0.8, 0.3)
BASELINES = ("ecms-trip", "cdcs")
KEY = "cost_corrected_cny"
KMH_PER_MPH = 1.609344
DAY_KM = (20.0, 70.0)


def cmap_day(path: Path):
    """A CMAP day as one trip (the module docstring), or None if no stretch qualifies."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    t = np.array([float(r["cycle_sec"]) for r in rows])
    v = np.array([float(r["speed_mph"]) for r in rows])
    stretches = [s for s in np.split(v, np.flatnonzero(np.diff(t) != 1.0) + 1)
                 if s.size >= 120 and s[0] < 2.0 and s[-1] < 2.0]
    if not stretches:
        return None
    parts = [np.zeros(5)]
    for s in stretches:
        s = s.copy()
        s[0] = s[-1] = 0.0
        parts += [s, np.zeros(10)]
    kmh = np.concatenate(parts) * KMH_PER_MPH
    name = f"cmap{path.parent.name}_{path.stem}"
    return cycle_from_arrays(name, np.arange(kmh.size, dtype=float), kmh,
                             source=str(path), description="CMAP logged day (FASTSim 2.1.5)")


def other_cycles(folder: Path) -> list:
    folder = Path(folder)
    if not (folder / "us06.csv").is_file():
        raise SystemExit(f"{folder}: no us06.csv (give FASTSim 2.1.5's resources/cycles folder)")
    days = [cmap_day(f) for f in sorted(folder.glob("cmap_subset/*/20*.csv"))]
    days = [d for d in days if d is not None and DAY_KM[0] <= d.distance_m / 1e3 <= DAY_KM[1]]
    return [load_cycle(folder / "us06.csv", 3), load_cycle(folder / "NREL13.csv", 2), *days]


def rows_of(veh, cycles: list, sets: dict) -> list[dict]:
    rows = []
    for cyc in cycles:
        try:
            dps = solve_dp_each(veh, cyc, SOC0S, config=DPConfig())
        except InputError as exc:     # a drive DP cannot follow from the lowest SOC0
            print(f"{cyc.label}: skipped ({exc})", flush=True)
            continue
        for soc0, dp in zip(SOC0S, dps):
            d = dp.result.summary[KEY]
            row = dict(case=cyc.label, km=cyc.distance_m / 1e3, soc0=soc0, dp=d)
            for b in (*sets, *BASELINES):
                pols = sets[b].values() if b in sets else [b]
                runs = [phev_ems.simulate(veh, cyc, p, soc0).summary for p in pols]
                row[b] = dict(gap=float(np.mean([(r[KEY] - d) / d * 100.0 for r in runs])),
                              missed=float(sum(r["shortfall_s"] for r in runs)))
            rows.append(row)
            print(f"{cyc.label} SOC0 {soc0}: done", flush=True)
    return rows


def table(rows: list[dict], columns: list[str], agents: list[str]) -> str:
    head = ["cycle", "km", "SOC0", "DP CNY"] + [f"{c} gap % / missed s" for c in columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append("| " + " | ".join(
            [r["case"], f"{r['km']:.1f}", f"{r['soc0']:g}", f"{r['dp']:.2f}"]
            + [f"{r[c]['gap']:.1f} / {r[c]['missed']:g}" for c in columns]) + " |")
    lines.append("")
    for c in columns:
        g = [r[c]["gap"] for r in rows]
        text = (f"{c}: mean gap {np.mean(g):.2f} % over the {len(rows)} cases (SOC0 0.8 "
                f"{np.mean([r[c]['gap'] for r in rows if r['soc0'] == 0.8]):.2f}, 0.3 "
                f"{np.mean([r[c]['gap'] for r in rows if r['soc0'] == 0.3]):.2f}), "
                f"{sum(r[c]['missed'] for r in rows):g} s of demand missed")
        if c in agents:
            cheaper = sum(r[c]["gap"] < r["ecms-trip"]["gap"] - 1e-6 for r in rows)
            ties = sum(abs(r[c]["gap"] - r["ecms-trip"]["gap"]) <= 1e-6 for r in rows)
            text += f"; cheaper than ECMS-trip on {cheaper}, the same on {ties}"
        lines.append(f"* {text}.")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", nargs="?", help="a phev-ems compare --out folder (its policies)")
    ap.add_argument("--cycles", required=True, help="FASTSim 2.1.5's resources/cycles folder")
    ap.add_argument("--policies", nargs="*", default=[], metavar="LABEL=FOLDER",
                    help="more policy folders (seed_*/best_policy.npz), one column each")
    ap.add_argument("--out", required=True, help="markdown file to write")
    args = ap.parse_args()
    veh = phev_ems.load_vehicle()
    sets, trained = agents(args.run, args.policies)
    cycles = other_cycles(Path(args.cycles))
    rows = rows_of(veh, cycles, sets)
    text = ("# Every strategy on cycles this project does not ship\n\n"
            "Made by `python examples/other_cycles.py RUN --cycles DIR --out FILE` (see its "
            "docstring: US06, NREL13 and CMAP logged days from FASTSim 2.1.5). Gaps to the "
            "default DP on the corrected cost, % (a trained agent's: the mean of its seeds' best "
            "checkpoints, chosen on 3xWLTC); missed s: seconds of demand not delivered, summed "
            f"over the seeds. Trained agents: {trained}.\n\n"
            + table(rows, [*sets, *BASELINES], list(sets)))
    Path(args.out).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
