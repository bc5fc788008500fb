"""The DP teacher of PDQN-TD3 (Config.teacher_weight): its action, its losses, and the settings
it refuses (its labels in the replay buffer: test_rl_training.py, which shares the compiled
training chunk with its learning test)."""

from dataclasses import replace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import load_example

import phev_ems
from phev_ems.rl import env as E
from phev_ems.rl import pdqn_td3 as A
from phev_ems.strategies.replay import ActionSequence


@pytest.fixture(scope="module")
def veh():
    return phev_ems.load_vehicle()


def test_teacher_acts_close_to_dp_and_never_beats_it(veh):
    """Acting with the teacher (DP's cost-to-go, the best of 43 of the agent's actions per step)
    and replaying its actions through the common simulator costs no less than DP (DP is the
    optimum of that problem; 0.1 % is DP's replay tolerance) and at most 3 % more (the grid and
    the agent's action decoding), sustaining charge on WLTC, where it uses all three actions."""
    cyc = phev_ems.load_cycle("wltc")
    p = E.make_env_params(veh, cyc, E.EnvConfig(shaping="dp", observation="trip"))
    soc0 = 0.32
    torque, clutch, k = E.teacher_drive(p, soc0, 21)
    res = phev_ems.simulate(veh, cyc, ActionSequence.from_arrays(torque, clutch), soc0)
    dp = phev_ems.solve_dp(veh, cyc, soc0).result.summary["cost_corrected_cny"]
    cost = res.summary["cost_corrected_cny"]
    assert res.summary["shortfall_s"] == 0
    assert dp * (1 - 1e-3) <= cost <= dp * 1.03, (cost, dp)
    assert set(np.unique(k).tolist()) == {0, 1, 2}


def test_teacher_losses_by_hand():
    """The margin loss is zero where every critic ranks the teacher's action first by the
    margin and grows by the violation otherwise, unlabelled samples (-1) left out; the actor's
    term is the squared error of the parameter the teacher's action uses (none for EV), and the
    actor's gradient gains exactly that term's gradient."""
    rng = np.random.default_rng(0)
    q = jnp.asarray(rng.normal(0, 0.1, (2, 6, 3)), jnp.float32)
    tk = jnp.asarray([0, 1, 2, 1, 0, -1], jnp.int32)
    m = A.TEACHER_MARGIN
    expect = sum(max(float(q[i, b, j]) + (m if j != int(tk[b]) else 0.0) for j in range(3))
                 - float(q[i, b, int(tk[b])]) for i in range(2) for b in range(5))
    got = float(A.teacher_margin_loss(q, tk, 2.0))
    assert got == pytest.approx(2.0 * expect / 5, rel=1e-5) and got > 0
    ranked = q.at[:, jnp.arange(6), jnp.maximum(tk, 0)].add(1.0)   # k* first by > m
    assert float(A.teacher_margin_loss(ranked, tk, 2.0)) == 0.0
    # A wider margin where the engine state differs from the teacher's (EV off; series and
    # clutched on): series against clutched keeps m, EV against either gets the switch margin.
    ms, on = 0.3, (0, 1, 1)
    wide = sum(max(float(q[i, b, j]) + (0.0 if j == int(tk[b]) else
                                        ms if on[j] != on[int(tk[b])] else m) for j in range(3))
               - float(q[i, b, int(tk[b])]) for i in range(2) for b in range(5))
    got_wide = float(A.teacher_margin_loss(q, tk, 2.0, ms))
    assert got_wide == pytest.approx(2.0 * wide / 5, rel=1e-5) and got_wide > got
    assert float(A.teacher_margin_loss(q, tk, 2.0, m)) == pytest.approx(got, rel=1e-6)
    assert float(A.teacher_margin_loss(ranked, tk, 2.0, 1.5)) > 0.0   # ranked first by 1.0 < 1.5
    p = jnp.asarray(rng.uniform(-1, 1, (6, 2)), jnp.float32)
    tx = jnp.asarray(rng.uniform(-1, 1, (6, 2)), jnp.float32)
    used = [(b, int(tk[b]) - 1) for b in range(5) if int(tk[b]) > 0]   # series x_0, clutch x_1
    bc = np.mean([(float(p[b, j]) - float(tx[b, j])) ** 2 for b, j in used])
    assert float(A.teacher_bc_loss(p, tk, tx, 2.0, 3)) == pytest.approx(2.0 * bc, rel=1e-5)
    assert float(A.teacher_bc_loss(p, tk, p, 2.0, 3)) == 0.0

    cfg = replace(A.Config(), teacher_weight=2.0)
    agent = A.init_agent(cfg, jax.random.PRNGKey(3))
    obs = jnp.asarray(rng.uniform(0, 1, (6, cfg.obs_dim)), jnp.float32)
    batch = A.Batch(obs, tk, p, jnp.zeros(6), obs, jnp.zeros(6), tk, tx)
    l0, g0 = A.actor_loss_and_grad(agent.actor, agent.critics, cfg, obs)
    l1, g1 = A.actor_loss_and_grad(agent.actor, agent.critics, cfg, obs, batch)
    l_bc, g_bc = jax.value_and_grad(
        lambda a: A.teacher_bc_loss(A.mlp(a, obs), tk, tx, 2.0, 3))(agent.actor)
    assert float(l1) == pytest.approx(float(l0) + float(l_bc), rel=1e-5)
    for a, b, c in zip(jax.tree_util.tree_leaves(g1), jax.tree_util.tree_leaves(g0),
                       jax.tree_util.tree_leaves(g_bc)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b) + np.asarray(c), atol=1e-6)


