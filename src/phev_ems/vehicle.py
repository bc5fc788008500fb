"""Vehicle parameters: a nested TOML file loaded into frozen dataclasses with SI units.

The component maps (engine fuel map, machine efficiency maps, battery curves) are read from CSV
files, scaled to the vehicle's ratings as documented in docs/model.md, and resampled onto uniform
grids (:mod:`phev_ems.maps`). The dataclasses are JAX pytrees, so a vehicle can be passed to
jitted functions as an ordinary argument.
"""

from __future__ import annotations

import hashlib
import os
import tomllib
from dataclasses import dataclass, field, replace
from functools import cached_property
from importlib import resources
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .errors import InputError
from .maps import (
    CsvTable,
    Table1D,
    Table2D,
    battery_source_curves,
    engine_source_maps,
    machine_source_maps,
    read_text,
)
from .units import RAD_PER_S_PER_RPM, STANDARD_GRAVITY_M_PER_S2
from .vehicle_schema import validate

_DATA = resources.files("phev_ems") / "data"
BUILTIN_VEHICLE = "byd_dmi"


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Body:
    """Longitudinal vehicle body (paper eqs. 2-3)."""

    mass_kg: float
    frontal_area_m2: float
    drag_coefficient: float
    tyre_radius_m: float
    rolling_coefficient: float
    air_density_kg_per_m3: float
    rotating_mass_factor: float
    gravity_m_per_s2: float = STANDARD_GRAVITY_M_PER_S2


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Transmission:
    """Fixed gear ratios [-] and mechanical efficiencies [-]."""

    motor_to_wheel_ratio: float
    engine_to_wheel_ratio: float
    engine_to_generator_ratio: float
    efficiency: float
    engine_generator_efficiency: float


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Engine:
    """Engine ratings and maps (speeds in rad/s, torques in N m)."""

    max_speed_rad_per_s: float
    max_torque_nm: float
    min_engage_speed_rad_per_s: float
    min_map_speed_rad_per_s: float
    fuel_lhv_j_per_kg: float
    fuel_density_kg_per_l: float
    fuel_rate_g_per_s: Table2D
    """Fuel mass rate [g/s] by (speed [rad/s], torque [N m])."""
    max_torque_curve_nm: Table1D
    """Wide-open-throttle torque [N m] by speed [rad/s]."""
    ool_speed_rad_per_s: Table1D
    """Optimal operating line: best-efficiency speed [rad/s] by torque [N m]."""
    ool_torque_by_power_nm: Table1D
    """Optimal operating line inverted: torque [N m] by mechanical power [W]."""
    series_torque_by_power_nm: Table1D | None
    """Series operation on the optimal line: engine torque [N m] by generator electric output [W]
    (through the engine-generator gear and the generator map; capped by the generator envelope)."""
    best_efficiency_torque_nm: float
    """Torque of the map's peak-efficiency point [N m] (the "optimal torque" of the CD-CS rules)."""
    best_efficiency_speed_rad_per_s: float
    """Speed of the map's peak-efficiency point [rad/s]."""
    start_fuel_g: float = 0.0
    """Fuel charged on every engine start (off -> on) [g]: spinning the engine up and the start
    enrichment (docs/model.md, "Engine starts"); 0 charges nothing."""


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ElectricMachine:
    """Drive motor or generator: ratings, efficiency map (incl. inverter) and torque envelope."""

    max_speed_rad_per_s: float
    max_torque_nm: float
    efficiency: Table2D
    """Efficiency [-] by (speed [rad/s], torque [N m]); motor: signed torque, generator: >= 0."""
    max_torque_curve_nm: Table1D
    """Torque envelope [N m] by speed [rad/s], same magnitude motoring and generating."""


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Battery:
    """Rint battery pack (paper eqs. 12-14)."""

    capacity_c: float
    nominal_voltage_v: float
    max_discharge_current_a: float
    max_charge_current_a: float
    soc_min: float
    soc_max: float
    aux_power_w: float
    ocv_v: Table1D
    """Open-circuit voltage [V] by SOC [-]."""
    r_discharge_ohm: Table1D
    """Internal resistance when discharging [ohm] by SOC [-]."""
    r_charge_ohm: Table1D
    """Internal resistance when charging [ohm] by SOC [-]."""

    @property
    def energy_kwh(self) -> float:
        return float(self.capacity_c) * float(self.nominal_voltage_v) / 3.6e6


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Cost:
    """Prices and charging efficiencies of the cost, paper eq. (26), and the worth of battery
    energy left at the end of a trip (the SOC correction of the comparison)."""

    fuel_price_cny_per_l: float
    electricity_price_cny_per_kwh: float
    battery_efficiency: float
    charger_efficiency: float
    end_soc_worth_cny_per_kwh: float = 1.4
    """Worth of battery energy above the usable floor at the trip end [CNY/kWh]: what a kWh
    left in the battery saves later in charge sustaining (DP's marginal cost of terminal energy;
    docs/model.md, "SOC-corrected cost"). At least the grid price over the charging
    efficiencies, which eq. (26) already credits."""

    @property
    def grid_energy_cny_per_kwh(self) -> float:
        """What eq. (26) charges per kWh of battery terminal energy [CNY/kWh]."""
        return self.electricity_price_cny_per_kwh / (self.battery_efficiency
                                                     * self.charger_efficiency)


