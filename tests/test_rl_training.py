"""PDQN-TD3 training runs: seeded determinism, save/load, resume and its refusals, a real
(short) learning check, and the train CLI (split from test_rl.py so that the test workers share
the training runs evenly)."""

from dataclasses import replace

import jax
import numpy as np
import pytest

import phev_ems
from phev_ems.rl import env as E
from phev_ems.rl import pdqn_td3 as A
from phev_ems.rl.policy import load_policy, save_policy
from phev_ems.rl.train import env_params_of, train_seed


@pytest.fixture(scope="module")
def veh():
    return phev_ems.load_vehicle()


LEARN = dict(cycle="nedc", repeat=1, total_steps=8 * 1180, chunk_steps=1180, learning_starts=512,
             buffer_size=20_000, epsilon_decay_steps=4000, seed=1)
"""The learning check's training (the defaults, DP teacher included, on NEDC). Every training
of this file is one of it, shorter or with another seed, so all share one compiled chunk
(pdqn_td3.train_chunk_jit: neither the seed nor the run's length is compiled in)."""
RUN = dict(LEARN, total_steps=2 * 1180)
"""2 chunks of LEARN: the determinism and resume tests."""


def test_seeded_determinism_save_load_and_resume(veh, tmp_path):
    cfg = A.configure(A.Config(), **RUN)
    a = train_seed(cfg, veh, tmp_path / "a", progress=False)
    # Interrupted after 1 chunk (learning since step 512), resumed for the other: the numbers of
    # the uninterrupted run (which a training that is not deterministic for its seed, or a
    # resume that lost any of the buffer, the optimizers' state or the random keys, would not
    # give either).
    r = train_seed(cfg, veh, tmp_path / "c", progress=False, stop_after_chunks=1)
    assert r.get("interrupted")
    c = train_seed(cfg, veh, tmp_path / "c", resume=True, progress=False)
    for s in ("0.8", "0.3"):
        assert c["eval"][s]["cost_cny"] == pytest.approx(a["eval"][s]["cost_cny"], rel=1e-6)
    # Save / load round trip gives the same simulation.
    pol = load_policy(tmp_path / "a" / "policy.npz")
    s1 = phev_ems.simulate(veh, phev_ems.load_cycle("nedc"), pol, 0.8).summary
    assert s1["cost_cny"] == pytest.approx(a["eval"]["0.8"]["cost_cny"], rel=1e-6)
    p2 = save_policy(tmp_path / "again.npz", pol)
    assert load_policy(p2).bound == pol.bound == "inverting"
    s2 = phev_ems.simulate(veh, phev_ems.load_cycle("nedc"), load_policy(p2), 0.8).summary
    assert s2["cost_cny"] == pytest.approx(s1["cost_cny"], rel=1e-9)
    for name in ("metrics.csv", "checkpoint.npz", "best_policy.npz"):
        assert (tmp_path / "a" / name).is_file()


