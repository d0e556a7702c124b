"""Highway: CAVs behind a hazard vehicle that brakes suddenly, on a straight multi-lane road.

Layout of a spawn: the HAZV leads in a random lane at progress `front_s`; behind it a grid of
`rows` x `num_lanes` slots spaced `row_spacing` apart. CAV 0 takes the slot right behind the HAZV
(it is the one the hazard endangers first); the other CAVs and the UCVs take distinct random
slots. All vehicles start near one common platoon speed, so that the spawn gaps (see
docs/scenarios.md) are safe for a CAV that learns of the hazard in time and brakes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from safecav.config import require
from safecav.scenarios.base import (
    Draws,
    Spawn,
    SpawnKeys,
    desired_speed_of,
    slots_from_scores,
)
from safecav.sim.road import RoadMap, SignalPlan
from safecav.sim.state import ROLE_CAV, ROLE_HAZV, ROLE_UCV, WorldState
from safecav.sim.vehicle import VehicleParams

# Random streams (any distinct integers).
_S_FRONT, _S_LANE, _S_SLOTS, _S_JITTER, _S_SPEED, _S_VJIT, _S_BEHAV, _S_ONSET = range(10, 18)
_S_BRAKE, _S_UCV_STEP = 30, 31


@dataclass(frozen=True)
class HighwayConfig:
    """Spawn ranges and behaviours of the highway family."""

    num_cavs: int = 3
    """Number of CAV agents [-]."""
    num_ucvs: int = 1
    """Number of unconnected vehicles [-]."""
    hazard: bool = True
    """Whether the HAZV brakes hard (False: it drives like a UCV)."""
    num_lanes: int = 3
    """Lanes of the road [-]."""
    lane_width: float = 3.5
    """Lane width [m]."""
    road_length: float = 1500.0
    """Length of the road [m]."""
    front_s: tuple[float, float] = (120.0, 160.0)
    """Range of the HAZV's initial progress [m]."""
    rows: int = 3
    """Rows of spawn slots behind the HAZV [-]."""
    row_spacing: float = 22.0
    """Distance between spawn rows, centre to centre [m]."""
    spawn_jitter: float = 2.0
    """Random shift of each vehicle along the road, in +-[m]."""
    platoon_speed: tuple[float, float] = (20.0, 25.0)
    """Range of the common initial speed [m/s]."""
    speed_jitter: float = 1.0
    """Per-vehicle deviation from the platoon speed, in +-[m/s]."""
    ucv_throttle: tuple[float, float] = (0.3, 0.7)
    """Throttle band of unconnected vehicles [-]."""
    ucv_desired_speed: tuple[float, float] = (24.0, 30.0)
    """Free-road speed of UCVs, mapped from their throttle level [m/s]."""
    hazard_onset: tuple[float, float] = (1.0, 6.0)
    """Range of the time at which the HAZV starts braking [s]."""
    hazard_brake: tuple[float, float] = (0.9, 1.0)
    """Brake pedal of the braking HAZV, drawn each step [-]."""
    pass_s: float = 450.0
    """Progress at which a CAV has passed the scene [m]."""
    spawn_reaction: float = 1.0
    """A vehicle starts no faster than lets it stop behind the vehicles ahead in its lane (braking
    as hard as it) after this reaction time, `spawn_buffer` short of it [s]: twice the shield's
    c1, so that a CAV starts inside the shield's safe set with room for its ordinary actions
    (with 0.5 s, 45% of the CAVs started in an emergency; with 0, the earlier spawns, 59%)."""
    spawn_buffer: float = 1.0
    """Bumper gap left at that stop [m] (the shield's buffer D)."""

    def validate(self) -> None:
        require(self.num_cavs >= 1, "num_cavs", "at least 1")
        require(self.num_ucvs >= 0, "num_ucvs", "at least 0")
        require(self.num_lanes >= 2, "num_lanes", "at least 2")
        slots = self.rows * self.num_lanes - 1
        require(
            self.num_cavs - 1 + self.num_ucvs <= slots,
            "rows",
            f"{self.rows} rows x {self.num_lanes} lanes hold {slots} vehicles besides CAV 0; "
            f"need {self.num_cavs - 1 + self.num_ucvs}",
        )
        require(self.row_spacing - 2 * self.spawn_jitter > 8.0, "row_spacing", "leave > 8 m")
        require(self.spawn_reaction >= 0, "spawn_reaction", "non-negative [s]")
        require(self.spawn_buffer >= 0, "spawn_buffer", "non-negative [m]")
        for name in ("front_s", "platoon_speed", "ucv_throttle", "hazard_onset", "hazard_brake"):
            lo, hi = getattr(self, name)
            require(lo <= hi, name, "low must not exceed high")


