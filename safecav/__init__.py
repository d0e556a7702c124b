"""safecav: safe multi-agent RL for connected autonomous vehicles.

`safecav.make(name, num_envs=..., seed=..., comm=True, device="cpu", **overrides)` builds a
batched environment of one of `safecav.SCENARIO_NAMES`.
"""

from __future__ import annotations

from typing import Any

from safecav.config import ConfigError
from safecav.scenarios import SCENARIO_NAMES, build_scenario

__version__ = "0.1.0"


def make(
    name: str,
    num_envs: int = 1,
    seed: int = 0,
    comm: bool = True,
    device: str = "cpu",
    **overrides: Any,
):
    """A batched environment of scenario `name` with `num_envs` parallel episodes.

    `overrides` set fields of the scenario's config or of `WorldConfig` (e.g. `horizon=15.0`);
    an unknown scenario or key raises `ConfigError` listing the valid ones.
    """
    from safecav.envs.batched import BatchedEnv

    scenario, world = build_scenario(name, **overrides)
    return BatchedEnv(scenario, world, num_envs=num_envs, seed=seed, comm=comm, device=device)


def parallel_env(name: str, seed: int = 0, **overrides: Any):
    """A PettingZoo ParallelEnv over one episode lane of scenario `name`."""
    from safecav.envs.pettingzoo_env import SafeCAVParallelEnv

    return SafeCAVParallelEnv(name, seed=seed, **overrides)


__all__ = ["SCENARIO_NAMES", "ConfigError", "make", "parallel_env"]
