"""Driving less smooth than a standard cycle: jittered cycles (phev_ems.cycles.jittered), training
on jittered copies of the training cycle (EnvConfig.jitter_copies: the copies' place in the
environment, their DP potential) and the ``demand`` observation (the recent mean demand)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

import phev_ems
from phev_ems.cycles import cycle_from_arrays, cycle_head, jittered
from phev_ems.rl import env as E
from phev_ems.rl import pdqn_td3 as A
from phev_ems.rl.config import Config, configure
from phev_ems.simulation import cycle_arrays


@pytest.fixture(scope="module")
def veh():
    return phev_ems.load_vehicle()


def _sign_changes_per_100s(cyc) -> float:
    a = np.sign(np.round(np.diff(cyc.speed_mps), 6))
    a = a[a != 0]
    return 100.0 * np.count_nonzero(np.diff(a)) / cyc.duration_s


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), sigma=st.floats(0.0, 1.0))
def test_jittered_keeps_time_base_stops_and_ends(seed, sigma):
    """The same time base and ends, never negative, stops stay stops, the same trace for the
    same seed; sigma 0 is the cycle itself."""
    cyc = phev_ems.load_cycle("nedc")
    j = jittered(cyc, seed, sigma)
    assert np.array_equal(j.time_s, cyc.time_s) and np.array_equal(j.grade_rad, cyc.grade_rad)
    assert np.all(j.speed_mps >= 0.0)
    stopped = cyc.speed_mps == 0.0
    assert np.all(j.speed_mps[stopped] == 0.0)
    assert j.speed_mps[0] == cyc.speed_mps[0] and j.speed_mps[-1] == cyc.speed_mps[-1]
    assert np.array_equal(jittered(cyc, seed, sigma).speed_mps, j.speed_mps)
    if sigma == 0.0:
        assert np.array_equal(j.speed_mps, cyc.speed_mps)
    # The noise is about sigma where the car runs at speed.
    fast = cyc.speed_mps > 10.0
    assert np.std(j.speed_mps[fast] - cyc.speed_mps[fast]) <= 2.0 * sigma + 1e-12


def test_jittered_wltc_is_as_long_and_much_less_smooth():
    """On 3xWLTC 0.3 m/s of noise keeps the distance within 1 % and more than doubles the sign
    changes of the acceleration (8 per 100 s on WLTC, ~25 jittered); other seeds differ."""
    cyc = phev_ems.load_cycle("wltc", 3)
    j = jittered(cyc, 1, 0.3)
    assert j.distance_m == pytest.approx(cyc.distance_m, rel=0.01)
    assert _sign_changes_per_100s(cyc) < 10.0
    assert _sign_changes_per_100s(j) > 2.0 * _sign_changes_per_100s(cyc)
    assert not np.array_equal(jittered(cyc, 2, 0.3).speed_mps, j.speed_mps)
    assert j.name == "3xwltc~1"


@pytest.mark.parametrize("sigma", [-0.1, float("nan"), 6.0])
def test_jittered_rejects_a_bad_sigma(sigma):
    with pytest.raises(phev_ems.InputError, match="sigma_mps"):
        jittered(phev_ems.load_cycle("nedc"), 1, sigma)


@pytest.mark.parametrize("bad", [dict(jitter_copies=-1), dict(jitter_copies=8),
                                 dict(jitter_copies=True), dict(jitter_copies=1.0),
                                 dict(jitter_mps=0.0), dict(jitter_mps=float("inf"))])
def test_jitter_settings_rejected_clearly(bad):
    with pytest.raises(phev_ems.InputError, match="jitter"):
        configure(Config(), **bad).validate()


def test_jitter_copies_lie_after_the_cycle_and_trips_stay_in_their_copy(veh):
    """jitter_copies = 1 on NEDC's first 600 steps with two trip ends: the copy's steps follow
    the cycle's, each copy has its own ends, a reset's trip starts and ends inside one copy, its
    potential is DP's of that copy alone, and its shaped return is still minus its corrected
    cost shifted by V at its start. The staggered first trips run to their own copy's end."""
    cyc = cycle_head(phev_ems.load_cycle("nedc"), 600)
    n = cyc.n_steps
    p = E.make_env_params(veh, cyc, E.EnvConfig(observation="trip", trip_ends=2, shaping="dp",
                                                trip_start_max=0.5, jitter_copies=1))
    assert p.n_copies == 2 and p.n_steps == 2 * n
    assert [int(e) for e in p.trip_end_steps] == [n, n // 2, 2 * n, n + n // 2]
    assert [int(b) for b in p.trip_begin_steps] == [0, 0, n, n]
    j = jittered(cyc, 1, 0.3)
    ja = cycle_arrays(veh, j)
    assert_allclose(np.asarray(p.demand_torque_nm[n:]), ja.demand_torque_nm, rtol=1e-6)
    assert_allclose(np.asarray(p.speed_mps[:n]), cycle_arrays(veh, cyc).speed_mps, rtol=1e-6)
    alone, _ = E._solve_potential(veh, j, [n, n // 2], fill_low=True)
    assert_allclose(np.asarray(p.potential_cny[2:]), np.asarray(alone), rtol=1e-6)
    ends, begins = np.asarray(p.trip_end_steps), np.asarray(p.trip_begin_steps)
    resetf = jax.jit(E.reset)
    copies = set()
    for i in range(40):
        s, o = resetf(p, jax.random.PRNGKey(i), 0.5)
        e = int(s.end)
        copies.add(e // 2)
        assert begins[e] <= int(s.t) <= begins[e] + 0.5 * (ends[e] - begins[e])
        assert float(o[3]) == pytest.approx((float(p.distance_m[ends[e]]) - float(s.d0)) / 1e5,
                                            rel=1e-5)
    assert copies == {0, 1}
    key = next(jax.random.PRNGKey(i) for i in range(100)
               if int(resetf(p, jax.random.PRNGKey(i), 0.5)[0].end) == 3)
    s, _ = resetf(p, key, 0.5)
    t0, v0 = int(s.t), float(E.potential(p, s.t, False, 0.5, s.end))
    stepf = jax.jit(E.step)
    total, done, steps, pen = 0.0, False, 0, 0.0
    while not done:
        s, _, r, done, info = stepf(p, s, 0, jnp.asarray([0.2, 0.0], jnp.float32))
        total += float(r)
        steps += 1
        pen += float(E.P_INFEASIBLE * info["infeasible"] + E.soc_penalty(info["soc"]))
    assert t0 + steps == n + n // 2
    credit = float(phev_ems.powertrain.end_soc_credit_cny(veh, s.soc))
    assert_allclose(total, -(float(s.ep_cost) - credit - v0 + pen) * p.reward_scale, rtol=2e-4)
    st_, obs = A.reset_staggered(p, jax.random.PRNGKey(0), 4)
    assert [int(t) for t in st_.t] == [0, n // 2, n, n + n // 2]
    assert [int(e) for e in st_.end] == [0, 0, 2, 2]
    assert float(obs[2, 3]) == pytest.approx(j.distance_m / 1e5, rel=1e-4)


def _burst_cycle():
    """0 -> 110 km/h, a cruise, a 1.5 m/s^2 burst at 110 km/h, and a stop: beyond what the
    engine-generator gives with the battery at its floor."""
    v = np.concatenate([np.linspace(0, 110, 31), np.full(30, 110.0), [115.5, 110.0],
                        np.full(10, 110.0), np.linspace(110, 0, 31)])
    return cycle_from_arrays("burst", np.arange(v.size, dtype=float), v)


def test_dp_potential_of_a_copy_fills_the_floor_states_it_cannot_drive_on(veh):
    """The training cycle's potential must be feasible from every SOC; a jittered copy's may
    not be: a state below every feasible SOC of its step takes the lowest feasible value plus
    the shortfall's price."""
    from phev_ems.dp import BIG, DPConfig, cost_to_go

    cyc = _burst_cycle()
    n = cyc.n_steps
    with pytest.raises(phev_ems.InputError, match="infeasible"):
        E._solve_potential(veh, cyc, [n])
    filled, grid = E._solve_potential(veh, cyc, [n], fill_low=True)
    filled = np.asarray(filled[0], float)
    assert np.all(np.isfinite(filled))
    _, values = cost_to_go(veh, cyc, DPConfig(refine_above_pct=None), [n])
    raw = np.asarray(values[0], float)
    bad = ~np.isfinite(raw) | (raw >= BIG / 2)
    assert bad.any()
    t, e, i = np.argwhere(bad)[0]
    top = i + np.argmax(~bad[t, e, i:])          # the lowest feasible SOC above
    assert filled[t, e, i] == pytest.approx(raw[t, e, top] + E.P_SHORTFALL,
                                            rel=1e-6)
    assert_allclose(filled[~bad], raw[~bad], rtol=1e-6)


def test_dp_potential_needs_cycles_of_one_length(veh):
    cyc = phev_ems.load_cycle("nedc")
    with pytest.raises(phev_ems.InputError, match="same number of steps"):
        E.dp_potential(veh, [cyc, cycle_head(cyc, 400)], [400])


def test_demand_observation_is_the_recent_mean_demand_and_replays_through_simulate(veh):
    """observation="demand": the trip observation's seven, then the mean wheel demand torque of
    the last 5 s (never before the trip's start) / 2000 N m. A policy that runs series when that
    mean is above 300 N m takes the same actions through the environment and through
    simulate(): the same SOC trace and cost."""
    from phev_ems.rl import actions as X
    from phev_ems.rl.policy import PolicyStrategy

    cyc = phev_ems.load_cycle("wltc")
    cfg = configure(Config(), observation="demand")
    p = E.make_env_params(veh, cyc, E.EnvConfig(observation="demand"))
    assert E.obs_dim("demand") == 8
    actor = [dict(w=jnp.zeros((8, 2)), b=jnp.array([0.5, 0.0]))]
    w = jnp.zeros((10, 3)).at[7, 1].set(1.0)             # series: the recent mean demand
    pol = PolicyStrategy(actor, [dict(w=w, b=jnp.array([0.15, 0.0, -10.0]))],
                         observation="demand")

    @jax.jit
    def act_and_step(s, o):
        k, x = A.greedy(cfg, pol.actor, pol.critic, o)
        return E.step(p, s, *X.to_env_action(cfg.action_modes, k, x))

    demand = np.asarray(p.demand_torque_nm, float)
    state, obs = E.reset(p, jax.random.PRNGKey(0), 0.6)
    soc, cost, seen, on = [], 0.0, [], []
    for t in range(p.n_steps):
        assert obs.shape == (8,)
        seen.append((float(obs[7]) * 2000.0, np.clip(demand[max(0, t - 4):t + 1].mean(),
                                                     -1e4, 1e4)))
        state, obs, _, _, info = act_and_step(state, obs)
        soc.append(float(info["soc"]))
        cost += float(info["cost_cny"])
        on.append(bool(state.engine_on))
    got, mean5 = np.array(seen).T
    assert_allclose(got, mean5, atol=0.5)
    assert 5 < sum(np.diff(np.r_[0, np.asarray(on).astype(int)]) == 1) < 200   # it switches
    res = phev_ems.simulate(veh, cyc, pol, 0.6)
    assert_allclose(np.asarray(soc), np.asarray(res.trajectory["soc_next"]), atol=1e-5)
    assert cost == pytest.approx(res.summary["cost_cny"], rel=1e-4)
    env = E.DMiEnv(cycle="nedc", repeat=1, observation="demand")
    o, _ = env.reset(seed=0)
    assert env.observation_space.shape == (8,) and env.observation_space.contains(o)
