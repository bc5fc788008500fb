"""Training runs: compiled chunks, checkpoints, resume, evaluation, metrics, policies, seeds.

Run folder layout (``runs/NAME``)::

    config.json                      the Config of the run (every seed)
    seed_<s>/checkpoint.npz          full training state after the last finished chunk (atomic)
    seed_<s>/metrics.csv             one row per chunk, namespaced keys (see docs/pdqn_td3.md)
    seed_<s>/policy.npz              final deterministic policy
    seed_<s>/best_policy.npz         policy with the best mean evaluation cost
    policy.npz                       best seed's final policy (for `simulate --policy runs/NAME`)
    summary.json, learning_curve.png mean and std over seeds
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..cycles import load_cycle
from ..simulation import simulate
from ..vehicle import Vehicle
from . import env as E
from .pdqn_td3 import Config, TrainState, first_critic, init_train_state, train_chunk_jit
from .policy import PolicyStrategy, save_policy

EVAL_SOC0 = (0.8, 0.3)
METRIC_KEYS = (
    "global_step", "charts/episode_cost_cny", "charts/episode_return", "charts/epsilon",
    "charts/infeasible_pct", "charts/sps", "losses/critic", "losses/actor", "losses/q_mean",
    "eval/cost_cny_soc0.8", "eval/cost_cny_soc0.3", "eval/clutch_pct_soc0.8",
    "eval/clutch_pct_soc0.3",
)


def _save_state(path: Path, ts: TrainState, extra: dict):
    leaves = jax.tree_util.tree_leaves(ts)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, meta=np.asarray(json.dumps(extra)),
             **{f"leaf_{i}": np.asarray(x) for i, x in enumerate(leaves)})
    tmp.replace(path)


def _load_state(path: Path, like: TrainState):
    with np.load(path, allow_pickle=False) as data:
        leaves, treedef = jax.tree_util.tree_flatten(like)
        new = [jnp.asarray(data[f"leaf_{i}"], dtype=leaf.dtype) for i, leaf in enumerate(leaves)]
        meta = json.loads(str(data["meta"]))
    return jax.tree_util.tree_unflatten(treedef, new), meta


def evaluate(veh: Vehicle, policy: PolicyStrategy, cycle, soc0s=EVAL_SOC0) -> dict:
    """Deterministic evaluation through :func:`phev_ems.simulate` at each SOC0."""
    return {s: simulate(veh, cycle, policy, s).summary for s in soc0s}


def env_params_of(cfg: Config, veh: Vehicle, cycle) -> E.EnvParams:
    """The training environment of ``cfg`` on ``cycle`` (SOC0 range and reward settings)."""
    return E.make_env_params(veh, cycle, (cfg.soc0_low, cfg.soc0_high), cfg.reward_scale,
                             cfg.equivalence_factor,
                             (cfg.equivalence_soc_low, cfg.equivalence_soc_high))


def policy_of(cfg: Config, ts: TrainState) -> PolicyStrategy:
    return PolicyStrategy(ts.agent.actor, first_critic(ts.agent.critics),
                          multipass=cfg.multipass, name=cfg.algo, bound=cfg.bound)


def train_seed(cfg: Config, veh: Vehicle, out: Path, resume: bool = False, progress: bool = True,
               eval_cycle=None, stop_after_chunks: int | None = None) -> dict:
    """Train one seed into ``out`` (a folder). Returns the final summary of the seed.

    ``stop_after_chunks`` ends the run early after that many chunks of this call (used to test
    interruption and resume).
    """
    cfg.validate()
    out.mkdir(parents=True, exist_ok=True)
    cycle = load_cycle(cfg.cycle, cfg.repeat)
    eval_cycle = eval_cycle or cycle
    params = env_params_of(cfg, veh, cycle)
    n_chunks = math.ceil(cfg.total_steps / cfg.chunk_steps)
    ts = init_train_state(cfg, params)
    ckpt = out / "checkpoint.npz"
    metrics_path = out / "metrics.csv"
    done_chunks, best, rows = 0, math.inf, []
    if resume and ckpt.is_file():
        ts, meta = _load_state(ckpt, ts)
        done_chunks, best, rows = meta["chunks"], meta["best"], meta["rows"]
    else:  # a fresh run: drop what an earlier run left in this folder
        for f in (ckpt, metrics_path):
            f.unlink(missing_ok=True)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_chunks * cfg.chunk_steps, initial=done_chunks * cfg.chunk_steps,
                   desc=f"{cfg.algo} seed {cfg.seed}", unit="step", unit_scale=True)
    last_cost = math.nan
    ran = 0
    while done_chunks < n_chunks:
        t0 = time.perf_counter()
        ts, m = train_chunk_jit(cfg, params, ts, cfg.chunk_steps)
        m = jax.device_get(m)
        sps = cfg.chunk_steps / (time.perf_counter() - t0)
        done_chunks += 1
        ran += 1
        ends = np.asarray(m["done"], bool)
        if ends.any():
            last_cost = float(np.asarray(m["episode_cost"])[ends][-1])
        policy = policy_of(cfg, ts)
        ev = evaluate(veh, policy, eval_cycle)
        step = done_chunks * cfg.chunk_steps
        eps = float(jnp.clip(step / max(cfg.epsilon_decay_steps, 1), 0, 1))
        row = {
            "global_step": step,
            "charts/episode_cost_cny": last_cost,
            "charts/episode_return": (float(np.asarray(m["episode_return"])[ends][-1])
                                      if ends.any() else math.nan),
            "charts/epsilon": cfg.epsilon_start + eps * (cfg.epsilon_end - cfg.epsilon_start),
            "charts/infeasible_pct": float(np.mean(m["infeasible"]) * 100),
            "charts/sps": sps,
            "losses/critic": _nanmean(m["loss_critic"]),
            "losses/actor": _nanmean(m["loss_actor"]),
            "losses/q_mean": _nanmean(m["loss_q"]),
        }
        for s in EVAL_SOC0:
            row[f"eval/cost_cny_soc{s}"] = ev[s]["cost_cny"]
            row[f"eval/clutch_pct_soc{s}"] = ev[s]["clutch_engaged_pct"]
        rows.append(row)
        score = float(np.mean([selection_score(ev[s]) for s in EVAL_SOC0]))
        if score < best:
            best = score
            save_policy(out / "best_policy.npz", policy,
                        dict(seed=cfg.seed, step=step, eval_cost=score))
        _write_metrics(metrics_path, rows)
        _save_state(ckpt, ts, dict(chunks=done_chunks, best=best, rows=rows))
        if bar is not None:
            bar.update(cfg.chunk_steps)
            bar.set_postfix(ep_cost=f"{last_cost:.2f}", eval08=f"{ev[0.8]['cost_cny']:.2f}",
                            eval03=f"{ev[0.3]['cost_cny']:.2f}", sps=f"{sps:.0f}")
        if stop_after_chunks is not None and ran >= stop_after_chunks and done_chunks < n_chunks:
            if bar is not None:
                bar.close()
            return dict(interrupted=True, chunks=done_chunks)
    if bar is not None:
        bar.close()
    policy = policy_of(cfg, ts)
    save_policy(out / "policy.npz", policy, dict(seed=cfg.seed, step=done_chunks * cfg.chunk_steps))
    ev = evaluate(veh, policy, eval_cycle)
    result = dict(seed=cfg.seed, steps=done_chunks * cfg.chunk_steps,
                  train_sps=float(np.nanmean([r["charts/sps"] for r in rows[1:]] or [math.nan])),
                  eval={str(s): ev[s] for s in EVAL_SOC0})
    (out / "result.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def selection_score(summary: dict) -> float:
    """What the best-policy checkpoint minimizes: the cost, plus 100 CNY per second of unmet
    demand, plus 30 CNY per unit of SOC ended below 0.3 (about 3.6 CNY/kWh, the price of making
    that energy with the engine), so that a policy cannot look cheap by emptying the battery
    below DP's window."""
    return (summary["cost_cny"] + 100.0 * summary["shortfall_s"]
            + 30.0 * max(0.0, 0.3 - summary["soc_end"]))


