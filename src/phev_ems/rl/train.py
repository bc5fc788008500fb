"""Training runs: compiled chunks, checkpoints, resume, evaluation, metrics, policies, seeds.

Run folder layout (``runs/NAME``)::

    config.json                      the Config of the run (every seed), seeds and vehicle
    run.lock                         while a process writes the folder (pid, host, start)
    seed_<s>/checkpoint.npz          full training state after the last finished chunk (atomic,
                                     sha256 of its arrays in its meta)
    seed_<s>/checkpoint.prev.npz     the one before (used on resume if the latest is damaged;
                                     that one is then set aside as checkpoint.damaged.npz)
    seed_<s>/tb/                     TensorBoard scalars of metrics.csv (if a writer is installed)
    seed_<s>/metrics.csv             one row per chunk, namespaced keys (see docs/pdqn_td3.md)
    seed_<s>/policy.npz              final deterministic policy
    seed_<s>/best_policy.npz         policy with the best selection score (selection_score)
    policy.npz                       the final policy of the seed with the best selection score
                                     (for `simulate --policy runs/NAME`)
    summary.json, learning_curve.png mean and std over seeds
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..cycles import load_cycle
from ..defaults import EVAL_SOC0, PAPER_SOC_LOW
from ..errors import InputError
from ..runfolder import (
    RunLock,
    clean_tmp,
    require_finite,
    save_npz,
    scalar_writer,
    vehicle_fingerprint,
    verify_npz,
    write_json,
    write_scalars,
)
from ..simulation import simulate
from ..vehicle import Vehicle
from . import env as E
from .pdqn_td3 import (
    Config,
    TrainState,
    init_train_state,
    policy_critic,
    train_chunk_jit,
)
from .policy import PolicyStrategy, save_policy

CHECKPOINT_FORMAT = "phev-ems-train-checkpoint-v2"
"""v2: leaves stored with their tree paths, the run's config and vehicle fingerprint."""
METRIC_KEYS = (
    "global_step", "charts/episode_cost_cny", "charts/episode_return", "charts/epsilon",
    "charts/infeasible_pct", "charts/sps", "losses/critic", "losses/actor", "losses/q_mean",
    "eval/cost_cny_soc0.8", "eval/cost_cny_soc0.3", "eval/clutch_pct_soc0.8",
    "eval/clutch_pct_soc0.3", "eval/shortfall_s_soc0.8", "eval/shortfall_s_soc0.3",
)
"""eval/shortfall_s_*: seconds of unmet demand of the evaluation; its cost is no result if > 0."""
PREV_CHECKPOINT = "checkpoint.prev.npz"


def _structure(ts: TrainState) -> list[list]:
    """[path, shape, dtype] of every leaf of a training state."""
    flat, _ = jax.tree_util.tree_flatten_with_path(ts)
    return [[jax.tree_util.keystr(p), list(np.shape(x)), str(np.asarray(x).dtype)]
            for p, x in flat]


def run_identity(cfg: Config, veh: Vehicle) -> dict:
    """What a checkpoint must match to be resumed: the config (but the seed's folder) and car."""
    return dict(config=asdict(cfg), vehicle=vehicle_fingerprint(veh))


def _save_state(path: Path, ts: TrainState, extra: dict, identity: dict):
    """Write the checkpoint atomically (sha256 of its arrays in the meta); the one it replaces
    is kept as checkpoint.prev.npz, used on resume when the latest turns out damaged."""
    leaves = jax.tree_util.tree_leaves(ts)
    meta = dict(format=CHECKPOINT_FORMAT, structure=_structure(ts), **identity, **extra)
    save_npz(path, meta, {f"leaf_{i}": np.asarray(x) for i, x in enumerate(leaves)},
             keep_prev=path.with_name(PREV_CHECKPOINT))


CLI_FLAGS = {"algo": "--algo", "env.cycle": "--cycle", "env.repeat": "--repeat",
             "total_steps": "--steps", "vehicle": "--vehicle", "seeds": "--seeds"}
"""Names of the command-line flags behind settings, used in the messages of a refused resume."""


def _differences(a: dict, b: dict, prefix: str = "", then: str = "in the checkpoint"
                 ) -> list[str]:
    """Keys whose values differ between two nested dicts (dotted names; a setting of the CLI
    named by its flag too)."""
    out = []
    for k in sorted(set(a) | set(b)):
        va, vb = a.get(k), b.get(k)
        name = f"{prefix}{k}"
        if isinstance(va, dict) and isinstance(vb, dict):
            out += _differences(va, vb, f"{name}.", then)
        elif va != vb:
            bare = name.removeprefix("config.")
            flag = CLI_FLAGS.get(bare) or CLI_FLAGS.get(bare.split(".")[0])
            label = f"{flag} ({name})" if flag else name
            out.append(f"{label}: {vb!r} {then}, {va!r} now")
    return out


