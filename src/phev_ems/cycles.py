"""Drive cycles: built-in speed traces and user files (CSV, FASTSim CSV, MATLAB/ADVISOR .mat),
validated.

Accepted files (a uniform time step, speeds at most :data:`MAX_SPEED_KMH`):

* CSV ``time_s`` and exactly one of ``speed_kmh`` / ``speed_mph`` / ``speed_mps``, optionally
  ``grade_pct`` [%];
* FASTSim cycle CSV ``cycSecs,cycMps[,cycGrade]`` (grade as a fraction, rise over run; other
  FASTSim columns such as ``cycRoadType`` are ignored);
* MATLAB ``.mat`` (read with :func:`scipy.io.loadmat`): ADVISOR's ``cyc_mph`` (or ``cyc_kph``)
  two-column matrix [time s, speed], or vectors named like the CSV columns (``time_s`` with
  ``speed_kmh`` ...), or ``t`` [s] with ``v`` [m/s].
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from .errors import InputError
from .maps import CsvTable, did_you_mean, read_bytes, read_text
from .units import KMH_PER_MPS

_BUILTIN = {
    "wltc": ("wltc_class3b.csv", "WLTC class 3b (UN GTR 15)"),
    "nedc": ("nedc.csv", "NEDC (UN ECE R83)"),
    "cltc": ("cltc_p.csv", "CLTC-P (GB/T 38146.1-2019)"),
    "udds": ("udds.csv", "EPA UDDS (FTP-72)"),
    "hwfet": ("hwfet.csv", "EPA HWFET"),
}
BUILTIN_CYCLES = tuple(_BUILTIN)

MAX_SPEED_KMH = 300.0
"""Highest plausible cycle speed [km/h] (about the fastest road cars); a faster sample is an input
error, most likely a unit mix-up (m/s read as km/h, ...)."""
MPS_PER_MPH = 0.44704
"""m/s in one mile per hour (exact)."""

_SPEED_UNITS = {  # speed column or variable -> (unit, speed in that unit per m/s)
    "speed_kmh": ("km/h", KMH_PER_MPS), "speed_mph": ("mph", 1.0 / MPS_PER_MPH),
    "speed_mps": ("m/s", 1.0), "cycMps": ("m/s", 1.0), "v": ("m/s", 1.0),
    "cyc_kph": ("km/h", KMH_PER_MPS), "cyc_mph": ("mph", 1.0 / MPS_PER_MPH),
}
_CSV_SPEEDS = ("speed_kmh", "speed_mph", "speed_mps")
_GRADE_PER_FRACTION = {"grade_pct": 100.0, "cycGrade": 1.0}  # grade column -> unit per rise/run
_KNOWN_CSV_COLUMNS = ("time_s", *_CSV_SPEEDS, "grade_pct", "cycSecs", "cycMps", "cycGrade",
                      "cycRoadType")


@dataclass(frozen=True)
class DriveCycle:
    """A speed trace at a uniform time step.

    Attributes: ``name``; ``time_s``, ``speed_mps`` [m/s], ``grade_rad`` [rad] (arrays of equal
    length); ``repeat`` (how many copies of the base trace); ``description``; ``source`` (where
    the trace came from: ``"builtin:wltc"``, or the file path as given).
    """

    name: str
    time_s: np.ndarray
    speed_mps: np.ndarray
    grade_rad: np.ndarray
    repeat: int = 1
    description: str = ""
    source: str = ""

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


def cycle_from_arrays(name: str, time_s, speed_kmh, grade_pct=None, source: str | None = None,
                      description: str = "") -> DriveCycle:
    """Validate a speed trace given in km/h (and grade in %) and build a :class:`DriveCycle`."""
    return _validated(name, time_s, speed_kmh, grade_pct, ("time_s", "speed_kmh", "grade_pct"),
                      source or name, description)


def _validated(name: str, time_s, speed, grade, columns: tuple[str, str, str], source: str,
               description: str) -> DriveCycle:
    """Check a trace and convert it to SI. ``columns`` names the time [s], speed and grade inputs
    (their units follow from the names: see ``_SPEED_UNITS``, ``_GRADE_PER_FRACTION``);
    ``source`` names the trace in messages and is recorded on the cycle."""
    t_name, v_name, g_name = columns
    unit, per_mps = _SPEED_UNITS[v_name]
    t = np.asarray(time_s, float)
    v = np.asarray(speed, float)
    g = np.zeros_like(v) if grade is None else np.asarray(grade, float)
    if t.ndim != 1 or t.shape != v.shape or g.shape != v.shape:
        raise InputError(f"{source}: time, speed and grade must be 1-D of equal length")
    if t.size < 2:
        raise InputError(f"{source}: needs at least 2 samples, got {t.size}")
    for label, arr in ((t_name, t), (v_name, v), (g_name, g)):
        if not np.all(np.isfinite(arr)):
            raise InputError(f"{source}: {label} has NaN or infinite values")
    with np.errstate(over="ignore", invalid="ignore"):
        dt, span = np.diff(t), t - t[0]
    if np.any(dt <= 0):
        k = int(np.argmax(dt <= 0)) + 1
        raise InputError(f"{source}: {t_name} must be strictly increasing "
                         f"({t[k]:g} s follows {t[k - 1]:g} s)")
    if not np.all(np.isfinite(span)):
        raise InputError(f"{source}: {t_name} spans more than a float can hold")
    if not np.allclose(dt, dt[0], rtol=1e-6, atol=1e-9):
        k = int(np.argmax(~np.isclose(dt, dt[0], rtol=1e-6, atol=1e-9)))
        raise InputError(f"{source}: {t_name} must have a uniform step ({dt[0]:g} s first, "
                         f"{dt[k]:g} s at t = {t[k]:g} s)")
    if np.any(v < 0):
        k = int(np.argmax(v < 0))
        raise InputError(f"{source}: negative speed {v[k]:g} {unit} at t = {t[k]:g} s")
    v_max = MAX_SPEED_KMH / KMH_PER_MPS * per_mps
    if np.any(v > v_max):
        k = int(np.argmax(v > v_max))
        in_kmh = "" if unit == "km/h" else f" = {MAX_SPEED_KMH:g} km/h"
        raise InputError(f"{source}: speed {v[k]:g} {unit} at t = {t[k]:g} s is above the "
                         f"plausible limit of {v_max:g} {unit}{in_kmh} (check the unit)")
    per_fraction = _GRADE_PER_FRACTION.get(g_name, 1.0)
    if np.any(np.abs(g) >= per_fraction):
        raise InputError(f"{source}: {g_name} must be within (-{per_fraction:g}, {per_fraction:g})")
    return DriveCycle(name, span, v / per_mps, np.arctan(g / per_fraction), 1, description, source)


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
    return DriveCycle(cycle.name, t, vs, gs, cycle.repeat * int(repeat), cycle.description,
                      cycle.source)


def cycle_head(cycle: DriveCycle, n_steps: int) -> DriveCycle:
    """The cycle's first ``n_steps`` steps (samples 0 .. n_steps), the same trace up to there."""
    if isinstance(n_steps, bool) or not 1 <= int(n_steps) < cycle.time_s.size:
        raise InputError(f"{cycle.name}: cannot cut {n_steps!r} steps from a cycle of "
                         f"{cycle.time_s.size - 1} steps")
    k = int(n_steps) + 1
    return DriveCycle(f"{cycle.name}[:{n_steps}]", cycle.time_s[:k], cycle.speed_mps[:k],
                      cycle.grade_rad[:k], cycle.repeat, cycle.description, cycle.source)


