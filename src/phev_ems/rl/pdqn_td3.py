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
* ``algo="pdqn"``: one critic, no smoothing, delay 1. ``algo="mp-dqn"``: multi-pass Q, so that
  Q_k sees only x_k (the other parameter zeroed), with twin critics as pdqn-td3.
"""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field, fields, replace
from typing import NamedTuple

import jax
import jax.numpy as jnp
import optax

from ..defaults import ALGOS, TRAIN_STEPS
from ..errors import InputError
from . import env as E
from .actions import MODE_PARAMS, PARAM_DIM, to_env_action

OBS_DIM = 3
"""Observation length of the paper's observation (Config.obs_dim gives the configured one)."""


def _agent_env() -> E.EnvConfig:
    """The agent's training environment: the paper's episodes, with the ECMS-style reward weight
    2.0, the trip observation, the trip-based weight (trip_gain 5) and the steeper weight below
    the SOC floor (floor_gain 10); docs/pdqn_td3.md, "Sample efficiency"."""
    return E.EnvConfig(equivalence_factor=2.0, observation="trip", trip_gain=5.0,
                       floor_gain=10.0)


@dataclass(frozen=True)
class Config:
    """Training configuration (saved as config.json next to every run)."""

    algo: str = "pdqn-td3"
    """pdqn-td3 (twin critics, smoothing, delay), pdqn (single critic) or mp-dqn (multi-pass)."""
    total_steps: int = TRAIN_STEPS
    """Environment steps (all environments together); rounded up to whole chunks. The paper
    trains ~1.7e5: 32 episodes of 3 x WLTC (docs/pdqn_td3.md, "Sample efficiency")."""
    seed: int = 0
    """Seed of all randomness (network init, exploration, SOC0 draws, minibatches)."""
    env: E.EnvConfig = field(default_factory=_agent_env)
    """The training environment (cycle, SOC0 randomization, reward). Its ``equivalence_factor``
    is 2.0 here, the charge-sustaining equivalence factor of the ECMS baseline (docs/model.md);
    1.0 is the paper's reward. Also the trip observation and trip-based reward weight
    (``observation``, ``trip_gain``, ``floor_gain``)."""
    gamma: float = 0.5
    """Discount factor (Table 2: 0.99). With the reward's equivalence factor carrying the value
    of battery energy, a short horizon suffices and gives far less noisy TD targets
    (docs/pdqn_td3.md has the measurements)."""
    tau: float = 0.001
    """Soft target update rate (Table 2)."""
    actor_lr: float = 1e-4
    """Actor learning rate, Adam (Table 2)."""
    critic_lr: float = 1e-3
    """Critic learning rate, Adam (Table 2)."""
    buffer_size: int = 200_000
    """Replay buffer capacity in transitions (Table 2)."""
    batch_size: int = 128
    """Minibatch size (Table 2)."""
    hidden: int = 64
    """Width of both hidden layers of actor and critics (Table 2: 64 x 64)."""
    learning_starts: int = 512
    """Transitions collected with uniform random actions before updates start (Table 2)."""
    policy_noise: float = 0.2
    """sigma of the target-policy smoothing noise (not in the paper; TD3's default)."""
    noise_clip: float = 0.5
    """c, the clip of the smoothing noise (TD3's default)."""
    policy_delay: int = 2
    """d, critic updates per actor and target update (TD3's default)."""
    exploration_noise: float = 0.1
    """Standard deviation of the Gaussian noise on the parameters while acting (paper: 0.02,
    which explored too little here; see docs/pdqn_td3.md)."""
    epsilon_start: float = 1.0
    """Initial epsilon of the epsilon-greedy choice of the discrete action (paper)."""
    epsilon_end: float = 0.02
    """Final epsilon, reached linearly after epsilon_decay_steps."""
    epsilon_decay_steps: int = 60_000
    """Steps of the linear epsilon decay (not in the paper)."""
    lr_final_fraction: float = 1.0
    """Both learning rates decay linearly to this fraction of their start over the run
    (1.0: constant, as in the paper)."""
    chunk_steps: int = 5400
    """Environment steps per compiled chunk; checkpoints, evaluation and progress per chunk."""
    bound: str = "inverting"
    """How the actor keeps x in [-1, 1]: tanh, or inverting gradients (both named by the issue;
    see actor_loss_and_grad)."""
    action_modes: int = 3
    """The agent's discrete actions: 2, the paper's (the clutch; clutch open means EV or series
    through the engine-off band of x_0); 3, EV, series and clutch engaged, so that the critics,
    not the actor's gradient, choose between EV and series (see to_env_action)."""
    n_envs: int = 4
    """Environments stepped in parallel (vmap), started at evenly spaced points of the cycle;
    each chunk still has chunk_steps environment steps in all."""
    updates_per_step: int = 2
    """Gradient updates per (vectorized) step of the n_envs environments (default: 2 per 4
    environment steps, an update-to-data ratio of 0.5)."""
    actor_grad: str = "own"
    """Which critic heads move which parameter in the actor update: ``all`` (P-DQN: every
    parameter by the gradient of sum_k Q_k) or ``own`` (each parameter only by the heads of the
    discrete actions that use it, MODE_PARAMS; see actor_loss_and_grad)."""
    n_step: int = 1
    """Steps of the return in the TD target (1: the paper's one-step target; see
    buffer_sample_nstep)."""

    def validate(self):
        if self.algo not in ALGOS:
            raise InputError(f"unknown algo '{self.algo}' (available: {', '.join(ALGOS)})")
        for name in ("total_steps", "buffer_size", "batch_size", "hidden", "chunk_steps",
                     "policy_delay", "n_envs", "updates_per_step", "n_step"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"{name} must be >= 1")
        self.env.validate()
        if self.actor_grad not in ("all", "own"):
            raise InputError(f"actor_grad must be all or own, got {self.actor_grad!r}")
        if self.buffer_size % self.n_envs:
            raise InputError(f"buffer_size ({self.buffer_size}) must be a multiple of n_envs "
                             f"({self.n_envs})")
        if self.chunk_steps % self.n_envs:
            raise InputError(f"chunk_steps ({self.chunk_steps}) must be a multiple of n_envs "
                             f"({self.n_envs})")
        if self.bound not in BOUNDS:
            raise InputError(f"unknown bound '{self.bound}' (available: {', '.join(BOUNDS)})")
        if self.action_modes not in MODE_PARAMS:
            raise InputError(f"action_modes must be 2 or 3, got {self.action_modes}")
        return self

    @property
    def obs_dim(self) -> int:
        """Length of the observation of ``env.observation``."""
        return E.obs_dim(self.env.observation)

    @property
    def twin(self) -> bool:
        return self.algo in ("pdqn-td3", "mp-dqn")

    @property
    def multipass(self) -> bool:
        return self.algo == "mp-dqn"

    @property
    def smoothing(self) -> bool:
        return self.algo in ("pdqn-td3", "mp-dqn")

    @property
    def delay(self) -> int:
        return self.policy_delay if self.algo in ("pdqn-td3", "mp-dqn") else 1


