"""``phev-ems compare``: the paper's Section 5 on the built-in DM-i, end to end.

Trains PDQN-TD3 (every seed) unless a trained run is given, runs DP, CD-CS, ECMS (a causal
baseline, not in the paper) and PDQN-TD3 on 3xWLTC, 5xNEDC and 3xCLTC from SOC0 0.8 and 0.3 (no
retraining for NEDC and CLTC), and writes summary.json, tables.md, report.md and the figures into
the output folder.
"""

from __future__ import annotations

import json
import platform
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from .. import __version__
from ..cycles import load_cycle
from ..defaults import EVAL_SOC0, EXPERIMENTS, PAPER_SOC_LOW, TRAIN_SEEDS, TRAIN_STEPS
from ..dp import DPConfig, solve_dp
from ..dp.study import dp_study, format_study
from ..simulation import simulate
from ..strategies import get_strategy
from ..vehicle import Vehicle, load_vehicle
from . import figures, paper

BASELINES = ("cdcs", "ecms")
"""The causal rule-based baselines, simulated with their default parameters on every row."""
POLICY_FILE = "best_policy.npz"
"""Each seed's checkpoint with the best selection score on the training cycle (3xWLTC at SOC0
0.8 and 0.3, see rl.train.selection_score); the final policies are in seed_*/policy.npz."""
SOC0S = EVAL_SOC0


@dataclass(frozen=True)
class CompareConfig:
    out: str = "results"
    policy: str | None = None
    """A trained run folder (with seed_*/policy.npz) or one policy file; None: train."""
    seeds: tuple = TRAIN_SEEDS
    steps: int = TRAIN_STEPS
    quick: bool = False
    """Tiny budgets (short training, coarse DP): the same pipeline, for tests."""
    progress: bool = True
    vehicle: str | None = None
    """Vehicle TOML file; None: the built-in DM-i."""
    experiments: tuple = EXPERIMENTS
    """(cycle, repeats) of the experiments: Table 3 (and training) on the first, Table 5 on the
    others."""


def _say(msg: str, cfg: CompareConfig):
    if cfg.progress:
        print(msg, flush=True)


def _policies(cfg: CompareConfig, veh: Vehicle, timings: dict):
    """{seed: PolicyStrategy} and the training run folder (None for a single policy file)."""
    from ..rl.pdqn_td3 import Config, configure
    from ..rl.policy import load_policy
    from ..rl.train import train

    if cfg.policy:
        p = Path(cfg.policy)
        seeds = sorted(p.glob(f"seed_*/{POLICY_FILE}")) if p.is_dir() else []
        if seeds:
            return {int(s.parent.name.split("_")[1]): load_policy(s) for s in seeds}, p
        return {0: load_policy(p)}, None
    run = Path(cfg.out) / "training"
    tcfg = replace(Config(), total_steps=cfg.steps)
    if cfg.quick:
        tcfg = configure(tcfg, total_steps=2 * 1180, chunk_steps=1180, cycle="nedc", repeat=1,
                         learning_starts=256, buffer_size=10_000, epsilon_decay_steps=1000)
    _say(f"training {tcfg.algo}: {len(cfg.seeds)} seeds x {tcfg.total_steps} steps on "
         f"{tcfg.env.repeat}x{tcfg.env.cycle}", cfg)
    t0 = time.perf_counter()
    train(tcfg, cfg.seeds, run, veh=veh, progress=cfg.progress)
    timings["training_s"] = time.perf_counter() - t0
    return {s: load_policy(run / f"seed_{s}" / POLICY_FILE) for s in cfg.seeds}, run


def comparable(summary: dict, soc_low: float = PAPER_SOC_LOW) -> bool:
    """Whether a run solved DP's problem: demand met and SOC kept in DP's window (5e-4 of slack
    for the first idle seconds of a run started at the bound)."""
    return summary["shortfall_s"] == 0 and summary["soc_min"] >= soc_low - 5e-4


