"""A trained PDQN-TD3 policy as a strategy of the common simulator, saved as a portable .npz."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import InputError
from ..strategies.base import Action, Observation, Strategy
from .env import decode_action, observe
from .pdqn_td3 import actor_apply, critic_apply

FORMAT = "phev-ems-pdqn-policy-v1"


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class PolicyStrategy(Strategy):
    """Deterministic policy: x = x(s), k = argmax_k Q_1(s, k, x), decoded as in the environment."""

    actor: list
    critic: list
    multipass: bool = field(default=False, metadata=dict(static=True))
    name: str = field(default="pdqn-td3", metadata=dict(static=True))

    def act(self, veh, state, obs: Observation):
        o = observe(obs.speed_mps, obs.demand_torque_nm, obs.soc)
        x = actor_apply(self.actor, o)
        k = jnp.argmax(critic_apply(self.critic, o, x, self.multipass), axis=-1)
        torque, clutch, _ = decode_action(veh, obs.wheel_speed_rad_per_s, k, x)
        return state, Action(torque, clutch)


def _flatten(prefix, layers):
    return {f"{prefix}/{i}/{n}": np.asarray(v) for i, layer in enumerate(layers)
            for n, v in layer.items()}


def _unflatten(data, prefix):
    layers = []
    i = 0
    while f"{prefix}/{i}/w" in data:
        layers.append(dict(w=jnp.asarray(data[f"{prefix}/{i}/w"]),
                           b=jnp.asarray(data[f"{prefix}/{i}/b"])))
        i += 1
    return layers


def save_policy(path, actor, critic, algo: str, meta: dict | None = None) -> Path:
    """Write actor and first critic weights plus metadata (JSON) to ``path`` atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    info = dict(format=FORMAT, algo=algo, **(meta or {}))
    arrays = {**_flatten("actor", actor), **_flatten("critic", critic)}
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, meta=np.asarray(json.dumps(info)), **arrays)
    tmp.replace(path)
    return path


def load_policy(path) -> PolicyStrategy:
    """A :class:`PolicyStrategy` from a file written by :func:`save_policy` (or a run folder)."""
    p = Path(path)
    if p.is_dir():
        p = p / "policy.npz"
    if not p.is_file():
        raise InputError(f"policy file not found: {path}")
    try:
        with np.load(p, allow_pickle=False) as data:
            meta = json.loads(str(data["meta"]))
            if meta.get("format") != FORMAT:
                raise ValueError("unknown format")
            actor = _unflatten(data, "actor")
            critic = _unflatten(data, "critic")
    except (ValueError, KeyError, OSError) as exc:
        raise InputError(f"{path}: not a phev-ems policy file ({exc})") from None
    algo = meta.get("algo", "pdqn-td3")
    return PolicyStrategy(actor, critic, multipass=algo == "mp-dqn", name=algo)
