"""The Hamiltonian critic (Config.critic_form "hamiltonian"): the common step's exact terms of
each discrete action, the critic's values from them, and the same choices in training and in the
simulator."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_example
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

import phev_ems
from phev_ems.rl import actions as X
from phev_ems.rl import env as E
from phev_ems.rl import pdqn_td3 as A
from phev_ems.rl.policy import PolicyStrategy, load_policy, save_policy

HAM = dict(critic_form="hamiltonian")


@pytest.fixture(scope="module")
def veh():
    return phev_ems.load_vehicle()


@pytest.fixture(scope="module")
def nedc_params(veh):
    cfg = A.configure(A.Config(), **HAM, shaping="none", trip_start_max=0.0, trip_ends=1)
    return cfg, E.make_env_params(veh, phev_ems.load_cycle("nedc"), cfg.env)


_step = jax.jit(E.step)


@jax.jit
def _terms_at(p, s, x):
    return E.action_terms(p.vehicle, s.soc, p.wheel_speed_rad_per_s[s.t],
                          p.demand_torque_nm[s.t], s.engine_on, s.engine_on_s, s.burst, x, 3,
                          p.dt_s, p.min_on_s, p.charge_band, p.reserve_soc, p.burst_reserve_soc)


@settings(max_examples=8, deadline=None)
@given(t=st.integers(0, 1179), soc=st.floats(0.3, 0.9), on=st.booleans(),
       x=st.tuples(st.floats(-1, 1), st.floats(-1, 1)))
def test_action_terms_are_what_the_environment_step_does(nedc_params, t, soc, on, x):
    """Each discrete action's terms are its environment step's: the battery energy added is
    (SOC_next - SOC) x the battery's energy [kWh], and the priced cost is the step's cost plus
    0.05 CNY where the action was projected (its penalties; no step here misses the demand)."""
    _, p = nedc_params
    s = E.EnvState(jnp.int32(t), jnp.float32(soc), jnp.float32(0), jnp.float32(0),
                   jnp.asarray(on), jnp.float32(0), jnp.float32(0), jnp.int32(0), jnp.int32(0),
                   jnp.asarray(False))
    xa = jnp.asarray(x, jnp.float32)
    priced, added = _terms_at(p, s, xa)
    assert priced.shape == added.shape == (3,)
    for k in range(3):
        _, _, _, _, info = _step(p, s, *X.to_env_action(3, jnp.int32(k), xa))
        soc_next = float(info["soc"])
        assert float(added[k]) == pytest.approx((soc_next - soc) * p.vehicle.battery.energy_kwh,
                                                abs=1e-5)
        penalty = float(priced[k]) - float(info["cost_cny"])
        want = E.P_INFEASIBLE * float(info["infeasible"]) + float(E.soc_penalty(soc_next))
        assert penalty == pytest.approx(want, abs=1e-6)


def test_hamiltonian_q_by_hand_and_its_twins_mean():
    """Q_k = b_k - priced_k + (1 + out_0) added_k (the co-state in CNY/kWh); the policy's one
    network of the twins' mean (mean_critic) gives the mean of the twins' values, since the
    values are linear in the outputs."""
    out = jnp.array([[0.5, 1.0, 2.0, 3.0]])
    priced = jnp.array([[0.1, 0.2, 0.3]])
    added = jnp.array([[-1.0, 0.0, 2.0]])
    q = np.asarray(A.hamiltonian_q(out, priced, added))
    assert_allclose(q, [[1.0 - 0.1 - 1.5, 2.0 - 0.2, 3.0 - 0.3 + 3.0]], rtol=1e-6)
    cfg = A.configure(A.Config(), **HAM)
    ag = A.init_agent(cfg, jax.random.PRNGKey(0))
    assert ag.critics[-1]["w"].shape == (2, 128, 4)        # the co-state and three b_k
    assert ag.critics[0]["w"].shape == (2, 7, 128)         # of the state alone
    obs = jax.random.uniform(jax.random.PRNGKey(1), (16, 7))
    x = jax.random.uniform(jax.random.PRNGKey(2), (16, 2), minval=-1, maxval=1)
    terms = (jax.random.uniform(jax.random.PRNGKey(3), (16, 3)),
             jax.random.normal(jax.random.PRNGKey(4), (16, 3)))
    twins = [np.asarray(A.critic_apply(jax.tree_util.tree_map(lambda a: a[i], ag.critics), obs,
                                       x, False, terms=terms)) for i in range(2)]
    mean = np.asarray(A.critic_apply(A.mean_critic(ag.critics), obs, x, False, terms=terms))
    assert_allclose(mean, np.mean(twins, axis=0), rtol=1e-5, atol=1e-5)
    assert A.n_modes(ag.critics, hamiltonian=True) == 3


def test_terms_from_the_observation_are_the_true_states(veh, nedc_params):
    """The training's terms, from what the trip observation says of the state (its speed,
    demand torque, SOC and engine state), equal the terms at the environment's true state along
    an episode (to float rounding)."""
    cfg, p = nedc_params
    model = jax.jit(A.step_model(cfg, p))
    s, o = E.reset(p, jax.random.PRNGKey(0), 0.32)
    key = jax.random.PRNGKey(5)
    for i in range(120):
        key, kk = jax.random.split(key)
        x = jax.random.uniform(kk, (2,), minval=-1, maxval=1)
        got = model(o, x)
        want = _terms_at(p, s, x)
        for g, w in zip(got, want):
            assert_allclose(np.asarray(g), np.asarray(w) * p.reward_scale, rtol=1e-4, atol=2e-4)
        s, o, *_ = _step(p, s, *X.to_env_action(3, jnp.int32(i % 3), x))


def test_hamiltonian_policy_in_the_simulator_takes_the_environments_actions(veh, nedc_params,
                                                                            tmp_path):
    """An (untrained) Hamiltonian agent acting greedily through the environment and the same
    networks as a policy file through simulate() (its terms at the car's true state) take the
    same actions: the same SOC trace, cost and engine starts; the file keeps its critic form
    and reward scale."""
    cfg, p = nedc_params
    ag = A.init_agent(cfg, jax.random.PRNGKey(7))
    critic = A.mean_critic(ag.critics)
    model = A.step_model(cfg, p)

    def run(carry, _):
        s, o = carry
        k, x = A.greedy(cfg, ag.actor, critic, o, model)
        s, o, _, _, info = E.step(p, s, *X.to_env_action(3, k, x))
        return (s, o), (info["soc"], info["cost_cny"], s.engine_on)

    s0, o0 = E.reset(p, jax.random.PRNGKey(0), 0.35)
    _, (soc, cost, on) = jax.jit(lambda c: jax.lax.scan(run, c, None, length=p.n_steps))((s0, o0))
    pol = PolicyStrategy(ag.actor, critic, observation="trip",
                         charge_band=cfg.env.charge_band, reserve_soc=cfg.env.reserve_soc,
                         burst_reserve_soc=cfg.env.burst_reserve_soc, critic_form="hamiltonian",
                         reward_scale=cfg.env.reward_scale)
    back = load_policy(save_policy(tmp_path / "ham.npz", pol))
    assert (back.critic_form, back.reward_scale, back.modes) == ("hamiltonian", 100.0, 3)
    res = phev_ems.simulate(veh, phev_ems.load_cycle("nedc"), back, 0.35)
    assert_allclose(np.asarray(soc), np.asarray(res.trajectory["soc_next"]), atol=1e-5)
    assert float(np.sum(cost)) == pytest.approx(res.summary["cost_cny"], rel=1e-4)
    starts = int(np.sum(np.diff(np.concatenate([[0], np.asarray(on).astype(int)])) == 1))
    assert starts == res.summary["engine_starts"] > 0
    assert res.summary["shortfall_s"] == 0


def test_hamiltonian_update_learns_and_the_actors_gradient_is_the_models(veh):
    """One update (critics, and with policy_delay 1 the actor) on 64 transitions of the
    environment moves every network, with finite losses. The critic's network sees the state
    alone, so its gradient in the parameters x is the common step's: nonzero wherever the
    engine runs, and equal to the finite differences of the same values."""
    cfg = A.configure(A.Config(), **HAM, shaping="none", policy_delay=1)
    p = E.make_env_params(veh, phev_ems.load_cycle("nedc"), cfg.env)
    model = A.step_model(cfg, p)

    def one(key):
        s, o = E.reset(p, key)
        s = s._replace(soc=jnp.float32(0.5))
        o = E._obs_at(p, s.t, s.soc, s.engine_on, s.d0, s.end, s.t0)
        k = jax.random.randint(jax.random.fold_in(key, 1), (), 0, 3)
        x = jax.random.uniform(jax.random.fold_in(key, 2), (2,), minval=-1, maxval=1)
        _, o2, r, d, _ = E.step(p, s, *X.to_env_action(3, k, x))
        return o, k, x, r, o2, d.astype(jnp.float32)

    batch = A.Batch(*jax.jit(jax.vmap(one))(jax.random.split(jax.random.PRNGKey(0), 64)))
    ag = A.init_agent(cfg, jax.random.PRNGKey(1))
    new, losses = jax.jit(lambda a, b, k: A.update(cfg, a, b, k, model=model))(
        ag, batch, jax.random.PRNGKey(2))
    assert all(np.isfinite(float(v)) for v in losses.values())
    for before, after in ((ag.critics, new.critics), (ag.actor, new.actor)):
        assert not np.allclose(np.asarray(before[0]["w"]), np.asarray(after[0]["w"]))
    c1 = A.first_critic(ag.critics)
    head = 1                                    # series: its parameter x_0 moves the engine
    h = 1e-2

    @jax.jit
    def grad_and_differences(x):    # one program: the gradient and the central differences
        q = lambda x: A.critic_apply(c1, batch.obs, x, False, model)[:, head]  # noqa: E731
        g = jax.grad(lambda x: jnp.sum(q(x)))(x)[:, 0]
        return g, (q(x.at[:, 0].add(h)) - q(x.at[:, 0].add(-h))) / (2 * h)

    g, fd = map(np.asarray, grad_and_differences(batch.x.at[:, 0].set(0.0)))
    moving = np.asarray(batch.obs[:, 0]) > 0.05     # the car moves: the engine's power matters
    assert np.all(np.abs(g[moving]) > 1e-3)
    assert np.corrcoef(g[moving], fd[moving])[0, 1] > 0.95


def test_hamiltonian_policy_of_a_training(veh):
    """The policy of a training (train.policy_of) keeps the critic form and the reward scale;
    a critic of the paper's form has its three actions."""
    from types import SimpleNamespace

    from phev_ems.rl.train import policy_of

    cfg = A.configure(A.Config(), **HAM)
    pol = policy_of(cfg, SimpleNamespace(agent=A.init_agent(cfg, jax.random.PRNGKey(0))))
    assert (pol.critic_form, pol.reward_scale, pol.modes) == ("hamiltonian", 100.0, 3)
    assert PolicyStrategy(pol.actor, [dict(w=jnp.zeros((9, 3)), b=jnp.zeros(3))]).modes == 3


@pytest.mark.parametrize("change, message", [
    (dict(observation="paper"), "needs an observation with the engine's state"),
    (dict(algo="mp-dqn"), "not with algo mp-dqn"),
    (dict(min_on_s=20.0), "does not take a minimum on-time"),
    (dict(critic_form="quadratic"), "unknown critic_form 'quadratic'"),
])
def test_hamiltonian_settings_it_cannot_serve_are_refused(change, message):
    cfg = A.configure(A.Config(), **HAM)
    with pytest.raises(phev_ems.InputError, match=message):
        A.configure(cfg, **change).validate()
    assert replace(cfg, critic_form="mlp").validate().critic_form == "mlp"


def test_costate_example_draws_the_agents_and_dps(veh, nedc_params, tmp_path, monkeypatch):
    """examples/costate.py on an (untrained) Hamiltonian policy: the agent's co-state is
    LAMBDA_UNIT (1 + out_0) at the states its drive visits, DP's is positive and about a
    fuel-kWh's worth (0.3-3 CNY/kWh) from SOC0 0.3, and the figure is written; a policy of the
    paper's critic form is refused clearly."""
    import sys

    ex = load_example("costate")
    cfg, p = nedc_params
    ag = A.init_agent(cfg, jax.random.PRNGKey(7))
    pol = PolicyStrategy(ag.actor, A.mean_critic(ag.critics), observation="trip",
                         critic_form="hamiltonian", reward_scale=100.0)
    f = save_policy(tmp_path / "seed_0" / "best_policy.npz", pol)
    cyc = phev_ems.load_cycle("nedc")
    res = phev_ems.simulate(veh, cyc, pol, 0.3)
    lam = ex.agent_costate(veh, pol, res, cyc.distance_m)
    out0 = np.asarray(A.mlp(pol.critic, E.observe_trip(
        veh, res.trajectory["speed_mps"][3], res.trajectory["demand_torque_nm"][3],
        res.trajectory["soc"][3], float(np.sum(res.trajectory["speed_mps"][:3])),
        cyc.distance_m, bool(res.trajectory["fuel_rate_g_per_s"][2] > 0))))[0]
    assert lam[3] == pytest.approx(A.LAMBDA_UNIT_CNY_PER_KWH * (1 + out0), rel=1e-4)
    pot, grid = E.dp_potential(veh, cyc)
    lam_dp = ex.dp_costate(veh, pot, grid, res)
    assert lam.shape == lam_dp.shape == (cyc.time_s.size - 1,)
    assert 0.3 < np.median(lam_dp) < 3.0
    monkeypatch.setattr(sys, "argv", ["costate.py", str(tmp_path), "--cycle", "nedc",
                                      "--repeat", "1", "--out", str(tmp_path / "c.png")])
    ex.main()
    assert (tmp_path / "c.png").stat().st_size > 10_000
    save_policy(tmp_path / "mlp.npz", PolicyStrategy(
        [dict(w=jnp.zeros((7, 2)), b=jnp.zeros(2))], [dict(w=jnp.zeros((9, 3)), b=jnp.zeros(3))],
        observation="trip"))
    with pytest.raises(phev_ems.InputError, match="no co-state to show"):
        ex.policies(tmp_path / "mlp.npz")
    assert list(ex.policies(f.parent.parent)) == ["seed_0"]
