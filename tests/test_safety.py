"""Run folders that cannot be lost, output folders checked before the work, strict JSON, flagged
costs, and the CLI's one-line errors for OS failures (issue #14)."""

import errno
import json
import os
import subprocess
import sys
import time
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import TINY_TRAIN
from test_cli import assert_one_line_error, run_cli

import phev_ems
from phev_ems import machine, runfolder
from phev_ems.cli import build_parser
from phev_ems.cli_args import experiment_list
from phev_ems.cli_more import cost_text
from phev_ems.rl import pdqn_td3 as A
from phev_ems.rl.train import train, train_seed

TINY = dict(TINY_TRAIN, total_steps=3 * 1180)
"""Interruption and resume machinery, not learning (conftest.TINY_TRAIN)."""


@pytest.fixture(scope="module")
def veh():
    return phev_ems.load_vehicle()


@pytest.fixture(scope="module")
def ref_run(veh, tmp_path_factory):
    """An uninterrupted TINY run (the reference of the interrupted ones)."""
    cfg = A.configure(A.Config(), **TINY)
    return train_seed(cfg, veh, tmp_path_factory.mktemp("ref"), progress=False)


def strict_load(path):
    def bad(name):
        raise AssertionError(f"{path}: {name} in JSON")
    return json.loads(Path(path).read_text(), parse_constant=bad)


# --------------------------------------------------------------------------- locks


def test_second_writer_is_refused_and_a_stale_lock_taken_over(tmp_path, capsys):
    holder = rf"in use by another run \(pid {os.getpid()} on .*, started 20"
    with runfolder.RunLock(tmp_path):
        with pytest.raises(phev_ems.InputError, match=holder):
            with runfolder.RunLock(tmp_path):
                pass
    assert not (tmp_path / runfolder.LOCK_NAME).exists()
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    import socket

    (tmp_path / runfolder.LOCK_NAME).write_text(json.dumps(
        dict(pid=dead.pid, host=socket.gethostname(), started="2026-01-01T00:00:00Z")))
    with runfolder.RunLock(tmp_path):
        pass
    assert "taking over the stale lock" in capsys.readouterr().err
    (tmp_path / runfolder.LOCK_NAME).write_text(json.dumps(
        dict(pid=1, host="another-host", started="2026-01-01T00:00:00Z")))
    with pytest.raises(phev_ems.InputError, match="pid 1 on another-host"):
        with runfolder.RunLock(tmp_path):
            pass


# --------------------------------------------------------------------------- files


def test_disk_full_leaves_no_temporary_file(tmp_path, monkeypatch):
    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(np, "savez", full)
    with pytest.raises(OSError):
        runfolder.save_npz(tmp_path / "x.npz", {}, dict(a=np.zeros(3)))
    assert list(tmp_path.iterdir()) == []


def test_checksum_detects_a_changed_array(tmp_path):
    from phev_ems.rl.policy import PolicyStrategy, load_policy, save_policy

    cfg = A.Config()
    ag = A.init_agent(cfg, __import__("jax").random.PRNGKey(0))
    good = save_policy(tmp_path / "p.npz", PolicyStrategy(ag.actor, A.first_critic(ag.critics),
                                                          observation=cfg.env.observation))
    with np.load(good) as d:
        arrays = {k: d[k] for k in d.files}
    arrays["actor/0/b"] = arrays["actor/0/b"] + 1.0
    np.savez(tmp_path / "forged.npz", **arrays)
    with pytest.raises(phev_ems.InputError, match="checksum mismatch"):
        load_policy(tmp_path / "forged.npz")


def test_strict_json_writes_null_with_a_warning(tmp_path):
    with pytest.warns(RuntimeWarning, match="a.b"):
        runfolder.write_json(tmp_path / "s.json", dict(a=dict(b=float("nan")), c=1.0))
    assert strict_load(tmp_path / "s.json") == dict(a=dict(b=None), c=1.0)


# --------------------------------------------------------------------------- training runs


def _corrupt_arrays(path: Path):
    """Rewrite a checkpoint with one array changed and the old meta: a valid zip whose sha256
    does not match."""
    with np.load(path) as d:
        arrays = {k: d[k] for k in d.files}
    arrays["leaf_0"] = arrays["leaf_0"] + 1
    np.savez(path, **arrays)


