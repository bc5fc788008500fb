"""PDQN-TD3: a parameterized-action DQN with TD3's twin critics, target smoothing and delayed
updates (paper Sections 3-4, Algorithm 1, Table 2). Readable top to bottom; pure JAX + optax.

* Actor x(s; mu): the continuous parameters (series power, clutched engine torque) in
  [-1, 1]^2, bounded by inverting gradients (default) or tanh.
* Critics Q_i(s, x), i = 1, 2: one Q-value per discrete action (default: EV, series, clutch
  engaged, mapped onto the environment's clutch action by ``to_env_action``; or the paper's two
  clutch states).
* Target: y = r + gamma (1 - done) max_k min_i Q'_i(s', k, x~(s')),
  x~ = clip(x'(s') + clip(N(0, sigma), -c, c), -1, 1).
* Both critics minimize the squared TD error; every ``policy_delay`` updates the actor minimizes
  -sum_k Q_1(s, k, x(s)) (mean over the batch) and the targets move by soft updates (tau).
* ``teacher_weight`` > 0 (3 by default; 0 off): DP's best action of a grid at each visited state
  (env.teacher_action, training only) labels each transition; the critics add a large-margin
  loss ranking its discrete action first (:func:`teacher_margin_loss`) and a squared error of
  their differences between actions against the teacher's (:func:`teacher_advantage_loss`,
  ``teacher_advantage_weight``), and the actor a squared error to its parameter
  (:func:`teacher_bc_loss`, ``teacher_bc_weight``).
* ``critic_form="hamiltonian"`` (an option): Q_k(s, x) = b_k(s) - priced_k(s, x) +
  lambda(s) added_k(s, x), the step's cost and the battery energy it adds from the common step
  (:func:`step_model`), only the co-state lambda and b_k learned (:func:`hamiltonian_q`).
* ``algo="pdqn"``: one critic, no smoothing, delay 1. ``algo="mp-dqn"``: multi-pass Q, so that
  Q_k sees only x_k (the other parameter zeroed), with twin critics as pdqn-td3.

The settings are :class:`~phev_ems.rl.config.Config` (re-exported here), the replay buffer is
:mod:`phev_ems.rl.buffer`, the action decoding :mod:`phev_ems.rl.actions`.
"""

from __future__ import annotations

from dataclasses import replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from . import env as E
from .actions import MODE_PARAMS, PARAM_DIM, to_env_action
from .buffer import (  # noqa: F401  (re-exported: the agent's buffer)
    Batch,
    Buffer,
    buffer_add,
    buffer_add_many,
    buffer_sample,
    buffer_sample_nstep,
    init_buffer,
)
from .config import BOUNDS, OBS_DIM, Config, configure  # noqa: F401  (re-exported)

# --------------------------------------------------------------------------- networks


def mlp_init(key, sizes):
    """Dense layers with PyTorch's default init U(-1/sqrt(fan_in), 1/sqrt(fan_in))."""
    params = []
    for k, (n_in, n_out) in zip(jax.random.split(key, len(sizes) - 1), zip(sizes[:-1], sizes[1:])):
        kw, kb = jax.random.split(k)
        lim = 1.0 / jnp.sqrt(n_in)
        params.append(dict(w=jax.random.uniform(kw, (n_in, n_out), jnp.float32, -lim, lim),
                           b=jax.random.uniform(kb, (n_out,), jnp.float32, -lim, lim)))
    return params


def mlp(params, x):
    for layer in params[:-1]:
        x = jax.nn.relu(x @ layer["w"] + layer["b"])
    return x @ params[-1]["w"] + params[-1]["b"]


def actor_apply(params, obs, bound: str = "tanh"):
    """x(s): both discrete actions' parameters in [-1, 1]: tanh of the last layer, or (inverting
    gradients) the last layer clipped, which the actor update keeps inside the bounds."""
    out = mlp(params, obs)
    return jnp.tanh(out) if bound == "tanh" else jnp.clip(out, -1.0, 1.0)


def n_modes(critic, hamiltonian: bool = False) -> int:
    """Number of discrete actions of a critic (its output width, less the Hamiltonian critic's
    co-state output; static under jit)."""
    return critic[-1]["b"].shape[-1] - int(hamiltonian)


LAMBDA_UNIT_CNY_PER_KWH = 1.0
"""Scale of the Hamiltonian critic's co-state [CNY/kWh] (:func:`hamiltonian_q`): its first
output 0 is this worth of a kWh in the battery beyond its tariff (DP's, charge-sustaining on
the built-in car, is ~1-1.5)."""


