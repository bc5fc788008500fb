"""A trained PDQN-TD3 policy as a strategy of the common simulator, saved as a portable .npz."""

from __future__ import annotations

import json
from dataclasses import field
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from ..defaults import CRITIC_FORMS
from ..errors import InputError
from ..runfolder import save_npz, verify_npz
from ..strategies.base import (
    Action,
    Observation,
    Strategy,
    ev_battery_power,
    strategy_dataclass,
    trip_distances_m,
)
from .actions import (
    MODE_PARAMS,
    PARAM_DIM,
    RESERVE_SOC,
    burst_seen,
    decode_agent_action,
    to_env_action,
)
from .env import (
    DEMAND_WINDOW_S,
    HISTORY_WINDOWS_S,
    OBSERVATIONS,
    action_terms,
    obs_dim,
    observe,
    observe_demand,
    observe_history,
    observe_range,
    observe_runs,
    observe_trip,
    past_mean_speed_mps,
)
from .pdqn_td3 import BOUNDS, actor_apply, critic_apply, n_modes

FORMAT = "phev-ems-pdqn-policy-v3"
"""v3: the charge reserve of actions.decode_with_reserve; v2: clutch engaged always runs the engine
(10-100 % of T_max). Files of other versions decode differently."""


@strategy_dataclass
class PolicyStrategy(Strategy):
    """Deterministic policy: x = x(s), k = argmax_k Q(s, k, x), decoded as in the environment
    (Q: the training's ``policy_critic``, the twin critics' mean or Q_1, as one network)."""

    actor: list
    critic: list
    multipass: bool = field(default=False, metadata=dict(static=True))
    name: str = field(default="pdqn-td3", metadata=dict(static=True))
    bound: str = field(default="inverting", metadata=dict(static=True))
    observation: str = field(default="paper", metadata=dict(static=True))
    """The environment observation the networks were trained on (env.OBSERVATIONS)."""
    min_on_s: float = field(default=0.0, metadata=dict(static=True))
    """The minimum engine on-time the policy was trained with [s] (EnvConfig.min_on_s)."""
    charge_band: float = field(default=0.0, metadata=dict(static=True))
    """The charging hysteresis the policy was trained with [-] (EnvConfig.charge_band)."""
    reserve_soc: float = field(default=RESERVE_SOC, metadata=dict(static=True))
    """The charge reserve the policy was trained with [-] (EnvConfig.reserve_soc)."""
    burst_reserve_soc: float = field(default=0.0, metadata=dict(static=True))
    """The reserve once the trip has asked for a burst [-] (EnvConfig.burst_reserve_soc)."""
    critic_form: str = field(default="mlp", metadata=dict(static=True))
    """The critic's form (Config.critic_form): ``hamiltonian`` adds the common step's exact terms
    of each discrete action at this step (env.action_terms, at the car's true state)."""
    reward_scale: float = field(default=1.0, metadata=dict(static=True))
    """The training's reward scale (EnvConfig.reward_scale): the Hamiltonian critic's units."""

    @property
    def modes(self) -> int:
        """The number of discrete actions of the critic."""
        return n_modes(self.critic, self.critic_form == "hamiltonian")

    def init_state(self):
        # the time the engine has run since its last start [s]; a burst seen before the step
        return jnp.float32(0.0), jnp.asarray(False)

    def prepare(self, veh, obs: Observation):
        """``trip``: the distance driven before each step and the trip's total [m], from the
        whole cycle's step-mean speeds (what a navigation system knows of the trip);
        ``history`` also the past mean speeds of each step [m/s] (env.past_mean_speed_mps over
        HISTORY_WINDOWS_S, from the trip's start at step 0)."""
        if self.observation == "paper":
            return None
        done_m, trip_m = trip_distances_m(obs)
        prep = dict(distance_m=done_m, trip_m=trip_m)
        t = jnp.arange(done_m.shape[0])
        if self.observation == "history":
            dist = jnp.concatenate([done_m, done_m[-1:] + obs.speed_mps[-1:] * obs.dt_s])
            prep["past_mps"] = jnp.stack([past_mean_speed_mps(dist, t, 0, w, obs.dt_s)
                                          for w in HISTORY_WINDOWS_S], axis=-1)
        if self.observation == "demand":
            summed = jnp.concatenate([jnp.zeros(1, jnp.float32),
                                      jnp.cumsum(obs.demand_torque_nm * obs.dt_s)])
            prep["past_demand_nm"] = past_mean_speed_mps(summed, t, 0, DEMAND_WINDOW_S,
                                                         obs.dt_s)
        if self.observation == "range":   # the all-electric drive's energy before each step
            step_j = ev_battery_power(veh, obs) * obs.dt_s
            prep["ev_energy_j"] = jnp.cumsum(step_j) - step_j
        return prep

    def act(self, veh, state, obs: Observation):
        on = jnp.asarray(False if obs.engine_on is None else obs.engine_on, bool)
        on_s = jnp.where(on, state[0], 0.0)   # the engine's time on to the previous step [s]
        burst = (burst_seen(veh, state[1], obs.wheel_speed_rad_per_s, obs.demand_torque_nm)
                 if self.burst_reserve_soc > 0 else state[1])
        if self.observation in ("trip", "history", "runs", "demand", "range"):
            o = observe_trip(veh, obs.speed_mps, obs.demand_torque_nm, obs.soc,
                             obs.prep["distance_m"], obs.prep["trip_m"], obs.engine_on)
            if self.observation == "history":
                o = observe_history(o, obs.prep["past_mps"])
            elif self.observation == "runs":
                o = observe_runs(o, on_s)
            elif self.observation == "demand":
                o = observe_demand(o, obs.prep["past_demand_nm"])
            elif self.observation == "range":
                o = observe_range(o, veh, obs.soc, obs.prep["distance_m"], obs.prep["trip_m"],
                                  obs.prep["ev_energy_j"])
        else:
            o = observe(obs.speed_mps, obs.demand_torque_nm, obs.soc)
        x = actor_apply(self.actor, o, self.bound)
        terms = None
        if self.critic_form == "hamiltonian":
            priced, added = action_terms(veh, obs.soc, obs.wheel_speed_rad_per_s,
                                         obs.demand_torque_nm, on, on_s, burst, x, self.modes,
                                         obs.dt_s, self.min_on_s, self.charge_band,
                                         self.reserve_soc, self.burst_reserve_soc)
            terms = (priced * self.reward_scale, added * self.reward_scale)
        k = jnp.argmax(critic_apply(self.critic, o, x, self.multipass, terms=terms), axis=-1)
        k, x = to_env_action(self.modes, k, x)
        torque, clutch, _ = decode_agent_action(veh, obs.soc, obs.wheel_speed_rad_per_s,
                                                obs.demand_torque_nm, k, x, obs.dt_s, on, on_s,
                                                self.min_on_s, self.charge_band,
                                                self.reserve_soc, self.burst_reserve_soc, burst)
        return ((on_s + obs.dt_s).astype(jnp.float32), burst), Action(torque, clutch)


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


