"""The training configuration of PDQN-TD3 (:class:`Config`, saved as config.json next to every
run) and :func:`configure`: one typed dataclass for the algorithm's settings, with the
environment's (:class:`~phev_ems.rl.env.EnvConfig`) inside as ``Config.env``."""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass, field, fields, replace

from ..defaults import ALGOS, BURST_RESERVE_SOC, CRITIC_FORMS, TRAIN_STEPS
from ..errors import InputError
from . import env as E
from .actions import MODE_PARAMS

BOUNDS = ("tanh", "inverting")
"""How the actor keeps its parameters in [-1, 1] (Config.bound; see pdqn_td3.actor_apply)."""
POLICY_NETWORKS = ("online", "target")
"""Which networks make the evaluated and saved policy (Config.policy_networks)."""
POLICY_CRITICS = ("mean", "first")
"""Which critic value picks the discrete action (Config.policy_critic)."""


CHARGE_BAND = 0.005
"""The agent's charging hysteresis above its charge reserve [-] (EnvConfig.charge_band): ~40 Wh
of the built-in battery, half a minute of charging at ~40 kW series; 0.01 and 0.02 measured
about the same (docs/pdqn_td3.md, "Charging hysteresis"; 0.01 again without the reserve, "Stop
31: no charge reserve")."""

AGENT_RESERVE_SOC = 0.0
"""The agent's charge reserve above the usable floor [-] (EnvConfig.reserve_soc): none since
stop 31. The common step's projection keeps the car on the trace at the floor (docs/model.md,
14.1), and the reserve rule's load following in the band cost the DP teacher 0.85 % on 3xWLTC
and the agent ~0.9 points over the ten cases (docs/pdqn_td3.md, "Stop 31: no charge reserve")."""

AGENT_BURST_RESERVE_SOC = BURST_RESERVE_SOC
"""The agent's charge reserve once the trip has asked for a burst [-] (EnvConfig.
burst_reserve_soc; defaults.BURST_RESERVE_SOC, 0.01, ~85 Wh of the built-in battery): the
reserve of stops 15-30, held only on a trip that has asked for more than ~80 % of what the
engine-generator gives. No standard cycle comes near that, so the training on 3xWLTC and its
results there are the same to the bit; on US06 it follows the trace (docs/pdqn_td3.md, "Stop 33: a reserve once a trip has
asked for a burst")."""


OBS_DIM = 3
"""Observation length of the paper's observation (Config.obs_dim gives the configured one)."""


