"""Sub-commands beyond ``cycles`` and ``simulate``: compare, train, dp-study, sweep, sweep-report."""

from __future__ import annotations

import os
import sys

from .cli_args import experiment_list, int_list, number, positive_int, seed_list
from .defaults import (
    ALGOS,
    CRITIC_FORMS,
    EVAL_SOC0,
    EXPERIMENTS,
    OBSERVATIONS,
    SHAPINGS,
    TRAIN_SEEDS,
    TRAIN_STEPS,
)
from .errors import InputError


def _cmd_dp_study(args) -> int:
    from .cycles import load_cycle
    from .dp.study import SOC_GRIDS, TORQUE_GRIDS, dp_study, format_study, write_study
    from .runfolder import check_out_dir, dumps, require_finite
    from .simulation import check_soc0
    from .vehicle import load_vehicle

    if args.out:
        check_out_dir(args.out)
    soc0 = check_soc0(args.soc0)
    cycle = load_cycle(args.cycle, args.repeat)
    veh = load_vehicle(args.vehicle)
    socs = int_list(args.soc_grids) if args.soc_grids else SOC_GRIDS
    torques = int_list(args.torque_grids) if args.torque_grids else TORQUE_GRIDS
    rows = dp_study(veh, cycle, soc0, socs, torques, terminal=args.terminal_soc,
                    interpolation=args.interpolation, progress=not args.json)
    for r in rows:
        require_finite(r, [k for k in r if k.endswith("_cny")], f"DP grid study row {r}")
    title = (f"DP grid study: {cycle.label} from SOC0 {soc0:g}, terminal {args.terminal_soc}, "
             f"{args.interpolation} interpolation")
    meta = dict(title=title, cycle=cycle.name, repeat=cycle.repeat, soc0=soc0,
                terminal=args.terminal_soc, interpolation=args.interpolation)
    if args.out:
        write_study(rows, args.out, meta)
    if args.json:
        print(dumps(dict(meta, rows=rows)), end="")
    else:
        print(format_study(rows, title))
        if args.out:
            print(f"wrote {args.out}/dp_study.json and dp_study.md")
    return 0


def cost_text(mean: float, std: float, shortfall_s: float) -> str:
    """An evaluation cost for people: flagged, never a plain number, when demand was missed."""
    text = f"cost {mean:.3f} +- {std:.3f} CNY"
    if shortfall_s > 0:
        text += f" ({shortfall_s:.0f} s of demand missed: not a valid result)"
    return text


def _cmd_train(args) -> int:
    from .rl.pdqn_td3 import Config, configure
    from .rl.train import train
    from .runfolder import check_out_dir, dumps
    from .vehicle import load_vehicle

    seeds = seed_list(args.seeds)
    # The flags given (None: the Config's), by their Config key.
    flags = dict(observation=args.observation, shaping=args.shaping,
                 charge_band=args.charge_band, reserve_soc=args.reserve_soc,
                 burst_reserve_soc=args.burst_reserve_soc,
                 teacher_weight=args.teacher_weight,
                 teacher_advantage_weight=args.teacher_advantage_weight,
                 teacher_bc_weight=args.teacher_bc_weight,
                 jitter_copies=args.jitter_copies,
                 jitter_mps=args.jitter_mps, total_steps=args.steps,
                 critic_form=args.critic_form)
    extra = {k: v for k, v in flags.items() if v is not None}
    cfg = configure(Config(), algo=args.algo, cycle=args.cycle, repeat=args.repeat,
                    **extra).validate()
    if (args.teacher_weight or 0) > 0 and not cfg.teacher:   # asked for, and cannot serve
        raise InputError(f"--teacher-weight: {cfg.teacher_problem()}")
    out = args.out or f"runs/{args.algo}"
    check_out_dir(out)     # after the settings are checked: a refused run leaves no folder
    veh = load_vehicle(args.vehicle)
    summary = train(cfg, seeds, out, veh=veh, resume=args.resume, progress=not args.json,
                    overwrite=args.overwrite, vehicle_file=args.vehicle)
    if args.json:
        print(dumps(summary), end="")
        return 0
    sps = summary["train_sps_mean"]
    seeds_txt = f"{len(seeds)} seed" + ("s" if len(seeds) != 1 else "")
    print(f"{args.algo}: {seeds_txt}, {summary['per_seed'][0]['steps']} steps each, "
          + (f"{sps:.0f} env steps/s, " if sps is not None else "")
          + f"{summary['wall_s']:.0f} s")
    for s in EVAL_SOC0:
        cost = cost_text(summary[f"cost_cny_soc{s}_mean"], summary[f"cost_cny_soc{s}_std"],
                         summary[f"shortfall_s_soc{s}_max"])
        print(f"  SOC0 {s}: {cost}, fuel {summary[f'fuel_l_soc{s}_mean']:.3f} L, clutch "
              f"{summary[f'clutch_engaged_pct_soc{s}_mean']:.1f} %")
    print(f"wrote {out}/ (policy.npz, summary.json, learning_curve.png, seed_*/)")
    return 0