def load_cycle(name_or_path: str | Path, repeat: int = 1) -> DriveCycle:
    """A built-in cycle by name (``wltc``, ``nedc``, ``cltc``, ``udds``, ``hwfet``) or a file.

    Files: see the module docstring (CSV, FASTSim CSV, MATLAB/ADVISOR ``.mat``; a uniform time
    step). Raises :class:`~phev_ems.errors.InputError` naming the problem for any bad input.
    """
    if isinstance(name_or_path, bool) or not isinstance(name_or_path, (str, os.PathLike)):
        raise InputError(f"cycle must be a built-in name ({', '.join(BUILTIN_CYCLES)}) or a file "
                         f"path, got {type(name_or_path).__name__}")
    key = str(name_or_path).strip().lower()
    if key in _BUILTIN:
        fname, desc = _BUILTIN[key]
        text = read_text(resources.files("phev_ems") / "data" / "cycles" / fname, "cycle file")
        cyc = _from_csv(text, key, desc, f"builtin:{key}")
        return repeat_cycle(cyc, repeat)
    p = Path(name_or_path)
    if not key or (p.suffix.lower() not in (".csv", ".mat") and not _exists(p)):
        raise InputError(
            f"unknown cycle '{name_or_path}' (built-in: {', '.join(BUILTIN_CYCLES)}; "
            "or a path to a CSV or .mat file)")
    source = str(name_or_path)
    if p.suffix.lower() == ".mat":
        t, v, g, columns = _read_mat(read_bytes(p, "cycle file"), source)
        cyc = _validated(p.stem, t, v, g, columns, source, f"MATLAB cycle {p}")
    else:
        cyc = _from_csv(read_text(p, "cycle file"), p.stem, f"user cycle {p}", source)
    return repeat_cycle(cyc, repeat)