@pytest.mark.parametrize("change, why", [
    (dict(shaping="none"), "needs shaping 'dp'"),
    (dict(action_modes=2), "action_modes 3"),
    (dict(n_envs=1), "vectorized"),
    (dict(n_step=3), "vectorized"),
])
def test_no_teacher_where_it_cannot_serve(veh, change, why):
    """The teacher is on by default, and off (no labels, the plain losses) with settings it
    cannot serve, which say why; a negative weight or no grid is refused."""
    assert A.Config().teacher
    cfg = A.configure(A.Config(), **change).validate()
    assert not cfg.teacher and why in cfg.teacher_problem()
    assert A.init_buffer(cfg).teacher_k is None
    with pytest.raises(phev_ems.InputError, match="teacher_weight must be >= 0"):
        replace(A.Config(), teacher_weight=-1.0).validate()
    with pytest.raises(phev_ems.InputError, match="teacher_points must be >= 1"):
        replace(A.Config(), teacher_points=0).validate()


def test_advantage_loss_regresses_on_the_teachers_differences():
    """teacher_advantage_loss: zero where the critics' differences to the teacher's action equal
    the teacher's (whatever their level), the squared error of the differences otherwise (summed
    over actions and critics, averaged over the labelled samples; unlabelled ones ignored), and
    over two identical states with different labels its minimum is the mean of their
    advantages, not either label's."""
    r = jnp.asarray([[0.0, -0.4, -1.0], [-0.2, 0.0, -0.5], [9.0, 9.0, 9.0]], jnp.float32)
    k = jnp.asarray([0, 1, -1], jnp.int32)
    q_fit = jnp.stack([r + 5.0, r - 2.0])            # (2 critics, B, K): any level per critic
    q_fit = q_fit.at[:, 2].set(jnp.asarray([1.0, -3.0, 7.0]))   # the unlabelled sample: anything
    assert float(A.teacher_advantage_loss(q_fit, k, r, 2.0)) == pytest.approx(0.0, abs=1e-6)
    q = q_fit.at[0, 0, 2].add(0.3)                     # critic 1, sample 0, action 2 off by 0.3
    assert float(A.teacher_advantage_loss(q, k, r, 2.0)) == pytest.approx(2.0 * 0.09 / 2,
                                                                          rel=1e-5)
    # Two samples of one state, two actions: the teacher says A (B 0.3 worse) and B (A 0.1
    # worse). One critic value per action: the loss's minimum over Q(B) - Q(A) is the mean
    # advantage, (-0.3 + 0.1) / 2 = -0.1 (A ranked first, by 0.1), where a ranking of either
    # label would put it at +-0.05 or beyond.
    r2 = jnp.asarray([[0.0, -0.3], [-0.1, 0.0]], jnp.float32)
    k2 = jnp.asarray([0, 1], jnp.int32)
    d = np.linspace(-0.5, 0.5, 1001)
    losses = [float(A.teacher_advantage_loss(
        jnp.broadcast_to(jnp.asarray([0.0, float(v)], jnp.float32), (1, 2, 2)), k2, r2, 1.0))
        for v in d]
    assert d[int(np.argmin(losses))] == pytest.approx(-0.1, abs=1e-3)


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), True, "0.3"])
def test_a_bad_advantage_weight_is_refused(bad):
    """Config.teacher_advantage_weight must be a finite number >= 0 (0: off)."""
    with pytest.raises(phev_ems.InputError, match="teacher_advantage_weight"):
        A.configure(A.Config(), teacher_advantage_weight=bad).validate()
    assert A.configure(A.Config(), teacher_advantage_weight=0).validate().teacher


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), True, "3"])
def test_a_bad_bc_weight_is_refused(bad):
    """Config.teacher_bc_weight must be a finite number >= 0 (0: the actor ignores the
    teacher)."""
    with pytest.raises(phev_ems.InputError, match="teacher_bc_weight"):
        A.configure(A.Config(), teacher_bc_weight=bad).validate()
    assert A.configure(A.Config(), teacher_bc_weight=0).validate().teacher


