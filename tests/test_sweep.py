"""`phev-ems sweep`: spec parsing, generic config overrides, the process and Ray backends (same
costs), --resume, interruption, and the shipped reproduction spec. Tiny budgets throughout."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_TRAIN

from phev_ems.cli import main
from phev_ems.errors import InputError
from phev_ems.overrides import apply_overrides, get_value
from phev_ems.rl.pdqn_td3 import Config
from phev_ems.sweep import load_spec, run_sweep, write_reproduction

ROOT = Path(__file__).resolve().parents[1]
TINY = """
[sweep]
seeds = [0, 1]
eval = ["1xnedc"]
eval_soc0 = [0.8, 0.3]
cycle = "nedc"
repeat = 1
steps = 1180
chunk_steps = 590
n_envs = 1
learning_starts = 256
buffer_size = 5000
epsilon_decay_steps = 1000
dp_soc_points = 31
dp_torque_points = 31

[[variant]]
name = "base"

[[variant]]
name = "longer"
extends = "base"
steps = 1770
"""
# The variants differ only outside the compiled training chunk (its number of chunks), so every
# worker compiles it once (the persistent cache below); a gamma would compile it twice.
V2 = "steps = 1770"
RUN = (TINY.replace("steps = 1180\nchunk_steps = 590\n", "steps = 2360\nchunk_steps = 1180\n")
       .replace("buffer_size = 5000\n", "buffer_size = 10000\nteacher_weight = 0.0\n")
       .replace(V2, "steps = 3540"))
"""The spec of the tests that run sweeps: TINY's with conftest.TINY_TRAIN as its training
(checked below), whose compiled chunk the session's other trainings share."""


def _spec(tmp_path, text=TINY, name="tiny.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.fixture(scope="module", autouse=True)
def jax_cache():
    """The session's persistent JAX compilation cache (conftest), for the Ray workers as well
    (JAX reads its own variables at import): a fresh worker loads what the session compiled (the
    training chunk of TINY_TRAIN, DP and the runs of 1xNEDC) instead of compiling it again;
    numbers are unchanged. The tests about the cache itself give theirs one of its own."""
    cache = os.environ["PHEV_EMS_JAX_CACHE"]
    env = dict(PHEV_EMS_JAX_CACHE=cache,          # process workers (runner.enable_compile_cache)
               JAX_COMPILATION_CACHE_DIR=cache,   # Ray workers (JAX reads it at import)
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0",
               JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES="0")
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    yield
    for k, v in old.items():
        os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)


# --------------------------------------------------------------------------- spec


def test_good_spec(tmp_path):
    spec = load_spec(_spec(tmp_path))
    assert [v.name for v in spec.variants] == ["base", "longer"]
    assert len(spec.trials()) == 4
    base, g = (v.config for v in spec.variants)
    assert base == apply_overrides(Config(), dict(
        cycle="nedc", repeat=1, total_steps=1180, chunk_steps=590, n_envs=1, learning_starts=256,
        buffer_size=5000, epsilon_decay_steps=1000))
    assert g == replace(base, total_steps=1770) and spec.variants[1].changes == {"steps": 1770}
    assert [k for k, *_ in spec.cases()] == ["1xnedc@0.8", "1xnedc@0.3"]
    assert dict(spec.dp) == {"soc_points": 31, "torque_points": 31}
    # --set overrides [sweep] keys and every variant, after the variants' own keys
    s2 = load_spec(_spec(tmp_path), {"seeds": [3], "gamma": 0.7, "steps": 590})
    assert s2.seeds == (3,) and {get_value(v.config, "gamma") for v in s2.variants} == {0.7}
    assert {v.config.total_steps for v in s2.variants} == {590}
    tau = get_value(load_spec(_spec(tmp_path, TINY + "tau = 1\n")).variants[1].config, "tau")
    assert tau == 1.0 and isinstance(tau, float)   # an int is accepted for a float field
    run = load_spec(_spec(tmp_path, RUN, "run.toml")).variants
    assert [v.config for v in run] == [apply_overrides(Config(), dict(TINY_TRAIN, total_steps=n))
                                       for n in (2360, 3540)]


