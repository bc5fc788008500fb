"""Map data: CSV files read with line-numbered validation, and tables on uniform grids.

Every component map is read from a CSV file (:func:`read_text`, :class:`CsvTable`) and checked
(:func:`engine_source_maps`, :func:`machine_source_maps`, :func:`battery_source_curves`): any bad
byte, cell, value or grid is one :class:`~phev_ems.errors.InputError` naming the file and line.
The vehicle loader then scales the maps and resamples them once, at load time, onto uniform grids
(:class:`Table1D`, :class:`Table2D`) so that interpolation inside the jitted step is index
arithmetic (no search). Lookups outside the grid are clamped to its edge; the callers check
operating limits themselves and flag what is outside them.
"""

from __future__ import annotations

import csv
import difflib
import io
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.interpolate import RegularGridInterpolator

from .errors import InputError


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Table1D:
    """y(x) sampled at x = x0 + i * dx, i = 0..n-1; linear interpolation, clamped at the ends."""

    x0: float
    dx: float
    values: jax.Array

    def __call__(self, x):
        n = self.values.shape[0]
        u = jnp.clip((x - self.x0) / self.dx, 0.0, n - 1.0)
        i = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, n - 2)
        w = u - i
        return self.values[i] * (1.0 - w) + self.values[i + 1] * w

    @property
    def x(self) -> np.ndarray:
        """The grid points [unit of x]."""
        return float(self.x0) + float(self.dx) * np.arange(self.values.shape[0])

    @classmethod
    def resample(cls, x, y, x0: float, x1: float, n: int) -> "Table1D":
        """Linear resampling of the points (x, y) (x increasing) onto n points over [x0, x1]."""
        grid = np.linspace(x0, x1, n)
        vals = np.interp(grid, np.asarray(x, float), np.asarray(y, float))
        return cls(float(x0), float((x1 - x0) / (n - 1)), jnp.asarray(vals, jnp.float32))


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Table2D:
    """z(x, y) on the uniform grid x0 + i dx, y0 + j dy; bilinear interpolation, clamped."""

    x0: float
    dx: float
    y0: float
    dy: float
    values: jax.Array  # shape (nx, ny)

    def __call__(self, x, y):
        nx, ny = self.values.shape
        u = jnp.clip((x - self.x0) / self.dx, 0.0, nx - 1.0)
        v = jnp.clip((y - self.y0) / self.dy, 0.0, ny - 1.0)
        i = jnp.clip(jnp.floor(u).astype(jnp.int32), 0, nx - 2)
        j = jnp.clip(jnp.floor(v).astype(jnp.int32), 0, ny - 2)
        wu = u - i
        wv = v - j
        z = self.values
        return (
            z[i, j] * (1 - wu) * (1 - wv)
            + z[i + 1, j] * wu * (1 - wv)
            + z[i, j + 1] * (1 - wu) * wv
            + z[i + 1, j + 1] * wu * wv
        )

    @property
    def x(self) -> np.ndarray:
        return float(self.x0) + float(self.dx) * np.arange(self.values.shape[0])

    @property
    def y(self) -> np.ndarray:
        return float(self.y0) + float(self.dy) * np.arange(self.values.shape[1])

    @classmethod
    def resample(cls, x, y, z, x_range, y_range, shape) -> "Table2D":
        """Bilinear resampling of z on the rectilinear grid (x, y) onto a uniform grid.

        Points outside (x, y) are extrapolated by holding the edge values.
        """
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        gx = np.linspace(*x_range, shape[0])
        gy = np.linspace(*y_range, shape[1])
        f = RegularGridInterpolator((x, y), np.asarray(z, float), method="linear")
        px, py = np.meshgrid(np.clip(gx, x[0], x[-1]), np.clip(gy, y[0], y[-1]), indexing="ij")
        vals = f(np.stack([px, py], axis=-1))
        return cls(
            float(gx[0]), float(gx[1] - gx[0]), float(gy[0]), float(gy[1] - gy[0]),
            jnp.asarray(vals, jnp.float32),
        )


# --------------------------------------------------------------------------- text and CSV files


def read_bytes(path, what: str = "file") -> bytes:
    """The bytes of the file ``path`` (a path or an ``importlib.resources`` traversable).

    ``what`` names it in messages ("cycle file", ...). Any OS error (missing, a directory, no
    permission, a name the OS rejects) raises one :class:`~phev_ems.errors.InputError` line.
    """
    label = str(path)
    try:
        return (path if hasattr(path, "read_bytes") else Path(path)).read_bytes()
    except FileNotFoundError:
        raise InputError(f"{what} not found: {label}") from None
    except IsADirectoryError:
        raise InputError(f"{label}: is a directory, not a {what}") from None
    except PermissionError:
        raise InputError(f"{label}: cannot read the {what}: permission denied") from None
    except (OSError, ValueError) as exc:
        reason = getattr(exc, "strerror", None) or exc
        raise InputError(f"{label}: cannot read the {what}: {reason}") from None


