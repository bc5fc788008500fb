"""The ``range`` observation: the trip observation plus the trip's electric consumption so far
and the electric range left per remaining km (rl.env.observe_range)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.testing import assert_allclose

import phev_ems
from phev_ems.powertrain import mechanics
from phev_ems.rl import actions as X
from phev_ems.rl import env as E
from phev_ems.rl import pdqn_td3 as A
from phev_ems.rl.config import Config, configure
from phev_ems.rl.policy import PolicyStrategy
from phev_ems.simulation import cycle_arrays


@given(energy_kwh=st.floats(-2.0, 20.0), km=st.floats(0.0, 200.0))
@settings(max_examples=40, deadline=None)
def test_consumption_starts_from_the_prior_and_tends_to_the_trips(energy_kwh, km):
    """(energy + prior over RANGE_PRIOR_KM) / (distance + RANGE_PRIOR_KM), never below 0.01."""
    got = float(E.ev_consumption_kwh_per_km(energy_kwh * 3.6e6, km * 1000.0))
    want = max((energy_kwh + E.RANGE_PRIOR_KWH_PER_KM * E.RANGE_PRIOR_KM)
               / (km + E.RANGE_PRIOR_KM), 0.01)
    assert got == pytest.approx(want, rel=1e-5, abs=1e-7)
    assert float(E.ev_consumption_kwh_per_km(0.0, 0.0)) == pytest.approx(
        E.RANGE_PRIOR_KWH_PER_KM)


def test_range_observation_replays_through_simulate():
    """On WLTC the two inputs are what a trip computer shows, computed here from the model's
    all-electric battery power and the distances (not from the environment's running sums):
    the consumption so far ends near the cycle's EV figure (0.15 kWh/km) and the range ratio
    is the battery energy above the floor over that consumption times the remaining km. A
    policy that runs series when the ratio is below 1 and drives EV otherwise takes the same
    actions through the environment and through simulate(): the same SOC trace and cost."""
    veh = phev_ems.load_vehicle()
    cyc = phev_ems.load_cycle("wltc")
    cfg = configure(Config(), observation="range")
    p = E.make_env_params(veh, cyc, E.EnvConfig(observation="range"))
    assert E.obs_dim("range") == 9
    ca = cycle_arrays(veh, cyc)
    ev_w = np.asarray(mechanics(veh, jnp.asarray(ca.wheel_speed_rad_per_s, jnp.float32),
                                jnp.asarray(ca.demand_torque_nm, jnp.float32), 0.0,
                                0.0).battery_power_w, float)
    used_kwh = np.concatenate([[0.0], np.cumsum(ev_w * ca.dt_s)]) / 3.6e6
    done_km = np.concatenate([[0.0], np.cumsum(ca.speed_mps * ca.dt_s)]) / 1000.0
    trip_km = done_km[-1]
    assert 0.12 < used_kwh[-1] / trip_km < 0.18

    actor = [dict(w=jnp.zeros((9, 2)), b=jnp.array([0.5, 0.0]))]
    w = jnp.zeros((11, 3)).at[8, 0].set(1.0)               # EV when the ratio is above 1
    pol = PolicyStrategy(actor, [dict(w=w, b=jnp.array([-1.0, 0.0, -10.0]))],
                         observation="range")

    @jax.jit
    def act_and_step(s, o):
        k, x = A.greedy(cfg, pol.actor, pol.critic, o)
        return E.step(p, s, *X.to_env_action(cfg.action_modes, k, x))

    state, obs = E.reset(p, jax.random.PRNGKey(0), 0.5)
    soc, cost, seen, want, on = [], 0.0, [], [], []
    for t in range(p.n_steps):
        assert obs.shape == (9,)
        c = (used_kwh[t] + E.RANGE_PRIOR_KWH_PER_KM * E.RANGE_PRIOR_KM) / (done_km[t]
                                                                           + E.RANGE_PRIOR_KM)
        above_kwh = (float(state.soc) - E.SOC_LOW) * veh.battery.energy_kwh
        ratio = above_kwh / max(trip_km - done_km[t], E.MIN_REMAINING_KM) / c
        seen.append((float(obs[7]), float(obs[8])))
        want.append((c / E.ENERGY_PER_KM_SCALE_KWH, np.clip(ratio, -1.0, E.RANGE_RATIO_MAX)))
        state, obs, _, _, info = act_and_step(state, obs)
        soc.append(float(info["soc"]))
        cost += float(info["cost_cny"])
        on.append(bool(state.engine_on))
    assert_allclose(np.array(seen), np.array(want), rtol=1e-4, atol=1e-4)
    assert np.array(seen)[:, 1].max() > 1.0 > np.array(seen)[:, 1].min()   # both rules used
    assert 1 <= sum(np.diff(np.r_[0, np.asarray(on).astype(int)]) == 1) < 100
    res = phev_ems.simulate(veh, cyc, pol, 0.5)
    assert_allclose(np.asarray(soc), np.asarray(res.trajectory["soc_next"]), atol=1e-5)
    assert cost == pytest.approx(res.summary["cost_cny"], rel=1e-4)
    env = E.DMiEnv(cycle="nedc", repeat=1, observation="range")
    o, _ = env.reset(seed=0)
    assert env.observation_space.shape == (9,) and env.observation_space.contains(o)
