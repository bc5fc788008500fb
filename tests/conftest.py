"""Shared fixtures: the built-in vehicle, cached simulation runs and independent reference curves.

The reference curves are rebuilt here from the packaged source CSVs with plain numpy, following the
scaling documented in docs/model.md, so that the limit checks do not trust the vehicle's own tables.
"""

from __future__ import annotations

import math
import os
from importlib import resources

import numpy as np
import pytest

import phev_ems

FILE_SECONDS = {
    "test_rl.py": 300, "test_sweep.py": 225, "test_hamiltonian.py": 120, "test_rl_training.py": 90,
    "test_dp_rivals.py": 85,
    "test_dp.py": 70, "test_ecms.py": 55, "test_compare.py": 50, "test_safety.py": 50,
    "test_range_observation.py": 35, "test_causal_shaping.py": 33,
    "test_simulate.py": 32, "test_noisy_driving.py": 28, "test_plugins.py": 28,
    "test_teacher.py": 25,
}
"""About how long each of the slow test files takes (seconds, summed over its tests, on 2
cores with 2 workers, measured with ``--durations=0`` in stop 33; test_ecms.py alone in stop 34,
with its tests at a 0.1 s step; test_hamiltonian.py in stop 35; test_range_observation.py and
test_safety.py's pool tests in stop 37; test_causal_shaping.py in stop 38; the others take under
15 s)."""


def pytest_configure(config):
    """With pytest-xdist's ``--dist loadfile``, hand out the files longest first (below), not
    by their number of tests (xdist's default): the two workers then end close together."""
    if hasattr(config.option, "loadscopereorder"):
        config.option.loadscopereorder = False


def pytest_collection_modifyitems(config, items):
    """The slow files first, longest first (:data:`FILE_SECONDS`); the tests of a file stay in
    their order."""
    items.sort(key=lambda item: -FILE_SECONDS.get(item.path.name, 0))


@pytest.fixture(scope="session", autouse=True)
def _compile_cache(tmp_path_factory):
    """One persistent compilation cache for the whole test session, never the user's ~/.cache:
    the xdist workers and every process they spawn (the CLI, sweep and compare workers, the
    killed-and-resumed runs) load the programs another process compiled (a training chunk,
    DP's passes) instead of compiling them again. test_sweep.py gives its workers one of their
    own where a test is about the cache."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent          # shared by the workers of this run
    cache = root / "jax_cache"
    cache.mkdir(exist_ok=True)
    mp = pytest.MonkeyPatch()
    mp.setenv("PHEV_EMS_JAX_CACHE", str(cache))
    from phev_ems.runner import enable_compile_cache

    enable_compile_cache()
    yield
    mp.undo()


TINY_TRAIN = dict(cycle="nedc", repeat=1, chunk_steps=1180, n_envs=1, learning_starts=256,
                  buffer_size=10_000, epsilon_decay_steps=1000, teacher_weight=0.0)
"""The tiny training of the tests of training machinery (not of learning): the training of
``phev-ems compare --quick`` (``report.compare.train_config``, checked by
tests/test_compare.py). One environment and no DP teacher: its chunk compiles in ~19 s, against
~34 s with 4 environments and ~80 s with the teacher as well (test_rl.py trains 4 environments,
test_rl_training.py and test_teacher.py the teacher). Neither the seed nor the number of steps
is compiled in, so the tests that train it (test_safety, test_sweep, the quick compare) share
one compiled chunk through the session's compilation cache."""

RPM = 2.0 * math.pi / 60.0
DATA = resources.files("phev_ems") / "data"

# Built-in vehicle parameters as written in byd_dmi.toml (paper Table 1 and stated assumptions).
MASS = 1500.0
CD = 0.28
AREA = 2.36
R_WHEEL = 0.3382
F_ROLL = 0.012
RHO = 1.2
G = 9.81
I_MOTOR = 10.126
I_ENGINE = 2.8
I_GEN = 2.07
ETA_T = 0.96
ETA_EG = 0.98
LHV = 42.6e6
FUEL_DENSITY = 0.745
Q_C = 26.0 * 3600.0
AUX_W = 300.0
I_DIS_MAX = 300.0
I_CHG_MAX = 200.0
SOC_MIN = 0.3
SOC_MAX = 0.9
ENGINE_MAX_TORQUE = 120.0
ENGINE_MAX_SPEED = 6000.0 * RPM
ENGINE_MIN_ENGAGE = 1200.0 * RPM
MOTOR_MAX_SPEED = 16000.0 * RPM
GEN_MAX_SPEED = 13000.0 * RPM
FUEL_PRICE = 7.6
ELEC_PRICE = 1.0
ETA_B = 0.95
ETA_CHR = 0.90


