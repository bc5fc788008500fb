"""``phev-ems compare``: the paper's Section 5 on the built-in DM-i, end to end.

Trains PDQN-TD3 (every seed) unless a trained run is given, runs DP, CD-CS, ECMS and ECMS-trip
(causal baselines, not in the paper) and PDQN-TD3 on 3xWLTC, 5xNEDC and 3xCLTC from SOC0 0.8 and
0.3 (no retraining for NEDC and CLTC), and writes summary.json, tables.md, report.md and the
figures into the output folder. What needs no trained policy (DP, the baselines, the grid study)
runs in low-priority background processes while the agent trains.
"""

from __future__ import annotations

import json
import os
import platform
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from .. import __version__, machine
from ..cycles import load_cycle
from ..defaults import EVAL_SOC0, EXPERIMENTS, PAPER_SOC_LOW, TRAIN_SEEDS, TRAIN_STEPS
from ..dp import DPConfig, solve_dp_each
from ..dp.gap import GAP_PARTS, cost_to_go_of, gap_breakdown, step_advantages_cny
from ..dp.study import dp_study
from ..simulation import simulate
from ..strategies import get_strategy
from ..vehicle import Vehicle, load_vehicle
from . import figures, report, tables

BASELINES = ("cdcs", "ecms", "ecms-trip")
"""The causal baselines, simulated with their default parameters on every row."""
CALIBRATED_VEHICLE = "byd_dmi_paper_calibrated"
"""The built-in vehicle with the paper's time-proportional extra (docs/model.md)."""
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
    """Tiny budgets (short training without the DP teacher, coarse DP): the same pipeline, for
    tests."""
    progress: bool = True
    max_concurrent: int | None = None
    """Seeds trained at once, in separate processes (rl.train.train; same results). None: the
    CPU count, except 1 with ``quick`` (where each process's JAX import and compilation, ~20 s,
    outweigh the training itself)."""
    vehicle: str | None = None
    """Vehicle TOML file; None: the built-in DM-i."""
    experiments: tuple = EXPERIMENTS
    """(cycle, repeats) of the experiments: Table 3 (and training) on the first, Table 5 on the
    others."""


def _say(msg: str, cfg: CompareConfig):
    if cfg.progress:
        print(msg, flush=True)


def _policies(cfg: CompareConfig, veh: Vehicle, timings: dict, parallel: int):
    """{seed: PolicyStrategy} and the training run folder (None for a single policy file)."""
    from ..rl.policy import load_policy
    from ..rl.train import train

    if cfg.policy:
        p = Path(cfg.policy)
        seeds = sorted(p.glob(f"seed_*/{POLICY_FILE}")) if p.is_dir() else []
        if seeds:
            return {int(s.parent.name.split("_")[1]): load_policy(s) for s in seeds}, p
        return {0: load_policy(p)}, None
    run = Path(cfg.out) / "training"
    tcfg = train_config(cfg)
    _say(f"training {tcfg.algo}: {len(cfg.seeds)} seeds x {tcfg.total_steps} steps on "
         f"{tcfg.env.repeat}x{tcfg.env.cycle}", cfg)
    t0 = time.perf_counter()
    train(tcfg, cfg.seeds, run, veh=veh, progress=cfg.progress, max_concurrent=parallel,
          overwrite=True)
    timings["training_s"] = time.perf_counter() - t0
    return {s: load_policy(run / f"seed_{s}" / POLICY_FILE) for s in cfg.seeds}, run


def comparable(summary: dict, soc_low: float = PAPER_SOC_LOW) -> bool:
    """Whether a run solved DP's problem: demand met and SOC kept in DP's window (5e-4 of slack
    for the first idle seconds of a run started at the bound)."""
    return summary["shortfall_s"] == 0 and summary["soc_min"] >= soc_low - 5e-4


def _experiment_specs(cfg: CompareConfig) -> list:
    """(cycle name, repeats) of every experiment (one copy of the first two with ``quick``)."""
    if cfg.quick:
        return [(n, 1) for n, _ in cfg.experiments[:2]]
    return list(cfg.experiments)


def _experiments(cfg: CompareConfig):
    return [load_cycle(n, r) for n, r in _experiment_specs(cfg)]


KINDS = ("main", "no-start", "calibrated")
"""The vehicles of a compare run: the vehicle itself (every table), the same at start cost 0
(the starts table) and the built-in calibrated to the paper (DP only, the calibration row)."""