def _exists(path: Path) -> bool:
    try:
        return path.exists()
    except (OSError, ValueError):  # a name the OS cannot even look up (too long, ...)
        return False


def _from_csv(text: str, name: str, description: str, source: str) -> DriveCycle:
    table = CsvTable.parse(text, source)
    columns = _csv_columns(table)
    _no_misspelt_grade(table)
    t, v = table.columns(*columns[:2])
    g = None if columns[2] is None else table.column(columns[2])
    return _validated(name, t, v, g, columns, source, description)


def _csv_columns(table: CsvTable) -> tuple[str, str, str | None]:
    """(time, speed, grade or None) column names of a cycle CSV, by its header."""
    header = table.header
    if "cycSecs" in header or "cycMps" in header:  # FASTSim
        table.require("cycSecs", "cycMps")
        return "cycSecs", "cycMps", "cycGrade" if "cycGrade" in header else None
    table.require("time_s", hint=" (header must be time_s,speed_kmh[,grade_pct]; or speed_mph or "
                  "speed_mps for the speed; or FASTSim cycSecs,cycMps[,cycGrade])")
    speeds = [c for c in _CSV_SPEEDS if c in header]
    if len(speeds) != 1:
        raise InputError(f"{table.source}: needs exactly one speed column of "
                         f"{', '.join(_CSV_SPEEDS)}; found {', '.join(speeds) or 'none'} "
                         f"(header: {table.header_text})")
    return "time_s", speeds[0], "grade_pct" if "grade_pct" in header else None


def _no_misspelt_grade(table: CsvTable) -> None:
    """A column close to a grade column name would otherwise be ignored silently (grade 0)."""
    for col in table.header:
        if col not in _KNOWN_CSV_COLUMNS and did_you_mean(col, _GRADE_PER_FRACTION):
            raise InputError(f"{table.source}: unknown column '{col}'"
                             f"{did_you_mean(col, _GRADE_PER_FRACTION)}")


def _read_mat(data: bytes, source: str):
    """(time, speed, grade or None, their names) from the bytes of a MATLAB .mat file."""
    from scipy.io import loadmat

    _check_mat5_tags(data, source)
    try:
        found = {k: v for k, v in loadmat(io.BytesIO(data)).items() if not k.startswith("__")}
    except Exception as exc:  # loadmat fails in many ways on a file that is not a .mat file
        raise InputError(f"{source}: not a readable MATLAB .mat file "
                         f"({type(exc).__name__}: {str(exc)[:100]})") from None
    for key in ("cyc_mph", "cyc_kph"):  # ADVISOR
        if key in found:
            m = _numeric(found, key, source)
            if m.ndim != 2 or m.shape[1] != 2:
                raise InputError(f"{source}: {key} must be a two-column matrix [time s, speed], "
                                 f"got shape {m.shape}")
            if "cyc_grade" in found and np.any(_numeric(found, "cyc_grade", source)[..., 1:] != 0):
                raise InputError(f"{source}: cyc_grade (grade by distance) is not supported; "
                                 "give the grade by time as grade_pct")
            return m[:, 0], m[:, 1], None, ("time_s", key, None)
    for t_name, v_names, g_name in (("time_s", _CSV_SPEEDS, "grade_pct"), ("t", ("v",), None)):
        speeds = [n for n in v_names if n in found]
        if t_name in found and len(speeds) == 1:
            names = [t_name, speeds[0]] + ([g_name] if g_name in found else [])
            vecs = [_numeric(found, n, source) for n in names]
            for n, a in zip(names, vecs):
                if a.ndim > 2 or (a.ndim == 2 and min(a.shape) > 1):
                    raise InputError(f"{source}: {n} must be a vector, got shape {a.shape}")
            vecs = [a.ravel() for a in vecs] + [None]
            return vecs[0], vecs[1], vecs[2], (t_name, speeds[0], g_name)
    raise InputError(
        f"{source}: no drive cycle found (expected cyc_mph [time s, speed mph], time_s with one of "
        f"{', '.join(_CSV_SPEEDS)}, or t [s] with v [m/s]); variables found: "
        f"{', '.join(sorted(found)) or 'none'}")