def _csv(rel: str):
    with (DATA / rel).open() as f:
        return np.genfromtxt(f, delimiter=",", names=True)


class Reference:
    """Component limits and the engine efficiency, computed from the packaged CSVs directly."""

    def __init__(self):
        wot = _csv("maps/engine_advisor_prius_jpn_1nz_wot.csv")
        fuel = _csv("maps/engine_advisor_prius_jpn_1nz_fuel.csv")
        src_speed = np.unique(fuel["speed_rpm"])
        src_torque = np.unique(fuel["torque_nm"])
        self.engine_speed_scale = 6000.0 / src_speed.max()
        self.engine_torque_scale = ENGINE_MAX_TORQUE / wot["max_torque_nm"].max()
        self._wot_w = wot["speed_rpm"] * self.engine_speed_scale * RPM
        self._wot_t = wot["max_torque_nm"] * self.engine_torque_scale

        # Engine efficiency: hold the last in-WOT value above WOT, scale to the 0.43 peak, add a
        # zero-efficiency column at 0 N m, interpolate bilinearly, hold outside the speed range.
        eff = np.full((src_speed.size, src_torque.size), np.nan)
        within = np.zeros_like(eff)
        i = np.searchsorted(src_speed, fuel["speed_rpm"])
        j = np.searchsorted(src_torque, fuel["torque_nm"])
        eff[i, j] = fuel["efficiency"]
        within[i, j] = fuel["within_wot"]
        for row in range(eff.shape[0]):
            ok = np.flatnonzero(within[row] > 0.5)
            eff[row, ok[-1] + 1:] = eff[row, ok[-1]]
        eff = eff * (0.43 / eff[within > 0.5].max())
        from scipy.interpolate import RegularGridInterpolator

        self._eta_speed = src_speed * self.engine_speed_scale * RPM
        self._eta_torque = np.concatenate([[0.0], src_torque * self.engine_torque_scale])
        self._eta = RegularGridInterpolator(
            (self._eta_speed, self._eta_torque),
            np.concatenate([np.zeros((eff.shape[0], 1)), eff], axis=1))

        mot = _csv("maps/motor_advisor_prius_jpn_mg2_maxtorque.csv")
        t_scale = 325.0 / mot["max_torque_nm"].max()
        p_src = np.max(mot["max_torque_nm"] * mot["speed_rpm"] * RPM)
        w_scale = 145000.0 / (p_src * t_scale)
        self._mot_w = mot["speed_rpm"] * w_scale * RPM
        self._mot_t = np.minimum(mot["max_torque_nm"] * t_scale, 325.0)

        gen = _csv("maps/generator_advisor_prius_jpn_mg1_maxtorque.csv")
        keep = gen["speed_rpm"] >= 0
        self._gen_w = gen["speed_rpm"][keep] * (13000.0 / gen["speed_rpm"].max()) * RPM
        self._gen_t = np.minimum(gen["max_torque_nm"][keep] * (110.0 / gen["max_torque_nm"].max()),
                                 110.0)

        # Machine efficiencies (incl. inverter): scaled like the envelopes, edges held, clipped
        # to [0.5, 0.99]; the generator uses its generating quadrant only.
        self._mot_eta = self._machine("maps/motor_advisor_prius_jpn_mg2_eff.csv", w_scale,
                                      t_scale, signed=True)
        self._gen_eta = self._machine("maps/generator_advisor_prius_jpn_mg1_eff.csv",
                                      13000.0 / gen["speed_rpm"].max(),
                                      110.0 / gen["max_torque_nm"].max(), signed=False)

        ocv = _csv("battery/lfp_cell_sony_us26650_ocv.csv")
        self._ocv_soc, self._ocv_v = ocv["soc"], ocv["ocv_v"] * 100.0
        r = _csv("battery/lfp_cell_sony_us26650_rint.csv")
        sel = r["temp_k"] == 298.15
        scale = 0.15 / np.interp(0.5, r["soc"][sel], r["r_discharge_ohm"][sel])
        self._r_soc = r["soc"][sel]
        self._r_dis = r["r_discharge_ohm"][sel] * scale
        self._r_chg = r["r_charge_ohm"][sel] * scale

    @staticmethod
    def _machine(rel, w_scale, t_scale, signed):
        from scipy.interpolate import RegularGridInterpolator

        m = _csv(rel)
        keep = (np.ones(m.size, bool) if signed
                else (m["speed_rpm"] >= 0) & (m["torque_nm"] > 0))
        s = np.unique(m["speed_rpm"][keep])
        t = np.unique(m["torque_nm"][keep])
        z = np.full((s.size, t.size), np.nan)
        z[np.searchsorted(s, m["speed_rpm"][keep]),
          np.searchsorted(t, m["torque_nm"][keep])] = m["eff_with_inverter"][keep]
        w_grid, t_grid = s * w_scale * RPM, t * t_scale
        f = RegularGridInterpolator((w_grid, t_grid), z)

        def eta(w, q):
            w = np.clip(np.asarray(w, float), w_grid[0], w_grid[-1])
            q = np.clip(np.asarray(q, float), t_grid[0], t_grid[-1])
            return np.clip(f(np.stack([w, q], axis=-1)), 0.5, 0.99)

        return eta

    def motor_efficiency(self, w, t):
        return self._mot_eta(w, t)

    def generator_efficiency(self, w, t):
        return self._gen_eta(w, t)

    def wot_nm(self, w):
        """Engine wide-open-throttle torque [N m] at speed w [rad/s] (held below the map)."""
        return np.interp(w, self._wot_w, self._wot_t)

    def engine_efficiency(self, w, t):
        w = np.clip(np.asarray(w, float), self._eta_speed[0], self._eta_speed[-1])
        t = np.clip(np.asarray(t, float), 0.0, self._eta_torque[-1])
        return self._eta(np.stack([w, t], axis=-1))

    def motor_envelope_nm(self, w):
        w = np.asarray(w, float)
        return np.where(w <= MOTOR_MAX_SPEED * (1 + 1e-6), np.interp(w, self._mot_w, self._mot_t), 0.0)

    def generator_envelope_nm(self, w):
        w = np.asarray(w, float)
        return np.where(w <= GEN_MAX_SPEED * (1 + 1e-6), np.interp(w, self._gen_w, self._gen_t), 0.0)

    def ocv_v(self, soc):
        return np.interp(soc, self._ocv_soc, self._ocv_v)

    def resistance_ohm(self, soc, power_w):
        return np.where(np.asarray(power_w) >= 0, np.interp(soc, self._r_soc, self._r_dis),
                        np.interp(soc, self._r_soc, self._r_chg))


