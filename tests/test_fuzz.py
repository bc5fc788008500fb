"""Property-based fuzzing of the input loaders: random bytes, random text and random mutations of
the built-in files either load (to finite values only) or raise one InputError line, never
anything else."""

import io
import json
import math
import tomllib
from importlib import resources

import jax
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from scipy.io import savemat

from phev_ems import InputError, load_cycle, load_vehicle
from phev_ems.cycles import MAX_SPEED_KMH

DATA = resources.files("phev_ems") / "data"
CYCLES = {name: (DATA / "cycles" / name).read_bytes() for name in ("nedc.csv", "udds.csv")}
TOML = (DATA / "vehicles" / "byd_dmi.toml").read_text()
TOML_KEYS = [ln.split("=")[0].strip() for ln in TOML.splitlines()
             if "=" in ln and not ln.startswith("#")]
MAPS = ["maps/engine_advisor_prius_jpn_1nz_fuel.csv", "maps/engine_advisor_prius_jpn_1nz_wot.csv",
        "maps/motor_advisor_prius_jpn_mg2_eff.csv", "maps/motor_advisor_prius_jpn_mg2_maxtorque.csv",
        "maps/generator_advisor_prius_jpn_mg1_eff.csv",
        "maps/generator_advisor_prius_jpn_mg1_maxtorque.csv",
        "battery/lfp_cell_sony_us26650_ocv.csv", "battery/lfp_cell_sony_us26650_rint.csv"]
FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SLOW = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz")


def _loads_or_input_error(load):
    """The loaded object, or None after an InputError with a one-line message."""
    try:
        out = load()
    except InputError as exc:
        assert str(exc) and "\n" not in str(exc), str(exc)
        event("InputError")
        return None
    event("loaded")
    return out


def _check_cycle(cyc):
    if cyc is None:
        return
    for a in (cyc.time_s, cyc.speed_mps, cyc.grade_rad):
        assert a.size >= 2 and np.all(np.isfinite(a))
    assert np.all(np.diff(cyc.time_s) > 0)
    assert np.all(cyc.speed_mps >= 0) and cyc.max_speed_mps * 3.6 <= MAX_SPEED_KMH * (1 + 1e-12)
    assert np.all(np.abs(cyc.grade_rad) < math.pi / 4)
    assert math.isfinite(cyc.distance_m)


def _check_vehicle(veh):
    if veh is None:
        return
    for key, leaf in jax.tree_util.tree_flatten_with_path(veh)[0]:
        assert np.all(np.isfinite(np.asarray(leaf, float))), jax.tree_util.keystr(key)


# --------------------------------------------------------------------------- byte mutations

_EDIT = st.tuples(
    st.sampled_from(["flip", "delete", "insert", "token"]),
    st.floats(0, 1),  # position as a fraction of the file length
    st.binary(min_size=1, max_size=6),
    st.sampled_from([b",", b"\n", b"\r\n", b"nan", b"-", b"1e999", b"abc", b'"', b"\xe9", b"\x00",
                     b"\xef\xbb\xbf", b"0", b"9999", b",,", b" ", b"grade_pct"]),
)


def _mutate(data: bytes, edits) -> bytes:
    b = bytearray(data)
    for kind, where, blob, token in edits:
        i = int(where * len(b))
        if kind == "flip" and b:
            b[min(i, len(b) - 1)] = blob[0]
        elif kind == "delete":
            del b[i:i + len(blob) * 8]
        elif kind == "insert":
            b[i:i] = blob
        else:
            b[i:i] = token
    return bytes(b)


# --------------------------------------------------------------------------- cycles


@FAST
@given(st.binary(max_size=400))
def test_fuzz_cycle_random_bytes(workdir, data):
    p = workdir / "bytes.csv"
    p.write_bytes(data)
    _check_cycle(_loads_or_input_error(lambda: load_cycle(p)))


@FAST
@given(st.text(alphabet=st.sampled_from("0123456789.,-e\n time_speedkmhgradepctcycSMs"), max_size=300))
def test_fuzz_cycle_random_text(workdir, text):
    p = workdir / "text.csv"
    p.write_text("time_s,speed_kmh\n" + text if text[:1].isdigit() else text)
    _check_cycle(_loads_or_input_error(lambda: load_cycle(p)))


