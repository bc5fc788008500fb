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
from phev_ems.rl import env as E
from phev_ems.rl import pdqn_td3 as A
from phev_ems.rl.policy import load_policy, save_policy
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
    assert_allclose(float(E.soc_penalty(0.95)), 0.1 * 0.05 / 0.9, rtol=1e-5)


def test_decode_action_projection(veh):
    # At 20 km/h the engine cannot turn fast enough to close the clutch: projected to open.
    w_slow = (20 / 3.6) / veh.body.tyre_radius_m
    t, c, proj = E.decode_action(veh, w_slow, 1, jnp.array([0.0, 1.0]))
    assert float(c) == 0.0 and bool(proj)
    # Lowest 10 % of the parameter range: engine off.
    t, c, proj = E.decode_action(veh, w_slow, 0, jnp.array([-0.85, 0.0]))
    assert float(t) == 0.0 and not bool(proj)
    # Full parameter at 100 km/h with the clutch engaged: the engine's maximum there.
    w_fast = (100 / 3.6) / veh.body.tyre_radius_m
    t, c, _ = E.decode_action(veh, w_fast, 1, jnp.array([-1.0, 1.0]))
    w_e = w_fast * veh.transmission.engine_to_wheel_ratio
    assert float(c) == 1.0
    assert_allclose(float(t), float(veh.engine.max_torque_curve_nm(w_e)), rtol=1e-5)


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


def test_td_target_clipped_double_q_and_actor_loss_by_hand():
    cfg = replace(A.Config(), algo="pdqn-td3", policy_noise=0.0)  # smoothing noise 0: exact y
    ag = _tiny_agent(cfg)
    obs = jnp.array([[0.5, 0.2, 0.3]])
    nxt = jnp.array([[0.1, 0.1, 0.2]])
    batch = A.Batch(obs, jnp.array([1]), jnp.array([[0.2, -0.4]]), jnp.array([-1.5]), nxt,
                    jnp.array([0.0]))
    # Hand computation.
    s_next = 0.4
    x_next = np.tanh(np.array([s_next, -s_next]))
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
    x = np.tanh(np.array([1.0, -1.0]))
    h = max(1.0 + x.sum(), 0)
    assert_allclose(float(A.actor_loss(ag.actor, ag.critics, cfg, obs)), -(h + 2 * h + 0.5),
                    rtol=1e-5)


def test_pdqn_single_critic_and_mpdqn_passes():
    assert A.init_agent(replace(A.Config(), algo="pdqn"), jax.random.PRNGKey(0)).critics[0]["w"].shape[0] == 1
    cfg = replace(A.Config(), algo="mp-dqn")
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
    cfg = replace(A.Config(), **SHORT)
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
    p2 = save_policy(tmp_path / "again.npz", pol.actor, pol.critic, "pdqn-td3")
    s2 = phev_ems.simulate(veh, phev_ems.load_cycle("nedc"), load_policy(p2), 0.8).summary
    assert s2["cost_cny"] == pytest.approx(s1["cost_cny"], rel=1e-9)
    for name in ("metrics.csv", "checkpoint.npz", "best_policy.npz"):
        assert (tmp_path / "a" / name).is_file()


def test_bad_policy_file(tmp_path):
    bad = tmp_path / "x.npz"
    bad.write_bytes(b"not a zip")
    with pytest.raises(phev_ems.InputError):
        load_policy(bad)
    with pytest.raises(phev_ems.InputError):
        load_policy(tmp_path / "missing.npz")


def test_short_training_learns(veh, tmp_path):
    """A real learning check: ~10k steps on NEDC cut the deterministic evaluation score (cost plus
    unmet demand and SOC-below-window penalties) clearly below the untrained policy's."""
    from phev_ems.rl.train import evaluate, policy_of, selection_score

    cfg = replace(A.Config(), cycle="nedc", repeat=1, total_steps=8 * 1180, chunk_steps=1180,
                  learning_starts=512, buffer_size=20_000, epsilon_decay_steps=4000, seed=1)
    cyc = phev_ems.load_cycle("nedc")
    params = E.make_env_params(veh, cyc, (0.3, 0.8), cfg.reward_scale)
    untrained = evaluate(veh, policy_of(cfg, A.init_train_state(cfg, params)), cyc)
    before = np.mean([selection_score(untrained[s]) for s in (0.8, 0.3)])
    train_seed(cfg, veh, tmp_path / "run", progress=False)
    trained = evaluate(veh, load_policy(tmp_path / "run" / "best_policy.npz"), cyc)
    after = np.mean([selection_score(trained[s]) for s in (0.8, 0.3)])
    assert after < 0.8 * before, (before, after)
    assert all(trained[s]["shortfall_s"] == 0 for s in (0.8, 0.3))
