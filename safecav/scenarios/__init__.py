"""The scenario registry: every scenario of `safecav.make` and the CLI, by name.

A registered scenario is a factory `(name, config, vehicle) -> Scenario` (safecav/scenarios/
base.py) with its default config, a dataclass whose fields are the scenario's override keys.

Adding a scenario: write `safecav/scenarios/<name>.py` with its config dataclass and scenario
class, and add one line to `SCENARIOS` below; or, from outside the package, call
`register_scenario(name, factory, config)`.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from safecav.config import ConfigError, replace_checked
from safecav.scenarios.base import Scenario, Spawn, SpawnKeys
from safecav.scenarios.highway import Highway, HighwayConfig
from safecav.scenarios.intersection import Intersection, IntersectionConfig
from safecav.sim.vehicle import VehicleParams
from safecav.sim.world import WorldConfig

ScenarioFactory = Callable[[str, Any, VehicleParams], Scenario]
"""(name, config, vehicle parameters) -> Scenario."""


@dataclass(frozen=True)
class ScenarioEntry:
    """A registered scenario: how to build it and its default config."""

    factory: ScenarioFactory
    config: Any


SCENARIOS: dict[str, ScenarioEntry] = {
    "intersection": ScenarioEntry(Intersection, IntersectionConfig()),
    "intersection-normal": ScenarioEntry(
        Intersection, IntersectionConfig(hazard=False, hazard_distance=(30.0, 50.0))
    ),
    "highway": ScenarioEntry(Highway, HighwayConfig()),
    "highway-hard": ScenarioEntry(
        Highway,
        HighwayConfig(num_cavs=5, num_ucvs=4, rows=4, row_spacing=16.0, spawn_jitter=1.5),
    ),
    "highway-normal": ScenarioEntry(Highway, HighwayConfig(hazard=False)),
}
"""Registered scenarios by name."""

SCENARIO_NAMES: tuple[str, ...] = tuple(SCENARIOS)
"""The built-in scenarios (the paper's and their hazard-free variants); `scenario_names()`
also lists scenarios registered later."""


def scenario_names() -> tuple[str, ...]:
    """Every registered scenario name, in registration order."""
    return tuple(SCENARIOS)


def register_scenario(name: str, factory: ScenarioFactory, config: Any) -> None:
    """Add scenario `name`, built by `factory` from `config` (a dataclass instance) and the
    world's vehicle parameters; a name already taken is an error (no silent replacement)."""
    if not isinstance(name, str) or not name:
        raise ConfigError(f"a scenario name must be a non-empty string, got {name!r}")
    if name in SCENARIOS:
        raise ConfigError(f"scenario {name!r} is already registered")
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise ConfigError(f"the config of scenario {name!r} must be a dataclass instance")
    if not callable(factory):
        raise ConfigError(f"the factory of scenario {name!r} must be callable")
    SCENARIOS[name] = ScenarioEntry(factory, config)


def build_scenario(
    name: str, extra_keys: frozenset[str] = frozenset(), **overrides: Any
) -> tuple[Scenario, WorldConfig]:
    """The scenario `name` and world config, with `overrides` routed to whichever owns each key.

    An unknown name or key raises a ConfigError that lists the valid ones (plus `extra_keys`,
    which the caller handles itself).
    """
    if name not in SCENARIOS:
        raise ConfigError(
            f"unknown scenario {name!r}; valid scenarios: {', '.join(scenario_names())}"
        )
    entry = SCENARIOS[name]
    world_keys = {f.name for f in dataclasses.fields(WorldConfig)}
    scenario_keys = {f.name for f in dataclasses.fields(entry.config)}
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
        entry.config, **{k: v for k, v in overrides.items() if k in scenario_keys}
    )
    return entry.factory(name, scenario_cfg, world.vehicle), world


__all__ = [
    "SCENARIOS",
    "SCENARIO_NAMES",
    "Highway",
    "HighwayConfig",
    "Intersection",
    "IntersectionConfig",
    "Scenario",
    "ScenarioEntry",
    "ScenarioFactory",
    "Spawn",
    "SpawnKeys",
    "build_scenario",
    "register_scenario",
    "scenario_names",
]
