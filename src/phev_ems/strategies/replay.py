"""A fixed action sequence, e.g. the optimal controls found by Dynamic Programming."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from .base import Action, Observation, Strategy, static, strategy_dataclass


@strategy_dataclass
class ActionSequence(Strategy):
    """Replays ``engine_torque_nm[t]`` [N m] and ``clutch[t]`` (0/1) on step ``t``."""

    engine_torque_nm: jax.Array
    clutch: jax.Array
    name: str = static("replay")

    @classmethod
    def from_arrays(cls, engine_torque_nm, clutch, name: str = "replay") -> "ActionSequence":
        t = np.asarray(engine_torque_nm, np.float32)
        k = np.asarray(clutch, np.float32)
        if t.ndim != 1 or t.shape != k.shape:
            raise InputError("action sequence: torque and clutch must be 1-D of equal length")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(k))):
            raise InputError("action sequence: NaN or infinite values")
        return cls(jnp.asarray(t), jnp.asarray(k), name=name)

    def act(self, veh, state, obs: Observation):
        return state, Action(self.engine_torque_nm[obs.t], self.clutch[obs.t])