def save_policy(path, policy: PolicyStrategy, meta: dict | None = None) -> Path:
    """Write a policy (actor and first-critic weights, algorithm and actor bound) plus metadata
    (JSON, with the sha256 of the arrays, checked by :func:`load_policy`) to ``path``
    atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    info = dict(format=FORMAT, algo=policy.name, bound=policy.bound,
                observation=policy.observation, min_on_s=float(policy.min_on_s),
                charge_band=float(policy.charge_band), reserve_soc=float(policy.reserve_soc),
                burst_reserve_soc=float(policy.burst_reserve_soc),
                critic_form=policy.critic_form, reward_scale=float(policy.reward_scale),
                **(meta or {}))
    actor, critic = policy.actor, policy.critic
    arrays = {**_flatten("actor", actor), **_flatten("critic", critic)}
    save_npz(path, info, arrays)
    return path


def _check_shapes(actor, critic, observation="paper", critic_form="mlp"):
    """Input and output sizes of the networks must be those of the environment."""
    d = obs_dim(observation)
    ham = critic_form == "hamiltonian"   # the co-state besides each action; sees s only
    outs = tuple(m + int(ham) for m in MODE_PARAMS)
    for name, layers, n_in, n_out in (("actor", actor, d, (PARAM_DIM,)),
                                      ("critic", critic, d + PARAM_DIM * (not ham), outs)):
        if not layers:
            raise ValueError(f"no {name} layers")
        shapes = [layer["w"].shape for layer in layers]
        chained = all(a[1] == b[0] for a, b in zip(shapes[:-1], shapes[1:]))
        if shapes[0][0] != n_in or shapes[-1][1] not in n_out or not chained:
            raise ValueError(f"{name} layer shapes {shapes} do not map {n_in} inputs to "
                             f"{n_out} outputs")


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
            fmt = meta.get("format")
            if fmt != FORMAT:
                old = str(fmt).startswith("phev-ems-pdqn-policy-")
                raise ValueError(f"format {fmt!r} is from another phev-ems version, retrain with "
                                 f"this one" if old else "unknown format")
            actor = _unflatten(data, "actor")
            critic = _unflatten(data, "critic")
            observation = meta.get("observation", "paper")
            if observation not in OBSERVATIONS:
                raise ValueError(f"unknown observation {observation!r}")
            critic_form = meta.get("critic_form", "mlp")   # files before it: mlp
            if critic_form not in CRITIC_FORMS:
                raise ValueError(f"unknown critic_form {critic_form!r}")
            scale = meta.get("reward_scale", 1.0)
            if not (isinstance(scale, (int, float)) and scale > 0):
                raise ValueError(f"bad reward_scale {scale!r}")
            if critic_form == "hamiltonian" and observation == "paper":
                raise ValueError("a hamiltonian critic needs a trip observation")
            _check_shapes(actor, critic, observation, critic_form)
            verify_npz(data, meta, p)
    except Exception as exc:  # not a zip, CRC error, truncated, bad JSON, missing entries
        raise InputError(f"{path}: not a readable phev-ems policy file "
                         f"({type(exc).__name__}: {exc})") from None
    algo = meta.get("algo", "pdqn-td3")
    bound = meta.get("bound", "tanh")
    if bound not in BOUNDS:
        raise InputError(f"{path}: unknown actor bound {bound!r} in the policy file")
    min_on_s = meta.get("min_on_s", 0.0)
    if not (isinstance(min_on_s, (int, float)) and min_on_s >= 0):
        raise InputError(f"{path}: bad min_on_s {min_on_s!r} in the policy file")
    band = meta.get("charge_band", 0.0)
    if not (isinstance(band, (int, float)) and 0 <= band < 1):
        raise InputError(f"{path}: bad charge_band {band!r} in the policy file")
    reserve = meta.get("reserve_soc", RESERVE_SOC)   # files before the option: the reserve
    if not (isinstance(reserve, (int, float)) and 0 <= reserve < 1):
        raise InputError(f"{path}: bad reserve_soc {reserve!r} in the policy file")
    burst = meta.get("burst_reserve_soc", 0.0)   # files before the option: none
    if not (isinstance(burst, (int, float)) and 0 <= burst < 1):
        raise InputError(f"{path}: bad burst_reserve_soc {burst!r} in the policy file")
    return PolicyStrategy(actor, critic, multipass=algo == "mp-dqn", name=algo, bound=bound,
                          observation=observation, min_on_s=float(min_on_s),
                          charge_band=float(band), reserve_soc=float(reserve),
                          burst_reserve_soc=float(burst), critic_form=critic_form,
                          reward_scale=float(scale))
