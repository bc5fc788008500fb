"""PDQN-TD3: environment contract, algorithm pieces against hand computations, policy files
(the training runs themselves are in test_rl_training.py)."""

from dataclasses import replace

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import TINY_TRAIN, bursty_cycle
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

import phev_ems
from phev_ems.rl import actions as X
from phev_ems.rl import env as E
from phev_ems.rl import pdqn_td3 as A
from phev_ems.rl.policy import PolicyStrategy, load_policy, save_policy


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
    cfg = A.configure(A.Config(), algo="mp-dqn", action_modes=2,   # the paper's clutch actions
                      observation="paper")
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


def test_configure_routes_settings_and_rejects_unknown():
    cfg = A.configure(A.Config(), cycle="nedc", gamma=0.7)
    assert cfg.env.cycle == "nedc" and cfg.gamma == 0.7
    assert cfg.env.equivalence_factor == 2.0 and A.Config().env.cycle == "wltc"
    with pytest.raises(phev_ems.InputError, match="did you mean 'gamma'"):
        A.configure(A.Config(), gama=0.7)


def test_policy_networks_online_or_target():
    """policy_of takes the online networks, or with policy_networks "target" the target ones
    (their critic as policy_critic says: the twins' mean by default); any other value is
    refused."""
    from types import SimpleNamespace

    from phev_ems.rl.train import policy_of

    cfg = A.Config()
    ag = A.init_agent(cfg, jax.random.PRNGKey(0))
    ag = ag._replace(actor_target=jax.tree_util.tree_map(lambda a: a + 1.0, ag.actor),
                     critics_target=jax.tree_util.tree_map(lambda a: a - 1.0, ag.critics))
    ts = SimpleNamespace(agent=ag)
    for networks, actor, critics in (("online", ag.actor, ag.critics),
                                     ("target", ag.actor_target, ag.critics_target)):
        pol = policy_of(A.configure(cfg, policy_networks=networks), ts)
        for got, want in ((pol.actor, actor), (pol.critic, A.mean_critic(critics))):
            assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(got),
                                                            jax.tree_util.tree_leaves(want)))
    with pytest.raises(phev_ems.InputError, match="unknown policy_networks 'average'"):
        replace(cfg, policy_networks="average").validate()


def _np_mlp(params, x):
    """The critics' forward pass in plain numpy (float64): the reference."""
    for layer in params[:-1]:
        x = np.maximum(x @ layer["w"] + layer["b"], 0.0)
    return x @ params[-1]["w"] + params[-1]["b"]


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 3), hidden=st.sampled_from([1, 5, 16]),
       modes=st.sampled_from([2, 3]))
def test_mean_critic_is_the_mean_of_the_critics(seed, n, hidden, modes):
    """mean_critic: one network whose values are the mean of the stacked critics' (n of them,
    of widths from 1 to 16), at any input; one critic is itself. (Three widths, not every one:
    each new shape compiles JAX's operations again; the critics and the reference are numpy's.)"""
    rng = np.random.default_rng(seed)
    sizes = [9, hidden, hidden, modes]
    critics = [dict(w=rng.uniform(-1, 1, (n, a, b)).astype(np.float32) / np.sqrt(a),
                    b=rng.uniform(-1, 1, (n, b)).astype(np.float32) / np.sqrt(a))
               for a, b in zip(sizes[:-1], sizes[1:])]
    x = (3.0 * rng.standard_normal((17, 9))).astype(np.float32)
    want = np.mean([_np_mlp([{k: v[i].astype(np.float64) for k, v in layer.items()}
                             for layer in critics], x.astype(np.float64)) for i in range(n)],
                   axis=0)
    stacked = jax.tree_util.tree_map(jnp.asarray, critics)
    merged = A.mean_critic(stacked)
    got = np.asarray(A.mlp(merged, x))
    assert got.shape == want.shape == (17, modes)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    if n == 1:
        assert all(np.array_equal(a, b) for a, b in zip(
            jax.tree_util.tree_leaves(merged),
            jax.tree_util.tree_leaves(A.first_critic(stacked))))


def test_policy_critic_first_or_mean(tmp_path):
    """policy_critic "first" acts and saves with Q_1 (the paper's), "mean" (the default) with
    the twins' mean; the policy file holds one network either way and loads back; any other
    value is refused."""
    from types import SimpleNamespace

    from phev_ems.rl.train import policy_of

    cfg = A.Config()
    assert cfg.policy_critic == "mean"
    ag = A.init_agent(cfg, jax.random.PRNGKey(3))
    ts = SimpleNamespace(agent=ag)
    obs = jax.random.uniform(jax.random.PRNGKey(4), (64, cfg.obs_dim))
    x = A.actor_apply(ag.actor, obs, cfg.bound)
    q = np.asarray(A.critics_apply(ag.critics, obs, x, False))
    for how, want in (("first", q[0]), ("mean", q.mean(axis=0))):
        c = A.configure(cfg, policy_critic=how)
        pol = policy_of(c, ts)
        np.testing.assert_allclose(np.asarray(A.critic_apply(pol.critic, obs, x, False)), want,
                                   rtol=1e-5, atol=1e-6)
        k, _ = A.greedy(c, ag.actor, A.policy_critic(c, ag.critics), obs)
        assert np.array_equal(np.asarray(k), want.argmax(axis=-1))
        back = load_policy(save_policy(tmp_path / f"{how}.npz", pol))
        np.testing.assert_array_equal(np.asarray(A.critic_apply(back.critic, obs, x, False)),
                                      np.asarray(A.critic_apply(pol.critic, obs, x, False)))
    with pytest.raises(phev_ems.InputError, match="unknown policy_critic 'min'"):
        replace(cfg, policy_critic="min").validate()


def test_critics_may_have_a_width_of_their_own(tmp_path):
    """Config.critic_hidden sets the critics' width (None: ``hidden``, the actor's; 128 in
    the defaults); the policy, one network of the twins' mean, saves and loads with it; 0 is
    refused."""
    cfg = A.configure(A.Config(), critic_hidden=24)
    ag = A.init_agent(cfg, jax.random.PRNGKey(1))
    assert [layer["w"].shape for layer in ag.actor] == [(7, 64), (64, 64), (64, 2)]
    assert [layer["w"].shape for layer in ag.critics] == [(2, 9, 24), (2, 24, 24), (2, 24, 3)]
    same = A.init_agent(A.configure(A.Config(), critic_hidden=None), jax.random.PRNGKey(1))
    assert [layer["w"].shape[1:] for layer in same.critics] == [(9, 64), (64, 64), (64, 3)]
    default = A.init_agent(A.Config(), jax.random.PRNGKey(1))   # 128 since stop 32
    assert [layer["w"].shape[1:] for layer in default.critics] == [(9, 128), (128, 128),
                                                                     (128, 3)]
    pol = PolicyStrategy(ag.actor, A.mean_critic(ag.critics), observation="trip")
    back = load_policy(save_policy(tmp_path / "c24.npz", pol))
    obs = jax.random.uniform(jax.random.PRNGKey(2), (32, 7))
    for a, b in zip(A.greedy(cfg, pol.actor, pol.critic, obs),
                    A.greedy(cfg, back.actor, back.critic, obs)):
        assert np.array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(phev_ems.InputError, match="critic_hidden must be >= 1"):
        replace(cfg, critic_hidden=0).validate()


def test_bad_policy_file(tmp_path):
    bad = tmp_path / "x.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(phev_ems.InputError):
        load_policy(bad)
    with pytest.raises(phev_ems.InputError):
        load_policy(tmp_path / "missing.npz")
    # A file of an older format (different action decoding) or with networks of the wrong size.
    import json

    ok = A.init_agent(A.configure(A.Config(), observation="paper"), jax.random.PRNGKey(0))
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
    cfg = A.configure(A.Config(), action_modes=3, algo="mp-dqn", observation="paper")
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
        cfg = replace(A.Config(), bound=bound, actor_grad="all")   # P-DQN's sum over heads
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
# --------------------------------------------------------------------------- trip observation,
# engine state, trip-based reward weight, vectorized environments


