"""Road geometry: straight multi-lane roads with a Frenet frame, a junction, a signal, buildings.

Each road r is a straight centre line of lane 0 from `origin[r]` along the unit `direction[r]`;
lane l lies `l * lane_width` to the left of lane 0 (lane 0 is the rightmost, right-hand traffic).
A vehicle on road r has progress s = (p - origin) . direction [m] and lateral offset
d = (p - origin) . left_normal [m]. Both scenarios of the paper need only straight roads; a
curved road would replace these projections by a polyline projection and nothing else.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import torch

SIGNAL_GREEN, SIGNAL_YELLOW, SIGNAL_RED = 0, 1, 2
"""Signal states of a road's approach."""


class RoadFrame(NamedTuple):
    """The Frenet frame of roads, gathered once (`RoadMap.frame`): origin, unit direction and
    left normal, each component a tensor of the gathered shape. Components apart, because a
    trailing dimension of 2 makes every operation several times slower; broadcasting the
    frame against points (e.g. [B, A, 1, 1] against [B, A, L, P]) gathers it once per road
    use, not once per point."""

    ox: torch.Tensor
    oy: torch.Tensor
    ax: torch.Tensor
    ay: torch.Tensor
    nx: torch.Tensor
    ny: torch.Tensor

    def frenet(self, x: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Progress s and lateral offset d of the points (x, y) [m]."""
        rx, ry = x - self.ox, y - self.oy
        return rx * self.ax + ry * self.ay, rx * self.nx + ry * self.ny

    def cartesian(self, s: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Position (x, y) of Frenet coordinates (s, d) [m]."""
        return self.ox + s * self.ax + d * self.nx, self.oy + s * self.ay + d * self.ny


@dataclass(frozen=True)
class RoadMap:
    """Static geometry of one scenario, shared by every episode of the batch."""

    origin: torch.Tensor  # [R, 2] start of lane 0's centre line [m]
    direction: torch.Tensor  # [R, 2] unit driving direction
    num_lanes: torch.Tensor  # [R] long
    length: torch.Tensor  # [R] road length along s [m]
    lane_width: float
    """Lane width [m]."""
    junction_half_size: float = 0.0
    """Half side of the square junction box centred at `junction_center` (0: no junction) [m]."""
    junction_center: tuple[float, float] = (0.0, 0.0)
    """Centre of the junction box [m]."""
    junction_entry_s: torch.Tensor | None = None  # [R] s at which the road enters the box [m]
    signal_group: torch.Tensor | None = None  # [R] long, which phase group controls the road
    buildings: torch.Tensor | None = None  # [Q, 4] axis-aligned boxes (xmin, ymin, xmax, ymax) [m]
    radar_position: tuple[float, float] | None = None
    """Position of the roadside radar [m]; None where there is no infrastructure."""
    radar_range: float = 0.0
    """Detection range of the roadside radar [m]."""

    def __post_init__(self):
        # Derived geometry is used at every physics sub-step: computed once (the map is frozen).
        d = self.direction
        object.__setattr__(self, "_left_normal", torch.stack([-d[:, 1], d[:, 0]], dim=-1))
        object.__setattr__(self, "_heading", torch.atan2(d[:, 1], d[:, 0]))
        # The frame's six components as rows [6, R], so that `frame` gathers them in one
        # index_select along the roads (2-3x faster than advanced indexing of [R, 2] tables on
        # a CPU, and every component comes out contiguous).
        n = self._left_normal
        table = torch.stack(
            [self.origin[:, 0], self.origin[:, 1], d[:, 0], d[:, 1], n[:, 0], n[:, 1]]
        )
        object.__setattr__(self, "_frame_table", table)
        # A Python int, so that compiled code reads no tensor for it.
        object.__setattr__(self, "_max_lanes", int(self.num_lanes.max()))

    @property
    def num_roads(self) -> int:
        return int(self.origin.shape[0])

    @property
    def max_lanes(self) -> int:
        return self._max_lanes  # type: ignore[attr-defined]

    @property
    def left_normal(self) -> torch.Tensor:  # [R, 2]
        return self._left_normal  # type: ignore[attr-defined]

    @property
    def heading(self) -> torch.Tensor:  # [R] driving direction angle [rad]
        return self._heading  # type: ignore[attr-defined]

    @property
    def has_junction(self) -> bool:
        return self.junction_half_size > 0

    @property
    def stop_line_s(self) -> torch.Tensor:  # [R] [m]
        assert self.junction_entry_s is not None
        return self.junction_entry_s - 1.0

    def to(self, device: torch.device | str) -> RoadMap:
        def mv(t):
            return None if t is None else t.to(device)

        return RoadMap(
            origin=self.origin.to(device),
            direction=self.direction.to(device),
            num_lanes=self.num_lanes.to(device),
            length=self.length.to(device),
            lane_width=self.lane_width,
            junction_half_size=self.junction_half_size,
            junction_center=self.junction_center,
            junction_entry_s=mv(self.junction_entry_s),
            signal_group=mv(self.signal_group),
            buildings=mv(self.buildings),
            radar_position=self.radar_position,
            radar_range=self.radar_range,
        )

    # --- Frenet frame -------------------------------------------------------------------
    def frame(self, road: torch.Tensor) -> RoadFrame:
        """The Frenet frame of `road` [...] (long), as components of shape [...]."""
        rows = self._frame_table.index_select(1, road.reshape(-1))  # type: ignore[attr-defined]
        return RoadFrame(*(row.view(road.shape) for row in rows))

    def frenet(self, pos: torch.Tensor, road: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Progress s and lateral offset d of `pos` [..., 2] on `road` [...] [m]."""
        return self.frame(road).frenet(pos[..., 0], pos[..., 1])

    def cartesian(self, s: torch.Tensor, d: torch.Tensor, road: torch.Tensor) -> torch.Tensor:
        """Position [..., 2] of Frenet coordinates (s, d) on `road` [m]."""
        return torch.stack(self.frame(road).cartesian(s, d), -1)

    def lane_offset(self, lane: torch.Tensor) -> torch.Tensor:
        """Lateral offset d of a lane's centre line [m]."""
        return lane.to(torch.float32) * self.lane_width

    def lane_of(self, d: torch.Tensor, road: torch.Tensor) -> torch.Tensor:
        """Index of the lane whose centre is nearest to lateral offset d (clamped to the road)."""
        lane = torch.round(d / self.lane_width).to(torch.long)
        return torch.minimum(lane.clamp(min=0), self.num_lanes[road] - 1)

    # --- Drivable area ------------------------------------------------------------------
    def on_pavement(self, pos: torch.Tensor) -> torch.Tensor:
        """Whether each point of `pos` [..., 2] lies on some road's pavement or in the junction."""
        rel = pos.unsqueeze(-2) - self.origin  # [..., R, 2]
        s = (rel * self.direction).sum(-1)
        d = (rel * self.left_normal).sum(-1)
        half = self.lane_width / 2
        inside = (
            (s >= 0)
            & (s <= self.length)
            & (d >= -half)
            & (d <= (self.num_lanes.to(torch.float32) - 0.5) * self.lane_width)
        )
        on = inside.any(-1)
        if self.has_junction:
            on = on | self.in_junction(pos)
        return on

    def in_junction(self, pos: torch.Tensor) -> torch.Tensor:
        """Whether each point of `pos` [..., 2] is inside the junction box."""
        if not self.has_junction:
            return torch.zeros(pos.shape[:-1], dtype=torch.bool, device=pos.device)
        cx, cy = self.junction_center
        h = self.junction_half_size
        return ((pos[..., 0] - cx).abs() <= h) & ((pos[..., 1] - cy).abs() <= h)


@dataclass(frozen=True)
class SignalPlan:
    """A fixed-time two-group signal: group 0 green, yellow, all red, then group 1 likewise."""

    green: float = 30.0
    """Green time of each group [s]."""
    yellow: float = 3.0
    """Yellow time of each group [s]."""
    all_red: float = 1.0
    """All-red clearance time after each yellow [s]."""

    @property
    def cycle(self) -> float:
        return 2 * (self.green + self.yellow + self.all_red)

    def state(self, time: torch.Tensor, group: torch.Tensor) -> torch.Tensor:
        """Signal state (GREEN, YELLOW, RED) of `group` at `time` [s]; broadcast shapes."""
        half = self.green + self.yellow + self.all_red
        t = torch.remainder(time - group.to(time.dtype) * half, self.cycle)
        state = torch.full_like(t, SIGNAL_RED, dtype=torch.long)
        state = torch.where(t < self.green + self.yellow, SIGNAL_YELLOW, state)
        state = torch.where(t < self.green, SIGNAL_GREEN, state)
        return state
