"""Reinforcement learning: the DM-i environment and the PDQN-TD3 agent.

The Gymnasium id ``phev_ems/DMi-v0`` is registered by ``import phev_ems``.
"""

from .actions import decode_action, to_env_action
from .env import DMiEnv, EnvConfig, EnvParams, EnvState, make_env_params, reset, step

__all__ = ["DMiEnv", "EnvConfig", "EnvParams", "EnvState", "make_env_params", "reset", "step",
           "decode_action", "to_env_action"]
