"""PNG figures of a simulation: speed and SOC, engine and motor working points on their maps."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from .units import KMH_PER_MPS, rad_per_s_to_rpm
from .vehicle import Vehicle


def subplots(nrows: int = 1, ncols: int = 1, *, figsize, **kw):
    """A figure and its axes without pyplot: no global state, and the user's Matplotlib backend
    is left alone (the figure renders with Agg when saved)."""
    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kw)


def bsfc_map(veh: Vehicle):
    """(speed [rpm], torque [N m], BSFC [g/kWh] masked above WOT) of the engine map, for plots."""
    t = veh.engine.fuel_rate_g_per_s
    s_rad, tq = np.meshgrid(t.x, t.y, indexing="ij")
    fuel = np.asarray(t.values, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        bsfc = fuel / (s_rad * tq) * 3.6e6
    wot = np.asarray(veh.engine.max_torque_curve_nm(s_rad.astype(np.float32)))
    bsfc = np.ma.masked_where((tq > wot + 1e-6) | (tq <= 0) | (s_rad < veh.engine.min_map_speed_rad_per_s - 1e-6), bsfc)
    return rad_per_s_to_rpm(s_rad), tq, bsfc


def draw_engine_map(ax, veh: Vehicle):
    """BSFC contours, WOT curve and optimal operating line on ``ax``."""
    s, t, b = bsfc_map(veh)
    cs = ax.contour(s, t, b, levels=[200, 205, 210, 220, 230, 250, 275, 300, 350, 400, 500],
                    cmap="viridis", linewidths=0.8)
    ax.clabel(cs, fontsize=7, fmt="%d")
    e = veh.engine
    ws = np.asarray(e.max_torque_curve_nm.x, float)
    fuel_x = np.asarray(e.fuel_rate_g_per_s.x, float)
    lo = max(fuel_x[0], float(e.min_map_speed_rad_per_s))
    on_map = (ws >= lo - 1e-6) & (ws <= fuel_x[-1] + 1e-6)   # not drawn to 0 rpm
    ax.plot(rad_per_s_to_rpm(ws[on_map]), np.asarray(e.max_torque_curve_nm.values)[on_map], "k-",
            lw=1.5, label="max torque (over the map's speed range)")
    ot = e.ool_speed_rad_per_s.x
    ax.plot(rad_per_s_to_rpm(np.asarray(e.ool_speed_rad_per_s.values)), ot, "r--", lw=1.5,
            label="optimal operating line")
    ax.set_xlabel("engine speed [rpm]")
    ax.set_ylabel("engine torque [N m]")
    ax.set_xlim(0, rad_per_s_to_rpm(e.max_speed_rad_per_s) * 1.02)
    ax.set_ylim(0, e.max_torque_nm * 1.1)


def draw_motor_map(ax, veh: Vehicle):
    """Motor efficiency contours and torque envelope on ``ax``."""
    m = veh.motor
    s, t = np.meshgrid(m.efficiency.x, m.efficiency.y, indexing="ij")
    env = np.asarray(m.max_torque_curve_nm(s.astype(np.float32)))
    eff = np.ma.masked_where(np.abs(t) > env + 1e-6, np.asarray(m.efficiency.values, float))
    cs = ax.contour(rad_per_s_to_rpm(s), t, eff, levels=[0.6, 0.7, 0.8, 0.85, 0.88, 0.9],
                    cmap="viridis", linewidths=0.8)
    ax.clabel(cs, fontsize=7, fmt="%.2f")
    x = rad_per_s_to_rpm(m.max_torque_curve_nm.x)
    y = np.asarray(m.max_torque_curve_nm.values)
    ax.plot(x, y, "k-", lw=1.5, label="torque envelope")
    ax.plot(x, -y, "k-", lw=1.5)
    ax.set_xlabel("motor speed [rpm]")
    ax.set_ylabel("motor torque [N m]")


def scatter_engine_points(ax, traj, size=6):
    """Engine working points of a trajectory, clutch open and engaged in two colours; returns the
    engine-on mask."""
    on = traj["engine_torque_nm"] > 0
    cl = traj["clutch"] > 0.5
    sp = rad_per_s_to_rpm(traj["engine_speed_rad_per_s"])
    for mask, color, label in ((on & ~cl, "tab:blue", "clutch open (series)"),
                               (on & cl, "tab:orange", "clutch engaged")):
        ax.scatter(sp[mask], traj["engine_torque_nm"][mask], s=size, c=color, alpha=0.5,
                   label=label)
    return on


def soc_trace(traj):
    """(time [s], SOC [-]) at every sample of a trajectory: the start of each step and the end
    of the last (the cycle's own time step, whatever it is)."""
    t = np.asarray(traj["time_s"], float)
    dt = t[1] - t[0] if t.size > 1 else 1.0
    return np.append(t, t[-1] + dt), np.append(traj["soc"], traj["soc_next"][-1])


def plot_speed_soc(ax_v, ax_s, traj, label=None):
    t = traj["time_s"]
    if ax_v is not None:
        ax_v.plot(t, traj["speed_mps"] * KMH_PER_MPS, "k-", lw=0.7)
        ax_v.set_ylabel("speed [km/h]")
    ax_s.plot(*soc_trace(traj), lw=1.2, label=label)
    ax_s.set_ylabel("SOC [-]")
    ax_s.set_xlabel("time [s]")


def plot_result(result, out_dir: str | Path) -> list[Path]:
    """Write speed_soc.png, engine_points.png, motor_points.png for one simulation result."""
    out = Path(out_dir)
    traj, veh, s = result.trajectory, result.vehicle, result.summary
    title = f"{s['strategy']} on {s['repeat']}x{s['cycle']}, SOC0 {s['soc0']:.2f}"
    paths = []

    fig, (a1, a2) = subplots(2, 1, figsize=(10, 6), sharex=True)
    plot_speed_soc(a1, a2, traj)
    a1.set_title(title)
    a2.grid(alpha=0.3)
    paths.append(save_png(fig, out / "speed_soc.png"))

    fig, ax = subplots(figsize=(8, 6))
    draw_engine_map(ax, veh)
    scatter_engine_points(ax, traj)
    ax.set_title(f"Engine working points, BSFC [g/kWh]: {title}")
    ax.legend(loc="lower right", fontsize=8)
    paths.append(save_png(fig, out / "engine_points.png"))

    fig, ax = subplots(figsize=(8, 6))
    draw_motor_map(ax, veh)
    ax.scatter(rad_per_s_to_rpm(traj["motor_speed_rad_per_s"]), traj["motor_torque_nm"], s=4,
               c="tab:red", alpha=0.4, label="working points")
    ax.set_title(f"Drive motor working points, efficiency: {title}")
    ax.legend(loc="upper right", fontsize=8)
    paths.append(save_png(fig, out / "motor_points.png"))
    return paths


def save_png(fig, path: Path) -> Path:
    """Lay out and write a figure as PNG atomically (no temporary file left on failure)."""
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    try:
        fig.savefig(tmp, dpi=110)
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