class DamagedCheckpoint(InputError):
    """A checkpoint file that cannot be read or fails its checksum."""


def _check_identity(path: Path, meta: dict, identity: dict):
    """An InputError naming every setting in which a checkpoint's run differs from this one."""
    diff = _differences(identity, {k: meta.get(k) for k in identity})
    if diff:
        raise InputError(f"{path}: the checkpoint is of another run ({'; '.join(diff)})"
                         "; resume with the run's own settings or start a fresh run")


def _refuse_other_runs(out: Path, identity: dict):
    """Before anything is built (the DP potential, the compiled chunk): refuse to resume the
    checkpoint of another run, read from the latest checkpoint whose meta reads; damage and
    other formats are left to :func:`_start`."""
    for path in (out / "checkpoint.npz", out / PREV_CHECKPOINT):
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
        except Exception:   # missing or damaged: the next one, or _start's handling
            continue
        if meta.get("format") == CHECKPOINT_FORMAT:
            _check_identity(path, meta, identity)
        return


def _load_state(path: Path, like: TrainState, identity: dict):
    """The training state of a checkpoint, checked against its sha256, the structure of
    ``like`` and the run's identity (config and vehicle); a clear InputError on any mismatch or
    damage (:class:`DamagedCheckpoint` for damage)."""
    try:
        with np.load(path, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            if meta.get("format") != CHECKPOINT_FORMAT:
                raise InputError(f"{path}: checkpoint format {meta.get('format')!r} is not "
                                 f"{CHECKPOINT_FORMAT!r} (from another phev-ems version)")
            verify_npz(data, meta, path)
            _check_identity(path, meta, identity)
            if meta["structure"] != _structure(like):
                raise InputError(f"{path}: the checkpoint's training state does not have the "
                                 "structure of this phev-ems version's agent")
            leaves, treedef = jax.tree_util.tree_flatten(like)
            new = [jnp.asarray(data[f"leaf_{i}"], dtype=leaf.dtype)
                   for i, leaf in enumerate(leaves)]
    except InputError:
        raise
    except Exception as exc:  # a damaged file: zip, CRC, JSON, checksum, missing entries
        raise DamagedCheckpoint(f"{path}: damaged checkpoint ({type(exc).__name__}: {exc})"
                                ) from None
    return jax.tree_util.tree_unflatten(treedef, new), meta


def evaluate(veh: Vehicle, policy: PolicyStrategy, cycle, soc0s=EVAL_SOC0) -> dict:
    """Deterministic evaluation through :func:`phev_ems.simulate` at each SOC0."""
    return {s: simulate(veh, cycle, policy, s).summary for s in soc0s}


POTENTIAL_FILE = "dp_potential.npz"
"""The DP potential of shaping ``dp``, shared by the seeds of a run (next to their folders)."""


def env_params_of(cfg: Config, veh: Vehicle, cycle, potential_file=None) -> E.EnvParams:
    """The training environment of ``cfg`` on ``cycle`` (SOC0 range and reward settings);
    ``potential_file``: where the seeds of a run share their DP potential."""
    return E.make_env_params(veh, cycle, cfg.env, potential_file)


def policy_of(cfg: Config, ts: TrainState) -> PolicyStrategy:
    """The policy of the training state (its online or target networks: ``policy_networks``;
    the discrete action by the twins' mean or Q_1: ``policy_critic``)."""
    ag = ts.agent
    actor, critics = ((ag.actor_target, ag.critics_target) if cfg.policy_networks == "target"
                      else (ag.actor, ag.critics))
    return PolicyStrategy(actor, policy_critic(cfg, critics),
                          multipass=cfg.multipass, name=cfg.algo, bound=cfg.bound,
                          observation=cfg.env.observation, min_on_s=float(cfg.env.min_on_s),
                          charge_band=float(cfg.env.charge_band),
                          reserve_soc=float(cfg.env.reserve_soc),
                          burst_reserve_soc=float(cfg.env.burst_reserve_soc),
                          critic_form=cfg.critic_form, reward_scale=float(cfg.env.reward_scale))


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
        row[f"eval/shortfall_s_soc{s}"] = ev[s]["shortfall_s"]
    return row


def _start(cfg: Config, params, out: Path, resume: bool, overwrite: bool, identity: dict):
    """(training state, chunks done, best score, metric rows): fresh, or from the checkpoint
    (the previous one when the latest is damaged, with a note)."""
    ts = init_train_state(cfg, params)
    ckpt, prev = out / "checkpoint.npz", out / PREV_CHECKPOINT
    if resume:
        for path in (ckpt, prev):
            if not path.is_file():
                continue
            try:
                ts, meta = _load_state(path, ts, identity)
            except DamagedCheckpoint as exc:
                if path == prev or not prev.is_file():
                    raise
                path.replace(out / "checkpoint.damaged.npz")   # kept aside, never rotated in
                print(f"phev-ems: note: {exc}; resuming from the previous checkpoint {prev.name}"
                      " (one chunk earlier; the damaged file is checkpoint.damaged.npz)",
                      file=sys.stderr)
                continue
            return ts, meta["chunks"], meta["best"], meta["rows"]
    elif (ckpt.is_file() or prev.is_file()) and not overwrite:
        raise InputError(f"{out} holds the checkpoint of an earlier run: --resume to continue "
                         "it, --overwrite to start afresh (it is then lost), or another --out")
    for f in (ckpt, prev, out / "metrics.csv", out / "best_policy.npz"):  # a fresh run
        f.unlink(missing_ok=True)
    return ts, 0, math.inf, []


def _flag(ev: dict, s: float) -> str:
    """Evaluation cost for display: flagged when the demand was missed."""
    return f"{ev[s]['cost_cny']:.2f}" + (f"(missed {ev[s]['shortfall_s']:.0f}s)"
                                          if ev[s]["shortfall_s"] > 0 else "")


def train_seed(cfg: Config, veh: Vehicle, out: Path, resume: bool = False, progress: bool = True,
               eval_cycle=None, stop_after_chunks: int | None = None,
               overwrite: bool = False) -> dict:
    """Train one seed into ``out`` (a folder, locked while training). Returns the final summary
    of the seed.

    Without ``resume`` a folder that holds a checkpoint is refused unless ``overwrite``.
    ``stop_after_chunks`` ends the run early after that many chunks of this call (used to test
    interruption and resume).
    """
    cfg.validate()
    out = Path(out)
    with RunLock(out):
        clean_tmp(out)
        return _train_locked(cfg, veh, out, resume, overwrite, progress, eval_cycle,
                             stop_after_chunks)


def _train_locked(cfg, veh, out: Path, resume, overwrite, progress, eval_cycle, stop_after):
    identity = run_identity(cfg, veh)
    if resume:
        _refuse_other_runs(out, identity)
    cycle = load_cycle(cfg.env.cycle, cfg.env.repeat)
    eval_cycle = eval_cycle or cycle
    params = env_params_of(cfg, veh, cycle, out.parent / POTENTIAL_FILE)
    n_chunks = math.ceil(cfg.total_steps / cfg.chunk_steps)
    ts, done_chunks, best, rows = _start(cfg, params, out, resume, overwrite, identity)
    tb = scalar_writer(out / "tb")
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=n_chunks * cfg.chunk_steps, initial=done_chunks * cfg.chunk_steps,
                   desc=f"{cfg.algo} seed {cfg.seed}", unit="step", unit_scale=True)
    last_cost = math.nan
    ran = 0
    try:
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
            _save_state(out / "checkpoint.npz", ts,
                        dict(chunks=done_chunks, best=best, rows=rows), identity)
            write_scalars(tb, rows[-1:])
            if bar is not None:
                bar.update(cfg.chunk_steps)
                bar.set_postfix(ep_cost=f"{last_cost:.2f}", eval08=_flag(ev, 0.8),
                                eval03=_flag(ev, 0.3), sps=f"{sps:.0f}")
            if stop_after is not None and ran >= stop_after and done_chunks < n_chunks:
                return dict(interrupted=True, chunks=done_chunks)
    finally:
        if bar is not None:
            bar.close()
        if tb is not None:
            tb.close()
    return _finish(cfg, veh, ts, out, done_chunks, rows, eval_cycle)