def hamiltonian_q(out, priced, added):
    """The Hamiltonian critic's values from its network output ``out`` (..., 1 + K), a function
    of the state alone, and the common step's exact terms of each discrete action at the
    parameters x (:func:`step_model`, reward units): Q_k(s, x) = b_k(s) - priced_k(s, x) +
    lambda(s) added_k(s, x), lambda = LAMBDA_UNIT (1 + out_0). The network learns only the
    worth of the energy the step adds to the battery (the co-state lambda, as ECMS's
    equivalence factor, here from the trip observation) and b_k (the worth of the engine's
    state after the step, and what lambda's straight line misses); the step's own cost, which
    depends sharply on the action, and so the actor's gradient are the model's: the actor
    learns to minimize the Hamiltonian priced - lambda added (Pontryagin's principle, as ECMS
    does by search)."""
    lam = LAMBDA_UNIT_CNY_PER_KWH * (1.0 + out[..., :1])
    return out[..., 1:] - priced + lam * added


def step_model(cfg: Config, params: E.EnvParams):
    """None (``critic_form`` mlp), or the Hamiltonian critic's exact part on the training
    environment: ``terms(obs, x) -> (priced, added)``, each (..., K) in reward units
    (:func:`~phev_ems.rl.env.action_terms` times the reward scale), at the state the trip
    observation gives (its speed, demand torque, SOC and engine state; the trip has asked for
    no burst, as on every built-in cycle)."""
    if cfg.critic_form != "hamiltonian":
        return None
    veh = params.vehicle
    # The rules' settings as the configuration's Python numbers, not the traced parameters:
    # a reserve of 0 is then no rule at all (one pass through the mechanics less). With no burst
    # asked for, the burst reserve never applies.
    env = cfg.env

    def one(o, x):
        speed = o[0] * E.SPEED_SCALE_MPS
        priced, added = E.action_terms(
            veh, o[2], speed / veh.body.tyre_radius_m, o[1] * E.TORQUE_SCALE_NM, o[6] > 0.5,
            0.0, False, x, cfg.action_modes, params.dt_s, float(env.min_on_s),
            float(env.charge_band), float(env.reserve_soc), 0.0)
        return priced * params.reward_scale, added * params.reward_scale

    return jnp.vectorize(one, signature="(d),(p)->(k),(k)")


def critic_apply(params, obs, x, multipass: bool, model=None, terms=None):
    """Q(s, ., x): one value per discrete action. Multi-pass: Q_k from the input with only the
    parameter of action k (MODE_PARAMS). ``model`` (:func:`step_model`) or its ``terms`` at
    (obs, x): the Hamiltonian critic (:func:`hamiltonian_q`)."""
    if model is not None or terms is not None:   # the network sees the state only
        out = mlp(params, obs)
        return hamiltonian_q(out, *(model(obs, x) if terms is None else terms))
    if not multipass:
        return mlp(params, jnp.concatenate([obs, x], axis=-1))
    n = n_modes(params)
    masks = jnp.asarray(MODE_PARAMS[n], dtype=x.dtype)
    passes = jax.vmap(lambda m: mlp(params, jnp.concatenate([obs, x * m], axis=-1)))(masks)
    return jnp.stack([passes[k, ..., k] for k in range(n)], axis=-1)


def critics_apply(critics, obs, x, multipass: bool, model=None, terms=None):
    """All critics at once (params stacked on a leading axis): shape (n_critics, ..., 2)."""
    if terms is None and model is not None:
        terms = model(obs, x)
    return jax.vmap(lambda p: critic_apply(p, obs, x, multipass, terms=terms))(critics)


# --------------------------------------------------------------------------- agent state


class Agent(NamedTuple):
    actor: list
    critics: list           # stacked over critics
    actor_target: list
    critics_target: list
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    updates: jax.Array      # number of critic updates done