def _cmd_compare(args) -> int:
    from .report.compare import CompareConfig, run_compare
    from .runfolder import check_out_dir

    check_out_dir(args.out)
    experiments = experiment_list(args.cycle, dict(EXPERIMENTS))
    if experiments[0][0].lower() != "wltc":
        raise InputError(f"--cycle {args.cycle}: the first cycle must be wltc in this version "
                         "(training, Table 3 and the figures are on it); list others after it")
    policy = os.path.relpath(args.policy) if args.policy else None  # no machine paths
    cfg = CompareConfig(out=args.out, policy=policy, seeds=tuple(seed_list(args.seeds)),
                        steps=args.steps, quick=args.quick, progress=True, vehicle=args.vehicle,
                        experiments=experiments,
                        max_concurrent=args.max_concurrent)
    run_compare(cfg)
    return 0


def _cmd_sweep(args) -> int:
    from .sweep import load_spec, parse_sets, run_sweep

    spec = load_spec(args.spec, parse_sets(args.set))
    doc = run_sweep(spec, args.out, backend=args.backend, address=args.address,
                    max_concurrent=args.max_concurrent, resume=args.resume)
    print(f"{doc['n_finished']} of {doc['n_trials']} trials finished; wrote {args.out}/"
          "summary.json and summary.md")
    for rec in doc["failed"]:
        print(f"failed: {rec['variant']} seed {rec['seed']}: {rec['error']}", file=sys.stderr)
    return 1 if doc["failed"] else 0


def _cmd_sweep_report(args) -> int:
    from .sweep import write_reproduction

    print(write_reproduction(args.sweep_dir, args.out, args.title))
    print(f"wrote {args.out}")
    return 0


def _add_sweep_commands(sub):
    w = sub.add_parser("sweep", help="train config variants x seeds in parallel (local processes, "
                       "local Ray or a Ray cluster), evaluate against DP and CD-CS, summarize")
    w.add_argument("spec", help="sweep spec (TOML: a [sweep] table and [[variant]] tables; "
                   "see sweeps/paper_reproduction.toml)")
    w.add_argument("--out", required=True, help="sweep folder (trials/, dp.json, summary.json, "
                   "summary.md)")
    w.add_argument("--address", default=None, help="HOST:PORT of a running Ray cluster "
                   "(default: none, run on this machine)")
    w.add_argument("--max-concurrent", type=positive_int, default=None,
                   help="trials at once (default: the number of CPU cores, or the cluster's CPUs)")
    w.add_argument("--backend", default="auto", choices=("auto", "ray", "process", "serial"),
                   help="where trials run (default: auto = ray if installed, else processes)")
    w.add_argument("--resume", action="store_true", help="continue a sweep folder: run only the "
                   "unfinished trials, from their checkpoints (default: refuse an existing folder)")
    w.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a [sweep] key or "
                   "a training-config field of every variant, e.g. --set steps=5400 --set "
                   "'seeds=[0]' (repeatable; default: none)")
    w.set_defaults(func=_cmd_sweep)

    r = sub.add_parser("sweep-report", help="a sweep folder as a markdown table: one row per "
                       "variant, cost and gap to DP, seeds beating CD-CS, what each change bought")
    r.add_argument("sweep_dir", help="folder written by phev-ems sweep")
    r.add_argument("--out", default="docs/results/reproduction.md",
                   help="markdown file (default: docs/results/reproduction.md)")
    r.add_argument("--title", default=None, help="heading (default: Sweep NAME)")
    r.set_defaults(func=_cmd_sweep_report)


