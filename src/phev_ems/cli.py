"""The ``phev-ems`` command line. Bad input gives a one-line message and exit status 2."""

from __future__ import annotations

import argparse
import sys

from .cli_args import Parser, number, positive_int
from .defaults import ALGOS, PAPER_SOC_LOW, SOC_POINTS, TORQUE_POINTS
from .errors import InputError


def _cmd_cycles(args) -> int:
    from .cycles import BUILTIN_CYCLES, load_cycle

    print(f"{'name':<7} {'duration [s]':>12} {'distance [km]':>14} {'max speed [km/h]':>17}  description")
    for name in BUILTIN_CYCLES:
        c = load_cycle(name)
        print(f"{name:<7} {c.duration_s:>12.0f} {c.distance_m / 1000:>14.3f} "
              f"{c.max_speed_mps * 3.6:>17.1f}  {c.description}")
    return 0


def format_summary(s: dict) -> str:
    lines = [f"{s['strategy']} on {s['repeat']}x{s['cycle']} from SOC {s['soc0']:.3f}"]
    rows = [
        ("distance", f"{s['distance_km']:.2f} km"),
        ("cost", f"{s['cost_cny']:.3f} CNY"),
        ("fuel", f"{s['fuel_l']:.3f} L ({s['fuel_l_per_100km']:.2f} L/100 km)"),
        ("electricity (battery)", f"{s['electricity_kwh']:.3f} kWh"),
        ("SOC end / min / max", f"{s['soc_end']:.3f} / {s['soc_min']:.3f} / {s['soc_max']:.3f}"),
        ("clutch engaged", f"{s['clutch_engaged_pct']:.1f} % of steps"),
        ("engine on", f"{s['engine_on_pct']:.1f} % of steps, {s['engine_starts']} starts"),
        ("demand shortfall", f"{s['shortfall_s']:.0f} s"),
        ("wall time", f"{s['wall_s']:.3f} s"),
    ]
    for key in ("dp_cost_cny", "dp_replay_error_pct"):
        if key in s:
            rows.append((key, f"{s[key]:.4f}"))
    if "gap_to_dp" in s:
        g = s["gap_to_dp"]
        rows.append(("gap to DP (corrected)", f"{g['gap_pct']:.2f} % of DP's "
                     f"{g['dp_cost_cny']:.3f} CNY, of which:"))
        rows += [(f"  {GAP_LABELS[p]}", f"{g[p]:+.2f} % ({g['steps'][p]} steps)")
                 for p in GAP_LABELS]
    lines += [f"  {k:<22} {v}" for k, v in rows]
    return "\n".join(lines)


GAP_LABELS = {"starts": "engine starts", "stops": "engine stops", "ev": "EV", "series": "series",
              "clutched": "clutched", "braking": "braking"}
"""How ``simulate --gap`` names the kinds of steps of phev_ems.dp.gap.GAP_PARTS."""


NUMERIC_KEYS = ("soc_end", "soc_min", "soc_max", "distance_km", "fuel_l", "fuel_l_per_100km",
                "electricity_kwh", "cost_cny", "shortfall_s", "dp_cost_cny", "dp_replay_error_pct")
"""Summary values that must be finite for a result (else an error, never exit status 0)."""


def provenance(veh, vehicle_file, cycle) -> dict:
    """What a written summary records of its inputs: vehicle (name, file, fingerprint), the
    cycle's source and the package version."""
    from . import __version__, machine
    from .runfolder import display_path, vehicle_fingerprint

    return dict(vehicle=dict(name=veh.name, file=display_path(vehicle_file) if vehicle_file
                             else "built-in", fingerprint=vehicle_fingerprint(veh)),
                cycle_source=cycle.source, phev_ems_version=__version__,
                computed_on=machine.describe())