def n_updates(cfg: Config) -> int:
    """The critics' gradient updates over a run of ``cfg.total_steps`` environment steps:
    ``updates_per_step`` after every vectorized step (``n_envs`` environment steps) from the
    one that fills the buffer to ``learning_starts`` transitions on."""
    vec = cfg.total_steps // cfg.n_envs
    first = -(-cfg.learning_starts // cfg.n_envs)   # ceil: the first vectorized step, from 1
    return max(vec - first + 1, 1) * cfg.updates_per_step


def learning_rates(cfg: Config):
    """The actor's and the critics' learning rates: constants, or linear schedules (in optimizer
    steps) from ``actor_lr`` / ``critic_lr`` to ``lr_final_fraction`` of them at the run's last
    update (:func:`n_updates`; the actor updates every ``delay``-th time)."""
    def lr(base, updates):
        if cfg.lr_final_fraction == 1.0:
            return base
        return optax.linear_schedule(base, base * cfg.lr_final_fraction, max(updates, 1))

    n = n_updates(cfg)
    return lr(cfg.actor_lr, n // cfg.delay), lr(cfg.critic_lr, n)


def optimizers(cfg: Config):
    """Adam for actor and critics, at :func:`learning_rates`."""
    actor_lr, critic_lr = learning_rates(cfg)
    return optax.adam(actor_lr), optax.adam(critic_lr)


def init_agent(cfg: Config, key) -> Agent:
    ka, kc = jax.random.split(key)
    n_critics = 2 if cfg.twin else 1
    h = cfg.hidden
    hc = h if cfg.critic_hidden is None else cfg.critic_hidden
    d = cfg.obs_dim
    actor = mlp_init(ka, [d, h, h, PARAM_DIM])
    out = cfg.action_modes + int(cfg.critic_form == "hamiltonian")   # + the co-state
    d_in = d if cfg.critic_form == "hamiltonian" else d + PARAM_DIM
    critics = jax.vmap(lambda k: mlp_init(k, [d_in, hc, hc, out]))(
        jax.random.split(kc, n_critics))
    a_opt, c_opt = optimizers(cfg)
    copy = lambda t: jax.tree_util.tree_map(jnp.array, t)  # noqa: E731  (distinct buffers)
    return Agent(actor, critics, copy(actor), copy(critics), a_opt.init(actor),
                 c_opt.init(critics), jnp.asarray(0, jnp.int32))


def target_action(cfg: Config, agent: Agent, next_obs, key):
    """x~(s') = clip(x'(s') + clip(N(0, sigma), -c, c), -1, 1): the target actor's parameters,
    smoothed (TD3's target policy smoothing; unsmoothed for algo pdqn)."""
    x_next = actor_apply(agent.actor_target, next_obs, cfg.bound)
    if cfg.smoothing:
        noise = jnp.clip(cfg.policy_noise * jax.random.normal(key, x_next.shape),
                         -cfg.noise_clip, cfg.noise_clip)
        x_next = jnp.clip(x_next + noise, -1.0, 1.0)
    return x_next


def td_target(cfg: Config, agent: Agent, batch: Batch, key, discount=None, model=None,
              terms=None, x_next=None):
    """y = r + gamma (1 - done) max_k min_i Q'_i(s', k, x~(s')). ``discount`` (per sample)
    replaces gamma for n-step returns (r then the discounted n-step reward sum, s' the state
    after its last step: gamma^n, or gamma^j when the episode ended after j steps). ``model``
    or its ``terms`` at (s', x~): the Hamiltonian critic. ``x_next``: x~ if already drawn
    (:func:`target_action` with this ``key``)."""
    if x_next is None:
        x_next = target_action(cfg, agent, batch.next_obs, key)
    q_next = critics_apply(agent.critics_target, batch.next_obs, x_next, cfg.multipass, model,
                           terms)
    q_next = jnp.min(q_next, axis=0).max(axis=-1)
    g = cfg.gamma if discount is None else discount
    return batch.reward + g * (1.0 - batch.done) * q_next


TEACHER_MARGIN = 0.05
"""The large-margin loss's margin [reward units, the shaped reward times reward_scale]: a
discrete action other than the teacher's must score this much less (DQfD's l(a_E, a))."""


ENGINE_ON_OF_MODE = (0, 1, 1)
"""Whether each of the 3 discrete actions runs the engine (EV, series, clutch engaged)."""


def teacher_margin_loss(q, teacher_k, weight: float, switch_margin: float | None = None):
    """DQfD's large-margin loss on the critics' values ``q`` (n_critics, B, K) of the batch's
    states at its stored parameters: ``weight`` x the mean over the labelled samples (k* >= 0;
    -1 is unlabelled) of max_k [Q_i(s, k, x) + m(k) 1(k != k*)] - Q_i(s, k*, x), summed over the
    critics. Zero where every critic ranks the teacher's action k* first by the margin m(k):
    TEACHER_MARGIN, or ``switch_margin`` (None: the same) for an action whose engine state
    (ENGINE_ON_OF_MODE, with 3 actions) is not the teacher's: the start and stop decisions."""
    labelled = teacher_k >= 0
    tk = jnp.maximum(teacher_k, 0)
    other = jnp.arange(q.shape[-1])[None, :] != tk[:, None]
    margin = TEACHER_MARGIN * other
    if switch_margin is not None and q.shape[-1] == len(ENGINE_ON_OF_MODE):
        on = jnp.asarray(ENGINE_ON_OF_MODE)
        switch = on[None, :] != on[tk][:, None]
        margin = jnp.where(switch, jnp.float32(switch_margin), margin)
    q_star = jnp.take_along_axis(q, tk[None, :, None], axis=-1)[..., 0]
    viol = jnp.where(labelled[None], jnp.max(q + margin[None], axis=-1) - q_star, 0.0)
    return weight * jnp.sum(viol) / jnp.maximum(jnp.sum(labelled), 1)


def teacher_advantage_loss(q, teacher_k, teacher_r, weight: float):
    """``weight`` x the mean over the labelled samples (k* >= 0) of the squared error of the
    critics' differences to the teacher's action, Q_i(s, k, x) - Q_i(s, k*, x), against the
    teacher's, r_k - r_k* (``teacher_r`` (B, K): the best shaped reward of each discrete action
    at the state, env.teacher_action), summed over the actions and the critics.

    The large-margin loss ranks the teacher's action first wherever it labels one. The teacher
    knows the training cycle's future and the agent does not: states the agent cannot tell
    apart get different labels, and a ranking loss then follows the label given most often.
    This one regresses on the teacher's advantages themselves, so over such states it learns
    their mean, which ranks the actions by their expected worth and also says by how much."""
    labelled = (teacher_k >= 0).astype(jnp.float32)
    tk = jnp.maximum(teacher_k, 0)
    dq = q - jnp.take_along_axis(q, tk[None, :, None], axis=-1)
    dr = teacher_r - jnp.take_along_axis(teacher_r, tk[:, None], axis=-1)
    err = jnp.sum((dq - dr[None]) ** 2, axis=-1) * labelled[None]
    return weight * jnp.sum(err) / jnp.maximum(jnp.sum(labelled), 1.0)


def teacher_bc_loss(p, teacher_k, teacher_x, weight: float, n_modes: int):
    """``weight`` x the mean squared error of the actor's parameters ``p`` (B, 2) against the
    teacher's, on the parameter the teacher's action uses (MODE_PARAMS: series x_0, clutched
    x_1, EV none) of the labelled samples."""
    masks = jnp.asarray(MODE_PARAMS[n_modes], jnp.float32)
    m = masks[jnp.maximum(teacher_k, 0)] * (teacher_k >= 0)[:, None]
    return weight * jnp.sum(m * (p - teacher_x) ** 2) / jnp.maximum(jnp.sum(m), 1.0)


def _taught(cfg: Config, batch: Batch | None) -> bool:
    """Whether the teacher's losses apply to ``batch``: the teacher is on and the batch holds
    its labels (a batch without them, e.g. built by hand, has none)."""
    return cfg.teacher and batch is not None and batch.teacher_k is not None


def critic_loss(critics, cfg: Config, batch: Batch, y, model=None, terms=None):
    """Sum over critics of the mean squared TD error of the taken discrete action (plus, with
    the teacher, :func:`teacher_margin_loss` and, with ``teacher_advantage_weight`` > 0,
    :func:`teacher_advantage_loss` on the same forward pass)."""
    q = critics_apply(critics, batch.obs, batch.x, cfg.multipass, model, terms)  # (n, B, 2)
    q_taken = jnp.take_along_axis(q, batch.k[None, :, None], axis=-1)[..., 0]  # (n, B)
    loss = jnp.sum(jnp.mean((q_taken - y[None]) ** 2, axis=-1))
    if _taught(cfg, batch):
        loss = loss + teacher_margin_loss(q, batch.teacher_k, cfg.teacher_weight,
                                          cfg.teacher_switch_margin)
        if cfg.teacher_advantage_weight > 0:
            loss = loss + teacher_advantage_loss(
                q, batch.teacher_k, batch.teacher_r,
                cfg.teacher_weight * cfg.teacher_advantage_weight)
    return loss, jnp.mean(q_taken)


def actor_loss(actor, critics, cfg: Config, obs, model=None):
    """-sum_k Q_1(s, k, x(s)), averaged over the batch."""
    q1 = critic_apply(jax.tree_util.tree_map(lambda a: a[0], critics), obs,
                      actor_apply(actor, obs, cfg.bound), cfg.multipass, model)
    return -jnp.mean(jnp.sum(q1, axis=-1))


def actor_loss_and_grad(actor, critics, cfg: Config, obs, batch: Batch | None = None,
                        model=None):
    """The actor loss and its gradient. ``bound="inverting"``: Hausknecht & Stone's inverting
    gradients (2016) on the unsquashed parameters p: dQ/dp is scaled by (1 - p) / 2 where it
    pushes p up and by (p + 1) / 2 where it pushes p down, so that p approaches the bounds
    ever more slowly and is pushed back beyond them, and the gradient never vanishes at a
    bound as tanh's does (a parameter squashed to -1 stays there).

    ``actor_grad="own"``: every head Q_k still sees both parameters, but only those of action k
    (MODE_PARAMS) carry its gradient (the others pass through stop_gradient), so that the value
    of EV or series does not move the clutched engine torque, and so on.

    With the teacher (``batch`` holds its labels), :func:`teacher_bc_loss` of the parameters p
    (unclipped with inverting gradients, tanh's output otherwise) is added, its gradient to p
    taken unscaled by the inverting factor, times ``teacher_weight`` x ``teacher_bc_weight``."""
    teach = _taught(cfg, batch)
    if cfg.bound == "tanh" and cfg.actor_grad == "all" and not teach:
        return jax.value_and_grad(actor_loss)(actor, critics, cfg, obs, model)
    c1 = jax.tree_util.tree_map(lambda a: a[0], critics)
    if cfg.bound == "tanh":
        p, vjp = jax.vjp(lambda a: actor_apply(a, obs, "tanh"), actor)
    else:
        p, vjp = jax.vjp(lambda a: mlp(a, obs), actor)
    if cfg.actor_grad == "own":
        masks = jnp.asarray(MODE_PARAMS[cfg.action_modes], jnp.float32)

        def q_sum(x):
            heads = [critic_apply(c1, obs, m * x + (1 - m) * jax.lax.stop_gradient(x),
                                  cfg.multipass, model)[..., k]
                     for k, m in enumerate(masks)]
            return jnp.sum(jnp.stack(heads, axis=-1))
    else:
        q_sum = lambda x: jnp.sum(critic_apply(c1, obs, x, cfg.multipass, model))  # noqa: E731
    q, dq = jax.value_and_grad(q_sum)(p)
    n = obs.shape[0]
    cot = -dq / n if cfg.bound == "tanh" else -dq * jnp.where(
        dq > 0, (1.0 - p) * 0.5, (p + 1.0) * 0.5) / n
    loss = -q / n
    if teach:
        bc, d_bc = jax.value_and_grad(teacher_bc_loss)(
            p, batch.teacher_k, batch.teacher_x, cfg.teacher_weight * cfg.teacher_bc_weight,
            cfg.action_modes)
        cot, loss = cot + d_bc, loss + bc
    (grads,) = vjp(cot)
    return loss, grads


def soft_update(target, online, tau):
    return jax.tree_util.tree_map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def update(cfg: Config, agent: Agent, batch: Batch, key, discount=None, model=None):
    """One critic update; every ``delay`` updates also the actor and the targets (``discount``:
    see td_target; ``model``: :func:`step_model`)."""
    a_opt, c_opt = optimizers(cfg)
    now = later = x_next = None
    if model is not None:   # the step's terms at (s, x) and (s', x~) in one pass
        x_next = target_action(cfg, agent, batch.next_obs, key)
        both = model(jnp.concatenate([batch.obs, batch.next_obs]),
                     jnp.concatenate([batch.x, x_next]))
        b = batch.obs.shape[0]
        now, later = tuple(t[:b] for t in both), tuple(t[b:] for t in both)
    y = td_target(cfg, agent, batch, key, discount, model, later, x_next)
    (c_loss, q_mean), grads = jax.value_and_grad(critic_loss, has_aux=True)(
        agent.critics, cfg, batch, y, model, now)
    upd, c_state = c_opt.update(grads, agent.critic_opt, agent.critics)
    critics = optax.apply_updates(agent.critics, upd)
    n = agent.updates + 1

    def delayed(_):
        a_loss, g = actor_loss_and_grad(agent.actor, critics, cfg, batch.obs, batch, model)
        u, a_state = a_opt.update(g, agent.actor_opt, agent.actor)
        actor = optax.apply_updates(agent.actor, u)
        return (actor, a_state, soft_update(agent.actor_target, actor, cfg.tau),
                soft_update(agent.critics_target, critics, cfg.tau), a_loss)

    def skip(_):
        return (agent.actor, agent.actor_opt, agent.actor_target, agent.critics_target,
                jnp.float32(jnp.nan))

    actor, a_state, actor_t, critics_t, a_loss = jax.lax.cond(n % cfg.delay == 0, delayed, skip,
                                                              None)
    agent = Agent(actor, critics, actor_t, critics_t, a_state, c_state, n)
    return agent, dict(critic=c_loss, actor=a_loss, q=q_mean)


def greedy(cfg: Config, actor, critic, obs, model=None):
    """Deterministic policy: x = x(s), k = argmax_k Q(s, k, x), Q the policy's critic
    (:func:`policy_critic`)."""
    x = actor_apply(actor, obs, cfg.bound)
    q = critic_apply(critic, obs, x, cfg.multipass, model)
    return jnp.argmax(q, axis=-1).astype(jnp.int32), x


def first_critic(critics):
    """Q_1 of the stacked critics, as one network."""
    return jax.tree_util.tree_map(lambda a: a[0], critics)


def mean_critic(critics):
    """The mean of the stacked critics (leading axis n) as one network of n times their width:
    the first layer's units side by side, the hidden layers block-diagonal and the output
    layer's rows side by side over n, so that ``critic_apply(mean_critic(c), ...)`` is the mean
    of ``critic_apply`` of each (up to float rounding; ReLU acts unit by unit). One critic:
    itself."""
    n = critics[0]["w"].shape[0]
    if n == 1:
        return first_critic(critics)
    last = len(critics) - 1
    out = []
    for i, layer in enumerate(critics):
        w, b = layer["w"], layer["b"]                    # (n, in, out), (n, out)
        if i == 0:
            out.append(dict(w=jnp.concatenate(list(w), axis=1), b=jnp.concatenate(list(b))))
        elif i < last:
            out.append(dict(w=jax.scipy.linalg.block_diag(*w), b=jnp.concatenate(list(b))))
        else:
            out.append(dict(w=jnp.concatenate(list(w), axis=0) / n, b=jnp.mean(b, axis=0)))
    return out


def policy_critic(cfg: Config, critics):
    """The critic that picks the discrete action (``cfg.policy_critic``): the twins' mean
    (:func:`mean_critic`) or Q_1 (:func:`first_critic`)."""
    return mean_critic(critics) if cfg.policy_critic == "mean" else first_critic(critics)


def epsilon_at(cfg: Config, step):
    frac = jnp.clip(step / max(cfg.epsilon_decay_steps, 1), 0.0, 1.0)
    return cfg.epsilon_start + frac * (cfg.epsilon_end - cfg.epsilon_start)


def explore(cfg: Config, agent: Agent, obs, step, key, model=None):
    """Acting while training: uniform random before learning_starts, then epsilon-greedy over k
    with Gaussian noise N(0, exploration_noise) on the parameters."""
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    k_greedy, x = greedy(cfg, agent.actor, policy_critic(cfg, agent.critics), obs, model)
    x = jnp.clip(x + cfg.exploration_noise * jax.random.normal(k1, x.shape), -1.0, 1.0)
    k_rand = jax.random.randint(k2, (), 0, cfg.action_modes)
    k = jnp.where(jax.random.uniform(k3) < epsilon_at(cfg, step), k_rand, k_greedy)
    warm = step < cfg.learning_starts
    k = jnp.where(warm, jax.random.randint(k4, (), 0, cfg.action_modes), k)
    x = jnp.where(warm, jax.random.uniform(k5, x.shape, jnp.float32, -1.0, 1.0), x)
    return k.astype(jnp.int32), x


# --------------------------------------------------------------------------- training chunk


class TrainState(NamedTuple):
    agent: Agent
    buffer: Buffer
    env_state: E.EnvState
    obs: jax.Array
    key: jax.Array
    step: jax.Array


def init_train_state(cfg: Config, params: E.EnvParams) -> TrainState:
    """The agent, replay buffer and environments before the first step, from ``cfg.seed``."""
    return _init_train_state_jit(replace(cfg, seed=0), params, jnp.int32(cfg.seed))


def _init_train_state(cfg: Config, params: E.EnvParams, seed) -> TrainState:
    key = jax.random.PRNGKey(seed)
    key, ka, ke = jax.random.split(key, 3)
    if cfg.n_envs > 1 or cfg.n_step > 1:
        env_state, obs = reset_staggered(params, ke, cfg.n_envs)
    else:
        env_state, obs = E.reset(params, ke)
    return TrainState(init_agent(cfg, ka), init_buffer(cfg), env_state, obs, key,
                      jnp.asarray(0, jnp.int32))


# One compiled program for every seed (the seed a traced argument): run op by op, its ~100
# small operations were compiled one by one, ~5 s more per process; the same numbers.
_init_train_state_jit = jax.jit(_init_train_state, static_argnums=0)


def reset_staggered(params: E.EnvParams, key, n_envs: int):
    """``n_envs`` environments (leading axis), each with its own SOC0 draw, environment i
    started at step ``i * n_steps // n_envs`` of the cycle with the engine off (so that together
    they cover the whole cycle from the first chunk on); after their first episode all start at
    step 0 (or, with trips of varying length, at their own drawn start; the first trips then
    start at the staggered step too)."""
    states, _ = jax.vmap(lambda k: E.reset(params, k))(jax.random.split(key, n_envs))
    t0 = jnp.arange(n_envs, dtype=jnp.int32) * params.n_steps // n_envs
    # To the end of the cycle's copy they start in (jitter_copies; the cycle's own end alone).
    per_copy = params.n_steps // params.n_copies
    copy = t0 // per_copy
    n_ends = 1 if params.trip_end_steps is None else params.trip_end_steps.shape[0]
    end = (copy * (n_ends // params.n_copies)).astype(jnp.int32)
    d0 = jnp.where(params.trip_start_max > 0, params.distance_m[t0],
                   params.distance_m[copy * per_copy]).astype(jnp.float32)
    states = states._replace(t=t0, d0=d0, end=end, t0=t0)
    obs = jax.vmap(lambda t, soc, on, d, e: E._obs_at(params, t, soc, on, d, e, t))(
        t0, states.soc, states.engine_on, states.d0, end)
    return states, obs


def _no_update(agent):
    """Before learning starts: the agent as it is, NaN losses."""
    nan = jnp.float32(jnp.nan)
    return agent, dict(critic=nan, actor=nan, q=nan)


def train_chunk(cfg: Config, params: E.EnvParams, ts: TrainState, n_steps: int):
    """``n_steps`` of act / step / store / update, as one ``lax.scan``. Returns the new state and
    per-step metrics (reward, done, the episode's cost and return at its end, losses)."""
    model = step_model(cfg, params)

    def body(ts: TrainState, _):
        key, k_act, k_upd, k_smp, k_rst = jax.random.split(ts.key, 5)
        k, x = explore(cfg, ts.agent, ts.obs, ts.step, k_act, model)
        es, obs2, r, done, info = E.step(params, ts.env_state,
                                         *to_env_action(cfg.action_modes, k, x))
        buf = buffer_add(ts.buffer, ts.obs, k, x, r, obs2, done.astype(jnp.float32))
        ep_cost, ep_return = es.ep_cost, es.ep_return
        es_reset, obs_reset = E.reset(params, k_rst)
        es = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), es_reset, es)
        obs2 = jnp.where(done, obs_reset, obs2)

        def learn(agent):
            return update(cfg, agent, buffer_sample(buf, k_smp, cfg.batch_size), k_upd,
                          model=model)

        agent, losses = jax.lax.cond(buf.size >= cfg.learning_starts, learn, _no_update, ts.agent)
        out = dict(reward=r, done=done, episode_cost=ep_cost, episode_return=ep_return,
                   infeasible=info["infeasible"], **{f"loss_{n}": v for n, v in losses.items()})
        return TrainState(agent, buf, es, obs2, key, ts.step + 1), out

    return jax.lax.scan(body, ts, None, length=n_steps)


def label_pending(cfg: Config, params: E.EnvParams, buf: Buffer, pending: E.EnvState) -> Buffer:
    """The teacher's labels of the last ``teacher_every`` vectorized steps' transitions, from
    their states ``pending`` (leading axes: step, environment), written into the buffer where
    :func:`~phev_ems.rl.buffer.buffer_add_many` stored them (the newest slots, step-major)."""
    flat = jax.tree_util.tree_map(lambda a: a.reshape((-1,) + a.shape[2:]), pending)
    k, x, r = jax.vmap(lambda s: E.teacher_action(params, s, cfg.teacher_points))(flat)
    cap = buf.obs.shape[0]
    i = (buf.ptr - k.shape[0] + jnp.arange(k.shape[0])) % cap
    return buf._replace(teacher_k=buf.teacher_k.at[i].set(k), teacher_x=buf.teacher_x.at[i].set(x),
                        teacher_r=buf.teacher_r.at[i].set(r))


def train_chunk_vec(cfg: Config, params: E.EnvParams, ts: TrainState, n_steps: int):
    """:func:`train_chunk` with ``cfg.n_envs`` environments stepped in parallel (vmap):
    ``n_steps`` environment steps in all, i.e. ``n_steps // n_envs`` vectorized steps, each
    followed by ``cfg.updates_per_step`` gradient updates. Per-step metrics have a leading
    axis of vectorized steps and one of environments."""
    m = cfg.n_envs
    every = cfg.teacher_every
    model = step_model(cfg, params)

    def body(carry, i):
        ts, pending = carry
        key, k_act, k_upd, k_rst = jax.random.split(ts.key, 4)
        steps = ts.step + jnp.arange(m, dtype=jnp.int32)
        k, x = jax.vmap(lambda o, s, kk: explore(cfg, ts.agent, o, s, kk, model))(
            ts.obs, steps, jax.random.split(k_act, m))
        ka, xa = to_env_action(cfg.action_modes, k, x)
        es, obs2, r, done, info = jax.vmap(lambda s, kk, xx: E.step(params, s, kk, xx))(
            ts.env_state, ka, xa)
        unlabelled = (jnp.full((m,), -1, jnp.int32), jnp.zeros((m, PARAM_DIM), jnp.float32),
                      jnp.zeros((m, cfg.action_modes), jnp.float32))
        buf = buffer_add_many(ts.buffer, ts.obs, k, x, r, obs2, done.astype(jnp.float32),
                              unlabelled if cfg.teacher else None)
        if cfg.teacher:   # the states of this group of steps, labelled after its last
            j = i % every
            pending = jax.tree_util.tree_map(lambda p, a: p.at[j].set(a), pending, ts.env_state)
            buf = jax.lax.cond(j == every - 1, lambda b: label_pending(cfg, params, b, pending),
                               lambda b: b, buf)
        ep_cost, ep_return = es.ep_cost, es.ep_return
        es_reset, obs_reset = jax.vmap(lambda kk: E.reset(params, kk))(
            jax.random.split(k_rst, m))
        sel = lambda a, b: jnp.where(done.reshape(done.shape + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
        es = jax.tree_util.tree_map(sel, es_reset, es)
        obs2 = sel(obs_reset, obs2)

        def one_update(agent, kk):
            k_smp, k_u = jax.random.split(kk)
            if cfg.n_step > 1:
                batch, disc = buffer_sample_nstep(buf, k_smp, cfg.batch_size, cfg.n_step, m,
                                                  cfg.gamma)
                return update(cfg, agent, batch, k_u, disc, model)
            return update(cfg, agent, buffer_sample(buf, k_smp, cfg.batch_size), k_u,
                          model=model)

        def learn(agent):
            agent, losses = jax.lax.scan(one_update, agent,
                                         jax.random.split(k_upd, cfg.updates_per_step))
            return agent, jax.tree_util.tree_map(jnp.nanmean, losses)

        agent, losses = jax.lax.cond(buf.size >= cfg.learning_starts, learn, _no_update, ts.agent)
        out = dict(reward=r, done=done, episode_cost=ep_cost, episode_return=ep_return,
                   infeasible=info["infeasible"], **{f"loss_{n}": v for n, v in losses.items()})
        return (TrainState(agent, buf, es, obs2, key, ts.step + m), pending), out

    # Groups of teacher_every steps from the chunk's start; a last, shorter group is labelled
    # at the chunk's end, so every transition of a chunk leaves it labelled.
    n_vec = n_steps // m
    pending = (jax.tree_util.tree_map(lambda a: jnp.zeros((every,) + a.shape, a.dtype),
                                      ts.env_state) if cfg.teacher else None)
    (ts, pending), out = jax.lax.scan(body, (ts, pending), jnp.arange(n_vec))
    rest = n_vec % every if cfg.teacher else 0
    if rest:
        last = jax.tree_util.tree_map(lambda p: p[:rest], pending)
        ts = ts._replace(buffer=label_pending(cfg, params, ts.buffer, last))
    return ts, out


def train_chunk_any(cfg: Config, params: E.EnvParams, ts: TrainState, n_steps: int):
    """:func:`train_chunk` for one environment and one-step targets, :func:`train_chunk_vec`
    otherwise."""
    if cfg.n_envs > 1 or cfg.n_step > 1:
        return train_chunk_vec(cfg, params, ts, n_steps)
    return train_chunk(cfg, params, ts, n_steps)


_train_chunk_jit = jax.jit(train_chunk_any, static_argnums=(0, 3), donate_argnums=(2,))


def train_chunk_jit(cfg: Config, params: E.EnvParams, ts: TrainState, n_steps: int):
    """:func:`train_chunk_any` compiled once for all seeds (the seed only draws the initial
    state, :func:`init_train_state`; with it in the static config every seed compiled the chunk
    again, ~10 s) and, with constant learning rates, for every run length (``total_steps``
    only sets the length of the learning-rate decay, :func:`optimizers`)."""
    same = dict(seed=0) if cfg.lr_final_fraction != 1.0 else dict(seed=0, total_steps=1)
    return _train_chunk_jit(replace(cfg, **same), params, ts, n_steps)