def test_trip_observation_distances_exact_on_nedc(veh):
    """observation="trip": distance so far and trip distance are the cycle's (hand-summed from
    the speed trace), the energy per remaining km is (SOC - 0.3) E / remaining km, the last input
    is the engine state before the step, and the simulator's PolicyStrategy builds the same
    distances from whole-cycle arrays."""
    cyc = phev_ems.load_cycle("nedc")
    p = E.make_env_params(veh, cyc, E.EnvConfig(observation="trip"))
    v = np.asarray(cyc.speed_mps, float)
    step_m = 0.5 * (v[1:] + v[:-1]) * cyc.dt_s          # trapezoid: the step-mean speed x dt
    total = float(step_m.sum())
    assert total == pytest.approx(cyc.distance_m, rel=1e-12)
    assert total == pytest.approx(11_023, rel=2e-3)        # NEDC: 11.02 km
    state, obs = E.reset(p, jax.random.PRNGKey(0), 0.7)
    assert obs.shape == (7,)
    assert_allclose(np.asarray(obs[3:5]), [total / 1e5, 0.0], rtol=1e-6)
    assert float(obs[6]) == 0.0                            # the engine is off at the start
    stepf = jax.jit(E.step)
    for t in range(400):
        state, obs, *_ = stepf(p, state, 0, jnp.asarray([-1.0, 0.0]))
    done_m = float(step_m[:400].sum())
    assert done_m > 1000                                   # the car has moved
    assert float(obs[4]) * 1e5 == pytest.approx(done_m, rel=1e-5)
    assert float(obs[3]) * 1e5 == pytest.approx(total, rel=1e-6)
    e = (float(state.soc) - 0.3) * veh.battery.energy_kwh / ((total - done_m) / 1000)
    assert float(obs[5]) == pytest.approx(e / 0.2, rel=1e-4)
    assert float(obs[6]) == 0.0 and not bool(state.engine_on)   # EV all along
    assert_allclose(np.asarray(obs[:3]), np.asarray(E.observe(p.speed_mps[400],
                                                               p.demand_torque_nm[400],
                                                               state.soc)), rtol=1e-6)
    # Series (engine on): the next observation says the engine ran; EV again: it is off.
    state, obs, *_ = stepf(p, state, 0, jnp.asarray([1.0, 0.0]))
    assert bool(state.engine_on) and float(obs[6]) == 1.0
    state, obs, *_ = stepf(p, state, 0, jnp.asarray([-1.0, 0.0]))
    assert not bool(state.engine_on) and float(obs[6]) == 0.0
    # The paper's observation is unchanged: 3 values.
    _, o3 = E.reset(E.make_env_params(veh, cyc), jax.random.PRNGKey(0), 0.7)
    assert o3.shape == (3,)
    # The policy at simulation time: same distances from prepare().
    cfg = A.configure(A.Config(), observation="trip")
    ag = A.init_agent(cfg, jax.random.PRNGKey(0))
    pol = PolicyStrategy(ag.actor, A.first_critic(ag.critics), observation="trip")
    from phev_ems.simulation import cycle_arrays
    ca = cycle_arrays(veh, cyc)
    from phev_ems.strategies import Observation
    n = ca.speed_mps.shape[0]
    whole = Observation(jnp.arange(n), jnp.asarray(ca.speed_mps, jnp.float32), None, None, None,
                        None, None, ca.dt_s)
    prep = pol.prepare(veh, whole)
    assert float(prep["distance_m"][400]) == pytest.approx(done_m, rel=1e-5)
    assert float(prep["trip_m"][400]) == pytest.approx(total, rel=1e-5)
    assert float(prep["distance_m"][0]) == 0.0
    with pytest.raises(phev_ems.InputError):
        E.make_env_params(veh, cyc, E.EnvConfig(observation="future"))
    env = E.DMiEnv(cycle="nedc", repeat=1, observation="trip")
    o, _ = env.reset(seed=0)
    assert env.observation_space.shape == (7,) and env.observation_space.contains(o)
    # The Gymnasium default stays the paper's observation and reward.
    paper = E.DMiEnv(cycle="nedc", repeat=1)
    assert paper.observation_space.shape == (3,)
    assert paper.params.trip_gain == 0.0 and paper.params.floor_gain == 0.0
    assert paper.params.equivalence_factor == 1.0
    assert paper.params.reserve_soc == X.RESERVE_SOC
    assert E.DMiEnv(cycle="nedc", repeat=1, reserve_soc=0.0).params.reserve_soc == 0.0


@pytest.mark.parametrize("min_on_s, charge_band, reserve_soc", [
    (0.0, 0.0, X.RESERVE_SOC), (20.0, 0.0, X.RESERVE_SOC), (0.0, 0.04, X.RESERVE_SOC),
    (0.0, 0.0, 0.0)])
def test_trip_policy_in_the_simulator_sees_what_the_env_shows(veh, min_on_s, charge_band,
                                                              reserve_soc):
    """A trip policy driven through the environment (greedy actions from the environment's
    observations) and through simulate() (observations from PolicyStrategy.act, the engine state
    from obs.engine_on) takes the same actions: the same SOC trace and cost, engine starts
    included; with a minimum on-time (min_on_s 20) both hold the engine on for 20 s after each
    start; with the charging hysteresis (charge_band 0.04, from SOC0 0.32) both keep the first
    started engine charging at its most efficient series power up to SOC 0.35; with no charge
    reserve (reserve_soc 0, a policy that always asks for EV, from SOC0 0.302, inside the
    default reserve band) both let the EV steps draw on the battery down to the floor, which the
    default reserve would not, and the car follows the trace either way."""
    cyc = phev_ems.load_cycle("nedc")
    cfg = A.configure(A.Config(), observation="trip", min_on_s=min_on_s, trip_start_max=0.0,
                      charge_band=charge_band, reserve_soc=reserve_soc)
    soc0 = 0.32 if charge_band else 0.302 if reserve_soc == 0 else 0.6
    # Hand-set one-layer networks: series (x_0 = 0.5) when the engine was off before the step,
    # EV when it was on (the engine input, index 6, decides), so the engine starts every other
    # step, and only if obs.engine_on reaches the policy as the environment shows it.
    actor = [dict(w=jnp.zeros((7, 2)), b=jnp.array([0.5, 0.0]))]
    w = jnp.zeros((9, 3)).at[6].set(jnp.array([1.0, -1.0, 0.0]))
    critic = [dict(w=w, b=jnp.array([0.0, 0.5, -10.0]))]
    if reserve_soc == 0:   # EV always: only the reserve rule or the step's projection start it
        critic = [dict(w=jnp.zeros((9, 3)), b=jnp.array([1.0, 0.0, -10.0]))]
    pol = PolicyStrategy(actor, critic, observation="trip", min_on_s=min_on_s,
                         charge_band=charge_band, reserve_soc=reserve_soc)
    p = E.make_env_params(veh, cyc, cfg.env)

    def run(carry, _):
        s, o = carry
        k, x = A.greedy(cfg, pol.actor, pol.critic, o)
        s, o, _, _, info = E.step(p, s, *X.to_env_action(cfg.action_modes, k, x))
        return (s, o), (info["soc"], info["cost_cny"], s.engine_on)

    s0, o0 = E.reset(p, jax.random.PRNGKey(0), soc0)
    _, (soc, cost, on) = jax.jit(lambda c: jax.lax.scan(run, c, None, length=p.n_steps))((s0, o0))
    res = phev_ems.simulate(veh, cyc, pol, soc0)
    assert_allclose(np.asarray(soc), np.asarray(res.trajectory["soc_next"]), atol=1e-5)
    assert float(np.sum(cost)) == pytest.approx(res.summary["cost_cny"], rel=1e-4)
    starts = int(np.sum(np.diff(np.concatenate([[0], np.asarray(on).astype(int)])) == 1))
    assert starts == res.summary["engine_starts"]
    if reserve_soc == 0:
        # Below the default band the EV steps draw on the battery: the SOC goes lower than the
        # default reserve lets it, never below the floor, and the car follows the trace.
        kept = phev_ems.simulate(veh, cyc, replace(pol, reserve_soc=X.RESERVE_SOC), soc0)
        low = float(np.min(np.asarray(res.trajectory["soc_next"])))
        assert veh.battery.soc_min - 1e-6 <= low < veh.battery.soc_min + 1e-3
        assert res.summary["shortfall_s"] == 0 == kept.summary["shortfall_s"]
        assert float(np.min(np.asarray(kept.trajectory["soc_next"]))) > low + 1e-3
    if charge_band:  # the first run: started at step 0 below 0.35, it charges until 0.35
        top = veh.battery.soc_min + X.RESERVE_SOC + charge_band
        on_steps = np.asarray(res.trajectory["engine_torque_nm"]) > 0
        end = int(np.argmin(on_steps))          # the first engine-off step
        soc_next = np.asarray(res.trajectory["soc_next"])
        assert end > 10 and soc_next[end - 2] < top <= soc_next[end - 1] + 1e-6
        efficient = float(X.series_torque_nm(veh, X.charge_level(veh)))
        held = np.asarray(res.trajectory["engine_torque_nm"])[1:end]
        clutch = np.asarray(res.trajectory["clutch"])[1:end]
        assert np.all(clutch == 0) and np.allclose(held, efficient, atol=1e-3)
        assert np.all(np.diff(soc_next[:end]) > 0)       # charging all the way
    elif min_on_s == 0 and reserve_soc:
        assert starts > 0.3 * p.n_steps
    elif min_on_s:   # runs of 20 s (a start, then held 19 more steps), one step off, the next start
        on_steps = np.asarray(res.trajectory["engine_torque_nm"]) > 0
        edges = np.flatnonzero(np.diff(np.r_[0, on_steps.astype(int), 0]))
        runs = edges[1::2] - edges[::2]
        assert np.all(runs[:-1] == 20) and abs(starts - p.n_steps / 21) <= 2