def _cmd_simulate(args) -> int:
    from dataclasses import replace

    from .cycles import load_cycle
    from .runfolder import check_out_dir, dumps, require_finite
    from .simulation import check_soc0, simulate
    from .strategies import get_strategy
    from .vehicle import load_vehicle

    if args.out:
        check_out_dir(args.out)
    soc0 = check_soc0(args.soc0)
    cycle = load_cycle(args.cycle, args.repeat)
    if args.jitter is not None:
        from .cycles import jittered

        cycle = jittered(cycle, 101 if args.jitter_seed is None else args.jitter_seed,
                         args.jitter)
    elif args.jitter_seed is not None:
        raise InputError("--jitter-seed seeds the noise of --jitter (give --jitter M_PER_S)")
    veh = load_vehicle(args.vehicle)
    name = args.strategy.strip().lower()
    if name == "dp" and args.gap:
        raise InputError("--gap splits a strategy's gap to DP by step; DP's own is ~0 "
                         "(run another --strategy)")
    if name != "dp" and args.terminal_soc != "min":
        raise InputError("--terminal-soc is a DP setting (--strategy dp)")
    if name == "dp":
        from .dp import DPConfig, solve_dp

        cfg = DPConfig(soc_points=args.soc_points, torque_points=args.torque_points,
                       terminal=args.terminal_soc, interpolation=args.interpolation)
        result = solve_dp(veh, cycle, soc0, config=cfg, progress=not args.json).result
    elif name in ALGOS:
        if not args.policy:
            raise InputError(f"--strategy {name} needs --policy FILE (a trained policy.npz)")
        from .rl.policy import load_policy

        result = simulate(veh, cycle, load_policy(args.policy), soc0)
    else:
        if args.policy:
            raise InputError(f"--policy is for the trained strategies ({', '.join(ALGOS)}), not "
                             f"for --strategy {args.strategy}")
        result = simulate(veh, cycle, get_strategy(args.strategy.strip()), soc0)
    require_finite(result.summary, NUMERIC_KEYS, f"{args.strategy} on {cycle.label}")
    s = dict(result.summary, **provenance(veh, args.vehicle, cycle))
    if args.gap:
        s["gap_to_dp"], advantages = _gap_to_dp(veh, cycle, soc0, result, args.json)
    if s["shortfall_s"] > 0:
        print(f"warning: the vehicle could not meet the demand on {s['shortfall_s']:.0f} s of the "
              "cycle (speed or acceleration beyond its limits)", file=sys.stderr)
    if args.out:
        replace(result, summary=s).write(args.out)
        if args.gap:
            _write_gap(args.out, s, result.trajectory, advantages)
    if args.json:
        print(dumps(s), end="")
    else:
        print(format_summary(s))
        if args.out:
            print(f"wrote {args.out}/summary.json, trajectory.csv"
                  + (", gap.csv" if args.gap else "") + " and PNG plots")
    return 0


def _gap_to_dp(veh, cycle, soc0, result, quiet: bool):
    """``simulate --gap``: DP (the default problem) on the same vehicle, cycle and SOC0; the
    run's gap to it split by kind of step (phev_ems.dp.gap.gap_breakdown) and DP's advantage of
    each step [CNY]."""
    from .dp import solve_dp
    from .dp.gap import gap_breakdown, step_advantages_cny

    if result.summary["shortfall_s"] > 0:
        raise InputError("--gap: the run missed the demand, so it did not solve DP's problem "
                         "and has no gap to DP")
    sol = solve_dp(veh, cycle, soc0, progress=not quiet)
    adv = step_advantages_cny(sol, result.trajectory)
    return (dict(gap_breakdown(sol, result.trajectory, adv), dp_cost_cny=float(sol.dp_cost_cny)),
            adv)


