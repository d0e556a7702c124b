"""Building an environment: a scenario (by name or as an object) and its settings are resolved
into an `EnvSpec`, then built into a `BatchedEnv`.

`resolve` checks every setting and routes each override to the config that owns it (the
scenario's, `WorldConfig`, `ShieldConfig`); an unknown scenario, mode or key is a `ConfigError`
that lists the valid ones. `build` turns a spec into an env of B parallel episodes; `make` does
both, and is `safecav.make`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import torch

from safecav.config import ConfigError, replace_checked
from safecav.envs.actions import INVALID_ACTION_MODES
from safecav.envs.batched import BatchedEnv
from safecav.safety import SHIELD_MODES, ShieldConfig, shield_preset
from safecav.scenarios import Scenario, build_scenario
from safecav.sim.world import WorldConfig

SHIELD_KEYS = frozenset(f.name for f in dataclasses.fields(ShieldConfig))
"""Override keys that belong to the shield's config."""
WORLD_KEYS = frozenset(f.name for f in dataclasses.fields(WorldConfig))
"""Override keys that belong to the world's config."""


@dataclass(frozen=True)
class EnvSpec:
    """Everything an env is built from except the batch (B, seed, device): static and
    picklable, so that the shield and a remote worker can be built from it too."""

    scenario: Scenario
    """The scenario object (road, roles, seeded spawns, hazard)."""
    world: WorldConfig
    """Simulation, sensing, V2X and reward settings."""
    comm: bool = True
    """Whether CAVs communicate (V2V and infrastructure)."""
    shield: str = "off"
    """Shield mode (one of SHIELD_MODES)."""
    shield_config: ShieldConfig = dataclasses.field(default_factory=ShieldConfig)
    """The shield's settings (unused with shield "off")."""
    invalid_action: str = "raise"
    """What an action outside the allowed set does (one of INVALID_ACTION_MODES)."""


def _check_choice(field: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ConfigError(f"{field} must be one of {', '.join(allowed)}, got {value!r}")


def resolve(
    scenario: str | Scenario,
    comm: bool = True,
    shield: str = "off",
    invalid_action: str = "raise",
    shield_preset_name: str = "safecav",
    **overrides: Any,
) -> EnvSpec:
    """The checked `EnvSpec` of `scenario` (a registered name, or a scenario object used as
    it is, in which case `overrides` may only set world and shield keys)."""
    _check_choice("shield", shield, SHIELD_MODES)
    _check_choice("invalid_action", invalid_action, INVALID_ACTION_MODES)
    if not isinstance(comm, bool):
        raise ConfigError(f"comm must be True or False, got {comm!r}")
    shield_overrides = {k: v for k, v in overrides.items() if k in SHIELD_KEYS}
    rest = {k: v for k, v in overrides.items() if k not in SHIELD_KEYS}
    if shield_overrides and shield == "off":
        raise ConfigError(f"shield settings {sorted(shield_overrides)} given with shield='off'")
    base = shield_preset(shield_preset_name)
    if shield_preset_name != "safecav" and shield == "off":
        raise ConfigError(f"shield_preset={shield_preset_name!r} given with shield='off'")
    if isinstance(scenario, str):
        built, world = build_scenario(scenario, extra_keys=SHIELD_KEYS, **rest)
    else:
        unknown = sorted(set(rest) - WORLD_KEYS)
        if unknown:
            raise ConfigError(
                f"unknown override(s) {unknown} for a scenario object (its own config is set "
                f"when it is built); valid keys: {', '.join(sorted(WORLD_KEYS | SHIELD_KEYS))}"
            )
        built, world = scenario, replace_checked(WorldConfig(), **rest)
    return EnvSpec(
        scenario=built,
        world=world,
        comm=comm,
        shield=shield,
        shield_config=replace_checked(base, **shield_overrides),
        invalid_action=invalid_action,
    )


def build(
    spec: EnvSpec,
    num_envs: int = 1,
    seed: int = 0,
    device: str | torch.device = "cpu",
    compile: bool = False,
    first_lane: int = 0,
) -> BatchedEnv:
    """The env of `spec` with `num_envs` parallel episodes (see `make`)."""
    return BatchedEnv(
        spec.scenario,
        spec.world,
        num_envs=num_envs,
        seed=seed,
        comm=spec.comm,
        device=device,
        shield=spec.shield,
        shield_config=spec.shield_config,
        invalid_action=spec.invalid_action,
        compile=compile,
        first_lane=first_lane,
    )


def make(
    scenario: str | Scenario,
    num_envs: int = 1,
    seed: int = 0,
    comm: bool = True,
    device: str | torch.device = "cpu",
    shield: str = "off",
    invalid_action: str = "raise",
    shield_preset: str = "safecav",
    compile: bool = False,
    first_lane: int = 0,
    **overrides: Any,
) -> BatchedEnv:
    """A batched environment of `scenario` (a name of `safecav.scenario_names()`, or a scenario
    object) with `num_envs` parallel episodes.

    `shield` is "off", "mask" (the paper: unsafe actions leave the safe set) or "filter" (also
    apply the CBF-QP's corrected acceleration). `invalid_action` is "raise" (an action outside
    the allowed set is a ValueError) or "substitute" (the closest allowed action is carried out
    and reported in `info["substituted"]`). `shield_preset` is "safecav" (this project's shield)
    or "paper" (the paper's shield only, see `safecav.safety.shield_preset`). `overrides` set
    fields of the scenario's config, of `WorldConfig` (e.g. `horizon=15.0`) or of `ShieldConfig`
    (e.g. `c1=0.5`); an unknown scenario or key raises `ConfigError` listing the valid ones.
    `first_lane` shifts the batch lanes whose seeded episodes are drawn (lane b plays lane
    `first_lane + b`'s episodes). `compile=False` (the default) gives the eager step, the
    reference; `compile=True` compiles it with torch.compile for its fixed shapes (without a
    shield the whole step as one graph, with one the physics, the settling, the exit check and
    the shield's verdict). Compiled, the step agrees with eager to float rounding, not bit for
    bit. Compiling takes 1-4 minutes the first time and seconds once torch's inductor cache is
    warm; it makes the step 2-3x faster, with the shield or without
    (docs/benchmarks/sim-throughput.md, sections `sim_throughput` and `shielded_step`). This
    function gives the eager step unless asked; `safecav train` compiles a run long enough to
    win the compilation back (`safecav.compiling.default_compile`).
    """
    spec = resolve(
        scenario,
        comm=comm,
        shield=shield,
        invalid_action=invalid_action,
        shield_preset_name=shield_preset,
        **overrides,
    )
    return build(spec, num_envs, seed, device, compile, first_lane)


__all__ = ["SHIELD_KEYS", "WORLD_KEYS", "EnvSpec", "build", "make", "resolve"]