def test_history_observation_is_the_mean_speed_of_the_past_minutes(veh):
    """observation="history": the trip observation's seven, then the mean step speed of the last
    60 and 300 s up to and including the step (never before the trip's start), / 40 m/s; a trip
    started inside the cycle has no past before its start. A history policy (series while the
    last minute's mean speed is above 36 km/h, EV below) takes the same actions through the
    environment and through simulate(), whose PolicyStrategy builds the means from the whole
    cycle: the same SOC trace, cost and engine starts."""
    cyc = phev_ems.load_cycle("wltc")
    cfg = A.configure(A.Config(), observation="history")     # the agent's actions
    p = E.make_env_params(veh, cyc, E.EnvConfig(observation="history"))   # the whole cycle
    v = np.asarray(p.speed_mps, float)

    def past(t, window, start=0):
        return v[max(start, t + 1 - window):t + 1].mean() / 40.0

    assert E.HISTORY_WINDOWS_S == (60.0, 300.0) and E.obs_dim("history") == 9
    actor = [dict(w=jnp.zeros((9, 2)), b=jnp.array([0.5, 0.0]))]
    w = jnp.zeros((11, 3)).at[7].set(jnp.array([-1.0, 1.0, 0.0]))   # index 7: the last minute
    pol = PolicyStrategy(actor, [dict(w=w, b=jnp.array([0.0, -0.25, -10.0]))],
                         observation="history")

    @jax.jit
    def act_and_step(s, o):
        k, x = A.greedy(cfg, pol.actor, pol.critic, o)
        return E.step(p, s, *X.to_env_action(cfg.action_modes, k, x))

    state, obs = E.reset(p, jax.random.PRNGKey(0), 0.6)
    seen, soc, cost, on = {}, [], 0.0, []
    for t in range(p.n_steps):
        if t in (0, 1, 59, 60, 61, 299, 300, 1100):
            seen[t] = np.asarray(obs)
        state, obs, _, _, info = act_and_step(state, obs)
        soc.append(float(info["soc"]))
        cost += float(info["cost_cny"])
        on.append(bool(state.engine_on))
    for t, o in seen.items():
        assert o.shape == (9,)
        assert_allclose(o[7:], [past(t, 60), past(t, 300)], rtol=2e-5, atol=1e-6)
    assert seen[1100][7] != pytest.approx(seen[1100][8], rel=0.05)   # two different windows
    # The first seven are the trip observation's.
    trip = E.make_env_params(veh, cyc, E.EnvConfig(observation="trip"))
    assert_allclose(seen[0][:7], np.asarray(E.reset(trip, jax.random.PRNGKey(0), 0.6)[1]),
                    rtol=1e-6)
    # A trip started at step 900: its past begins there.
    s900 = state._replace(t=jnp.asarray(900), t0=jnp.asarray(900),
                          d0=jnp.float32(p.distance_m[900]), engine_on=jnp.asarray(False))
    o900 = E._obs_at(p, s900.t, s900.soc, False, s900.d0, 0, s900.t0)
    assert_allclose(np.asarray(o900[7:]), [v[900] / 40, v[900] / 40], rtol=2e-5)
    for _ in range(30):
        s900, o900, *_ = act_and_step(s900, o900)
    assert_allclose(np.asarray(o900[7:]), [past(930, 60, 900), past(930, 300, 900)], rtol=2e-5)
    # The simulator: the same means from prepare(), the same actions.
    res = phev_ems.simulate(veh, cyc, pol, 0.6)
    assert_allclose(np.asarray(soc), np.asarray(res.trajectory["soc_next"]), atol=1e-5)
    assert cost == pytest.approx(res.summary["cost_cny"], rel=1e-4)
    starts = int(np.sum(np.diff(np.concatenate([[0], np.asarray(on).astype(int)])) == 1))
    assert starts == res.summary["engine_starts"] and 3 <= starts < 100
    assert 0.2 < float(np.mean(on)) < 0.8
    env = E.DMiEnv(cycle="nedc", repeat=1, observation="history")
    o, _ = env.reset(seed=0)
    assert env.observation_space.shape == (9,) and env.observation_space.contains(o)