def read_text(path, what: str = "file") -> str:
    """The text of the UTF-8 file ``path`` (a leading byte-order mark is dropped).

    Raises one :class:`~phev_ems.errors.InputError` line for any OS error (:func:`read_bytes`),
    binary data (a NUL byte) or bytes that are not UTF-8 (e.g. a Latin-1 export).
    """
    data = read_bytes(path, what)
    if b"\0" in data:
        line = data[:data.index(b"\0")].count(b"\n") + 1
        raise InputError(f"{path}: line {line}: binary data (NUL byte), expected a text file")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise InputError(f"{path}: line {line}: byte 0x{data[exc.start]:02x} is not UTF-8 text "
                         "(save the file as UTF-8)") from None


def did_you_mean(word: str, choices, quote: str = "'{}'") -> str:
    """" (did you mean 'x'?)" for the closest of ``choices`` (written as ``quote``), or ""."""
    close = difflib.get_close_matches(str(word), [str(c) for c in choices], n=1)
    return f" (did you mean {quote.format(close[0])}?)" if close else ""


@dataclass(frozen=True)
class CsvTable:
    """A CSV file with one header row: named numeric columns with line-numbered errors.

    Blank lines are skipped; ``lines`` holds the file line number of each data row.
    """

    source: str
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    lines: np.ndarray

    @classmethod
    def parse(cls, text: str, source: str) -> "CsvTable":
        """Split ``text`` into header and rows; ``source`` names the file in messages."""
        rows, lines = [], []
        reader = csv.reader(io.StringIO(text))
        start = 1
        try:
            for row in reader:
                cells = tuple(c.strip() for c in row)
                if any("\n" in c or "\r" in c for c in cells):
                    raise csv.Error("a quoted cell runs over several lines (unbalanced quote?)")
                if any(cells):
                    rows.append(cells)
                    lines.append(start)
                start = reader.line_num + 1
        except csv.Error as exc:
            raise InputError(f"{source}: line {start}: not a CSV row ({exc})") from None
        if not rows:
            raise InputError(f"{source}: empty file (expected a header row and data rows)")
        header = list(rows[0])
        while header and not header[-1]:
            header.pop()
        for k, name in enumerate(header):
            if not name:
                raise InputError(f"{source}: line {lines[0]}: header column {k + 1} has no name")
            if name in header[:k]:
                raise InputError(f"{source}: line {lines[0]}: column '{name}' appears twice")
        return cls(source, tuple(header), tuple(rows[1:]), np.asarray(lines[1:], int))

    def require(self, *names: str, hint: str = "") -> None:
        """Raise naming the first of ``names`` that is not a column (with a did-you-mean)."""
        for name in names:
            if name not in self.header:
                others = [h for h in self.header if h not in names]
                close = difflib.get_close_matches(name, others, n=1)
                rename = f"; rename '{close[0]}' to '{name}'?" if close else ""
                raise InputError(f"{self.source}: missing column '{name}' (the header has "
                                 f"{self.header_text}{rename}){hint}")

    @property
    def header_text(self) -> str:
        """The header's column names, for messages (cut after 200 characters)."""
        text = ", ".join(self.header)
        return text if len(text) <= 200 else text[:200] + "..."

    def column(self, name: str) -> np.ndarray:
        """The column ``name`` as finite floats; a bad cell raises naming its line."""
        self.require(name)
        k = self.header.index(name)
        out = np.empty(len(self.rows))
        for i, row in enumerate(self.rows):
            cell = row[k] if k < len(row) else ""
            try:
                out[i] = float(cell)
            except ValueError:
                what = _short(cell) if cell else "empty cell"
                raise InputError(f"{self.source}: line {self.lines[i]}: {name} is not a number "
                                 f"({what}, column {k + 1})") from None
            if not np.isfinite(out[i]):
                raise InputError(f"{self.source}: line {self.lines[i]}: {name} is NaN or infinite "
                                 f"({_short(cell)}, column {k + 1})")
        return out

    def columns(self, *names: str) -> tuple[np.ndarray, ...]:
        """Several columns at once (all are checked for presence first)."""
        self.require(*names)
        return tuple(self.column(n) for n in names)

    def check(self, name: str, values, ok, rule: str, rows=None) -> None:
        """Raise at the first False of ``ok``: "line N: <name> = <value> must be <rule>".

        ``values`` are the column ``name`` at the data rows ``rows`` (indices or a mask; default
        all rows), ``ok`` one flag per value.
        """
        bad = np.flatnonzero(~np.asarray(ok, bool))
        if bad.size:
            line = (self.lines if rows is None else self.lines[rows])[bad[0]]
            raise InputError(
                f"{self.source}: line {line}: {name} = {values[bad[0]]:g} must be {rule}")

    def increasing(self, name: str, values, rows=None) -> None:
        """Raise unless ``values`` (column ``name`` at ``rows``) strictly increase row by row."""
        v = np.asarray(values, float)
        bad = np.flatnonzero(np.diff(v) <= 0)
        if bad.size:
            k = bad[0] + 1
            line = (self.lines if rows is None else self.lines[rows])[k]
            raise InputError(f"{self.source}: line {line}: {name} = {v[k]:g} must be above the "
                             f"previous row's {v[k - 1]:g} (strictly increasing)")

    def at_least(self, n: int, what: str = "data rows", got: int | None = None) -> None:
        """Raise unless there are at least ``n`` data rows (or ``got`` of ``what``)."""
        got = len(self.rows) if got is None else got
        if got < n:
            raise InputError(f"{self.source}: too few points: needs at least {n} {what}, got {got}")


