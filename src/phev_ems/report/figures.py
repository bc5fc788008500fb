"""Figures of the comparison (PNG, one file each)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..plots import (
    draw_engine_map,
    draw_motor_map,
    save_png,
    scatter_engine_points,
    soc_trace,
    subplots,
)
from ..units import KMH_PER_MPS, rad_per_s_to_rpm

COLORS = {"dp": "tab:green", "pdqn-td3": "tab:blue", "cdcs": "tab:red", "ecms": "tab:purple",
          "ecms-trip": "tab:orange"}
LABELS = {"dp": "DP", "pdqn-td3": "PDQN-TD3", "cdcs": "CD-CS", "ecms": "ECMS",
          "ecms-trip": "ECMS-trip"}
STYLES = {"ecms": "--", "ecms-trip": ":"}
"""Line style per strategy in the SOC figure (solid when not listed): ECMS is dashed, since it
sustains charge near DP's floor and would otherwise hide under DP's line."""


def _save(fig, path: Path) -> Path:
    return save_png(fig, path)


def soc_figure(trajs: dict, title: str, path: Path) -> Path:
    """SOC over time, one line per strategy."""
    fig, ax = subplots(figsize=(10, 4.5))
    for name, t in trajs.items():
        ax.plot(*soc_trace(t), color=COLORS.get(name), label=LABELS.get(name, name),
                ls=STYLES.get(name, "-"), lw=1.2)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("SOC [-]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)


def gap_figure(trajs: dict, cumulative: dict, title: str, path: Path) -> Path:
    """Each strategy's cumulative advantage against DP over the trip [CNY]
    (:func:`~phev_ems.dp.gap.step_advantages_cny`; its end is the gap to DP), above the speed
    trace: where along the cycle each one loses what."""
    fig, (ax, sp) = subplots(2, 1, figsize=(10, 6), sharex=True,
                             gridspec_kw=dict(height_ratios=(3, 1)))
    for name, c in cumulative.items():
        t = np.asarray(trajs[name]["time_s"], float)
        ax.plot(t, c, color=COLORS.get(name), label=f"{LABELS.get(name, name)} ({c[-1]:.2f} CNY)",
                ls=STYLES.get(name, "-"), lw=1.2)
    ax.set_ylabel("cost beyond DP [CNY]")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left")
    t0 = next(iter(trajs.values()))
    sp.plot(t0["time_s"], np.asarray(t0["speed_mps"]) * KMH_PER_MPS, color="0.4", lw=0.8)
    sp.set_xlabel("time [s]")
    sp.set_ylabel("speed [km/h]")
    sp.grid(alpha=0.3)
    return _save(fig, path)


def _panels(n: int, width: float = 6.0, height: float = 5.0):
    """A figure with ``n`` map panels: one row up to three, else two rows (four: 2 x 2)."""
    ncols = n if n <= 3 else -(-n // 2)
    nrows = -(-n // ncols)
    fig, axes = subplots(nrows, ncols, figsize=(width * ncols, height * nrows),
                             squeeze=False)
    axes = axes.ravel()
    for ax in axes[n:]:
        ax.set_visible(False)
    return fig, axes[:n]


def engine_points_figure(veh, trajs: dict, title: str, path: Path) -> Path:
    """Engine working points on the BSFC map with the optimal line, one panel per strategy."""
    fig, axes = _panels(len(trajs))
    for ax, (name, t) in zip(axes, trajs.items()):
        draw_engine_map(ax, veh)
        on = scatter_engine_points(ax, t, size=5)
        ax.set_title(f"{LABELS.get(name, name)}: engine on {on.mean() * 100:.0f} % of steps")
        ax.legend(loc="lower right", fontsize=7)
    fig.suptitle(title)
    return _save(fig, path)


def motor_points_figure(veh, trajs: dict, title: str, path: Path) -> Path:
    """Drive-motor working points on its efficiency map, one panel per strategy."""
    fig, axes = _panels(len(trajs))
    for ax, (name, t) in zip(axes, trajs.items()):
        draw_motor_map(ax, veh)
        ax.scatter(rad_per_s_to_rpm(t["motor_speed_rad_per_s"]), t["motor_torque_nm"], s=3,
                   c=COLORS.get(name, "k"), alpha=0.3)
        ax.set_title(LABELS.get(name, name))
    fig.suptitle(title)
    return _save(fig, path)


def cycles_figure(cycles: list, path: Path) -> Path:
    """Speed profile of each cycle used."""
    fig, axes = subplots(len(cycles), 1, figsize=(10, 2.6 * len(cycles)), squeeze=False)
    for ax, c in zip(axes[:, 0], cycles):
        ax.plot(c.time_s, c.speed_mps * KMH_PER_MPS, "k-", lw=0.8)
        ax.set_ylabel("speed [km/h]")
        ax.set_title(f"{c.label}: {c.duration_s:.0f} s, {c.distance_m / 1000:.2f} km")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("time [s]")
    return _save(fig, path)


def return_figure(curves: list[dict], path: Path) -> Path:
    """Training episode return against steps: mean and min-max band over seeds."""
    fig, ax = subplots(figsize=(9, 4.5))
    if curves:
        n = min(len(c["global_step"]) for c in curves)
        steps = curves[0]["global_step"][:n]
        y = np.stack([c["charts/episode_return"][:n] for c in curves])
        ax.plot(steps, np.nanmean(y, axis=0), color="tab:blue",
                label=f"mean of {len(curves)} seeds")
        ax.fill_between(steps, np.nanmin(y, axis=0), np.nanmax(y, axis=0), color="tab:blue",
                        alpha=0.2, label="min-max over seeds")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("episode return (reward sum) [-]")
    ax.set_title("PDQN-TD3 training return")
    ax.grid(alpha=0.3)
    ax.legend()
    return _save(fig, path)
