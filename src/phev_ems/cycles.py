"""Drive cycles: built-in speed traces and user CSV files, validated."""

from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from .errors import InputError
from .units import KMH_PER_MPS

_BUILTIN = {
    "wltc": ("wltc_class3b.csv", "WLTC class 3b (UN GTR 15)"),
    "nedc": ("nedc.csv", "NEDC (UN ECE R83)"),
    "cltc": ("cltc_p.csv", "CLTC-P (GB/T 38146.1-2019)"),
    "udds": ("udds.csv", "EPA UDDS (FTP-72)"),
    "hwfet": ("hwfet.csv", "EPA HWFET"),
}
BUILTIN_CYCLES = tuple(_BUILTIN)


@dataclass(frozen=True)
class DriveCycle:
    """A speed trace at a uniform time step.

    Attributes: ``name``; ``time_s``, ``speed_mps`` [m/s], ``grade_rad`` [rad] (arrays of equal
    length); ``repeat`` (how many copies of the base trace); ``description``.
    """

    name: str
    time_s: np.ndarray
    speed_mps: np.ndarray
    grade_rad: np.ndarray
    repeat: int = 1
    description: str = ""

    @property
    def dt_s(self) -> float:
        """Sample period [s]."""
        return float(self.time_s[1] - self.time_s[0])

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1] - self.time_s[0])

    @property
    def distance_m(self) -> float:
        """Distance, trapezoid integral of the speed [m]."""
        v = self.speed_mps
        return float(np.sum(0.5 * (v[1:] + v[:-1])) * self.dt_s)

    @property
    def max_speed_mps(self) -> float:
        return float(self.speed_mps.max())

    @property
    def n_steps(self) -> int:
        return int(self.time_s.size - 1)

    @property
    def label(self) -> str:
        return self.name if self.repeat == 1 else f"{self.repeat}x{self.name}"


def _parse_csv(text: str, source: str):
    rows = list(csv.reader(io.StringIO(text)))
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise InputError(f"{source}: empty file")
    header = [h.strip() for h in rows[0]]
    for col in ("time_s", "speed_kmh"):
        if col not in header:
            raise InputError(
                f"{source}: missing column '{col}' (header must be time_s,speed_kmh[,grade_pct])")
    idx = {h: i for i, h in enumerate(header)}
    cols = ["time_s", "speed_kmh"] + (["grade_pct"] if "grade_pct" in idx else [])
    data = np.empty((len(rows) - 1, len(cols)))
    for r, row in enumerate(rows[1:], start=2):
        for c, name in enumerate(cols):
            try:
                data[r - 2, c] = float(row[idx[name]])
            except (ValueError, IndexError):
                raise InputError(f"{source}: line {r}: {name} is not a number") from None
    return data, cols


def cycle_from_arrays(name: str, time_s, speed_kmh, grade_pct=None, source: str | None = None,
                      description: str = "") -> DriveCycle:
    """Validate a speed trace given in km/h (and grade in %) and build a :class:`DriveCycle`."""
    source = source or name
    t = np.asarray(time_s, float)
    v = np.asarray(speed_kmh, float)
    g = np.zeros_like(v) if grade_pct is None else np.asarray(grade_pct, float)
    if t.ndim != 1 or t.shape != v.shape or g.shape != v.shape:
        raise InputError(f"{source}: time, speed and grade must be 1-D of equal length")
    if t.size < 2:
        raise InputError(f"{source}: needs at least 2 samples, got {t.size}")
    for label, arr in (("time_s", t), ("speed_kmh", v), ("grade_pct", g)):
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{source}: {label} has NaN or infinite values")
    dt = np.diff(t)
    if np.any(dt <= 0):
        raise InputError(f"{source}: time_s must be strictly increasing")
    if not np.allclose(dt, dt[0], rtol=1e-6, atol=1e-9):
        raise InputError(f"{source}: time_s must have a uniform step")
    if np.any(v < 0):
        k = int(np.argmax(v < 0))
        raise InputError(f"{source}: negative speed {v[k]:g} km/h at t = {t[k]:g} s")
    if np.any(np.abs(g) >= 100):
        raise InputError(f"{source}: grade_pct must be within (-100, 100)")
    return DriveCycle(name, t - t[0], v / KMH_PER_MPS, np.arctan(g / 100.0), 1, description)


def repeat_cycle(cycle: DriveCycle, repeat: int) -> DriveCycle:
    """The cycle driven ``repeat`` times back to back (a shared end/start sample is kept once)."""
    if isinstance(repeat, bool) or not isinstance(repeat, (int, np.integer)) or repeat < 1:
        raise InputError(f"repeat must be an integer >= 1, got {repeat!r}")
    if repeat == 1:
        return cycle
    v, g = cycle.speed_mps, cycle.grade_rad
    if not np.isclose(v[0], v[-1], atol=1e-9):
        raise InputError(
            f"{cycle.name}: cannot repeat a cycle that ends at {v[-1] * KMH_PER_MPS:g} km/h but "
            f"starts at {v[0] * KMH_PER_MPS:g} km/h (the copies would join with a speed jump)")
    vs = np.concatenate([v] + [v[1:]] * (repeat - 1))
    gs = np.concatenate([g] + [g[1:]] * (repeat - 1))
    t = np.arange(vs.size) * cycle.dt_s
    return DriveCycle(cycle.name, t, vs, gs, cycle.repeat * int(repeat), cycle.description)


def load_cycle(name_or_path: str | Path, repeat: int = 1) -> DriveCycle:
    """A built-in cycle by name (``wltc``, ``nedc``, ``cltc``, ``udds``, ``hwfet``) or a CSV file.

    A CSV needs the header ``time_s,speed_kmh[,grade_pct]`` and a uniform time step. Raises
    :class:`~phev_ems.errors.InputError` naming the problem for any bad input.
    """
    key = str(name_or_path).strip().lower()
    if key in _BUILTIN:
        fname, desc = _BUILTIN[key]
        text = (resources.files("phev_ems") / "data" / "cycles" / fname).read_text()
        source = key
        name = key
    else:
        p = Path(name_or_path)
        if p.suffix.lower() != ".csv" and not p.exists():
            raise InputError(
                f"unknown cycle '{name_or_path}' (built-in: {', '.join(BUILTIN_CYCLES)}; "
                "or a path to a CSV file)")
        if not p.is_file():
            raise InputError(f"cycle file not found: {name_or_path}")
        text = p.read_text(encoding="utf-8-sig")
        source = str(p)
        name = p.stem
        desc = f"user cycle {p}"
    data, cols = _parse_csv(text, source)
    grade = data[:, 2] if "grade_pct" in cols else None
    cyc = cycle_from_arrays(name, data[:, 0], data[:, 1], grade, source=source, description=desc)
    return repeat_cycle(cyc, repeat)