def _short(cell: str) -> str:
    return repr(cell if len(cell) <= 30 else cell[:30] + "...")


def rectilinear_grid(table: CsvTable, x_name: str, y_name: str, x, y, *zs, rows=None,
                     used: str = ""):
    """The grid axes and values (xs, ys, Z1[i, j], ...) of scattered points (x, y, z1, ...) that
    must fill a full rectilinear grid: every (x, y) pair of the axes exactly once, at least 2 x 2.

    ``rows`` (default all) are the data rows of ``table`` the points come from, and ``used``
    says which ones they are ("with torque_nm > 0", ...), for messages.
    """
    rows = np.arange(len(table.rows)) if rows is None else np.asarray(rows)
    xs, ys = np.unique(x), np.unique(y)
    if xs.size < 2 or ys.size < 2:
        raise InputError(f"{table.source}: too few points{' ' + used if used else ''}: the map "
                         f"needs at least 2 {x_name} x 2 {y_name} values, "
                         f"got {xs.size} x {ys.size}")
    i, j = np.searchsorted(xs, x), np.searchsorted(ys, y)
    count = np.zeros((xs.size, ys.size), int)
    np.add.at(count, (i, j), 1)
    if np.any(count > 1):
        dup = next(k for k in range(len(x)) if count[i[k], j[k]] > 1 and
                   np.any((i[:k] == i[k]) & (j[:k] == j[k])))
        raise InputError(f"{table.source}: line {table.lines[rows[dup]]}: point {x_name} = "
                         f"{x[dup]:g}, {y_name} = {y[dup]:g} appears twice")
    if np.any(count == 0):
        a, b = np.argwhere(count == 0)[0]
        raise InputError(
            f"{table.source}: not a full rectilinear grid: {xs.size} {x_name} x {ys.size} {y_name} "
            f"values need {xs.size * ys.size} points, got {len(x)} (none at {x_name} = {xs[a]:g}, "
            f"{y_name} = {ys[b]:g})")
    grids = []
    for z in zs:
        grids.append(np.full((xs.size, ys.size), np.nan))
        grids[-1][i, j] = z
    return (xs, ys, *grids)


# --------------------------------------------------------------------------- component source maps


def engine_source_maps(fuel: CsvTable, wot: CsvTable):
    """The validated engine source maps, in the source's units.

    ``fuel``: columns ``speed_rpm, torque_nm, efficiency, within_wot`` on a full grid; ``wot``:
    ``speed_rpm, max_torque_nm``. Returns the speed [rpm] and torque [N m] axes, the efficiency
    grid with the part above wide-open throttle held at the last value within it, the within-WOT
    grid (0/1), and the WOT curve's speeds [rpm] and torques [N m].
    """
    speed, torque, eff, within = fuel.columns("speed_rpm", "torque_nm", "efficiency", "within_wot")
    fuel.check("speed_rpm", speed, speed > 0, "> 0")
    fuel.check("torque_nm", torque, torque > 0, "> 0 (0 N m is added as engine off)")
    fuel.check("efficiency", eff, (eff > 0) & (eff <= 1), "in (0, 1]")
    fuel.check("within_wot", within, (within == 0) | (within == 1), "0 or 1")
    src_speed, src_torque, eff, within = rectilinear_grid(fuel, "speed_rpm", "torque_nm", speed,
                                                          torque, eff, within)
    # The source fills the grid above wide-open throttle by repeating values: hold instead the last
    # efficiency within WOT along each speed row.
    for i in range(eff.shape[0]):
        ok = np.flatnonzero(within[i] > 0.5)
        if ok.size == 0:
            raise InputError(f"{fuel.source}: no point within WOT (within_wot = 1) at speed_rpm = "
                             f"{src_speed[i]:g}")
        eff[i, ok[-1] + 1:] = eff[i, ok[-1]]
    wot_speed, wot_torque = wot.columns("speed_rpm", "max_torque_nm")
    wot.at_least(2)
    wot.check("speed_rpm", wot_speed, wot_speed > 0, "> 0")
    wot.increasing("speed_rpm", wot_speed)
    wot.check("max_torque_nm", wot_torque, wot_torque > 0, "> 0")
    return src_speed, src_torque, eff, within, wot_speed, wot_torque