@pytest.mark.parametrize("edit, message", [
    ((V2, V2 + "\ngama = 0.9"), "unknown key 'gama' in variant 'longer'; did you mean 'gamma'?"),
    ((V2, V2 + '\ngamma = "high"'), "'gamma' in variant 'longer' must be float"),
    (("steps = 1180", "steps = 1180.5"), "'total_steps' in [sweep] must be int"),
    ((V2, V2 + "\nbound = 3"), "'bound' in variant 'longer' must be str"),
    ((V2, V2 + '\nbound = "sigmoid"'), "variant 'longer': unknown bound 'sigmoid'"),
    ((V2, V2 + "\naction_modes = true"), "must be int"),
    (("seeds = [0, 1]", "seeds = [0, 0]"), "seeds must be a list of distinct integers"),
    (("seeds = [0, 1]", ""), "[sweep] needs seeds"),
    (('eval = ["1xnedc"]', 'eval = ["1xnowhere"]'), "nowhere"),
    (("eval_soc0 = [0.8, 0.3]", "eval_soc0 = [1.5]"), "1.5"),
    (('extends = "base"', 'extends = "nope"'), "extends 'nope', which is not an earlier variant"),
    (('name = "longer"', 'name = "base"'), "variant name 'base' is used twice"),
    (('name = "longer"', 'name = "a/b"'), "needs a name"),
    (("[[variant]]", "[other]\n[[variant]]"), "unknown table(s) other"),
    (("[sweep]", "[sweeep]"), "missing the [sweep] table"),
    (("[sweep]\n", ""), "missing the [sweep] table"),
    (("[[variant]]", "[[variant]"), "not valid TOML"),
])
def test_bad_spec_is_one_clear_error(tmp_path, edit, message):
    text = TINY.replace(*edit, 1)
    with pytest.raises(InputError) as exc:
        load_spec(_spec(tmp_path, text))
    assert message in str(exc.value) and "\n" not in str(exc.value)