_NUMBER = st.one_of(st.floats(-10, 300), st.floats(allow_nan=True, allow_infinity=True),
                    st.integers(-5, 400))
_HEADERS = ["time_s,speed_kmh", "time_s,speed_mph", "time_s,speed_mps", "speed_kmh,time_s",
            "time_s,speed_kmh,grade_pct", "cycSecs,cycMps", "cycSecs,cycMps,cycGrade,cycRoadType"]


@st.composite
def cycle_csv(draw) -> str:
    """A cycle CSV that is often valid: a header, a (mostly) uniform time axis, random speeds."""
    header = draw(st.sampled_from(_HEADERS))
    n = draw(st.integers(0, 40))
    t0 = draw(st.floats(-100, 100))
    dt = draw(st.sampled_from([1, 1, 1, 0.5, 2, 0.1, 0, -1]))
    speeds = draw(st.lists(st.floats(0, 60), min_size=n, max_size=n))
    grades = draw(st.lists(st.floats(-0.3, 0.3), min_size=n, max_size=n))
    times = [t0 + k * dt for k in range(n)]
    if n and draw(st.booleans()):  # one odd sample: any number as time, speed or grade
        column = draw(st.sampled_from([times, speeds, grades]))
        column[draw(st.integers(0, n - 1))] = draw(_NUMBER)
    rows = []
    for t, v, g in zip(times, speeds, grades):
        cells = [repr(t), repr(v)][::-1 if header.startswith("speed") else 1]
        rows.append(",".join(cells + [repr(g)] * (header.count(",") - 1)))
    return "\n".join([header] + rows) + "\n"


@FAST
@given(cycle_csv())
def test_fuzz_cycle_generated_csv(workdir, text):
    p = workdir / "generated.csv"
    p.write_text(text)
    _check_cycle(_loads_or_input_error(lambda: load_cycle(p)))


@settings(max_examples=100, deadline=None)
@given(st.sampled_from(sorted(CYCLES)), st.lists(_EDIT, min_size=1, max_size=2))
def test_fuzz_cycle_mutated_builtin(workdir, name, edits):
    p = workdir / "mutated.csv"
    p.write_bytes(_mutate(CYCLES[name], edits))
    _check_cycle(_loads_or_input_error(lambda: load_cycle(p)))


def _mat_bytes(variables: dict, compress: bool) -> bytes:
    buf = io.BytesIO()
    savemat(buf, variables, do_compression=compress)
    return buf.getvalue()


_T = np.arange(40.0)
MATS = [_mat_bytes({"cyc_mph": np.c_[_T, 20 * np.abs(np.sin(_T / 7))]}, False),
        _mat_bytes({"t": _T, "v": np.abs(np.cos(_T / 5)), "note": "x"}, True)]


@FAST
@given(st.sampled_from([0, 1]), st.lists(_EDIT, min_size=1, max_size=3))
def test_fuzz_cycle_mutated_mat(workdir, which, edits):
    p = workdir / "mutated.mat"
    p.write_bytes(_mutate(MATS[which], edits))
    _check_cycle(_loads_or_input_error(lambda: load_cycle(p)))


# --------------------------------------------------------------------------- vehicles

_TOML_VALUE = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(
        lambda x: "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf") if math.isinf(x) else repr(x)),
    st.integers(min_value=-10**30, max_value=10**30).map(str),
    st.text(max_size=20).map(json.dumps),
    st.sampled_from(["true", "[]", "{}", "0", "1", "0.5", '"maps/engine_advisor_prius_jpn_1nz_wot.csv"',
                     '"battery/lfp_cell_sony_us26650_rint.csv"', '"nope.csv"', '""']),
)
_NEAR_ONE = st.tuples(st.just("scale"), st.sampled_from(TOML_KEYS), st.floats(0.5, 2))
_TOML_EDIT = st.one_of(
    _NEAR_ONE, _NEAR_ONE, _NEAR_ONE, _NEAR_ONE,
    st.tuples(st.just("value"), st.sampled_from(TOML_KEYS), _TOML_VALUE),
    st.tuples(st.just("scale"), st.sampled_from(TOML_KEYS), st.floats(1e-3, 1e3)),
    st.tuples(st.just("rename"), st.sampled_from(TOML_KEYS), st.text("abcdefghijklmnopqrstuvwxyz_",
                                                                     min_size=1, max_size=12)),
    st.tuples(st.just("drop"), st.sampled_from(TOML_KEYS), st.none()),
)


