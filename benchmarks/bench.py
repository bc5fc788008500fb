"""Benchmarks: prints a table and writes benchmarks/results.json.

    python benchmarks/bench.py [--quick]

Figures (issue targets in brackets):
* sim_3xwltc_ms: one CD-CS simulation of 3xWLTC (5,400 steps) after compile [<= 10 ms]
* batch_vehicle_steps_per_s: 256 initial SOCs vmapped over 3xWLTC [>= 1e6 vehicle-steps/s]
* dp_NxM_s: DP on 3xWLTC after compile, SOC x engine states (off/on), the paper grid 61 x 121
  [<= 1 s] and finer; dp_*_replay_error_pct; peak RSS [<= 2 GB]
* rl_train_env_steps_per_s: PDQN-TD3 training throughput [>= 3000]
* rl_train_hamiltonian_env_steps_per_s: the same with the Hamiltonian critic [no target: an option]
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import phev_ems
from phev_ems.simulation import _rollout_jit, batch_rollout, cycle_arrays


def _best_of(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        best = min(best, time.perf_counter() - t)
    return best


def _sim_rows(veh, cyc, rep: int) -> list:
    ca = cycle_arrays(veh, cyc)
    arrays = [jnp.asarray(a, jnp.float32) for a in
              (ca.speed_mps, ca.accel_mps2, ca.wheel_speed_rad_per_s, ca.demand_torque_nm)]
    cdcs = phev_ems.get_strategy("cdcs")

    def sim():
        return _rollout_jit(veh, cdcs, *arrays, 0.8, ca.dt_s)

    sim()
    t_sim = _best_of(sim, rep)
    rows = [("sim_3xwltc_ms", t_sim * 1e3, "ms", "<= 10", t_sim * 1e3 <= 10)]
    t_api = _best_of(lambda: phev_ems.simulate(veh, cyc, cdcs, 0.8).summary["cost_cny"], rep)
    rows.append(("simulate_api_3xwltc_ms", t_api * 1e3, "ms", "(incl. summary)", True))
    socs = jnp.linspace(0.3, 0.85, 256, dtype=jnp.float32)

    def batch():
        return batch_rollout(veh, cdcs, *arrays, socs, ca.dt_s)

    batch()
    t_b = _best_of(batch, max(2, rep // 3))
    vsteps = 256 * ca.speed_mps.size / t_b
    rows.append(("batch_vehicle_steps_per_s", vsteps, "1/s", ">= 1e6", vsteps >= 1e6))
    return rows


def _dp_rows(veh, cyc, quick: bool) -> list:
    """DP on 3xWLTC after compile: the paper grid (61 x 121, with the engine state) and finer."""
    from phev_ems.dp import DPConfig, solve_dp

    rows = []
    grids = [(61, 121, 1.0)] + ([] if quick else [(121, 121, 2.0), (241, 121, 4.0),
                                                  (601, 121, 10.0)])
    for ns, nt, target in grids:
        cfg = DPConfig(soc_points=ns, torque_points=nt, refine_above_pct=None)
        solve_dp(veh, cyc, 0.8, config=cfg)
        t = _best_of(lambda: solve_dp(veh, cyc, 0.8, config=cfg).value_cny, 2)
        rows.append((f"dp_{ns}x{nt}_s", t, "s", f"<= {target:g}", t <= target))
        sol = solve_dp(veh, cyc, 0.8, config=cfg)
        err = sol.result.summary["dp_replay_error_pct"]
        rows.append((f"dp_{ns}x{nt}_replay_error_pct", err, "%", "<= 0.5", err <= 0.5))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repetitions, skip the finer DPs")
    ap.add_argument("--out", default=str(Path(__file__).with_name("results.json")))
    args = ap.parse_args()
    rep = 3 if args.quick else 10
    veh = phev_ems.load_vehicle()
    cyc = phev_ems.load_cycle("wltc", repeat=3)
    rows = _sim_rows(veh, cyc, rep) + _dp_rows(veh, cyc, args.quick)
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    rows.append(("peak_rss_mb", rss_mb, "MB", "<= 2048", rss_mb <= 2048))
    from phev_ems.rl.bench import rl_rows

    rows += rl_rows(veh, quick=args.quick)
    _report(rows, args.out)


def _report(rows: list, out: str) -> None:
    print(f"{'benchmark':<38} {'value':>14} {'unit':<5} {'target':<16} ok")
    for name, value, unit, target, ok in rows:
        mark = "-" if ok is None else "yes" if ok else "NO"     # None: no target
        print(f"{name:<38} {value:>14.4g} {unit:<5} {target:<16} {mark}")
    result = dict(
        machine=dict(platform=platform.platform(), processor=platform.processor(),
                     cpus=jax.local_device_count(), jax=jax.__version__, numpy=np.__version__),
        results={name: dict(value=value, unit=unit, target=target,
                            ok=None if ok is None else bool(ok))
                 for name, value, unit, target, ok in rows},
    )
    Path(out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
