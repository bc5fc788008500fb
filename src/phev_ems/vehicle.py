"""Vehicle parameters: a nested TOML file loaded into frozen dataclasses with SI units.

The component maps (engine fuel map, machine efficiency maps, battery curves) are read from CSV
files, scaled to the vehicle's ratings as documented in docs/model.md, and resampled onto uniform
grids (:mod:`phev_ems.maps`). The dataclasses are JAX pytrees, so a vehicle can be passed to
jitted functions as an ordinary argument.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from .errors import InputError
from .maps import Table1D, Table2D
from .units import RAD_PER_S_PER_RPM, STANDARD_GRAVITY_M_PER_S2

_DATA = resources.files("phev_ems") / "data"
BUILTIN_VEHICLE = "byd_dmi"


def _static():
    return field(metadata=dict(static=True))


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

    Compared and hashed by identity, so that jitted functions take it as a static argument: its
    maps and parameters become compile-time constants, which XLA:CPU folds into the step (about
    20x faster scans than passing them as traced arguments).
    """

    body: Body
    transmission: Transmission
    engine: Engine
    motor: ElectricMachine
    generator: ElectricMachine
    battery: Battery
    cost: Cost
    name: str = field(default="vehicle", metadata=dict(static=True))


# --------------------------------------------------------------------------- TOML loading

_SCHEMA: dict[str, dict[str, str]] = {
    "body": dict(
        mass_kg="pos", frontal_area_m2="pos", drag_coefficient="pos", tyre_radius_m="pos",
        rolling_coefficient="nonneg", air_density_kg_per_m3="pos", rotating_mass_factor="ge1",
    ),
    "transmission": dict(
        motor_to_wheel_ratio="pos", engine_to_wheel_ratio="pos", engine_to_generator_ratio="pos",
        efficiency="eff", engine_generator_efficiency="eff",
    ),
    "engine": dict(
        max_speed_rpm="pos", max_torque_nm="pos", min_engage_speed_rpm="pos",
        fuel_lhv_j_per_kg="pos", fuel_density_kg_per_l="pos", target_peak_efficiency="eff",
        fuel_map_csv="file", wot_csv="file",
    ),
    "motor": dict(
        max_speed_rpm="pos", max_torque_nm="pos", max_power_w="pos",
        efficiency_map_csv="file", max_torque_csv="file",
    ),
    "generator": dict(
        max_speed_rpm="pos", max_torque_nm="pos", efficiency_map_csv="file", max_torque_csv="file",
    ),
    "battery": dict(
        nominal_voltage_v="pos", capacity_ah="pos", cells_in_series="pos",
        resistance_at_half_soc_ohm="pos", max_discharge_current_a="pos",
        max_charge_current_a="pos", soc_min="frac", soc_max="frac", aux_power_w="nonneg",
        ocv_csv="file", resistance_csv="file", resistance_temperature_k="pos",
    ),
    "cost": dict(
        fuel_price_cny_per_l="nonneg", electricity_price_cny_per_kwh="nonneg",
        battery_efficiency="eff", charger_efficiency="eff",
    ),
}
_OPTIONAL: dict[str, dict[str, tuple[str, float]]] = {
    "cost": dict(end_soc_worth_cny_per_kwh=("nonneg", 1.4)),
}
"""Keys that may be left out: (kind, default)."""


def _check(section: dict, name: str, where: str, kind: str):
    if name not in section:
        raise InputError(f"{where}: missing key [{where.split(':')[-1]}] {name}")
    value = section[name]
    if kind == "file":
        if not isinstance(value, str):
            raise InputError(f"{where}: {name} must be a file name")
        return value
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise InputError(f"{where}: {name} must be a finite number, got {value!r}")
    value = float(value)
    bad = {
        "pos": value <= 0,
        "nonneg": value < 0,
        "eff": not 0 < value <= 1,
        "frac": not 0 < value < 1,
        "ge1": value < 1,
    }[kind]
    if bad:
        rule = {"pos": "> 0", "nonneg": ">= 0", "eff": "in (0, 1]", "frac": "in (0, 1)",
                "ge1": ">= 1"}[kind]
        raise InputError(f"{where}: {name} = {value:g} is not physical (must be {rule})")
    return value