STEPS_HELP = ("environment steps per seed, rounded up to whole chunks of 5400 steps (the "
              "checkpoint and evaluation interval)")
PAPER_CYCLES = ",".join(f"{n}:{r}" for n, r in EXPERIMENTS)


def add_commands(sub):
    _add_sweep_commands(sub)

    c = sub.add_parser("compare", help="the paper's experiment: DP, CD-CS, ECMS and PDQN-TD3 on "
                       "3xWLTC, 5xNEDC and 3xCLTC, tables, figures and a report")
    c.add_argument("--out", default="results", help="output folder (checked before the work)")
    c.add_argument("--policy", default=None, help="trained run folder or policy file (skip "
                   "training; default: train into OUT/training)")
    c.add_argument("--seeds", default=",".join(map(str, TRAIN_SEEDS)),
                   help="comma-separated training seeds")
    c.add_argument("--steps", type=positive_int, default=TRAIN_STEPS, help=STEPS_HELP)
    c.add_argument("--vehicle", default=None, help="vehicle TOML file (default: the built-in "
                   "BYD DM-i)")
    c.add_argument("--cycle", default=PAPER_CYCLES, help="experiment cycles NAME[:REPEAT],... "
                   "(REPEAT default: the paper's, else 1); the first, wltc, is the training and "
                   "Table 3 cycle, the others Table 5's")
    c.add_argument("--quick", action="store_true", help="tiny budgets (a pipeline test; the "
                   "numbers are not results)")
    c.add_argument("--max-concurrent", type=positive_int, default=None, help="seeds trained at "
                   "once in separate processes (default: the number of CPU cores; 1 with --quick)")
    c.set_defaults(func=_cmd_compare)

    t = sub.add_parser("train", help="train the PDQN-TD3 agent (or an ablation variant)")
    t.add_argument("--algo", default=ALGOS[0], choices=ALGOS, help="agent")
    t.add_argument("--cycle", default="wltc", help="training cycle: built-in name or CSV file")
    t.add_argument("--repeat", type=positive_int, default=3, help="back-to-back cycles per "
                   "episode")
    t.add_argument("--steps", type=positive_int, default=None,
                   help=f"{STEPS_HELP} (default: the Config's, {TRAIN_STEPS:,})")
    t.add_argument("--seeds", default="0", help="comma-separated seeds, trained one after "
                   "the other")
    t.add_argument("--vehicle", default=None, help="vehicle TOML file (default: the built-in "
                   "BYD DM-i)")
    t.add_argument("--out", default=None, help="run folder (default: runs/ALGO; checked before "
                   "the work, locked while training)")
    t.add_argument("--resume", action="store_true", help="continue from the last checkpoints "
                   "(the settings must be the run's)")
    t.add_argument("--overwrite", action="store_true", help="start afresh in a folder that "
                   "holds an earlier run (its checkpoints are lost)")
    t.add_argument("--json", action="store_true", help="print the summary as JSON (no "
                   "progress bar)")
    t.add_argument("--observation", default=None, choices=OBSERVATIONS,
                   help="agent observation: trip (with trip distance, distance so far, battery "
                        "energy per remaining km, engine on before the step), paper (speed, "
                        "demand torque, SOC), history (trip plus the mean speeds of the last "
                        "60 and 300 s), runs (trip plus the engine's time on since its last "
                        "start), demand (trip plus the mean wheel demand of the last 5 s) or "
                        "range (trip plus the trip's electric consumption so far and the "
                        "electric range left per remaining km); "
                        "default: the Config's (trip)")
    t.add_argument("--shaping", default=None, choices=SHAPINGS,
                   help="training reward: dp (minus DP's advantage of the action on the "
                        "training cycle: potential-based shaping with DP's cost-to-go), causal "
                        "(the same with DP's cost-to-go averaged over the training trips at the "
                        "same remaining distance: a potential of what the agent observes) or "
                        "none (this project's ECMS-style reward); default: the Config's (dp)")
    t.add_argument("--charge-band", type=float, default=None, metavar="SOC",
                   help="charging hysteresis: a running engine below the charge reserve plus "
                        "this much SOC keeps charging at its most efficient series power (0: "
                        "off); default: the Config's (0.005)")
    t.add_argument("--reserve-soc", type=float, default=None, metavar="SOC",
                   help="charge reserve above the usable floor: below it a traction request "
                        "that draws on the battery is covered by the engine instead (0: none, "
                        "the common step's projection alone keeps the floor); default: the "
                        "Config's")
    t.add_argument("--burst-reserve-soc", type=float, default=None, metavar="SOC",
                   help="the charge reserve once the trip has asked for a burst (a wheel power "
                        "above 80 %% of the generator's full power), to the trip's end (0: "
                        "none); default: the Config's (0.01)")
    t.add_argument("--teacher-weight", type=float, default=None, metavar="W",
                   help="weight of the DP teacher's losses (a margin on the critics, a squared "
                        "error on the actor, from DP's best action of a grid at each visited "
                        "state of the training cycle; needs shaping dp or causal; 0: off); "
                        "default: the Config's")
    t.add_argument("--teacher-advantage-weight", type=float, default=None, metavar="F",
                   help="weight of the critics' regression on the DP teacher's advantages "
                        "between the discrete actions, as a fraction of the teacher's weight "
                        "(0: off); default: the Config's (0.3)")
    t.add_argument("--teacher-bc-weight", type=float, default=None, metavar="F",
                   help="weight of the actor's squared error to the DP teacher's parameter, as "
                        "a multiple of the teacher's weight (0: off); default: the Config's")
    t.add_argument("--critic-form", choices=CRITIC_FORMS, default=None,
                   help="the critics: mlp (a network of the state and parameters per discrete "
                        "action) or hamiltonian (the step's cost and the battery energy it adds "
                        "from the common step, only their worth learned: Q = b - cost + lambda "
                        "x energy); default: the Config's (mlp)")
    t.add_argument("--jitter-copies", type=int, default=None, metavar="N",
                   help="also train on N jittered copies of the training cycle (the same trace "
                        "with a driver's speed noise, phev_ems.cycles.jittered; checkpoints are "
                        "still chosen on the cycle itself); default: the Config's (0)")
    t.add_argument("--jitter-mps", type=float, default=None, metavar="M_PER_S",
                   help="standard deviation of the copies' speed noise [m/s]; default: the "
                        "Config's (0.3)")
    t.set_defaults(func=_cmd_train)

    d = sub.add_parser("dp-study", help="DP cost and time over SOC and torque grids")
    d.add_argument("--cycle", default="wltc", help="built-in name or CSV file")
    d.add_argument("--repeat", type=positive_int, default=3, help="number of back-to-back cycles")
    d.add_argument("--soc0", type=number, default=0.8, help="initial state of charge in (0, 1)")
    d.add_argument("--vehicle", default=None, help="vehicle TOML file (default: the built-in "
                   "BYD DM-i)")
    d.add_argument("--soc-grids", default=None, help="comma list of SOC grid sizes (default "
                   "61,121,241,601)")
    d.add_argument("--torque-grids", default=None, help="comma list of torque grid sizes "
                   "(default 61,121,241)")
    d.add_argument("--terminal-soc", default="min", help="terminal constraint: min, free, "
                   ">=VALUE or band:WIDTH")
    d.add_argument("--interpolation", default="quadratic", choices=("linear", "quadratic"),
                   help="cost-to-go interpolation")
    d.add_argument("--out", default=None, help="folder for dp_study.json and dp_study.md "
                   "(checked before the work)")
    d.add_argument("--json", action="store_true", help="print the study as JSON")
    d.set_defaults(func=_cmd_dp_study)
    return sub
