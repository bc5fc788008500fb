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
import hashlib
import json
import math
import time
from dataclasses import asdict, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..cycles import load_cycle
from ..defaults import EVAL_SOC0, PAPER_SOC_LOW
from ..errors import InputError
from ..simulation import simulate
from ..vehicle import Vehicle
from . import env as E
from .pdqn_td3 import (
    Config,
    TrainState,
    first_critic,
    init_train_state,
    train_chunk_jit,
)
from .policy import PolicyStrategy, save_policy

CHECKPOINT_FORMAT = "phev-ems-train-checkpoint-v2"
"""v2: leaves stored with their tree paths, the run's config and vehicle fingerprint."""
METRIC_KEYS = (
    "global_step", "charts/episode_cost_cny", "charts/episode_return", "charts/epsilon",
    "charts/infeasible_pct", "charts/sps", "losses/critic", "losses/actor", "losses/q_mean",
    "eval/cost_cny_soc0.8", "eval/cost_cny_soc0.3", "eval/clutch_pct_soc0.8",
    "eval/clutch_pct_soc0.3",
)


def vehicle_fingerprint(veh: Vehicle) -> str:
    """A short hash of every parameter and map of a vehicle (to tell runs on other cars apart)."""
    h = hashlib.sha256(veh.name.encode())
    for leaf in jax.tree_util.tree_leaves(veh):
        h.update(np.asarray(leaf).tobytes())
    return h.hexdigest()[:16]


def _structure(ts: TrainState) -> list[list]:
    """[path, shape, dtype] of every leaf of a training state."""
    flat, _ = jax.tree_util.tree_flatten_with_path(ts)
    return [[jax.tree_util.keystr(p), list(np.shape(x)), str(np.asarray(x).dtype)]
            for p, x in flat]


def run_identity(cfg: Config, veh: Vehicle) -> dict:
    """What a checkpoint must match to be resumed: the config (but the seed's folder) and car."""
    return dict(config=asdict(cfg), vehicle=vehicle_fingerprint(veh))