def _write_gap(out_dir, s: dict, trajectory: dict, adv):
    """``simulate --gap --out``: gap.csv (per step: time, DP's advantage of the step and its
    running sum [CNY]) and gap.png (the running sum above the speed trace)."""
    from pathlib import Path

    import numpy as np

    from .report.figures import gap_figure

    out = Path(out_dir)
    t = np.asarray(trajectory["time_s"], float)
    cum = np.cumsum(adv)
    rows = "".join(f"{a:g},{b:.9g},{c:.9g}\n" for a, b, c in zip(t, adv, cum))
    (out / "gap.csv").write_text("time_s,dp_advantage_cny,cumulative_cny\n" + rows)
    gap_figure({s["strategy"]: trajectory}, {s["strategy"]: cum},
               f"Where the gap to DP accrues, {s['repeat']}x{s['cycle']}, SOC0 {s['soc0']:g}",
               out / "gap.png")


def build_parser() -> argparse.ArgumentParser:
    p = Parser(prog="phev-ems", description="Energy management of a DM-i plug-in hybrid.")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)

    c = sub.add_parser("cycles", help="list the built-in drive cycles")
    c.set_defaults(func=_cmd_cycles)

    s = sub.add_parser("simulate", help="run one strategy over a drive cycle")
    s.add_argument("--strategy", default="cdcs", help="cdcs, ecms, ecms-trip, ev-only, dp, pdqn-td3 (with "
                   "--policy), or your own: FILE.py:NAME or package.module:NAME")
    s.add_argument("--cycle", default="wltc", help="built-in name (phev-ems cycles) or CSV file "
                   "(time_s,speed_kmh[,grade_pct], uniform step)")
    s.add_argument("--repeat", type=positive_int, default=1, help="number of back-to-back cycles")
    s.add_argument("--jitter", type=number, default=None, metavar="M_PER_S",
                   help="drive the cycle less smoothly: add a seeded speed noise of this standard "
                        "deviation [m/s] (0.3: about 1 km/h; phev_ems.cycles.jittered)")
    s.add_argument("--jitter-seed", type=int, default=None, metavar="N",
                   help="seed of --jitter's noise (default 101)")
    s.add_argument("--soc0", type=number, default=0.8, help="initial state of charge in (0, 1)")
    s.add_argument("--vehicle", default=None, help="vehicle TOML file (default: the built-in "
                   "BYD DM-i)")
    s.add_argument("--policy", default=None, help="trained policy file or run folder (for "
                   "pdqn-td3, pdqn, mp-dqn)")
    s.add_argument("--soc-points", type=positive_int, default=SOC_POINTS, help="DP SOC grid points")
    s.add_argument("--torque-points", type=positive_int, default=TORQUE_POINTS,
                   help="DP engine-torque grid points")
    s.add_argument("--terminal-soc", default="min", help=f"DP terminal constraint: min (SOC_N >= {PAPER_SOC_LOW}), "
                   "free, >=VALUE or band:WIDTH")
    s.add_argument("--interpolation", default="quadratic", choices=("linear", "quadratic"),
                   help="DP cost-to-go interpolation")
    s.add_argument("--out", default=None, help="folder for summary.json, trajectory.csv and PNG "
                   "plots (checked before the run; default: nothing written)")
    s.add_argument("--gap", action="store_true", help="also solve DP (the default problem) on "
                   "the same cycle and SOC0 and split the run's gap to it by kind of step: "
                   "DP's advantage of each step's action, summed over engine starts, stops, "
                   "EV, series, clutched and braking steps (summary key gap_to_dp; with --out "
                   "also gap.csv and gap.png, DP's advantage of each step and its running sum)")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    s.set_defaults(func=_cmd_simulate)

    from . import cli_more

    cli_more.add_commands(sub)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .runner import enable_compile_cache

    enable_compile_cache()
    try:
        return args.func(args)
    except InputError as exc:
        print(f"phev-ems: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # disk full, permissions, a folder removed under the run ...
        where = f": {exc.filename}" if exc.filename else ""
        msg = " ".join(f"{exc.strerror or exc}{where}".splitlines())
        print(f"phev-ems: error: {msg}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("phev-ems: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