def test_runs_observation_is_the_engine_time_on_and_replays_through_simulate(veh):
    """observation="runs": the trip observation's seven, then the time the engine has run since
    its last start, to the previous step, / 60 s. A runs policy (series when the speed / 40 m/s
    is above 0.2 plus the run's minutes times 3, EV below: runs that stop by themselves) takes
    the same actions through the environment and through simulate(), whose PolicyStrategy
    counts the run in its state: the same SOC trace, cost and engine starts."""
    cyc = phev_ems.load_cycle("wltc")
    cfg = A.configure(A.Config(), observation="runs")
    p = E.make_env_params(veh, cyc, E.EnvConfig(observation="runs"))
    assert E.obs_dim("runs") == 8
    actor = [dict(w=jnp.zeros((8, 2)), b=jnp.array([0.5, 0.0]))]
    w = jnp.zeros((10, 3)).at[7, 0].set(3.0).at[0, 1].set(1.0)   # EV: 3 x run; series: speed
    pol = PolicyStrategy(actor, [dict(w=w, b=jnp.array([0.2, 0.0, -10.0]))], observation="runs")

    @jax.jit
    def act_and_step(s, o):
        k, x = A.greedy(cfg, pol.actor, pol.critic, o)
        return E.step(p, s, *X.to_env_action(cfg.action_modes, k, x))

    state, obs = E.reset(p, jax.random.PRNGKey(0), 0.6)
    soc, cost, on, runs_seen = [], 0.0, [], []
    run_s = 0.0                     # the engine's time on to the previous step, counted here
    for t in range(p.n_steps):
        assert obs.shape == (8,)
        runs_seen.append((float(obs[7]), min(run_s / 60.0, 5.0)))
        state, obs, _, _, info = act_and_step(state, obs)
        soc.append(float(info["soc"]))
        cost += float(info["cost_cny"])
        on.append(bool(state.engine_on))
        run_s = run_s + 1.0 if on[-1] else 0.0
    seen, counted = np.array(runs_seen).T
    assert_allclose(seen, counted, atol=1e-6)
    assert seen.max() > 5 / 60            # runs of several seconds were seen
    edges = np.flatnonzero(np.diff(np.r_[0, np.asarray(on).astype(int), 0]))
    lengths = edges[1::2] - edges[::2]
    assert len(lengths) >= 10 and lengths.max() <= 16 and lengths.min() < lengths.max()
    res = phev_ems.simulate(veh, cyc, pol, 0.6)
    assert_allclose(np.asarray(soc), np.asarray(res.trajectory["soc_next"]), atol=1e-5)
    assert cost == pytest.approx(res.summary["cost_cny"], rel=1e-4)
    assert res.summary["engine_starts"] == len(lengths)
    env = E.DMiEnv(cycle="nedc", repeat=1, observation="runs")
    o, _ = env.reset(seed=0)
    assert env.observation_space.shape == (8,) and env.observation_space.contains(o)


def test_charge_level_is_the_least_fuel_per_generated_kwh(veh):
    """charge_level: the series level of the least fuel per kWh of generator output, checked on
    a 4x finer grid of levels and against the ends of the series range; a bad charge_band is
    refused by the environment and in a policy file."""
    from phev_ems.powertrain import mechanics

    def g_per_kwh(level):
        t = X.series_torque_nm(veh, jnp.asarray(level, jnp.float32))
        z = jnp.zeros_like(t)
        m = mechanics(veh, z, z, t, z)
        return np.asarray(m.fuel_rate_g_per_s / m.generator_power_w * 3.6e6)

    best = X.charge_level(veh)
    fine = np.linspace(0.0, 1.0, 401)
    assert float(g_per_kwh(best)) <= float(np.min(g_per_kwh(fine))) * 1.002
    assert float(g_per_kwh(best)) < min(float(g_per_kwh(0.0)), float(g_per_kwh(1.0))) - 5.0
    for bad in (-0.01, 0.5, float("nan")):
        with pytest.raises(phev_ems.InputError, match="charge_band"):
            E.EnvConfig(charge_band=bad).validate()
        with pytest.raises(phev_ems.InputError, match="reserve_soc"):
            E.EnvConfig(reserve_soc=bad).validate()


def test_trip_electricity_weight_by_hand(veh):
    """trip_gain > 0: weight max(1, ef - gain e), e the energy above 0.31 per remaining km; it
    enters the reward as (w - 1) times the step's electricity cost."""
    from phev_ems.powertrain import step as pt_step
    from phev_ems.powertrain import step_cost_cny

    cyc = phev_ems.load_cycle("wltc")
    p = E.make_env_params(veh, cyc, E.EnvConfig(equivalence_factor=2.0, observation="trip",
                                                trip_gain=5.0, floor_gain=10.0))
    total = float(p.distance_m[-1])
    t = 600
    done_m = float(p.distance_m[t])
    for soc in (0.32, 0.35, 0.7):
        e = (soc - 0.31) * veh.battery.energy_kwh / ((total - done_m) / 1000)
        w = max(1.0, 2.0 - 5.0 * e) + 10.0 * max(0.31 - soc, 0.0)
        assert float(E.trip_electricity_weight(p, jnp.float32(soc), t)) == pytest.approx(w, rel=1e-5)
        s = E.EnvState(jnp.asarray(t), jnp.float32(soc), jnp.float32(0), jnp.float32(0),
                       jnp.asarray(False))
        x = jnp.asarray([-1.0, 0.0], jnp.float32)             # EV
        _, _, r, _, _ = E.step(p, s, 0, x)
        torque, clutch, _ = X.decode_action(veh, p.wheel_speed_rad_per_s[t], 0, x)
        out = pt_step(veh, soc, p.wheel_speed_rad_per_s[t], p.demand_torque_nm[t], torque,
                      clutch, 1.0, False)
        elec = float(step_cost_cny(veh, 0.0, out.batt.power_w, 1.0))
        pen = float(E.soc_penalty(out.batt.soc_next))
        expect = -(float(out.cost_cny) + (w - 1) * elec - float(p.baseline_cost_cny[t])
                   + pen) * 10
        assert float(r) == pytest.approx(expect, rel=1e-5, abs=1e-6)
    # Below the floor the weight rises by floor_gain per unit of SOC (the battery holds SOC >=
    # 0.3, so only the weight function itself sees SOC below it).
    e = (0.25 - 0.31) * veh.battery.energy_kwh / ((total - done_m) / 1000)
    assert float(E.trip_electricity_weight(p, jnp.float32(0.25), t)) == pytest.approx(
        max(1.0, 2.0 - 5.0 * e) + 10.0 * 0.06, rel=1e-5)
    # At a full battery far from the end the weight drops below the SOC-only weight; at 0.31 it
    # is the charge-sustaining ef.
    assert float(E.trip_electricity_weight(p, jnp.float32(0.31), t)) == pytest.approx(2.0)
    p0 = E.make_env_params(veh, cyc, E.EnvConfig(equivalence_factor=2.0, observation="trip"))
    assert float(E.trip_electricity_weight(p0, jnp.float32(0.6), t)) == pytest.approx(
        float(E.electricity_weight(p0, jnp.float32(0.6))))
    for bad in (dict(trip_gain=-1.0), dict(floor_gain=float("nan"))):
        with pytest.raises(phev_ems.InputError):
            E.make_env_params(veh, cyc, E.EnvConfig(**bad))


