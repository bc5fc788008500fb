"""PDQN-TD3: environment contract, algorithm pieces against hand computations, determinism,
save/load, resume, and a real (short) learning check."""

from dataclasses import replace

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.testing import assert_allclose

import phev_ems
from phev_ems.rl import actions as X
from phev_ems.rl import env as E
from phev_ems.rl import pdqn_td3 as A
from phev_ems.rl.policy import PolicyStrategy, load_policy, save_policy
from phev_ems.rl.train import train_seed


@pytest.fixture(scope="module")
def veh():
    return phev_ems.load_vehicle()


def test_check_env_and_spaces():
    from gymnasium.utils.env_checker import check_env

    env = gym.make("phev_ems/DMi-v0", cycle="nedc", repeat=1)
    check_env(env.unwrapped, skip_render_check=True)
    assert isinstance(env.action_space, gym.spaces.Tuple)
    assert env.action_space[0].n == 2 and env.action_space[1].shape == (2,)
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    assert 0.3 <= info["soc"] <= 0.8


def test_env_episode_matches_simulator(veh):
    """An episode of fixed actions costs what simulate() says for the same actions."""
    cyc = phev_ems.load_cycle("nedc")
    p = E.make_env_params(veh, cyc)
    state, _ = E.reset(p, jax.random.PRNGKey(0), 0.6)
    stepf = jax.jit(E.step)
    torques, clutches = [], []
    rng = np.random.default_rng(1)
    done = False
    while not done:
        k = int(rng.integers(2))
        x = rng.uniform(-1, 1, 2).astype(np.float32)
        state, obs, r, done, info = stepf(p, state, k, jnp.asarray(x))
        torques.append(float(info["engine_torque_nm"]))
        clutches.append(float(info["clutch"]))
    seq = phev_ems.ActionSequence.from_arrays(torques, clutches)
    s = phev_ems.simulate(veh, cyc, seq, 0.6).summary
    assert_allclose(float(state.ep_cost), s["cost_cny"], rtol=1e-4)
    assert_allclose(float(state.soc), s["soc_end"], atol=1e-5)


def test_soc_penalty_signs():
    assert float(E.soc_penalty(0.5)) == 0.0
    assert_allclose(float(E.soc_penalty(0.24)), 0.1 * 0.06 / 0.3, rtol=1e-5)   # positive below
    assert_allclose(float(E.soc_penalty(0.95)), 0.1 * 0.05 / (1 - 0.9), rtol=1e-5)  # paper


def test_decode_action_projection(veh):
    # At 20 km/h the engine cannot turn fast enough to close the clutch: projected to open.
    w_slow = (20 / 3.6) / veh.body.tyre_radius_m
    t, c, proj = X.decode_action(veh, w_slow, 1, jnp.array([0.0, 1.0]))
    assert float(c) == 0.0 and bool(proj)
    # Lowest 10 % of the parameter range: engine off.
    t, c, proj = X.decode_action(veh, w_slow, 0, jnp.array([-0.85, 0.0]))
    assert float(t) == 0.0 and not bool(proj)
    # Full parameter at 100 km/h with the clutch engaged: the engine's maximum there.
    w_fast = (100 / 3.6) / veh.body.tyre_radius_m
    t, c, _ = X.decode_action(veh, w_fast, 1, jnp.array([-1.0, 1.0]))
    w_e = w_fast * veh.transmission.engine_to_wheel_ratio
    assert float(c) == 1.0
    t_max = float(veh.engine.max_torque_curve_nm(w_e))
    assert_allclose(float(t), t_max, rtol=1e-5)
    # Clutch engaged always runs the engine: the lowest parameter is 10 % of T_max.
    t, c, _ = X.decode_action(veh, w_fast, 1, jnp.array([0.0, -1.0]))
    assert float(c) == 1.0
    assert_allclose(float(t), 0.1 * t_max, rtol=1e-5)


