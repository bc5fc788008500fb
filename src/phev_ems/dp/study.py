"""Grid-convergence study of the DP solution: cost and time over SOC and torque grids."""

from __future__ import annotations

from pathlib import Path

from ..cycles import DriveCycle
from ..runfolder import dumps
from ..vehicle import Vehicle
from .problem import DPConfig
from .solver import solve_dp

SOC_GRIDS = (61, 121, 241, 601)
TORQUE_GRIDS = (61, 121, 241)


def dp_study(vehicle: Vehicle, cycle: DriveCycle, soc0: float, soc_grids=SOC_GRIDS,
             torque_grids=TORQUE_GRIDS, terminal: str = "min", interpolation: str = "quadratic",
             progress: bool = True, pairs=None, timed: bool = True) -> list[dict]:
    """Solve DP on every (SOC grid, torque grid) pair (``pairs``, default every SOC grid with
    every torque grid); one row per pair.

    Each row: soc_points, torque_points, cost_cny (replayed), dp_cost_cny (backward value),
    dp_replay_error_pct, fuel_l, soc_end, clutch_engaged_pct, solve_s (backward and forward
    passes after compilation [s]; with ``timed`` each grid is solved twice, the first time to
    compile it; without, once, and solve_s is None), cost_vs_finest_pct (replayed cost
    relative to the finest grid's).
    """
    rows = []
    pairs = list(pairs) if pairs is not None else [(s, t) for s in soc_grids
                                                   for t in torque_grids]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(pairs), desc="DP grid study", unit="grid")
    for ns, nt in pairs:
        cfg = DPConfig(soc_points=ns, torque_points=nt, terminal=terminal,
                       interpolation=interpolation, refine_above_pct=None)  # this grid only
        sol = solve_dp(vehicle, cycle, soc0, config=cfg)   # compiles for these shapes
        if timed:
            sol = solve_dp(vehicle, cycle, soc0, config=cfg)
        s = sol.result.summary
        rows.append(dict(
            soc_points=ns, torque_points=nt, cost_cny=s["cost_cny"], dp_cost_cny=s["dp_cost_cny"],
            dp_replay_error_pct=s["dp_replay_error_pct"], fuel_l=s["fuel_l"],
            soc_end=s["soc_end"], clutch_engaged_pct=s["clutch_engaged_pct"],
            solve_s=sol.backward_s + sol.forward_s if timed else None,
        ))
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    finest = min(rows, key=lambda r: (-r["soc_points"], -r["torque_points"]))["cost_cny"]
    for r in rows:
        r["cost_vs_finest_pct"] = (r["cost_cny"] - finest) / finest * 100.0
    return rows


def format_study(rows: list[dict], title: str = "") -> str:
    """Markdown table of a grid study."""
    head = ("| SOC pts | torque pts | cost CNY (replay) | DP value CNY | replay err % | "
            "vs finest % | fuel L | SOC end | clutch % | solve s |")
    sep = "|" + "---|" * 10
    lines = ([f"**{title}**", ""] if title else []) + [head, sep]
    for r in rows:
        lines.append(
            f"| {r['soc_points']} | {r['torque_points']} | {r['cost_cny']:.4f} | "
            f"{r['dp_cost_cny']:.4f} | {r['dp_replay_error_pct']:.3f} | "
            f"{r['cost_vs_finest_pct']:+.3f} | {r['fuel_l']:.4f} | {r['soc_end']:.4f} | "
            f"{r['clutch_engaged_pct']:.1f} | "
            f"{'n/a' if r['solve_s'] is None else format(r['solve_s'], '.2f')} |")
    return "\n".join(lines)


def write_study(rows: list[dict], out: str | Path, meta: dict) -> Path:
    p = Path(out)
    p.mkdir(parents=True, exist_ok=True)
    f = p / "dp_study.json"
    tmp = f.with_suffix(".json.tmp")
    tmp.write_text(dumps(dict(meta, rows=rows)))
    tmp.replace(f)
    (p / "dp_study.md").write_text(format_study(rows, meta.get("title", "")) + "\n")
    return f
