"""Registry of scenario names (the CLI's and `safecav.make`'s)."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

from safecav.config import ConfigError, replace_checked
from safecav.scenarios.base import Scenario, Spawn, SpawnKeys
from safecav.scenarios.highway import Highway, HighwayConfig
from safecav.scenarios.intersection import Intersection, IntersectionConfig
from safecav.sim.world import WorldConfig

_PRESETS: dict[str, tuple[Callable[..., Any], Any]] = {
    "intersection": (Intersection, IntersectionConfig()),
    "intersection-normal": (
        Intersection,
        IntersectionConfig(hazard=False, hazard_distance=(30.0, 50.0)),
    ),
    "highway": (Highway, HighwayConfig()),
    "highway-hard": (
        Highway,
        HighwayConfig(num_cavs=5, num_ucvs=4, rows=4, row_spacing=16.0, spawn_jitter=1.5),
    ),
    "highway-normal": (Highway, HighwayConfig(hazard=False)),
}

SCENARIO_NAMES: tuple[str, ...] = tuple(_PRESETS)


def build_scenario(
    name: str, extra_keys: set[str] = frozenset(), **overrides: Any
) -> tuple[Scenario, WorldConfig]:
    """The scenario `name` and world config, with `overrides` routed to whichever owns each key.

    An unknown name or key raises a ConfigError that lists the valid ones (plus `extra_keys`,
    which the caller handles itself).
    """
    if name not in _PRESETS:
        raise ConfigError(
            f"unknown scenario {name!r}; valid scenarios: {', '.join(SCENARIO_NAMES)}"
        )
    factory, scenario_cfg = _PRESETS[name]
    world_keys = {f.name for f in dataclasses.fields(WorldConfig)}
    scenario_keys = {f.name for f in dataclasses.fields(scenario_cfg)}
    unknown = sorted(set(overrides) - world_keys - scenario_keys)
    if unknown:
        raise ConfigError(
            f"unknown override(s) {unknown} for scenario {name!r}; valid keys: "
            f"{', '.join(sorted(world_keys | scenario_keys | set(extra_keys)))}"
        )
    world = replace_checked(
        WorldConfig(), **{k: v for k, v in overrides.items() if k in world_keys}
    )
    scenario_cfg = replace_checked(
        scenario_cfg, **{k: v for k, v in overrides.items() if k in scenario_keys}
    )
    return factory(name, scenario_cfg, world.vehicle), world


__all__ = [
    "SCENARIO_NAMES",
    "Highway",
    "HighwayConfig",
    "Intersection",
    "IntersectionConfig",
    "Scenario",
    "Spawn",
    "SpawnKeys",
    "build_scenario",
]