def test_damaged_latest_checkpoint_resumes_from_the_previous(veh, ref_run, tmp_path, capsys):
    cfg = A.configure(A.Config(), **TINY)
    ref = ref_run
    run = tmp_path / "run"
    assert train_seed(cfg, veh, run, progress=False, stop_after_chunks=2)["interrupted"]
    assert (run / "checkpoint.prev.npz").is_file()
    with pytest.raises(phev_ems.InputError, match="--resume to continue it, --overwrite"):
        train_seed(cfg, veh, run, progress=False)                 # a plain run: refused
    _corrupt_arrays(run / "checkpoint.npz")
    capsys.readouterr()
    got = train_seed(cfg, veh, run, resume=True, progress=False)
    err = capsys.readouterr().err
    assert "checksum mismatch" in err and "resuming from the previous checkpoint" in err
    for s in ("0.8", "0.3"):
        assert got["eval"][s]["cost_cny"] == ref["eval"][s]["cost_cny"]   # bit-identical
    assert not list(run.glob("*.tmp*")) and not (run / runfolder.LOCK_NAME).exists()
    assert (run / "checkpoint.damaged.npz").is_file()
    _corrupt_arrays(run / "checkpoint.npz")
    _corrupt_arrays(run / "checkpoint.prev.npz")
    with pytest.raises(phev_ems.InputError, match="damaged checkpoint"):
        train_seed(cfg, veh, run, resume=True, progress=False)


class FakeWriter:
    scalars: list = []

    def __init__(self, folder):
        self.folder = folder

    def add_scalar(self, tag, value, step):
        FakeWriter.scalars.append((tag, value, step))

    def flush(self):
        pass

    def close(self):
        pass


def test_train_one_chunk_forged_resume_and_tensorboard(veh, tmp_path, monkeypatch):
    """One chunk: a finite steps/s and no warning; TensorBoard scalars through a fake writer;
    a resume with other CLI arguments is refused naming each flag; a plain rerun is refused."""
    monkeypatch.setattr(runfolder, "_tb_class", lambda: FakeWriter)
    cfg = A.configure(A.Config(), **dict(TINY, total_steps=1000))
    out = tmp_path / "run"
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        summary = train(cfg, [0], out, veh=veh, progress=False)
    assert summary["train_sps_mean"] > 0 and summary["per_seed"][0]["steps"] == 1180
    assert any(t == "eval/cost_cny_soc0.8" and s == 1180 for t, _, s in FakeWriter.scalars)
    for f in ("summary.json", "config.json", "seed_0/result.json"):
        strict_load(out / f)
    other = replace(veh, body=replace(veh.body, mass_kg=veh.body.mass_kg + 1.0))
    for changed, flag in ((dict(total_steps=2000), "--steps"), (dict(algo="pdqn"), "--algo"),
                          (dict(cycle="wltc"), "--cycle"), (dict(repeat=2), "--repeat")):
        with pytest.raises(phev_ems.InputError, match=flag):
            train(A.configure(cfg, **changed), [0], out, veh=veh, resume=True, progress=False)
    with pytest.raises(phev_ems.InputError, match="--vehicle"):
        train(cfg, [0], out, veh=other, resume=True, progress=False)
    with pytest.raises(phev_ems.InputError, match="--overwrite"):
        train(cfg, [0], out, veh=veh, progress=False)


KILL_SCRIPT = """
import sys
import phev_ems
from phev_ems.rl import pdqn_td3 as A
from phev_ems.rl.train import train_seed
from phev_ems.runner import enable_compile_cache
enable_compile_cache()   # as the CLI does: the session's cache holds ref_run's programs
cfg = A.configure(A.Config(), **{tiny!r})
train_seed(cfg, phev_ems.load_vehicle(), __import__("pathlib").Path(sys.argv[1]), progress=False)
"""


@pytest.mark.slow
def test_sigkill_mid_run_then_resume_is_bit_identical(veh, ref_run, tmp_path):
    """A training process killed (SIGKILL) after its first checkpoint, resumed here, ends with
    the numbers of an uninterrupted run."""
    cfg = A.configure(A.Config(), **TINY)
    run = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", KILL_SCRIPT.format(tiny=TINY), str(run)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0 = time.time()
        while not (run / "checkpoint.npz").is_file():
            assert proc.poll() is None and time.time() - t0 < 120, "no checkpoint"
            time.sleep(0.05)
        time.sleep(0.3)   # into the next chunk
    finally:
        proc.kill()
        proc.wait()
    assert (run / runfolder.LOCK_NAME).exists()          # left behind: a stale lock
    got = train_seed(cfg, veh, run, resume=True, progress=False)
    for s in ("0.8", "0.3"):
        assert got["eval"][s]["cost_cny"] == ref_run["eval"][s]["cost_cny"]


# --------------------------------------------------------------------------- the CLI