@pytest.mark.parametrize("x0", [-0.79, -0.5, 0.0, 0.5, 1.0])
def test_series_runs_at_or_above_its_minimum_power(veh, x0):
    """Just above the engine-off band the generator delivers SERIES_MIN_POWER_W, and the output
    rises with the parameter up to the table's maximum."""
    from phev_ems.powertrain import mechanics

    w = (30 / 3.6) / veh.body.tyre_radius_m
    t, c, _ = X.decode_action(veh, w, 0, jnp.array([x0, 0.0]))
    assert float(c) == 0.0 and float(t) > 0
    gen_w = -float(mechanics(veh, w, 0.0, t, 0.0).battery_power_w)  # demand 0: all to the battery
    lo = X.SERIES_MIN_POWER_W
    frac = (x0 + 1) / 2
    expect = lo + (frac - 0.1) / 0.9 * (61.8e3 - lo)
    assert gen_w == pytest.approx(expect, rel=0.03, abs=600)


def test_electricity_weight_and_shaped_reward(veh):
    """The reward's electricity weight is 1 at the top SOC, the equivalence factor at the low
    one and keeps rising below; the reward is -(cost + (w - 1) electricity - baseline) * scale."""
    from phev_ems.powertrain import step as pt_step
    from phev_ems.powertrain import step_cost_cny

    cyc = phev_ems.load_cycle("wltc")
    p = E.make_env_params(veh, cyc, E.EnvConfig(equivalence_factor=2.0, equivalence_soc_low=0.31,
                                                equivalence_soc_high=0.8))
    w = lambda soc: float(E.electricity_weight(p, jnp.float32(soc)))  # noqa: E731
    assert w(0.8) == pytest.approx(1.0) and w(0.9) == pytest.approx(1.0)
    assert w(0.31) == pytest.approx(2.0, rel=1e-6)
    assert w(0.555) == pytest.approx(1.5, rel=1e-5)
    assert w(0.25) > 2.0
    paper = E.make_env_params(veh, cyc)
    assert float(E.electricity_weight(paper, jnp.float32(0.2))) == 1.0
    t = 600   # a driving step of WLTC
    for soc in (0.35, 0.6):
        s = E.EnvState(jnp.asarray(t), jnp.float32(soc), jnp.float32(0), jnp.float32(0))
        for k, x in ((0, [-1.0, 0.0]), (0, [0.3, 0.0]), (1, [0.0, 0.2])):
            _, _, r, _, info = E.step(p, s, k, jnp.asarray(x, jnp.float32))
            torque, clutch, proj = X.decode_action(veh, p.wheel_speed_rad_per_s[t], k,
                                                   jnp.asarray(x))
            out = pt_step(veh, soc, p.wheel_speed_rad_per_s[t], p.demand_torque_nm[t], torque,
                          clutch, 1.0, False)   # the state's engine is off: a start is paid
            elec = float(step_cost_cny(veh, 0.0, out.batt.power_w, 1.0))
            pen = 0.05 * float(proj | ~out.feasible)
            expect = -(float(out.cost_cny) + (w(soc) - 1) * elec - float(p.baseline_cost_cny[t])
                       + pen) * 10.0
            assert float(r) == pytest.approx(expect, rel=1e-5, abs=1e-6)
            assert float(info["cost_cny"]) == pytest.approx(float(out.cost_cny), rel=1e-6)
    for bad in (dict(equivalence_factor=0.5), dict(equivalence_factor=float("nan")),
                dict(equivalence_soc_low=0.8, equivalence_soc_high=0.3),
                dict(equivalence_soc_low=0.0, equivalence_soc_high=0.8)):
        with pytest.raises(phev_ems.InputError):
            E.make_env_params(veh, cyc, E.EnvConfig(**bad))


def _tiny_agent(cfg):
    """Hand-set 1-unit networks: actor x = tanh(relu(sum obs) * [1, -1]),
    critic Q = relu(sum(inputs)) * [1, 2] + [0, 0.5]."""
    actor = [dict(w=jnp.ones((3, 1)), b=jnp.zeros(1)), dict(w=jnp.ones((1, 1)), b=jnp.zeros(1)),
             dict(w=jnp.array([[1.0, -1.0]]), b=jnp.zeros(2))]
    def critic(scale):
        return [dict(w=jnp.ones((5, 1)) * scale, b=jnp.zeros(1)),
                dict(w=jnp.ones((1, 1)), b=jnp.zeros(1)),
                dict(w=jnp.array([[1.0, 2.0]]), b=jnp.array([0.0, 0.5]))]
    critics = jax.tree_util.tree_map(lambda a, b: jnp.stack([a, b]), critic(1.0), critic(0.5))
    a_opt, c_opt = A.optimizers(cfg)
    return A.Agent(actor, critics, actor, critics, a_opt.init(actor), c_opt.init(critics),
                   jnp.asarray(0))