def test_resume_checks_config_and_damage(veh, tmp_path):
    """A checkpoint is resumed only by the run that wrote it: other settings, another car or a
    damaged file are refused with a clear message naming the problem."""
    cfg = A.configure(A.Config(), **RUN)
    train_seed(cfg, veh, tmp_path / "r", progress=False, stop_after_chunks=1)
    with pytest.raises(phev_ems.InputError, match="gamma"):
        train_seed(replace(cfg, gamma=0.9), veh, tmp_path / "r", resume=True, progress=False)
    with pytest.raises(phev_ems.InputError, match="env.repeat"):
        train_seed(A.configure(cfg, repeat=2), veh, tmp_path / "r", resume=True, progress=False)
    other = replace(veh, body=replace(veh.body, mass_kg=veh.body.mass_kg + 1.0))
    with pytest.raises(phev_ems.InputError, match="vehicle"):
        train_seed(cfg, other, tmp_path / "r", resume=True, progress=False)
    ckpt = tmp_path / "r" / "checkpoint.npz"
    data = bytearray(ckpt.read_bytes())
    ckpt.write_bytes(bytes(data[: len(data) // 2]))
    with pytest.raises(phev_ems.InputError, match="damaged checkpoint"):
        train_seed(cfg, veh, tmp_path / "r", resume=True, progress=False)


def test_short_training_learns(veh, tmp_path):
    """A real learning check: ~10k steps on NEDC cut the deterministic evaluation score (cost plus
    unmet demand and SOC-below-window penalties) clearly below the untrained policy's."""
    from phev_ems.rl.train import evaluate, policy_of, selection_score

    cfg = A.configure(A.Config(), **LEARN)
    cyc = phev_ems.load_cycle("nedc")
    params = env_params_of(cfg, veh, cyc)
    untrained = evaluate(veh, policy_of(cfg, A.init_train_state(cfg, params)), cyc)
    before = np.mean([selection_score(untrained[s]) for s in (0.8, 0.3)])
    train_seed(cfg, veh, tmp_path / "run", progress=False)
    trained = evaluate(veh, load_policy(tmp_path / "run" / "best_policy.npz"), cyc)
    after = np.mean([selection_score(trained[s]) for s in (0.8, 0.3)])
    assert after < 0.8 * before, (before, after)
    assert all(trained[s]["shortfall_s"] == 0 for s in (0.8, 0.3))


def test_teacher_labels_stored_with_each_transition(veh):
    """With the teacher on (the defaults) the buffer keeps the teacher's label of every stored
    transition: labelled in groups of teacher_every vectorized steps, and the chunk's last,
    shorter group (1180 steps: 295 vectorized steps) at its end, so a whole chunk ends
    labelled; those of the first vectorized step are the teacher's actions at the initial
    states. Without it the training state has no label arrays (the same checkpoints as before)."""
    cfg = A.configure(A.Config(), **dict(LEARN, seed=0))   # the seed: not in the compiled chunk
    assert cfg.teacher and (cfg.chunk_steps // cfg.n_envs) % cfg.teacher_every  # a short group
    p = env_params_of(cfg, veh, phev_ems.load_cycle("nedc"))
    ts0 = A.init_train_state(cfg, p)
    k0, x0, r0 = jax.jit(jax.vmap(lambda s: E.teacher_action(p, s, cfg.teacher_points)))(
        ts0.env_state)
    ts, m = A.train_chunk_jit(cfg, p, ts0, cfg.chunk_steps)
    b = ts.buffer
    n = int(b.size)
    assert n == cfg.chunk_steps
    np.testing.assert_array_equal(np.asarray(b.teacher_k[:4]), np.asarray(k0))
    np.testing.assert_array_equal(np.asarray(b.teacher_x[:4]), np.asarray(x0))
    labels = np.asarray(b.teacher_k[:n])
    assert labels.min() >= 0                                # all labelled (-1: not)
    np.testing.assert_array_equal(np.asarray(b.teacher_r[:4]), np.asarray(r0))
    r = np.asarray(b.teacher_r[:n])     # the label's own action scores the best of the three
    assert r.shape == (n, 3) and np.isfinite(r).all()
    np.testing.assert_allclose(r[np.arange(n), labels], r.max(axis=1))
    assert {0, 1} <= set(np.unique(labels).tolist()) <= {0, 1, 2}
    assert np.isfinite(np.asarray(m["loss_actor"])[-1]).all()
    plain = A.init_train_state(replace(cfg, teacher_weight=0.0), p)
    assert plain.buffer.teacher_k is None and plain.buffer.teacher_x is None
    assert plain.buffer.teacher_r is None


def test_cli_train_flags_reach_the_config(tmp_path, monkeypatch):
    """Every optional flag of `phev-ems train` sets its Config key (here without training: the
    next test trains through the CLI); the defaults: the trip observation and no charge reserve
    for the agent, the paper's observation and a 0.01 reserve in the bare environment."""
    import phev_ems.rl.train as T
    from phev_ems.cli import main

    seen = []
    monkeypatch.setattr(T, "train", lambda cfg, seeds, out, **kw: seen.append(cfg) or {})
    assert main(["train", "--observation", "paper", "--cycle", "nedc", "--repeat", "1",
                 "--steps", "100", "--teacher-weight", "0", "--reserve-soc", "0.01",
                 "--charge-band", "0.02", "--shaping", "none", "--jitter-copies", "2",
                 "--jitter-mps", "0.2", "--burst-reserve-soc", "0.02",
                 "--teacher-advantage-weight", "0.5", "--teacher-bc-weight", "2.5",
                 "--out", str(tmp_path / "run"), "--json"]) == 0
    assert main(["train", "--critic-form", "hamiltonian", "--steps", "100",
                 "--out", str(tmp_path / "ham"), "--json"]) == 0
    cfg, ham = seen
    assert (ham.critic_form, cfg.critic_form, A.Config().critic_form) == \
        ("hamiltonian", "mlp", "mlp")
    assert (cfg.env.observation, cfg.env.reserve_soc, cfg.env.charge_band, cfg.env.shaping,
            cfg.env.jitter_copies, cfg.env.jitter_mps, cfg.env.burst_reserve_soc) == \
        ("paper", 0.01, 0.02, "none", 2, 0.2, 0.02)
    assert (cfg.teacher_weight, cfg.total_steps, cfg.env.cycle, cfg.env.repeat) == \
        (0.0, 100, "nedc", 1)
    assert (cfg.teacher_advantage_weight, ham.teacher_advantage_weight) == (0.5, 0.3)
    assert (cfg.teacher_bc_weight, ham.teacher_bc_weight) == (2.5, A.Config().teacher_bc_weight)
    assert A.Config().env.observation == "trip" and E.EnvConfig().observation == "paper"
    assert A.Config().env.reserve_soc == 0.0 and E.EnvConfig().reserve_soc == 0.01
    assert A.Config().env.burst_reserve_soc == 0.01 and E.EnvConfig().burst_reserve_soc == 0.0


def test_cli_train_writes_a_policy_that_simulate_loads_without_flags(tmp_path, monkeypatch):
    """`phev-ems train --observation paper --reserve-soc 0.01` end to end: config.json and the
    policy file record both, and simulate --policy then needs no flag. The CLI trains the
    defaults; here they are conftest.TINY_TRAIN's (one environment, no teacher), so that this
    run compiles only what its two settings change."""
    import json

    from conftest import TINY_TRAIN

    from phev_ems.cli import main

    tiny = A.configure(A.Config(), **TINY_TRAIN)
    monkeypatch.setattr(A, "Config", lambda: tiny)
    out = tmp_path / "run"
    assert main(["train", "--observation", "paper", "--cycle", "nedc", "--repeat", "1",
                 "--steps", "100", "--reserve-soc", "0.01", "--out", str(out), "--json"]) == 0
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["env"]["observation"] == "paper" and cfg["total_steps"] == 100
    assert cfg["env"]["reserve_soc"] == 0.01 and cfg["n_envs"] == 1
    assert load_policy(out / "policy.npz").observation == "paper"
    assert load_policy(out / "policy.npz").reserve_soc == 0.01
    assert main(["simulate", "--strategy", "pdqn-td3", "--policy", str(out / "policy.npz"),
                 "--cycle", "nedc", "--soc0", "0.5", "--json"]) == 0