def _finish(cfg, veh, ts, out: Path, done_chunks: int, rows: list, eval_cycle) -> dict:
    """Save the final policy, evaluate it and write result.json."""
    policy = policy_of(cfg, ts)
    save_policy(out / "policy.npz", policy, dict(seed=cfg.seed, step=done_chunks * cfg.chunk_steps))
    ev = evaluate(veh, policy, eval_cycle)
    for s in EVAL_SOC0:
        require_finite(ev[s], ("cost_cny", "fuel_l", "soc_end"),
                       f"{out}: evaluation of the final policy at SOC0 {s}")
    result = dict(seed=cfg.seed, steps=done_chunks * cfg.chunk_steps,
                  train_sps=train_sps(rows), eval={str(s): ev[s] for s in EVAL_SOC0})
    write_json(out / "result.json", result)
    return result


def train_sps(rows: list) -> float | None:
    """Mean environment steps per second over the chunks after the first (which includes the
    compilation); the first chunk's rate when it is the only one; None without rows."""
    sps = [r["charts/sps"] for r in rows]
    sps = sps[1:] or sps
    return float(np.mean(sps)) if sps else None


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
    try:
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(METRIC_KEYS))
            w.writeheader()
            for r in rows:
                w.writerow({k: r.get(k, "") for k in METRIC_KEYS})
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def run_config(cfg: Config, seeds, veh: Vehicle, vehicle_file: str | None = None) -> dict:
    """What config.json records, and what ``--resume`` must match: the Config, the seeds and
    the vehicle (name, fingerprint; the file only for information)."""
    return dict(asdict(cfg), seeds=[int(s) for s in seeds],
                vehicle=dict(name=veh.name, fingerprint=vehicle_fingerprint(veh)),
                vehicle_file=vehicle_file)