def load_vehicle(path: str | Path | None = None) -> Vehicle:
    """Load a vehicle from a TOML file, or the built-in BYD DM-i when ``path`` is None.

    Raises :class:`~phev_ems.errors.InputError` naming the problem for a missing file, a missing
    key or a non-physical value.
    """
    if path is None:
        source = _DATA / "vehicles" / f"{BUILTIN_VEHICLE}.toml"
        text = source.read_text()
        base = None
        label = BUILTIN_VEHICLE
    else:
        p = Path(path)
        if not p.is_file():
            raise InputError(f"vehicle file not found: {path}")
        text = p.read_text()
        base = p.parent
        label = str(path)
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{label}: not valid TOML ({exc})") from None
    cfg: dict[str, dict] = {}
    for sec, keys in _SCHEMA.items():
        section = raw.get(sec)
        if not isinstance(section, dict):
            raise InputError(f"{label}: missing section [{sec}]")
        cfg[sec] = {k: _check(section, k, f"{label}:{sec}", kind) for k, kind in keys.items()}
        for k, (kind, default) in _OPTIONAL.get(sec, {}).items():
            cfg[sec][k] = _check(section, k, f"{label}:{sec}", kind) if k in section else default
    c = cfg["cost"]
    grid = c["electricity_price_cny_per_kwh"] / (c["battery_efficiency"] * c["charger_efficiency"])
    if c["end_soc_worth_cny_per_kwh"] < grid - 1e-9:
        raise InputError(f"{label}: cost end_soc_worth_cny_per_kwh = "
                         f"{c['end_soc_worth_cny_per_kwh']:g} is below the grid price of battery "
                         f"energy ({grid:.3f} CNY/kWh), which eq. (26) already credits")
    b = cfg["battery"]
    if b["soc_min"] >= b["soc_max"]:
        raise InputError(f"{label}: battery soc_min must be below soc_max")

    def resolve(name: str):
        if base is not None and (base / name).is_file():
            return base / name
        packaged = _DATA / name
        if packaged.is_file():
            return packaged
        raise InputError(f"{label}: map file not found: {name}")

    def read_csv(name: str) -> dict[str, np.ndarray]:
        f = resolve(name)
        try:
            arr = np.genfromtxt(f.open(), delimiter=",", names=True)
        except ValueError as exc:
            raise InputError(f"{label}: cannot read {name}: {exc}") from None
        return {n: np.asarray(arr[n], float) for n in arr.dtype.names}

    transmission = Transmission(**cfg["transmission"])
    generator = _build_generator(cfg["generator"], read_csv)
    engine = _build_engine(cfg["engine"], read_csv)
    engine = replace(engine, series_torque_by_power_nm=_series_table(engine, generator, transmission))
    return Vehicle(
        body=Body(**cfg["body"]),
        transmission=transmission,
        engine=engine,
        motor=_build_motor(cfg["motor"], read_csv),
        generator=generator,
        battery=_build_battery(cfg["battery"], read_csv),
        cost=Cost(**cfg["cost"]),
        name=str(raw.get("name", label)),
    )


# --------------------------------------------------------------------------- map scaling


def _grid(rows: np.ndarray, cols: np.ndarray, vals: np.ndarray):
    xs = np.unique(rows)
    ys = np.unique(cols)
    z = np.full((xs.size, ys.size), np.nan)
    z[np.searchsorted(xs, rows), np.searchsorted(ys, cols)] = vals
    return xs, ys, z