def test_no_variants_and_cli_exit_status(tmp_path, capsys):
    text = TINY.split("[[variant]]")[0]
    with pytest.raises(InputError, match=r"at least one \[\[variant\]\]"):
        load_spec(_spec(tmp_path, text))
    bad = _spec(tmp_path, TINY + "gama = 0.9\n", "bad.toml")
    assert main(["sweep", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "did you mean 'gamma'" in err
    assert not (tmp_path / "o").exists()


@dataclass(frozen=True)
class _Env:
    soc0_low: float = 0.3
    reward_scale: float = 10.0


@dataclass(frozen=True)
class _Net:
    hidden: int = 64


@dataclass(frozen=True)
class _Algo:
    gamma: float = 0.5
    reward_scale: float = 1.0
    env: _Env = field(default_factory=_Env)
    actor: _Net = field(default_factory=_Net)
    critic: _Net = field(default_factory=_Net)


def test_overrides_recurse_into_nested_dataclasses():
    """The training config may be split into algorithm and nested environment settings: a key
    works wherever its field lives (a top-level field first); a dotted path picks one of two
    equal names."""
    c = apply_overrides(_Algo(), {"soc0_low": 0.8, "gamma": 1, "env.reward_scale": 2.0,
                                  "reward_scale": 3.0, "critic.hidden": 32})
    assert c == _Algo(gamma=1.0, reward_scale=3.0, env=_Env(soc0_low=0.8, reward_scale=2.0),
                      critic=_Net(32))
    with pytest.raises(InputError, match="ambiguous key 'hidden'.*actor.hidden, critic.hidden"):
        apply_overrides(_Algo(), {"hidden": 32})
    with pytest.raises(InputError, match="'env.soc0_low' must be float"):
        apply_overrides(_Algo(), {"env.soc0_low": "low"})
    with pytest.raises(InputError, match="did you mean 'soc0_low'"):
        apply_overrides(_Algo(), {"soc_low": 0.8})


def test_reproduction_spec_chain():
    """The shipped study: the paper's agent first, one departure per row, ending at today's
    training defaults (if this fails after a change of Config's defaults, update the spec)."""
    spec = load_spec(ROOT / "sweeps" / "paper_reproduction.toml")
    v = {x.name: x for x in spec.variants}
    keys = ("action_modes", "bound", "equivalence_factor", "gamma", "exploration_noise",
            "total_steps", "soc0_low", "soc0_high")
    assert tuple(get_value(v["paper"].config, k) for k in keys) == (
        2, "tanh", 1.0, 0.99, 0.02, 172_800, 0.3, 0.8)
    assert v["defaults"].config == Config(), "the chain must end at today's defaults"
    assert v["fixed-soc0"].config == apply_overrides(
        v["trip-starts"].config, dict(soc0_low=0.8, soc0_high=0.8))
    assert v["trip-starts"].config == apply_overrides(
        Config(), dict(shaping="none", reward_scale=10.0, trip_ends=1, charge_band=0.0,
                       teacher_weight=0.0, updates_per_step=2, actor_lr=1e-4, critic_lr=1e-3,
                       policy_critic="first", critic_hidden=64, batch_size=128))
    # One departure per row, each on the row above, but for the side branch measured and not
    # kept (a row nothing extends), which the next row skips.
    names = [x.name for x in spec.variants]
    side = {"actor-grad-own", "fixed-soc0"}
    for i, cur in enumerate(spec.variants[1:], 1):
        above = [n for n in names[:i] if n not in side]
        assert cur.extends == above[-1] and len(cur.changes) <= 2, cur.name
    assert side <= set(names) and all(x.extends not in side for x in spec.variants)
    assert spec.seeds == (0, 1, 2, 3, 4) and spec.eval_soc0 == (0.8, 0.3)
    assert spec.eval_cycles == (("wltc", 3),)


def test_paper_observation_spec_is_the_defaults_but_the_observation():
    """docs/results/heldout.md's second column: today's defaults with only the paper's
    observation, on the five cycles of the issue's table."""
    spec = load_spec(ROOT / "sweeps" / "paper_observation.toml")
    (v,) = spec.variants
    assert v.config == apply_overrides(Config(), dict(observation="paper"))
    assert v.config.env.observation == "paper" and Config().env.observation == "trip"
    assert spec.seeds == (0, 1, 2, 3, 4) and spec.eval_soc0 == (0.8, 0.3)
    assert spec.eval_cycles == (("wltc", 3), ("nedc", 5), ("cltc", 3), ("udds", 2), ("hwfet", 2))


def test_noisy_driving_spec_is_the_defaults_but_the_demand_input_and_a_jittered_copy():
    """docs/results/jittered.md's second column: today's defaults with the demand observation
    and one jittered copy of the training cycle at 0.15 m/s, on the issue's five cycles."""
    spec = load_spec(ROOT / "sweeps" / "noisy_driving.toml")
    (v,) = spec.variants
    assert v.config == apply_overrides(Config(), dict(observation="demand", jitter_copies=1,
                                                      jitter_mps=0.15))
    assert Config().env.jitter_copies == 0
    assert spec.seeds == (0, 1, 2, 3, 4) and spec.eval_soc0 == (0.8, 0.3)
    assert spec.eval_cycles == (("wltc", 3), ("nedc", 5), ("cltc", 3), ("udds", 2), ("hwfet", 2))


def test_hamiltonian_spec_is_the_defaults_but_the_critic_form():
    """docs/pdqn_td3.md's "Stop 35" rows: today's defaults with the Hamiltonian critic, on the
    issue's five cycles."""
    spec = load_spec(ROOT / "sweeps" / "hamiltonian.toml")
    (v,) = spec.variants
    assert v.name == "hamiltonian"
    assert v.config == apply_overrides(Config(), dict(critic_form="hamiltonian"))
    assert Config().critic_form == "mlp"
    assert spec.seeds == (0, 1, 2, 3, 4) and spec.eval_soc0 == (0.8, 0.3)
    assert spec.eval_cycles == (("wltc", 3), ("nedc", 5), ("cltc", 3), ("udds", 2), ("hwfet", 2))


def _saved_as(tmp_path, line: str, edit):
    """TINY's spec with ``line`` added, and in ``tmp_path`` the spec.json of a sweep that ran
    it with ``edit`` applied to every variant's config (a dict)."""
    spec = load_spec(_spec(tmp_path, TINY.replace("steps = 1180\n", f"steps = 1180\n{line}\n"),
                           f"{line.split()[0]}.toml"))
    old = spec.as_dict()
    for v in old["variants"]:
        edit(v["config"])
    (tmp_path / "spec.json").write_text(json.dumps(old))
    return spec


def _started_before(tmp_path, line: str, key: str):
    """:func:`_saved_as` by a sweep started before the option ``key`` existed (the key missing
    from every variant's config)."""
    return _saved_as(tmp_path, line, lambda config: config.pop(key))


def test_resume_reads_an_option_added_since_at_its_off_value(tmp_path):
    """A folder started before an option existed (its spec.json lacks the key) resumes when the
    option is at its off value (the dataclass field's default), even where the agent's Config
    sets it otherwise; a variant that sets it on is a changed variant and is refused."""
    from phev_ems.sweep import _check_out

    off = _started_before(tmp_path, "trip_start_max = 0.0", "env.trip_start_max")
    _check_out(off, tmp_path, resume=True)
    on = load_spec(_spec(tmp_path, TINY + "trip_start_max = 0.5\n", "t2.toml"))
    with pytest.raises(InputError, match="more than added variants"):
        _check_out(on, tmp_path, resume=True)


def test_resume_reads_an_option_turned_on_since_at_its_off_value(tmp_path):
    """The DP teacher was added off and turned on by default later (sweep.TURNED_ON): a folder
    whose spec.json lacks teacher_weight ran without it, so it resumes with the variant at 0
    and is refused with the variant at today's default."""
    from phev_ems.sweep import TURNED_ON, _check_out

    assert TURNED_ON == {"teacher_weight": 0.0, "teacher_advantage_weight": 0.0,
                         "teacher_bc_weight": 1.0}
    assert Config().teacher_weight > 0 and Config().teacher_advantage_weight > 0
    off = _started_before(tmp_path, "teacher_weight = 0.0", "teacher_weight")
    _check_out(off, tmp_path, resume=True)
    with pytest.raises(InputError, match="more than added variants"):
        _check_out(load_spec(_spec(tmp_path, TINY, "t2.toml")), tmp_path, resume=True)


def test_resume_ignores_the_settings_of_an_option_that_is_off(tmp_path):
    """A trial with the teacher off is the same trial whatever its teacher grid and batches
    (sweep.IDLE_WHEN_OFF): a folder that recorded other values resumes; with the teacher on
    they matter, and a changed one is refused."""
    from phev_ems.sweep import _check_out

    for weight, ok in (("0.0", True), ("1.0", False)):
        spec = _saved_as(tmp_path, f"teacher_weight = {weight}",
                         lambda config: config.update(teacher_every=Config().teacher_every + 7))
        if ok:
            _check_out(spec, tmp_path, resume=True)
        else:
            with pytest.raises(InputError, match="more than added variants"):
                _check_out(spec, tmp_path, resume=True)


def test_compile_cache_dir_choice(monkeypatch, tmp_path):
    """PHEV_EMS_JAX_CACHE wins, then JAX's own variable, then ~/.cache; ``off`` turns it off."""
    from phev_ems.runner import compile_cache_dir

    monkeypatch.delenv("PHEV_EMS_JAX_CACHE", raising=False)
    monkeypatch.delenv("JAX_COMPILATION_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert compile_cache_dir() == tmp_path / "phev-ems" / "jax"
    monkeypatch.setenv("JAX_COMPILATION_CACHE_DIR", str(tmp_path / "j"))
    assert compile_cache_dir() == tmp_path / "j"
    monkeypatch.setenv("PHEV_EMS_JAX_CACHE", str(tmp_path / "p"))
    assert compile_cache_dir() == tmp_path / "p"
    monkeypatch.setenv("PHEV_EMS_JAX_CACHE", "off")
    assert compile_cache_dir() is None


def test_compile_cache_keeps_small_programs(tmp_path):
    """The cache keeps every compiled program, however fast it compiled (JAX's default keeps
    only those over 1 s): a fresh process building the vehicle writes its small programs, and
    the next one loads them."""
    cache = tmp_path / "cache"
    code = ("from phev_ems.runner import enable_compile_cache; enable_compile_cache(); "
            "from phev_ems.vehicle import load_vehicle; print(load_vehicle().fingerprint)")
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_PERSISTENT_CACHE")}
    env["PHEV_EMS_JAX_CACHE"] = str(cache)
    runs = [subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                           text=True, check=True).stdout for _ in range(2)]
    assert runs[0] == runs[1]
    assert len([f for f in cache.rglob("*") if f.is_file()]) >= 20


# --------------------------------------------------------------------------- running


def _costs(doc):
    return {(r["variant"], r["seed"], k): e["cost_cny"] for r in doc["trials"]
            for k, e in r["eval"].items()}


@pytest.fixture(scope="module")
def process_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("sweep_process")
    t0 = time.perf_counter()
    doc = run_sweep(load_spec(_spec(tmp, RUN)), tmp / "out", backend="process", max_concurrent=2,
                    progress=False)
    return tmp / "out", doc, time.perf_counter() - t0


def test_process_backend_writes_every_trial(process_run):
    out, doc, wall = process_run
    assert doc.pop("failed") == [] and doc == json.loads((out / "summary.json").read_text())
    assert doc["n_trials"] == doc["n_finished"] == 4
    assert {(r["variant"], r["seed"]) for r in doc["trials"]} == {
        ("base", 0), ("base", 1), ("longer", 0), ("longer", 1)}
    base = json.loads((out / "dp.json").read_text())
    for r in doc["trials"]:
        assert r["node"] == socket.gethostname() and r["wall_s"] > 0
        for key in ("1xnedc@0.8", "1xnedc@0.3"):
            e, b = r["eval"][key], base[key]
            assert e["gap_dp_pct"] == pytest.approx((e["cost_corrected_cny"] - b["dp"]) / b["dp"] * 100)
            assert e["beats_cdcs"] is (e["cost_corrected_cny"] < b["cdcs"] and e["shortfall_s"] == 0)
            assert e["comparable_with_dp"] is (e["shortfall_s"] == 0 and e["soc_min"] >= 0.2995)
        assert (out / "trials" / r["variant"] / f"seed_{r['seed']}" / "best_policy.npz").is_file()
    md = (out / "summary.md").read_text()
    assert "comparable with DP" in md and "| base | 2 |" in md and "| longer | 2 |" in md and "1xnedc@0.3" in md
    print(f"process sweep of 4 tiny trials: {wall:.0f} s")


def test_existing_folder_refused_and_resume_reruns_only_missing(process_run, tmp_path, capsys):
    src, doc, _ = process_run
    out = tmp_path / "out"
    shutil.copytree(src, out)
    spec = load_spec(_spec(tmp_path, RUN))
    with pytest.raises(InputError, match="pass --resume"):
        run_sweep(spec, out, backend="process")
    victim = out / "trials" / "longer" / "seed_1" / "trial.json"
    victim.unlink()
    kept = {p: p.stat().st_mtime_ns for p in out.glob("trials/*/*/trial.json")}
    capsys.readouterr()
    doc2 = run_sweep(spec, out, backend="serial", resume=True)   # in this process
    text = capsys.readouterr().out
    assert "1 of 4 trials to run" in text and text.count("] ") == 1
    assert "longer seed 1" in text
    assert all(p.stat().st_mtime_ns == t for p, t in kept.items())
    assert victim.is_file() and _costs(doc2) == pytest.approx(_costs(doc))
    changed = load_spec(_spec(tmp_path, RUN + "gamma = 0.8\n", "t2.toml"))
    with pytest.raises(InputError, match="spec differs"):
        run_sweep(changed, out, backend="process", resume=True)
    # A spec that only adds a variant resumes: only the new variant's trials run.
    added = _spec(tmp_path, RUN, "t3.toml")   # a variant of one chunk: nothing new to compile
    added.write_text(added.read_text() + '\n[[variant]]\nname = "added"\nextends = "base"\n'
                     'steps = 1180\n')
    capsys.readouterr()
    doc3 = run_sweep(load_spec(added), out, backend="serial", resume=True)
    text = capsys.readouterr().out
    assert "2 of 6 trials to run" in text and "added seed 0" in text and "added seed 1" in text
    assert all(p.stat().st_mtime_ns == t for p, t in kept.items() if "longer" not in str(p)
               or "seed_1" not in str(p))
    assert doc3["n_finished"] == 6


def test_interrupted_trial_resumes_to_the_same_result(process_run, tmp_path):
    """One trial stopped after its first chunk, then resumed: the numbers of the uninterrupted
    run."""
    _, doc, _ = process_run
    spec = load_spec(_spec(tmp_path, RUN), {"seeds": [1]})
    spec = replace(spec, variants=spec.variants[:1])
    out = tmp_path / "out"
    # In this process (serial): what is resumed is the trial's folder, whatever ran it.
    d1 = run_sweep(spec, out, backend="serial", progress=False, stop_after_chunks=1)
    assert d1["n_finished"] == 0
    assert (out / "trials" / "base" / "seed_1" / "checkpoint.npz").is_file()
    d2 = run_sweep(spec, out, backend="serial", progress=False, resume=True)
    ref = {k: v for k, v in _costs(doc).items() if k[:2] == ("base", 1)}
    assert _costs(d2) == pytest.approx(ref, rel=1e-9)


@pytest.mark.filterwarnings("ignore:Mean of empty slice", "ignore:All-NaN slice")
def test_train_in_parallel_matches_the_sweep_trials(process_run, tmp_path):
    """rl.train.train with max_concurrent (what compare uses) trains the same networks."""
    from phev_ems.rl.train import train

    src, _, _ = process_run
    cfg = load_spec(_spec(tmp_path, RUN)).variants[0].config
    train(cfg, [0, 1], tmp_path / "run", progress=False, max_concurrent=2)
    for s in (0, 1):
        a = np.load(tmp_path / "run" / f"seed_{s}" / "best_policy.npz")
        b = np.load(src / "trials" / "base" / f"seed_{s}" / "best_policy.npz")
        assert all(np.array_equal(a[k], b[k]) for k in a.files if k != "header")


def test_first_job_runs_alone_until_it_has_compiled(tmp_path, monkeypatch):
    """run_jobs(lead=...) (train_seeds: the first seed until its first chunk's metrics) holds
    the other jobs back until the first one's test passes, with the compilation cache on; without
    it both jobs run at once."""
    from phev_ems.runner import run_jobs

    monkeypatch.setenv("PHEV_EMS_JAX_CACHE", str(tmp_path / "cache"))
    a, b, s = tmp_path / "compiled", tmp_path / "second_saw_it", tmp_path / "second_started"
    # The first job "compiles" (writes a) once the second has started, or after 10 s.
    first = f"for i in $(seq 100); do [ -e {s} ] && break; sleep 0.1; done; touch {a}"
    jobs = [first, f"touch {s}; test -e {a} && touch {b}"]
    assert run_jobs(os.system, jobs, backend="process", max_concurrent=2, lead=a.exists) == [0, 0]
    assert b.exists()
    for f in (a, b, s):
        f.unlink()
    status = run_jobs(os.system, jobs, backend="process", max_concurrent=2)
    assert status[1] != 0 and not b.exists()


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2 if hasattr(os, "sched_getaffinity")
                    else True, reason="needs 2 CPUs and CPU affinity")
def test_process_workers_run_pinned_to_a_cpu_each(tmp_path, monkeypatch):
    """The process backend pins each of its workers to a CPU of its own (runner.PIN_WORKERS):
    two jobs running at once see one CPU each, different ones; a lead job runs unpinned."""
    from phev_ems.runner import run_jobs

    monkeypatch.setenv("PHEV_EMS_JAX_CACHE", str(tmp_path / "cache"))
    cpus = sorted(os.sched_getaffinity(0))

    def jobs(tag):   # each writes the CPUs it may run on, then waits for the other (<= 10 s)
        f = [tmp_path / f"{tag}{i}" for i in range(2)]
        return [f"grep Cpus_allowed_list /proc/self/status | cut -f2 > {f[i]}.tmp; "
                f"mv {f[i]}.tmp {f[i]}; for i in $(seq 100); do [ -e {f[1 - i]} ] && break; "
                f"sleep 0.1; done" for i in range(2)], f

    todo, files = jobs("pinned")
    assert run_jobs(os.system, todo, backend="process", max_concurrent=2) == [0, 0]
    seen = sorted(int(f.read_text()) for f in files)
    assert seen == cpus[:2]
    todo, files = jobs("lead")
    lead = files[0].exists       # the first job leads until it has written its file
    assert run_jobs(os.system, todo, backend="process", max_concurrent=2, lead=lead) == [0, 0]
    first, second = (f.read_text().strip() for f in files)
    assert "-" in first or "," in first            # the lead: every CPU (e.g. "0-1")
    assert second.isdigit() and int(second) in cpus


def test_sweep_report_table(process_run, tmp_path):
    src, _, _ = process_run
    text = write_reproduction(src, tmp_path / "docs" / "reproduction.md")
    rows = [r for r in text.splitlines() if r.startswith("| ")]
    assert len(rows) == 3 and rows[1].startswith("| base |") and rows[2].startswith("| longer |")
    assert "steps = 3540" in rows[2] and "of 2" in rows[2]
    assert rows[2].rstrip(" |").split("|")[-1].strip().count("/") == 1  # change vs. base row
    assert str(tmp_path) not in text


# --------------------------------------------------------------------------- Ray


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_address(jax_cache):
    """A Ray head on this machine, started and stopped by this fixture (its own process group,
    so teardown ends exactly the processes it started). Token authentication (on by default in
    Ray 2.6x) with a random token in a private file."""
    if importlib.util.find_spec("ray") is None:
        pytest.skip("ray is not installed: pip install -e '.[test,ray]'")
    tmp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))   # short: Ray's socket paths
    token = tmp / "token"
    token.write_text(os.urandom(32).hex())
    token.chmod(0o600)
    env = dict(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN_PATH=str(token))
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    import ray  # after the token settings: Ray reads them when first imported
    port = _free_port()
    log = tmp / "head.log"
    cmd = [str(Path(sys.executable).parent / "ray"), "start", "--head", "--block",
           "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=2",
           "--include-dashboard=false", "--disable-usage-stats", f"--temp-dir={tmp / 'r'}",
           "--object-store-memory=100000000"]
    proc = subprocess.Popen(cmd, stdout=log.open("w"), stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        for _ in range(120):
            if "Ray runtime started" in log.read_text() or proc.poll() is not None:
                break
            time.sleep(0.5)
        assert proc.poll() is None and "Ray runtime started" in log.read_text(), log.read_text()
        yield f"127.0.0.1:{port}"
    finally:
        if ray.is_initialized():
            ray.shutdown()
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(3)    # Ray drains for up to 30 s on SIGTERM; nothing to save here
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
        for k, v in old.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
        shutil.rmtree(tmp, ignore_errors=True)


def test_ray_cluster_backend_gives_the_same_costs(process_run, ray_address, tmp_path, capsys):
    _, doc, _ = process_run
    t0 = time.perf_counter()
    # One seed of each variant (two trials, one per Ray worker), with the CLI's --set.
    assert main(["sweep", str(_spec(tmp_path, RUN)), "--out", str(tmp_path / "out"),
                 "--address", ray_address, "--max-concurrent", "2", "--set", "seeds=[1]"]) == 0
    wall = time.perf_counter() - t0
    text = capsys.readouterr().out
    assert f"on ray at {ray_address}" in text and text.count("] ") == 2
    rdoc = json.loads((tmp_path / "out" / "summary.json").read_text())
    assert rdoc["n_finished"] == 2
    assert all("/" in r["node"] for r in rdoc["trials"])        # Ray node IP / id
    want = {k: v for k, v in _costs(doc).items() if k[1] == 1}
    assert len(want) == 4 and _costs(rdoc) == pytest.approx(want, rel=1e-9)
    print(f"ray sweep of 2 tiny trials: {wall:.0f} s")
