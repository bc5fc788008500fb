"""Training-throughput benchmark rows for benchmarks/bench.py."""

from __future__ import annotations

import time

import jax

from ..cycles import load_cycle
from .pdqn_td3 import Config, init_train_state, train_chunk_jit
from .train import env_params_of


def rl_rows(veh, quick: bool = False):
    """Environment steps per second of the default training (Config(): 4 environments, 1
    gradient update per 4 environment steps, the DP teacher), after compile: the best of 3
    chunks (1 with ``quick``); and, with no target (an option, not the default), of the same
    training with the Hamiltonian critic (``critic_form="hamiltonian"``)."""
    rows = []
    for name, cfg, target in (("rl_train_env_steps_per_s", Config(), 3000),
                              ("rl_train_hamiltonian_env_steps_per_s",
                               Config(critic_form="hamiltonian"), None)):
        best = _steps_per_s(veh, cfg, 1 if quick else 3)
        rows.append((name, best, "1/s", "-" if target is None else f">= {target}",
                     None if target is None else best >= target))
    return rows


def _steps_per_s(veh, cfg: Config, chunks: int) -> float:
    params = env_params_of(cfg, veh, load_cycle("wltc", 3))
    ts = init_train_state(cfg, params)
    ts, _ = train_chunk_jit(cfg, params, ts, cfg.chunk_steps)  # compile + fill the buffer
    jax.block_until_ready(ts)
    best = 0.0
    for _ in range(chunks):
        t = time.perf_counter()
        ts, m = train_chunk_jit(cfg, params, ts, cfg.chunk_steps)
        jax.block_until_ready(m)
        best = max(best, cfg.chunk_steps / (time.perf_counter() - t))
    return best