def run_compare(cfg: CompareConfig) -> dict:
    """Run everything and write the outputs; returns the summary dictionary."""
    t_start = time.perf_counter()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    veh = load_vehicle(cfg.vehicle)
    timings: dict = {}
    policies, run_dir = _policies(cfg, veh, timings)
    dp_cfg = DPConfig(soc_points=31, torque_points=31) if cfg.quick else DPConfig()
    experiments = cfg.experiments[:1] + ((("nedc", 1),) if cfg.quick else cfg.experiments[1:])
    summary: dict = {}
    trajs: dict = {}
    dp_times = []
    for name, rep in experiments:
        cyc = load_cycle(name, 1 if cfg.quick and name == "wltc" else rep)
        label = cyc.label
        summary[label] = {}
        for soc0 in SOC0S:
            _say(f"{label} SOC0 {soc0}: DP, CD-CS, ECMS, PDQN-TD3 x {len(policies)}", cfg)
            t0 = time.perf_counter()
            dp = solve_dp(veh, cyc, soc0, config=dp_cfg).result
            dp_times.append(time.perf_counter() - t0)
            base = {b: simulate(veh, cyc, b, soc0) for b in BASELINES}
            row = {"dp": dp.summary, **{b: r.summary for b, r in base.items()}, "pdqn-td3": {}}
            for seed, pol in policies.items():
                row["pdqn-td3"][str(seed)] = simulate(veh, cyc, pol, soc0).summary
            for x in [*(row[b] for b in BASELINES), *row["pdqn-td3"].values()]:
                x["comparable_with_dp"] = comparable(x, dp_cfg.soc_low)
            summary[label][str(soc0)] = row
            if name == "wltc":
                best_seed = min(row["pdqn-td3"], key=lambda s: row["pdqn-td3"][s]["cost_cny"])
                trajs[soc0] = {"dp": dp.trajectory, "pdqn-td3": simulate(
                    veh, cyc, policies[int(best_seed)], soc0).trajectory,
                    **{b: base[b].trajectory for b in BASELINES}}
    timings["dp_solve_s_mean"] = float(np.mean(dp_times))
    wl_cycle = load_cycle("wltc", 1 if cfg.quick else 3)
    pol0 = next(iter(policies.values()))
    timings["simulate_s_mean"] = min(simulate(veh, wl_cycle, pol0, 0.8).summary["wall_s"]
                                     for _ in range(3))
    timings["simulate_ecms_s_mean"] = min(
        simulate(veh, wl_cycle, "ecms", 0.8).summary["wall_s"] for _ in range(3))

    _say("DP grid study", cfg)
    study_cycle = load_cycle("wltc", 1 if cfg.quick else 3)
    grids = ((31, 61), (31,)) if cfg.quick else ((61, 121, 241), (61, 121))
    t0 = time.perf_counter()
    study = dp_study(veh, study_cycle, 0.8, grids[0], grids[1], progress=False)
    timings["dp_study_s"] = time.perf_counter() - t0

    _say("figures", cfg)
    fig = {}
    wl = next(iter(summary))
    for soc0 in SOC0S:
        fig[f"soc_{soc0}"] = figures.soc_figure(
            trajs[soc0], f"SOC on {wl} from SOC0 {soc0}", out / f"soc_{wl}_{soc0}.png").name
        fig[f"engine_{soc0}"] = figures.engine_points_figure(
            veh, trajs[soc0], f"Engine working points, {wl}, SOC0 {soc0}",
            out / f"engine_points_{wl}_{soc0}.png").name
        fig[f"motor_{soc0}"] = figures.motor_points_figure(
            veh, trajs[soc0], f"Drive-motor working points, {wl}, SOC0 {soc0}",
            out / f"motor_points_{wl}_{soc0}.png").name
    cyc_objs = [load_cycle(n, 1 if cfg.quick and n == "wltc" else r) for n, r in experiments]
    fig["cycles"] = figures.cycles_figure(cyc_objs, out / "cycles.png").name
    curves = []
    if run_dir is not None:
        from ..rl.curves import read_metrics

        curves = [read_metrics(m) for m in sorted(Path(run_dir).glob("seed_*/metrics.csv"))]
    fig["return"] = figures.return_figure(curves, out / "training_return.png").name

    timings["total_s"] = time.perf_counter() - t_start
    meta = dict(
        quick=cfg.quick, version=__version__, vehicle=veh.name, seeds=sorted(policies),
        steps=cfg.steps if not cfg.policy else None, policy=cfg.policy,
        dp=asdict(dp_cfg), ecms=ecms_params(), python=platform.python_version(),
        machine=platform.machine(),
        timings=timings,
    )
    doc = dict(meta=meta, runs=summary, dp_study=study)
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(doc, indent=2) + "\n")
    tmp.replace(out / "summary.json")
    tables = make_tables(summary, study, timings, cfg)
    (out / "tables.md").write_text(tables + "\n")
    (out / "report.md").write_text(make_report(meta, tables, fig, summary, cfg) + "\n")
    _say(tables, cfg)
    _say(f"wrote {out}/summary.json, tables.md, report.md and {len(fig)} figures "
         f"in {timings['total_s']:.0f} s", cfg)
    return doc