def configure(cfg: Config, **overrides) -> Config:
    """``cfg`` with fields replaced by name, whether they belong to the agent (``gamma``) or to
    its environment (``cycle``, ``soc0_low``, ...). An unknown name is an InputError."""
    agent_keys = {f.name for f in fields(Config)} - {"env"}
    env_keys = {f.name for f in fields(E.EnvConfig)}
    unknown = sorted(set(overrides) - agent_keys - env_keys)
    if unknown:
        near = difflib.get_close_matches(unknown[0], sorted(agent_keys | env_keys), n=1)
        hint = f" (did you mean '{near[0]}'?)" if near else ""
        raise InputError(f"unknown training setting '{unknown[0]}'{hint}")
    env = replace(cfg.env, **{k: v for k, v in overrides.items() if k in env_keys})
    return replace(cfg, env=env, **{k: v for k, v in overrides.items() if k in agent_keys})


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


BOUNDS = ("tanh", "inverting")


def actor_apply(params, obs, bound: str = "tanh"):
    """x(s): both discrete actions' parameters in [-1, 1]: tanh of the last layer, or (inverting
    gradients) the last layer clipped, which the actor update keeps inside the bounds."""
    out = mlp(params, obs)
    return jnp.tanh(out) if bound == "tanh" else jnp.clip(out, -1.0, 1.0)