def _save_state(path: Path, ts: TrainState, extra: dict, identity: dict):
    leaves = jax.tree_util.tree_leaves(ts)
    meta = dict(format=CHECKPOINT_FORMAT, structure=_structure(ts), **identity, **extra)
    tmp = path.with_name(path.name + ".tmp.npz")
    try:
        np.savez(tmp, meta=np.asarray(json.dumps(meta)),
                 **{f"leaf_{i}": np.asarray(x) for i, x in enumerate(leaves)})
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def _differences(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Keys whose values differ between two nested dicts (dotted names)."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _differences(va, vb, f"{prefix}{k}.")
        elif va != vb:
            out.append(f"{prefix}{k}: {vb!r} in the checkpoint, {va!r} now")
    return out


def _load_state(path: Path, like: TrainState, identity: dict):
    """The training state of a checkpoint, checked against the structure of ``like`` and the
    run's identity (config and vehicle); a clear InputError on any mismatch or damage."""
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            if meta.get("format") != CHECKPOINT_FORMAT:
                raise InputError(f"{path}: checkpoint format {meta.get('format')!r} is not "
                                 f"{CHECKPOINT_FORMAT!r} (from another phev-ems version)")
            diff = _differences(identity, {k: meta.get(k) for k in identity})
            if diff:
                raise InputError(f"{path}: the checkpoint is of another run ({'; '.join(diff)})"
                                 "; resume with the run's own settings or start a fresh run")
            if meta["structure"] != _structure(like):
                raise InputError(f"{path}: the checkpoint's training state does not have the "
                                 "structure of this phev-ems version's agent")
            leaves, treedef = jax.tree_util.tree_flatten(like)
            new = [jnp.asarray(data[f"leaf_{i}"], dtype=leaf.dtype)
                   for i, leaf in enumerate(leaves)]
    except InputError:
        raise
    except Exception as exc:  # a damaged file: zip, CRC, JSON, missing entries
        raise InputError(f"{path}: damaged checkpoint ({type(exc).__name__}: {exc})") from None
    return jax.tree_util.tree_unflatten(treedef, new), meta


def evaluate(veh: Vehicle, policy: PolicyStrategy, cycle, soc0s=EVAL_SOC0) -> dict:
    """Deterministic evaluation through :func:`phev_ems.simulate` at each SOC0."""
    return {s: simulate(veh, cycle, policy, s).summary for s in soc0s}


def env_params_of(cfg: Config, veh: Vehicle, cycle) -> E.EnvParams:
    """The training environment of ``cfg`` on ``cycle`` (SOC0 range and reward settings)."""
    return E.make_env_params(veh, cycle, cfg.env)


def policy_of(cfg: Config, ts: TrainState) -> PolicyStrategy:
    return PolicyStrategy(ts.agent.actor, first_critic(ts.agent.critics),
                          multipass=cfg.multipass, name=cfg.algo, bound=cfg.bound,
                          observation=cfg.env.observation)


def _metrics_row(cfg: Config, m: dict, step: int, sps: float, last_cost: float, ev: dict) -> dict:
    """One row of metrics.csv after a chunk (keys METRIC_KEYS)."""
    ends = np.asarray(m["done"], bool)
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
    return row


def _start(cfg: Config, params, out: Path, resume: bool, identity: dict):
    """(training state, chunks done, best score, metric rows): fresh, or from the checkpoint."""
    ts = init_train_state(cfg, params)
    ckpt = out / "checkpoint.npz"
    if resume and ckpt.is_file():
        ts, meta = _load_state(ckpt, ts, identity)
        return ts, meta["chunks"], meta["best"], meta["rows"]
    for f in (ckpt, out / "metrics.csv"):  # a fresh run: drop what an earlier run left here
        f.unlink(missing_ok=True)
    return ts, 0, math.inf, []


def train_seed(cfg: Config, veh: Vehicle, out: Path, resume: bool = False, progress: bool = True,
               eval_cycle=None, stop_after_chunks: int | None = None) -> dict:
    """Train one seed into ``out`` (a folder). Returns the final summary of the seed.

    ``stop_after_chunks`` ends the run early after that many chunks of this call (used to test
    interruption and resume).
    """
    cfg.validate()
    out.mkdir(parents=True, exist_ok=True)
    cycle = load_cycle(cfg.env.cycle, cfg.env.repeat)
    eval_cycle = eval_cycle or cycle
    params = env_params_of(cfg, veh, cycle)
    n_chunks = math.ceil(cfg.total_steps / cfg.chunk_steps)
    identity = run_identity(cfg, veh)
    ts, done_chunks, best, rows = _start(cfg, params, out, resume, identity)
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
        rows.append(_metrics_row(cfg, m, step, sps, last_cost, ev))
        score = float(np.mean([selection_score(ev[s]) for s in EVAL_SOC0]))
        if score < best:
            best = score
            save_policy(out / "best_policy.npz", policy,
                        dict(seed=cfg.seed, step=step, eval_cost=score))
        _write_metrics(out / "metrics.csv", rows)
        _save_state(out / "checkpoint.npz", ts, dict(chunks=done_chunks, best=best, rows=rows),
                    identity)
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
    return _finish(cfg, veh, ts, out, done_chunks, rows, eval_cycle)


def _finish(cfg, veh, ts, out: Path, done_chunks: int, rows: list, eval_cycle) -> dict:
    """Save the final policy, evaluate it and write result.json."""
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
            + 30.0 * max(0.0, PAPER_SOC_LOW - summary["soc_end"]))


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
    config = dict(asdict(cfg), seeds=list(seeds))
    old = out / "config.json"
    if resume and old.is_file():
        diff = _differences(config, json.loads(old.read_text()))
        if diff:
            raise InputError(f"--resume with other settings than the run in {out} "
                             f"({'; '.join(diff)})")
    old.write_text(json.dumps(config, indent=2) + "\n")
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