JOB_ORDER = ("main", "calibrated", "no-start")
"""The order of the background jobs by kind, the largest first (alone on an empty cache, 3xWLTC
and 3xCLTC: main 38 CPU-s, calibrated 28, no-start 12 (main's programs serve it); 5xNEDC:
15, 7 and 5)."""

STUDY = ((61, 121), (121, 121), (241, 121), (241, 61))
"""The grid study's (SOC points, torque points): the SOC grid halved twice at the default 121
torque points, and the torque grid halved at the default 241 SOC points. Each is solved once
and not timed (compilation would dominate; ``python benchmarks/bench.py`` times DP, and
``phev-ems dp-study`` times any grid). Alone on an empty compilation cache, the six pairs
solved twice each of stop 24 took 70 CPU-s, these four 47."""
STUDY_QUICK = ((31, 31), (61, 31))
"""The grid study of ``--quick`` (its DP is 31 x 31)."""


def _no_start(veh: Vehicle) -> Vehicle:
    """The same vehicle with engine starts free (the starts table)."""
    return veh.without_start_fuel


def _vehicle_of(kind: str, vehicle: str | None) -> Vehicle:
    if kind == "calibrated":
        return load_vehicle(CALIBRATED_VEHICLE)
    veh = load_vehicle(vehicle)
    return _no_start(veh) if kind == "no-start" else veh


def _baseline_jobs(cfg: CompareConfig, dp_cfg: DPConfig) -> list[dict]:
    """What needs no trained policy: DP's grid study, then one job per vehicle kind and cycle
    length, over the cycles of that length: DP (and the paper's DP on the vehicle itself) and
    the causal baselines at every SOC0, the trajectories of the first cycle for the figures.
    The cycles of a job share its compiled programs (their shapes are the same); jobs stay small
    enough for the two background processes to finish together. The largest jobs go first
    (:data:`JOB_ORDER`), so that what is left when the training ends is small jobs for both."""
    specs = _experiment_specs(cfg)
    study = dict(vehicle=cfg.vehicle, kind="dp-study", cycle=("wltc", 1 if cfg.quick else 3),
                 pairs=STUDY_QUICK if cfg.quick else STUDY)
    by_length: dict[int, list] = {}
    for spec in specs:
        by_length.setdefault(load_cycle(*spec).time_s.size, []).append(spec)
    return [study] + [dict(vehicle=cfg.vehicle, kind=kind, cycles=group, dp=dp_cfg,
                           trajectories=kind == "main" and group[0] == specs[0])
                      for kind in JOB_ORDER
                      for group in sorted(by_length.values(), key=len, reverse=True)]


def baseline_job(job: dict) -> dict:
    """One of :func:`_baseline_jobs` (module level: it runs in a worker process during the
    training): the grid study's rows, or per cycle (``cases``, in the job's order)
    {"rows": {soc0: {strategy: summary}}, "trajectories", "dp_s"}."""
    t0 = time.perf_counter()
    if job["kind"] == "dp-study":  # DP's grid convergence on 3xWLTC from 0.8
        rows = dp_study(load_vehicle(job["vehicle"]), load_cycle(*job["cycle"]), 0.8,
                        pairs=job["pairs"], timed=False, progress=False)
        return dict(rows=rows, wall_s=time.perf_counter() - t0)
    veh = _vehicle_of(job["kind"], job["vehicle"])
    cases = [_baseline_case(veh, job["kind"], load_cycle(*spec), job["dp"],
                            job["trajectories"] and i == 0)
             for i, spec in enumerate(job["cycles"])]
    return dict(cases=cases, wall_s=time.perf_counter() - t0)


