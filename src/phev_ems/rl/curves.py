"""Learning-curve figure of a training run (mean and band over seeds)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ..plots import save_png, subplots


def read_metrics(path: Path) -> dict[str, np.ndarray]:
    with Path(path).open() as f:
        rows = list(csv.DictReader(f))
    keys = rows[0].keys() if rows else []
    return {k: np.array([float(r[k]) if r[k] not in ("", "nan") else np.nan for r in rows])
            for k in keys}


def _nanmean0(y):
    """Mean over axis 0 ignoring NaN, NaN (without a warning) where a column is all NaN."""
    ok = np.isfinite(y)
    total = np.where(ok, y, 0.0).sum(axis=0)
    count = ok.sum(axis=0)
    return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def _mark_missed(ax, steps, mean, ms, soc: str, n: int):
    """Red crosses on the evaluations where any seed missed the demand (not valid results)."""
    key = f"eval/shortfall_s_soc{soc}"
    if not all(key in m for m in ms):
        return
    missed = np.any(np.stack([m[key][:n] for m in ms]) > 0, axis=0)
    if missed.any():
        ax.plot(steps[missed], mean[missed], "rx", ms=7,
                label=f"SOC0 {soc}: demand missed, not a valid result")


def plot_learning_curve(run_dir: Path, seed_dirs: list[str], out_name="learning_curve.png"):
    """Episode return and evaluation cost against steps: mean and min-max band over seeds."""
    run_dir = Path(run_dir)
    ms = [read_metrics(run_dir / d / "metrics.csv") for d in seed_dirs
          if (run_dir / d / "metrics.csv").is_file()]
    if not ms:
        return None
    n = min(len(m["global_step"]) for m in ms)
    steps = ms[0]["global_step"][:n]
    fig, axes = subplots(1, 2, figsize=(12, 4.5))
    for ax, key, label in (
        (axes[0], "charts/episode_return", "training episode return [-]"),
        (axes[1], "eval/cost_cny_soc0.8", "evaluation cost [CNY]"),
    ):
        for k2, lab, color in ((key, "SOC0 0.8" if "eval" in key else "return", "tab:blue"),
                               (("eval/cost_cny_soc0.3", "SOC0 0.3", "tab:orange")
                                if "eval" in key else (None, None, None))):
            if k2 is None:
                continue
            y = np.stack([m[k2][:n] for m in ms])
            mean = _nanmean0(y)
            seeds = f"{len(ms)} seed" + ("s" if len(ms) != 1 else "")
            ax.plot(steps, mean, color=color, label=f"{lab} (mean of {seeds})")
            ax.fill_between(steps, np.nanmin(y, axis=0), np.nanmax(y, axis=0), color=color,
                            alpha=0.2)
            if "eval" in key:
                _mark_missed(ax, steps, mean, ms, k2.rsplit("soc", 1)[1], n)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    axes[0].set_title("Training return")
    axes[1].set_title("Deterministic evaluation on the training cycle")
    return save_png(fig, run_dir / out_name)
