"""The vehicle TOML schema: every section and key, its admissible range and its default.

Units are in the key names (SI, except engine and machine speeds in rpm). A file is strict: an
unknown section or key is an error with a did-you-mean, every number must be finite and within
the physically possible range given here, and cross-key rules (``soc_min < soc_max``, ...) are
checked after the keys. A key without a default is required. Adding an optional key is one line,
e.g. in ``"engine"``::

    start_fuel_g=Num(ge=0, le=100, default=0.0),   # fuel burnt by one engine start [g]

:func:`validate` returns the keys (defaults filled in) as ``{section: {key: value}}``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .errors import InputError
from .maps import did_you_mean

_REQUIRED = object()


@dataclass(frozen=True)
class Num:
    """A finite number with optional bounds (``gt``/``ge`` below, ``lt``/``le`` above)."""

    gt: float | None = None
    ge: float | None = None
    lt: float | None = None
    le: float | None = None
    integer: bool = False
    """Whole numbers only (``100`` or ``100.0``); the value is then an ``int``."""
    default: object = _REQUIRED

    def rule(self) -> str:
        text = " and ".join(f"{op} {v:g}" for op, v in
                            ((">", self.gt), (">=", self.ge), ("<", self.lt), ("<=", self.le))
                            if v is not None)
        return f"an integer {text}" if self.integer else text

    def parse(self, value, where: str):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where} must be a finite number, got {_show(value)}")
        try:
            x = float(value)
        except OverflowError:
            x = math.inf
        if not math.isfinite(x):
            raise InputError(f"{where} must be a finite number, got {_show(value)}")
        ok = ((self.gt is None or x > self.gt) and (self.ge is None or x >= self.ge)
              and (self.lt is None or x < self.lt) and (self.le is None or x <= self.le)
              and (not self.integer or x.is_integer()))
        if not ok:
            raise InputError(f"{where} = {x:g} is not physical (must be {self.rule()})")
        return int(x) if self.integer else x


@dataclass(frozen=True)
class File:
    """A map file name: relative to the TOML file's folder, else to the package's data folder."""

    default: object = _REQUIRED

    def parse(self, value, where: str) -> str:
        if not isinstance(value, str) or not value.strip():
            raise InputError(f"{where} must be a file name (a non-empty string), "
                             f"got {_show(value)}")
        return value


def _show(value) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:40] + "..."


EFFICIENCY = Num(gt=0, le=1)
RATIO = Num(ge=0.1, le=100)
SOC = Num(gt=0, lt=1)

SCHEMA: dict[str, dict[str, Num | File]] = {
    "body": dict(
        mass_kg=Num(ge=100, le=1e5), frontal_area_m2=Num(gt=0, le=20),
        drag_coefficient=Num(gt=0, le=2), tyre_radius_m=Num(ge=0.05, le=2),
        rolling_coefficient=Num(ge=0, le=0.1), air_density_kg_per_m3=Num(gt=0, le=2),
        rotating_mass_factor=Num(ge=1, le=2),
    ),
    "transmission": dict(
        motor_to_wheel_ratio=RATIO, engine_to_wheel_ratio=RATIO, engine_to_generator_ratio=RATIO,
        efficiency=EFFICIENCY, engine_generator_efficiency=EFFICIENCY,
    ),
    "engine": dict(
        max_speed_rpm=Num(ge=1000, le=20000), max_torque_nm=Num(ge=1, le=5000),
        min_engage_speed_rpm=Num(gt=0, le=20000), fuel_lhv_j_per_kg=Num(ge=1e6, le=1.5e8),
        fuel_density_kg_per_l=Num(gt=0, le=2), target_peak_efficiency=EFFICIENCY,
        fuel_map_csv=File(), wot_csv=File(),
        start_fuel_g=Num(ge=0, le=100, default=0.0),
    ),
    "motor": dict(
        max_speed_rpm=Num(ge=1000, le=50000), max_torque_nm=Num(ge=1, le=5000),
        max_power_w=Num(ge=1e3, le=2e6), efficiency_map_csv=File(), max_torque_csv=File(),
    ),
    "generator": dict(
        max_speed_rpm=Num(ge=1000, le=50000), max_torque_nm=Num(ge=1, le=5000),
        efficiency_map_csv=File(), max_torque_csv=File(),
    ),
    "battery": dict(
        nominal_voltage_v=Num(ge=1, le=2000), capacity_ah=Num(ge=0.1, le=2000),
        cells_in_series=Num(ge=1, le=1000, integer=True),
        resistance_at_half_soc_ohm=Num(ge=1e-4, le=100),
        max_discharge_current_a=Num(gt=0, le=1e4), max_charge_current_a=Num(gt=0, le=1e4),
        soc_min=SOC, soc_max=SOC, aux_power_w=Num(ge=0, le=1e5),
        ocv_csv=File(), resistance_csv=File(), resistance_temperature_k=Num(gt=0, le=1000),
    ),
    "cost": dict(
        fuel_price_cny_per_l=Num(ge=0, le=1e4), electricity_price_cny_per_kwh=Num(ge=0, le=1e4),
        battery_efficiency=EFFICIENCY, charger_efficiency=EFFICIENCY,
        end_soc_worth_cny_per_kwh=Num(ge=0, le=1e4, default=1.4),
    ),
}
"""Sections and keys of a vehicle file (units in the key names)."""

TOP_LEVEL_KEYS = ("name",)
"""Keys outside the sections: ``name`` (a string; default: the file name)."""


def validate(raw: dict, label: str) -> tuple[dict[str, dict], str | None]:
    """Check a parsed TOML document against :data:`SCHEMA`.

    Returns the sections with every key parsed (defaults filled in) and the ``name`` (None when
    absent). Raises :class:`~phev_ems.errors.InputError` naming the first problem.
    """
    for key, value in raw.items():
        if key in SCHEMA or key in TOP_LEVEL_KEYS:
            continue
        if isinstance(value, dict):
            raise InputError(
                f"{label}: unknown section [{key}]{did_you_mean(key, SCHEMA, '[{}]')}")
        raise InputError(f"{label}: unknown key '{key}'{did_you_mean(key, TOP_LEVEL_KEYS)}")
    name = raw.get("name")
    if name is not None and (not isinstance(name, str) or not name.strip()):
        raise InputError(f"{label}: name must be a non-empty string, got {_show(name)}")
    cfg = {sec: _section(raw, sec, keys, label) for sec, keys in SCHEMA.items()}
    _cross_checks(cfg, label)
    return cfg, name


def _section(raw: dict, sec: str, keys: dict, label: str) -> dict:
    section = raw.get(sec)
    if section is None:
        raise InputError(f"{label}: missing section [{sec}]")
    if not isinstance(section, dict):
        raise InputError(f"{label}: [{sec}] must be a section (a TOML table), got {_show(section)}")
    for key in section:
        if key not in keys:
            raise InputError(f"{label}: [{sec}] unknown key '{key}'{did_you_mean(key, keys)}")
    out = {}
    for key, spec in keys.items():
        if key in section:
            out[key] = spec.parse(section[key], f"{label}: [{sec}] {key}")
        elif spec.default is _REQUIRED:
            raise InputError(f"{label}: missing key [{sec}] {key}")
        else:
            out[key] = spec.default
    return out


def _cross_checks(cfg: dict, label: str) -> None:
    b, e = cfg["battery"], cfg["engine"]
    if b["soc_min"] >= b["soc_max"]:
        raise InputError(f"{label}: [battery] soc_min must be below soc_max "
                         f"(got {b['soc_min']:g} >= {b['soc_max']:g})")
    if e["min_engage_speed_rpm"] >= e["max_speed_rpm"]:
        raise InputError(f"{label}: [engine] min_engage_speed_rpm must be below max_speed_rpm "
                         f"(got {e['min_engage_speed_rpm']:g} >= {e['max_speed_rpm']:g})")