@pytest.mark.parametrize("bound", ["tanh", "inverting"])
def test_td_target_clipped_double_q_and_actor_loss_by_hand(bound):
    cfg = replace(A.Config(), algo="pdqn-td3", policy_noise=0.0, bound=bound)  # exact y
    squash = np.tanh if bound == "tanh" else (lambda v: np.clip(v, -1, 1))  # noqa: E731
    ag = _tiny_agent(cfg)
    obs = jnp.array([[0.5, 0.2, 0.3]])
    nxt = jnp.array([[0.1, 0.1, 0.2]])
    batch = A.Batch(obs, jnp.array([1]), jnp.array([[0.2, -0.4]]), jnp.array([-1.5]), nxt,
                    jnp.array([0.0]))
    # Hand computation.
    s_next = 0.4
    x_next = squash(np.array([s_next, -s_next]))
    h1 = max(s_next + x_next.sum(), 0)          # critic 1 hidden
    h2 = max(0.5 * (s_next + x_next.sum()), 0)  # critic 2 hidden
    q1 = np.array([h1, 2 * h1 + 0.5])
    q2 = np.array([h2, 2 * h2 + 0.5])
    y = -1.5 + cfg.gamma * np.max(np.minimum(q1, q2))
    assert_allclose(float(A.td_target(cfg, ag, batch, jax.random.PRNGKey(0))[0]), y, rtol=1e-5)
    # Done masks the bootstrap.
    b_done = batch._replace(done=jnp.array([1.0]))
    assert_allclose(float(A.td_target(cfg, ag, b_done, jax.random.PRNGKey(0))[0]), -1.5)
    # Critic loss: both critics on the taken action k = 1 with the stored x.
    inp = 1.0 + 0.2 - 0.4
    qa = 2 * max(inp, 0) + 0.5
    qb = 2 * max(0.5 * inp, 0) + 0.5
    loss, _ = A.critic_loss(ag.critics, cfg, batch, jnp.array([y]))
    assert_allclose(float(loss), (qa - y) ** 2 + (qb - y) ** 2, rtol=1e-5)
    # Actor loss: -sum_k Q_1(s, k, x(s)).
    x = squash(np.array([1.0, -1.0]))
    h = max(1.0 + x.sum(), 0)
    assert_allclose(float(A.actor_loss(ag.actor, ag.critics, cfg, obs)), -(h + 2 * h + 0.5),
                    rtol=1e-5)


def test_pdqn_single_critic_and_mpdqn_passes():
    assert A.init_agent(replace(A.Config(), algo="pdqn"), jax.random.PRNGKey(0)).critics[0]["w"].shape[0] == 1
    cfg = replace(A.Config(), algo="mp-dqn", action_modes=2)   # the paper's clutch actions
    ag = A.init_agent(cfg, jax.random.PRNGKey(0))
    c1 = A.first_critic(ag.critics)
    obs = jnp.array([[0.3, 0.1, 0.5]])
    # Q_0 must not depend on x_1 and Q_1 not on x_0.
    q_a = A.critic_apply(c1, obs, jnp.array([[0.2, -0.7]]), True)
    q_b = A.critic_apply(c1, obs, jnp.array([[0.2, 0.9]]), True)
    q_c = A.critic_apply(c1, obs, jnp.array([[-0.5, -0.7]]), True)
    assert_allclose(q_a[0, 0], q_b[0, 0], rtol=1e-6)
    assert_allclose(q_a[0, 1], q_c[0, 1], rtol=1e-6)
    assert not np.allclose(q_a[0, 1], q_b[0, 1])


SHORT = dict(cycle="nedc", repeat=1, total_steps=4 * 1180, chunk_steps=1180, learning_starts=256,
             buffer_size=20_000, epsilon_decay_steps=2000)


def test_seeded_determinism_save_load_and_resume(veh, tmp_path):
    cfg = A.configure(A.Config(), **SHORT)
    a = train_seed(cfg, veh, tmp_path / "a", progress=False)
    b = train_seed(cfg, veh, tmp_path / "b", progress=False)
    assert a["eval"]["0.8"]["cost_cny"] == pytest.approx(b["eval"]["0.8"]["cost_cny"], rel=1e-9)
    # Interrupted after 2 chunks, resumed: same final numbers as uninterrupted.
    r = train_seed(cfg, veh, tmp_path / "c", progress=False, stop_after_chunks=2)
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
    cfg = A.configure(A.Config(), **SHORT)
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