def _agent_env() -> E.EnvConfig:
    """The agent's training environment: trips that end at one of twelve points of the cycle
    (``trip_ends``) and start anywhere in the first 80 % of the part before it
    (``trip_start_max``), the trip observation, and the
    reward shaped with DP's cost-to-go of the training cycle (``shaping="dp"``: minus DP's
    advantage of the action, scaled by 100), the charging hysteresis (``charge_band``
    0.005: a running engine below SOC 0.305 keeps charging at its most efficient series power)
    and no charge reserve (``reserve_soc`` 0, stop 31; the environment's default keeps 0.01)
    until the trip asks for a burst (``burst_reserve_soc`` 0.01, stop 33);
    docs/pdqn_td3.md, "Sample efficiency", "On the final model", "DP-shaped reward",
    "Charging hysteresis" and "Stop 28: twelve trip ends" (six before). The ECMS-style weight
    settings (equivalence factor 2.0, trip_gain 5, floor_gain 10) are those of the reward before
    the shaping; the shaped reward does not use them (``shaping="none"`` does)."""
    return E.EnvConfig(equivalence_factor=2.0, observation="trip", trip_gain=5.0,
                       floor_gain=10.0, trip_start_max=0.8, shaping="dp", reward_scale=100.0,
                       trip_ends=12, charge_band=CHARGE_BAND, reserve_soc=AGENT_RESERVE_SOC,
                       burst_reserve_soc=AGENT_BURST_RESERVE_SOC)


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
    """The training environment (cycle, SOC0 randomization, trip starts, observation, reward):
    the trip observation and the DP-shaped reward (:func:`_agent_env`)."""
    gamma: float = 0.5
    """Discount factor (Table 2: 0.99). With the shaped reward carrying the value of battery
    energy and of the engine's state (DP's cost-to-go), a short horizon suffices and gives far
    less noisy TD targets; 0.3 and 0.7 were no better (docs/pdqn_td3.md has the measurements)."""
    tau: float = 0.001
    """Soft target update rate (Table 2)."""
    actor_lr: float = 2e-4
    """Actor learning rate, Adam (Table 2: 1e-4; doubled with one update per vectorized step,
    updates_per_step)."""
    critic_lr: float = 2e-3
    """Critic learning rate, Adam (Table 2: 1e-3; doubled as actor_lr)."""
    buffer_size: int = 200_000
    """Replay buffer capacity in transitions (Table 2)."""
    batch_size: int = 64
    """Minibatch size (Table 2: 128). 64 since stop 32, with critics twice as wide
    (critic_hidden): the wider critics alone trained ~1.6x slower than the old defaults, with
    half the minibatch ~1.25x (docs/pdqn_td3.md, "Stop 32")."""
    hidden: int = 64
    """Width of the actor's two hidden layers, and of the critics' unless critic_hidden says
    otherwise (Table 2: 64 x 64)."""
    critic_hidden: int | None = 128
    """Width of the critics' two hidden layers (None: ``hidden``, the actor's; Table 2: 64 x
    64). 128 since stop 32: most of the agent's gap to DP is in the critics' choice of the
    discrete action, and with twice their width (and minibatches of 64, batch_size) 10 seeds
    gave 3xWLTC 1.78 / 2.38 % against 1.89 / 2.55 and the ten cases of issue #12 2.59 %
    against 2.74, training ~20-30 % slower (docs/pdqn_td3.md, "Stop 32")."""
    learning_starts: int = 512
    """Transitions collected with uniform random actions before updates start (Table 2)."""
    policy_noise: float = 0.05
    """sigma of the target-policy smoothing noise (not in the paper; TD3's default is 0.2). The
    cost changes sharply with the engine torque near its optimum, and smoothing the target over
    +-0.5 of the parameters' [-1, 1] range blurred it: 0.05 (clip 0.1) gave 9.9 / 8.1 % against
    12.6 / 9.3 % on seeds 0, 1 (docs/pdqn_td3.md, "On the final model")."""
    noise_clip: float = 0.1
    """c, the clip of the smoothing noise (TD3's default 0.5; here 2 sigma)."""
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
    updates_per_step: int = 1
    """Gradient updates per (vectorized) step of the n_envs environments (default: 1 per 4
    environment steps, an update-to-data ratio of 0.25). Stop 24: with both learning rates
    doubled, 1 instead of 2 trained ~30 % faster and no worse (5 seeds: 3xWLTC 2.6 / 3.1 %
    against 2.8 / 3.3 %, the ten cases of issue #12 4.0 against 4.2 %; docs/pdqn_td3.md)."""
    actor_grad: str = "all"
    """Which critic heads move which parameter in the actor update: ``all`` (P-DQN: every
    parameter by the gradient of sum_k Q_k) or ``own`` (each parameter only by the heads of the
    discrete actions that use it, MODE_PARAMS; see actor_loss_and_grad). ``own`` was the
    default until the reproduction study measured it on the final environment: 13.0 / 9.8 %
    against 10.9 / 7.2 % with ``all`` (5 seeds, docs/results/reproduction.md)."""
    n_step: int = 1
    """Steps of the return in the TD target (1: the paper's one-step target; see
    buffer_sample_nstep)."""
    teacher_weight: float = 3.0
    """Weight of the DP teacher's losses (0: off; 1 in stop 22, 3 since stop 23: 3 and 10 gave
    2.5-2.8 / 3.4-3.5 % on 3xWLTC against 1's 3.2 / 3.7, and the same elsewhere;
    docs/pdqn_td3.md, "DP teacher"). With shaping ``dp`` the environment knows DP's cost-to-go
    of the training cycle, so it can name the best of a grid of the agent's actions at every
    state the agent visits (env.teacher_action; training only, never at evaluation). The label
    is stored with each transition; the critics get a large-margin loss that ranks the
    teacher's discrete action first (DQfD, Hester et al. 2018) and the actor a squared error to
    the teacher's parameter of that action, both times this weight (see
    pdqn_td3.teacher_margin_loss, teacher_bc_loss). Only with the settings it can serve
    (``teacher``): with shaping ``none``, the paper's 2 actions or one environment there is no
    teacher."""
    teacher_advantage_weight: float = 0.3
    """Weight of the critics' regression on the teacher's advantages, as a fraction of
    ``teacher_weight`` (0: off, the defaults until stop 38): the squared error of Q(s, k, x) -
    Q(s, k*, x) against the teacher's r_k - r_k*, r the best shaped reward of each discrete
    action at the state (pdqn_td3.teacher_advantage_loss). Where the agent cannot tell states
    apart that the clairvoyant teacher labels differently, the margin loss follows the label
    given most often and this one their mean advantage. Measured in stop 38 (docs/pdqn_td3.md):
    10 seeds, the ten cases of issue #12 2.42 % against 2.59 (3xWLTC alike); 1 was no better
    than 0."""
    teacher_bc_weight: float = 1.0
    """Weight of the actor's squared error to the teacher's parameter, as a multiple of
    ``teacher_weight`` (pdqn_td3.teacher_bc_loss; 1: the defaults until stop 39, the margin's
    weight; 0: the actor follows the critics alone)."""
    teacher_switch_margin: float | None = None
    """The teacher's margin [reward units] for a discrete action whose engine state (on or off)
    differs from the teacher's action's, so that the critics learn the start and stop
    decisions by a wider margin (None: pdqn_td3.TEACHER_MARGIN, 0.05, as for every action).
    Measured in stop 25 (docs/pdqn_td3.md)."""
    policy_networks: str = "online"
    """The networks of the policy that is evaluated after each chunk, chosen as the best
    checkpoint and saved (``online``, or ``target``: the target actor and critics, the Polyak
    averages of the online ones at rate ``tau``). The training itself is the same either way."""
    policy_critic: str = "mean"
    """Which critic value picks the discrete action, in acting while training and in the
    policy: ``mean``, the mean of the twin critics (the default since stop 29), or ``first``,
    Q_1 alone (the paper's Algorithm 1, the default until stop 29). Both critics are trained
    alike, and their mean is the less noisy estimate of the two. Measured on 10 seeds: the
    same on the training cycle (3xWLTC 2.55 / 3.13 % against 2.43 / 3.24), 3.62 % against 3.83
    over the ten cases of issue #12 (docs/pdqn_td3.md, "Stop 29"). The policy keeps it as one
    network (:func:`~phev_ems.rl.pdqn_td3.mean_critic`), so a policy file holds one critic
    either way."""
    teacher_points: int = 11
    """Grid points per continuous parameter of the teacher's search (2 x points + 1 actions;
    21 was measured too: no better, and slower)."""
    teacher_every: int = 30
    """The teacher labels the states of this many vectorized steps at once, after the last of
    them (one batched search instead of 30: on a CPU the search's cost is mostly in its number
    of operations, not their size); until then their transitions are unlabelled (no teacher
    loss). Groups start at each chunk's start; a shorter last group is labelled at its end.
    10 in stop 22; 30 trains ~15 % faster and measured the same (docs/pdqn_td3.md, "DP
    teacher")."""

    critic_form: str = "mlp"
    """What the critics are: ``mlp``, a network of (s, x) per discrete action (the paper's), or
    ``hamiltonian``, Q_k = b_k(s) - priced_k(s, x) + lambda(s) added_k(s, x): the step's cost
    and the battery energy it adds computed by the common step (exactly, from the state the trip
    observation gives) and only the co-state lambda (the worth of a kWh in the battery, as
    ECMS's equivalence factor) and b_k learned, from the state alone
    (pdqn_td3.hamiltonian_q). Needs an
    observation of the trip family (it holds the engine's state), no minimum on-time and one
    network per critic (not mp-dqn). Measured in stop 35 (docs/pdqn_td3.md)."""

    def validate(self):
        if self.algo not in ALGOS:
            raise InputError(f"unknown algo '{self.algo}' (available: {', '.join(ALGOS)})")
        for name in ("total_steps", "buffer_size", "batch_size", "hidden", "chunk_steps",
                     "policy_delay", "n_envs", "updates_per_step", "n_step", "teacher_points",
                     "teacher_every"):
            if int(getattr(self, name)) < 1:
                raise InputError(f"{name} must be >= 1")
        if self.critic_hidden is not None and int(self.critic_hidden) < 1:
            raise InputError("critic_hidden must be >= 1 (or None: hidden)")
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
        if self.teacher_weight < 0:
            raise InputError(f"teacher_weight must be >= 0, got {self.teacher_weight}")
        for name in ("teacher_advantage_weight", "teacher_bc_weight"):
            w = getattr(self, name)
            if isinstance(w, bool) or not isinstance(w, (int, float)) or not (math.isfinite(w)
                                                                              and w >= 0):
                raise InputError(f"{name} must be a number >= 0, got {w!r}")
        m = self.teacher_switch_margin
        if m is not None and (isinstance(m, bool) or not isinstance(m, (int, float))
                              or not (math.isfinite(m) and m >= 0)):
            raise InputError(f"teacher_switch_margin must be a number >= 0 or None, got {m!r}")
        if self.policy_critic not in POLICY_CRITICS:
            raise InputError(f"unknown policy_critic {self.policy_critic!r} (available: "
                             f"{', '.join(POLICY_CRITICS)})")
        if self.critic_form not in CRITIC_FORMS:
            raise InputError(f"unknown critic_form {self.critic_form!r} (available: "
                             f"{', '.join(CRITIC_FORMS)})")
        if self.critic_form == "hamiltonian":
            if self.env.observation == "paper":
                raise InputError("critic_form 'hamiltonian' needs an observation with the "
                                 "engine's state (trip, history, runs or demand), not 'paper'")
            if float(self.env.min_on_s) > 0:
                raise InputError("critic_form 'hamiltonian' does not take a minimum on-time "
                                 "(env.min_on_s must be 0)")
            if self.algo == "mp-dqn":
                raise InputError("critic_form 'hamiltonian' is one network per critic: not "
                                 "with algo mp-dqn")
        if self.policy_networks not in POLICY_NETWORKS:
            raise InputError(f"unknown policy_networks {self.policy_networks!r} (available: "
                             f"{', '.join(POLICY_NETWORKS)})")
        return self

    @property
    def teacher(self) -> bool:
        """Whether the DP teacher is on: teacher_weight > 0 where it can serve, i.e. with
        shaping ``dp`` (its DP cost-to-go), 3 action modes, the vectorized training (n_envs >
        1) and one-step targets. Elsewhere (the paper's settings, the unshaped reward) there is
        no teacher, whatever the weight (``teacher_problem`` says why)."""
        return self.teacher_weight > 0 and self.teacher_problem() is None

    def teacher_problem(self) -> str | None:
        """Why the DP teacher cannot serve these settings, or None."""
        if self.env.shaping == "none":
            return ("the DP teacher needs shaping 'dp' or 'causal' (DP's cost-to-go of the "
                    "training cycle)")
        if self.action_modes != 3:
            return "the DP teacher needs action_modes 3 (EV, series, clutch engaged)"
        if self.n_envs == 1 or self.n_step > 1:
            return "the DP teacher needs the vectorized training (n_envs > 1, n_step 1)"
        return None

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