@jax.tree_util.register_dataclass
@dataclass(frozen=True, eq=False)
class Vehicle:
    """A DM-i style PHEV: every parameter the common powertrain step needs.

    Jitted functions take it as a static argument: its maps and parameters become compile-time
    constants, which XLA:CPU folds into the step (about 20x faster scans than passing them as
    traced arguments). It is compared and hashed by its content (every parameter, map value and
    the name; :attr:`fingerprint`), so a vehicle loaded or rebuilt again with the same values
    reuses what was compiled for the first one instead of compiling everything again. The
    simulation and DP take the start's fuel apart, traced (:attr:`without_start_fuel`), so a
    vehicle that differs only in it reuses them too.
    """

    body: Body
    transmission: Transmission
    engine: Engine
    motor: ElectricMachine
    generator: ElectricMachine
    battery: Battery
    cost: Cost
    name: str = field(default="vehicle", metadata=dict(static=True))

    @cached_property
    def fingerprint(self) -> str:
        """SHA-256 of the vehicle's content, layout included (the structure and every leaf's
        dtype and shape): what it is compared and hashed by (computed once per object)."""
        return self.digest(layout=True)

    @cached_property
    def without_start_fuel(self) -> Vehicle:
        """This vehicle with ``engine.start_fuel_g`` 0 (computed once per object; see
        :func:`phev_ems.powertrain.split_start_fuel`)."""
        return replace(self, engine=replace(self.engine, start_fuel_g=0.0))

    def digest(self, layout: bool) -> str:
        """SHA-256 (hex) of the name and every leaf's bytes; with ``layout`` also of the
        structure and the leaves' dtypes and shapes. Without it, the value that run records
        keep (:func:`phev_ems.runfolder.vehicle_fingerprint`)."""
        leaves, treedef = jax.tree_util.tree_flatten(self)
        h = hashlib.sha256(self.name.encode())
        if layout:
            h.update(f"|{treedef}".encode())
        for leaf in leaves:
            a = np.asarray(leaf)
            if layout:
                h.update(f"|{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        return h.hexdigest()

    def __eq__(self, other) -> bool:
        return self is other or (isinstance(other, Vehicle)
                                 and self.fingerprint == other.fingerprint)

    def __hash__(self) -> int:
        return hash(self.fingerprint)


# --------------------------------------------------------------------------- TOML loading


def load_vehicle(path: str | Path | None = None) -> Vehicle:
    """Load a vehicle from a TOML file, or the built-in BYD DM-i when ``path`` is None (a
    packaged vehicle by name: ``byd_dmi``, ``byd_dmi_paper_calibrated``).

    The file must follow :data:`phev_ems.vehicle_schema.SCHEMA` exactly. Raises
    :class:`~phev_ems.errors.InputError` naming the problem (one line) for an unreadable file, a
    missing, unknown or non-physical key, or a map CSV that is missing or invalid.
    """
    packaged = (_DATA / "vehicles" / f"{path}.toml") if isinstance(path, str) and path.isidentifier() else None
    if path is None:
        source, base, label = _DATA / "vehicles" / f"{BUILTIN_VEHICLE}.toml", None, BUILTIN_VEHICLE
    elif packaged is not None and packaged.is_file() and not Path(path).exists():
        source, base, label = packaged, None, path
    elif isinstance(path, (str, os.PathLike)):
        source, base, label = Path(path), Path(path).parent, str(path)
    else:
        raise InputError(f"vehicle must be a TOML file path, got {type(path).__name__}")
    text = read_text(source, "vehicle file")
    try:
        raw = tomllib.loads(text)
    except (ValueError, RecursionError) as exc:  # TOMLDecodeError, an int of > 4300 digits, ...
        raise InputError(f"{label}: not valid TOML ({str(exc)[:200]})") from None
    cfg, name = validate(raw, label)
    c = cfg["cost"]
    grid = c["electricity_price_cny_per_kwh"] / (c["battery_efficiency"] * c["charger_efficiency"])
    if c["end_soc_worth_cny_per_kwh"] < grid - 1e-9:
        raise InputError(f"{label}: [cost] end_soc_worth_cny_per_kwh = "
                         f"{c['end_soc_worth_cny_per_kwh']:g} is below the grid price of battery "
                         f"energy ({grid:.3f} CNY/kWh), which eq. (26) already credits")
    read = _map_reader(base, label)
    transmission = Transmission(**cfg["transmission"])
    generator = _build_generator(cfg["generator"], read)
    engine = _build_engine(cfg["engine"], read)
    series = _series_table(engine, generator, transmission, label)
    vehicle = Vehicle(
        body=Body(**cfg["body"]),
        transmission=transmission,
        engine=replace(engine, series_torque_by_power_nm=series),
        motor=_build_motor(cfg["motor"], read),
        generator=generator,
        battery=_build_battery(cfg["battery"], read),
        cost=Cost(**cfg["cost"]),
        name=label if name is None else name,
    )
    _check_finite(vehicle, label)
    return vehicle


def _map_reader(base: Path | None, label: str):
    """read(name) -> CsvTable of a map file, looked up next to the TOML file, then in the
    package's data folder."""

    def read(name: str) -> CsvTable:
        local = None if base is None else base / name
        if local is not None and _exists(local):
            return CsvTable.parse(read_text(local, "map file"), str(local))
        packaged = _DATA / name
        if _exists(packaged) and packaged.is_file():
            return CsvTable.parse(read_text(packaged, "map file"), name)
        raise InputError(f"{label}: map file not found: {name}")

    return read


def _exists(path) -> bool:
    try:
        return path.exists()
    except (OSError, ValueError):  # a name the OS cannot even look up (too long, ...)
        return False


def _check_finite(vehicle: Vehicle, label: str) -> None:
    for key, leaf in jax.tree_util.tree_flatten_with_path(vehicle)[0]:
        if not np.all(np.isfinite(np.asarray(leaf, float))):
            raise InputError(f"{label}: the maps scaled to these ratings give non-finite values in "
                             f"{jax.tree_util.keystr(key).lstrip('.')}")


# --------------------------------------------------------------------------- engine maps


def _build_engine(c: dict, read) -> Engine:
    fuel, wot = read(c["fuel_map_csv"]), read(c["wot_csv"])
    src_speed, src_torque, eff, within, wot_rpm, wot_nm = engine_source_maps(fuel, wot)
    speed_scale = c["max_speed_rpm"] / src_speed.max()
    torque_scale = c["max_torque_nm"] / wot_nm.max()
    eff_scale = c["target_peak_efficiency"] / eff[within > 0.5].max()
    speed_rpm = src_speed * speed_scale
    torque_nm = np.concatenate([[0.0], src_torque * torque_scale])
    eff = np.concatenate([np.zeros((eff.shape[0], 1)), eff * eff_scale], axis=1)

    w = RAD_PER_S_PER_RPM
    lo_rpm = min(c["min_engage_speed_rpm"], speed_rpm.min())
    n_speed = max(2, int((c["max_speed_rpm"] - lo_rpm) / 50) + 1)
    eff_t = Table2D.resample(speed_rpm * w, torque_nm, eff, (lo_rpm * w, c["max_speed_rpm"] * w),
                             (0.0, c["max_torque_nm"]), (n_speed, 121))
    gs, gt = np.meshgrid(eff_t.x, eff_t.y, indexing="ij")
    e = np.asarray(eff_t.values, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        fuel_g_s = gt * gs / (e * c["fuel_lhv_j_per_kg"]) * 1000.0
    # Torque -> 0 with efficiency linear in torque gives a finite (idle-like) fuel rate: use the
    # first positive column there. Torque 0 itself is "engine off" in the step (no fuel).
    fuel_g_s[:, 0] = fuel_g_s[:, 1]
    fuel_t = Table2D(eff_t.x0, eff_t.dx, eff_t.y0, eff_t.dy, jnp.asarray(fuel_g_s, jnp.float32))

    wot_speed = np.concatenate([[0.0], wot_rpm * speed_scale]) * w
    wot_torque = np.concatenate([[wot_nm[0]], wot_nm]) * torque_scale
    wot_t = Table1D.resample(wot_speed, wot_torque, 0.0, c["max_speed_rpm"] * w, 241)
    line = _optimal_line(c, eff_t, wot_t, float(speed_rpm.min() * w), fuel.source)
    return Engine(
        max_speed_rad_per_s=c["max_speed_rpm"] * w,
        max_torque_nm=c["max_torque_nm"],
        min_engage_speed_rad_per_s=c["min_engage_speed_rpm"] * w,
        min_map_speed_rad_per_s=float(speed_rpm.min() * w),
        fuel_lhv_j_per_kg=c["fuel_lhv_j_per_kg"],
        fuel_density_kg_per_l=c["fuel_density_kg_per_l"],
        start_fuel_g=c["start_fuel_g"],
        fuel_rate_g_per_s=fuel_t,
        max_torque_curve_nm=wot_t,
        series_torque_by_power_nm=None,
        **line,
    )


def _optimal_line(c: dict, eff_t: Table2D, wot_t: Table1D, min_speed_rad_per_s: float,
                  source: str) -> dict:
    """Optimal operating line (series operation): for each power, the (speed, torque) point of best
    efficiency inside the scaled map (not the held extension below it) and under WOT. The line is
    then made monotone in torque and speed so that the action "engine torque" gives one speed.

    Returns the Engine fields of the line and of the peak-efficiency point.
    """
    w = RAD_PER_S_PER_RPM
    gs2 = np.linspace(min_speed_rad_per_s, c["max_speed_rpm"] * w, 301)
    gt2 = np.linspace(0.0, c["max_torque_nm"], 481)
    S, T = np.meshgrid(gs2, gt2, indexing="ij")
    eta = _bilinear_np(eff_t, S, T)
    eta[T > _bilinear_np1(wot_t, S) + 1e-6] = -1.0
    if not np.any(eta > 0):
        raise InputError(f"{source}: the engine map has no operating point under its WOT curve")
    power = S * T
    p_max = float(power[eta > 0].max())
    edges = np.linspace(0.0, p_max, 241)
    line_t, line_s = [0.0], [float(gs2[0])]
    for lo, hi in zip(edges[:-1], edges[1:]):
        m = (power > lo) & (power <= hi) & (eta > 0)
        if m.any():
            k = np.argmax(np.where(m, eta, -1.0))
            line_t.append(float(T.flat[k]))
            line_s.append(float(S.flat[k]))
    line_t = np.maximum.accumulate(np.asarray(line_t)) + np.arange(len(line_t)) * 1e-7
    line_s = np.maximum.accumulate(np.asarray(line_s))
    ool_speed = Table1D.resample(line_t, line_s, 0.0, c["max_torque_nm"], 241)
    ool_torque = np.asarray(ool_speed.x)
    ool_power = np.maximum.accumulate(ool_torque * np.asarray(ool_speed.values, float))
    ool_power += np.arange(ool_power.size) * 1e-6
    k_best = np.argmax(np.where(eta > 0, eta, -1.0))
    return dict(
        ool_speed_rad_per_s=ool_speed,
        ool_torque_by_power_nm=Table1D.resample(ool_power, ool_torque, 0.0, float(ool_power[-1]),
                                                401),
        best_efficiency_torque_nm=float(T.flat[k_best]),
        best_efficiency_speed_rad_per_s=float(S.flat[k_best]),
    )


def _series_table(e: Engine, g: ElectricMachine, tr: Transmission, label: str) -> Table1D:
    """Engine torque on the optimal line by generator electric power, up to the largest torque the
    generator envelope admits along the line."""
    t = np.linspace(0.0, float(e.max_torque_nm), 481)
    w_e = _bilinear_np1(e.ool_speed_rad_per_s, t)
    w_g = w_e * tr.engine_to_generator_ratio
    t_g = t * tr.engine_generator_efficiency / tr.engine_to_generator_ratio
    ok = (t_g <= _bilinear_np1(g.max_torque_curve_nm, w_g) + 1e-6) & (w_g <= g.max_speed_rad_per_s)
    ok = np.logical_and.accumulate(ok)
    p = t_g * w_g * _bilinear_np(g.efficiency, w_g, t_g)
    t, p = t[ok], np.maximum.accumulate(p[ok]) + np.arange(ok.sum()) * 1e-6
    if t.size < 2 or not p[-1] > 0:
        raise InputError(
            f"{label}: no series operation possible: on the engine's optimal line the generator "
            f"would turn at {w_g[0] / RAD_PER_S_PER_RPM:.0f} rpm and more, beyond its envelope "
            f"(check [generator] max_speed_rpm, max_torque_nm and engine_to_generator_ratio)")
    return Table1D.resample(p, t, 0.0, float(p[-1]), 401)


def _bilinear_np(table: Table2D, x, y):
    return np.asarray(table(np.asarray(x, np.float32), np.asarray(y, np.float32)), float)


def _bilinear_np1(table: Table1D, x):
    return np.asarray(table(np.asarray(x, np.float32)), float)


# --------------------------------------------------------------------------- machine maps


def _machine(c: dict, speed_scale: float, torque_scale: float, grid, env_speed, env_torque,
             signed: bool) -> ElectricMachine:
    w = RAD_PER_S_PER_RPM
    xs, ys, z = grid
    t_lo = -c["max_torque_nm"] if signed else 0.0
    n_t = 131 if signed else 56
    eff = Table2D.resample(xs * speed_scale * w, ys * torque_scale, z,
                           (0.0, c["max_speed_rpm"] * w), (t_lo, c["max_torque_nm"]), (161, n_t))
    # The source values are validated in (0, 1]; the clip bounds the edge values held outside the
    # source grid.
    eff = Table2D(eff.x0, eff.dx, eff.y0, eff.dy, jnp.clip(eff.values, 0.5, 0.99))
    env = Table1D.resample(env_speed * speed_scale * w, np.minimum(env_torque * torque_scale,
                           c["max_torque_nm"]), 0.0, c["max_speed_rpm"] * w, 321)
    return ElectricMachine(c["max_speed_rpm"] * w, c["max_torque_nm"], eff, env)


def _build_motor(c: dict, read) -> ElectricMachine:
    grid, env_speed, env_torque, _ = machine_source_maps(
        read(c["efficiency_map_csv"]), read(c["max_torque_csv"]), generating_only=False)
    torque_scale = c["max_torque_nm"] / env_torque.max()
    src_power = np.max(env_torque * env_speed * RAD_PER_S_PER_RPM)
    # Scale speed so that the scaled constant-power region gives the rated power.
    speed_scale = c["max_power_w"] / (src_power * torque_scale)
    return _machine(c, speed_scale, torque_scale, grid, env_speed, env_torque, signed=True)


def _build_generator(c: dict, read) -> ElectricMachine:
    grid, env_speed, env_torque, ekeep = machine_source_maps(
        read(c["efficiency_map_csv"]), read(c["max_torque_csv"]), generating_only=True)
    speed_scale = c["max_speed_rpm"] / env_speed.max()
    torque_scale = c["max_torque_nm"] / env_torque.max()
    return _machine(c, speed_scale, torque_scale, grid, env_speed[ekeep], env_torque[ekeep],
                    signed=False)


# --------------------------------------------------------------------------- battery


def _build_battery(c: dict, read) -> Battery:
    soc, ocv_v, soc_r, r_dis, r_chg = battery_source_curves(
        read(c["ocv_csv"]), read(c["resistance_csv"]), c["resistance_temperature_k"])
    n = c["cells_in_series"]
    scale = c["resistance_at_half_soc_ohm"] / np.interp(0.5, soc_r, r_dis)
    return Battery(
        capacity_c=c["capacity_ah"] * 3600.0,
        nominal_voltage_v=c["nominal_voltage_v"],
        max_discharge_current_a=c["max_discharge_current_a"],
        max_charge_current_a=c["max_charge_current_a"],
        soc_min=c["soc_min"],
        soc_max=c["soc_max"],
        aux_power_w=c["aux_power_w"],
        ocv_v=Table1D.resample(soc, ocv_v * n, 0.0, 1.0, 201),
        r_discharge_ohm=Table1D.resample(soc_r, r_dis * scale, 0.0, 1.0, 101),
        r_charge_ohm=Table1D.resample(soc_r, r_chg * scale, 0.0, 1.0, 101),
    )
