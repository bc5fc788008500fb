"""Shaping ``causal`` (EnvConfig.shaping): DP's cost-to-go averaged over the training trips at
the same remaining distance, a potential of what the agent observes (env.causal_potential)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from numpy.testing import assert_allclose

import phev_ems
from phev_ems.rl import env as E
from phev_ems.rl import pdqn_td3 as A

N = 1180   # steps of NEDC
SETTINGS = dict(observation="trip", trip_ends=3, trip_start_max=0.5)


@pytest.fixture(scope="module")
def params(veh):
    cyc = phev_ems.load_cycle("nedc")
    dp = E.make_env_params(veh, cyc, E.EnvConfig(shaping="dp", **SETTINGS))
    causal = E.make_env_params(veh, cyc, E.EnvConfig(shaping="causal", **SETTINGS))
    return dp, causal


def test_the_causal_potential_is_the_visit_weighted_mean_of_dps(params):
    """Each grid point of remaining distance is the mean of DP's cost-to-go over the states
    (trip end k, step t) of the training, each weighted by how often an episode visits it (the
    end drawn uniformly, the start uniformly in the first half of the trip's part: step t of a
    trip of E steps with probability (min(t, L) + 1) / (L + 1), L = floor(E / 2)) and by its
    remaining distance's nearness to the grid point (1 - |r / dr - j|, within one spacing),
    computed here state by state; at no remaining distance it is DP's end-of-trip value (the
    same at every end)."""
    dp, causal = params
    dr = causal.potential_dr_m
    assert dr == E.CAUSAL_DR_M
    dist = np.asarray(dp.distance_m, float)
    pot = np.asarray(causal.potential_cny, float)
    assert pot.shape[1:] == (2, causal.potential_soc.shape[0])
    assert (pot.shape[0] - 1) * dr > dist[N] >= (pot.shape[0] - 2) * dr
    v = np.asarray(dp.potential_cny, float)
    for j in (1, 3, 17, pot.shape[0] // 2, int(dist[N] // dr)):
        num, den = 0.0, 0.0
        for k, end in enumerate(int(e) for e in dp.trip_end_steps):
            last = int(np.floor(0.5 * end))
            for t in range(end + 1):
                h = max(0.0, 1.0 - abs((dist[end] - dist[t]) / dr - j))
                if h > 0:
                    w = h * (min(t, last) + 1) / (last + 1)
                    num, den = num + w * v[k, t], den + w
        assert den > 0
        assert_allclose(pot[j], num / den, rtol=1e-5, atol=1e-6)
    for k, end in enumerate(int(e) for e in dp.trip_end_steps):
        assert_allclose(pot[0], v[k, end], rtol=1e-6, atol=1e-6)


def test_the_causal_potential_sees_only_the_remaining_distance(params):
    """Two states of different trips and steps at the same remaining distance, engine state
    and SOC have the same potential (DP's own tells them apart), and at a trip's end it is DP's
    end-of-trip value."""
    dp, causal = params
    dist = np.asarray(causal.distance_m, float)
    ends = [int(e) for e in causal.trip_end_steps]
    # A step of the first third's trip and one of the whole cycle's, ~1 km before each end.
    t_a = int(np.argmin(np.abs(dist[ends[2]] - dist[: ends[2]] - 1000.0)))
    r_a = dist[ends[2]] - dist[t_a]
    t_b = int(np.argmin(np.abs(dist[ends[0]] - dist[: ends[0]] - r_a)))
    assert t_b > ends[1] and abs(dist[ends[0]] - dist[t_b] - r_a) < 40.0
    for on in (False, True):
        for soc in (0.35, 0.6):
            a = float(E.potential(causal, t_a, on, soc, 2))
            b = float(E.potential(causal, t_b, on, soc, 0))
            assert a == pytest.approx(b, abs=0.02 * abs(a) + 0.02)
            end = float(E.potential(causal, ends[1], on, soc, 1))
            assert end == pytest.approx(float(E.potential(dp, ends[1], on, soc, 1)), abs=1e-5)
    assert (abs(float(E.potential(dp, t_a, False, 0.6, 2))
                - float(E.potential(dp, t_b, False, 0.6, 0))) > 0.05)


def test_a_causally_shaped_return_is_still_the_corrected_cost(veh, params):
    """Whatever the actions, an episode's shaped rewards sum to minus (its corrected cost - the
    potential at its start + penalties) x scale: the potential is exactly DP's end-of-trip value
    at the trip's end, so shaping ``causal`` ranks whole trips as the true cost does."""
    _, p = params
    rng = np.random.default_rng(7)
    stepf = jax.jit(E.step)
    s, _ = E.reset(p, jax.random.PRNGKey(3), 0.5)
    assert int(s.end) > 0 and int(s.t) > 0        # a trip inside the cycle
    v0 = float(E.potential(p, s.t, False, 0.5, s.end))
    total, done, pen = 0.0, False, 0.0
    while not done:   # random actions of low engine power: the trip ends inside the window
        k, x = int(rng.integers(2)), jnp.asarray(rng.uniform(-1, 0.2, 2), jnp.float32)
        s, _, r, done, info = stepf(p, s, k, x)
        total += float(r)
        pen += float(E.P_INFEASIBLE * info["infeasible"] + E.soc_penalty(info["soc"]))
    credit = float(phev_ems.powertrain.end_soc_credit_cny(veh, s.soc))
    assert 0.35 < float(s.soc) < 0.89
    # 5e-5 CNY: float32 sums; the potential's grid point at r = 0 averaged like the others
    # instead of DP's end-of-trip value is 5e-4 CNY off here.
    assert_allclose(total, -(float(s.ep_cost) - credit - v0 + pen) * p.reward_scale, rtol=0,
                    atol=5e-5 * p.reward_scale)


