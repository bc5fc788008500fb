"""One home for the package's defaults and numerical tolerances.

Physics parameters live in the vehicle file (``data/vehicles/*.toml``); what is here are the
settings of the experiments (the paper's SOC window, the evaluation SOC0s, the training budget),
the names of the algorithms, and the tolerances that decide whether a step met its demand.
"""

from __future__ import annotations

# --------------------------------------------------------------------------- problem

PAPER_SOC_LOW = 0.3
"""Lower end of the paper's SOC window (Section 5: SOC kept in [0.3, 0.9]) [-]."""
PAPER_SOC_HIGH = 0.9
"""Upper end of the paper's SOC window [-]."""
EVAL_SOC0 = (0.8, 0.3)
"""Initial SOCs of the paper's experiments (Tables 3-5), and of every training evaluation [-]."""
EXPERIMENTS = (("wltc", 3), ("nedc", 5), ("cltc", 3))
"""The paper's cycles: (built-in cycle, repeats): Table 3 on the first, Table 5 on the others."""

# --------------------------------------------------------------------------- tolerances

TORQUE_TOL_NM = 1e-3
"""A requested torque more than this above the applied one, or a wheel demand more than this
above the delivered torque, counts as not met [N m]."""
POWER_TOL_W = 1.0
"""A battery request counts as served when the exchanged power is within this of it [W]."""
DIRECT_DRIVE_TOL_NM = 0.5
"""With the engine on and clutched, a motor torque below this counts as engine direct drive [N m]."""
SOC_TOL = 1e-6
"""Tolerance of SOC window and terminal constraints [-]."""
INFEASIBLE_COST_CNY = 1.0e6
"""Cost of an excluded (infeasible) control in DP and ECMS [CNY]; finite so arithmetic on it never
produces inf or NaN."""

# --------------------------------------------------------------------------- strategies

BURST_RESERVE_SOC = 0.01
"""The charge reserve [-] the causal strategies (ECMS, ECMS-trip, the trained agent) hold above
the usable floor once a trip has asked for a burst (powertrain.burst_seen), to its end: ~85 Wh of
the built-in battery, some 10 s of a 30 kW deficit beyond what the engine-generator gives alone
(docs/pdqn_td3.md, "Stop 33: a reserve once a trip has asked for a burst")."""

TORQUE_POINTS = 121
"""Engine torque grid points over [0, max torque] of DP and ECMS (paper: 121)."""
SOC_POINTS = 241
"""DP SOC grid points: 241 puts DP within 0.1 % of its 481-point solution on Tables 3 and 5
(docs/results/dp_convergence.md); the paper uses 61."""

# --------------------------------------------------------------------------- reinforcement learning

ALGOS = ("pdqn-td3", "pdqn", "mp-dqn")
"""Agents of :mod:`phev_ems.rl`: PDQN-TD3 and its ablations."""
OBSERVATIONS = ("paper", "trip", "history", "runs", "demand", "range")
"""Observations of the RL environment: ``paper`` (speed, demand torque, SOC), eq. (24);
``trip``: the same plus what a navigation system knows of the trip and whether the engine ran
on the previous step (:func:`phev_ems.rl.env.observe_trip`); ``history``: ``trip`` plus the
mean speeds of the last minute and five minutes driven (:func:`phev_ems.rl.env.observe_history`);
``runs``: ``trip`` plus how long the engine has run since its last start
(:func:`phev_ems.rl.env.observe_runs`); ``demand``: ``trip`` plus the mean wheel demand of the
last seconds (:func:`phev_ems.rl.env.observe_demand`); ``range``: ``trip`` plus the trip's
electric consumption so far and the electric range left per remaining km
(:func:`phev_ems.rl.env.observe_range`); never the future speed trace."""
SHAPINGS = ("none", "dp", "causal")
"""Reward shapings of the RL environment (``EnvConfig.shaping``): ``none``; ``dp``, minus
DP's advantage of the action on the training cycle (potential-based shaping with DP's
cost-to-go; :func:`phev_ems.rl.env.potential`); ``causal``, the same with DP's cost-to-go
averaged over the training trips at the same remaining distance, a potential of what the agent
observes (:func:`phev_ems.rl.env.causal_potential`)."""
CRITIC_FORMS = ("mlp", "hamiltonian")
"""What the agent's critics are (rl.config.Config.critic_form; see rl.pdqn_td3.hamiltonian_q)."""
TRAIN_STEPS = 172_800
"""Default training budget per seed [environment steps, all environments together]: 32 episodes
of 3 x WLTC, the paper's ~1.7e5 (docs/pdqn_td3.md, "Sample efficiency"): ``Config`` and
``phev-ems train``."""
TRAIN_SEEDS = (0, 1, 2, 3, 4)
"""Seeds of ``phev-ems compare``."""