_MAT5_TYPES = {1, 2, 3, 4, 5, 6, 7, 9, 12, 13, 14, 15, 16, 17, 18}  # miINT8 ... miUTF32
_MAT5_MAX_BYTES = 64 * 2**20


def _check_mat5_tags(data: bytes, source: str) -> None:
    """Reject a MATLAB v5 file with an unknown data type code in any element tag: SciPy's reader
    indexes a table with it unchecked and can crash the interpreter (scipy PR #25349)."""
    if len(data) < 128 or data[126:128] not in (b"IM", b"MI"):
        return  # not a v5 file (v4 or no MAT-file at all: loadmat itself says so)
    order = "<" if data[126:128] == b"IM" else ">"

    def walk(buf: bytes, off: int, end: int, depth: int) -> None:
        while off + 8 <= end:
            mdtype, nbytes = struct.unpack_from(order + "II", buf, off)
            if mdtype >> 16:  # small data element: type and size in the first 4 bytes
                mdtype, nbytes = mdtype & 0xFFFF, 0
            if mdtype not in _MAT5_TYPES:
                raise InputError(f"{source}: corrupt MATLAB .mat file (data type code {mdtype} "
                                 f"at byte {off})")
            if depth > 20:
                raise InputError(f"{source}: MATLAB variables nested more than 20 deep")
            if mdtype == 14:
                walk(buf, off + 8, min(end, off + 8 + nbytes), depth + 1)
            elif mdtype == 15:
                inflated = _inflate(buf[off + 8:off + 8 + nbytes], source)
                walk(inflated, 0, len(inflated), depth + 1)
            off += 8 + nbytes + (0 if mdtype == 15 else -nbytes % 8)

    walk(data, 128, len(data), 0)


def _inflate(chunk: bytes, source: str) -> bytes:
    z = zlib.decompressobj()
    try:
        out = z.decompress(chunk, _MAT5_MAX_BYTES)
    except zlib.error as exc:
        raise InputError(f"{source}: corrupt MATLAB .mat file (compressed data: {exc})") from None
    if z.unconsumed_tail:
        raise InputError(f"{source}: compressed MATLAB variable larger than "
                         f"{_MAT5_MAX_BYTES // 2**20} MB")
    return out


def _numeric(found: dict, name: str, source: str) -> np.ndarray:
    try:
        return np.asarray(found[name], float)
    except (TypeError, ValueError):
        raise InputError(f"{source}: variable {name} is not a numeric array") from None


# --------------------------------------------------------------------------- synthetic trips