def _nanmean(a) -> float:
    a = np.asarray(a, float)
    return float(np.nanmean(a)) if np.isfinite(a).any() else math.nan


def _write_metrics(path: Path, rows: list[dict]):
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(METRIC_KEYS))
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in METRIC_KEYS})
    tmp.replace(path)


def train(cfg: Config, seeds, out_dir, veh: Vehicle | None = None, resume: bool = False,
          progress: bool = True, max_concurrent: int = 1) -> dict:
    """Train every seed into ``out_dir``; writes config.json, summary.json, the learning curve
    and the best seed's policy as ``out_dir/policy.npz``. ``max_concurrent`` > 1 trains that
    many seeds at once in separate processes (phev_ems.runner; same results)."""
    from ..vehicle import load_vehicle

    veh = veh or load_vehicle()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(dict(asdict(cfg), seeds=list(seeds)), indent=2) + "\n")
    t0 = time.perf_counter()
    if max_concurrent > 1 and len(seeds) > 1:
        from ..runner import train_seeds

        results = train_seeds(cfg, seeds, out, veh, resume, max_concurrent, progress=progress)
    else:
        results = [train_seed(replace(cfg, seed=int(s)), veh, out / f"seed_{s}", resume,
                              progress) for s in seeds]
    summary = summarize_seeds(results)
    summary["wall_s"] = time.perf_counter() - t0
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    best = min(results, key=lambda r: np.mean([r["eval"][str(s)]["cost_cny"] for s in EVAL_SOC0]))
    src = out / f"seed_{best['seed']}" / "policy.npz"
    (out / "policy.npz").write_bytes(src.read_bytes())
    try:
        from .curves import plot_learning_curve

        plot_learning_curve(out, [f"seed_{s}" for s in seeds])
    except ImportError:
        pass
    return summary


def summarize_seeds(results: list[dict]) -> dict:
    out = dict(seeds=[r["seed"] for r in results], per_seed=results)
    for s in EVAL_SOC0:
        for key in ("cost_cny", "fuel_l", "clutch_engaged_pct", "soc_end"):
            vals = np.array([r["eval"][str(s)][key] for r in results], float)
            out[f"{key}_soc{s}_mean"] = float(vals.mean())
            out[f"{key}_soc{s}_std"] = float(vals.std())
    out["train_sps_mean"] = float(np.nanmean([r["train_sps"] for r in results]))
    return out