def n_modes(critic) -> int:
    """Number of discrete actions of a critic (its output width; static under jit)."""
    return critic[-1]["b"].shape[-1]


def critic_apply(params, obs, x, multipass: bool):
    """Q(s, ., x): one value per discrete action. Multi-pass: Q_k from the input with only the
    parameter of action k (MODE_PARAMS)."""
    if not multipass:
        return mlp(params, jnp.concatenate([obs, x], axis=-1))
    n = n_modes(params)
    masks = jnp.asarray(MODE_PARAMS[n], dtype=x.dtype)
    passes = jax.vmap(lambda m: mlp(params, jnp.concatenate([obs, x * m], axis=-1)))(masks)
    return jnp.stack([passes[k, ..., k] for k in range(n)], axis=-1)


def critics_apply(critics, obs, x, multipass: bool):
    """All critics at once (params stacked on a leading axis): shape (n_critics, ..., 2)."""
    return jax.vmap(lambda p: critic_apply(p, obs, x, multipass))(critics)


# --------------------------------------------------------------------------- agent state


class Agent(NamedTuple):
    actor: list
    critics: list           # stacked over critics
    actor_target: list
    critics_target: list
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    updates: jax.Array      # number of critic updates done


def optimizers(cfg: Config):
    """Adam for actor and critics, with the optional linear learning-rate decay."""
    def lr(base, updates):
        if cfg.lr_final_fraction == 1.0:
            return base
        return optax.linear_schedule(base, base * cfg.lr_final_fraction, max(updates, 1))

    n = max(cfg.total_steps - cfg.learning_starts, 1)
    return (optax.adam(lr(cfg.actor_lr, n // cfg.delay)), optax.adam(lr(cfg.critic_lr, n)))


def init_agent(cfg: Config, key) -> Agent:
    ka, kc = jax.random.split(key)
    n_critics = 2 if cfg.twin else 1
    h = cfg.hidden
    d = cfg.obs_dim
    actor = mlp_init(ka, [d, h, h, PARAM_DIM])
    critics = jax.vmap(lambda k: mlp_init(k, [d + PARAM_DIM, h, h, cfg.action_modes]))(
        jax.random.split(kc, n_critics))
    a_opt, c_opt = optimizers(cfg)
    copy = lambda t: jax.tree_util.tree_map(jnp.array, t)  # noqa: E731  (distinct buffers)
    return Agent(actor, critics, copy(actor), copy(critics), a_opt.init(actor),
                 c_opt.init(critics), jnp.asarray(0, jnp.int32))


class Batch(NamedTuple):
    obs: jax.Array      # (B, obs_dim)
    k: jax.Array        # (B,) int32
    x: jax.Array        # (B, 2) parameters as acted
    reward: jax.Array   # (B,)
    next_obs: jax.Array
    done: jax.Array     # (B,) 1.0 at the episode's last step


def td_target(cfg: Config, agent: Agent, batch: Batch, key, discount=None):
    """y = r + gamma (1 - done) max_k min_i Q'_i(s', k, x~(s')). ``discount`` (per sample)
    replaces gamma for n-step returns (r then the discounted n-step reward sum, s' the state
    after its last step: gamma^n, or gamma^j when the episode ended after j steps)."""
    x_next = actor_apply(agent.actor_target, batch.next_obs, cfg.bound)
    if cfg.smoothing:
        noise = jnp.clip(cfg.policy_noise * jax.random.normal(key, x_next.shape),
                         -cfg.noise_clip, cfg.noise_clip)
        x_next = jnp.clip(x_next + noise, -1.0, 1.0)
    q_next = critics_apply(agent.critics_target, batch.next_obs, x_next, cfg.multipass)
    q_next = jnp.min(q_next, axis=0).max(axis=-1)
    g = cfg.gamma if discount is None else discount
    return batch.reward + g * (1.0 - batch.done) * q_next


def critic_loss(critics, cfg: Config, batch: Batch, y):
    """Sum over critics of the mean squared TD error of the taken discrete action."""
    q = critics_apply(critics, batch.obs, batch.x, cfg.multipass)           # (n, B, 2)
    q_taken = jnp.take_along_axis(q, batch.k[None, :, None], axis=-1)[..., 0]  # (n, B)
    return jnp.sum(jnp.mean((q_taken - y[None]) ** 2, axis=-1)), jnp.mean(q_taken)


def actor_loss(actor, critics, cfg: Config, obs):
    """-sum_k Q_1(s, k, x(s)), averaged over the batch."""
    q1 = critic_apply(jax.tree_util.tree_map(lambda a: a[0], critics), obs,
                      actor_apply(actor, obs, cfg.bound), cfg.multipass)
    return -jnp.mean(jnp.sum(q1, axis=-1))


def actor_loss_and_grad(actor, critics, cfg: Config, obs):
    """The actor loss and its gradient. ``bound="inverting"``: Hausknecht & Stone's inverting
    gradients (2016) on the unsquashed parameters p: dQ/dp is scaled by (1 - p) / 2 where it
    pushes p up and by (p + 1) / 2 where it pushes p down, so that p approaches the bounds
    ever more slowly and is pushed back beyond them, and the gradient never vanishes at a
    bound as tanh's does (a parameter squashed to -1 stays there).

    ``actor_grad="own"``: every head Q_k still sees both parameters, but only those of action k
    (MODE_PARAMS) carry its gradient (the others pass through stop_gradient), so that the value
    of EV or series does not move the clutched engine torque, and so on."""
    if cfg.bound == "tanh" and cfg.actor_grad == "all":
        return jax.value_and_grad(actor_loss)(actor, critics, cfg, obs)
    c1 = jax.tree_util.tree_map(lambda a: a[0], critics)
    if cfg.bound == "tanh":
        p, vjp = jax.vjp(lambda a: actor_apply(a, obs, "tanh"), actor)
    else:
        p, vjp = jax.vjp(lambda a: mlp(a, obs), actor)
    if cfg.actor_grad == "own":
        masks = jnp.asarray(MODE_PARAMS[n_modes(c1)], jnp.float32)

        def q_sum(x):
            heads = [critic_apply(c1, obs, m * x + (1 - m) * jax.lax.stop_gradient(x),
                                  cfg.multipass)[..., k] for k, m in enumerate(masks)]
            return jnp.sum(jnp.stack(heads, axis=-1))
    else:
        q_sum = lambda x: jnp.sum(critic_apply(c1, obs, x, cfg.multipass))  # noqa: E731
    q, dq = jax.value_and_grad(q_sum)(p)
    if cfg.bound == "tanh":
        n = obs.shape[0]
        (grads,) = vjp(-dq / n)
        return -q / n, grads
    scale = jnp.where(dq > 0, (1.0 - p) * 0.5, (p + 1.0) * 0.5)
    n = obs.shape[0]
    (grads,) = vjp(-dq * scale / n)
    return -q / n, grads


def soft_update(target, online, tau):
    return jax.tree_util.tree_map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


def update(cfg: Config, agent: Agent, batch: Batch, key, discount=None):
    """One critic update; every ``delay`` updates also the actor and the targets (``discount``:
    see td_target)."""
    a_opt, c_opt = optimizers(cfg)
    y = td_target(cfg, agent, batch, key, discount)
    (c_loss, q_mean), grads = jax.value_and_grad(critic_loss, has_aux=True)(
        agent.critics, cfg, batch, y)
    upd, c_state = c_opt.update(grads, agent.critic_opt, agent.critics)
    critics = optax.apply_updates(agent.critics, upd)
    n = agent.updates + 1

    def delayed(_):
        a_loss, g = actor_loss_and_grad(agent.actor, critics, cfg, batch.obs)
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


def greedy(cfg: Config, actor, critic1, obs):
    """Deterministic policy: x = x(s), k = argmax_k Q_1(s, k, x)."""
    x = actor_apply(actor, obs, cfg.bound)
    q = critic_apply(critic1, obs, x, cfg.multipass)
    return jnp.argmax(q, axis=-1).astype(jnp.int32), x


def first_critic(critics):
    return jax.tree_util.tree_map(lambda a: a[0], critics)


def epsilon_at(cfg: Config, step):
    frac = jnp.clip(step / max(cfg.epsilon_decay_steps, 1), 0.0, 1.0)
    return cfg.epsilon_start + frac * (cfg.epsilon_end - cfg.epsilon_start)


def explore(cfg: Config, agent: Agent, obs, step, key):
    """Acting while training: uniform random before learning_starts, then epsilon-greedy over k
    with Gaussian noise N(0, exploration_noise) on the parameters."""
    k1, k2, k3, k4, k5 = jax.random.split(key, 5)
    k_greedy, x = greedy(cfg, agent.actor, first_critic(agent.critics), obs)
    x = jnp.clip(x + cfg.exploration_noise * jax.random.normal(k1, x.shape), -1.0, 1.0)
    k_rand = jax.random.randint(k2, (), 0, cfg.action_modes)
    k = jnp.where(jax.random.uniform(k3) < epsilon_at(cfg, step), k_rand, k_greedy)
    warm = step < cfg.learning_starts
    k = jnp.where(warm, jax.random.randint(k4, (), 0, cfg.action_modes), k)
    x = jnp.where(warm, jax.random.uniform(k5, x.shape, jnp.float32, -1.0, 1.0), x)
    return k.astype(jnp.int32), x


# --------------------------------------------------------------------------- replay buffer


class Buffer(NamedTuple):
    obs: jax.Array
    k: jax.Array
    x: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    done: jax.Array
    ptr: jax.Array
    size: jax.Array


def init_buffer(cfg: Config) -> Buffer:
    n = cfg.buffer_size
    z = lambda *s: jnp.zeros((n, *s), jnp.float32)  # noqa: E731
    return Buffer(z(cfg.obs_dim), jnp.zeros((n,), jnp.int32), z(PARAM_DIM), z(), z(cfg.obs_dim),
                  z(),
                  jnp.asarray(0, jnp.int32), jnp.asarray(0, jnp.int32))


def buffer_add(b: Buffer, obs, k, x, r, next_obs, done) -> Buffer:
    i = b.ptr
    n = b.obs.shape[0]
    return Buffer(b.obs.at[i].set(obs), b.k.at[i].set(k), b.x.at[i].set(x),
                  b.reward.at[i].set(r), b.next_obs.at[i].set(next_obs),
                  b.done.at[i].set(done), (i + 1) % n, jnp.minimum(b.size + 1, n))


def buffer_sample(b: Buffer, key, batch_size: int) -> Batch:
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(b.size, 1))
    return Batch(b.obs[idx], b.k[idx], b.x[idx], b.reward[idx], b.next_obs[idx], b.done[idx])


# --------------------------------------------------------------------------- training chunk


class TrainState(NamedTuple):
    agent: Agent
    buffer: Buffer
    env_state: E.EnvState
    obs: jax.Array
    key: jax.Array
    step: jax.Array


def init_train_state(cfg: Config, params: E.EnvParams) -> TrainState:
    key = jax.random.PRNGKey(cfg.seed)
    key, ka, ke = jax.random.split(key, 3)
    if cfg.n_envs > 1 or cfg.n_step > 1:
        env_state, obs = reset_staggered(params, ke, cfg.n_envs)
    else:
        env_state, obs = E.reset(params, ke)
    return TrainState(init_agent(cfg, ka), init_buffer(cfg), env_state, obs, key,
                      jnp.asarray(0, jnp.int32))


def reset_staggered(params: E.EnvParams, key, n_envs: int):
    """``n_envs`` environments (leading axis), each with its own SOC0 draw, environment i
    started at step ``i * n_steps // n_envs`` of the cycle with the engine off (so that together
    they cover the whole cycle from the first chunk on); after their first episode all start at
    step 0."""
    states, _ = jax.vmap(lambda k: E.reset(params, k))(jax.random.split(key, n_envs))
    t0 = jnp.arange(n_envs, dtype=jnp.int32) * params.n_steps // n_envs
    states = states._replace(t=t0)
    obs = jax.vmap(lambda t, soc, on: E._obs_at(params, t, soc, on))(t0, states.soc,
                                                                       states.engine_on)
    return states, obs


def _no_update(agent):
    """Before learning starts: the agent as it is, NaN losses."""
    nan = jnp.float32(jnp.nan)
    return agent, dict(critic=nan, actor=nan, q=nan)


def train_chunk(cfg: Config, params: E.EnvParams, ts: TrainState, n_steps: int):
    """``n_steps`` of act / step / store / update, as one ``lax.scan``. Returns the new state and
    per-step metrics (reward, done, the episode's cost and return at its end, losses)."""

    def body(ts: TrainState, _):
        key, k_act, k_upd, k_smp, k_rst = jax.random.split(ts.key, 5)
        k, x = explore(cfg, ts.agent, ts.obs, ts.step, k_act)
        es, obs2, r, done, info = E.step(params, ts.env_state,
                                         *to_env_action(cfg.action_modes, k, x))
        buf = buffer_add(ts.buffer, ts.obs, k, x, r, obs2, done.astype(jnp.float32))
        ep_cost, ep_return = es.ep_cost, es.ep_return
        es_reset, obs_reset = E.reset(params, k_rst)
        es = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), es_reset, es)
        obs2 = jnp.where(done, obs_reset, obs2)

        def learn(agent):
            return update(cfg, agent, buffer_sample(buf, k_smp, cfg.batch_size), k_upd)

        agent, losses = jax.lax.cond(buf.size >= cfg.learning_starts, learn, _no_update, ts.agent)
        out = dict(reward=r, done=done, episode_cost=ep_cost, episode_return=ep_return,
                   infeasible=info["infeasible"], **{f"loss_{n}": v for n, v in losses.items()})
        return TrainState(agent, buf, es, obs2, key, ts.step + 1), out

    return jax.lax.scan(body, ts, None, length=n_steps)