def test_configure_routes_settings_and_rejects_unknown():
    cfg = A.configure(A.Config(), cycle="nedc", gamma=0.7)
    assert cfg.env.cycle == "nedc" and cfg.gamma == 0.7
    assert cfg.env.equivalence_factor == 2.0 and A.Config().env.cycle == "wltc"
    with pytest.raises(phev_ems.InputError, match="did you mean 'gamma'"):
        A.configure(A.Config(), gama=0.7)


def test_bad_policy_file(tmp_path):
    bad = tmp_path / "x.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(phev_ems.InputError):
        load_policy(bad)
    with pytest.raises(phev_ems.InputError):
        load_policy(tmp_path / "missing.npz")
    # A file of an older format (different action decoding) or with networks of the wrong size.
    import json

    ok = A.init_agent(A.Config(), jax.random.PRNGKey(0))
    good = save_policy(tmp_path / "good.npz", PolicyStrategy(ok.actor, A.first_critic(ok.critics)))
    with np.load(good) as d:
        arrays = {k: d[k] for k in d.files}
    meta = json.loads(str(arrays["meta"]))
    np.savez(tmp_path / "old.npz", **{**arrays, "meta": np.asarray(json.dumps(
        {**meta, "format": "phev-ems-pdqn-policy-v1"}))})
    with pytest.raises(phev_ems.InputError, match="retrain"):
        load_policy(tmp_path / "old.npz")
    np.savez(tmp_path / "wide.npz", **{**arrays, "actor/0/w": np.zeros((4, 64), np.float32)})
    with pytest.raises(phev_ems.InputError, match="shapes"):
        load_policy(tmp_path / "wide.npz")


def test_short_training_learns(veh, tmp_path):
    """A real learning check: ~10k steps on NEDC cut the deterministic evaluation score (cost plus
    unmet demand and SOC-below-window penalties) clearly below the untrained policy's."""
    from phev_ems.rl.train import evaluate, policy_of, selection_score

    cfg = A.configure(A.Config(), cycle="nedc", repeat=1, total_steps=8 * 1180, chunk_steps=1180,
                      learning_starts=512, buffer_size=20_000, epsilon_decay_steps=4000, seed=1)
    cyc = phev_ems.load_cycle("nedc")
    params = E.make_env_params(veh, cyc, E.EnvConfig(reward_scale=cfg.env.reward_scale))
    untrained = evaluate(veh, policy_of(cfg, A.init_train_state(cfg, params)), cyc)
    before = np.mean([selection_score(untrained[s]) for s in (0.8, 0.3)])
    train_seed(cfg, veh, tmp_path / "run", progress=False)
    trained = evaluate(veh, load_policy(tmp_path / "run" / "best_policy.npz"), cyc)
    after = np.mean([selection_score(trained[s]) for s in (0.8, 0.3)])
    assert after < 0.8 * before, (before, after)
    assert all(trained[s]["shortfall_s"] == 0 for s in (0.8, 0.3))