def _baseline_case(veh: Vehicle, kind: str, cyc, dp_cfg: DPConfig, trajectories: bool) -> dict:
    """DP and the baselines of one vehicle kind on one cycle at every SOC0 (each DP problem's
    backward pass once for all SOC0, :func:`~phev_ems.dp.solve_dp_each`)."""
    raw = replace(dp_cfg, objective="raw")
    if kind == "calibrated":
        sols = solve_dp_each(veh, cyc, SOC0S, config=raw)
        return dict(rows={str(s): d.result.summary for s, d in zip(SOC0S, sols)},
                    trajectories={}, dp_s=[])
    rows, trajs, to_go = {}, {}, {}
    t0 = time.perf_counter()
    dps = solve_dp_each(veh, cyc, SOC0S, config=dp_cfg)
    dp_s = [(time.perf_counter() - t0) / len(SOC0S)] * len(SOC0S)
    papers = solve_dp_each(veh, cyc, SOC0S, config=raw) if kind == "main" else None
    for i, soc0 in enumerate(SOC0S):
        dp = dps[i].result
        base = {b: simulate(veh, cyc, b, soc0) for b in BASELINES}
        row = {"dp": dp.summary, **{b: r.summary for b, r in base.items()}}
        if papers is not None:  # the paper's problem: eq. (26) alone, SOC_N >= the floor
            row["dp_paper"] = papers[i].result.summary
        rows[str(soc0)] = row
        if trajectories:
            trajs[str(soc0)] = {"dp": dp.trajectory, **{b: r.trajectory for b, r in base.items()}}
            to_go[str(soc0)] = cost_to_go_of(dps[i])   # one value array per backward pass
    return dict(rows=rows, trajectories=trajs, dp_s=dp_s, to_go=to_go)


def _gap_by_step(to_go, trajs: dict, pol: dict, best) -> tuple[dict, dict]:
    """The gap to DP split by kind of step (:func:`~phev_ems.dp.gap.gap_breakdown`) of DP, the
    baselines and every seed of the policy (``pol``: {seed: SimResult}; its parts as the mean
    over the seeds, with each seed's gap), and each one's cumulative advantage [CNY] by step
    (the policy's seed ``best``, that of ``trajs``) for the figure."""
    parts, cum = {}, {}
    for name in ("dp", *BASELINES):
        adv = step_advantages_cny(to_go, trajs[name])
        parts[name] = gap_breakdown(to_go, trajs[name], adv)
        cum[name] = np.cumsum(adv)
    advs = {seed: step_advantages_cny(to_go, r.trajectory) for seed, r in pol.items()}
    seeds = {seed: gap_breakdown(to_go, pol[seed].trajectory, a) for seed, a in advs.items()}
    mean = {k: float(np.mean([b[k] for b in seeds.values()])) for k in ("gap_pct", *GAP_PARTS)}
    mean["steps"] = {k: float(np.mean([b["steps"][k] for b in seeds.values()]))
                     for k in GAP_PARTS}
    mean["per_seed_gap_pct"] = {str(seed): b["gap_pct"] for seed, b in seeds.items()}
    parts["pdqn-td3"] = mean
    cum["pdqn-td3"] = np.cumsum(advs[best])
    return parts, cum



def _start_baselines(jobs: list, parallel: int):
    """The baseline jobs, started in ``parallel`` background processes (lowest priority, so the
    training keeps the cores and they use what it leaves idle) when ``parallel`` > 1: returns
    (pool or None, futures or the jobs to run inline)."""
    if parallel <= 1:
        return None, jobs
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from ..runner import background_worker_init

    pool = ProcessPoolExecutor(max_workers=min(parallel, len(jobs)),
                               mp_context=get_context("spawn"), initializer=background_worker_init)
    return pool, [pool.submit(baseline_job, j) for j in jobs]


def _policy_runs(cfg: CompareConfig, veh: Vehicle, policies: dict) -> dict:
    """{(kind, label, soc0): {seed: SimResult}} of every trained policy on every experiment,
    on the vehicle and at start cost 0."""
    out = {}
    for kind in KINDS[:2]:
        v = veh if kind == "main" else _no_start(veh)
        for cyc in _experiments(cfg):
            for soc0 in SOC0S:
                out[kind, cyc.label, soc0] = {seed: simulate(v, cyc, p, soc0)
                                              for seed, p in policies.items()}
    return out


