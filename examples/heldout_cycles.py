"""The trained agent on cycles compare does not run: every case of a compare run plus held-out
cycles, against DP and the causal baselines, as one markdown table (issue #12's table).

    python examples/heldout_cycles.py results --out results/heldout.md   # a compare --out folder
    python examples/heldout_cycles.py results --beside runs/paper --out results/heldout.md

Each seed's best checkpoint (``training/seed_*/best_policy.npz``, chosen on the training cycle,
never on these) is simulated on every case; gaps are to the default DP on the SOC-corrected
cost, as in ``phev-ems compare``. The compare cases are read from its summary.json; only the
held-out cycles are solved here. ``--beside`` adds the policies of a second training (a folder
with ``seed_*/best_policy.npz``: a ``phev-ems train`` run or a sweep trial, e.g. the paper's
observation), simulated on every case, as a second column.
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


def load_policies(folder: Path) -> dict:
    """{seed folder name: policy} of every ``seed_*/best_policy.npz`` in ``folder``."""
    seeds = sorted(Path(folder).glob("seed_*/best_policy.npz"))
    if not seeds:
        raise SystemExit(f"{folder}/seed_*/best_policy.npz: no trained policies")
    return {p.parent.name: load_policy(p) for p in seeds}


def policy_costs(veh, cyc, soc0: float, policies: dict) -> tuple[list, float]:
    """([corrected cost per policy] [CNY], the largest shortfall [s]) on one case."""
    runs = [phev_ems.simulate(veh, cyc, p, soc0).summary for p in policies.values()]
    return [r[KEY] for r in runs], max(r["shortfall_s"] for r in runs)


def _add_beside(row: dict, veh, cyc, soc0: float, beside: dict) -> None:
    """The second training's costs on one case into its row (the shortfall: the largest of
    both trainings)."""
    row["beside"], short = policy_costs(veh, cyc, soc0, beside)
    row["shortfall_s"] = max(row["shortfall_s"], short)


def held_out_rows(veh, policies: dict, beside: dict | None = None) -> dict:
    """{case: {"dp": CNY, baseline: CNY, "pdqn-td3": [CNY per seed], "shortfall_s": max}} (and
    "beside": [CNY per seed] of the second training, if given; the shortfall is then the
    largest of both)."""
    rows = {}
    for name, repeat in HELD_OUT:
        cyc = phev_ems.load_cycle(name, repeat)
        for soc0 in (0.8, 0.3):
            row = {"dp": phev_ems.solve_dp(veh, cyc, soc0, config=DPConfig()).result.summary[KEY]}
            for b in BASELINES:
                row[b] = phev_ems.simulate(veh, cyc, b, soc0).summary[KEY]
            row["pdqn-td3"], row["shortfall_s"] = policy_costs(veh, cyc, soc0, policies)
            if beside:
                _add_beside(row, veh, cyc, soc0, beside)
            rows[f"{cyc.label} (held out)@{soc0}"] = row
            print(f"{cyc.label} SOC0 {soc0}: done", flush=True)
    return rows


def add_beside(veh, rows: dict, summary: dict, beside: dict) -> None:
    """The second training's costs on the compare cases (their cycles from the summary's
    labels), into ``rows`` (the shortfall: the largest of both trainings)."""
    for label, by_soc in summary["runs"].items():
        n, name = label.split("x", 1)
        cyc = phev_ems.load_cycle(name, int(n))
        for soc0 in by_soc:
            _add_beside(rows[f"{label}@{soc0}"], veh, cyc, float(soc0), beside)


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


def _seed_gaps(costs: list, dp: float) -> str:
    g = [_gap(c, dp) for c in costs]
    return f"{np.mean(g):.1f} ({min(g):.1f} to {max(g):.1f})"


def table(rows: dict, beside: str | None = None) -> str:
    """The markdown table; ``beside``: the second training's column header (rows then hold
    "beside")."""
    extra = f" {beside} gap % mean (seeds) |" if beside else ""
    lines = ["| case | SOC0 | PDQN-TD3 gap % mean (seeds) |" + extra + " ECMS-trip % | ECMS % | "
             "CD-CS % | PDQN-TD3 cheaper than ECMS-trip | shortfall s |",
             "|---|---|---|" + ("---|" if beside else "") + "---|---|---|---|---|"]
    gaps, gaps_b, cheaper = [], [], 0
    for case, r in rows.items():
        label, soc0 = case.rsplit("@", 1)
        gaps.append(np.mean([_gap(c, r["dp"]) for c in r["pdqn-td3"]]))
        wins = np.mean(r["pdqn-td3"]) < r["ecms-trip"]
        cheaper += wins
        cell = ""
        if beside:
            gaps_b.append(np.mean([_gap(c, r["dp"]) for c in r["beside"]]))
            cell = f" {_seed_gaps(r['beside'], r['dp'])} |"
        lines.append(f"| {label} | {soc0} | {_seed_gaps(r['pdqn-td3'], r['dp'])} |{cell} "
                     + " | ".join(f"{_gap(r[b], r['dp']):.1f}" for b in BASELINES)
                     + f" | {'yes' if wins else 'no'} | {r['shortfall_s']:g} |")
    lines += ["", f"Mean PDQN-TD3 gap over the {len(rows)} cases: {np.mean(gaps):.1f} %; cheaper "
              f"than ECMS-trip (5-seed mean cost) on {cheaper} of {len(rows)}."]
    if beside:
        lines[-1] += f" {beside}: mean gap {np.mean(gaps_b):.1f} %."
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run", help="a phev-ems compare --out folder (summary.json, training/)")
    ap.add_argument("--out", help="markdown file to write (default: print only)")
    ap.add_argument("--vehicle", help="the vehicle TOML the run used (default: the built-in)")
    ap.add_argument("--beside", help="a second training's folder (seed_*/best_policy.npz), "
                    "e.g. the paper's observation, as a second column")
    args = ap.parse_args()
    run = Path(args.run)
    summary = json.loads((run / "summary.json").read_text())
    veh = phev_ems.load_vehicle(args.vehicle)
    policies = load_policies(run / "training")
    beside = load_policies(Path(args.beside)) if args.beside else None
    header = None
    if beside:
        obs = {p.observation for p in beside.values()}
        header = f"PDQN-TD3 ({', '.join(sorted(obs))} observation)"
    rows = {**compare_rows(summary), **held_out_rows(veh, policies, beside)}
    if beside:
        add_beside(veh, rows, summary, beside)
    how = (f" The column {header} is a second training ({len(beside)} seeds, `--beside "
           f"{Path(args.beside).name}`) simulated on every case." if beside else "")
    command = "RUN" + (" --beside DIR" if beside else "") + " --out FILE"
    text = (f"# PDQN-TD3 on the compare cases and held-out cycles\n\nMade by `python "
            f"examples/heldout_cycles.py {command}` from a `phev-ems compare` run "
            f"({len(policies)} seeds, each seed's best checkpoint on the training cycle). Gaps to "
            f"the default DP on the corrected cost, %.{how}\n\n{table(rows, header)}\n")
    print(text)
    if args.out:
        Path(args.out).write_text(text)


if __name__ == "__main__":
    main()