def test_vmapped_envs_equal_single_envs(veh):
    """Several environments stepped with vmap give exactly what each gives stepped alone, and
    the staggered reset starts environment i at step i n / n_envs."""
    cyc = phev_ems.load_cycle("nedc")
    p = E.make_env_params(veh, cyc, E.EnvConfig(equivalence_factor=2.0, observation="trip",
                                                trip_gain=5.0))
    n_envs = 4
    states, obs = A.reset_staggered(p, jax.random.PRNGKey(3), n_envs)
    assert np.array_equal(np.asarray(states.t), [i * p.n_steps // n_envs for i in range(4)])
    assert len(set(np.asarray(states.soc).tolist())) == 4                  # own SOC0 draws
    assert not np.asarray(states.engine_on).any()
    rng = np.random.default_rng(0)
    vstep = jax.jit(jax.vmap(lambda s, k, x: E.step(p, s, k, x)))
    sstep = jax.jit(E.step)
    singles = [jax.tree_util.tree_map(lambda a, i=i: a[i], states) for i in range(n_envs)]
    for i in range(n_envs):
        assert_allclose(np.asarray(obs[i]), np.asarray(E._obs_at(p, singles[i].t,
                                                                 singles[i].soc,
                                                                 singles[i].engine_on)),
                        rtol=1e-6, atol=1e-7)
    for _ in range(30):
        k = rng.integers(0, 2, n_envs).astype(np.int32)
        x = rng.uniform(-1, 1, (n_envs, 2)).astype(np.float32)
        states, obs, r, done, _ = vstep(states, jnp.asarray(k), jnp.asarray(x))
        for i in range(n_envs):
            singles[i], o, ri, di, _ = sstep(p, singles[i], int(k[i]), jnp.asarray(x[i]))
            assert_allclose(np.asarray(obs[i]), np.asarray(o), rtol=1e-6, atol=1e-7)
            assert float(r[i]) == pytest.approx(float(ri), rel=1e-5, abs=1e-7)
            assert float(states.soc[i]) == pytest.approx(float(singles[i].soc), abs=1e-7)
            assert int(states.t[i]) == int(singles[i].t) and bool(done[i]) == bool(di)
            assert bool(states.engine_on[i]) == bool(singles[i].engine_on)


def test_burst_reserve_follows_the_trace_after_a_burst(veh):
    """The reserve once a trip has asked for a burst (burst_reserve_soc): an EV-only policy with
    no reserve drains the battery to its floor on the cruise and misses demand at the second
    burst; with a burst reserve of 0.01 the first burst switches the reserve on, the engine
    covers the cruise below SOC 0.31, and the car follows the trace. Before the first burst the
    two drive alike; the environment takes the same actions as the simulator; and no built-in
    cycle asks for a burst (so the training on them is the same with the rule or without)."""
    from phev_ems.simulation import cycle_arrays

    cyc = bursty_cycle()
    ca = cycle_arrays(veh, cyc)
    power_w = ca.wheel_speed_rad_per_s * ca.demand_torque_nm
    limit = float(X.burst_power_w(veh))
    assert limit == pytest.approx(0.8 * 61.8e3, rel=1e-3)
    over = np.flatnonzero(power_w > limit)
    assert over[0] < 20 and over[-1] > 640           # both bursts
    for name in phev_ems.BUILTIN_CYCLES:
        c = cycle_arrays(veh, phev_ems.load_cycle(name))
        assert np.max(c.wheel_speed_rad_per_s * c.demand_torque_nm) < 0.9 * limit, name
    actor = [dict(w=jnp.zeros((7, 2)), b=jnp.array([0.5, 0.0]))]
    critic = [dict(w=jnp.zeros((9, 3)), b=jnp.array([1.0, 0.0, -10.0]))]   # EV always
    pol = PolicyStrategy(actor, critic, observation="trip", charge_band=0.005, reserve_soc=0.0)
    soc0 = 0.34
    bare = phev_ems.simulate(veh, cyc, pol, soc0)
    kept = phev_ems.simulate(veh, cyc, replace(pol, burst_reserve_soc=0.01), soc0)
    soc_bare, soc_kept = (np.asarray(r.trajectory["soc_next"]) for r in (bare, kept))
    assert bare.summary["shortfall_s"] >= 1 and kept.summary["shortfall_s"] == 0
    assert np.min(soc_bare) < veh.battery.soc_min + 1e-4
    assert np.min(soc_kept[over[0]:]) > veh.battery.soc_min + 0.005
    assert_allclose(soc_bare[:over[0]], soc_kept[:over[0]], atol=0)
    # The environment (its state carries the burst) drives the same.
    cfg = A.configure(A.Config(), observation="trip", trip_start_max=0.0, trip_ends=1,
                      shaping="none", charge_band=0.005, reserve_soc=0.0)
    assert cfg.env.burst_reserve_soc == 0.01
    p = E.make_env_params(veh, cyc, cfg.env)
    assert p.burst_reserve_soc == 0.01
    # On a cycle that never asks for a burst the rule is not traced at all.
    assert E.make_env_params(veh, phev_ems.load_cycle("nedc"), cfg.env).burst_reserve_soc == 0

    def run(carry, _):
        s, o = carry
        k, x = A.greedy(cfg, pol.actor, pol.critic, o)
        s, o, _, _, info = E.step(p, s, *X.to_env_action(cfg.action_modes, k, x))
        return (s, o), (info["soc"], s.burst)

    s0, o0 = E.reset(p, jax.random.PRNGKey(0), soc0)
    _, (soc, burst) = jax.jit(lambda c: jax.lax.scan(run, c, None, length=p.n_steps))((s0, o0))
    assert_allclose(np.asarray(soc), soc_kept, atol=1e-5)
    assert not np.any(np.asarray(burst)[:over[0]]) and np.all(np.asarray(burst)[over[0]:])


def test_vectorized_training_chunk_counts_and_buffer(veh):
    """n_envs environments in the training chunk: chunk_steps environment steps in all, every
    transition stored once, the step counter at chunk_steps."""
    cfg = A.configure(A.Config(), **dict(TINY_TRAIN, n_envs=4), total_steps=4 * 1180)
    assert cfg.n_envs == 4 and cfg.env.observation == "trip" and cfg.learning_starts == 256
    cyc = phev_ems.load_cycle("nedc")
    from phev_ems.rl.train import env_params_of
    p = env_params_of(cfg, veh, cyc)
    ts = A.init_train_state(cfg, p)
    ts, m = A.train_chunk_jit(cfg, p, ts, cfg.chunk_steps)
    assert int(ts.step) == cfg.chunk_steps
    assert int(ts.buffer.size) == cfg.chunk_steps and int(ts.buffer.ptr) == cfg.chunk_steps
    assert np.asarray(m["reward"]).shape == (cfg.chunk_steps // 4, 4)
    # Stored next observations follow their observations along each environment's trajectory.
    b = ts.buffer
    n = cfg.chunk_steps
    o = np.asarray(b.obs)[:n].reshape(-1, 4, 7)
    o2 = np.asarray(b.next_obs)[:n].reshape(-1, 4, 7)
    d = np.asarray(b.done)[:n].reshape(-1, 4)[:-1] > 0
    assert np.allclose(o[1:][~d], o2[:-1][~d])
    # The engine state is an input: both values occur in the stored observations.
    assert set(np.unique(o[..., 6]).tolist()) == {0.0, 1.0}
    # The agent learned (updates ran): critics moved from their init.
    a0 = A.init_agent(cfg, jax.random.split(jax.random.PRNGKey(cfg.seed), 3)[1])
    assert not np.allclose(np.asarray(ts.agent.critics[0]["w"]), np.asarray(a0.critics[0]["w"]))
    # Updates start at the vectorized step that fills the buffer to learning_starts (256 / 4 =
    # step 64 of 295), updates_per_step each (1 in the defaults, 2 before stop 24).
    assert int(ts.agent.updates) == cfg.updates_per_step * (295 - 64 + 1)
    assert int(ts.agent.updates) == A.n_updates(replace(cfg, total_steps=cfg.chunk_steps))
    with pytest.raises(phev_ems.InputError):
        replace(cfg, n_envs=7).validate()


@pytest.mark.parametrize("n_envs, updates_per_step", [(1, 1), (4, 1), (4, 2)])
def test_learning_rates_decay_over_the_updates_the_run_makes(n_envs, updates_per_step):
    """lr_final_fraction is reached at the run's last update, however many environments share
    an update (before stop 33 the schedule counted environment steps: with 4 environments the
    rates ended at 78 % of their start, not at the fraction)."""
    cfg = A.configure(A.Config(), n_envs=n_envs, updates_per_step=updates_per_step,
                      lr_final_fraction=0.1, total_steps=172_800)
    n = A.n_updates(cfg)
    assert n == updates_per_step * (172_800 // n_envs - 512 // n_envs + 1)
    actor_lr, critic_lr = A.learning_rates(cfg)
    assert float(critic_lr(0)) == pytest.approx(cfg.critic_lr)
    assert float(critic_lr(n)) == pytest.approx(0.1 * cfg.critic_lr)
    assert float(critic_lr(n // 2)) == pytest.approx(0.55 * cfg.critic_lr, rel=1e-3)
    assert float(actor_lr(n // cfg.delay)) == pytest.approx(0.1 * cfg.actor_lr)
    assert A.learning_rates(replace(cfg, lr_final_fraction=1.0)) == (cfg.actor_lr, cfg.critic_lr)


def test_trip_policy_file_records_observation(veh, tmp_path):
    """A trip policy's file records its observation: loading needs no flag and simulates the
    same; the networks' input width must match the recorded observation."""
    import json

    cfg = A.configure(A.Config(), observation="trip")
    ag = A.init_agent(cfg, jax.random.PRNGKey(5))
    pol = PolicyStrategy(ag.actor, A.first_critic(ag.critics), observation="trip")
    f = save_policy(tmp_path / "trip.npz", pol)
    back = load_policy(f)
    assert back.observation == "trip"
    cyc = phev_ems.load_cycle("nedc")
    s1 = phev_ems.simulate(veh, cyc, pol, 0.6).summary
    s2 = phev_ems.simulate(veh, cyc, back, 0.6).summary
    assert s2["cost_cny"] == pytest.approx(s1["cost_cny"], rel=1e-9)
    # The trip observation matters to the policy: the same networks read as "paper" would not
    # even load (7 inputs), and a file whose header lost its observation is rejected.
    with np.load(f) as d:
        arrays = {k: d[k] for k in d.files}
    meta = json.loads(str(arrays["meta"]))
    assert meta["observation"] == "trip"
    del meta["observation"]
    np.savez(tmp_path / "noobs.npz", **{**arrays, "meta": np.asarray(json.dumps(meta))})
    with pytest.raises(phev_ems.InputError, match="shapes"):
        load_policy(tmp_path / "noobs.npz")
    # Paper policies keep loading as paper.
    ag3 = A.init_agent(A.configure(A.Config(), observation="paper"), jax.random.PRNGKey(5))
    f3 = save_policy(tmp_path / "paper.npz", PolicyStrategy(ag3.actor, A.first_critic(ag3.critics)))
    assert load_policy(f3).observation == "paper" and load_policy(f3).min_on_s == 0.0
    # The minimum on-time travels with the file too, and changes what the policy does.
    held = PolicyStrategy(ag.actor, A.first_critic(ag.critics), observation="trip", min_on_s=30.0)
    f4 = save_policy(tmp_path / "held.npz", held)
    assert load_policy(f4).min_on_s == 30.0
    # So does the charging hysteresis; a file with a bad one is refused.
    band = PolicyStrategy(ag.actor, A.first_critic(ag.critics), observation="trip",
                          charge_band=0.01)
    f5 = save_policy(tmp_path / "band.npz", band)
    assert load_policy(f5).charge_band == 0.01 and load_policy(f4).charge_band == 0.0
    with np.load(f5) as d:
        arrays = {k: d[k] for k in d.files}
    meta = dict(json.loads(str(arrays["meta"])), charge_band=-1)
    np.savez(tmp_path / "badband.npz", **{**arrays, "meta": np.asarray(json.dumps(meta))})
    with pytest.raises(phev_ems.InputError, match="charge_band"):
        load_policy(tmp_path / "badband.npz")
    # And the charge reserve: a file without it (written before the option) has the default.
    none = PolicyStrategy(ag.actor, A.first_critic(ag.critics), observation="trip",
                          reserve_soc=0.0)
    assert load_policy(save_policy(tmp_path / "noreserve.npz", none)).reserve_soc == 0.0
    del meta["reserve_soc"]
    meta["charge_band"] = 0.01
    np.savez(tmp_path / "old.npz", **{**arrays, "meta": np.asarray(json.dumps(meta))})
    assert load_policy(tmp_path / "old.npz").reserve_soc == X.RESERVE_SOC
    np.savez(tmp_path / "badres.npz", **{**arrays, "meta": np.asarray(json.dumps(
        dict(meta, reserve_soc="none")))})
    with pytest.raises(phev_ems.InputError, match="reserve_soc"):
        load_policy(tmp_path / "badres.npz")
    # The reserve after a burst as well; a file without it (before stop 33) has none.
    burst = replace(none, burst_reserve_soc=0.02)
    assert load_policy(save_policy(tmp_path / "burst.npz", burst)).burst_reserve_soc == 0.02
    assert load_policy(tmp_path / "old.npz").burst_reserve_soc == 0.0
    np.savez(tmp_path / "badburst.npz", **{**arrays, "meta": np.asarray(json.dumps(
        dict(meta, burst_reserve_soc=[0.01])))})
    with pytest.raises(phev_ems.InputError, match="burst_reserve_soc"):
        load_policy(tmp_path / "badburst.npz")
    s4 = phev_ems.simulate(veh, cyc, load_policy(f4), 0.6).summary
    assert s4["engine_on_run_median_s"] >= 30 or s4["engine_starts"] <= 1


def test_nstep_target_by_hand_with_distinct_target_networks():
    """n-step returns from a buffer of 2 interleaved environments: the sampled reward is
    r_0 + g r_1 + g^2 r_2 of one environment's consecutive steps (cut at its episode end), the
    bootstrap uses the TARGET networks at the last step's next observation, discounted by g^n
    (g^j when the episode ended after j steps)."""
    cfg = replace(A.Config(), algo="pdqn-td3", policy_noise=0.0, bound="inverting",
                  action_modes=2, gamma=0.5, n_step=3, n_envs=2)
    ag = _tiny_agent(cfg)
    # Target networks different from the online ones: actor bias shifted, critic 2 scaled.
    actor_t = [dict(l) for l in ag.actor]
    actor_t[-1] = dict(w=ag.actor[-1]["w"], b=jnp.array([0.1, 0.3]))
    critics_t = jax.tree_util.tree_map(lambda a: a, ag.critics)
    critics_t[0] = dict(w=ag.critics[0]["w"] * jnp.array([1.0, 0.8])[:, None, None],
                        b=ag.critics[0]["b"] + 0.05)
    ag = ag._replace(actor_target=actor_t, critics_target=critics_t)
    buf = A.init_buffer(A.configure(cfg, buffer_size=12, observation="paper"))
    # 4 vectorized steps of 2 environments; environment 1's episode ends at its 2nd step.
    rew = np.array([[1.0, 10.0], [2.0, 20.0], [3.0, 30.0], [4.0, 40.0]])
    done = np.array([[0, 0], [0, 1], [0, 0], [0, 0]], float)
    obs = lambda s, e: np.array([0.1 * s, 0.05 * e, 0.3 + 0.01 * s], np.float32)  # noqa: E731
    nxt = lambda s, e: np.array([0.1 * s + 0.02, 0.05 * e, 0.25 + 0.02 * s], np.float32)  # noqa: E731
    for s in range(4):
        buf = A.buffer_add_many(
            buf, jnp.asarray(np.stack([obs(s, 0), obs(s, 1)])), jnp.array([s % 2, 1]),
            jnp.zeros((2, 2)), jnp.asarray(rew[s], jnp.float32),
            jnp.asarray(np.stack([nxt(s, 0), nxt(s, 1)])), jnp.asarray(done[s], jnp.float32))
    batch, disc = A.buffer_sample_nstep(buf, jax.random.PRNGKey(1), 64, 3, 2, 0.5)
    y = np.asarray(A.td_target(cfg, ag, batch, jax.random.PRNGKey(0), disc))

    def q_target_max(o):
        """max_k min_i Q'_i(o, k, x'(o)) with the hand-set tiny networks' formulas."""
        h = max(float(np.sum(o)), 0.0)
        x = np.clip(h * np.array([1.0, -1.0]) + np.array([0.1, 0.3]), -1, 1)   # target actor
        s_in = float(np.sum(o) + np.sum(x))
        # critic 1's target: first layer weights x1.0, critic 2's x0.8, both biases +0.05
        h1 = max(s_in + 0.05, 0.0)
        h2 = max(0.8 * 0.5 * s_in + 0.05, 0.0)
        q1 = np.array([h1, 2 * h1 + 0.5])
        q2 = np.array([h2, 2 * h2 + 0.5])
        return float(np.max(np.minimum(q1, q2)))

    seen = set()
    for b in range(64):
        o = np.asarray(batch.obs[b])
        s, e = int(round(o[0] / 0.1)), int(round(o[1] / 0.05))
        seen.add((s, e))
        assert s <= 1                       # only starts with 2 stored successors
        if e == 0:                          # steps s, s+1, s+2, no episode end
            ret = rew[s, 0] + 0.5 * rew[s + 1, 0] + 0.25 * rew[s + 2, 0]
            last, g = s + 2, 0.125
        elif s == 0:                        # env 1: its episode ends at step 1
            ret, last, g = rew[0, 1] + 0.5 * rew[1, 1], 1, 0.25
        else:                               # env 1 from its ending step: one step only
            ret, last, g = rew[1, 1], 1, 0.5
        d = done[last, e]
        expect = ret + g * (1 - d) * q_target_max(nxt(last, e))
        assert float(disc[b]) == pytest.approx(g)
        assert_allclose(np.asarray(batch.next_obs[b]), nxt(last, e), rtol=1e-6)
        assert y[b] == pytest.approx(expect, rel=1e-5)
    assert seen == {(0, 0), (1, 0), (0, 1), (1, 1)}
    # The online networks give a different bootstrap: the test sees which networks are used.
    ag_online = ag._replace(actor_target=ag.actor, critics_target=ag.critics)
    y_online = np.asarray(A.td_target(cfg, ag_online, batch, jax.random.PRNGKey(0), disc))
    assert not np.allclose(y, y_online)


@pytest.mark.parametrize("bound", ["inverting", "tanh"])
def test_actor_grad_own_moves_each_parameter_by_its_own_heads(bound):
    """actor_grad="own": with Q_k = a x_1 + const for all three heads (EV, series, clutch), the
    clutched parameter x_1 gets the gradient of the clutch head only (1/3 of P-DQN's sum over
    heads), and x_0 none; the loss value is the same."""
    a = 2.0
    critic = [dict(w=jnp.array([[0.0], [0.0], [0.0], [0.0], [a]]), b=jnp.array([10.0])),
              dict(w=jnp.array([[1.0, 1.0, 1.0]]), b=jnp.array([-10.0, -10.0, -10.0]))]
    critics = jax.tree_util.tree_map(lambda c: c[None], critic)
    obs = jnp.zeros((4, 3))
    actor = [dict(w=jnp.zeros((3, 2)), b=jnp.array([0.0, 0.0]))]
    out = {}
    for how in ("all", "own"):
        cfg = replace(A.Config(), bound=bound, actor_grad=how)
        loss, g = A.actor_loss_and_grad(actor, critics, cfg, obs)
        out[how] = (float(loss), np.asarray(g[0]["b"]))
    assert out["own"][0] == pytest.approx(out["all"][0])
    scale = 0.5 if bound == "inverting" else 1.0          # inverting at p = 0; tanh'(0) = 1
    assert out["all"][1][1] == pytest.approx(-3 * a * scale)
    assert out["own"][1][1] == pytest.approx(-a * scale)
    assert out["own"][1][0] == 0.0 and out["all"][1][0] == 0.0


def _fixed_action_rollout(veh, cyc, soc0, reserve: bool, k=0, x=(0.0, 0.0)):
    """SOC and undelivered demand [W] per step of an agent that always asks for the same 3-action
    (k, x) (0: EV), with the agent's reserve rule (the environment's step) or without it (the
    raw decode)."""
    p = E.make_env_params(veh, cyc)
    k, x = X.to_env_action(3, jnp.asarray(k), jnp.asarray(x, jnp.float32))

    def body(s, _):
        t = s.t
        w, td = p.wheel_speed_rad_per_s[t], p.demand_torque_nm[t]
        if reserve:
            torque, clutch, _ = X.decode_with_reserve(veh, s.soc, w, td, k, x, p.dt_s)
        else:
            torque, clutch, _ = X.decode_action(veh, w, k, x)
        out = phev_ems.powertrain.step(veh, s.soc, w, td, torque, clutch, p.dt_s, s.engine_on)
        lack = out.mech.shortfall_nm * w + jnp.maximum(out.batt.shortfall_w, 0.0)
        return s._replace(t=t + 1, soc=out.batt.soc_next, engine_on=out.mech.engine_on), (
            s.soc, lack)

    s0, _ = E.reset(p, jax.random.PRNGKey(0), soc0)
    _, (soc, lack) = jax.lax.scan(body, s0, None, length=p.n_steps)
    return np.asarray(soc), np.asarray(lack)


def test_reserve_rule_and_projection_follow_the_trace_from_near_the_floor(veh):
    """An agent that always asks for the clutch engaged at its lowest torque, from SOC 0.32 on
    2xHWFET: with the raw decode it meets the floor, where the clutched engine at WOT cannot cover
    the motor's share; the step's projection then runs series (its rescue; without it the car
    missed demand for 42 s here) and the car follows the trace on every step. The reserve rule
    (what the environment and the trained policy apply) follows it too and keeps a reserve above
    the floor. The same agent asking for EV follows it either way."""
    cyc = phev_ems.load_cycle("hwfet", repeat=2)
    floor = veh.battery.soc_min
    clutched = dict(k=2, x=(0.0, -1.0))
    soc, lack = _fixed_action_rollout(veh, cyc, 0.32, False, **clutched)
    assert np.sum(lack > 100.0) == 0 and soc.min() >= floor - 1e-6 and soc.min() < floor + 1e-3
    soc, lack = _fixed_action_rollout(veh, cyc, 0.32, True, **clutched)
    assert np.sum(lack > 100.0) == 0
    assert soc.min() >= floor - 1e-6 and soc.min() > floor + 0.5 * X.RESERVE_SOC
    for reserve in (False, True):
        soc, lack = _fixed_action_rollout(veh, phev_ems.load_cycle("wltc", repeat=3), 0.32,
                                          reserve)
        assert np.sum(lack > 100.0) == 0 and soc.min() >= floor - 1e-6
        assert soc.min() > floor + 0.5 * X.RESERVE_SOC if reserve else soc.min() < floor + 1e-3


def test_reserve_rule_leaves_actions_above_the_band_unchanged(veh):
    w = jnp.linspace(0.0, 120.0, 50, dtype=jnp.float32)
    td = jnp.linspace(-500.0, 2500.0, 50, dtype=jnp.float32)
    torque, clutch = jnp.zeros(50), jnp.zeros(50)
    for soc in (veh.battery.soc_min + X.RESERVE_SOC + 1e-3, 0.6):
        t2, k2 = phev_ems.powertrain.hold_reserve(veh, jnp.float32(soc), w, td, torque, clutch,
                                                  1.0, X.RESERVE_SOC)
        assert np.array_equal(np.asarray(t2), np.zeros(50)) and np.array_equal(np.asarray(k2),
                                                                               np.zeros(50))
    # In the band, EV with traction becomes a running engine; braking and standstill stay EV.
    t2, _ = phev_ems.powertrain.hold_reserve(veh, jnp.float32(veh.battery.soc_min + 0.002), w, td,
                                             torque, clutch, 1.0, X.RESERVE_SOC)
    traction = (np.asarray(w) > 1.0) & (np.asarray(td) > 50.0)
    assert np.all(np.asarray(t2)[traction] > 0) and np.all(np.asarray(t2)[np.asarray(td) < 0] == 0)


def test_trips_of_varying_length_start_inside_the_cycle(veh):
    """trip_start_max > 0: each reset draws its start step from the cycle's first part and the
    trip observation is that of the trip from there (its distance the rest of the cycle, none
    driven yet); the reward's trip weight uses the same trip. 0 (default): the whole cycle."""
    cyc = phev_ems.load_cycle("wltc", repeat=3)
    p = E.make_env_params(veh, cyc, E.EnvConfig(observation="trip", trip_start_max=0.8))
    starts = []
    for i in range(20):
        s, o = E.reset(p, jax.random.PRNGKey(i))
        t0 = int(s.t)
        starts.append(t0)
        assert 0 <= t0 <= 0.8 * p.n_steps and float(s.d0) == float(p.distance_m[t0])
        assert float(o[3]) == pytest.approx((float(p.distance_m[-1]) - float(s.d0)) / 1e5, rel=1e-5)
        assert float(o[4]) == 0.0
        s2, o2, *_ = E.step(p, s, 0, jnp.asarray([-1.0, 0.0], jnp.float32))
        assert int(s2.t) == t0 + 1 and float(s2.d0) == float(s.d0)
    assert len(set(starts)) > 15 and max(starts) > 0.4 * p.n_steps
    s, o = E.reset(E.make_env_params(veh, cyc, E.EnvConfig(observation="trip")),
                   jax.random.PRNGKey(0))
    assert int(s.t) == 0 and float(s.d0) == 0.0
    with pytest.raises(phev_ems.InputError, match="trip_start_max"):
        E.make_env_params(veh, cyc, E.EnvConfig(trip_start_max=1.0))


def test_dp_shaping_return_is_the_corrected_cost_and_dp_actions_have_no_advantage(veh):
    """Shaping ``dp``: an episode's rewards sum to minus (its corrected cost - DP's cost-to-go at
    its start + penalties) x scale, whatever the actions; and DP's own actions, stepped through the
    common step, have a summed advantage of ~0 (DP's replay error), while a fixed EV-then-series
    policy pays a clearly positive one."""
    from phev_ems.dp import solve_dp

    cyc = phev_ems.load_cycle("nedc")
    p = E.make_env_params(veh, cyc, E.EnvConfig(shaping="dp", observation="trip"))
    assert p.potential_cny.shape == (1, p.n_steps + 1, 2, p.potential_soc.shape[0])
    soc0 = 0.55
    rng = np.random.default_rng(4)
    stepf = jax.jit(E.step)
    s, _ = E.reset(p, jax.random.PRNGKey(0), soc0)
    total, done, pen = 0.0, False, 0.0
    while not done:
        k, x = int(rng.integers(2)), jnp.asarray(rng.uniform(-1, 1, 2), jnp.float32)
        s, _, r, done, info = stepf(p, s, k, x)
        total += float(r)
        pen += float(E.P_INFEASIBLE * info["infeasible"] + E.soc_penalty(info["soc"]))
    credit = float(phev_ems.powertrain.end_soc_credit_cny(veh, s.soc))
    v0 = float(E.potential(p, 0, False, soc0))
    expect = -(float(s.ep_cost) - credit - v0 + pen) * p.reward_scale
    assert_allclose(total, expect, rtol=2e-4)

    sol = solve_dp(veh, cyc, soc0)

    def body(c, u):
        soc, on, t = c
        out = phev_ems.powertrain.step(veh, soc, p.wheel_speed_rad_per_s[t],
                                       p.demand_torque_nm[t], u[0], u[1], p.dt_s, on)
        a = (out.cost_cny + E.potential(p, t + 1, out.mech.engine_on, out.batt.soc_next)
             - E.potential(p, t, on, soc))
        return (out.batt.soc_next, out.mech.engine_on, t + 1), a

    u = jnp.stack([jnp.asarray(sol.engine_torque_nm, jnp.float32),
                   jnp.asarray(sol.clutch, jnp.float32)], axis=1)
    _, adv = jax.jit(lambda u: jax.lax.scan(
        body, (jnp.float32(soc0), jnp.asarray(False), jnp.int32(0)), u))(u)
    adv = np.asarray(adv, float)
    assert abs(sum(adv)) < 0.01 * sol.dp_cost_cny
    assert_allclose(sum(adv), sol.result.summary["cost_corrected_cny"] - sol.dp_cost_cny,
                    atol=2e-3)
    assert abs(float(s.ep_cost) - credit - v0) > 10 * abs(sum(adv))


def test_dp_shaping_rejected_on_a_bad_name(veh):
    with pytest.raises(phev_ems.InputError, match="unknown shaping"):
        E.make_env_params(veh, phev_ems.load_cycle("nedc"), E.EnvConfig(shaping="dpx"))


def test_trips_that_end_inside_the_cycle(veh):
    """trip_ends = 3: each reset draws one of three ends spaced evenly over the cycle (the
    cycle's end first); the episode is done exactly there, the trip observation's distance is
    the distance to that end, and with shaping ``dp`` the potential of that end is DP's of the
    cycle cut there: its return is still minus the trip's corrected cost, shifted by V at the
    start."""
    cyc = phev_ems.load_cycle("nedc")
    n = 1180
    p = E.make_env_params(veh, cyc, E.EnvConfig(observation="trip", trip_ends=3,
                                                shaping="dp", trip_start_max=0.5))
    assert [int(e) for e in p.trip_end_steps] == [n, round(2 * n / 3), round(n / 3)]
    assert p.potential_cny.shape[0] == 3
    stepf = jax.jit(E.step)
    ends = set()
    for i in range(12):
        s, o = E.reset(p, jax.random.PRNGKey(i), 0.5)
        end = int(p.trip_end_steps[int(s.end)])
        ends.add(end)
        assert 0 <= int(s.t) <= 0.5 * end
        assert float(o[3]) == pytest.approx((float(p.distance_m[end]) - float(s.d0)) / 1e5,
                                            rel=1e-5)
    assert ends == {n, round(2 * n / 3), round(n / 3)}
    # One short trip, stepped to its end with a fixed action.
    key = next(jax.random.PRNGKey(i) for i in range(50)
               if int(E.reset(p, jax.random.PRNGKey(i), 0.5)[0].end) == 2)
    s, _ = E.reset(p, key, 0.5)
    t0, v0 = int(s.t), float(E.potential(p, s.t, False, 0.5, s.end))
    total, done, steps = 0.0, False, 0
    while not done:
        s, _, r, done, info = stepf(p, s, 0, jnp.asarray([0.2, 0.0], jnp.float32))
        total += float(r)
        steps += 1
        assert float(info["infeasible"]) == 0.0
    assert t0 + steps == round(n / 3)
    credit = float(phev_ems.powertrain.end_soc_credit_cny(veh, s.soc))
    assert_allclose(total, -(float(s.ep_cost) - credit - v0) * p.reward_scale, rtol=2e-4)
    cut = phev_ems.cycles.cycle_head(cyc, round(n / 3))
    from phev_ems.dp import solve_dp

    v_cut = solve_dp(veh, cut, 0.5).value_cny
    assert_allclose(np.asarray(p.potential_cny[2, : round(n / 3) + 1]), v_cut, rtol=1e-5,
                    atol=1e-5)
    with pytest.raises(phev_ems.InputError, match="trip_ends"):
        E.make_env_params(veh, cyc, E.EnvConfig(trip_ends=0))


def test_dp_potential_is_shared_through_its_file(veh, tmp_path, monkeypatch):
    """The first process writes the potential to the run's file; another (here: the same one with
    its in-process copy dropped) reads it without solving DP; a file of other trip ends is not
    used."""
    import phev_ems.dp as D

    cyc = phev_ems.cycles.cycle_head(phev_ems.load_cycle("nedc"), 400)
    f = tmp_path / "dp_potential.npz"
    E._POTENTIALS.clear()
    v, soc = E.dp_potential(veh, cyc, [400], f)
    assert f.is_file()
    E._POTENTIALS.clear()

    def no_dp(*a, **k):
        raise AssertionError("DP solved again")

    monkeypatch.setattr(D, "cost_to_go", no_dp)
    v2, soc2 = E.dp_potential(veh, cyc, [400], f)
    assert np.array_equal(np.asarray(v2), np.asarray(v)) and np.array_equal(soc2, soc)
    E._POTENTIALS.clear()
    with pytest.raises(AssertionError, match="DP solved again"):
        E.dp_potential(veh, cyc, [400, 200], f)
    E._POTENTIALS.clear()
