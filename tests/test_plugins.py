"""The strategy plug-in API, the package's Gymnasium registration and its Matplotlib manners."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

import phev_ems
from phev_ems.cli import main
from phev_ems.strategies import registry

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "plugin_strategy.py"


def _simulate_json(strategy: str, capsys, *extra) -> dict:
    code = main(["simulate", "--strategy", strategy, "--cycle", "nedc", "--soc0", "0.5", "--json",
                 *extra])
    out = capsys.readouterr()
    assert code == 0, out.err
    return json.loads(out.out)


def _readme_example() -> str:
    text = (ROOT / "README.md").read_text()
    section = text.split("## Your own strategy", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_readme_example_runs_from_the_cli(tmp_path, capsys):
    path = tmp_path / "my_strategy.py"
    path.write_text(_readme_example())
    s = _simulate_json(f"{path}:SeriesAbove", capsys)
    assert s["strategy"] == "series-above"
    assert s["shortfall_s"] == 0 and 0 < s["cost_cny"] < 10
    assert s["engine_on_pct"] > 0          # the threshold is crossed on NEDC's motorway part
    # Registered by the decorator: now also a name.
    assert phev_ems.get_strategy("series-above").threshold_w == 30_000.0


def test_plugin_subclass_of_a_builtin_gives_the_builtin_result(capsys):
    mine = _simulate_json(f"{EXAMPLE}:MyCDCS", capsys)
    ref = _simulate_json("cdcs", capsys)
    assert mine["strategy"] == "my-cdcs"
    for key in ("cost_cny", "fuel_l", "soc_end", "engine_starts", "clutch_engaged_pct"):
        assert mine[key] == ref[key], key
    by_module = _simulate_json("phev_ems.strategies.cdcs:CDCS", capsys)
    assert by_module["cost_cny"] == ref["cost_cny"]


def test_plugin_factory_and_instance(tmp_path):
    tuned = registry.load_strategy(f"{EXAMPLE}:tuned_cdcs")
    assert tuned.switch_speed_mps == pytest.approx(50 / 3.6)
    (tmp_path / "inst.py").write_text("import phev_ems\nSLOW = phev_ems.EVOnly(soc_floor=0.4)\n")
    assert registry.load_strategy(f"{tmp_path / 'inst.py'}:SLOW").soc_floor == 0.4


@pytest.mark.parametrize("body, ref, message", [
    (None, "missing.py:X", "not found"),
    ("x = 1\n", "{f}:Nope", "has no 'Nope'"),
    ("x = 1\n", "{f}:x", "not a phev_ems.Strategy"),
    ("raise RuntimeError('boom')\n", "{f}:X", "RuntimeError: boom"),
    ("def f():\n    return 3\n", "{f}:f", "not a phev_ems.Strategy"),
    (None, "no_such_module_xyz:NAME", "cannot import"),
    (None, "{f}:", "must be FILE.py:NAME"),
])
def test_bad_plugins_are_one_line_errors(tmp_path, capsys, body, ref, message):
    f = tmp_path / "user.py"
    if body is not None:
        f.write_text(body)
    code = main(["simulate", "--strategy", ref.format(f=f), "--cycle", "nedc"])
    err = capsys.readouterr().err
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err


def test_register_strategy_names_and_reserved_names():
    @phev_ems.register_strategy
    class HoldEV(phev_ems.Strategy):
        def act(self, veh, state, obs):
            return state, phev_ems.Action(0.0 * obs.soc, 0.0 * obs.soc)

    assert isinstance(phev_ems.get_strategy("hold-ev"), HoldEV)
    with pytest.raises(phev_ems.InputError, match="reserved"):
        @phev_ems.register_strategy("dp")
        class Fake(phev_ems.Strategy):
            def act(self, veh, state, obs):
                raise NotImplementedError
    with pytest.raises(phev_ems.InputError, match="did you mean 'cdcs'"):
        phev_ems.get_strategy("cdsc")


def _fresh_python(code: str, **env) -> subprocess.CompletedProcess:
    import os

    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**os.environ, **env}, timeout=300)


def test_import_phev_ems_registers_the_gymnasium_env():
    r = _fresh_python("import gymnasium, phev_ems, sys\n"
                      "assert 'phev_ems.rl' not in sys.modules\n"
                      "env = gymnasium.make('phev_ems/DMi-v0', cycle='nedc', repeat=1)\n"
                      "obs, info = env.reset(seed=0)\n"
                      "print(env.observation_space.shape, obs.shape)")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "(3,) (3,)"


def test_library_leaves_the_matplotlib_backend_alone(tmp_path):
    r = _fresh_python("import matplotlib, phev_ems, phev_ems.plots, phev_ems.report.figures\n"
                      "import phev_ems.rl.curves, phev_ems.report.compare\n"
                      "veh = phev_ems.load_vehicle(); cyc = phev_ems.load_cycle('nedc')\n"
                      f"phev_ems.simulate(veh, cyc, 'cdcs', 0.5).write(r'{tmp_path}')\n"
                      "print(matplotlib.get_backend())", MPLBACKEND="svg")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().lower() == "svg"
    assert (tmp_path / "speed_soc.png").stat().st_size > 10_000