@pytest.mark.parametrize("argv", [["simulate"], ["train"], ["compare"], ["dp-study"]])
@pytest.mark.parametrize("case", ["file", "under-file", "unwritable"])
def test_bad_out_folder_is_one_line_before_the_work(tmp_path, capsys, monkeypatch, argv, case):
    import phev_ems.simulation as S

    monkeypatch.setattr(S, "simulate", lambda *a, **k: pytest.fail("work started"))
    f = tmp_path / "f.txt"
    f.write_text("x")
    if case == "file":
        out = f
    elif case == "under-file":
        out = f / "sub"
    else:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        out = ro / "sub"
        if os.geteuid() == 0:  # root writes everywhere: the folder refuses as a read-only one
            def refuse(self, data):
                raise PermissionError(errno.EACCES, "Permission denied", str(self))
            monkeypatch.setattr(Path, "write_bytes", refuse)
    t0 = time.perf_counter()
    code, out_text, err = run_cli(argv + ["--out", str(out)], capsys)
    assert_one_line_error(code, err, "--out")
    assert time.perf_counter() - t0 < 10


def test_os_error_during_the_run_is_one_line(tmp_path, capsys, monkeypatch):
    def full(self, out_dir, plots=True):
        raise OSError(errno.ENOSPC, "No space left on device", str(out_dir))

    monkeypatch.setattr(phev_ems.SimResult, "write", full)
    code, _, err = run_cli(["simulate", "--cycle", "nedc", "--out", str(tmp_path / "o")], capsys)
    assert_one_line_error(code, err, "No space left on device", str(tmp_path / "o"))


def test_non_finite_result_is_an_error(tmp_path, capsys, monkeypatch):
    import phev_ems.simulation as S

    real = S.simulate

    def broken(*a, **k):
        r = real(*a, **k)
        r.summary["cost_cny"] = float("nan")
        return r

    monkeypatch.setattr(S, "simulate", broken)
    code, out, err = run_cli(["simulate", "--cycle", "nedc", "--json", "--out",
                              str(tmp_path / "o")], capsys)
    assert_one_line_error(code, err, "cost_cny = nan is not finite")
    assert not (tmp_path / "o" / "summary.json").exists()


def test_simulate_summary_records_its_inputs(tmp_path, capsys):
    code, out, err = run_cli(["simulate", "--cycle", "nedc", "--strategy", "ev-only", "--json",
                              "--out", str(tmp_path / "o")], capsys)
    assert code == 0, err
    s = strict_load(tmp_path / "o" / "summary.json")
    assert s["vehicle"]["file"] == "built-in" and len(s["vehicle"]["fingerprint"]) == 16
    assert s["cycle_source"] and s["phev_ems_version"] == phev_ems.__version__
    assert s["computed_on"] == machine.describe()      # CPU, JAX, XLA_FLAGS: the last bits
    assert json.loads(out)["vehicle"] == s["vehicle"]


def test_help_explains_every_flag_with_defaults():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, p in sub.choices.items():
        text = p.format_help()
        for a in p._actions:
            assert a.help, (name, a.dest)
            if a.default not in (None, False, "==SUPPRESS=="):
                assert f"(default: {a.default})" in " ".join(text.split()), (name, a.dest)
    steps = " ".join(sub.choices["train"].format_help().split())
    assert "rounded up to whole chunks" in steps


def test_compare_passes_vehicle_cycles_and_a_relative_policy(tmp_path, capsys, monkeypatch):
    import phev_ems.report.compare as C

    seen = {}
    monkeypatch.setattr(C, "run_compare", lambda cfg: seen.setdefault("cfg", cfg))
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").mkdir()
    code, _, err = run_cli(["compare", "--vehicle", "car.toml", "--cycle", "wltc,nedc:2,udds",
                            "--policy", str(tmp_path / "runs"), "--out", "res"], capsys)
    assert code == 0, err
    cfg = seen["cfg"]
    assert cfg.vehicle == "car.toml" and cfg.policy == "runs"
    assert cfg.experiments == (("wltc", 3), ("nedc", 2), ("udds", 1))
    with pytest.raises(phev_ems.InputError, match="repeat"):
        experiment_list("wltc:x", {})
    code, _, err = run_cli(["compare", "--cycle", "cltc", "--out", "res"], capsys)
    assert_one_line_error(code, err, "first cycle must be wltc")


def test_costs_of_policies_that_miss_the_demand_are_flagged():
    assert cost_text(0.82, 0.0, 0) == "cost 0.820 +- 0.000 CNY"
    assert cost_text(0.82, 0.0, 2203) == ("cost 0.820 +- 0.000 CNY (2203 s of demand missed: "
                                          "not a valid result)")
    from phev_ems.rl.train import selection_score

    base = dict(cost_cny=0.82, shortfall_s=0.0, soc_end=0.5)
    assert selection_score(dict(base, shortfall_s=1.0)) >= selection_score(base) + 100


