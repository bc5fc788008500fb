"""The replay buffer of PDQN-TD3: a ring buffer of transitions in JAX arrays (one per field),
filled by one environment (:func:`buffer_add`) or several stepped in parallel
(:func:`buffer_add_many`), sampled uniformly one-step (:func:`buffer_sample`) or as n-step returns
(:func:`buffer_sample_nstep`). Pure functions, usable inside ``jit`` and ``lax.scan``."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .actions import PARAM_DIM


class Batch(NamedTuple):
    obs: jax.Array      # (B, obs_dim)
    k: jax.Array        # (B,) int32
    x: jax.Array        # (B, 2) parameters as acted
    reward: jax.Array   # (B,)
    next_obs: jax.Array
    done: jax.Array     # (B,) 1.0 at the episode's last step
    teacher_k: jax.Array = None   # (B,) int32: the DP teacher's discrete action (None: no teacher)
    teacher_x: jax.Array = None   # (B, 2): the teacher's parameters (that of teacher_k used)
    teacher_r: jax.Array = None   # (B, K): the teacher's best shaped reward of each discrete action


class Buffer(NamedTuple):
    obs: jax.Array
    k: jax.Array
    x: jax.Array
    reward: jax.Array
    next_obs: jax.Array
    done: jax.Array
    ptr: jax.Array
    size: jax.Array
    teacher_k: jax.Array = None   # the teacher's labels (Config.teacher_weight > 0), else None
    teacher_x: jax.Array = None
    teacher_r: jax.Array = None


def init_buffer(cfg) -> Buffer:
    """An empty buffer of ``cfg.buffer_size`` transitions of ``cfg.obs_dim`` observations (and
    the teacher's labels with ``cfg.teacher``)."""
    n = cfg.buffer_size
    z = lambda *s: jnp.zeros((n, *s), jnp.float32)  # noqa: E731
    labels = ((jnp.zeros((n,), jnp.int32), z(PARAM_DIM), z(cfg.action_modes))
              if getattr(cfg, "teacher", False) else ())
    return Buffer(z(cfg.obs_dim), jnp.zeros((n,), jnp.int32), z(PARAM_DIM), z(), z(cfg.obs_dim),
                  z(), jnp.asarray(0, jnp.int32), jnp.asarray(0, jnp.int32), *labels)


def buffer_add(b: Buffer, obs, k, x, r, next_obs, done) -> Buffer:
    i = b.ptr
    n = b.obs.shape[0]
    return Buffer(b.obs.at[i].set(obs), b.k.at[i].set(k), b.x.at[i].set(x),
                  b.reward.at[i].set(r), b.next_obs.at[i].set(next_obs),
                  b.done.at[i].set(done), (i + 1) % n, jnp.minimum(b.size + 1, n))


def buffer_sample(b: Buffer, key, batch_size: int) -> Batch:
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(b.size, 1))
    labels = () if b.teacher_k is None else (b.teacher_k[idx], b.teacher_x[idx],
                                             b.teacher_r[idx])
    return Batch(b.obs[idx], b.k[idx], b.x[idx], b.reward[idx], b.next_obs[idx], b.done[idx],
                 *labels)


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


def buffer_add_many(b: Buffer, obs, k, x, r, next_obs, done, labels=None) -> Buffer:
    """Add a batch of transitions (leading axis) at the ring buffer's pointer (``labels``: the
    teacher's (k, x, r) of each, for a buffer that keeps them)."""
    m = obs.shape[0]
    n = b.obs.shape[0]
    i = (b.ptr + jnp.arange(m)) % n
    kept = () if labels is None else (b.teacher_k.at[i].set(labels[0]),
                                      b.teacher_x.at[i].set(labels[1]),
                                      b.teacher_r.at[i].set(labels[2]))
    return Buffer(b.obs.at[i].set(obs), b.k.at[i].set(k), b.x.at[i].set(x),
                  b.reward.at[i].set(r), b.next_obs.at[i].set(next_obs),
                  b.done.at[i].set(done), (b.ptr + m) % n, jnp.minimum(b.size + m, n), *kept)
