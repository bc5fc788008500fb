"""Every strategy on the standard cycles driven less smoothly: how far from DP when the trace
carries a driver's speed noise? One markdown table (gaps to the default DP on the SOC-corrected
cost, engine starts per 100 km, seconds of demand missed).

    python examples/jittered_cycles.py results --out results/jittered.md    # compare's --out
    python examples/jittered_cycles.py --policies a=runs/x/trials/a b=runs/y/training --out F

Each cycle of issue #12's table (3xWLTC, 5xNEDC, 3xCLTC, 2xUDDS, 2xHWFET) is jittered by
:func:`phev_ems.cycles.jittered` (an AR(1) speed noise of 0.15 and 0.3 m/s, about 0.5 and
1 km/h, correlation time 2 s) with seed 101, a seed no training uses (the agent's
``jitter_copies`` use seeds 1, 2, ...). A standard cycle is smoother than any real drive: on
3xWLTC the wheel demand changes sign 8 times per 100 s, 25 times with 0.3 m/s of noise. DP is
solved on each jittered cycle; the policies are each folder's ``seed_*/best_policy.npz`` (a
compare run's ``training`` folder, a ``phev-ems train`` run or a sweep trial).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from heldout_cycles import load_policies

import phev_ems
from phev_ems.cycles import jittered, load_cycle
from phev_ems.dp import DPConfig, solve_dp_each

CYCLES = (("wltc", 3), ("nedc", 5), ("cltc", 3), ("udds", 2), ("hwfet", 2))
SIGMAS_MPS = (0.15, 0.3)
SEED = 101
SOC0S = (0.8, 0.3)
BASELINES = ("ecms-trip", "cdcs")
KEY = "cost_corrected_cny"


def agents(run: str | None, named: list[str]) -> tuple[dict, str]:
    """The trained agents to run: ({label: {seed folder: policy}}, which policies each label
    holds, by folder name, never path), from a compare run's training folder ("PDQN-TD3") and
    each ``label=folder`` (folders holding ``seed_*/best_policy.npz``)."""
    folders = {"PDQN-TD3": Path(run, "training")} if run else {}
    for n in named:
        label, sep, folder = n.partition("=")
        if not (sep and label and folder):
            raise SystemExit(f"--policies {n!r}: expected LABEL=FOLDER")
        folders[label] = Path(folder)
    sets = {label: load_policies(folder) for label, folder in folders.items()}
    text = "; ".join(f"{k}: the {len(sets[k])} policies of "
                     + ("a compare run" if k == "PDQN-TD3" and run else f"the folder {v.name}")
                     for k, v in folders.items())
    return sets, text


def _per_100km(summary: dict, cyc) -> float:
    return summary["engine_starts"] / (cyc.distance_m / 1e5)


def rows_of(veh, sets: dict, sigmas=SIGMAS_MPS) -> list[dict]:
    rows = []
    for sigma in sigmas:
        for name, repeat in CYCLES:
            cyc = jittered(load_cycle(name, repeat), SEED, sigma)
            dps = solve_dp_each(veh, cyc, SOC0S, config=DPConfig())
            for soc0, dp in zip(SOC0S, dps):
                d = dp.result.summary
                row = dict(case=f"{repeat}x{name}", sigma=sigma, soc0=soc0, dp=d[KEY],
                           dp_starts=_per_100km(d, cyc))
                for b in (*BASELINES, *sets):
                    pols = sets[b].values() if b in sets else [b]
                    runs = [phev_ems.simulate(veh, cyc, p, soc0).summary for p in pols]
                    row[b] = dict(gap=float(np.mean([(r[KEY] - d[KEY]) / d[KEY] * 100.0
                                                     for r in runs])),
                                  starts=float(np.mean([_per_100km(r, cyc) for r in runs])),
                                  missed=float(sum(r["shortfall_s"] for r in runs)))
                rows.append(row)
                print(f"{cyc.name} SOC0 {soc0}: done", flush=True)
    return rows


def table(rows: list[dict], columns: list[str]) -> str:
    head = ["cycle", "noise m/s", "SOC0", "DP CNY (starts/100 km)"] + [
        f"{c} gap % (starts/100 km)" for c in columns]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append("| " + " | ".join(
            [r["case"], f"{r['sigma']:g}", f"{r['soc0']:g}",
             f"{r['dp']:.2f} ({r['dp_starts']:.0f})"]
            + [f"{r[c]['gap']:.1f} ({r[c]['starts']:.0f})" for c in columns]) + " |")
    lines.append("")
    for sigma in sorted({r["sigma"] for r in rows}):
        sub = [r for r in rows if r["sigma"] == sigma]
        lines.append(f"Mean gap over the {len(sub)} cases at {sigma:g} m/s: " + ", ".join(
            f"{c} {np.mean([r[c]['gap'] for r in sub]):.2f} %" for c in columns) + ".")
    missed = {c: sum(r[c]["missed"] for r in rows) for c in columns}
    lines.append("Seconds of demand missed (summed over a column's seeds): "
                 + ", ".join(f"{c} {v:g}" for c, v in missed.items()) + ".")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", nargs="?", help="a phev-ems compare --out folder (its policies)")
    ap.add_argument("--policies", nargs="*", default=[], metavar="LABEL=FOLDER",
                    help="more policy folders (seed_*/best_policy.npz), one column each")
    ap.add_argument("--sigma", type=float, nargs="*", default=list(SIGMAS_MPS),
                    help="speed noise levels [m/s] (default: 0.15 0.3)")
    ap.add_argument("--out", required=True, help="markdown file to write")
    args = ap.parse_args()
    veh = phev_ems.load_vehicle()
    sets, cols = agents(args.run, args.policies)
    rows = rows_of(veh, sets, tuple(args.sigma))
    text = ("# Every strategy on the standard cycles with a driver's speed noise\n\n"
            "Made by `python examples/jittered_cycles.py RUN --out FILE` (see its docstring). "
            "Gaps to the default DP on the corrected cost, % (a trained agent's: the mean of "
            "its seeds' best checkpoints), and engine starts per 100 km. "
            + (f"Trained agents: {cols}.\n\n" if cols else "\n\n")
            + table(rows, [*sets, *BASELINES]))
    Path(args.out).write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