# --------------------------------------------------------------------------- EV-only


def test_ev_only_engine_starts_do_not_double_when_dt_halves(veh):
    """With the hysteresis band the engine starts about as often at dt 0.5 s as at 1 s; the
    plain floor rule (hysteresis 0) starts it on most steps near the floor."""
    from phev_ems.cycles import cycle_from_arrays

    base = phev_ems.load_cycle("wltc")
    t1 = np.asarray(base.time_s, float)
    v1 = np.asarray(base.speed_mps, float) * 3.6
    t2 = np.arange(0.0, t1[-1] + 1e-9, 0.5)
    fine = cycle_from_arrays("wltc_half", t2, np.interp(t2, t1, v1))
    coarse = cycle_from_arrays("wltc_1s", t1, v1)
    floor = float(veh.battery.soc_min) + 0.02
    ev = phev_ems.EVOnly()
    s1 = phev_ems.simulate(veh, coarse, ev, floor + 0.01).summary["engine_starts"]
    s2 = phev_ems.simulate(veh, fine, ev, floor + 0.01).summary["engine_starts"]
    assert s1 > 0 and s2 <= 1.3 * s1 + 2, (s1, s2)
    plain = phev_ems.EVOnly(hysteresis=0.0)
    p1 = phev_ems.simulate(veh, coarse, plain, floor + 0.01).summary["engine_starts"]
    assert p1 > s1


def test_learning_curve_says_one_seed_and_marks_missed_demand(tmp_path, monkeypatch):
    import phev_ems.rl.curves as C
    from phev_ems.rl.train import METRIC_KEYS, _write_metrics

    figs = []
    real = C.subplots
    monkeypatch.setattr(C, "subplots", lambda *a, **k: figs.append(real(*a, **k)) or figs[-1])
    (tmp_path / "seed_0").mkdir()
    rows = [{k: 1.0 for k in METRIC_KEYS} | {"global_step": s, "eval/shortfall_s_soc0.3": sh}
            for s, sh in ((1180, 0.0), (2360, 12.0))]
    _write_metrics(tmp_path / "seed_0" / "metrics.csv", rows)
    assert C.plot_learning_curve(tmp_path, ["seed_0"]).is_file()
    labels = [t.get_text() for ax in figs[0][1] for t in ax.get_legend().get_texts()]
    assert any("(mean of 1 seed)" in t for t in labels), labels
    assert any("demand missed, not a valid result" in t for t in labels), labels


_POOL_SCRIPT = '''
import os, sys, time
from phev_ems.runner import run_jobs

def work(path):
    with open(path + ".tmp", "w") as f:
        f.write(str(os.getpid()))
    os.replace(path + ".tmp", path)
    time.sleep(120)

if __name__ == "__main__":
    run_jobs(work, [os.path.join(sys.argv[1], f"w{i}") for i in range(2)], backend="process",
             max_concurrent=2)
'''


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, gone but not yet reaped, does not)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGKILL"])
def test_pool_workers_end_with_their_killed_parent(tmp_path, sig):
    """A process pool's parent (a sweep, a training of several seeds, compare) killed by
    SIGTERM or SIGKILL takes its workers with it within seconds: none trains on, unseen, with
    its job of 120 s. (Without runner.exit_with_parent both workers ran on.)"""
    import signal

    script = tmp_path / "pool.py"
    script.write_text(_POOL_SCRIPT)
    env = dict(os.environ, PHEV_EMS_JAX_CACHE="off")
    parent = subprocess.Popen([sys.executable, str(script), str(tmp_path)], env=env)
    try:
        files = [tmp_path / "w0", tmp_path / "w1"]
        deadline = time.monotonic() + 120
        while not all(f.exists() for f in files):
            assert parent.poll() is None and time.monotonic() < deadline, "workers never started"
            time.sleep(0.2)
        workers = [int(f.read_text()) for f in files]
        assert all(_alive(w) for w in workers) and parent.pid not in workers
        parent.send_signal(getattr(signal, sig))
        parent.wait(timeout=30)
        deadline = time.monotonic() + 15
        while any(_alive(w) for w in workers) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not any(_alive(w) for w in workers)
    finally:
        parent.kill()
        for f in tmp_path.glob("w?"):
            try:
                os.kill(int(f.read_text()), signal.SIGKILL)
            except (ProcessLookupError, ValueError):
                pass