@pytest.fixture(scope="session")
def ref() -> Reference:
    return Reference()


@pytest.fixture(scope="session")
def veh():
    return phev_ems.load_vehicle()


@pytest.fixture(scope="session")
def wltc3():
    return phev_ems.load_cycle("wltc", repeat=3)


@pytest.fixture(scope="session")
def run(veh, wltc3):
    """``run(strategy, soc0)``: a cached simulation on 3 x WLTC (one compile per strategy type)."""
    cache = {}

    def _run(strategy: str, soc0: float):
        key = (strategy, soc0)
        if key not in cache:
            cache[key] = phev_ems.simulate(veh, wltc3, strategy, soc0)
        return cache[key]

    return _run


def check_limits(ref: Reference, d: dict, where: str = ""):
    """Assert that no operating limit is exceeded on any step of ``d`` (trajectory-style names).

    Tolerances: 1e-3 N m on the vehicle's own resampled curves would be too strict against the
    independent source curves (different interpolation knots), so 0.5 N m is used for envelopes
    rebuilt from the CSVs, 1e-3 N m for the hard ratings.
    """
    te = np.asarray(d["engine_torque_nm"], float)
    we = np.asarray(d["engine_speed_rad_per_s"], float)
    kc = np.asarray(d["clutch"], float)
    on = te > 0
    assert np.all(te >= 0.0), f"{where}: negative engine torque"
    assert np.all(te <= ENGINE_MAX_TORQUE + 1e-3), f"{where}: engine torque above 120 N m"
    bad = on & (te > ref.wot_nm(we) + 0.5)
    assert not bad.any(), f"{where}: engine torque above WOT at {np.flatnonzero(bad)[:5]}"
    bad = on & (we > ENGINE_MAX_SPEED * (1 + 1e-5))
    assert not bad.any(), f"{where}: engine on above its max speed at {np.flatnonzero(bad)[:5]}"
    bad = on & (kc > 0.5) & (we < ENGINE_MIN_ENGAGE * (1 - 1e-5))
    assert not bad.any(), f"{where}: engine on and clutched below 1200 rpm"

    tm = np.asarray(d["motor_torque_nm"], float)
    wm = np.asarray(d["motor_speed_rad_per_s"], float)
    env = ref.motor_envelope_nm(wm)
    bad = np.abs(tm) > env + 0.5
    assert not bad.any(), f"{where}: motor torque beyond its envelope at {np.flatnonzero(bad)[:5]}"
    bad = (np.abs(tm) > 1e-3) & (wm > MOTOR_MAX_SPEED * (1 + 1e-5))
    assert not bad.any(), f"{where}: motor torque above its max speed"

    tg = np.asarray(d["generator_torque_nm"], float)
    wg = np.asarray(d["generator_speed_rad_per_s"], float)
    assert np.all(tg >= 0.0), f"{where}: negative generator torque"
    bad = tg > ref.generator_envelope_nm(wg) + 0.5
    assert not bad.any(), f"{where}: generator torque beyond its envelope at {np.flatnonzero(bad)[:5]}"
    assert np.all(np.asarray(d["generator_power_w"]) >= -1e-3), f"{where}: generator consumes power"

    assert np.all(np.asarray(d["brake_torque_nm"]) >= -1e-3), f"{where}: negative brake torque"
    assert np.all(np.asarray(d["shortfall_nm"]) >= 0.0), f"{where}: negative shortfall"

    for k in ("battery_power_w", "current_a", "ocv_v", "soc_next", "fuel_rate_g_per_s"):
        assert np.all(np.isfinite(np.asarray(d[k], float))), f"{where}: {k} not finite"
    assert np.all(np.asarray(d["fuel_rate_g_per_s"]) >= 0.0)
    assert np.all(np.asarray(d["fuel_rate_g_per_s"])[~on] == 0.0), f"{where}: fuel with engine off"

    feas = np.asarray(d["feasible"], bool)
    cur = np.asarray(d["current_a"], float)
    bad = feas & ((cur > I_DIS_MAX * (1 + 1e-6)) | (cur < -I_CHG_MAX * (1 + 1e-6)))
    assert not bad.any(), f"{where}: feasible step with current beyond limits"
    bad = feas & (np.asarray(d["soc_next"], float) < SOC_MIN - 1e-6)
    assert not bad.any(), f"{where}: feasible step ending below soc_min"
    bad = feas & (np.asarray(d["shortfall_nm"], float) > 1e-3)
    assert not bad.any(), f"{where}: feasible step with a shortfall"