def _runs(cfg: CompareConfig, veh: Vehicle, policies: dict, jobs: list, pending: list,
          timings: dict):
    """Every case: the policies' runs here, then the baseline jobs' results (``pending``: their
    futures, or the jobs themselves to run here), assembled into the summary (the vehicle), the
    no-starts rows, the calibration rows and the figures' trajectories."""
    _say(f"PDQN-TD3 x {len(policies)} on every case", cfg)
    pol_runs = _policy_runs(cfg, veh, policies)
    _say(f"DP, CD-CS, ECMS, ECMS-trip: {len(jobs)} background jobs (the grid study, each vehicle "
         f"on the cycles of each length)", cfg)
    results = [baseline_job(p) if isinstance(p, dict) else p.result() for p in pending]
    summary, no_starts, calib, trajs, dp_times, study = {}, {}, {}, {}, [], []
    by_step: dict = {}
    for job, res in zip(jobs, results):
        if job["kind"] == "dp-study":
            study = res["rows"]
            timings["dp_study_s"] = res["wall_s"]
            continue
        for spec, case in zip(job["cycles"], res["cases"]):
            label = load_cycle(*spec).label
            if job["kind"] == "calibrated":
                calib[label] = case["rows"]
                continue
            dp_times += case["dp_s"]
            rows = {}
            for soc0 in SOC0S:
                base = case["rows"][str(soc0)]
                pol = pol_runs[job["kind"], label, soc0]
                row = {k: base[k] for k in ("dp", *BASELINES)}
                row["pdqn-td3"] = {str(seed): r.summary for seed, r in pol.items()}
                if "dp_paper" in base:
                    row["dp_paper"] = base["dp_paper"]
                for name in ("pdqn-td3", *BASELINES):
                    for x in tables.runs_of(row, name):
                        x["comparable_with_dp"] = comparable(x, veh.battery.soc_min)
                rows[str(soc0)] = row
                if case["trajectories"]:
                    best = min(pol, key=lambda s: pol[s].summary["cost_corrected_cny"])
                    t = case["trajectories"][str(soc0)]
                    trajs[soc0] = {"dp": t["dp"], "pdqn-td3": pol[best].trajectory,
                                   **{b: t[b] for b in BASELINES}}
                    parts, cum = _gap_by_step(case["to_go"][str(soc0)], trajs[soc0], pol, best)
                    by_step.setdefault("parts", {}).setdefault(label, {})[str(soc0)] = parts
                    by_step.setdefault("cumulative", {})[soc0] = cum
            (summary if job["kind"] == "main" else no_starts)[label] = rows
    timings["dp_solve_s_mean"] = float(np.mean(dp_times))
    order = [cyc.label for cyc in _experiments(cfg)]     # the experiments' order, not the jobs'
    summary, no_starts, calib = ({k: d[k] for k in order} for d in (summary, no_starts, calib))
    return summary, no_starts, calib, trajs, study, by_step


def _timings(veh: Vehicle, policies: dict, cfg: CompareConfig, timings: dict):
    wl = load_cycle("wltc", 1 if cfg.quick else 3)
    pol0 = next(iter(policies.values()))
    timings["simulate_s_mean"] = min(simulate(veh, wl, pol0, 0.8).summary["wall_s"]
                                     for _ in range(3))
    timings["simulate_ecms_s_mean"] = min(simulate(veh, wl, "ecms", 0.8).summary["wall_s"]
                                          for _ in range(3))


def _figures(veh: Vehicle, trajs: dict, wl: str, cycles: list, run_dir, out: Path,
             cumulative: dict) -> dict:
    fig = {}
    for soc0 in SOC0S:
        fig[f"gap_{soc0}"] = figures.gap_figure(
            trajs[soc0], cumulative[soc0], f"Where the gap to DP accrues, {wl}, SOC0 {soc0}",
            out / f"gap_{wl}_{soc0}.png").name
        fig[f"soc_{soc0}"] = figures.soc_figure(
            trajs[soc0], f"SOC on {wl} from SOC0 {soc0}", out / f"soc_{wl}_{soc0}.png").name
        fig[f"engine_{soc0}"] = figures.engine_points_figure(
            veh, trajs[soc0], f"Engine working points, {wl}, SOC0 {soc0}",
            out / f"engine_points_{wl}_{soc0}.png").name
        fig[f"motor_{soc0}"] = figures.motor_points_figure(
            veh, trajs[soc0], f"Drive-motor working points, {wl}, SOC0 {soc0}",
            out / f"motor_points_{wl}_{soc0}.png").name
    fig["cycles"] = figures.cycles_figure(cycles, out / "cycles.png").name
    curves = []
    if run_dir is not None:
        from ..rl.curves import read_metrics

        curves = [read_metrics(m) for m in sorted(Path(run_dir).glob("seed_*/metrics.csv"))]
    fig["return"] = figures.return_figure(curves, out / "training_return.png").name
    return fig


