"""How close to DP the agent could come with its own actions: the DP teacher acting alone.

    python examples/teacher_ceiling.py --out docs/results/teacher_ceiling.md
    python examples/teacher_ceiling.py --cycles wltc:3 udds:2 --soc0 0.8 --points 21

The agent's teacher (``phev_ems.rl.env.teacher_action``, training only) picks, at every state,
the action of the agent's own action space (EV, series on ``--points`` levels, clutched on
``--points`` torques, decoded by the agent's rules: the projection, the charging hysteresis and
the reserves) with the best one-step DP advantage: the step's cost plus DP's cost-to-go of the
whole trip after it. Here it drives each case from its start with a trip that is the whole
cycle; its actions are then replayed through the common simulator (``ActionSequence``), so the
cost is the simulator's, as for every strategy. Gaps are to the default DP on the SOC-corrected
cost, as in ``phev-ems compare``.

The teacher knows the whole trip (DP's cost-to-go of this very cycle), which no causal strategy
does. Its gap is therefore what the agent's action space and rules cost on that case: a floor
for the trained agent, whose remaining gap is what it does not know or did not learn. It can
come out a little below 0: DP's own grid error (docs/results/dp_convergence.md, up to ~0.1 %
at the default 241 SOC points), which the teacher's one step on the exact SOC escapes.
A cycle the car cannot drive from every SOC of its window (a burst beyond the engine's and the
floor battery's power) has no DP potential, and its cases are skipped with the reason.
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

import phev_ems
from phev_ems.dp import DPConfig
from phev_ems.errors import InputError
from phev_ems.rl import env as E
from phev_ems.rl.config import Config
from phev_ems.simulation import check_soc0
from phev_ems.strategies.replay import ActionSequence

CASES = ("wltc:3", "nedc:5", "cltc:3", "udds:2", "hwfet:2")
KEY = "cost_corrected_cny"


def teacher_actions(veh, cyc, soc0: float, points: int = 11, settings=None):
    """The teacher's engine torque request [N m] and clutch (0/1) at every step of ``cyc`` from
    SOC0 ``soc0``, the trip being the whole cycle (``settings``: the environment's, default the
    training's; its trip ends and random starts are not used here)."""
    env = replace(settings or Config().env, trip_ends=1, trip_start_max=0.0, shaping="dp")
    torque, clutch, _ = E.teacher_drive(E.make_env_params(veh, cyc, env), soc0, points)
    return torque, clutch


def ceiling_row(veh, cyc, soc0: float, points: int = 11, settings=None) -> dict:
    """{"dp": CNY, "teacher": CNY, "gap_pct", "starts", "dp_starts", "shortfall_s"} on one case:
    the teacher's actions replayed through the simulator against the default DP
    (``settings``: as for :func:`teacher_actions`)."""
    dp = phev_ems.solve_dp(veh, cyc, soc0, config=DPConfig()).result.summary
    actions = ActionSequence.from_arrays(*teacher_actions(veh, cyc, soc0, points, settings))
    run = phev_ems.simulate(veh, cyc, actions, soc0).summary
    return dict(dp=dp[KEY], teacher=run[KEY], gap_pct=(run[KEY] - dp[KEY]) / dp[KEY] * 100.0,
                starts=run["engine_starts"], dp_starts=dp["engine_starts"],
                shortfall_s=run["shortfall_s"])


def table(rows: dict, points: int) -> str:
    lines = ["| case | SOC0 | DP CNY | teacher CNY | teacher gap % | starts (DP) | shortfall s |",
             "|---|---|---|---|---|---|---|"]
    for (label, soc0), r in rows.items():
        lines.append(f"| {label} | {soc0} | {r['dp']:.3f} | {r['teacher']:.3f} | "
                     f"{r['gap_pct']:.2f} | {r['starts']} ({r['dp_starts']}) | "
                     f"{r['shortfall_s']:g} |")
    gaps = [r["gap_pct"] for r in rows.values()]
    lines += ["", f"The teacher ({points} points a parameter) over the {len(rows)} cases: mean gap "
              f"{np.mean(gaps):.2f} %, largest {max(gaps):.2f} %."]
    return "\n".join(lines)


def parse_case(text: str) -> tuple[str, int]:
    name, _, rep = text.partition(":")
    try:
        repeat = int(rep or 1)
    except ValueError:
        raise SystemExit(f"--cycles: {text!r} is not NAME or NAME:REPEAT") from None
    if repeat < 1:
        raise SystemExit(f"--cycles: the repeat of {text!r} must be >= 1")
    return name, repeat


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cycles", nargs="+", default=list(CASES), metavar="NAME[:REPEAT]",
                    help="built-in cycles or cycle files, each with its repeat (default: "
                         + " ".join(CASES) + ")")
    ap.add_argument("--soc0", nargs="+", type=float, default=[0.8, 0.3])
    ap.add_argument("--points", type=int, default=Config().teacher_points,
                    help="levels per parameter of the teacher's search (default: the training's)")
    ap.add_argument("--vehicle", help="a vehicle TOML (default: the built-in)")
    ap.add_argument("--out", help="markdown file to write (default: print only)")
    args = ap.parse_args()
    if args.points < 2:
        raise SystemExit("--points must be >= 2")
    veh = phev_ems.load_vehicle(args.vehicle)
    for soc0 in args.soc0:
        try:
            check_soc0(soc0, veh)
        except InputError as exc:
            raise SystemExit(f"--soc0: {exc}") from None
    rows = {}
    cycles = []
    for text in args.cycles:
        try:
            cycles.append(phev_ems.load_cycle(*parse_case(text)))
        except InputError as exc:
            raise SystemExit(f"--cycles: {exc}") from None
    for cyc in cycles:
        for soc0 in args.soc0:
            try:
                rows[(cyc.label, soc0)] = r = ceiling_row(veh, cyc, soc0, args.points)
            except InputError as exc:   # e.g. a cycle DP's potential cannot follow from every SOC
                print(f"{cyc.label} SOC0 {soc0}: skipped ({exc})", flush=True)
                continue
            print(f"{cyc.label} SOC0 {soc0}: teacher {r['gap_pct']:.2f} % above DP", flush=True)
    if not rows:
        raise SystemExit("no case could be solved")
    text = ("# The DP teacher acting alone\n\n"
            "Made by `python examples/teacher_ceiling.py` (its docstring). The agent's teacher, "
            "DP's best one-step action among the agent's own actions and rules, drives each "
            "whole cycle; its actions are replayed through the simulator. Gaps to the default "
            "DP on the SOC-corrected cost: what the agent's action space costs with DP's "
            "knowledge of the trip, a floor for the trained agent.\n\n"
            + table(rows, args.points) + "\n")
    print(text)
    if args.out:
        Path(args.out).write_text(text)
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