def ecms_params() -> dict:
    """The ECMS baseline's parameters (its defaults, as simulated here)."""
    e = get_strategy("ecms")
    return dict(lambda0=float(e.lambda0), k_soc=float(e.k_soc), soc_target=float(e.soc_target),
                torque_points=int(e.torque_points))


# --------------------------------------------------------------------------- tables

NAMES = figures.LABELS
"""Display names of the strategies (summary keys -> "PDQN-TD3", "CD-CS", "ECMS", "DP")."""
TABLE3_ORDER = ("pdqn-td3", "cdcs", "ecms", "dp")
NC = "†"
"""Mark on a gap to DP whose run (for PDQN-TD3: any seed) is not comparable with DP."""


def _stats(row: dict, key: str):
    vals = np.array([s[key] for s in row["pdqn-td3"].values()], float)
    return float(vals.mean()), float(vals.std())


def _gap(cost: float, dp: float) -> float:
    return (cost - dp) / dp * 100.0


def _mark(row: dict, name: str) -> str:
    """" †" when the strategy's run (any PDQN-TD3 seed) is not comparable with DP, else ""."""
    runs = row[name].values() if name == "pdqn-td3" else [row[name]]
    return "" if name == "dp" or all(x["comparable_with_dp"] for x in runs) else f" {NC}"


def _improvement(summary: dict, wl: str, base: str) -> list[str]:
    """Cost reduction of PDQN-TD3 (mean over seeds) relative to ``base`` on ``wl`` [%]."""
    def pct(s):
        row = summary[wl][str(s)]
        return (1 - _stats(row, "cost_cny")[0] / row[base]["cost_cny"]) * 100

    def note(s):
        ref = paper.IMPROVEMENT_OVER_CDCS.get(s) if base == "cdcs" else None
        return f" (paper {ref:.1f} %)" if ref is not None else ""

    tail = "" if base == "cdcs" else " (not in the paper)"
    return [f"Improvement of PDQN-TD3 over {NAMES[base]} (cost): " + ", ".join(
        f"SOC0 {s}: {pct(s):.1f} %{note(s)}" for s in SOC0S) + tail, ""]


