"""Which seeded episodes the batch lanes play, and their initial world states."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from safecav.scenarios import Scenario, SpawnKeys
from safecav.scenarios.base import lane_hash
from safecav.sim.actions import KEEP_LANE_SPEED
from safecav.sim.road import RoadMap
from safecav.sim.state import ROLE_CAV, WorldState
from safecav.sim.vehicle import VehicleParams


@dataclass
class EpisodeLanes:
    """The seed and every batch lane's index in the seeded episode stream (lane b of the env
    plays the episodes of lane `lane_index[b]`), with the part of the random keys that never
    changes for a lane. Shared by the spawns and the drivers; `reseed` changes it in place."""

    seed: int
    lane_index: torch.Tensor  # [B] long
    lane_hash: torch.Tensor  # [B] `safecav.scenarios.base.lane_hash(seed, lane_index)`

    @classmethod
    def first(cls, seed: int, num_envs: int, first_lane: int, device: torch.device):
        """Lanes `first_lane`, ..., `first_lane + num_envs - 1` of seed `seed`."""
        index = torch.arange(num_envs, device=device) + first_lane
        return cls(int(seed), index, lane_hash(int(seed), index))

    def reseed(self, seed: int) -> None:
        self.seed = int(seed)
        self.lane_hash = lane_hash(self.seed, self.lane_index)


class Spawner:
    """Initial world states of the seeded episodes of a scenario's lanes."""

    def __init__(
        self,
        scenario: Scenario,
        road: RoadMap,
        vehicle: VehicleParams,
        lanes: EpisodeLanes,
        device: torch.device,
    ):
        self.scenario = scenario
        self.road = road
        self.vehicle = vehicle
        self.lanes = lanes
        self.device = device
        self.roles = scenario.roles().to(device)

    def spawn(self, episode: torch.Tensor, lanes: torch.Tensor | None = None) -> WorldState:
        """Initial states of episode `episode` [E] of the batch lanes `lanes` [E] (default:
        all)."""
        seed, index, hashed = self.lanes.seed, self.lanes.lane_index, self.lanes.lane_hash
        if lanes is None:
            keys = SpawnKeys(seed, index, episode, lane_hash=hashed)
        else:
            keys = SpawnKeys(seed, index[lanes], episode, lane_hash=hashed[lanes])
        sp = self.scenario.spawn(keys)
        e, n = sp.s.shape
        vp = self.vehicle
        dev = self.device
        d = self.road.lane_offset(sp.lane)
        pos = self.road.cartesian(sp.s, d, sp.road)
        role = self.roles.unsqueeze(0).expand(e, n).clone()
        return WorldState(
            pos=pos,
            heading=self.road.heading[sp.road].clone(),
            speed=sp.speed.clone(),
            accel=torch.zeros(e, n, device=dev),
            steering=torch.zeros(e, n, device=dev),
            road=sp.road,
            lane=sp.lane.clone(),
            target_lane=sp.lane.clone(),
            s=sp.s.clone(),
            d=d,
            length=torch.full((e, n), vp.length, device=dev),
            width=torch.full((e, n), vp.width, device=dev),
            role=role,
            alive=torch.ones(e, n, dtype=torch.bool, device=dev),
            crashed=torch.zeros(e, n, dtype=torch.bool, device=dev),
            behavior=sp.behavior,
            last_action=torch.where(role == ROLE_CAV, KEEP_LANE_SPEED, -1),
            hazard_onset=sp.hazard_onset,
            signal_offset=sp.signal_offset,
            time=torch.zeros(e, device=dev),
            step=torch.zeros(e, dtype=torch.long, device=dev),
            episode=episode.clone(),
        )