def _build_engine(c: dict, read_csv) -> Engine:
    fuel = read_csv(c["fuel_map_csv"])
    wot = read_csv(c["wot_csv"])
    src_speed, src_torque, eff = _grid(fuel["speed_rpm"], fuel["torque_nm"], fuel["efficiency"])
    _, _, within = _grid(fuel["speed_rpm"], fuel["torque_nm"], fuel["within_wot"])
    # The source fills the grid above wide-open throttle by repeating values: hold instead the last
    # efficiency within WOT along each speed row.
    for i in range(eff.shape[0]):
        ok = np.flatnonzero(within[i] > 0.5)
        eff[i, ok[-1] + 1:] = eff[i, ok[-1]]
    speed_scale = c["max_speed_rpm"] / src_speed.max()
    torque_scale = c["max_torque_nm"] / wot["max_torque_nm"].max()
    eff_scale = c["target_peak_efficiency"] / eff[within > 0.5].max()
    speed_rpm = src_speed * speed_scale
    torque_nm = np.concatenate([[0.0], src_torque * torque_scale])
    eff = np.concatenate([np.zeros((eff.shape[0], 1)), eff * eff_scale], axis=1)

    w = RAD_PER_S_PER_RPM
    lo_rpm = min(c["min_engage_speed_rpm"], speed_rpm.min())
    eff_t = Table2D.resample(speed_rpm * w, torque_nm, eff, (lo_rpm * w, c["max_speed_rpm"] * w),
                             (0.0, c["max_torque_nm"]), (int((c["max_speed_rpm"] - lo_rpm) / 50) + 1, 121))
    gs, gt = np.meshgrid(eff_t.x, eff_t.y, indexing="ij")
    e = np.asarray(eff_t.values, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        fuel_g_s = gt * gs / (e * c["fuel_lhv_j_per_kg"]) * 1000.0
    # Torque -> 0 with efficiency linear in torque gives a finite (idle-like) fuel rate: use the
    # first positive column there. Torque 0 itself is "engine off" in the step (no fuel).
    fuel_g_s[:, 0] = fuel_g_s[:, 1]
    fuel_t = Table2D(eff_t.x0, eff_t.dx, eff_t.y0, eff_t.dy, jnp.asarray(fuel_g_s, jnp.float32))

    wot_speed = np.concatenate([[0.0], wot["speed_rpm"] * speed_scale]) * w
    wot_torque = np.concatenate([[wot["max_torque_nm"][0]], wot["max_torque_nm"]]) * torque_scale
    wot_t = Table1D.resample(wot_speed, wot_torque, 0.0, c["max_speed_rpm"] * w, 241)

    # Optimal operating line (series operation): for each power, the (speed, torque) point of best
    # efficiency inside the scaled map (not the held extension below it) and under WOT. The line is
    # then made monotone in torque and speed so that the action "engine torque" gives one speed.
    gs2 = np.linspace(speed_rpm.min() * w, c["max_speed_rpm"] * w, 301)
    gt2 = np.linspace(0.0, c["max_torque_nm"], 481)
    S, T = np.meshgrid(gs2, gt2, indexing="ij")
    eta = _bilinear_np(eff_t, S, T)
    eta[T > _bilinear_np1(wot_t, S) + 1e-6] = -1.0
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
    ool_tp = Table1D.resample(ool_power, ool_torque, 0.0, float(ool_power[-1]), 401)

    k_best = np.argmax(np.where(eta > 0, eta, -1.0))
    return Engine(
        series_torque_by_power_nm=None,
        best_efficiency_torque_nm=float(T.flat[k_best]),
        best_efficiency_speed_rad_per_s=float(S.flat[k_best]),
        max_speed_rad_per_s=c["max_speed_rpm"] * w,
        max_torque_nm=c["max_torque_nm"],
        min_engage_speed_rad_per_s=c["min_engage_speed_rpm"] * w,
        min_map_speed_rad_per_s=float(speed_rpm.min() * w),
        fuel_lhv_j_per_kg=c["fuel_lhv_j_per_kg"],
        fuel_density_kg_per_l=c["fuel_density_kg_per_l"],
        fuel_rate_g_per_s=fuel_t,
        max_torque_curve_nm=wot_t,
        ool_speed_rad_per_s=ool_speed,
        ool_torque_by_power_nm=ool_tp,
    )


def _series_table(e: Engine, g: ElectricMachine, tr: Transmission) -> Table1D:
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
    return Table1D.resample(p, t, 0.0, float(p[-1]), 401)


def _bilinear_np(table: Table2D, x, y):
    return np.asarray(table(np.asarray(x, np.float32), np.asarray(y, np.float32)), float)


def _bilinear_np1(table: Table1D, x):
    return np.asarray(table(np.asarray(x, np.float32)), float)


def _machine(c: dict, speed_scale: float, torque_scale: float, eff_rows, eff_cols,
             eff_vals, env_speed, env_torque, signed: bool) -> ElectricMachine:
    w = RAD_PER_S_PER_RPM
    xs, ys, z = _grid(eff_rows, eff_cols, eff_vals)
    t_lo = -c["max_torque_nm"] if signed else 0.0
    n_t = 131 if signed else 56
    eff = Table2D.resample(xs * speed_scale * w, ys * torque_scale, z,
                           (0.0, c["max_speed_rpm"] * w), (t_lo, c["max_torque_nm"]), (161, n_t))
    eff = Table2D(eff.x0, eff.dx, eff.y0, eff.dy, jnp.clip(eff.values, 0.5, 0.99))
    env = Table1D.resample(env_speed * speed_scale * w, np.minimum(env_torque * torque_scale,
                           c["max_torque_nm"]), 0.0, c["max_speed_rpm"] * w, 321)
    return ElectricMachine(c["max_speed_rpm"] * w, c["max_torque_nm"], eff, env)


def _build_motor(c: dict, read_csv) -> ElectricMachine:
    m = read_csv(c["efficiency_map_csv"])
    env = read_csv(c["max_torque_csv"])
    torque_scale = c["max_torque_nm"] / env["max_torque_nm"].max()
    src_power = np.max(env["max_torque_nm"] * env["speed_rpm"] * RAD_PER_S_PER_RPM)
    # Scale speed so that the scaled constant-power region gives the rated power.
    speed_scale = c["max_power_w"] / (src_power * torque_scale)
    return _machine(c, speed_scale, torque_scale, m["speed_rpm"], m["torque_nm"],
                    m["eff_with_inverter"], env["speed_rpm"], env["max_torque_nm"], signed=True)


def _build_generator(c: dict, read_csv) -> ElectricMachine:
    m = read_csv(c["efficiency_map_csv"])
    env = read_csv(c["max_torque_csv"])
    keep = (m["speed_rpm"] >= 0) & (m["torque_nm"] > 0)  # positive torque = generating
    ekeep = env["speed_rpm"] >= 0
    speed_scale = c["max_speed_rpm"] / env["speed_rpm"].max()
    torque_scale = c["max_torque_nm"] / env["max_torque_nm"].max()
    return _machine(c, speed_scale, torque_scale, m["speed_rpm"][keep],
                    m["torque_nm"][keep], m["eff_with_inverter"][keep], env["speed_rpm"][ekeep],
                    env["max_torque_nm"][ekeep], signed=False)


def _build_battery(c: dict, read_csv) -> Battery:
    ocv = read_csv(c["ocv_csv"])
    r = read_csv(c["resistance_csv"])
    n = int(round(c["cells_in_series"]))
    temps = np.unique(r["temp_k"])
    t = temps[np.argmin(np.abs(temps - c["resistance_temperature_k"]))]
    sel = r["temp_k"] == t
    soc_r = r["soc"][sel]
    r_dis = r["r_discharge_ohm"][sel]
    r_chg = r["r_charge_ohm"][sel]
    scale = c["resistance_at_half_soc_ohm"] / np.interp(0.5, soc_r, r_dis)
    return Battery(
        capacity_c=c["capacity_ah"] * 3600.0,
        nominal_voltage_v=c["nominal_voltage_v"],
        max_discharge_current_a=c["max_discharge_current_a"],
        max_charge_current_a=c["max_charge_current_a"],
        soc_min=c["soc_min"],
        soc_max=c["soc_max"],
        aux_power_w=c["aux_power_w"],
        ocv_v=Table1D.resample(ocv["soc"], ocv["ocv_v"] * n, 0.0, 1.0, 201),
        r_discharge_ohm=Table1D.resample(soc_r, r_dis * scale, 0.0, 1.0, 101),
        r_charge_ohm=Table1D.resample(soc_r, r_chg * scale, 0.0, 1.0, 101),
    )
