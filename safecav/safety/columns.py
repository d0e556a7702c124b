"""The layout of the J row columns of every barrier block, and the kind of each column.

Columns, in order: the vehicles on the ego's road (one per vehicle slot), the range phantoms of
the ego's road (one per lane: in front, a vehicle assumed beyond what the ego knows of the lane;
behind, one hidden from its sensors in a lane change's target lane), then at a junction the
crossing vehicles (one per vehicle slot) and the junction phantoms (one per crossing lane).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

ROW_KINDS = ("vehicle", "road phantom", "crossing vehicle", "junction phantom")
"""Kinds of barrier row, by their columns (see `RowColumns`): a vehicle on the ego's road, an
assumed vehicle of a lane of the ego's road (in front: standing beyond what the ego knows of the
lane; behind: hidden from its sensors in a lane change's target lane), a crossing vehicle and
the assumed hidden vehicle of a crossing lane."""


@dataclass(frozen=True)
class RowColumns:
    """Which row column stands for what (the same for the front and the rear block)."""

    num_vehicles: int  # vehicle slots N: columns of the ego road's vehicles, and of the crossing
    range_lanes: int  # range-phantom columns, one per lane of a road (0 without range phantoms)
    has_junction: bool  # crossing-vehicle columns follow those of the ego's road
    phantom_lanes: tuple[tuple[int, int], ...]  # (road, lane) of each junction-phantom column

    @property
    def same_road(self) -> int:
        """Columns of the ego's road (its vehicles, then the range phantoms per lane);
        crossing vehicles and junction phantoms follow."""
        return self.num_vehicles + self.range_lanes

    def kinds(self, device: torch.device) -> torch.Tensor:
        """The `ROW_KINDS` index of every column, [J] long."""
        kinds = [0] * self.num_vehicles + [1] * self.range_lanes
        if self.has_junction:
            kinds += [2] * self.num_vehicles + [3] * len(self.phantom_lanes)
        return torch.tensor(kinds, dtype=torch.long, device=device)

    def clear_columns(self, known: bool, hidden: bool) -> slice | None:
        """Columns of the "clear" crossing rows (None: none): those of the crossing vehicles if
        `known` (ShieldConfig.crossing_rear is "clear"), those of the junction phantoms if
        `hidden` (ShieldConfig.phantom_rear is "clear")."""
        start = self.same_road
        mid = start + self.num_vehicles
        if not self.has_junction or not (known or hidden):
            return None
        if not self.phantom_lanes:
            hidden = False
        return slice(start if known else mid, None if hidden else mid)

    def labels(self) -> list[str]:
        """What each of the 4J exported rows (and a `binding` index) stands for: the paper
        barrier of each front then each rear column, then their gap barriers."""
        block = [f"vehicle {i}" for i in range(self.num_vehicles)]
        # (In front: beyond what the ego knows of the lane; behind: hidden from its sensors.)
        block += [f"unseen vehicle on lane {lane}" for lane in range(self.range_lanes)]
        if self.has_junction:
            block += [f"crossing vehicle {i}" for i in range(self.num_vehicles)]
            block += [f"phantom on road {road} lane {lane}" for road, lane in self.phantom_lanes]
        return [
            f"{barrier} {role} {what}"
            for barrier in ("paper", "gap")
            for role in ("front", "rear")
            for what in block
        ]