def test_the_teacher_serves_causal_shaping_and_not_none(params):
    """The DP teacher takes shaping ``causal`` (the best action under its potential): on, and
    acting from a state; with no shaping it says what it needs."""
    _, p = params
    assert A.configure(A.Config(), shaping="causal").validate().teacher
    s, _ = E.reset(p, jax.random.PRNGKey(0), 0.5)
    k, x, r = E.teacher_action(p, s, 5)
    assert int(k) in (0, 1, 2) and np.all(np.abs(np.asarray(x)) <= 1.0)
    cfg = A.configure(A.Config(), shaping="none").validate()
    assert not cfg.teacher and "'causal'" in cfg.teacher_problem()


def test_causal_spec_is_the_defaults_but_the_shaping():
    """docs/pdqn_td3.md's "Stop 38" rows: the defaults of the stop's start (no advantage
    regression) with shaping ``causal``, at three horizons and without the teacher, on the
    issue's five cycles."""
    from pathlib import Path

    from phev_ems.overrides import apply_overrides
    from phev_ems.sweep import load_spec

    spec = load_spec(Path(__file__).resolve().parents[1] / "sweeps" / "causal_shaping.toml")
    got = {v.name: v.config for v in spec.variants}
    want = {"causal": {}, "causal-g08": dict(gamma=0.8), "causal-g095": dict(gamma=0.95),
            "causal-g095-t0": dict(gamma=0.95, teacher_weight=0.0)}
    assert got == {k: apply_overrides(A.Config(), dict(shaping="causal",
                                                       teacher_advantage_weight=0.0, **v))
                   for k, v in want.items()}
    assert A.Config().env.shaping == "dp"
    assert spec.seeds == (0, 1, 2, 3, 4) and spec.eval_soc0 == (0.8, 0.3)
    assert spec.eval_cycles == (("wltc", 3), ("nedc", 5), ("cltc", 3), ("udds", 2), ("hwfet", 2))


def test_the_gymnasium_env_takes_causal_shaping():
    """``DMiEnv(shaping="causal")`` passes Gymnasium's checker, and its rewards are minus the
    causal advantage (a finite number on every step)."""
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env

    env = gym.make("phev_ems/DMi-v0", cycle="nedc", repeat=1, observation="trip",
                   shaping="causal")
    check_env(env.unwrapped, skip_render_check=True)
    assert env.unwrapped.params.potential_cny.ndim == 3
    env.reset(seed=0)
    rewards = [env.step((1, np.array([0.0, 0.3], np.float32)))[1] for _ in range(50)]
    assert np.all(np.isfinite(rewards))
    with pytest.raises(phev_ems.InputError, match="unknown shaping"):
        gym.make("phev_ems/DMi-v0", cycle="nedc", repeat=1, shaping="causall")