def buffer_sample_nstep(b: Buffer, key, batch_size: int, n: int, n_envs: int, gamma: float):
    """A minibatch of n-step transitions from a buffer filled by :func:`buffer_add_many` with
    ``n_envs`` environments (so environment e's consecutive steps lie ``n_envs`` slots apart).

    From a uniformly drawn stored step, the reward is ``sum_j gamma^j r_j`` over its ``n`` steps
    (fewer if the episode ends: the sum stops after the step with done), ``next_obs`` and
    ``done`` are those of the last summed step, and the returned discount is ``gamma^(steps
    summed)``. Only steps whose ``n - 1`` successors are already stored are drawn."""
    cap = b.obs.shape[0]
    span = (n - 1) * n_envs
    j = jax.random.randint(key, (batch_size,), 0, jnp.maximum(b.size - span, 1))
    start = (b.ptr - b.size + j) % cap
    idx = (start[:, None] + n_envs * jnp.arange(n)[None, :]) % cap          # (B, n)
    r, d = b.reward[idx], b.done[idx]
    alive = jnp.cumprod(jnp.concatenate([jnp.ones_like(d[:, :1]), 1.0 - d[:, :-1]], axis=1),
                        axis=1)                                            # step j summed
    g = gamma ** jnp.arange(n, dtype=jnp.float32)
    ret = jnp.sum(alive * g * r, axis=1)
    last = jnp.sum(alive, axis=1).astype(jnp.int32) - 1
    rows = jnp.arange(batch_size)
    end = idx[rows, last]
    batch = Batch(b.obs[start], b.k[start], b.x[start], ret, b.next_obs[end], b.done[end])
    return batch, gamma ** (last + 1).astype(jnp.float32)