def make_tables(summary: dict, study: list, timings: dict, cfg: CompareConfig) -> str:
    wl = next(iter(summary))
    lines = []
    lines += [f"### Table 3: cost on {wl} (ours beside the paper)", "",
              "| SOC0 | strategy | cost CNY | fuel L | electricity kWh | SOC end | shortfall s | "
              "gap to DP % | paper cost CNY | paper fuel L | paper gap % |", "|" + "---|" * 11]
    for soc0 in SOC0S:
        row = summary[wl][str(soc0)]
        dp = row["dp"]["cost_cny"]
        for name in TABLE3_ORDER:
            p = paper.TABLE3[soc0].get(name)
            ptxt = f"{p[0]:.2f} | {p[1]:.2f} | {p[2]:.1f}" if p else "n/a | n/a | n/a"
            if name == "pdqn-td3":
                c, cs = _stats(row, "cost_cny")
                f, fs = _stats(row, "fuel_l")
                e, _ = _stats(row, "electricity_kwh")
                s, _ = _stats(row, "soc_end")
                sh, _ = _stats(row, "shortfall_s")
                gaps = [_gap(x["cost_cny"], dp) for x in row[name].values()]
                cells = (f"{c:.2f} +- {cs:.2f}", f"{f:.3f} +- {fs:.3f}", f"{e:.2f}", f"{s:.3f}",
                         f"{sh:.0f}", f"{np.mean(gaps):.1f} +- {np.std(gaps):.1f}")
            else:
                x = row[name]
                cells = (f"{x['cost_cny']:.2f}", f"{x['fuel_l']:.3f}",
                         f"{x['electricity_kwh']:.2f}", f"{x['soc_end']:.3f}",
                         f"{x['shortfall_s']:.0f}", f"{_gap(x['cost_cny'], dp):.1f}")
            cells = cells[:-1] + (cells[-1] + _mark(row, name),)
            lines.append(f"| {soc0} | {NAMES[name]} | " + " | ".join(cells) + f" | {ptxt} |")
    n_out = sum(not x["comparable_with_dp"] for lab in summary for s in summary[lab].values()
                for x in [*(s[b] for b in BASELINES), *s["pdqn-td3"].values()])
    lines += ["", "Costs include the battery energy (eq. 26), so strategies ending at different SOC "
              "compare fairly, except that DP keeps SOC in [0.3, 0.9]: a run that goes below "
              "0.3 or misses demand solves an easier problem and is not comparable with DP "
              f"({n_out} such runs in this comparison, {NC} on their gaps to DP (PDQN-TD3: any "
              "seed); `comparable_with_dp` in summary.json). ECMS is a causal baseline that is "
              "not in the paper (n/a).", ""]
    for base in BASELINES:
        lines += _improvement(summary, wl, base)

    lines += [f"### Table 4: clutch engagement share on {wl} [% of steps]", "",
              "| SOC0 | PDQN-TD3 | CD-CS | ECMS | DP | paper PDQN-TD3 | paper CD-CS | paper DP |",
              "|" + "---|" * 8]
    for soc0 in SOC0S:
        row = summary[wl][str(soc0)]
        m, s = _stats(row, "clutch_engaged_pct")
        p = paper.TABLE4[soc0]
        lines.append(f"| {soc0} | {m:.1f} +- {s:.1f} | {row['cdcs']['clutch_engaged_pct']:.1f} | "
                     f"{row['ecms']['clutch_engaged_pct']:.1f} | "
                     f"{row['dp']['clutch_engaged_pct']:.1f} | {p['pdqn-td3']:.1f} | "
                     f"{p['cdcs']:.1f} | {p['dp']:.1f} |")
    lines.append("")

    others = [k for k in summary if k != wl]
    lines += ["### Table 5: generalization without retraining (cost CNY, gap to DP %)", "",
              "| cycle | SOC0 | PDQN-TD3 | CD-CS | ECMS | DP | PDQN gap % | CD-CS gap % | "
              "ECMS gap % | paper PDQN / CD-CS / DP |", "|" + "---|" * 10]
    for label in others:
        for soc0 in SOC0S:
            row = summary[label][str(soc0)]
            dp = row["dp"]["cost_cny"]
            m, s = _stats(row, "cost_cny")
            p = paper.TABLE5.get(label, {}).get(soc0)
            ptxt = f"{p['pdqn-td3']:.2f} / {p['cdcs']:.2f} / {p['dp']:.2f}" if p else "n/a"
            cd, ec = row["cdcs"]["cost_cny"], row["ecms"]["cost_cny"]
            lines.append(f"| {label} | {soc0} | {m:.2f} +- {s:.2f} | {cd:.2f} | {ec:.2f} | "
                         f"{dp:.2f} | {_gap(m, dp):.1f}{_mark(row, 'pdqn-td3')} | "
                         f"{_gap(cd, dp):.1f}{_mark(row, 'cdcs')} | "
                         f"{_gap(ec, dp):.1f}{_mark(row, 'ecms')} | {ptxt} |")
    lines.append("")

    lines += ["### Compute cost (this machine)", "", "| step | wall time |", "|---|---|"]
    if "training_s" in timings:
        lines.append(f"| PDQN-TD3 training, all seeds | {timings['training_s']:.0f} s |")
    lines.append(f"| DP solve (backward + forward + replay), mean per run | "
                 f"{timings['dp_solve_s_mean']:.2f} s |")
    lines.append(f"| PDQN-TD3 / CD-CS simulation of a whole cycle, mean | "
                 f"{timings['simulate_s_mean'] * 1000:.1f} ms |")
    if "simulate_ecms_s_mean" in timings:
        n_ctl = 2 * ecms_params()["torque_points"]
        lines.append(f"| ECMS simulation of a whole cycle ({n_ctl} controls per step), mean | "
                     f"{timings['simulate_ecms_s_mean'] * 1000:.1f} ms |")
    lines += ["", "DP needs the whole future speed trace and a full backward pass before the car "
              "moves; the trained policy is three small matrix products per second of driving, "
              "ECMS a search over DP's control grid at the current SOC only.", ""]
    lines += ["### DP grid study (convergence evidence)", "", format_study(study)]
    return "\n".join(lines)


def ecms_line(params: dict) -> str:
    """One line of the report saying what the ECMS baseline is."""
    return (f"* ECMS (causal baseline, not in the paper): equivalence factor {params['lambda0']:.1f} "
            f"at SOC {params['soc_target']:g} with a linear SOC feedback of {params['k_soc']:g} "
            "per unit SOC, calibrated as the charge-sustaining factor on 3xWLTC; per step the "
            f"least equivalent cost over DP's control grid ({2 * params['torque_points']} "
            'controls); docs/model.md "ECMS baseline".')


