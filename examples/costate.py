"""What the Hamiltonian critic learned: its co-state (the worth of a kWh in the battery) along a
trip, beside DP's. One figure, one panel per SOC0, and a line per policy.

    phev-ems train --critic-form hamiltonian --seeds 0,1,2 --out runs/ham
    python examples/costate.py runs/ham --out costate.png

The agent's co-state is lambda(s) of its critic (``phev_ems.rl.pdqn_td3.hamiltonian_q``: the
policy's Q_k = b_k - priced_k + lambda added_k, in CNY per kWh the step adds to the battery), at
each state its own drive visits. DP's is minus the slope of DP's cost-to-go in the battery
energy [CNY/kWh], at the same step, engine state and SOC (``phev_ems.rl.env.dp_potential``, the
cost-to-go of the reward shaping, whose advantage the critics learn). Where the two part, the
agent prices the battery's energy otherwise than the optimum does: most of what it cannot know
of the trip ahead shows there.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax.numpy as jnp
import numpy as np

import phev_ems
from phev_ems.errors import InputError
from phev_ems.rl import env as E
from phev_ems.rl.pdqn_td3 import LAMBDA_UNIT_CNY_PER_KWH, mlp
from phev_ems.rl.policy import load_policy

SOC0S = (0.8, 0.3)


def policies(folder: Path) -> dict:
    """{name: policy} of a training folder's ``seed_*/best_policy.npz`` (or one policy file)."""
    files = [folder] if folder.is_file() else sorted(folder.glob("seed_*/best_policy.npz"))
    if not files:
        raise InputError(f"{folder}: no policy file and no seed_*/best_policy.npz")
    out = {}
    for f in files:
        pol = load_policy(f)
        if pol.critic_form != "hamiltonian":
            raise InputError(f"{f}: its critic is {pol.critic_form!r}, not 'hamiltonian': it "
                             "has no co-state to show")
        out[f.parent.name if f.name == "best_policy.npz" else f.stem] = pol
    return out


def agent_costate(veh, pol, res, trip_m: float) -> np.ndarray:
    """The policy critic's lambda [CNY/kWh] at each state of its drive ``res``."""
    tr = res.trajectory
    speed = np.asarray(tr["speed_mps"], float)
    dt = float(np.diff(np.asarray(tr["time_s"], float))[0])
    done_m = E.trip_distance_m(speed, dt)[:-1]          # driven before each step [m]
    on = np.asarray(tr["fuel_rate_g_per_s"]) > 0
    on_before = np.concatenate([[False], on[:-1]])
    obs = E.observe_trip(veh, jnp.asarray(speed, jnp.float32),
                         jnp.asarray(tr["demand_torque_nm"], jnp.float32),
                         jnp.asarray(tr["soc"], jnp.float32), done_m, trip_m, on_before)
    out = np.asarray(mlp(pol.critic, obs))
    return LAMBDA_UNIT_CNY_PER_KWH * (1.0 + out[:, 0])


def dp_costate(veh, potential, grid, res) -> np.ndarray:
    """Minus DP's cost-to-go slope in battery energy [CNY/kWh] after each step of ``res``, at
    the engine state and SOC the step leaves (a central difference over one grid cell)."""
    tr = res.trajectory
    soc = np.asarray(tr["soc_next"], float)
    on = (np.asarray(tr["fuel_rate_g_per_s"]) > 0).astype(int)
    v = np.asarray(potential[0], float)                 # (n + 1, 2, S), the whole cycle's end
    g = np.asarray(grid, float)
    d = g[1] - g[0]
    t = np.arange(1, soc.size + 1)
    rows = v[t, on]                                     # (n, S)

    def at(s):
        return np.array([np.interp(x, g, r) for x, r in zip(s, rows)])

    lo, hi = np.clip(soc - d, g[0], g[-1]), np.clip(soc + d, g[0], g[-1])
    return -(at(hi) - at(lo)) / ((hi - lo) * veh.battery.energy_kwh)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("policies", help="a training folder (seed_*/best_policy.npz) or a policy file")
    ap.add_argument("--cycle", default="wltc", help="built-in cycle or CSV (default: wltc)")
    ap.add_argument("--repeat", type=int, default=3, help="times driven (default: 3)")
    ap.add_argument("--out", required=True, help="PNG file to write")
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    veh = phev_ems.load_vehicle()
    cyc = phev_ems.load_cycle(args.cycle, repeat=args.repeat)
    pols = policies(Path(args.policies))
    potential, grid = E.dp_potential(veh, cyc)
    fig, axes = plt.subplots(len(SOC0S), 1, figsize=(9, 3.2 * len(SOC0S)), sharex=True)
    for ax, soc0 in zip(np.atleast_1d(axes), SOC0S):
        gaps = []
        for i, (name, pol) in enumerate(pols.items()):
            res = phev_ems.simulate(veh, cyc, pol, soc0)
            km = np.cumsum(np.asarray(res.trajectory["speed_mps"]) * cyc.dt_s) / 1000.0
            lam = agent_costate(veh, pol, res, cyc.distance_m)
            lam_dp = dp_costate(veh, potential, grid, res)
            ax.plot(km, lam_dp, color="k", lw=0.8, alpha=0.6,
                    label="DP, at the agent's states" if i == 0 else None)
            ax.plot(km, lam, lw=0.9, label=f"agent {name}")
            gaps.append(float(np.mean(np.abs(lam - lam_dp))))
            print(f"SOC0 {soc0} {name}: agent lambda mean {np.mean(lam):.2f}, DP's "
                  f"{np.mean(lam_dp):.2f} CNY/kWh, mean |difference| {gaps[-1]:.2f}")
        ax.set_title(f"{args.repeat}x{args.cycle.upper()} from SOC0 {soc0}: mean |agent - DP| "
                     f"{np.mean(gaps):.2f} CNY/kWh")
        ax.set_ylabel("a kWh's worth [CNY/kWh]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=3)
    np.atleast_1d(axes)[-1].set_xlabel("distance driven [km]")
    fig.tight_layout()
    fig.savefig(args.out, dpi=120)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