def _check_resume(out: Path, config: dict, resume: bool, overwrite: bool):
    old = out / "config.json"
    if not old.is_file():
        return
    if resume:
        try:
            before = json.loads(old.read_text())
        except (OSError, ValueError) as exc:
            raise InputError(f"{old}: unreadable ({exc}); cannot check the resume") from None
        diff = _differences({k: v for k, v in config.items() if k != "vehicle_file"},
                            {k: v for k, v in before.items() if k != "vehicle_file"},
                            then="in the run")
        if diff:
            raise InputError(f"--resume with other settings than the run in {out} "
                             f"({'; '.join(diff)})")
    elif not overwrite and any(out.glob("seed_*/checkpoint*.npz")):
        raise InputError(f"{out} holds an earlier training run: --resume to continue it, "
                         "--overwrite to start afresh (it is then lost), or another --out")


def train(cfg: Config, seeds, out_dir, veh: Vehicle | None = None, resume: bool = False,
          progress: bool = True, max_concurrent: int = 1, overwrite: bool = False,
          vehicle_file: str | None = None) -> dict:
    """Train every seed into ``out_dir`` (locked while training); writes config.json,
    summary.json, the learning curve and the best seed's policy (least selection score) as
    ``out_dir/policy.npz``. A folder with an earlier run is refused unless ``resume`` (same
    settings) or ``overwrite``. ``max_concurrent`` > 1 trains that many seeds at once in separate
    processes (phev_ems.runner; same results)."""
    from ..vehicle import load_vehicle

    veh = veh or load_vehicle()
    out = Path(out_dir)
    config = run_config(cfg, seeds, veh, vehicle_file)
    with RunLock(out):
        clean_tmp(out)
        _check_resume(out, config, resume, overwrite)
        write_json(out / "config.json", config)
        t0 = time.perf_counter()
        if max_concurrent > 1 and len(seeds) > 1:
            from ..runner import train_seeds

            results = train_seeds(train_seed, cfg, seeds, out, veh, resume, max_concurrent,
                                  progress=progress, overwrite=overwrite)
        else:
            results = [train_seed(replace(cfg, seed=int(s)), veh, out / f"seed_{s}", resume,
                                  progress, overwrite=overwrite) for s in seeds]
        summary = summarize_seeds(results)
        summary["wall_s"] = time.perf_counter() - t0
        write_json(out / "summary.json", summary)
        best = min(results, key=lambda r: np.mean([selection_score(r["eval"][str(s)])
                                                   for s in EVAL_SOC0]))
        src = out / f"seed_{best['seed']}" / "policy.npz"
        tmp = out / "policy.npz.tmp"
        try:
            tmp.write_bytes(src.read_bytes())
            tmp.replace(out / "policy.npz")
        finally:
            tmp.unlink(missing_ok=True)
        try:
            from .curves import plot_learning_curve

            plot_learning_curve(out, [f"seed_{s}" for s in seeds])
        except ImportError:
            pass
    return summary


def summarize_seeds(results: list[dict]) -> dict:
    """Mean and std over seeds of the final evaluations; ``shortfall_s_soc{s}_max`` (the worst
    seed's unmet demand) and ``valid_soc{s}`` (every seed met the demand) say whether the costs
    are results at all."""
    out = dict(seeds=[r["seed"] for r in results], per_seed=results)
    for s in EVAL_SOC0:
        for key in ("cost_cny", "fuel_l", "clutch_engaged_pct", "soc_end"):
            vals = np.array([r["eval"][str(s)][key] for r in results], float)
            out[f"{key}_soc{s}_mean"] = float(vals.mean())
            out[f"{key}_soc{s}_std"] = float(vals.std())
        short = max(float(r["eval"][str(s)]["shortfall_s"]) for r in results)
        out[f"shortfall_s_soc{s}_max"] = short
        out[f"valid_soc{s}"] = short == 0
    sps = [r["train_sps"] for r in results if r["train_sps"] is not None]
    out["train_sps_mean"] = float(np.mean(sps)) if sps else None
    return out