def _edit_toml(text: str, edits) -> str:
    lines = text.splitlines()
    for kind, key, arg in edits:
        i = next((k for k, ln in enumerate(lines) if ln.split("=")[0].strip() == key), None)
        if i is None:
            continue
        old = lines[i].split("=", 1)[1].split("#")[0].strip()
        if kind == "value":
            lines[i] = f"{key} = {arg}"
        elif kind == "scale":
            try:
                lines[i] = f"{key} = {float(old) * arg!r}"
            except ValueError:
                pass
        elif kind == "rename":
            lines[i] = f"{arg} = {old}"
        else:
            del lines[i]
    return "\n".join(lines) + "\n"


@SLOW
@given(st.lists(_TOML_EDIT, min_size=1, max_size=2))
def test_fuzz_vehicle_mutated_builtin_toml(workdir, edits):
    p = workdir / "car.toml"
    p.write_text(_edit_toml(TOML, edits))
    _check_vehicle(_loads_or_input_error(lambda: load_vehicle(p)))


@FAST
@given(st.one_of(st.binary(max_size=300), st.text(max_size=300).map(str.encode),
                 st.lists(_EDIT, min_size=1, max_size=3).map(lambda e: _mutate(TOML.encode(), e))))
def test_fuzz_vehicle_random_bytes_and_text(workdir, data):
    p = workdir / "random.toml"
    p.write_bytes(data)
    _check_vehicle(_loads_or_input_error(lambda: load_vehicle(p)))


_CELL_EDIT = st.tuples(st.floats(0, 1), st.integers(0, 5), st.one_of(
    st.floats(0.8, 1.2), st.floats(-2, 2), st.sampled_from([0.0, math.nan, math.inf, 1e300])))


def _edit_cells(data: bytes, edits) -> bytes:
    """Multiply (or replace, for a non-finite factor) cells of a CSV's data rows."""
    lines = data.decode().splitlines()
    for where, col, factor in edits:
        i = 1 + int(where * (len(lines) - 2))
        cells = lines[i].split(",")
        c = col % len(cells)
        cells[c] = repr(float(cells[c]) * factor) if math.isfinite(factor) else repr(factor)
        lines[i] = ",".join(cells)
    return ("\n".join(lines) + "\n").encode()


@SLOW
@given(st.sampled_from(MAPS), st.one_of(
    st.lists(_EDIT, min_size=1, max_size=2).map(lambda e: (_mutate, e)),
    st.lists(_CELL_EDIT, min_size=1, max_size=2).map(lambda e: (_edit_cells, e))))
def test_fuzz_vehicle_mutated_map_csv(workdir, rel, mutation):
    d = workdir / "maps_case"
    target = d / rel
    target.parent.mkdir(parents=True, exist_ok=True)
    (d / "car.toml").write_text(TOML)
    mutate, edits = mutation
    target.write_bytes(mutate((DATA / rel).read_bytes(), edits))
    try:
        _check_vehicle(_loads_or_input_error(lambda: load_vehicle(d / "car.toml")))
    finally:
        target.unlink()


def test_fuzz_helpers_can_detect_failures():
    # The checks are not vacuous: an unmutated file loads and passes them; a non-finite or
    # non-InputError result fails them.
    _check_vehicle(load_vehicle())
    _check_cycle(load_cycle("udds"))
    assert tomllib.loads(_edit_toml(TOML, [])) == tomllib.loads(TOML)
    with pytest.raises(KeyError):
        _loads_or_input_error(lambda: {}["x"])
    cyc = load_cycle("udds")
    cyc.speed_mps[3] = np.nan  # a fresh array per load: no shared state is changed
    with pytest.raises(AssertionError):
        _check_cycle(cyc)
