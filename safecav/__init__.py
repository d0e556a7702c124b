"""safecav: safe multi-agent RL for connected autonomous vehicles.

`safecav.make(name, num_envs=..., seed=..., comm=True, device="cpu", **overrides)` builds a
batched environment of one of `safecav.scenario_names()` (safecav/envs/factory.py);
`safecav.parallel_env(name)` a PettingZoo ParallelEnv over one episode lane;
`safecav.make_policy(name, env, seed)` a driver of `safecav.policy_names()`. This module only
re-exports: every name has its home in a sub-package.
"""

from __future__ import annotations

from safecav.config import ConfigError
from safecav.envs.factory import make
from safecav.envs.pettingzoo_env import parallel_env
from safecav.policies import make_policy, policy_names, register_policy
from safecav.scenarios import SCENARIO_NAMES, register_scenario, scenario_names

__version__ = "0.1.0"

__all__ = [
    "SCENARIO_NAMES",
    "ConfigError",
    "make",
    "make_policy",
    "parallel_env",
    "policy_names",
    "register_policy",
    "register_scenario",
    "scenario_names",
]
