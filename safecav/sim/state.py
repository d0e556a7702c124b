"""The batched world state: one dataclass of tensors over [B, N] (B episodes, N vehicles)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

ROLE_CAV, ROLE_UCV, ROLE_HAZV = 0, 1, 2
"""Vehicle roles: connected autonomous, unconnected, hazard vehicle."""

ROLE_NAMES = {ROLE_CAV: "CAV", ROLE_UCV: "UCV", ROLE_HAZV: "HAZV"}


class BatchOps:
    """Per-episode operations of a dataclass whose tensor fields all have the batch first."""

    def clone(self):
        return type(self)(
            **{f.name: getattr(self, f.name).clone() for f in dataclasses.fields(self)}
        )

    def clone_shallow(self):
        """A new object holding the same tensors (fields can be rebound, not mutated)."""
        return dataclasses.replace(self)

    def where(self, mask: torch.Tensor, other):
        """Per episode, `other` where `mask` [B] is True and `self` elsewhere (a new object)."""
        fields = {}
        for f in dataclasses.fields(self):
            mine = getattr(self, f.name)
            m = mask.view(-1, *([1] * (mine.dim() - 1)))
            fields[f.name] = torch.where(m, getattr(other, f.name), mine)
        return type(self)(**fields)

    def index_copy(self, index: torch.Tensor, other):
        """A copy of `self` whose episodes at `index` [E] are those of `other` (batch E)."""
        return type(self)(
            **{
                f.name: getattr(self, f.name).index_copy(0, index, getattr(other, f.name))
                for f in dataclasses.fields(self)
            }
        )

    @classmethod
    def concat(cls, parts: list):
        """The episodes of `parts` one after the other (batch sizes add up)."""
        return cls(
            **{
                f.name: torch.cat([getattr(p, f.name) for p in parts])
                for f in dataclasses.fields(parts[0])
            }
        )

    def select(self, index: torch.Tensor):
        """The episodes at `index` [E] (a copy)."""
        return type(self)(
            **{f.name: getattr(self, f.name)[index] for f in dataclasses.fields(self)}
        )

    def nbytes(self) -> int:
        """Memory held by the tensors [bytes]."""
        return sum(
            getattr(self, f.name).element_size() * getattr(self, f.name).nelement()
            for f in dataclasses.fields(self)
        )


@dataclass
class WorldState(BatchOps):
    """Everything that changes during an episode. Vehicle slots 0..A-1 are the CAV agents."""

    pos: torch.Tensor  # [B, N, 2] centre of gravity [m]
    heading: torch.Tensor  # [B, N] [rad]
    speed: torch.Tensor  # [B, N] [m/s]
    accel: torch.Tensor  # [B, N] last longitudinal acceleration [m/s^2]
    steering: torch.Tensor  # [B, N] last steering angle [rad]
    road: torch.Tensor  # [B, N] long, road the vehicle drives on
    lane: torch.Tensor  # [B, N] long, lane the centre is in
    target_lane: torch.Tensor  # [B, N] long, lane the path tracker steers to
    s: torch.Tensor  # [B, N] progress along the road [m]
    d: torch.Tensor  # [B, N] lateral offset from lane 0's centre line [m]
    length: torch.Tensor  # [B, N] [m]
    width: torch.Tensor  # [B, N] [m]
    role: torch.Tensor  # [B, N] long, ROLE_*
    alive: torch.Tensor  # [B, N] bool, in the scene (False once it has left)
    crashed: torch.Tensor  # [B, N] bool
    behavior: torch.Tensor  # [B, N] per-episode behaviour parameter (UCV/HAZV throttle level)
    last_action: torch.Tensor  # [B, N] long, last action of each CAV (-1 for others)
    hazard_onset: torch.Tensor  # [B] time at which the hazard starts [s] (inf: none)
    signal_offset: torch.Tensor  # [B] phase offset of the signal plan [s]
    time: torch.Tensor  # [B] time since the episode began [s]
    step: torch.Tensor  # [B] long, decision steps since the episode began
    episode: torch.Tensor  # [B] long, index of the current episode of each lane

    @property
    def batch_size(self) -> int:
        return int(self.pos.shape[0])

    @property
    def num_vehicles(self) -> int:
        return int(self.pos.shape[1])