def make_report(meta: dict, tables: str, fig: dict, summary: dict, cfg: CompareConfig) -> str:
    head = []
    if cfg.quick:
        head.append("**QUICK RUN: tiny training and DP budgets (a pipeline test); the numbers "
                    "below are not results.**\n")
    head += [
        "# phev-ems: energy management of a DM-i PHEV, DP vs PDQN-TD3 vs CD-CS vs ECMS", "",
        "## What was run", "",
        f"* phev-ems {meta['version']}, Python {meta['python']} on {meta['machine']}; vehicle: "
        f"{meta['vehicle']} (docs/model.md).",
        f"* Cycles: {', '.join(summary)}; SOC0 {', '.join(str(s) for s in SOC0S)}.",
        f"* PDQN-TD3: seeds {meta['seeds']}, "
        + (f"{meta['steps']} training steps each on 3xWLTC with SOC0 ~ U(0.3, 0.8)"
           if meta["policy"] is None else f"trained policies from {meta['policy']}")
        + "; per seed the checkpoint with the best deterministic evaluation on the training "
        "cycle (3xWLTC at SOC0 0.8 and 0.3; so the 3xWLTC rows are evaluated on the cycle the "
        "checkpoint was selected on), evaluated deterministically, no retraining on NEDC / CLTC.",
        ecms_line(meta.get("ecms") or ecms_params()),
        f"* DP: {meta['dp']['soc_points']} SOC x {meta['dp']['torque_points']} torque x 2 clutch, "
        f"terminal constraint {meta['dp']['terminal']}, SOC in [{meta['dp']['soc_low']}, "
        f"{meta['dp']['soc_high']}].",
        f"* Total wall time {meta['timings']['total_s']:.0f} s.", "",
        "## Results", "", tables, "", "## Figures", "",
        f"![training return]({fig['return']})", "", f"![cycles]({fig['cycles']})", "",
    ]
    for s in SOC0S:
        head += [f"![SOC {s}]({fig[f'soc_{s}']})", "", f"![engine {s}]({fig[f'engine_{s}']})", "",
                 f"![motor {s}]({fig[f'motor_{s}']})", ""]
    head += ["## Discussion", ""] + discussion(summary)
    return "\n".join(head)


def discussion(summary: dict) -> list[str]:
    wl = next(iter(summary))
    out = []
    for s in SOC0S:
        row = summary[wl][str(s)]
        dp, cd = row["dp"]["cost_cny"], row["cdcs"]["cost_cny"]
        ec = row["ecms"]
        pq, _ = _stats(row, "cost_cny")
        order = "DP < PDQN-TD3 < CD-CS" if dp <= pq < cd else (
            "DP < CD-CS <= PDQN-TD3" if dp <= cd <= pq else "an order other than the paper's")
        clutch = (row["cdcs"]["clutch_engaged_pct"], _stats(row, "clutch_engaged_pct")[0],
                  row["dp"]["clutch_engaged_pct"])
        ec_note = "" if ec["comparable_with_dp"] else (
            f"; not comparable with DP: min SOC {ec['soc_min']:.3f}, shortfall "
            f"{ec['shortfall_s']:.0f} s, an easier problem than DP's")
        out.append(
            f"* {wl}, SOC0 {s}: costs DP {dp:.2f}, PDQN-TD3 {pq:.2f}, CD-CS {cd:.2f}, ECMS "
            f"{ec['cost_cny']:.2f} CNY: "
            f"{order} (paper: DP < PDQN-TD3 < CD-CS). PDQN-TD3 is {_gap(pq, dp):.1f} % above DP "
            f"(paper {paper.TABLE3[s]['pdqn-td3'][2]} %), CD-CS {_gap(cd, dp):.1f} % "
            f"(paper {paper.TABLE3[s]['cdcs'][2]} %), ECMS {_gap(ec['cost_cny'], dp):+.1f} % "
            f"(not in the paper{ec_note}). Clutch engaged CD-CS {clutch[0]:.1f} %, "
            f"ECMS {ec['clutch_engaged_pct']:.1f} %, PDQN-TD3 {clutch[1]:.1f} %, "
            f"DP {clutch[2]:.1f} % "
            + ("(CD-CS below PDQN-TD3 and DP, as in the paper)." if clutch[0] < min(clutch[1:])
               else "(not the paper's pattern of CD-CS below PDQN-TD3 and DP)."))
    out += ["", "Absolute costs differ from the paper's because its component maps are unpublished: "
            "ours are public ADVISOR maps scaled to Table 1 (a 43 %-peak engine; docs/model.md), so "
            "the whole vehicle is more economical. Compare gaps and orderings, not CNY."]
    return out