def machine_source_maps(m: CsvTable, env: CsvTable, generating_only: bool):
    """The validated efficiency map and torque envelope of an electric machine, source units.

    ``m``: columns ``speed_rpm, torque_nm, eff_with_inverter`` on a full grid; ``env``:
    ``speed_rpm, max_torque_nm``. ``generating_only`` keeps speed >= 0 and torque > 0 (the
    generator's quadrant). Returns the grid (speed [rpm] axis, torque [N m] axis, efficiency
    [-]), the envelope speeds [rpm] and torques [N m], and the mask of envelope rows kept.
    """
    speed, torque, eff = m.columns("speed_rpm", "torque_nm", "eff_with_inverter")
    m.check("eff_with_inverter", eff, (eff > 0) & (eff <= 1), "in (0, 1]")
    keep = (speed >= 0) & (torque > 0) if generating_only else np.ones(speed.size, bool)
    grid = rectilinear_grid(m, "speed_rpm", "torque_nm", speed[keep], torque[keep], eff[keep],
                            rows=np.flatnonzero(keep),
                            used="with speed_rpm >= 0 and torque_nm > 0" if generating_only else "")
    env_speed, env_torque = env.columns("speed_rpm", "max_torque_nm")
    ekeep = env_speed >= 0 if generating_only else np.ones(env_speed.size, bool)
    env.at_least(2, "rows with speed_rpm >= 0" if generating_only else "data rows",
                 int(ekeep.sum()))
    env.increasing("speed_rpm", env_speed[ekeep], rows=np.flatnonzero(ekeep))
    env.check("max_torque_nm", env_torque, env_torque >= 0, ">= 0")
    if not np.any(env_torque[ekeep] * env_speed[ekeep] > 0):
        raise InputError(f"{env.source}: the torque envelope has no point with speed_rpm > 0 and "
                         "max_torque_nm > 0")
    return grid, env_speed, env_torque, ekeep


def battery_source_curves(ocv: CsvTable, r: CsvTable, temperature_k: float):
    """The validated cell curves: ``ocv`` (columns ``soc, ocv_v``) and, from ``r`` (``soc,
    temp_k, r_charge_ohm, r_discharge_ohm``), the rows at the table temperature nearest to
    ``temperature_k`` [K].

    Returns SOC [-], OCV [V], and SOC [-], discharge and charge resistance [ohm].
    """
    soc, ocv_v = ocv.columns("soc", "ocv_v")
    ocv.at_least(2)
    ocv.check("soc", soc, (soc >= 0) & (soc <= 1), "in [0, 1]")
    ocv.increasing("soc", soc)
    ocv.check("ocv_v", ocv_v, ocv_v > 0, "> 0")
    ocv.increasing("ocv_v", ocv_v)
    r_soc, temp, r_chg, r_dis = r.columns("soc", "temp_k", "r_charge_ohm", "r_discharge_ohm")
    r.at_least(2)
    r.check("soc", r_soc, (r_soc >= 0) & (r_soc <= 1), "in [0, 1]")
    r.check("temp_k", temp, temp > 0, "> 0")
    r.check("r_charge_ohm", r_chg, r_chg > 0, "> 0")
    r.check("r_discharge_ohm", r_dis, r_dis > 0, "> 0")
    temps = np.unique(temp)
    sel = temp == temps[np.argmin(np.abs(temps - temperature_k))]
    rows = np.flatnonzero(sel)
    r.at_least(2, f"points at temp_k = {temp[rows[0]]:g}", rows.size)
    r.increasing("soc", r_soc[sel], rows=rows)
    return soc, ocv_v, r_soc[sel], r_dis[sel], r_chg[sel]