class Highway:
    """The highway scenario family (`highway`, `highway-hard`, `highway-normal`)."""

    def __init__(self, name: str, config: HighwayConfig, vehicle: VehicleParams | None = None):
        config.validate()
        self.name = name
        self.config = config
        self.vehicle = vehicle or VehicleParams()
        self.num_agents = config.num_cavs
        self.num_vehicles = config.num_cavs + config.num_ucvs + 1
        self.hazard = config.hazard

    def road_map(self) -> RoadMap:
        c = self.config
        return RoadMap(
            origin=torch.tensor([[0.0, 0.0]]),
            direction=torch.tensor([[1.0, 0.0]]),
            num_lanes=torch.tensor([c.num_lanes]),
            length=torch.tensor([c.road_length]),
            lane_width=c.lane_width,
        )

    def roles(self) -> torch.Tensor:
        c = self.config
        return torch.tensor([ROLE_CAV] * c.num_cavs + [ROLE_UCV] * c.num_ucvs + [ROLE_HAZV])

    def signal_plan(self) -> SignalPlan | None:
        return None

    def desired_speed(self, behavior: torch.Tensor) -> torch.Tensor:
        c = self.config
        return desired_speed_of(behavior, c.ucv_throttle, c.ucv_desired_speed)

    def pass_line(self) -> float:
        return self.config.pass_s

    def spawn_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.config
        back = c.front_s[0] - c.rows * c.row_spacing - c.spawn_jitter
        return (
            torch.tensor([c.platoon_speed[1] + c.speed_jitter]),
            torch.tensor([back]),
        )

    def spawn(self, keys: SpawnKeys) -> Spawn:
        c = self.config
        dev = keys.lane_index.device
        e, n = keys.lane_index.shape[0], self.num_vehicles
        num_slots = c.rows * c.num_lanes
        draws = Draws(
            keys,
            (_S_LANE, _S_FRONT, _S_SPEED, _S_ONSET),
            (_S_SLOTS, _S_JITTER, _S_VJIT, _S_BEHAV),
            max(n, num_slots),
        )
        u_lane = draws.u(_S_LANE)
        haz_lane = (u_lane * c.num_lanes).long().clamp(max=c.num_lanes - 1)  # [E]
        front = draws.range(*c.front_s, _S_FRONT)
        # Slot index = row * num_lanes + lane, rows 0.. behind the HAZV.
        cav0_slot = haz_lane
        others = slots_from_scores(draws.u_index(_S_SLOTS, num_slots), cav0_slot, n - 2)
        slots = torch.cat([cav0_slot.unsqueeze(1), others], dim=1)  # [E, N-1]
        rows = torch.div(slots, c.num_lanes, rounding_mode="floor") + 1
        lanes = torch.remainder(slots, c.num_lanes)
        jitter = draws.range_index(-c.spawn_jitter, c.spawn_jitter, _S_JITTER, n)  # [E, N]
        # Vehicle order is CAVs, UCVs, HAZV; the HAZV sits at row 0 (rows = 0 there).
        rows_all = torch.cat([rows, torch.zeros_like(rows[:, :1])], dim=1)
        lane_all = torch.cat([lanes, haz_lane.unsqueeze(1)], dim=1)
        s_all = -rows_all.to(torch.float32) * c.row_spacing
        s_all = s_all + front.unsqueeze(1) + jitter
        v0 = draws.range(*c.platoon_speed, _S_SPEED)
        speed = v0.unsqueeze(1) + draws.range_index(-c.speed_jitter, c.speed_jitter, _S_VJIT, n)
        speed = self._cap_speeds(s_all, lane_all, speed)
        behavior = draws.range_index(*c.ucv_throttle, _S_BEHAV, n)
        onset = draws.range(*c.hazard_onset, _S_ONSET)
        if not c.hazard:
            onset = torch.full_like(onset, float("inf"))
        return Spawn(
            road=torch.zeros(e, n, dtype=torch.long, device=dev),
            lane=lane_all,
            s=s_all,
            speed=speed,
            behavior=behavior,
            hazard_onset=onset,
            signal_offset=torch.zeros(e, device=dev),
        )

    def _cap_speeds(self, s: torch.Tensor, lane: torch.Tensor, speed: torch.Tensor):
        """`speed` [E, N] with every vehicle no faster than lets it stop `spawn_buffer` behind
        every vehicle ahead in its lane after `spawn_reaction`, both braking at `max_decel`:
        v^2 / 2b + t v <= gap - D + v_f^2 / 2b (the shield checks them all, not only the
        nearest). Unconnected vehicles too: a slowed CAV must not leave the car behind it
        unable to keep its gap (the shield's RSS rule counts on it). A capped vehicle slows
        the ones behind it, so the cap is applied once per vehicle of the longest queue in a
        lane (`rows` + 1 with the hazard vehicle's row; a fixed count of passes, each pass
        over all pairs). More passes change nothing: from the fixed point on, every pass
        computes the same caps from the same speeds."""
        c, b = self.config, self.vehicle.max_decel
        same = lane.unsqueeze(2) == lane.unsqueeze(1)  # [E, i, j]
        ahead = same & (s.unsqueeze(1) > s.unsqueeze(2))  # j ahead of i
        gap = s.unsqueeze(1) - s.unsqueeze(2) - self.vehicle.length  # bumper to bumper
        room = (gap - c.spawn_buffer).clamp(min=0.0)
        t = c.spawn_reaction
        # Rows are strictly ordered along the road (`validate`: row_spacing > 2 spawn_jitter +
        # 8 m) and hold one vehicle per lane, so a lane's queue has at most rows + 1 vehicles.
        for _ in range(min(speed.shape[1], c.rows + 1)):
            v_f = speed.unsqueeze(1)  # [E, 1, j]
            v_max = b * (torch.sqrt(t * t + 2.0 * (room + v_f * v_f / (2.0 * b)) / b) - t)
            speed = torch.minimum(speed, torch.where(ahead, v_max, torch.inf).amin(-1))
        return speed

    def hazard_pedals(
        self, state: WorldState, step_keys: SpawnKeys
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        c = self.config
        active = state.time >= state.hazard_onset  # [B]
        brake = step_keys.draw_range(*c.hazard_brake, _S_BRAKE)
        return torch.zeros_like(brake), brake, active
