"""What every scenario provides, and spawn helpers shared by the scenario files."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol

import torch

from safecav.sim.rng import combine, hash_keys, hash_streams, mix_key, to_unit, uniform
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


def lane_hash(seed: int, lane_index: torch.Tensor) -> torch.Tensor:
    """`hash_keys(seed, lane_index)` [E]: the part of every key prefix that never changes for
    a lane (the env keeps it, so a step does not rehash it)."""
    return hash_keys(seed, lane_index)


@dataclass
class SpawnKeys:
    """Integer keys that make every random draw of an episode reproducible."""

    seed: int
    lane_index: torch.Tensor  # [E] long, which batch lane
    episode: torch.Tensor  # [E] long, episode count of that lane
    step: torch.Tensor | None = None  # [E] long, decision step (for per-step draws)
    lane_hash: torch.Tensor | None = None  # [E] `lane_hash(seed, lane_index)` when known
    _prefix: torch.Tensor | None = field(default=None, repr=False)

    def prefix(self) -> torch.Tensor:
        """Hash of (seed, lane, episode[, step]) [E], computed once and shared by all streams."""
        if self._prefix is None:
            h = self.lane_hash
            if h is None:
                h = lane_hash(self.seed, self.lane_index)
            h = combine(h, mix_key(self.episode))
            if self.step is not None:
                h = combine(h, mix_key(self.step))
            self._prefix = h
        return self._prefix

    def draw(self, stream: int, *extra: torch.Tensor | int) -> torch.Tensor:
        """Uniform [0, 1) per episode (and per extra key), from a named stream."""
        prefix = self.prefix()
        if len(extra) == 1 and isinstance(extra[0], torch.Tensor) and extra[0].dim() == 1:
            return self.draw_streams((stream,), extra[0])[:, 0]
        if extra:
            return uniform(prefix.unsqueeze(-1), stream, *extra)
        return self.draw_streams((stream,))[:, 0]

    def draw_streams(
        self, streams: Sequence[int], extra: torch.Tensor | None = None
    ) -> torch.Tensor:
        """`draw(s)` for every stream s at once, [E, S]; with `extra` [M] keys `draw(s, extra)`
        as [E, S, M]. One hash for all streams: the same values as separate draws, in far
        fewer tensor ops."""
        return to_unit(hash_streams(self.prefix(), streams, extra))

    def draw_range(self, low: float, high: float, stream: int, *extra) -> torch.Tensor:
        return low + (high - low) * self.draw(stream, *extra)


class Draws:
    """Every uniform draw one spawn needs, made in two hashes (per episode, and per episode and
    vehicle/slot index) instead of one hash per stream: the simulator is dispatch-bound, and the
    values are the same as `SpawnKeys.draw(stream)` and `SpawnKeys.draw(stream, arange(size))`.
    """

    def __init__(
        self,
        keys: SpawnKeys,
        per_episode: Sequence[int],
        per_index: Sequence[int] = (),
        size: int = 0,
    ):
        drawn = keys.draw_streams(per_episode).unbind(1)
        self._episode = dict(zip(per_episode, drawn, strict=True))
        self._index: dict[int, torch.Tensor] = {}
        if per_index:
            index = torch.arange(size, device=keys.lane_index.device)
            drawn = keys.draw_streams(per_index, index).unbind(1)
            self._index = dict(zip(per_index, drawn, strict=True))

    def u(self, stream: int) -> torch.Tensor:
        """`keys.draw(stream)`, [E]."""
        return self._episode[stream]

    def u_index(self, stream: int, count: int | None = None) -> torch.Tensor:
        """`keys.draw(stream, arange(count))`, [E, count] (count defaults to `size`)."""
        table = self._index[stream]
        return table if count is None else table[:, :count]

    def range(self, low: float, high: float, stream: int) -> torch.Tensor:
        """`keys.draw_range(low, high, stream)`, [E]."""
        return low + (high - low) * self.u(stream)

    def range_index(
        self, low: float, high: float, stream: int, count: int | None = None
    ) -> torch.Tensor:
        """`keys.draw_range(low, high, stream, arange(count))`, [E, count]."""
        return low + (high - low) * self.u_index(stream, count)


def distinct_slots(
    keys: SpawnKeys, stream: int, num_slots: int, excluded: torch.Tensor | None, count: int
):
    """Pick `count` distinct slot indices per episode uniformly among `num_slots`, [E, count].

    `excluded` [E] long marks one slot per episode that must not be chosen.
    """
    scores = keys.draw(stream, torch.arange(num_slots, device=keys.lane_index.device))  # [E, S]
    return slots_from_scores(scores, excluded, count)


def slots_from_scores(scores: torch.Tensor, excluded: torch.Tensor | None, count: int):
    """`distinct_slots` from already drawn uniform `scores` [E, S] (one per slot)."""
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