@pytest.fixture(scope="session")
def limits(ref):
    """The limit checker bound to the reference curves: ``limits(d, where)``."""
    return lambda d, where="": check_limits(ref, d, where)


def write_csv(path, header: str, rows) -> str:
    lines = [header] + [",".join(str(x) for x in r) for r in rows]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


def generated_cycle(seed: int, n: int = 900):
    """A random trip of n + 1 samples within the car's reach: accelerations up to +-1.5 m/s^2,
    stops, up to 110 km/h (:func:`phev_ems.cycles.noisy_trip`)."""
    return phev_ems.cycles.noisy_trip(seed, n, name=f"gen{seed}")


def bursty_cycle():
    """Standstill, 0 -> 90 km/h in 15 s (~70 kW at the wheel), a 10-minute cruise at 60 km/h
    that an EV-only policy drives on the battery down to its floor, then 60 -> 100 km/h in 10 s
    (~68 kW): the second burst asks for more than the engine-generator gives alone (~53 kW)."""
    v = np.concatenate([np.zeros(5), np.linspace(0, 90, 16)[1:], np.full(20, 90.0),
                        np.linspace(90, 60, 11)[1:], np.full(600, 60.0),
                        np.linspace(60, 100, 11)[1:], np.full(10, 100.0),
                        np.linspace(100, 0, 21)[1:], np.zeros(5)])
    return phev_ems.cycles.cycle_from_arrays("bursty", np.arange(v.size, dtype=float), v)


def load_example(name: str):
    """The module of ``examples/NAME.py`` (the examples are scripts, not a package)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