def test_three_action_modes_map_onto_the_env_action(veh):
    """action_modes=3: EV, series and clutch engaged as the agent's discrete actions, mapped onto
    the environment's Tuple(Discrete(2), Box(2)) action."""
    w = (100 / 3.6) / veh.body.tyre_radius_m
    x = jnp.array([-1.0, 0.4])
    k, xe = X.to_env_action(3, jnp.asarray(0), x)                  # EV
    t, c, _ = X.decode_action(veh, w, k, xe)
    assert int(k) == 0 and float(t) == 0.0
    k, xe = X.to_env_action(3, jnp.asarray(1), x)                  # series at its lowest power
    t, c, _ = X.decode_action(veh, w, k, xe)
    assert int(k) == 0 and float(c) == 0.0 and float(t) > 0
    t_lo = float(veh.engine.series_torque_by_power_nm(X.SERIES_MIN_POWER_W))
    assert float(t) == pytest.approx(t_lo, rel=1e-3)
    k, xe = X.to_env_action(3, jnp.asarray(1), jnp.array([1.0, 0.0]))   # series, full power
    assert float(xe[0]) == pytest.approx(1.0)
    k, xe = X.to_env_action(3, jnp.asarray(2), x)                  # clutch engaged, x_1
    assert int(k) == 1 and float(xe[1]) == pytest.approx(0.4)
    k2, xe2 = X.to_env_action(2, jnp.asarray(1), x)                # 2 modes: unchanged
    assert int(k2) == 1 and np.array_equal(np.asarray(xe2), np.asarray(x))
    # Multi-pass masks: EV sees no parameter, series only x_0, clutch only x_1.
    cfg = replace(A.Config(), action_modes=3, algo="mp-dqn")
    agent = A.init_agent(cfg, jax.random.PRNGKey(0))
    c1 = A.first_critic(agent.critics)
    obs = jnp.array([0.5, 0.2, 0.5])
    q = lambda xx: A.critic_apply(c1, obs, jnp.asarray(xx), True)  # noqa: E731
    a, b, d = q([0.3, -0.2]), q([-0.9, -0.2]), q([0.3, 0.7])
    assert q([0.3, -0.2]).shape == (3,)
    assert float(a[0]) == float(b[0]) == float(d[0])               # EV: no parameter
    assert float(a[1]) != float(b[1]) and float(a[1]) == float(d[1])
    assert float(a[2]) == float(b[2]) and float(a[2]) != float(d[2])
    with pytest.raises(phev_ems.InputError):
        replace(A.Config(), action_modes=4).validate()


def test_inverting_gradients_never_vanish_at_a_bound_and_push_back_beyond():
    """bound="inverting": at the lower bound with Q rising in x_0 the full gradient remains
    (tanh, saturated there, passes almost none); beyond the upper bound it pushes x_0 back."""
    a = 2.0   # Q_k = a x_0 + const for both k (ReLU unit kept positive by its bias)
    critic = [dict(w=jnp.array([[0.0], [0.0], [0.0], [a], [0.0]]), b=jnp.array([10.0])),
              dict(w=jnp.array([[1.0, 1.0]]), b=jnp.array([-10.0, -10.0]))]
    critics = jax.tree_util.tree_map(lambda c: c[None], critic)
    obs = jnp.zeros((4, 3))

    def grad_b0(bound, b0):
        actor = [dict(w=jnp.zeros((3, 2)), b=jnp.array([b0, 0.0]))]   # x = bias, one layer
        cfg = replace(A.Config(), bound=bound)
        _, g = A.actor_loss_and_grad(actor, critics, cfg, obs)
        return float(g[0]["b"][0])

    # Loss = -sum_k Q = -2 a x_0: d loss / d x_0 = -2 a (both k's heads).
    assert grad_b0("inverting", -1.0) == pytest.approx(-2 * a * 1.0)           # scale (1-p)/2 = 1
    assert grad_b0("inverting", 0.0) == pytest.approx(-2 * a * 0.5)
    assert grad_b0("inverting", 1.2) == pytest.approx(-2 * a * -0.1)           # pushed back down
    assert abs(grad_b0("tanh", -5.0)) < 1e-3 * abs(grad_b0("inverting", -1.0))
    # Acting clips the unsquashed parameters into [-1, 1].
    x = A.actor_apply([dict(w=jnp.zeros((3, 2)), b=jnp.array([1.7, -0.3]))], obs[0], "inverting")
    assert np.allclose(np.asarray(x), [1.0, -0.3])


def _perturbed(tree, scale=1.7, shift=0.3):
    return jax.tree_util.tree_map(lambda a: a * scale + shift, tree)


@pytest.mark.parametrize("online", ["actor", "critics", "both"])
def test_td_target_reads_the_target_networks_not_the_online_ones(online):
    """The hand-computed TD target of the tiny agent (its target networks), with ONLINE networks
    made different: reading the online actor or critics instead of the targets fails."""
    cfg = replace(A.Config(), algo="pdqn-td3", policy_noise=0.0, bound="tanh")
    ag = _tiny_agent(cfg)
    if online in ("actor", "both"):
        ag = ag._replace(actor=_perturbed(ag.actor))
    if online in ("critics", "both"):
        ag = ag._replace(critics=_perturbed(ag.critics))
    batch = A.Batch(jnp.array([[0.5, 0.2, 0.3]]), jnp.array([1]), jnp.array([[0.2, -0.4]]),
                    jnp.array([-1.5]), jnp.array([[0.1, 0.1, 0.2]]), jnp.array([0.0]))
    s_next = 0.4
    x_next = np.tanh(np.array([s_next, -s_next]))
    h1 = max(s_next + x_next.sum(), 0)
    h2 = max(0.5 * (s_next + x_next.sum()), 0)
    y = -1.5 + cfg.gamma * np.max(np.minimum([h1, 2 * h1 + 0.5], [h2, 2 * h2 + 0.5]))
    key = jax.random.PRNGKey(0)
    assert_allclose(float(A.td_target(cfg, ag, batch, key)[0]), y, rtol=1e-5)
    # The perturbation matters: as target networks, the online ones give another y.
    swapped = ag._replace(actor_target=ag.actor, critics_target=ag.critics)
    assert abs(float(A.td_target(cfg, swapped, batch, key)[0]) - y) > 1e-3