def test_the_bc_weight_scales_the_actors_pull_to_the_teacher():
    """actor_loss_and_grad: the actor's loss is minus its critic's value plus teacher_weight x
    teacher_bc_weight x the squared error to the teacher's parameter (teacher_bc_loss), so
    the loss grows by that error times the added weight, and at 0 it is the critic's alone."""
    from phev_ems.rl.buffer import Batch

    cfg = A.Config()
    agent = A.init_agent(cfg, jax.random.PRNGKey(0))
    rng = np.random.default_rng(0)
    n = 16
    obs = jnp.asarray(rng.uniform(0.0, 1.0, (n, cfg.obs_dim)), jnp.float32)
    k = jnp.asarray(rng.integers(-1, 3, n), jnp.int32)
    tx = jnp.asarray(rng.uniform(-1.0, 1.0, (n, 2)), jnp.float32)
    batch = Batch(obs, jnp.zeros(n, jnp.int32), jnp.zeros((n, 2), jnp.float32),
                  jnp.zeros(n), obs, jnp.zeros(n), teacher_k=k, teacher_x=tx,
                  teacher_r=jnp.zeros((n, 3), jnp.float32))
    p = A.mlp(agent.actor, obs)       # the unclipped parameters (inverting gradients)
    bc1 = float(A.teacher_bc_loss(p, k, tx, 1.0, cfg.action_modes))
    assert bc1 > 0.01
    losses = {w: float(A.actor_loss_and_grad(agent.actor, agent.critics,
                                             replace(cfg, teacher_bc_weight=w), obs, batch)[0])
              for w in (0.0, 1.0, 4.0)}
    plain = float(A.actor_loss_and_grad(agent.actor, agent.critics, cfg, obs, None)[0])
    assert losses[0.0] == pytest.approx(plain, abs=1e-6)
    for w in (1.0, 4.0):
        assert losses[w] - plain == pytest.approx(cfg.teacher_weight * w * bc1, rel=1e-4)


def test_teacher_ceiling_example(veh):
    """examples/teacher_ceiling.py on the case of the test above (WLTC from SOC0 0.32, 21
    points, its environment: the compiled programs are shared): the row is the teacher's
    replayed cost against DP's, DP's or more (0.1 %: DP's replay tolerance) and within 3 %, with
    no demand missed; its table row carries the numbers; bad case names are refused."""
    ex = load_example("teacher_ceiling")
    cyc = phev_ems.load_cycle("wltc")
    row = ex.ceiling_row(veh, cyc, 0.32, points=21,
                         settings=E.EnvConfig(shaping="dp", observation="trip"))
    dp = phev_ems.solve_dp(veh, cyc, 0.32).result.summary
    assert row["dp"] == dp["cost_corrected_cny"] and row["dp_starts"] == dp["engine_starts"]
    assert -0.1 <= row["gap_pct"] <= 3.0, row
    assert row["gap_pct"] == pytest.approx((row["teacher"] / row["dp"] - 1) * 100)
    assert row["shortfall_s"] == 0 and row["starts"] >= 1
    text = ex.table({(cyc.label, 0.32): row}, 21)
    assert f"| {cyc.label} | 0.32 | {row['dp']:.3f} | {row['teacher']:.3f} |" in text
    assert f"mean gap {row['gap_pct']:.2f} %" in text
    assert ex.parse_case("udds:2") == ("udds", 2) and ex.parse_case("wltc") == ("wltc", 1)
    for bad in ("udds:x", "udds:0"):
        with pytest.raises(SystemExit, match="--cycles"):
            ex.parse_case(bad)
