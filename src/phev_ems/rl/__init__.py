"""Reinforcement learning: the DM-i environment and the PDQN-TD3 agent."""

import gymnasium as gym

from .env import DMiEnv, EnvParams, EnvState, decode_action, make_env_params, reset, step

if "phev_ems/DMi-v0" not in gym.registry:
    gym.register(id="phev_ems/DMi-v0", entry_point="phev_ems.rl.env:DMiEnv")

__all__ = ["DMiEnv", "EnvParams", "EnvState", "make_env_params", "reset", "step", "decode_action"]