@pytest.mark.parametrize("soc, side", [(0.25, "low"), (0.95, "high")])
def test_reward_carries_the_active_soc_penalty(veh, soc, side):
    """Below SOC_l = 0.3 and above SOC_h = 0.9 the reward loses p_max (SOC_l - SOC') / SOC_l
    and p_max (SOC' - SOC_h) / (1 - SOC_h) respectively (times the reward scale)."""
    from phev_ems.defaults import POWER_TOL_W, TORQUE_TOL_NM
    from phev_ems.powertrain import step as pt_step

    cyc = phev_ems.load_cycle("wltc")
    p = E.make_env_params(veh, cyc)                     # the paper's reward: weight 1
    t, k, x = 600, 0, jnp.asarray([-1.0, 0.0], jnp.float32)   # EV on a driving step
    s = E.EnvState(jnp.asarray(t), jnp.float32(soc), jnp.float32(0), jnp.float32(0))
    _, _, r, _, _ = E.step(p, s, k, x)
    torque, clutch, proj = X.decode_action(veh, p.wheel_speed_rad_per_s[t], k, x)
    out = pt_step(veh, soc, p.wheel_speed_rad_per_s[t], p.demand_torque_nm[t], torque, clutch,
                  1.0, s.engine_on)
    soc_next = float(out.batt.soc_next)
    pen_soc = (0.1 * (0.3 - soc_next) / 0.3 if side == "low"
               else 0.1 * (soc_next - 0.9) / (1 - 0.9))
    assert pen_soc > 0
    unmet = (float(out.mech.shortfall_nm) > TORQUE_TOL_NM) | (float(out.batt.shortfall_w)
                                                              > POWER_TOL_W)
    pen = 0.05 * float(bool(proj) | (not bool(out.feasible))) + 0.5 * float(unmet)
    no_soc = -(float(out.cost_cny) - float(p.baseline_cost_cny[t]) + pen) * p.reward_scale
    assert float(r) == pytest.approx(no_soc - pen_soc * p.reward_scale, rel=1e-5, abs=1e-6)
    assert float(r) < no_soc


def test_fuel_of_a_two_second_cycle_by_hand(veh):
    """2 s at 90 km/h, clutch engaged, 60 N m: fuel = 2 s x the bilinear fuel map at the engine
    speed v / r_tyre x ratio, plus one start's fuel, over the fuel density."""
    from scipy.interpolate import RegularGridInterpolator

    from phev_ems.cycles import cycle_from_arrays

    cyc = cycle_from_arrays("flat90", [0.0, 1.0, 2.0], [90.0, 90.0, 90.0])
    torque = 60.0
    res = phev_ems.simulate(veh, cyc, phev_ems.ActionSequence.from_arrays([torque] * 2, [1.0] * 2),
                            0.6)
    assert np.all(res.trajectory["engine_torque_nm"] == torque)
    w_e = 90 / 3.6 / veh.body.tyre_radius_m * veh.transmission.engine_to_wheel_ratio
    t = veh.engine.fuel_rate_g_per_s
    fmap = RegularGridInterpolator((np.asarray(t.x, float), np.asarray(t.y, float)),
                                   np.asarray(t.values, float))
    rate_g_per_s = float(fmap([w_e, torque])[0])
    start_g = float(veh.engine.start_fuel_g)   # the engine starts once, on the first step
    fuel_l = (2 * 1.0 * rate_g_per_s + start_g) / 1000.0 / veh.engine.fuel_density_kg_per_l
    assert res.summary["fuel_l"] == pytest.approx(fuel_l, rel=1e-6)
    assert res.summary["fuel_l"] > 0
