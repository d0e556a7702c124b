"""What every scenario provides, and spawn helpers shared by the scenario files."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import torch

from safecav.sim.rng import hash_keys, uniform
from safecav.sim.road import RoadMap, SignalPlan
from safecav.sim.state import WorldState


@dataclass
class Spawn:
    """Initial values of one batch of episodes, [E, N] unless noted."""

    road: torch.Tensor  # long
    lane: torch.Tensor  # long
    s: torch.Tensor  # [m]
    speed: torch.Tensor  # [m/s]
    behavior: torch.Tensor  # per-vehicle behaviour parameter (throttle level)
    hazard_onset: torch.Tensor  # [E] [s]
    signal_offset: torch.Tensor  # [E] [s]


class Scenario(Protocol):
    """A scenario family: geometry, roles, seeded spawns and the hazard vehicle's behaviour."""

    name: str
    num_agents: int
    num_vehicles: int
    hazard: bool

    def road_map(self) -> RoadMap: ...

    def roles(self) -> torch.Tensor:  # [N] long
        ...

    def signal_plan(self) -> SignalPlan | None: ...

    def spawn(self, keys: SpawnKeys) -> Spawn: ...

    def hazard_pedals(
        self, state: WorldState, step_keys: SpawnKeys
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Throttle, brake [B] of the HAZV and whether it is acting as a hazard now [B] bool."""
        ...

    def desired_speed(self, behavior: torch.Tensor) -> torch.Tensor:
        """Free-road speed [m/s] of unconnected vehicles with behaviour parameter `behavior`."""
        ...

    def pass_line(self) -> float:
        """Progress s on the CAVs' road that counts as having passed the scene [m]."""
        ...

    def spawn_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per road [R]: the fastest speed any vehicle spawns with [m/s] and the smallest
        progress s any vehicle spawns at [m] (centres; +inf where nobody spawns)."""
        ...


@dataclass
class SpawnKeys:
    """Integer keys that make every random draw of an episode reproducible."""

    seed: int
    lane_index: torch.Tensor  # [E] long, which batch lane
    episode: torch.Tensor  # [E] long, episode count of that lane
    step: torch.Tensor | None = None  # [E] long, decision step (for per-step draws)
    _prefix: torch.Tensor | None = field(default=None, repr=False)

    def prefix(self) -> torch.Tensor:
        """Hash of (seed, lane, episode[, step]) [E], computed once and shared by all streams."""
        if self._prefix is None:
            keys: list[torch.Tensor | int] = [self.seed, self.lane_index, self.episode]
            if self.step is not None:
                keys.append(self.step)
            self._prefix = hash_keys(*keys)
        return self._prefix

    def draw(self, stream: int, *extra: torch.Tensor | int) -> torch.Tensor:
        """Uniform [0, 1) per episode (and per extra key), from a named stream."""
        prefix = self.prefix()
        if extra:
            return uniform(prefix.unsqueeze(-1), stream, *extra)
        return uniform(prefix, stream)

    def draw_range(self, low: float, high: float, stream: int, *extra) -> torch.Tensor:
        return low + (high - low) * self.draw(stream, *extra)


def distinct_slots(
    keys: SpawnKeys, stream: int, num_slots: int, excluded: torch.Tensor | None, count: int
):
    """Pick `count` distinct slot indices per episode uniformly among `num_slots`, [E, count].

    `excluded` [E] long marks one slot per episode that must not be chosen.
    """
    scores = keys.draw(stream, torch.arange(num_slots, device=keys.lane_index.device))  # [E, S]
    if excluded is not None:
        scores = scores.scatter(1, excluded.unsqueeze(1), 2.0)
    return scores.argsort(dim=1)[:, :count]


def desired_speed_of(
    behavior: torch.Tensor, throttle_band: tuple[float, float], speed_band: tuple[float, float]
) -> torch.Tensor:
    """Free-road speed [m/s] of a UCV: its throttle level mapped linearly onto `speed_band`."""
    lo, hi = throttle_band
    frac = ((behavior - lo) / max(hi - lo, 1e-6)).clamp(0.0, 1.0)
    return speed_band[0] + frac * (speed_band[1] - speed_band[0])
