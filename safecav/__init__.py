"""safecav: safe multi-agent RL for connected autonomous vehicles.

`safecav.make(name, num_envs=..., seed=..., comm=True, device="cpu", **overrides)` builds a
batched environment of one of `safecav.scenario_names()` (safecav/envs/factory.py);
`safecav.parallel_env(name)` a PettingZoo ParallelEnv over one episode lane;
`safecav.torchrl_env(name, num_envs=...)` a batched TorchRL env (the optional extra `marl`);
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


def torchrl_env(name: str, num_envs: int = 1, seed: int = 0, **make_kwargs):
    """Scenario `name` as a batched multi-agent TorchRL env (safecav/envs/torchrl_env.py);
    needs the optional extra `marl` (`pip install -c constraints.txt -e ".[marl]"`)."""
    try:
        from safecav.envs.torchrl_env import torchrl_env as build
    except ImportError as err:  # torchrl is optional: say how to get it
        raise ImportError(
            f"safecav.torchrl_env needs TorchRL ({err}); install the extra: "
            'pip install -c constraints.txt -e ".[marl]"'
        ) from err
    return build(name, num_envs=num_envs, seed=seed, **make_kwargs)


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
    "torchrl_env",
]
