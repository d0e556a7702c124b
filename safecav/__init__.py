"""safecav: safe multi-agent RL for connected autonomous vehicles.

`safecav.make(name, num_envs=..., seed=..., comm=True, device="cpu", **overrides)` builds a
batched environment of one of `safecav.SCENARIO_NAMES`.
"""

from __future__ import annotations

from typing import Any

from safecav.config import ConfigError, replace_checked
from safecav.scenarios import SCENARIO_NAMES, build_scenario

__version__ = "0.1.0"


def make(
    name: str,
    num_envs: int = 1,
    seed: int = 0,
    comm: bool = True,
    device: str = "cpu",
    shield: str = "off",
    invalid_action: str = "raise",
    shield_preset: str = "safecav",
    compile: bool = False,
    first_lane: int = 0,
    **overrides: Any,
):
    """A batched environment of scenario `name` with `num_envs` parallel episodes.

    `shield` is "off", "mask" (the paper: unsafe actions leave the safe set) or "filter" (also
    apply the CBF-QP's corrected acceleration). `invalid_action` is "raise" (an action outside
    the allowed set is a ValueError) or "substitute" (the closest allowed action is carried out
    and reported in `info["substituted"]`). `shield_preset` is "safecav" (this project's shield)
    or "paper" (the paper's shield only, see `safecav.safety.shield_preset`). `overrides` set
    fields of the scenario's config, of `WorldConfig` (e.g. `horizon=15.0`) or of `ShieldConfig`
    (e.g. `c1=0.5`); an unknown scenario or key raises `ConfigError` listing the valid ones.
    `first_lane` shifts the batch lanes whose seeded episodes are drawn (lane b plays lane
    `first_lane + b`'s episodes).
    """
    import dataclasses

    from safecav.envs.batched import INVALID_ACTION_MODES, SHIELD_MODES, BatchedEnv
    from safecav.safety import ShieldConfig
    from safecav.safety import shield_preset as preset_config

    if shield not in SHIELD_MODES:
        raise ConfigError(f"shield must be one of {', '.join(SHIELD_MODES)}, got {shield!r}")
    if invalid_action not in INVALID_ACTION_MODES:
        raise ConfigError(
            f"invalid_action must be one of {', '.join(INVALID_ACTION_MODES)}, "
            f"got {invalid_action!r}"
        )
    shield_keys = {f.name for f in dataclasses.fields(ShieldConfig)}
    shield_overrides = {k: v for k, v in overrides.items() if k in shield_keys}
    rest = {k: v for k, v in overrides.items() if k not in shield_keys}
    if shield_overrides and shield == "off":
        raise ConfigError(f"shield settings {sorted(shield_overrides)} given with shield='off'")
    base = preset_config(shield_preset)
    if shield_preset != "safecav" and shield == "off":
        raise ConfigError(f"shield_preset={shield_preset!r} given with shield='off'")
    scenario, world = build_scenario(name, extra_keys=shield_keys, **rest)
    shield_config = replace_checked(base, **shield_overrides)
    return BatchedEnv(
        scenario,
        world,
        num_envs=num_envs,
        seed=seed,
        comm=comm,
        device=device,
        shield=shield,
        shield_config=shield_config,
        invalid_action=invalid_action,
        compile=compile,
        first_lane=first_lane,
    )


def parallel_env(name: str, seed: int = 0, **overrides: Any):
    """A PettingZoo ParallelEnv over one episode lane of scenario `name`."""
    from safecav.envs.pettingzoo_env import SafeCAVParallelEnv

    return SafeCAVParallelEnv(name, seed=seed, **overrides)


__all__ = ["SCENARIO_NAMES", "ConfigError", "make", "parallel_env"]