def smooth_trip(seed: int, duration_s: int = 2400, vmax_kmh: float = 130.0,
                amax_mps2: float | None = None) -> DriveCycle:
    """A seeded synthetic trip of ``duration_s`` 1-s steps, for checking a strategy on driving
    no one tuned it on: stops (30 % of the targets) and cruises at random speeds up to
    ``vmax_kmh`` [km/h], joined by accelerations and decelerations of random strength up to
    ``amax_mps2`` [m/s^2] (default ``2.0 + 0.15 seed``: 2.15-3.2 for seeds 1-8, more aggressive
    than any built-in cycle), with a little speed noise while cruising."""
    rng = np.random.default_rng(seed)
    amax = 2.0 + 0.15 * seed if amax_mps2 is None else float(amax_mps2)
    v, out = 0.0, [0.0]
    while len(out) < duration_s:
        target = 0.0 if rng.random() < 0.3 else rng.uniform(15.0, vmax_kmh)
        a_lim, hold = rng.uniform(0.6, amax), int(rng.uniform(10, 90))
        while abs(v - target) > 0.5 and len(out) < duration_s:
            a = np.clip((target - v) / KMH_PER_MPS * 0.15, -a_lim, a_lim)
            v = float(np.clip(v + a * KMH_PER_MPS, 0.0, vmax_kmh))
            out.append(v)
        for _ in range(hold):
            if len(out) >= duration_s:
                break
            v = (float(np.clip(v + rng.normal(0.0, 0.05) * KMH_PER_MPS, 0.0, vmax_kmh))
                 if v > 0 else 0.0)
            out.append(v)
    out[-1] = 0.0
    return cycle_from_arrays(f"smooth{seed}", np.arange(len(out), dtype=float), out,
                             description="synthetic trip (phev_ems.cycles.smooth_trip)")


JITTER_TAU_S = 2.0
"""Correlation time of :func:`jittered`'s speed noise [s]."""
JITTER_FULL_MPS = 5.0
"""Speed above which :func:`jittered` adds its whole noise [m/s] (less below: stops stay stops)."""


def jittered(cycle: DriveCycle, seed: int, sigma_mps: float = 0.3) -> DriveCycle:
    """The cycle as a less smooth driver drives it: the same time base, with a seeded speed
    noise of standard deviation ``sigma_mps`` [m/s] (0.3 m/s: about 1 km/h) and correlation time
    :data:`JITTER_TAU_S` (an AR(1) process) added to every sample, scaled by
    ``min(1, v / JITTER_FULL_MPS)`` so that stops stay stops and the speed never goes negative;
    the first and last samples are kept. On 3xWLTC 0.3 m/s makes the wheel demand change sign
    ~25 times per 100 s instead of 8, with about the same distance. Used to train the agent on
    more than one smooth trace (:attr:`phev_ems.rl.env.EnvConfig.jitter_copies`) and to check any
    strategy on driving less smooth than a standard cycle."""
    s = float(sigma_mps)
    if not (np.isfinite(s) and 0.0 <= s <= 5.0):
        raise InputError(f"jitter sigma_mps must be in [0, 5] m/s, got {sigma_mps!r}")
    rng = np.random.default_rng(int(seed))
    v = np.asarray(cycle.speed_mps, float)
    rho = float(np.exp(-cycle.dt_s / JITTER_TAU_S))
    w = rng.normal(0.0, s * np.sqrt(1.0 - rho * rho), v.size)
    e = np.zeros_like(v)
    for i in range(1, v.size):
        e[i] = rho * e[i - 1] + w[i]
    out = np.maximum(v + e * np.minimum(1.0, v / JITTER_FULL_MPS), 0.0)
    out[0], out[-1] = v[0], v[-1]
    return DriveCycle(f"{cycle.label}~{int(seed)}", cycle.time_s, out, cycle.grade_rad,
                      1, f"{cycle.label} jittered by {s:g} m/s (seed {int(seed)})",
                      cycle.source)


def noisy_trip(seed: int, duration_s: int = 3600, name: str | None = None) -> DriveCycle:
    """A seeded synthetic trip of ``duration_s`` 1-s steps with noisy accelerations: random
    target speeds of 20-110 km/h every 2 minutes and stops, approached at up to 1.5 m/s^2 plus
    0.15 m/s^2 of noise on every second's acceleration (the wheel demand changes sign ~45 times
    per 100 s; WLTC: 8)."""
    rng = np.random.default_rng(seed)
    v, out = 0.0, [0.0]
    for k in range(duration_s):
        target = 0.0 if (k // 120) % 3 == 2 else rng.uniform(20, 110)
        a = np.clip((target - v) / KMH_PER_MPS * 0.2, -1.5, 1.5) + rng.normal(0, 0.15)
        v = float(np.clip(v + a * KMH_PER_MPS, 0.0, 110.0))
        out.append(v)
    out[-1] = 0.0
    return cycle_from_arrays(name or f"noisy{seed}", np.arange(duration_s + 1.0), out,
                             description="synthetic trip (phev_ems.cycles.noisy_trip)")