def run_compare(cfg: CompareConfig) -> dict:
    """Run everything and write the outputs; returns the summary dictionary."""
    t_start = time.perf_counter()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    veh = load_vehicle(cfg.vehicle)
    timings: dict = {}
    dp_cfg = (DPConfig(soc_points=31, torque_points=31, refine_above_pct=None) if cfg.quick
              else DPConfig())
    parallel = cfg.max_concurrent or (1 if cfg.quick else os.cpu_count() or 1)
    jobs = _baseline_jobs(cfg, dp_cfg)
    pool, pending = _start_baselines(jobs, parallel)   # DP and the baselines meanwhile
    try:
        policies, run_dir = _policies(cfg, veh, timings, parallel)
        summary, no_starts, calib, trajs, study, by_step = _runs(cfg, veh, policies, jobs,
                                                                 pending, timings)
    finally:
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)
    _timings(veh, policies, cfg, timings)
    _say("figures", cfg)
    fig = _figures(veh, trajs, next(iter(summary)), _experiments(cfg), run_dir, out,
                   by_step["cumulative"])
    timings["total_s"] = time.perf_counter() - t_start
    meta = dict(
        quick=cfg.quick, version=__version__, vehicle=veh.name, seeds=sorted(policies),
        steps=cfg.steps if not cfg.policy else None, policy=cfg.policy,
        training=_training_meta(cfg), dp=asdict(dp_cfg.resolved(veh)), ecms=ecms_params(),
        ecms_trip=ecms_params("ecms-trip"),
        start_fuel_g=float(veh.engine.start_fuel_g),
        end_soc_worth_cny_per_kwh=float(veh.cost.end_soc_worth_cny_per_kwh),
        python=platform.python_version(), **machine.describe(), timings=timings,
    )
    doc = dict(meta=meta, runs=summary, no_starts=no_starts, calibration=calib, dp_study=study,
               gap_by_step=by_step["parts"])
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
    tmp.replace(out / "summary.json")
    text = tables.make_tables(doc)
    (out / "tables.md").write_text(text + "\n")
    (out / "report.md").write_text(report.make_report(meta, text, fig, summary) + "\n")
    _say(text, cfg)
    _say(f"wrote {out}/summary.json, tables.md, report.md and {len(fig)} figures "
         f"in {timings['total_s']:.0f} s", cfg)
    return doc


def train_config(cfg: CompareConfig):
    """The training configuration of a compare run (tiny with ``quick``)."""
    from ..rl.pdqn_td3 import Config, configure

    name, repeat = cfg.experiments[0]
    tcfg = configure(Config(), total_steps=cfg.steps, cycle=name, repeat=repeat)
    if cfg.quick:
        # One environment and no DP teacher: 4 environments and the teacher's search compile
        # for much longer than this training runs (tests/conftest.py's TINY_TRAIN is this).
        tcfg = configure(tcfg, total_steps=2 * 1180, chunk_steps=1180, cycle="nedc", repeat=1,
                         n_envs=1, learning_starts=256, buffer_size=10_000,
                         epsilon_decay_steps=1000, teacher_weight=0.0)
    return tcfg


def _training_meta(cfg: CompareConfig) -> dict:
    """What was trained (or where the policies came from), as the report states it: never an
    absolute path of the machine that ran it."""
    if cfg.policy:
        return dict(policy=Path(cfg.policy).name)
    t = train_config(cfg)
    n = -(-t.total_steps // t.chunk_steps) * t.chunk_steps
    return dict(steps=n, cycle=t.env.cycle, repeat=t.env.repeat, soc0_low=t.env.soc0_low,
                soc0_high=t.env.soc0_high, trip_start_max=t.env.trip_start_max,
                trip_ends=t.env.trip_ends, shaping=t.env.shaping,
                charge_band=t.env.charge_band, reserve_soc=t.env.reserve_soc,
                burst_reserve_soc=t.env.burst_reserve_soc,
                policy_critic=t.policy_critic)


def ecms_params(name: str = "ecms") -> dict:
    """An ECMS baseline's parameters (its defaults, as simulated here)."""
    e = get_strategy(name)
    out = dict(lambda0=float(e.lambda0), k_soc=float(e.k_soc), soc_target=float(e.soc_target),
               torque_points=int(e.torque_points), min_on_s=float(e.min_on_s))
    if name == "ecms-trip":
        out.update(soc_end=float(e.soc_end))
    return out
