"""Sub-commands beyond ``cycles`` and ``simulate``: the DP grid study (and later layers)."""

from __future__ import annotations

import json

from .cli_args import int_list, number, positive_int, seed_list
from .defaults import ALGOS, COMPARE_STEPS, EVAL_SOC0, OBSERVATIONS, TRAIN_SEEDS, TRAIN_STEPS


def _cmd_dp_study(args) -> int:
    from .cycles import load_cycle
    from .dp.study import SOC_GRIDS, TORQUE_GRIDS, dp_study, format_study, write_study
    from .simulation import check_soc0
    from .vehicle import load_vehicle

    soc0 = check_soc0(args.soc0)
    cycle = load_cycle(args.cycle, args.repeat)
    veh = load_vehicle(args.vehicle)
    socs = int_list(args.soc_grids) if args.soc_grids else SOC_GRIDS
    torques = int_list(args.torque_grids) if args.torque_grids else TORQUE_GRIDS
    rows = dp_study(veh, cycle, soc0, socs, torques, terminal=args.terminal_soc,
                    interpolation=args.interpolation, progress=not args.json)
    title = (f"DP grid study: {cycle.label} from SOC0 {soc0:g}, terminal {args.terminal_soc}, "
             f"{args.interpolation} interpolation")
    meta = dict(title=title, cycle=cycle.name, repeat=cycle.repeat, soc0=soc0,
                terminal=args.terminal_soc, interpolation=args.interpolation)
    if args.out:
        write_study(rows, args.out, meta)
    if args.json:
        print(json.dumps(dict(meta, rows=rows), indent=2))
    else:
        print(format_study(rows, title))
        if args.out:
            print(f"wrote {args.out}/dp_study.json and dp_study.md")
    return 0


def _cmd_train(args) -> int:

    from .rl.pdqn_td3 import Config, configure
    from .rl.train import train
    from .vehicle import load_vehicle

    seeds = seed_list(args.seeds)
    extra = {} if args.observation is None else dict(observation=args.observation)
    if args.steps is not None:
        extra["total_steps"] = args.steps
    cfg = configure(Config(), algo=args.algo, cycle=args.cycle, repeat=args.repeat,
                    **extra).validate()
    out = args.out or f"runs/{args.algo}"
    veh = load_vehicle(args.vehicle)
    summary = train(cfg, seeds, out, veh=veh, resume=args.resume, progress=not args.json)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"{args.algo}: {len(seeds)} seed(s), {summary['per_seed'][0]['steps']} steps each, "
          f"{summary['train_sps_mean']:.0f} env steps/s, {summary['wall_s']:.0f} s")
    for s in EVAL_SOC0:
        print(f"  SOC0 {s}: cost {summary[f'cost_cny_soc{s}_mean']:.3f} +- "
              f"{summary[f'cost_cny_soc{s}_std']:.3f} CNY, fuel "
              f"{summary[f'fuel_l_soc{s}_mean']:.3f} L, clutch "
              f"{summary[f'clutch_engaged_pct_soc{s}_mean']:.1f} %")
    print(f"wrote {out}/ (policy.npz, summary.json, learning_curve.png, seed_*/)")
    return 0


def _cmd_compare(args) -> int:
    from .report.compare import CompareConfig, run_compare

    cfg = CompareConfig(out=args.out, policy=args.policy, seeds=tuple(seed_list(args.seeds)),
                        steps=args.steps, quick=args.quick, progress=True)
    run_compare(cfg)
    return 0


def add_commands(sub):
    c = sub.add_parser("compare", help="the paper's experiment: DP, CD-CS, ECMS and PDQN-TD3 on "
                       "3xWLTC, 5xNEDC and 3xCLTC, tables, figures and a report")
    c.add_argument("--out", default="results")
    c.add_argument("--policy", default=None, help="trained run folder or policy file (skip training)")
    c.add_argument("--seeds", default=",".join(map(str, TRAIN_SEEDS)))
    c.add_argument("--steps", type=positive_int, default=COMPARE_STEPS)
    c.add_argument("--quick", action="store_true", help="tiny budgets (pipeline test)")
    c.set_defaults(func=_cmd_compare)

    t = sub.add_parser("train", help="train the PDQN-TD3 agent (or an ablation variant)")
    t.add_argument("--algo", default=ALGOS[0], choices=ALGOS)
    t.add_argument("--cycle", default="wltc")
    t.add_argument("--repeat", type=positive_int, default=3)
    t.add_argument("--steps", type=positive_int, default=None,
                   help=f"environment steps per seed (default: the Config's, {TRAIN_STEPS:,})")
    t.add_argument("--seeds", default="0")
    t.add_argument("--observation", default=None, choices=OBSERVATIONS,
                   help="agent observation: trip (with trip distance, distance so far, battery "
                        "energy per remaining km, engine on before the step) or paper (speed, "
                        "demand torque, SOC); default: the Config's (trip)")
    t.add_argument("--vehicle", default=None)
    t.add_argument("--out", default=None, help="run folder (default runs/ALGO)")
    t.add_argument("--resume", action="store_true", help="continue from the last checkpoints")
    t.add_argument("--json", action="store_true")
    t.set_defaults(func=_cmd_train)

    d = sub.add_parser("dp-study", help="DP cost and time over SOC and torque grids")
    d.add_argument("--cycle", default="wltc")
    d.add_argument("--repeat", type=positive_int, default=3)
    d.add_argument("--soc0", type=number, default=0.8)
    d.add_argument("--vehicle", default=None)
    d.add_argument("--soc-grids", default=None, help="comma list (default 61,121,241,601)")
    d.add_argument("--torque-grids", default=None, help="comma list (default 61,121,241)")
    d.add_argument("--terminal-soc", default="min")
    d.add_argument("--interpolation", default="quadratic", choices=("linear", "quadratic"))
    d.add_argument("--out", default=None, help="folder for dp_study.json and dp_study.md")
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=_cmd_dp_study)
    return sub