def buffer_add_many(b: Buffer, obs, k, x, r, next_obs, done) -> Buffer:
    """Add a batch of transitions (leading axis) at the ring buffer's pointer."""
    m = obs.shape[0]
    n = b.obs.shape[0]
    i = (b.ptr + jnp.arange(m)) % n
    return Buffer(b.obs.at[i].set(obs), b.k.at[i].set(k), b.x.at[i].set(x),
                  b.reward.at[i].set(r), b.next_obs.at[i].set(next_obs),
                  b.done.at[i].set(done), (b.ptr + m) % n, jnp.minimum(b.size + m, n))


def train_chunk_vec(cfg: Config, params: E.EnvParams, ts: TrainState, n_steps: int):
    """:func:`train_chunk` with ``cfg.n_envs`` environments stepped in parallel (vmap):
    ``n_steps`` environment steps in all, i.e. ``n_steps // n_envs`` vectorized steps, each
    followed by ``cfg.updates_per_step`` gradient updates. Per-step metrics have a leading
    axis of vectorized steps and one of environments."""
    m = cfg.n_envs

    def body(ts: TrainState, _):
        key, k_act, k_upd, k_rst = jax.random.split(ts.key, 4)
        steps = ts.step + jnp.arange(m, dtype=jnp.int32)
        k, x = jax.vmap(lambda o, s, kk: explore(cfg, ts.agent, o, s, kk))(
            ts.obs, steps, jax.random.split(k_act, m))
        ka, xa = to_env_action(cfg.action_modes, k, x)
        es, obs2, r, done, info = jax.vmap(lambda s, kk, xx: E.step(params, s, kk, xx))(
            ts.env_state, ka, xa)
        buf = buffer_add_many(ts.buffer, ts.obs, k, x, r, obs2, done.astype(jnp.float32))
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
                return update(cfg, agent, batch, k_u, disc)
            return update(cfg, agent, buffer_sample(buf, k_smp, cfg.batch_size), k_u)

        def learn(agent):
            agent, losses = jax.lax.scan(one_update, agent,
                                         jax.random.split(k_upd, cfg.updates_per_step))
            return agent, jax.tree_util.tree_map(jnp.nanmean, losses)

        agent, losses = jax.lax.cond(buf.size >= cfg.learning_starts, learn, _no_update, ts.agent)
        out = dict(reward=r, done=done, episode_cost=ep_cost, episode_return=ep_return,
                   infeasible=info["infeasible"], **{f"loss_{n}": v for n, v in losses.items()})
        return TrainState(agent, buf, es, obs2, key, ts.step + m), out

    return jax.lax.scan(body, ts, None, length=n_steps // m)


def train_chunk_any(cfg: Config, params: E.EnvParams, ts: TrainState, n_steps: int):
    """:func:`train_chunk` for one environment and one-step targets, :func:`train_chunk_vec`
    otherwise."""
    if cfg.n_envs > 1 or cfg.n_step > 1:
        return train_chunk_vec(cfg, params, ts, n_steps)
    return train_chunk(cfg, params, ts, n_steps)


train_chunk_jit = jax.jit(train_chunk_any, static_argnums=(0, 3), donate_argnums=(2,))
